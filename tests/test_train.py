"""Training runs over a real tiny store: run files, determinism, exact resume after a kill, Ctrl-C, refused
options and non-finite input or loss, sweeps, evaluation."""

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
import zarr
from conftest import (
    SMALL_MAGIC,
    SMALL_MAGIC_ARGS,
    SNARE_FEAT,
    interruptible,
    one_line_error,
    snare_feat,
    snare_feat_here,
)

from magic_model.config import TrainConfig
from magic_model.evaluate import evaluate, predict
from magic_model.plots import plot_comparison
from magic_model.rundir import read_metrics
from magic_model.sweep import compare, resume_sweep, sweep
from magic_model.train import resume, train
from snare_features.errors import BadInputError, MissingFeaturesError
from snare_features.sources import load_annotations
from snare_features.store import FeatureStore

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ROOT = Path(__file__).resolve().parents[1]


def config(tiny_store, out: Path, **options) -> TrainConfig:
    """A run on the tiny store; MAGiC at SMALL_MAGIC's size unless `options` are given."""
    small = {"options": dict(SMALL_MAGIC)} if options.get("model", "magic") == "magic" else {}
    base = dict(**small,
        train=str(tiny_store.train),
        val=str(tiny_store.val),
        store=str(tiny_store.store_path),
        out=str(out),
        epochs=3,
        batch_size=32,
        warmup_steps=5,
        seed=7,
    )
    return TrainConfig(**{**base, **options})


