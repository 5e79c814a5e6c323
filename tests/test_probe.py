"""The probe as the stand-in encoder's acceptance instrument, on a real scaled-down demo (synth, render, warm-up,
extract): the one-sided part must be seen from the views that show it, not from the one that hides it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from magic_model.demo import DemoConfig, run_demo
from snare_features.producers.synth.probe import HIDDEN, SHOWN, format_probes, probe_store
from snare_features.store import FeatureStore

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("probe") / "demo"
    cfg = DemoConfig(out=out, objects=100, render_size=48, warmup_steps=150, pretrain_objects=0, epochs=1,
                     progress=False, say=lambda _: None)
    return run_demo(cfg)


def test_the_one_sided_part_is_seen_from_the_views_that_show_it_not_from_the_one_that_hides_it(demo: dict) -> None:
    rows = {r["probe"].split(" (")[0]: r for r in probe_store(Path(demo["benchmark"]), demo["store"],
                                                               demo["encoder_key"], texts=False)}
    shown, hidden = rows[SHOWN], rows[HIDDEN]
    assert shown["n"] == 3 * hidden["n"] > 0  # three views face the part, one has the body in front of it
    assert shown["accuracy"] > hidden["accuracy"] + 0.1, format_probes(list(rows.values()))


def test_the_stand_in_encoder_says_what_it_is_and_its_checkpoint_holds_only_the_model(demo: dict) -> None:
    """The store group records the warm-up (a stand-in, its steps, objectives and seed); the checkpoint is weights
    only (loads with weights_only=True), without the warm-up's auxiliary heads."""
    from snare_features.encoders import EncoderSpec, load_encoder

    attrs = FeatureStore(demo["store"]).group(demo["encoder_key"]).attrs
    record = attrs["encoder_training"]
    assert record["stand_in"] is True and "not CLIP" in record["note"]
    assert record["steps"] == 150 and record["seed"] == 0
    assert any("auxiliary heads" in o for o in record["objectives"])
    assert record == demo["encoder_training"]
    saved = json.loads(Path(demo["encoder_weights"]).with_suffix(".json").read_text())
    assert saved["record"] == record
    weights = torch.load(demo["encoder_weights"], weights_only=True)
    model = load_encoder(EncoderSpec(model=record["model"], pretrained="none", device="cpu")).model
    assert set(weights) == set(model.state_dict())  # no head's parameters among them
