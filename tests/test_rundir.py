"""Run directories (magic_model/rundir.py) shared between people: a checkpoint can never run code, one process
writes a run at a time (a dead one's lock is taken over), a replaced or junk config.json is one line naming the
file, and resuming cleans up what a killed run left. Real runs of the tiny store, the real console script."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from conftest import SMALL_MAGIC_ARGS, SNARE_FEAT, one_line_error, snare_feat_here

from magic_model.rundir import CHECKPOINT_FORMAT, read_metrics
from magic_model.train import resume

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def copy_run(run: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(run, out)
    return out


class RunsCode:
    """A pickled object whose unpickling runs a shell command (what a hostile checkpoint holds)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


# -- checkpoints cannot run code ----------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["eval", "resume"])
def test_a_checkpoint_that_would_run_code_is_refused(trained_run, tmp_path: Path, command: str) -> None:
    run = copy_run(trained_run, tmp_path)
    marker = tmp_path / "code-ran"
    name = "best.pt" if command == "eval" else "last.pt"
    state = torch.load(run / name, weights_only=True)
    torch.save({**state, "model": RunsCode(marker)}, run / name)
    args = ["eval", run] if command == "eval" else ["train", "--resume", run, "--no-progress"]
    one_line_error(snare_feat_here(*args), f"{run / name}", "refused", "could run code")
    assert not marker.exists()


def test_own_checkpoints_load_with_weights_only(trained_run) -> None:
    for name in ("best.pt", "last.pt"):
        state = torch.load(trained_run / name, weights_only=True)
        assert state["format"] == CHECKPOINT_FORMAT and "model" in state
    assert snare_feat_here("eval", trained_run).returncode == 0


# -- one writer per run directory -------------------------------------------------------------------------
def test_a_second_writer_of_a_run_directory_is_refused_and_a_dead_ones_lock_taken_over(
        tiny_store, tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = ["train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path,
            "--epochs", "60", "--batch-size", "32", "--warmup-steps", "5", "--no-progress", *SMALL_MAGIC_ARGS]
    first = subprocess.Popen([str(SNARE_FEAT), *map(str, args), "--out", str(run)], stderr=subprocess.PIPE,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while not read_metrics(run) and first.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert first.poll() is None, "the first run ended before the test could race it"
    one_line_error(snare_feat_here("train", "--resume", run, "--no-progress"), str(run), f"pid {first.pid}")
    one_line_error(snare_feat_here(*args, "--out", run), str(run), f"pid {first.pid}")
    first.send_signal(signal.SIGKILL)
    first.wait()
    target = len(read_metrics(run)) + 1
    result = snare_feat_here("train", "--resume", run, "--no-progress", "--epochs", target)  # takes the stale lock over
    assert result.returncode == 0, result.stderr
    epochs = [m["epoch"] for m in read_metrics(run)]
    assert epochs == list(range(1, target + 1))  # every epoch once, none twice
    assert not (run / ".lock").exists() and not list(run.glob(".*.tmp-*"))


# -- what is read back from a run directory is untrusted ---------------------------------------------------
def test_a_replaced_or_junk_config_json_is_a_one_line_error_naming_the_file(trained_run, tmp_path: Path) -> None:
    run = copy_run(trained_run, tmp_path)
    info = json.loads((run / "config.json").read_text())
    match = {**info["config"], "model": "match", "options": {}}  # another run's config.json copied over
    (run / "config.json").write_text(json.dumps({**info, "config": match}))
    one_line_error(snare_feat_here("train", "--resume", run, "--no-progress"), "last.pt", "do not fit")
    one_line_error(snare_feat_here("eval", run), "best.pt", "do not fit")
    (run / "config.json").write_text(json.dumps({**info, "dims": {**info["dims"], "image_dim": 48}}))
    one_line_error(snare_feat_here("train", "--resume", run, "--no-progress"), "config.json",
                   "was config.json replaced")
    one_line_error(snare_feat_here("eval", run), "best.pt", "do not fit")
    (run / "config.json").write_text("[" * 100_000 + "]" * 100_000)
    one_line_error(snare_feat_here("eval", run), "config.json", "nested too deeply")
    (run / "config.json").write_text(json.dumps({"config": {"lr": "fast"}, "dims": info["dims"]}))
    one_line_error(snare_feat_here("eval", run), "config.json", "lr")


def test_resume_removes_checkpoint_temp_files_of_a_killed_run(trained_run, tmp_path: Path) -> None:
    run = copy_run(trained_run, tmp_path)
    dead = subprocess.Popen(["true"])
    dead.wait()
    leftovers = [run / f".last.pt.tmp-{dead.pid}", run / f".best.pt.tmp-{dead.pid}-140000.pt"]
    for path in leftovers:
        path.write_bytes(b"\0" * 1024)
    mine = run / f".curves.png.tmp-{os.getpid()}-1.png"  # a live process's temp file is not touched
    mine.write_bytes(b"x")
    resume(run, progress=False, changes={"epochs": 3})
    assert not any(p.exists() for p in leftovers) and mine.exists()