@pytest.fixture(scope="module")
def trained(tiny_store, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One finished run (1 epoch) that tests copy before changing it."""
    run = tmp_path_factory.mktemp("trained") / "run"
    train(config(tiny_store, run, epochs=1), progress=False)
    return run


def copy_run(run: Path, to: Path) -> Path:
    shutil.copytree(run, to)
    return to


def edit_config(run: Path, **changes: object) -> None:
    info = json.loads((run / "config.json").read_text())
    for name, value in changes.items():
        if name.startswith("config_"):
            info["config"][name.removeprefix("config_")] = value
        else:
            info[name] = value
    (run / "config.json").write_text(json.dumps(info))


def test_a_run_config_naming_its_group_by_a_path_is_refused(trained, tmp_path: Path) -> None:
    """A run's encoder key becomes a store path (and, for `ask --store`, a group to create): a key that is a
    path is refused, naming the file and the field."""
    run = copy_run(trained, tmp_path / "run")
    edit_config(run, encoder="../../elsewhere", config_encoder="../../elsewhere")
    one_line_error(snare_feat_here("eval", run),
                   f"{run / 'config.json'}: encoder: '../../elsewhere' is not a plain name")


def test_resuming_a_sweep_writes_where_it_is_not_where_its_file_says(tiny_store, tmp_path: Path) -> None:
    sweep(config(tiny_store, tmp_path / "sweep", epochs=1), [0])
    spec = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    spec["config"]["out"] = str(tmp_path / "elsewhere")
    (tmp_path / "sweep" / "sweep.json").write_text(json.dumps(spec))
    summary = resume_sweep(tmp_path / "sweep", changes={"epochs": 2})
    assert not (tmp_path / "elsewhere").exists()
    assert [m["epoch"] for m in read_metrics(tmp_path / "sweep" / "seed-0")] == [1, 2]
    assert summary["runs"][0]["run_dir"] == str(tmp_path / "sweep" / "seed-0")


def test_a_sweep_into_runs_of_another_model_is_refused(tiny_store, tmp_path: Path) -> None:
    """`--seeds` resumes OUT/seed-N: a seed trained with other options is refused, never reported as this model."""
    out = tmp_path / "sweep"
    common = ["train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path,
              "--epochs", "1", "--batch-size", "32", "--warmup-steps", "5", "--no-progress", "--seeds", "0-0",
              "--out", out]
    assert snare_feat_here(*common, "--model", "magic", *SMALL_MAGIC_ARGS).returncode == 0
    before = {name: (out / name).read_bytes() for name in ("sweep.json", "seed-0/config.json")}
    one_line_error(snare_feat_here(*common, "--model", "match"),
                   f"{out}: holds a seed sweep with other options: model = 'magic' (now 'match')", "another --out")
    (out / "sweep.json").unlink()  # a seed trained on its own (no sweep record) is checked as well
    one_line_error(snare_feat_here(*common, "--model", "match"),
                   f"{out / 'seed-0'}: holds a run trained with other options: model = 'magic' (now 'match')")
    assert (out / "seed-0" / "config.json").read_bytes() == before["seed-0/config.json"]
    (out / "sweep.json").write_bytes(before["sweep.json"])
    again = snare_feat_here(*common, "--model", "magic", *SMALL_MAGIC_ARGS, "--epochs", "2")  # more epochs resume it
    assert again.returncode == 0, again.stderr
    assert [m["epoch"] for m in read_metrics(out / "seed-0")] == [1, 2]


def test_train_into_a_folder_that_is_not_a_run_of_ours_is_refused_and_nothing_is_touched(tiny_store,
                                                                                        tmp_path: Path) -> None:
    """A user's folder with a best.pt and a hidden file shaped like our temp names (of a dead pid): train --out
    overwrote the one and deleted the other."""
    folder = tmp_path / "theirs"
    folder.mkdir()
    (folder / "best.pt").write_bytes(b"a user's weights")
    hidden = folder / ".notes.tmp-999999999-1.txt"
    hidden.write_text("a user's notes")
    one_line_error(snare_feat_here("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                                   tiny_store.store_path, "--epochs", "1", "--no-progress", "--out", folder),
                   f"{folder}: not empty and not made by snare-feat")
    assert sorted(p.name for p in folder.iterdir()) == [".notes.tmp-999999999-1.txt", "best.pt"]
    assert (folder / "best.pt").read_bytes() == b"a user's weights" and hidden.read_text() == "a user's notes"


def test_predict_into_a_folder_is_refused_naming_it(trained, tmp_path: Path, tiny_store) -> None:
    one_line_error(snare_feat_here("predict", trained, "--annotations", tiny_store.test, "--out", tmp_path),
                   f"{tmp_path}: is a folder; the prediction file is one file")


def store_with_a_second_group(tiny_store, folder: Path) -> tuple[Path, str]:
    """A copy of the tiny store with a second group of the same sizes (the same encoder on 2 views)."""
    from snare_features.extract import ExtractConfig, run_extract
    from snare_features.sources import ViewSource

    store = folder / "features.zarr"
    shutil.copytree(tiny_store.store_path, store)
    summary = run_extract(ExtractConfig(source=ViewSource(tiny_store.screenshots, views=(6, 7)),
                                        annotations=[tiny_store.train, tiny_store.val, tiny_store.test],
                                        encoder=tiny_store.spec, store=str(store), workers=0, progress=False))
    assert summary.encoder_key != tiny_store.key
    return store, summary.encoder_key


def test_a_config_edited_to_name_another_group_is_refused_by_eval_predict_and_resume(trained, tiny_store,
                                                                                     tmp_path: Path) -> None:
    """The checkpoints record the group they were trained on; a config.json naming another group of the same
    sizes was used silently (eval scored other features, --resume trained on them)."""
    import torch

    assert torch.load(trained / "best.pt", weights_only=True)["encoder"] == tiny_store.key
    assert torch.load(trained / "last.pt", weights_only=True)["encoder"] == tiny_store.key
    store, other = store_with_a_second_group(tiny_store, tmp_path)
    run = copy_run(trained, tmp_path / "run")
    edit_config(run, store=str(store), config_store=str(store), encoder=other, config_encoder=other)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    for checkpoint, args in (("best.pt", ["eval", run]),
                             ("best.pt", ["predict", run, "--annotations", tiny_store.test, "--out",
                                          tmp_path / "preds.json"]),
                             ("last.pt", ["train", "--resume", run, "--epochs", "2", "--no-progress"])):
        one_line_error(snare_feat_here(*args), f"{run / checkpoint}: trained on encoder group {tiny_store.key}, but "
                                          f"{run / 'config.json'} names {other}")
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before
    assert not (tmp_path / "preds.json").exists()


def test_a_best_checkpoint_in_place_of_last_is_refused_on_resume(trained, tmp_path: Path) -> None:
    """best.pt holds weights only: resuming from it failed with a KeyError traceback deep in the loop."""
    run = copy_run(trained, tmp_path / "run")
    shutil.copy(run / "best.pt", run / "last.pt")
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    one_line_error(snare_feat_here("train", "--resume", run, "--epochs", "2", "--no-progress"),
                   f"{run / 'last.pt'}: holds no optimizer, scheduler, rng, best")
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


def test_a_checkpoint_whose_format_is_not_a_number_is_refused(trained, tmp_path: Path) -> None:
    """The format is compared with the model's layer change: a string there was a TypeError traceback."""
    import torch

    run = copy_run(trained, tmp_path / "run")
    state = torch.load(run / "best.pt", weights_only=True)
    torch.save({**state, "format": "2"}, run / "best.pt")
    one_line_error(snare_feat_here("eval", run), f"{run / 'best.pt'}: checkpoint format '2' is not a whole number")


def test_eval_names_the_split_as_given(trained) -> None:
    result = snare_feat_here("eval", trained)
    assert result.returncode == 0 and result.stdout.startswith("val  "), result.stdout


def test_run_directory_and_evaluation(tiny_store, tmp_path: Path) -> None:
    summary = train(config(tiny_store, tmp_path / "run"), progress=False)
    run = tmp_path / "run"
    info = json.loads((run / "config.json").read_text())
    assert info["encoder"] == tiny_store.key and info["store"] == str(tiny_store.store_path)
    assert info["config"]["epochs"] == 3 and info["config"]["optimizer"] == "adamw"
    assert info["config"]["weight_decay"] == 0.01 and info["n_parameters"] == summary["n_parameters"] > 0
    import torch  # which device and how many threads this session used (a worker of --parallel: its own share)

    assert info["sessions"][0]["threads"] == str(torch.get_num_threads()) and "visible_devices" in info["sessions"][0]
    metrics = read_metrics(run)
    assert [m["epoch"] for m in metrics] == [1, 2, 3] and metrics[-1]["step"] == 3 * 10
    for name in ("last.pt", "best.pt", "curves.png"):
        assert (run / name).stat().st_size > 0
    plot_comparison({"magic": metrics, "again": metrics}, tmp_path / "comparison.png")
    assert (tmp_path / "comparison.png").stat().st_size > 0
    best = max(metrics, key=lambda m: m["val_all"])
    assert summary["best_epoch"] == best["epoch"] and summary["best"]["all"] == best["val_all"]
    acc = evaluate(run, "val")
    assert acc == {"visual": best["val_visual"], "blind": best["val_blind"], "all": best["val_all"], "n": 126}
    preds = predict(run, tiny_store.test, tmp_path / "preds.json")
    entries = load_annotations(tiny_store.test)
    assert json.loads((tmp_path / "preds.json").read_text()) == {str(v): [dict(p, num_steps=1) for p in preds]
                                                                  for v in range(8)}
    assert [(p["annotation"], tuple(p["objects"])) for p in preds] == [
        (e.annotation, e.objects) for e in entries
    ]
    assert {p["pred_ans"] for p in preds} <= {0, 1}
    with pytest.raises(BadInputError, match="--resume"):
        train(config(tiny_store, run), progress=False)


def test_a_model_that_reads_tokens_is_refused_on_a_group_without_them(tmp_path: Path) -> None:
    """SNARE's released features (import-legacy) hold pooled sentences only: MAGiC and its ablations would train
    with every token masked, so they are refused naming the models that fit; MATCH trains on it."""
    from test_legacy import object_ids, write_frames, write_langfeat

    from snare_features.legacy import import_legacy

    ids = object_ids(12)
    texts = [f"the {c} one with {n} legs" for c in ("red", "blue", "tall") for n in range(4)]
    write_frames(tmp_path / "frames.json.gz", ids)
    write_langfeat(tmp_path / "lang.json.gz", texts)
    store = str(tmp_path / "features.zarr")
    import_legacy(store, tmp_path / "frames.json.gz", tmp_path / "lang.json.gz", "snare-release")
    entries = [{"annotation": t, "objects": [ids[i % 12], ids[(i + 5) % 12]], "ans": i % 2, "visual": i % 3 == 0}
               for i, t in enumerate(texts * 4)]
    for name in ("train", "val"):
        (tmp_path / f"{name}.json").write_text(json.dumps(entries))
    common = dict(train=str(tmp_path / "train.json"), val=str(tmp_path / "val.json"), store=store, epochs=1,
                  batch_size=16, warmup_steps=1)
    for options in ({}, {"options": {"view_context": False}}):
        with pytest.raises(BadInputError, match="no token features.*--model match or --model zero-shot"):
            train(TrainConfig(**common, out=str(tmp_path / "magic"), **options), progress=False)
    summary = train(TrainConfig(**common, out=str(tmp_path / "match"), model="match"), progress=False)
    assert summary["best"]["all"] is not None



def test_model_options_set_by_name_build_that_model_and_a_resume_keeps_them(tiny_store, tmp_path: Path) -> None:
    """`--set NAME=VALUE` sets any of the model's hyper-parameters (here a small MAGiC): the run builds that size,
    its config.json records the values, and a resume keeps them (the same value again is fine, another refused)."""
    from magic_model.models import build_model, n_parameters

    run = tmp_path / "run"
    result = snare_feat_here("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                             tiny_store.store_path, "--epochs", "1", "--batch-size", "32", "--warmup-steps", "5",
                             "--no-progress", "--out", run, *SMALL_MAGIC_ARGS)
    assert result.returncode == 0, result.stderr
    info = json.loads((run / "config.json").read_text())
    assert {name: info["config"]["options"][name] for name in SMALL_MAGIC} == SMALL_MAGIC
    group = FeatureStore(tiny_store.store_path).group()
    small = build_model("magic", image_dim=group.image_dim, text_width=group.text_width, embed_dim=group.embed_dim,
                        **SMALL_MAGIC)
    assert info["n_parameters"] == n_parameters(small) < 100_000  # the authors' size is 1.5 M
    one_line_error(snare_feat_here("train", "--resume", run, "--set", "width=128"),
                   f"{run / 'config.json'}: a resumed run keeps its options: width = 64 (given 128)")
    again = snare_feat_here("train", "--resume", run, "--set", "width=64", "--epochs", "2", "--no-progress")
    assert again.returncode == 0, again.stderr
    assert [m["epoch"] for m in read_metrics(run)] == [1, 2]


@pytest.mark.parametrize(("setting", "message"), [
    (["--set", "width"], "--set 'width': expected NAME=VALUE, e.g. --set width=128"),
    (["--set", "width=wide"], "--set 'width=wide': 'wide' is not a value; give a number, true/false or a list"),
    (["--set", "width=64", "--set", "width=32"], "--set width: given twice (64 and 32)"),
    (["--set", "epochs=3"], "--set epochs: a training option, not a model option; give --epochs"),
    (["--set", "depth=3"], "depth: not options of model 'magic' (its options: width, layers"),
    (["--set", "hidden=[64]"], "hidden: not options of model 'magic'"),
    (["--set", "width=-64"], "model option width = -64: expected a value like 256"),
    (["--set", "width=60"], "width = 60 and heads = 8: width must be a multiple of heads"),
    (["--set", "heads=0"], "model option heads = 0: expected a value like 8"),
    (["--model", "match", "--set", "hidden=[64, 0]"],
     "model option hidden = [64, 0]: expected a value like (512, 256)"),
    (["--set", "dropout=0.2", "--dropout", "0.3"], "--set dropout: that option has its own flag, given too"),
    (["--set", "view_mask=1.5"], "view_mask = 1.5: must be in [0, 1)"),
    (["--set", "width=100000000"], "MAGiC would have 1.2e+17 parameters (limit 1e+09); check width"),
    (["--model", "match", "--set", "hidden=[1000000, 1000000]"], "MATCH would have 1.0e+12 parameters"),
])
def test_a_bad_model_setting_is_one_line_before_a_run_folder_is_made(tiny_store, tmp_path: Path, setting: list[str],
                                                                      message: str) -> None:
    run = tmp_path / "run"
    one_line_error(snare_feat_here("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                                   tiny_store.store_path, "--epochs", "1", "--out", run, *setting), message)
    assert not run.exists()


# -- interrupted, refused and failing runs: Ctrl-C, non-finite input and loss, options checked up front -------
def test_ctrl_c_during_train_exits_130_and_says_how_to_resume(tiny_store, tmp_path: Path) -> None:
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [str(SNARE_FEAT), "train", "--train", str(tiny_store.train), "--val", str(tiny_store.val), "--store",
         str(tiny_store.store_path), "--epochs", "200", "--batch-size", "32", "--no-progress", "--out", str(run),
         *SMALL_MAGIC_ARGS],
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
def test_a_ctrl_c_that_a_library_swallows_or_converts_still_exits_130(tiny_store, tmp_path: Path,
                                                                            fate: str) -> None:
    run = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-c", INTERRUPTED_IMPORT, fate, "train", "--train", str(tiny_store.train), "--val",
         str(tiny_store.val), "--store", str(tiny_store.store_path), "--epochs", "30", "--batch-size", "32",
         "--no-progress", "--out", str(run), *SMALL_MAGIC_ARGS],
        capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=interruptible)
    assert result.returncode == 130, result.stderr[-2000:]
    assert result.stderr.rstrip().splitlines()[-1] == (
        f"interrupted: finished epochs are kept in {run}; continue with `snare-feat train --resume {run}`")
    assert len(read_metrics(run)) == 1 and not (run / ".lock").exists()  # stopped right after epoch 1


def copy_store(tiny_store, tmp_path: Path) -> Path:
    out = tmp_path / "features.zarr"
    shutil.copytree(tiny_store.store_path, out)
    return out


def test_nan_features_are_named_before_training(tiny_store, tmp_path: Path) -> None:
    store = copy_store(tiny_store, tmp_path)
    group = FeatureStore(store).group()
    victim = group.object_ids()[5]
    row = group.rows("object")[victim]
    zarr.open_array(f"{store}/{group.key}/image", mode="r+")[row, 2] = np.nan
    with pytest.raises(BadInputError, match=f"non-finite features.*'{victim}'"):
        train(config(tiny_store, tmp_path / "run", store=str(store)), progress=False)
    result = snare_feat_here("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", store,
                             "--epochs", "1", "--out", tmp_path / "cli-run", "--no-progress")
    one_line_error(result, "NaN/inf", victim)


def test_a_non_finite_loss_stops_training_at_that_step(tiny_store, tmp_path: Path) -> None:
    from snare_features.errors import TrainingError

    with pytest.raises(TrainingError, match=r"training loss is (nan|inf) at step \d+ \(epoch 1"):
        train(config(tiny_store, tmp_path / "run", lr=1e6, warmup_steps=0), progress=False)
    assert read_metrics(tmp_path / "run") == []  # no NaN epoch was logged or checkpointed
    result = snare_feat_here("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                             tiny_store.store_path, "--epochs", "2", "--lr", "1e6", "--warmup-steps", "0",
                             "--out", tmp_path / "cli-run", "--no-progress", *SMALL_MAGIC_ARGS)
    one_line_error(result, "training loss is", "at step")


def test_a_nan_lr_is_refused_before_a_run_folder_is_made(tiny_store, tmp_path: Path) -> None:
    result = snare_feat_here("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                             tiny_store.store_path, "--lr", "nan", "--out", tmp_path / "nan-run")
    one_line_error(result, "--lr nan")
    assert not (tmp_path / "nan-run").exists()


def test_zero_epochs_and_nonsense_sizes_are_refused_up_front(tiny_store, tmp_path: Path) -> None:
    common = ["train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path]
    for option in (["--epochs", "0"], ["--batch-size", "0"], ["--batch-size", "-5"], ["--views", "0"]):
        result = snare_feat_here(*common, *option, "--out", tmp_path / "run")
        assert result.returncode == 2 and option[0] in result.stderr, result.stderr
    with pytest.raises(BadInputError, match="at least 1 epoch"):
        train(config(tiny_store, tmp_path / "run", epochs=0), progress=False)
    assert not (tmp_path / "run").exists()


def test_missing_rows_hint_gives_the_whole_extract_command(tiny_store, tmp_path: Path) -> None:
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


def test_resume_refuses_contradicting_options_and_applies_more_epochs(trained_run, tmp_path: Path) -> None:
    run = copy_run(trained_run, tmp_path / "run")
    before = (run / "metrics.jsonl").read_text()
    one_line_error(snare_feat_here("train", "--resume", run, "--lr", "0.1", "--model", "match"),
                   "keeps its options", "lr = 0.001 (given 0.1)", "model = 'magic' (given 'match')")
    one_line_error(snare_feat_here("train", "--resume", run, "--out", tmp_path / "x"), "--out starts a new run")
    assert (run / "metrics.jsonl").read_text() == before
    result = snare_feat_here("train", "--resume", run, "--epochs", "4", "--lr", "0.001", "--no-progress", "--json")
    assert result.returncode == 0, result.stderr
    assert f"{run}: epochs 2 -> 4" in result.stderr
    assert [m["epoch"] for m in read_metrics(run)] == [1, 2, 3, 4]
    assert json.loads((run / "config.json").read_text())["config"]["epochs"] == 4
    with pytest.raises(BadInputError, match="epochs are done already"):
        resume(run, progress=False, changes={"epochs": 3})


# -- sweeps --------------------------------------------------------------------------------------------------
def test_sweep_and_compare_cope_with_a_split_without_blind_entries(tiny_store, tmp_path: Path) -> None:
    val = [e for e in json.loads(tiny_store.val.read_text()) if e["visual"]]
    visual_only = tmp_path / "visual.json"
    visual_only.write_text(json.dumps(val))
    cfg = config(tiny_store, tmp_path / "sweep", val=str(visual_only), epochs=1)
    summary = sweep(cfg, [0, 1])
    assert summary["mean"]["blind"] is None and summary["mean"]["visual"] is not None
    result = compare(tmp_path / "sweep", tmp_path / "sweep")
    assert result["welch"]["blind"]["mean_a"] is None
    assert snare_feat("compare", tmp_path / "sweep", tmp_path / "sweep").returncode == 0


def test_sweep_resume_applies_more_epochs_to_every_seed(tiny_store, tmp_path: Path) -> None:
    sweep(config(tiny_store, tmp_path / "sweep", epochs=1), [0, 1])
    result = snare_feat_here("train", "--resume", tmp_path / "sweep", "--epochs", "2", "--no-progress")
    assert result.returncode == 0, result.stderr
    for seed in (0, 1):
        assert [m["epoch"] for m in read_metrics(tmp_path / "sweep" / f"seed-{seed}")] == [1, 2]


def test_same_seed_same_metrics(tiny_store, tmp_path: Path) -> None:
    for name in ("a", "b"):
        train(config(tiny_store, tmp_path / name, epochs=2), progress=False)
    assert (tmp_path / "a/metrics.jsonl").read_text() == (tmp_path / "b/metrics.jsonl").read_text()


@pytest.mark.parametrize("model", ["magic", "match"])
def test_stop_and_resume_gives_identical_metrics(tiny_store, tmp_path: Path, model: str) -> None:
    options = dict(model=model, views=4, objects=3) if model == "magic" else dict(model=model)
    train(config(tiny_store, tmp_path / "full", **options), progress=False)
    train(config(tiny_store, tmp_path / "cut", **options), progress=False, stop_after=1)
    resume(tmp_path / "cut", progress=False, stop_after=1)
    with open(tmp_path / "cut/metrics.jsonl", "a") as f:  # an epoch logged but killed before its checkpoint
        f.write('{"epoch": 3, "val_all": 1.0}\n{"epo')
    resume(tmp_path / "cut", progress=False)
    assert (tmp_path / "full/metrics.jsonl").read_text() == (tmp_path / "cut/metrics.jsonl").read_text()


def test_sigkill_and_resume_gives_identical_metrics(tiny_store, tmp_path: Path) -> None:
    cfg = config(tiny_store, tmp_path / "killed", epochs=4)
    train(config(tiny_store, tmp_path / "full", epochs=4), progress=False)
    code = (
        f"from magic_model.train import train; from magic_model.config import TrainConfig; "
        f"train(TrainConfig(**{cfg.to_dict()!r}), progress=False)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"},
    )
    deadline = time.time() + 120
    while not read_metrics(tmp_path / "killed") and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(read_metrics(tmp_path / "killed")) < 4, "the run finished before it could be killed"
    resume(tmp_path / "killed", progress=False)
    assert (tmp_path / "full/metrics.jsonl").read_text() == (tmp_path / "killed/metrics.jsonl").read_text()


def test_zero_shot_writes_a_run_without_training(tiny_store, tmp_path: Path) -> None:
    summary = train(config(tiny_store, tmp_path / "zs", model="zero-shot", epochs=None), progress=False)
    metrics = read_metrics(tmp_path / "zs")
    assert len(metrics) == 1 and metrics[0]["train_loss"] is None and summary["n_parameters"] == 0
    assert evaluate(tmp_path / "zs")["all"] == metrics[0]["val_all"]
    resume(tmp_path / "zs", progress=False)
    assert read_metrics(tmp_path / "zs") == metrics


def test_match_uses_its_own_recipe(tiny_store, tmp_path: Path) -> None:
    cfg = config(tiny_store, tmp_path / "m", model="match", epochs=None, warmup_steps=None).resolved()
    assert (cfg.epochs, cfg.optimizer, cfg.weight_decay, cfg.warmup_steps) == (50, "adam", 0.0, 0)
    magic = config(tiny_store, tmp_path / "m", epochs=None, warmup_steps=None).resolved()
    assert (magic.epochs, magic.optimizer, magic.weight_decay, magic.warmup_steps) == (
        75,
        "adamw",
        0.01,
        10_000,
    )


def test_cli_train_eval_predict_compare(tiny_store, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cli.app import get_app

    runner = CliRunner()
    common = [
        "--train",
        str(tiny_store.train),
        "--val",
        str(tiny_store.val),
        "--store",
        str(tiny_store.store_path),
        "--epochs",
        "1",
        "--batch-size",
        "32",
        "--warmup-steps",
        "5",
        "--no-progress",
    ]

    def invoke(*args: str):
        result = runner.invoke(get_app(), list(args))
        assert result.exit_code == 0, result.output + repr(result.exception)
        return result

    invoke("train", *common, *SMALL_MAGIC_ARGS, "--seeds", "0-1", "--out", str(tmp_path / "magic"))
    invoke("train", *common, "--model", "match", "--seeds", "0-1", "--out", str(tmp_path / "match"))
    summary = json.loads((tmp_path / "magic/summary.json").read_text())
    assert [r["seed"] for r in summary["runs"]] == [0, 1] and set(summary["mean"]) == {
        "visual",
        "blind",
        "all",
    }
    run = tmp_path / "magic/seed-1"
    acc = json.loads(invoke("eval", str(run), "--split", "val", "--json").output)  # only the JSON: no human lines
    assert "val " in invoke("eval", str(run), "--split", "val").output  # the split as given (not Split.val)
    assert set(acc) == {"visual", "blind", "all", "n"} and acc["n"] == 126
    assert acc["all"] == summary["runs"][1]["best"]["all"]
    invoke("predict", str(run), "--annotations", str(tiny_store.test), "--out", str(tmp_path / "preds.json"))
    assert [len(entries) for entries in json.loads((tmp_path / "preds.json").read_text()).values()] == [100] * 8
    result = invoke("compare", str(tmp_path / "magic"), str(tmp_path / "match"), "--json")
    comparison = json.loads(result.output)
    assert set(comparison["seeds_a"]) == {"0", "1"} and set(comparison["welch"]) == {"visual", "blind", "all"}
    assert "Welch" in invoke("compare", str(tmp_path / "magic"), str(tmp_path / "match")).output
    resumed = invoke("train", "--resume", str(run), "--json").output
    assert json.loads(resumed)["best"] == summary["runs"][1]["best"]
    failed = runner.invoke(get_app(), ["eval", str(tmp_path / "nothing-here")])
    assert failed.exit_code != 0 and "not a run directory" in str(failed.exception)


def test_train_options_given_again_with_resume_become_config_changes(tmp_path: Path, monkeypatch) -> None:
    """The option-to-config rules live beside TrainConfig, callable without the CLI: flags become model options,
    paths absolute, Enums plain values, and options that are not part of a run's config are left out."""
    from cli.choices import DataOrder, ModelName
    from magic_model.config import model_options, resume_changes

    monkeypatch.chdir(tmp_path)
    assert model_options(no_view_context=True, view_mask=0.0) == {"view_context": False, "view_mask": 0.0}
    assert model_options() == {}
    given = {"store": "s.zarr", "model": ModelName.match, "no_object_context": True, "data_order": DataOrder.shuffle,
             "precision": None, "epochs": 9, "out": "elsewhere", "progress": False, "json_out": True}
    assert resume_changes(given) == {"store": str(tmp_path.resolve() / "s.zarr"), "model": "match",
                                     "object_context": False, "data_order": "shuffle", "precision": None, "epochs": 9}
    assert resume_changes({"store": "s3://bucket/f.zarr"}) == {"store": "s3://bucket/f.zarr"}


def test_curves_are_redrawn_at_most_every_half_minute_and_always_at_a_calls_first_and_last_epochs(
        tiny_store, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A redraw of curves.png cost 0.3 s an epoch, 7 s of the demo's 24 short epochs: short epochs are drawn
    together, but a call's first and last epochs always are, a stopped call's and a resumed one's included."""
    from magic_model import train as training

    drawn: list[int] = []
    real = training.plot_curves
    monkeypatch.setattr(training, "plot_curves", lambda history, *a, **k: (drawn.append(len(history)),
                                                                             real(history, *a, **k)))
    train(config(tiny_store, tmp_path / "run", epochs=4), progress=False, stop_after=3)
    assert drawn == [1, 3]  # epochs of a fraction of a second: the call's first and last
    resume(tmp_path / "run", progress=False)
    assert drawn == [1, 3, 4] and (tmp_path / "run" / "curves.png").stat().st_size > 0
    monkeypatch.setattr(training, "PLOT_EVERY", 0.0)  # epochs longer than the interval: each drawn
    train(config(tiny_store, tmp_path / "every"), progress=False)
    assert drawn == [1, 3, 4, 1, 2, 3]
