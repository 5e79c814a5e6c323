"""A scaled-down `snare-feat demo`, end to end: synth -> render -> warm-up -> extract -> train -> report."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import SMALL_MAGIC, snare_feat_here

from magic_model.demo import DemoConfig, run_demo
from magic_model.rundir import read_config, read_metrics
from snare_features.store import FeatureStore
from snare_features.store.summary import verify_store

ROOT = Path(__file__).resolve().parents[1]


def test_scaled_down_demo_end_to_end_and_resumable(tmp_path, one_torch_thread):
    out = tmp_path / "demo"
    cli_run = snare_feat_here("demo", "--out", out, "--objects", "24", "--render-size", "32", "--warmup-steps", "2",
                            "--pretrain-objects", "20", "--epochs", "1")
    assert cli_run.returncode == 0, cli_run.stderr
    printed = cli_run.stdout.splitlines()
    assert any("NOT CLIP" in line or "not CLIP" in line for line in printed)
    assert "a separate corpus of 20 other synthetic objects" in cli_run.stdout
    corpus = next((out / "pretrain").iterdir()) / "screenshots"  # the views the warm-up reads, and no others
    assert {p.name.rsplit("-", 1)[1] for p in corpus.rglob("*.png")} == {f"{k}.png" for k in range(6, 14)}
    assert len(list((out / "benchmark" / "screenshots").rglob("*.png"))) == 24 * 14  # the benchmark: all 14
    report = json.loads((out / "report.json").read_text())
    assert set(report["results"]) == {"magic", "match"}
    for result in report["results"].values():
        for split in ("val", "test"):
            acc = result[split]
            assert acc["n"] > 0 and 0 <= acc["all"] <= 1
    assert (out / "curves.png").stat().st_size > 0
    store = FeatureStore(report["store"])
    assert verify_store(store) == [] and store.group(report["encoder_key"]).n_views == 8
    header = next(k for k, line in enumerate(printed) if line.split()[:4] == ["model", "split", "visual", "blind"])
    assert [line.split()[:2] for line in printed[header + 1:header + 5]] == [
        ["magic", "val"], ["magic", "test"], ["match", "val"], ["match", "test"]]
    assert printed[-1].startswith("time: ") and set(report["stage_seconds"]) == {
        "synth+render", "warm-up", "extract", "train+eval magic", "train+eval match"}

    # the same settings through the Python API: every stage finds its work done (so each option of the console
    # script reached the demo as the API's field), and report.json keeps the timings of the run that did it
    said: list[str] = []
    cfg = DemoConfig(out=out, objects=24, render_size=32, warmup_steps=2, pretrain_objects=20, epochs=1,
                     progress=False, say=said.append)
    again = run_demo(cfg)
    assert again["results"] == report["results"]
    kept = json.loads((out / "report.json").read_text())
    assert (kept["seconds"], kept["stage_seconds"]) == (report["seconds"], report["stage_seconds"])
    assert "every stage found its work done" in said[-1]

    said.clear()  # other settings: the warm-up and both runs are redone, not silently reused or resumed
    changed = run_demo(dataclasses.replace(cfg, warmup_steps=3, epochs=2))
    assert changed["encoder_key"] != report["encoder_key"]
    assert sum("training it again" in line for line in said) == 2
    for model in ("magic", "match"):
        run = out / "runs" / model
        assert [r["epoch"] for r in read_metrics(run) if "val_all" in r][-1] == 2
        assert read_config(run)["config"]["encoder"] == changed["encoder_key"]

    # the first group's weights were not replaced: its recorded encoder still builds it, identity checked
    from snare_features.encoder_record import load_group_encoder

    assert changed["encoder_weights"] != report["encoder_weights"]
    first = FeatureStore(changed["store"]).group(report["encoder_key"])
    assert load_group_encoder(first, device="cpu").spec.pretrained == report["encoder_weights"]

    probe = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "probe.py"), "--benchmark",
                            str(out / "benchmark"), "--store", changed["store"], "--encoder",
                            changed["encoder_key"], "--json",
                            str(tmp_path / "probe.json")], capture_output=True, text=True, timeout=300)
    assert probe.returncode == 0, probe.stderr  # the feature probe reads a real demo's benchmark and store
    rows = {r["probe"]: r for r in json.loads((tmp_path / "probe.json").read_text())}
    assert {"image: colour", "image pair: taller", "image view 0: side"} <= set(rows)
    assert any(name.startswith("text tokens: ") for name in rows) and "held-out acc" in probe.stdout
    assert all(r["accuracy"] is None or 0 <= r["accuracy"] <= 1 for r in rows.values())


def test_the_demo_never_removes_a_run_it_did_not_make(tiny_store, tmp_path, one_torch_thread):
    """A real run in OUT/runs/magic, trained with other settings by the user: the demo refuses, keeps it whole;
    a run the demo made is retrained (removed under its run lock, so a process writing it keeps it)."""
    import pytest

    from magic_model.config import TrainConfig
    from magic_model.demo import clear_stale_run
    from magic_model.rundir import lock_run
    from magic_model.train import train
    from snare_features.errors import BadInputError, LockedError

    def config(run, epochs):
        return TrainConfig(train=str(tiny_store.train), val=str(tiny_store.val), out=str(run),
                           store=str(tiny_store.store_path), epochs=epochs, batch_size=64, warmup_steps=5,
                           options=SMALL_MAGIC)

    users = tmp_path / "demo" / "runs" / "magic"
    train(config(users, 1), progress=False)
    files = sorted(p.name for p in users.iterdir())
    with pytest.raises(BadInputError, match=f"{users}: holds a run with other settings that the demo did not make"):
        clear_stale_run(users, config(users, 2), print)
    assert sorted(p.name for p in users.iterdir()) == files and read_metrics(users)

    demos = tmp_path / "demo" / "runs" / "match"
    clear_stale_run(demos, config(demos, 1), print)  # the demo claims its run folder, then trains it
    train(config(demos, 1), progress=False)
    with lock_run(demos), pytest.raises(LockedError):
        clear_stale_run(demos, config(demos, 2), print)
    assert read_metrics(demos)
    clear_stale_run(demos, config(demos, 2), print)
    assert [p.name for p in demos.iterdir()] == [".snare-feat.json"]


def test_demo_into_a_folder_that_is_not_ours_is_refused(tmp_path):
    from conftest import one_line_error

    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "report.json").write_text("a user's file")
    one_line_error(snare_feat_here("demo", "--out", theirs), f"{theirs}: not empty and not made by snare-feat")
    assert [p.name for p in theirs.iterdir()] == ["report.json"]


def test_the_demos_training_shows_a_line_per_epoch(tiny_store, tmp_path, capsys, one_torch_thread):
    """The demo trained each model for minutes without a word (train_one always ran silent): it now shows the
    epoch bar and one line per epoch (on stderr), as `train` does; sweeps and studies keep theirs quiet."""
    from magic_model.config import TrainConfig
    from magic_model.sweep import train_one

    cfg = TrainConfig(train=str(tiny_store.train), val=str(tiny_store.val), out=str(tmp_path / "run"),
                      store=str(tiny_store.store_path), epochs=2, batch_size=64, warmup_steps=5, device="cpu",
                      options=SMALL_MAGIC)
    train_one(cfg, progress=True)
    err = capsys.readouterr().err
    assert [line.split()[:2] for line in err.splitlines() if line.startswith("epoch ") and "val all" in line] == [
        ["epoch", "1/2"], ["epoch", "2/2"]]
    train_one(cfg)  # the default: silent (a finished run, re-read)
    assert "epoch" not in capsys.readouterr().err


def test_curves_mark_chance_and_the_best_epoch_and_zero_shot_gets_no_empty_loss_plot(tmp_path):
    """curves.png had no chance level nor the best epoch (the checkpoint eval scores), and a zero-shot run's had an
    empty loss panel beside one dot per split."""
    from PIL import Image

    from magic_model.plots import curves_figure, plot_curves

    def epoch(e, acc, loss=0.5):
        return {"epoch": e, "train_loss": loss, "val_all": acc, "val_visual": acc, "val_blind": acc}

    fig = curves_figure([epoch(1, 0.55), epoch(2, 0.7), epoch(3, 0.6), epoch(4, 0.7)], chance=0.5)
    labels = [line.get_label() for ax in fig.axes for line in ax.get_lines()]
    assert "chance (50 %)" in labels and "best epoch 2 (70.0 %)" in labels  # the first of equal bests, as kept
    zero_shot = curves_figure([epoch(0, 0.6, loss=None)], chance=1 / 3)
    assert len(zero_shot.axes) == 1 and len(zero_shot.axes[0].patches) == 3  # visual, blind, all: no empty panel
    assert "chance (33 %)" in [line.get_label() for line in zero_shot.axes[0].get_lines()]
    plot_curves([epoch(0, 0.6, loss=None)], tmp_path / "curves.png", chance=0.5)
    with Image.open(tmp_path / "curves.png") as png:
        assert png.format == "PNG" and png.width < png.height * 1.5  # the one panel, not two side by side
    import matplotlib.pyplot as plt

    plt.close("all")


def test_an_edited_model_config_file_is_another_warm_up(tmp_path: Path) -> None:
    """The warm-up checkpoint is reused only for the same settings; a config file edited in place (the demo's
    image size, say) is another model although its path is the same."""
    from magic_model.demo import warmup_settings

    config = tmp_path / "model.json"
    config.write_text('{"embed_dim": 64, "vision_cfg": {"image_size": 64}}')
    before = warmup_settings(DemoConfig(out=tmp_path / "demo", model=str(config)))
    config.write_text('{"embed_dim": 64, "vision_cfg": {"image_size": 96}}')
    after = warmup_settings(DemoConfig(out=tmp_path / "demo", model=str(config)))
    assert before != after and before["model"] == after["model"]
    assert warmup_settings(DemoConfig(out=tmp_path / "demo", model="ViT-B-32"))["model_config_sha256"] is None


def test_the_warm_ups_precision_is_part_of_its_settings_only_when_it_is_not_fp32(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The demo's --precision applies to its warm-up's image tower: a bf16 warm-up is another checkpoint, while
    an fp32 one keeps the settings (and so the cached checkpoint) it had before the warm-up had a precision;
    fp16 and None (runs recorded before auto) warm up in fp32."""
    from magic_model.demo import demo_warmup_precision, warmup_settings
    from snare_features import devices
    from snare_features.producers.warmup import BF16_TEXT, BF16_TOWER

    monkeypatch.setattr(devices, "cpu_flags", lambda: {"avx512f", "avx512_bf16"})
    auto = DemoConfig(out=tmp_path / "demo", device="cpu")
    assert demo_warmup_precision(auto) == "bf16" and warmup_settings(auto)["precision"] == "bf16"
    assert warmup_settings(auto)["image_tower"] == BF16_TOWER  # a checkpoint of the older bf16 tower is not reused
    assert warmup_settings(auto)["text_tower"] == BF16_TEXT  # nor one of the text tower over the whole context
    for precision in ("fp32", "fp16", None):
        fixed = DemoConfig(out=tmp_path / "demo", device="cpu", precision=precision)
        assert demo_warmup_precision(fixed) == "fp32" and "precision" not in warmup_settings(fixed)
    monkeypatch.setattr(devices, "cpu_flags", lambda: {"avx2"})
    assert "precision" not in warmup_settings(auto)  # auto on a CPU without native bf16: fp32
