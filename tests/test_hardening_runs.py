"""Issue 9, the run-directory side: shared run directories must never run code, never be written by two
processes, never lie with their exit codes. Each test is named after its case and failed before the fix."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from conftest import SNARE_FEAT, interruptible, one_line_error, snare_feat

from magic_model.config import TrainConfig
from magic_model.rundir import CHECKPOINT_FORMAT, read_metrics
from magic_model.sweep import compare, sweep
from magic_model.train import resume, train
from snare_features.errors import BadInputError, MissingFeaturesError
from snare_features.store import FeatureStore

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def config(tiny_store, out: Path, **options) -> TrainConfig:
    base = dict(train=str(tiny_store.train), val=str(tiny_store.val), store=str(tiny_store.store_path),
                out=str(out), epochs=2, batch_size=32, warmup_steps=5, seed=3)
    return TrainConfig(**{**base, **options})


@pytest.fixture(scope="module")
def trained(tiny_store, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("trained") / "run"
    train(config(tiny_store, run), progress=False)
    return run


def copy_run(run: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(run, out)
    return out


def copy_store(tiny_store, tmp_path: Path) -> Path:
    out = tmp_path / "features.zarr"
    shutil.copytree(tiny_store.store_path, out)
    return out


class RunsCode:
    """A pickled object whose unpickling runs a shell command (what a hostile checkpoint holds)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


# -- 1: checkpoints cannot run code ------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["eval", "resume"])
def test_case1_a_checkpoint_that_would_run_code_is_refused(trained, tmp_path: Path, command: str) -> None:
    run = copy_run(trained, tmp_path)
    marker = tmp_path / "code-ran"
    name = "best.pt" if command == "eval" else "last.pt"
    state = torch.load(run / name, weights_only=True)
    torch.save({**state, "model": RunsCode(marker)}, run / name)
    args = ["eval", run] if command == "eval" else ["train", "--resume", run, "--no-progress"]
    one_line_error(snare_feat(*args), f"{run / name}", "refused", "could run code")
    assert not marker.exists()


def test_case1_own_checkpoints_load_with_weights_only(trained) -> None:
    for name in ("best.pt", "last.pt"):
        state = torch.load(trained / name, weights_only=True)
        assert state["format"] == CHECKPOINT_FORMAT and "model" in state
    assert snare_feat("eval", trained).returncode == 0


# -- 4: one writer per run directory ---------------------------------------------------------------------------
def test_case4_a_second_writer_of_a_run_directory_is_refused_and_a_dead_ones_lock_taken_over(
        tiny_store, tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = ["train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path,
            "--epochs", "60", "--batch-size", "32", "--warmup-steps", "5", "--no-progress"]
    first = subprocess.Popen([str(SNARE_FEAT), *map(str, args), "--out", str(run)], stderr=subprocess.PIPE,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while not read_metrics(run) and first.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert first.poll() is None, "the first run ended before the test could race it"
    one_line_error(snare_feat("train", "--resume", run, "--no-progress"), str(run), f"pid {first.pid}")
    one_line_error(snare_feat(*args, "--out", run), str(run), f"pid {first.pid}")
    first.send_signal(signal.SIGKILL)
    first.wait()
    target = len(read_metrics(run)) + 1
    result = snare_feat("train", "--resume", run, "--no-progress", "--epochs", target)  # takes the stale lock over
    assert result.returncode == 0, result.stderr
    epochs = [m["epoch"] for m in read_metrics(run)]
    assert epochs == list(range(1, target + 1))  # every epoch once, none twice
    assert not (run / ".lock").exists() and not list(run.glob(".*.tmp-*"))


# -- 5: Ctrl-C during train --------------------------------------------------------------------------------
def test_case5_ctrl_c_during_train_exits_130_and_says_how_to_resume(tiny_store, tmp_path: Path) -> None:
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [str(SNARE_FEAT), "train", "--train", str(tiny_store.train), "--val", str(tiny_store.val), "--store",
         str(tiny_store.store_path), "--epochs", "200", "--batch-size", "32", "--no-progress", "--out", str(run)],
        stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=interruptible)
    deadline = time.time() + 120
    while not read_metrics(run) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the command ended before the test could interrupt it"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.rstrip().splitlines()[-1] == (f"interrupted: finished epochs are kept in {run}; continue with "
                                             f"`snare-feat train --resume {run}`")
    assert 1 <= len(read_metrics(run)) < 200 and not (run / ".lock").exists()


