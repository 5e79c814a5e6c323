"""On a CUDA device (skipped, with the reason, where there is none): the stand-in's warm-up, training with the
tables on the GPU in bf16 and fp16, checkpoints that resume on the CPU, and extraction whose rows match the CPU's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_spec, unrendered_benchmark

from magic_model.config import TrainConfig
from magic_model.data import open_split
from magic_model.rundir import read_metrics
from magic_model.train import resume, train
from snare_features.encoders import EncoderSpec, load_encoder

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")


def config(tiny_store, out: Path, **options) -> TrainConfig:
    base = dict(train=str(tiny_store.train), val=str(tiny_store.val), store=str(tiny_store.store_path),
                out=str(out), epochs=2, batch_size=32, warmup_steps=5, seed=5, device="cuda")
    return TrainConfig(**{**base, **options})


def test_tables_live_on_the_gpu(tiny_store) -> None:
    ds = open_split(tiny_store.train, tiny_store.store_path, train=True).to(torch.device("cuda"))
    assert ds.images.device.type == "cuda" and ds.gather_device.type == "cuda"
    batch = next(ds.batches(16, epoch=1))
    assert batch.images.device.type == "cuda" and batch.labels.device.type == "cuda"


@pytest.mark.parametrize("precision", [None, "fp16"])
def test_trains_on_cuda_and_resumes_on_cpu(tiny_store, tmp_path: Path, precision: str | None) -> None:
    run = tmp_path / "run"
    train(config(tiny_store, run, precision=precision), progress=False, stop_after=1)
    info = json.loads((run / "config.json").read_text())
    assert info["sessions"][0]["device"].startswith("cuda")
    assert info["sessions"][0]["precision"] == (precision or ("bf16" if torch.cuda.is_bf16_supported() else "fp16"))
    state = torch.load(run / "last.pt", weights_only=True)
    assert all(t.device.type == "cpu" for t in state["model"].values())
    resume(run, progress=False, changes={"device": "cpu"})
    assert len(read_metrics(run)) == 2 and np.isfinite(read_metrics(run)[-1]["train_loss"])


def test_cuda_runs_repeat_their_metrics(tiny_store, tmp_path: Path) -> None:
    for name in ("a", "b"):
        train(config(tiny_store, tmp_path / name, precision="fp32"), progress=False)
    a, b = read_metrics(tmp_path / "a"), read_metrics(tmp_path / "b")
    assert [m["val_all"] for m in a] == pytest.approx([m["val_all"] for m in b], abs=0.02)


def test_cuda_encoder_rows_match_the_cpu(tiny_store) -> None:
    cpu = load_encoder(tiny_spec())
    gpu = load_encoder(EncoderSpec(**{**tiny_spec().__dict__, "device": "cuda"}))
    images = torch.rand(4, 3, 64, 64)
    np.testing.assert_allclose(gpu.encode_images(images), cpu.encode_images(images), atol=1e-4)


def test_the_stand_ins_warm_up_runs_on_cuda_and_saves_weights_the_cpu_loads(tmp_path: Path) -> None:
    """The demo passes its --device to the warm-up (80 % of the demo on a 2-core CPU): on a GPU its steps run there
    and the checkpoint is an ordinary CPU state_dict, without the heads; the record says where it ran."""
    from magic_model.demo import DEMO_CONFIG
    from snare_features.producers.warmup import WarmupConfig, contrastive_warmup, warmup_record

    bench = unrendered_benchmark(tmp_path / "bench")
    cfg = WarmupConfig(str(DEMO_CONFIG), ((bench / "screenshots", bench / "folds" / "train.json"),),
                       tmp_path / "w.pt", steps=3, truth=(bench / "objects.json",), device="cuda")
    weights = torch.load(contrastive_warmup(cfg, progress=False), weights_only=True)
    assert all(t.device.type == "cpu" for t in weights.values())
    model = load_encoder(EncoderSpec(model=str(DEMO_CONFIG), pretrained="none", device="cpu")).model
    assert set(weights) == set(model.state_dict())
    assert warmup_record(cfg)["device"].startswith("cuda")
