"""Devices and precisions on the CPU (bf16 and fp16 autocast on the CPU are real): every option trains,
records where and how it ran, checkpoints are device-neutral, and a seed is still deterministic."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
from conftest import snare_feat

from magic_model.config import TrainConfig
from magic_model.device import resolve_device, resolve_precision
from magic_model.evaluate import evaluate
from magic_model.rundir import read_metrics
from magic_model.sweep import sweep
from magic_model.train import resume, train
from snare_features.errors import BadInputError

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def config(tiny_store, out: Path, **options) -> TrainConfig:
    base = dict(train=str(tiny_store.train), val=str(tiny_store.val), store=str(tiny_store.store_path),
                out=str(out), epochs=2, batch_size=32, warmup_steps=5, seed=5)
    return TrainConfig(**{**base, **options})


def test_defaults_and_refusals() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_precision(None, torch.device("cpu")) == "fp32"
    assert resolve_precision("bf16", torch.device("cpu")) == "bf16"
    if not torch.cuda.is_available():
        with pytest.raises(BadInputError, match="no CUDA device is visible"):
            resolve_device("cuda")
        assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(BadInputError, match="--precision"):
        TrainConfig(train="t", val="v", out="o", precision="fp8").resolved()


def few_entries(tiny_store, folder: Path, **sizes: int) -> dict[str, str | int]:
    """Options for a run on the first entries of the tiny store's splits (`train=16`: 16 entries), in batches of 8:
    bf16 autocast on a CPU without native bf16 is emulated (a backward step of the tiny model at batch 32 took
    ~1.7 s on a quiet 2-core EPYC), so runs that only need to train take few, small steps."""
    options: dict[str, str | int] = {"batch_size": 8}
    for split, n in sizes.items():
        options[split] = str(folder / f"few-{split}.json")
        Path(options[split]).write_text(json.dumps(json.loads(getattr(tiny_store, split).read_text())[:n]))
    return options


def test_bf16_trains_on_cpu_deterministically(tiny_store, tmp_path: Path) -> None:
    few = few_entries(tiny_store, tmp_path, train=16, val=32)  # 2 epochs of 2 steps each
    for name in ("a", "b"):
        summary = train(config(tiny_store, tmp_path / name, precision="bf16", device="cpu", **few), progress=False)
        assert 0 <= summary["best"]["all"] <= 1
    assert (tmp_path / "a/metrics.jsonl").read_text() == (tmp_path / "b/metrics.jsonl").read_text()
    info = json.loads((tmp_path / "a/config.json").read_text())
    assert info["config"]["precision"] == "bf16"
    assert info["sessions"] == [{"device": "cpu", "precision": "bf16", "torch": torch.__version__, "from_epoch": 0,
                                 "visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
                                 "threads": str(torch.get_num_threads())}]
    state = torch.load(tmp_path / "a/last.pt", weights_only=True)
    assert all(t.device.type == "cpu" for t in state["model"].values()) and state["scaler"] is None
    fp32 = train(config(tiny_store, tmp_path / "fp32", device="cpu", **few), progress=False)
    assert read_metrics(tmp_path / "a") != read_metrics(tmp_path / "fp32")  # autocast really changed the sums
    assert abs(fp32["best"]["all"] - summary["best"]["all"]) < 0.2


def test_fp16_scales_the_loss(tiny_store, tmp_path: Path) -> None:
    """fp16 autocast on the CPU is emulated (slow): one short epoch shows the scaler at work."""
    few = few_entries(tiny_store, tmp_path, train=16, val=32)
    cfg = config(tiny_store, tmp_path / "fp16", precision="fp16", device="cpu", epochs=1, **few)
    summary = train(cfg, progress=False)
    state = torch.load(tmp_path / "fp16/last.pt", weights_only=True)
    assert state["scaler"]["scale"] > 0 and 0 <= summary["best"]["all"] <= 1
    assert json.loads((tmp_path / "fp16/config.json").read_text())["sessions"][0]["precision"] == "fp16"


def test_resume_may_move_device_but_keeps_its_precision(tiny_store, tmp_path: Path) -> None:
    run = tmp_path / "run"
    few = few_entries(tiny_store, tmp_path, train=16)  # 2 steps an epoch; all of val (126) is evaluated
    train(config(tiny_store, run, precision="bf16", **few), progress=False, stop_after=1)
    resume(run, progress=False, changes={"device": "cpu"})
    info = json.loads((run / "config.json").read_text())
    assert [s["from_epoch"] for s in info["sessions"]] == [0, 1] and info["config"]["device"] == "cpu"
    assert len(read_metrics(run)) == 2
    with pytest.raises(BadInputError, match="keeps its options: precision = 'bf16'"):
        resume(run, progress=False, changes={"precision": "fp32"})
    assert evaluate(run, device="cpu", precision="fp32")["n"] == 126


def test_parallel_seeds_equal_each_seed_alone_with_the_same_threads(tiny_store, tmp_path: Path) -> None:
    threads = max(1, (os.cpu_count() or 1) // 2)  # what each of the 2 worker processes gets
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        alone = sweep(config(tiny_store, tmp_path / "alone", epochs=1), [0, 1])
    finally:
        torch.set_num_threads(before)
    args = ["train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path,
            "--epochs", "1", "--batch-size", "32", "--warmup-steps", "5", "--seeds", "0-1"]
    result = snare_feat(*args, "--parallel", "2", "--out", tmp_path / "parallel", "--no-progress", "--json")
    assert result.returncode == 0, result.stderr
    side_by_side = json.loads(result.stdout)
    assert [r["best"] for r in side_by_side["runs"]] == [r["best"] for r in alone["runs"]]
    for seed in (0, 1):
        assert read_metrics(tmp_path / "parallel" / f"seed-{seed}") == read_metrics(tmp_path / "alone" / f"seed-{seed}")
    refused = snare_feat(*args, "--parallel", "2", "--cluster", "local:2", "--out", tmp_path / "x")
    assert refused.returncode == 1 and "not both" in refused.stderr


@pytest.mark.parametrize("device", ["mps", "gpu", "cuda:", "cuda:x", "CPU"])
def test_one_device_parser_refuses_the_same_values_everywhere_at_parse_time(tiny_store, tmp_path: Path,
                                                                            device: str) -> None:
    """`--device mps` passed the CLI's parser, then the trainer refused it with another list of choices and the
    encoder took it as it was: the CLI (train and extract), the trainer's config and the encoder now share one
    parser, and refuse at parse time with the same forms."""
    from snare_features.encoders import EncoderSpec

    forms = "auto, cpu, cuda or cuda:N"
    train_args = ["train", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path,
                  "--out", tmp_path / "run"]
    extract_args = ["extract", "--screenshots", tiny_store.screenshots, "--annotations", tiny_store.val, "--store",
                    tmp_path / "s.zarr"]
    for args in (train_args, extract_args):
        result = snare_feat(*args, "--device", device)
        assert result.returncode == 2 and forms in result.stderr, result.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "s.zarr").exists()
    with pytest.raises(BadInputError, match=f"--device '{device}': choose {forms}$"):
        config(tiny_store, tmp_path / "run", device=device).resolved()
    with pytest.raises(BadInputError, match=f"--device '{device}': choose {forms}$"):
        EncoderSpec(device=device).resolved_device()
    with pytest.raises(BadInputError, match=f"--device '{device}': choose {forms}$"):
        resolve_device(device)