# What matplotlib's first import (after epoch 1, the moment the test above signals) did to a Ctrl-C: in ~190
# stress runs of that test 2 became `ImportError: initialization failed` (an extension's init cut short; a
# traceback, then a hang or an abort at exit: the CI failure); of 250 during that import alone 1 vanished.
# An audit hook on that import delivers a real SIGINT there and does what the library did, every time.
INTERRUPTED_IMPORT = """
import signal, sys
from cli.app import main

fate = sys.argv.pop(1)

def at_import(event, args, fired=[]):
    if event == "import" and args[0] == "matplotlib" and not fired:
        fired.append(True)
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt as interrupt:
            if fate == "converted":
                raise ImportError("initialization failed") from interrupt

sys.addaudithook(at_import)
main()
"""


@pytest.mark.parametrize("fate", ["swallowed", "converted"])
def test_case5_a_ctrl_c_that_a_library_swallows_or_converts_still_exits_130(tiny_store, tmp_path: Path,
                                                                            fate: str) -> None:
    run = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-c", INTERRUPTED_IMPORT, fate, "train", "--train", str(tiny_store.train), "--val",
         str(tiny_store.val), "--store", str(tiny_store.store_path), "--epochs", "30", "--batch-size", "32",
         "--no-progress", "--out", str(run)],
        capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=interruptible)
    assert result.returncode == 130, result.stderr[-2000:]
    assert result.stderr.rstrip().splitlines()[-1] == (
        f"interrupted: finished epochs are kept in {run}; continue with `snare-feat train --resume {run}`")
    assert len(read_metrics(run)) == 1 and not (run / ".lock").exists()  # stopped right after epoch 1


# -- 7: non-finite input and loss ------------------------------------------------------------------------------
def test_case7_nan_features_are_named_before_training(tiny_store, tmp_path: Path) -> None:
    store = copy_store(tiny_store, tmp_path)
    group = FeatureStore(store).group()
    victim = group.object_ids()[5]
    row = group.rows("object")[victim]
    zarr.open_array(f"{store}/{group.key}/image", mode="r+")[row, 2] = np.nan
    with pytest.raises(BadInputError, match=f"non-finite features.*'{victim}'"):
        train(config(tiny_store, tmp_path / "run", store=str(store)), progress=False)
    result = snare_feat("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", store,
                        "--epochs", "1", "--out", tmp_path / "cli-run", "--no-progress")
    one_line_error(result, "NaN/inf", victim)


def test_case7_a_non_finite_loss_stops_training_at_that_step(tiny_store, tmp_path: Path) -> None:
    from snare_features.errors import TrainingError

    with pytest.raises(TrainingError, match=r"training loss is (nan|inf) at step \d+ \(epoch 1"):
        train(config(tiny_store, tmp_path / "run", lr=1e6, warmup_steps=0), progress=False)
    assert read_metrics(tmp_path / "run") == []  # no NaN epoch was logged or checkpointed
    result = snare_feat("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                        tiny_store.store_path, "--epochs", "2", "--lr", "1e6", "--warmup-steps", "0",
                        "--out", tmp_path / "cli-run", "--no-progress")
    one_line_error(result, "training loss is", "at step")


# -- 13: --resume with other options ---------------------------------------------------------------------------
def test_case13_resume_refuses_contradicting_options_and_applies_more_epochs(trained, tmp_path: Path) -> None:
    run = copy_run(trained, tmp_path)
    before = (run / "metrics.jsonl").read_text()
    one_line_error(snare_feat("train", "--resume", run, "--lr", "0.1", "--model", "match"),
                   "keeps its options", "lr = 0.001 (given 0.1)", "model = 'magic' (given 'match')")
    one_line_error(snare_feat("train", "--resume", run, "--out", tmp_path / "x"), "--out starts a new run")
    assert (run / "metrics.jsonl").read_text() == before
    result = snare_feat("train", "--resume", run, "--epochs", "4", "--lr", "0.001", "--no-progress", "--json")
    assert result.returncode == 0, result.stderr
    assert f"{run}: epochs 2 -> 4" in result.stderr
    assert [m["epoch"] for m in read_metrics(run)] == [1, 2, 3, 4]
    assert json.loads((run / "config.json").read_text())["config"]["epochs"] == 4
    with pytest.raises(BadInputError, match="epochs are done already"):
        resume(run, progress=False, changes={"epochs": 3})


# -- 14: sweeps over a split with no blind entries -------------------------------------------------------------
def test_case14_sweep_and_compare_cope_with_a_split_without_blind_entries(tiny_store, tmp_path: Path) -> None:
    val = [e for e in json.loads(tiny_store.val.read_text()) if e["visual"]]
    visual_only = tmp_path / "visual.json"
    visual_only.write_text(json.dumps(val))
    cfg = config(tiny_store, tmp_path / "sweep", val=str(visual_only), epochs=1)
    summary = sweep(cfg, [0, 1])
    assert summary["mean"]["blind"] is None and summary["mean"]["visual"] is not None
    result = compare(tmp_path / "sweep", tmp_path / "sweep")
    assert result["welch"]["blind"]["mean_a"] is None
    assert snare_feat("compare", tmp_path / "sweep", tmp_path / "sweep").returncode == 0


