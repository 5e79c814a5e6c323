"""Devices and precisions on the CPU (bf16 and fp16 autocast on the CPU are real): every option trains,
records where and how it ran, checkpoints are device-neutral, and a seed is still deterministic."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
from conftest import SMALL_MAGIC, SMALL_MAGIC_ARGS, snare_feat, snare_feat_here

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
                out=str(out), epochs=2, batch_size=32, warmup_steps=5, seed=5, options=SMALL_MAGIC)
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
    fp32 = train(config(tiny_store, tmp_path / "fp32", device="cpu", precision="fp32", **few), progress=False)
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
            "--epochs", "1", "--batch-size", "32", "--warmup-steps", "5", "--seeds", "0-1", *SMALL_MAGIC_ARGS]
    result = snare_feat(*args, "--parallel", "2", "--out", tmp_path / "parallel", "--no-progress", "--json",
                        warnings=True)
    assert result.returncode == 0, result.stderr
    side_by_side = json.loads(result.stdout)
    on_cpu = not torch.cuda.is_available()
    assert ("side by side" in result.stderr) == (on_cpu and threads < 2), result.stderr  # the few-cores warning
    assert [r["best"] for r in side_by_side["runs"]] == [r["best"] for r in alone["runs"]]
    for seed in (0, 1):
        assert read_metrics(tmp_path / "parallel" / f"seed-{seed}") == read_metrics(tmp_path / "alone" / f"seed-{seed}")
    refused = snare_feat_here(*args, "--parallel", "2", "--cluster", "local:2", "--out", tmp_path / "x")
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
        result = snare_feat_here(*args, "--device", device)
        assert result.returncode == 2 and forms in result.stderr, result.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "s.zarr").exists()
    with pytest.raises(BadInputError, match=f"--device '{device}': choose {forms}$"):
        config(tiny_store, tmp_path / "run", device=device).resolved()
    with pytest.raises(BadInputError, match=f"--device '{device}': choose {forms}$"):
        EncoderSpec(device=device).resolved_device()
    with pytest.raises(BadInputError, match=f"--device '{device}': choose {forms}$"):
        resolve_device(device)


def test_auto_precision_is_bf16_only_where_the_cpu_computes_bf16_natively() -> None:
    """bf16 autocast on a CPU without native bf16 (an AMD EPYC, AVX2 only) trained at 13-16 samples/s against 188
    in fp32: auto takes bf16 on a CPU only with AVX512-BF16 or AMX-BF16, read from torch's own CPU query, which
    agrees with the kernel's /proc/cpuinfo flags."""
    from snare_features import devices

    assert not devices.native_bf16({"avx2", "avx512_f", "avx512_bw", "fma"})
    assert devices.native_bf16({"avx2", "avx512_bf16"}) and devices.native_bf16({"amx_tile", "amx_bf16"})
    cpu = torch.device("cpu")
    native = devices.native_bf16(devices.cpu_flags())
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        flags = {f for line in cpuinfo.read_text().splitlines() if line.startswith("flags") for f in line.split()}
        assert native == devices.native_bf16(flags)
    assert resolve_precision("auto", cpu) == devices.auto_precision(cpu) == ("bf16" if native else "fp32")
    for explicit in ("fp32", "bf16", "fp16"):  # as given, on every CPU
        assert resolve_precision(explicit, cpu) == explicit
    with pytest.raises(BadInputError, match="--precision 'fp8': choose auto, fp32, bf16, fp16$"):
        devices.check_precision("fp8")


def test_extract_with_auto_precision_records_the_concrete_one_and_keys_the_same_group(tiny_store,
                                                                                    tmp_path: Path) -> None:
    """auto is resolved before the group is keyed and recorded: the group holds fp32 or bf16 (what this CPU runs),
    and extracting again without --precision, or with that precision named, finds the same group."""
    from conftest import TINY_CONFIG

    from snare_features import devices
    from snare_features.store import FeatureStore

    concrete = devices.auto_precision(torch.device("cpu"))
    few = tmp_path / "few.json"
    few.write_text(json.dumps(json.loads(tiny_store.val.read_text())[:3]))
    store = tmp_path / "s.zarr"
    args = ["extract", "--screenshots", tiny_store.screenshots, "--annotations", few, "--store", store,
            "--model", TINY_CONFIG, "--pretrained", "none", "--device", "cpu", "--json"]
    first = snare_feat_here(*args, "--precision", "auto")
    assert first.returncode == 0, first.stderr
    key = json.loads(first.stdout.splitlines()[-1])["encoder_key"]
    assert FeatureStore(store).group(key).attrs["precision"] == concrete
    for again in ([], ["--precision", concrete]):
        result = snare_feat_here(*args, *again)
        assert result.returncode == 0, result.stderr
        info = json.loads(result.stdout.splitlines()[-1])
        assert info["encoder_key"] == key and info["objects_encoded"] == 0 and info["objects_skipped"] > 0
    assert list(FeatureStore(store).keys()) == [key]


def test_a_run_with_auto_precision_records_the_concrete_one_and_resumes_with_auto_given(tiny_store,
                                                                                      tmp_path: Path) -> None:
    """A new run records what auto is on its device, so a resume (on any device) keeps training in it; auto
    given again with --resume, or by a sweep over the run, is no change; an explicit other precision still is."""
    from magic_model.sweep import check_same_options

    run = tmp_path / "run"
    train(config(tiny_store, run, device="cpu"), progress=False, stop_after=1)  # precision: the default, auto
    concrete = resolve_precision("auto", torch.device("cpu"))
    info = json.loads((run / "config.json").read_text())
    assert info["config"]["precision"] == concrete and info["sessions"][0]["precision"] == concrete
    check_same_options(run, config(tiny_store, run, device="cpu", precision="auto"))
    result = snare_feat_here("train", "--resume", run, "--precision", "auto", "--no-progress", "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads((run / "config.json").read_text())
    assert info["config"]["precision"] == concrete and [s["precision"] for s in info["sessions"]] == [concrete] * 2
    other = "bf16" if concrete == "fp32" else "fp32"
    with pytest.raises(BadInputError, match=f"keeps its options: precision = '{concrete}'"):
        resume(run, progress=False, changes={"precision": other})