# -- 16: tracebacks in run commands ----------------------------------------------------------------------------
def test_case16_nan_lr_and_replaced_or_junk_config_are_one_line_errors(trained, tiny_store, tmp_path: Path) -> None:
    result = snare_feat("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                        tiny_store.store_path, "--lr", "nan", "--out", tmp_path / "nan-run")
    one_line_error(result, "--lr nan")
    assert not (tmp_path / "nan-run").exists()
    run = copy_run(trained, tmp_path)
    info = json.loads((run / "config.json").read_text())
    match = {**info["config"], "model": "match", "options": {}}  # another run's config.json copied over
    (run / "config.json").write_text(json.dumps({**info, "config": match}))
    one_line_error(snare_feat("train", "--resume", run, "--no-progress"), "last.pt", "do not fit")
    one_line_error(snare_feat("eval", run), "best.pt", "do not fit")
    (run / "config.json").write_text(json.dumps({**info, "dims": {**info["dims"], "image_dim": 48}}))
    one_line_error(snare_feat("train", "--resume", run, "--no-progress"), "config.json", "was config.json replaced")
    one_line_error(snare_feat("eval", run), "best.pt", "do not fit")
    (run / "config.json").write_text("[" * 100_000 + "]" * 100_000)
    one_line_error(snare_feat("eval", run), "config.json", "nested too deeply")
    (run / "config.json").write_text(json.dumps({"config": {"lr": "fast"}, "dims": info["dims"]}))
    one_line_error(snare_feat("eval", run), "config.json", "lr")


# -- 17: smaller ones ------------------------------------------------------------------------------------------
def test_case17_zero_epochs_and_nonsense_sizes_are_refused_up_front(tiny_store, tmp_path: Path) -> None:
    common = ["train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path]
    for option in (["--epochs", "0"], ["--batch-size", "0"], ["--batch-size", "-5"], ["--views", "0"]):
        result = snare_feat(*common, *option, "--out", tmp_path / "run")
        assert result.returncode == 2 and option[0] in result.stderr, result.stderr
    with pytest.raises(BadInputError, match="at least 1 epoch"):
        train(config(tiny_store, tmp_path / "run", epochs=0), progress=False)
    assert not (tmp_path / "run").exists()


def test_case17_resume_removes_checkpoint_temp_files_of_a_killed_run(trained, tmp_path: Path) -> None:
    run = copy_run(trained, tmp_path)
    dead = subprocess.Popen(["true"])
    dead.wait()
    leftovers = [run / f".last.pt.tmp-{dead.pid}", run / f".best.pt.tmp-{dead.pid}-140000.pt"]
    for path in leftovers:
        path.write_bytes(b"\0" * 1024)
    mine = run / f".curves.png.tmp-{os.getpid()}-1.png"  # a live process's temp file is not touched
    mine.write_bytes(b"x")
    resume(run, progress=False, changes={"epochs": 3})
    assert not any(p.exists() for p in leftovers) and mine.exists()


def test_case17_missing_rows_hint_gives_the_whole_extract_command(tiny_store, tmp_path: Path) -> None:
    entries = json.loads(tiny_store.val.read_text())[:10]
    entries[0]["objects"][0] = "f" * 32
    val = tmp_path / "val.json"
    val.write_text(json.dumps(entries))
    with pytest.raises(MissingFeaturesError) as err:
        train(config(tiny_store, tmp_path / "run", val=str(val)), progress=False)
    message = str(err.value)
    for option in ("--screenshots DIR", f"--annotations {val}", "--model ", "tiny-clip.json", "--pretrained none",
                   "--views 6-13", "--dtype float16", "--precision fp32", f"--store {tiny_store.store_path}"):
        assert option in message, message


def test_sweep_resume_applies_more_epochs_to_every_seed(tiny_store, tmp_path: Path) -> None:
    sweep(config(tiny_store, tmp_path / "sweep", epochs=1), [0, 1])
    result = snare_feat("train", "--resume", tmp_path / "sweep", "--epochs", "2", "--no-progress")
    assert result.returncode == 0, result.stderr
    for seed in (0, 1):
        assert [m["epoch"] for m in read_metrics(tmp_path / "sweep" / f"seed-{seed}")] == [1, 2]
