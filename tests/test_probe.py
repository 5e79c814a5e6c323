"""The probe, the stand-in encoder's acceptance instrument: its split of the one-sided part into the views that show
it and the one that hides it, on a real scaled-down demo's store, and what it measures on features whose content is
known; and the stand-in's record."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from magic_model.demo import DEMO_CONFIG, DemoConfig, run_demo
from snare_features.devices import resolve_device
from snare_features.producers.synth.folds import make_benchmark
from snare_features.producers.synth.probe import (
    HIDDEN,
    SHOWN,
    STICKER_POOLED,
    STICKER_SHOWN,
    format_probes,
    image_probes,
    interval,
    probe_store,
    verdict,
    with_interval,
)
from snare_features.producers.synth.shapes import SIDE_HIDDEN_IN, SIDE_SHOWN_IN, sticker_visible_in
from snare_features.store import FeatureStore

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ON_THE_DEMOS_WORKER = pytest.mark.xdist_group("probe_demo")  # with --dist loadgroup: one worker, one demo
# The long test's demo: 160 objects and a corpus of 160 at 64 px (the demo's model with image_size 64), 1,000 warm-up
# steps, about 5 minutes on one thread. What it learns varies with the warm-up's seed and the CPU (floating point
# differs, so the trajectory does): the showing views read 18.3-23.1 points above the hiding one in five draws
# here, 13.6 with warm-up seed 1, 11.5 on CI's CPU; 64.6-76.2 % against a majority class of 44.9 (docs/demo.md).
# Bigger settings were no steadier: 480 objects (majority 63.9, showing views 65-69), 96 px and 1,500 steps.
LEARNED_DEMO = {"objects": 160, "render_size": 64, "warmup_steps": 1000, "pretrain_objects": 160}


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A scaled-down demo whose stand-in is warmed up for 3 steps: real synth, render, warm-up and extract, for the
    tests that check what the demo writes and records, not what its encoder learned (seconds, not minutes)."""
    torch.set_num_threads(1)
    cfg = DemoConfig(out=tmp_path_factory.mktemp("probe") / "demo", objects=40, render_size=32, warmup_steps=3,
                     pretrain_objects=0, epochs=1, synth_workers=1, progress=False, say=lambda _: None)
    return run_demo(cfg)


@pytest.fixture(scope="module")
def learned_demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """LEARNED_DEMO: a scaled-down demo whose stand-in is warmed up long enough to see the one-sided part."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("learned")
    config = json.loads(DEMO_CONFIG.read_text())
    config["vision_cfg"]["image_size"] = LEARNED_DEMO["render_size"]
    (root / "demo-clip.json").write_text(json.dumps(config))
    cfg = DemoConfig(out=root / "demo", model=str(root / "demo-clip.json"), epochs=1, synth_workers=1,
                     progress=False, say=lambda _: None, **LEARNED_DEMO)
    return run_demo(cfg)


def by_name(rows: list[dict]) -> dict[str, dict]:
    return {r["probe"].split(" (")[0]: r for r in rows}


@pytest.fixture(scope="module")
def demo_rows(demo: dict) -> dict[str, dict]:
    """The image probes of the demo's store, by row name (fitted once for the tests that read them)."""
    return by_name(probe_store(Path(demo["benchmark"]), demo["store"], demo["encoder_key"], texts=False))


@pytest.fixture(scope="module")
def learned_rows(learned_demo: dict) -> dict[str, dict]:
    """The image probes of the learned demo's store, by row name."""
    return by_name(probe_store(Path(learned_demo["benchmark"]), learned_demo["store"], learned_demo["encoder_key"],
                               texts=False))


@ON_THE_DEMOS_WORKER
def test_the_probe_of_a_demo_store_splits_the_one_sided_part_by_the_views_that_show_it(demo_rows: dict) -> None:
    rows = demo_rows
    shown, hidden = rows[SHOWN], rows[HIDDEN]
    held_out = rows["image: side"]["n"]
    assert shown["n"] == len(SIDE_SHOWN_IN) * held_out and hidden["n"] == len(SIDE_HIDDEN_IN) * held_out > 0
    assert {f"image view {k}: side" for k in range(8)} <= set(rows)
    assert all(r["accuracy"] is None or 0 <= r["accuracy"] <= 1 for r in rows.values())


@pytest.mark.long
@ON_THE_DEMOS_WORKER
def test_a_warmed_up_stand_in_sees_the_one_sided_part_better_from_the_views_that_show_it(learned_rows: dict) -> None:
    """The paper's view context needs a part that some views show and others hide: on a real scaled-down demo (synth,
    render, warm-up, extract), the probe reads the one-sided part from the views that face it well above what it reads
    from the view that hides it, which stays near chance. Marked long: `make test` leaves it out (its gap varies
    with the CPU, LEARNED_DEMO), `make test-long` runs it."""
    rows = learned_rows
    shown, hidden = rows[SHOWN], rows[HIDDEN]
    table = format_probes(list(rows.values()))
    assert shown["accuracy"] >= hidden["accuracy"] + 0.08, table
    assert shown["accuracy"] >= shown["majority"] + 0.15, table  # learned, not the train split's most common class
    assert hidden["accuracy"] <= 0.65, table


def noise_features() -> tuple[dict[str, dict], list[str], list[int], np.ndarray]:
    """The default benchmark's object records, their ids, SNARE's 8 ring views and noise features (objects x views x
    6) for a test to write what it knows into."""
    objects, _ = make_benchmark(320, seed=0)
    records = {o.object_id: {"split": o.split, "family": o.family, **vars(o.attrs)} for o in objects}
    ids = list(records)
    views = list(range(6, 14))
    return records, ids, views, np.random.default_rng(0).standard_normal((len(ids), len(views), 6))


def test_the_probe_sees_a_part_from_the_views_that_show_it_and_chance_from_the_one_that_hides_it() -> None:
    """Features of the default benchmark's objects that carry the one-sided part exactly where the generator says a
    view shows it (plus noise): the probe reads it from those views and is at chance from the view that hides it."""
    records, ids, views, features = noise_features()
    side = np.array([records[i]["side"] for i in ids], dtype=float)
    for k, v in enumerate(views):
        if v in SIDE_SHOWN_IN:
            features[:, k, 0] += 4 * side
    rows = by_name(image_probes(records, features, ids, views))
    assert rows[SHOWN]["accuracy"] >= 0.95, format_probes(list(rows.values()))
    assert rows[HIDDEN]["accuracy"] <= 0.65, format_probes(list(rows.values()))
    assert rows[SHOWN]["accuracy"] > rows[HIDDEN]["accuracy"] + 0.3


def test_the_stickers_side_is_read_from_the_views_of_the_part_and_not_from_the_views_averaged() -> None:
    """Features that carry the one-sided part and the sticker exactly where the generator says a view shows them:
    the views of the part tell whether the sticker is beside it, the mean of the views cannot (either face is seen
    from three views), which is why the sticker's pairs need a model that reads views, not their mean."""
    records, ids, views, features = noise_features()
    for n, i in enumerate(ids):
        facing, _ = sticker_visible_in(records[i]["sticker"])
        for k, v in enumerate(views):
            features[n, k, 0] += 4 * (records[i]["side"] and v in SIDE_SHOWN_IN)
            features[n, k, 1] += 4 * (v in facing)
    rows = by_name(image_probes(records, features, ids, views))
    table = format_probes(list(rows.values()))
    assert rows[STICKER_SHOWN]["accuracy"] >= 0.95 and rows[STICKER_POOLED]["accuracy"] <= 0.65, table
    held_families = {r["family"] for r in records.values() if r["split"] != "train" and r["side"]}
    assert rows[STICKER_POOLED]["n"] == 2 * len(held_families)  # one pair per family, both orders


def test_the_exact_count_is_split_by_whether_the_probes_train_objects_hold_the_category() -> None:
    """Features that carry the count in channels of each category's own (one per count): the probe reads it for
    the held-out objects of categories it was fitted on and not for the unseen category's, whose channels it never
    saw."""
    objects, _ = make_benchmark(320, seed=0)
    records = {o.object_id: {"split": o.split, "family": o.family, **vars(o.attrs)} for o in objects}
    ids = list(records)
    channels = sorted({(r["category"], r["count"]) for r in records.values()})
    rng = np.random.default_rng(0)
    features = 0.05 * rng.standard_normal((len(ids), 8, len(channels)))
    for n, i in enumerate(ids):
        features[n, :, channels.index((records[i]["category"], records[i]["count"]))] += 1.0
    rows = by_name(image_probes(records, features, ids))
    seen, unseen = rows["image: count, categories in train"], rows["image: count, categories not in train"]
    table = format_probes(list(rows.values()))
    assert seen["n"] + unseen["n"] == rows["image: count"]["n"] and unseen["n"] > 0, table
    # the unseen category's held-out objects are a few families, mostly of one count: reading nothing of its
    # channel gives about their majority rate, reading it would give about the seen categories' 95+
    assert seen["accuracy"] >= 0.95 and unseen["accuracy"] <= unseen["majority"] + 0.1 < seen["accuracy"], table


def test_every_row_carries_a_wilson_interval_over_its_independent_units_and_thresholds_say_if_it_settles_them(
        ) -> None:
    """One run on 96 held-out objects cannot tell 80 % from 85 %: rows carry scipy's Wilson interval (widened where a
    probe misreads whole families: the next test) over their independent units (objects; pairs, not their two
    orders; for a summary over views, the objects of one view), and a threshold's verdict says when the interval
    holds it."""
    from scipy.stats import binomtest

    records, ids, views, features = noise_features()
    side = np.array([records[i]["side"] for i in ids], dtype=float)
    features[:, :, 0] += 4 * side[:, None]
    rows = by_name(image_probes(records, features, ids, views))
    held = sum(r["split"] != "train" for r in records.values())
    for name in ("image: side", "image: colour", SHOWN, HIDDEN):
        assert rows[name]["units"] == held, name  # a summary over 3 views is not 3x the objects
    assert rows[SHOWN]["n"] == len(SIDE_SHOWN_IN) * held
    assert rows["image pair: taller"]["units"] == rows["image pair: taller"]["n"] // 2  # both orders of a pair
    assert rows[STICKER_POOLED]["units"] == rows[STICKER_POOLED]["n"] // 2
    side_row = rows["image: side"]
    expected = binomtest(round(side_row["accuracy"] * held), held).proportion_ci(0.95, method="wilson")
    assert side_row["ci"] == pytest.approx([expected.low, expected.high])
    assert side_row["ci"][0] < side_row["accuracy"] < side_row["ci"][1] or side_row["accuracy"] == 1.0
    # verdicts against the stand-in's thresholds (colour >= 95, one-sided part >= 80, hidden view <= 65)
    colour = {"probe": "image: colour", "accuracy": 1.0, "ci": list(interval(1.0, 96))}
    assert verdict(colour) == "met"  # 96 of 96: the interval's low end is above 95 %
    assert verdict(colour | {"accuracy": 0.93, "ci": list(interval(0.93, 96))}) == "not met (not settled)"
    assert verdict(colour | {"accuracy": 0.8, "ci": list(interval(0.8, 96))}) == "not met"
    assert verdict({"probe": "image: side", "accuracy": 0.81, "ci": list(interval(0.81, 96))}) == "met (not settled)"
    assert verdict({"probe": f"{HIDDEN} (view 6)", "accuracy": 0.45, "ci": list(interval(0.45, 96))}) == "met"
    assert verdict({"probe": "image: count, categories in train", "accuracy": 0.5, "ci": None}) == ""
    assert "met" in format_probes(list(rows.values())) and "95 % CI" in format_probes(list(rows.values()))


def test_an_interval_widens_where_a_probe_misreads_whole_families() -> None:
    """A family's objects share most attributes, so a probe's misses come by families (on the default demo the
    one-sided part's read 0-5 of a family's 7): the interval is the Wilson one over objects widened to scipy's
    bootstrap over the held-out families, which is what 14 families, not 96 objects, can settle."""
    from scipy.stats import bootstrap

    def by_family(hits: list[int]) -> dict:
        return with_interval({"probe": "image: part", "accuracy": sum(hits) / (7 * len(hits))}, 7 * len(hits),
                             {"hits": hits, "n": [7] * len(hits)})

    clustered = by_family([7] * 13 + [0])  # one family misread whole: 91 of 98
    spread = by_family([6] * 7 + [7] * 7)  # the same 7 misses, one in each of 7 families: 91 of 98
    wilson = interval(91 / 98, 98)
    assert spread["ci"][0] == pytest.approx(wilson[0])  # families alike: the bootstrap's low end is above Wilson's
    assert verdict(spread) == "met"  # part >= 85: Wilson's 86-96 settles it
    assert clustered["ci"][0] < 0.8 < wilson[0] and clustered["ci"][1] >= wilson[1]
    assert verdict(clustered) == "met (not settled)"
    expected = bootstrap((np.array([7] * 13 + [0]), np.full(14, 7)), lambda h, k, axis=-1: h.sum(axis) / k.sum(axis),
                         paired=True, vectorized=True, n_resamples=4000, method="percentile",
                         rng=np.random.default_rng(0)).confidence_interval
    assert clustered["ci"][0] == pytest.approx(expected.low)
    # the probes' rows carry their families' hits; a summary over views sums them over its views
    records, ids, views, features = noise_features()
    rows = by_name(image_probes(records, features, ids, views))
    held = [i for i in ids if records[i]["split"] != "train"]
    assert sum(rows["image: side"]["families"]["n"]) == len(held)
    assert len(rows["image: side"]["families"]["n"]) == len({records[i]["family"] for i in held})
    assert sum(rows[SHOWN]["families"]["n"]) == len(SIDE_SHOWN_IN) * len(held)
    assert sum(rows[SHOWN]["families"]["hits"]) == round(rows[SHOWN]["accuracy"] * rows[SHOWN]["n"])


@ON_THE_DEMOS_WORKER
def test_the_stand_in_encoder_says_what_it_is_and_its_checkpoint_holds_only_the_model(demo: dict) -> None:
    """The store group records the warm-up (a stand-in, its steps, objectives and seed), as does the file beside
    its checkpoint; the checkpoint is weights only (loads with weights_only=True), without the auxiliary heads."""
    from snare_features.encoders import EncoderSpec, load_encoder

    attrs = FeatureStore(demo["store"]).group(demo["encoder_key"]).attrs
    record = attrs["encoder_training"]
    assert record["stand_in"] is True and "not CLIP" in record["note"]
    assert record["steps"] == 3 and record["seed"] == 0
    assert record["device"] == str(resolve_device("auto"))  # the demo's --device, made concrete
    assert any("auxiliary heads" in o for o in record["objectives"])
    assert record == demo["encoder_training"]
    saved = json.loads(Path(demo["encoder_weights"]).with_suffix(".json").read_text())
    assert saved["record"] == record
    weights = torch.load(demo["encoder_weights"], weights_only=True)
    model = load_encoder(EncoderSpec(model=record["model"], pretrained="none", device="cpu")).model
    assert set(weights) == set(model.state_dict())  # no head's parameters among them


@ON_THE_DEMOS_WORKER
def test_the_warm_up_can_regress_every_objects_count_from_every_view_and_records_whether_it_did(demo: dict) -> None:
    """Besides the count's classes, the warm-up can regress the count with one linear unit (one direction for every
    category, so a probe can read an unseen category's count): its targets are the object's count from every view,
    none for an object without ground truth; the encoder's record says whether it was used."""
    from snare_features.producers.warmup import COUNT_VALUE, IGNORE, WarmupConfig, head_targets, objectives

    truth = {"a": {"category": "mug", "colour": "red", "part": True, "side": False, "count": 3, "sticker": 1},
             "b": {"category": "bed", "colour": "blue", "part": False, "side": True, "count": 1, "sticker": -1}}
    objects = [(Path("shots"), "a"), (Path("shots"), "b"), (Path("shots"), "unknown")]
    targets, sizes = head_targets(objects, truth, tuple(range(6, 14)))
    assert sizes[COUNT_VALUE] == 1
    assert targets[COUNT_VALUE].tolist() == [[3] * 8, [1] * 8, [IGNORE] * 8]
    assert demo["encoder_training"]["count_scalar"] is True  # the demo's default (docs/demo.md: measured)
    assert any(f"{COUNT_VALUE} x0.3" in o for o in demo["encoder_training"]["objectives"])
    plain = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),), count_weight=0)
    assert not any(COUNT_VALUE in o for o in objectives(plain))


def test_the_warm_ups_size_targets_are_log_height_and_width_standardised_within_the_category() -> None:
    """The proportions head regresses what a family's size variant changes: log height and log width, standardised
    over the category's known objects (so two categories' scales do not mix); an object without ground truth, or
    with a size that is not a positive number (read from disk), has none. Off by default; the record says so."""
    from snare_features.producers.warmup import SIZE_VALUE, WarmupConfig, objectives, size_targets, warmup_record

    rec = {"colour": "red", "part": True, "side": False, "count": 3, "sticker": 1}
    truth = {"short": rec | {"category": "mug", "height": 1.0, "width": 2.0},
             "tall": rec | {"category": "mug", "height": 4.0, "width": 2.0},
             "bed": rec | {"category": "bed", "height": 9.0, "width": 3.0},
             "bad": rec | {"category": "bed", "height": "9", "width": 3.0},
             "infinite": rec | {"category": "bed", "height": float("inf"), "width": 3.0}}
    objects = [(Path("shots"), o) for o in (*truth, "unknown")]
    out = size_targets(objects, truth)
    assert torch.allclose(out[:2, 0], torch.tensor([-1.0, 1.0]), atol=1e-4)  # log heights 0 and log 4, z-scored
    assert torch.allclose(out[:3, 1], torch.zeros(3), atol=1e-4)  # one width per category: no direction to learn
    assert out[2, 0].abs() < 1e-4 and out[3:].isnan().all()  # a category of one known object; none for the rest
    default = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),))
    on = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),), size_weight=0.3)
    off = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),), size_weight=0.0)
    assert default.size_weight == 1.0 and any(SIZE_VALUE in o for o in objectives(default))  # stand-in v10
    assert not any(SIZE_VALUE in o for o in objectives(off))
    assert any(f"{SIZE_VALUE} x0.3" in o for o in objectives(on)) and warmup_record(on)["size_weight"] == 0.3


def test_the_warm_up_can_teach_the_one_sided_part_in_view_from_every_view_its_category_shows_it_from() -> None:
    """With side_where_seen, the visibility head's "in view" targets are the category's SIDE_SEEN_IN (a bed's
    profile views 6 and 10 too, a sofa's 7-9 only), the other views of an object with the part have none, and an
    object without it is "not in view" from everywhere; without it, every category's are the shared views 7-9."""
    from snare_features.producers.synth.shapes import SIDE_SEEN_IN
    from snare_features.producers.warmup import IGNORE, WarmupConfig, head_targets, objectives

    truth = {"bed": {"category": "bed", "colour": "red", "part": True, "side": True, "count": 3, "sticker": 1},
             "sofa": {"category": "sofa", "colour": "blue", "part": False, "side": True, "count": 1, "sticker": 1},
             "none": {"category": "bed", "colour": "blue", "part": False, "side": False, "count": 1, "sticker": -1}}
    views = tuple(range(6, 14))
    objects = [(Path("shots"), o) for o in truth]
    seen, _ = head_targets(objects, truth, views, side_where_seen=True)
    shared, _ = head_targets(objects, truth, views)
    for k, category in enumerate(("bed", "sofa")):
        assert seen["side_visible"][k].tolist() == [1 if v in SIDE_SEEN_IN[category] else IGNORE for v in views]
        assert shared["side_visible"][k].tolist() == [1 if v in SIDE_SHOWN_IN else IGNORE for v in views]
    assert SIDE_SEEN_IN["bed"] != SIDE_SHOWN_IN == SIDE_SEEN_IN["sofa"]
    assert (seen["side_visible"][2] == 0).all() and (shared["side_visible"][2] == 0).all()
    on = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),), side_where_seen=True)
    assert any("every view its category shows it from" in o for o in objectives(on))
    assert not any("every view its category" in o for o in objectives(WarmupConfig("m", (), Path("w.pt"))))


@ON_THE_DEMOS_WORKER
def test_the_warm_up_teaches_the_count_only_from_the_views_that_show_it(demo: dict) -> None:
    """From behind a bed its headboard hides the pillows: the count's heads get no target from the views that do not
    show the count (COUNT_SHOWN_IN), and a count description is paired with a view that shows it; the record says
    so."""
    from snare_features.producers.synth.shapes import COUNT_SHOWN_IN
    from snare_features.producers.warmup import COUNT_VALUE, IGNORE, WarmupConfig, count_view_choices, head_targets

    truth = {"a": {"category": "mug", "colour": "red", "part": True, "side": False, "count": 3, "sticker": 1},
             "b": {"category": "bed", "colour": "blue", "part": False, "side": True, "count": 1, "sticker": -1}}
    views = tuple(range(6, 14))
    objects = [(Path("shots"), "a"), (Path("shots"), "b")]
    targets, _ = head_targets(objects, truth, views, count_where_visible=True)
    bed = [v in COUNT_SHOWN_IN["bed"] for v in views]
    assert 0 < sum(bed) < len(views)
    assert targets[COUNT_VALUE][1].tolist() == [1 if shown else IGNORE for shown in bed]
    assert (targets["count"][1] != IGNORE).tolist() == bed
    assert (targets[COUNT_VALUE][0] == 3).all()  # a mug's bands show from every view
    everywhere, _ = head_targets(objects, truth, views)
    assert (everywhere[COUNT_VALUE][1] == 1).all()
    cfg = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),))
    choices = count_view_choices(["count", "colour", "count-compare", "count"],
                                 [(Path("s"), "b"), (Path("s"), "b"), (Path("s"), "a"), (Path("s"), "unknown")],
                                 truth, cfg)
    assert choices == {0: [k for k, shown in enumerate(bed) if shown], 2: list(range(8))}
    assert demo["encoder_training"]["count_where_visible"] is True
    assert any("views that show it" in o for o in demo["encoder_training"]["objectives"])


def short_warmup(bench: Path, out: Path, steps: int, **options: Any) -> dict[str, torch.Tensor]:
    """The demo's warm-up (with ``options`` of WarmupConfig) for a few steps on an unrendered benchmark's train
    split; the saved weights."""
    from snare_features.producers.warmup import WarmupConfig, contrastive_warmup

    cfg = WarmupConfig(str(DEMO_CONFIG), ((bench / "screenshots", bench / "folds" / "train.json"),), out,
                       steps=steps, truth=(bench / "objects.json",), **options)
    return torch.load(contrastive_warmup(cfg, progress=False), weights_only=True)


def test_the_same_warm_up_gives_the_same_encoder_whatever_torchs_global_generator_holds(tmp_path: Path) -> None:
    """The encoder's record names the warm-up's seed, so the same settings must give the same weights: torch seeds
    its global generator at random in every process, and the auxiliary heads were once drawn from it before the
    warm-up seeded it, so two runs of the same settings trained two encoders."""
    from conftest import unrendered_benchmark

    bench = unrendered_benchmark(tmp_path / "bench")
    weights = []
    for run in range(2):
        torch.seed()  # what a new process starts with: a random state
        weights.append(short_warmup(bench, tmp_path / f"w{run}.pt", steps=2))
    assert [n for n in weights[0] if not torch.equal(weights[0][n], weights[1][n])] == []


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_warm_ups_shares_give_the_same_encoder_in_threads_as_one_after_the_other(
        tmp_path: Path, precision: str) -> None:
    """The warm-up steps its batch in two shares on two replicas (producers/replicas.py): with two torch threads
    they run in two threads of one torch thread each, with one torch thread one after the other. The math is the
    same, and so are the kernels (one thread each), so the weights are too, in fp32 and in bf16."""
    from conftest import unrendered_benchmark

    bench = unrendered_benchmark(tmp_path / "bench")
    weights, after = [], []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            weights.append(short_warmup(bench, tmp_path / f"w{threads}.pt", steps=3, precision=precision))
            after.append(torch.get_num_threads())
    finally:
        torch.set_num_threads(1)  # the module's (one_torch_thread)
    assert after == [1, 2]  # the replicas' threads gave back what they took
    assert [n for n in weights[0] if not torch.equal(weights[0][n], weights[1][n])] == []
    assert any(n.endswith("running_mean") for n in weights[0])  # the averaged statistics are compared too


def test_the_warm_up_can_draw_chosen_kinds_more_often_and_weigh_the_one_sided_parts_head() -> None:
    """Kind weights make a description's chance of being drawn proportional to its kind's weight (the others 1);
    a non-positive weight is refused; both options are in the encoder's record. Kinds are drawn uniformly by default,
    the one-sided part's visibility head weighs 3 and the part-present head 2 (stand-in v9)."""
    from snare_features.errors import BadInputError
    from snare_features.producers.warmup import WarmupConfig, draw_weights, objectives, warmup_record

    kinds = ["side", "colour", None, "side", "sticker"]
    p = draw_weights(kinds, (("side", 3.0), ("sticker", 2.0)))
    assert p is not None and np.allclose(p, np.array([3, 1, 1, 3, 2]) / 10)
    assert draw_weights(kinds, ()) is None
    with pytest.raises(BadInputError, match="positive"):
        draw_weights(kinds, (("side", 0.0),))
    rng = np.random.default_rng(0)
    drawn = np.concatenate([rng.choice(len(kinds), size=2, replace=False, p=p) for _ in range(2000)])
    assert (drawn == 0).mean() > (drawn == 1).mean() * 1.5  # without replacement: more often, not exactly 3x
    on = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),), side_head_weight=3.0,
                      kind_weights=(("side", 2.0),), part_head_weight=2.0)
    assert any("visibility head x3.0" in o for o in objectives(on))
    assert any("part-present head x2.0" in o for o in objectives(on)) and warmup_record(on)["part_head_weight"] == 2.0
    assert any("side x2.0" in o for o in objectives(on))
    assert warmup_record(on)["kind_weights"] == [["side", 2.0]] and warmup_record(on)["side_head_weight"] == 3.0
    plain = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),), side_head_weight=1.0,
                         part_head_weight=1.0)
    assert not any("visibility head x" in o or "drawn by kind" in o or "part-present head" in o
                   for o in objectives(plain))
    default = WarmupConfig("m", (), Path("w.pt"), truth=(Path("objects.json"),))
    assert default.side_head_weight == 3.0 and not default.kind_weights  # since stand-in v8 (docs/demo.md: measured)
    assert default.part_head_weight == 2.0  # stand-in v9 (docs/demo.md: measured on seeds 0-2 and at width 16)


def test_the_heads_weights_and_the_kind_weights_reach_the_warm_ups_steps(tmp_path: Path) -> None:
    """Both options change what the warm-up trains (the same seed otherwise): the head's weight scales its loss,
    the kinds' weights change which descriptions a step draws."""
    from conftest import unrendered_benchmark

    bench = unrendered_benchmark(tmp_path / "bench")
    assert (bench / "folds" / "kinds.json").is_file()  # what the kinds' weights read

    def differ(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
        return any(not torch.equal(a[n], b[n]) for n in a)

    base = short_warmup(bench, tmp_path / "base.pt", steps=2)
    assert differ(base, short_warmup(bench, tmp_path / "head.pt", steps=2, side_head_weight=1.0))
    assert differ(base, short_warmup(bench, tmp_path / "part.pt", steps=2, part_head_weight=1.0))
    assert differ(base, short_warmup(bench, tmp_path / "size.pt", steps=2, size_weight=0.0))
    assert differ(base, short_warmup(bench, tmp_path / "kinds.pt", steps=2, kind_weights=(("side", 5.0),)))


def test_the_warm_ups_compact_token_table_trains_the_same_encoder_to_the_bit(tmp_path: Path) -> None:
    """On a CPU the warm-up trains a token table of the rows its descriptions use and puts the full table back
    (producers/vocabulary.py): the saved weights must equal those of the full table's training, the rows no
    description uses included, which AdamW only decayed (so they moved from their random init)."""
    from conftest import unrendered_benchmark

    from snare_features.encoders import EncoderSpec, load_encoder

    bench = unrendered_benchmark(tmp_path / "bench")
    full = short_warmup(bench, tmp_path / "full.pt", steps=3, compact_vocabulary=False)
    compact = short_warmup(bench, tmp_path / "compact.pt", steps=3)
    assert [n for n in full if not torch.equal(full[n], compact[n])] == []
    init = load_encoder(EncoderSpec(model=str(DEMO_CONFIG), pretrained="none")).model.token_embedding.weight
    moved = (compact["token_embedding.weight"] != init).any(1)
    assert moved.sum() > 1000  # every row decayed, not only the few hundred the descriptions use


def test_the_compact_token_table_keeps_the_text_towers_output_and_knows_where_it_applies() -> None:
    """Token ids map to their rank among the used ids, an order-keeping map, so argmax pooling (the end-of-text
    token has the highest id) reads the same position and the text embedding is the same; a tower that pools at a
    named end-of-text id would need that id mapped too, so the table is left whole there."""
    from snare_features.encoders import EncoderSpec, load_encoder
    from snare_features.producers.vocabulary import CompactVocabulary

    encoder = load_encoder(EncoderSpec(model=str(DEMO_CONFIG), pretrained="none"))
    model = encoder.model.eval()
    tokens = encoder.tokenizer(["a red mug with a handle", "the taller of the two lamps", "three legs"])
    with torch.no_grad():
        before = model.encode_text(tokens)
        assert CompactVocabulary.applies(model)
        vocabulary = CompactVocabulary(model, tokens)
        assert model.token_embedding.num_embeddings == len(torch.unique(tokens)) < 30
        assert torch.equal(model.encode_text(vocabulary.remap(tokens)), before)
        vocabulary.restore([], weight_decay=0.1)
        assert model.token_embedding.num_embeddings == 49408 and torch.equal(model.encode_text(tokens), before)
    model.text_pool_type = "eos"
    assert not CompactVocabulary.applies(model)


def test_the_warm_ups_precision_is_resolved_for_its_device_recorded_and_trains_the_image_tower_in_bf16(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The warm-up's image tower can run under bf16 autocast (auto: where the CPU computes bf16 natively, as
    training's --precision auto): the record names the concrete precision, fp16 (which would need loss scaling) is
    refused, and a bf16 warm-up saves fp32 weights that differ from the fp32 warm-up's."""
    from conftest import unrendered_benchmark

    from snare_features import devices
    from snare_features.errors import BadInputError
    from snare_features.producers.warmup import WarmupConfig, warmup_precision, warmup_record

    monkeypatch.setattr(devices, "cpu_flags", lambda: {"avx2"})
    assert warmup_precision("auto", "cpu") == "fp32" and warmup_precision("bf16", "cpu") == "bf16"
    monkeypatch.setattr(devices, "cpu_flags", lambda: {"avx512f", "avx512_bf16"})
    assert warmup_precision("auto", "cpu") == "bf16" and warmup_precision("fp32", "cpu") == "fp32"
    with pytest.raises(BadInputError, match="fp16"):
        warmup_precision("fp16", "cpu")
    bf16_record = warmup_record(WarmupConfig("m", (), Path("w.pt"), precision="auto"))
    assert bf16_record["precision"] == "bf16" and "first token in fp32" in bf16_record["image_tower"]
    assert "up to the longest one's end of text" in bf16_record["text_tower"]
    fp32_record = warmup_record(WarmupConfig("m", (), Path("w.pt")))  # the default
    assert fp32_record["precision"] == "fp32" and fp32_record["image_tower"] == "open_clip's forward in fp32"
    assert fp32_record["text_tower"] == "open_clip's forward in fp32 over the whole context"
    bench = unrendered_benchmark(tmp_path / "bench")
    fp32 = short_warmup(bench, tmp_path / "fp32.pt", steps=2)
    bf16 = short_warmup(bench, tmp_path / "bf16.pt", steps=2, precision="bf16")
    assert all(t.dtype == fp32[n].dtype for n, t in bf16.items())
    assert not torch.equal(fp32["visual.conv1.weight"], bf16["visual.conv1.weight"])


def test_the_warm_ups_first_token_attention_pool_is_open_clips_pool_in_output_and_gradients() -> None:
    """The warm-up's image tower computes open_clip's attention pool for the one token it returns, keys and values
    folded into its query (producers/pooling.py): the same image embedding and the same gradients as open_clip's
    module, except for the key bias, which softmax cancels (open_clip's gets a gradient of rounding noise only)."""
    from conftest import TINY_CONFIG

    from snare_features.encoders import EncoderSpec, load_encoder
    from snare_features.producers import pooling

    model = load_encoder(EncoderSpec(model=str(DEMO_CONFIG), pretrained="none")).model.train()
    assert pooling.applies(model)
    views = torch.rand(6, 3, 96, 96, generator=torch.Generator().manual_seed(0))
    grads = []
    for encode in (lambda v: model.encode_image(v), lambda v: pooling.encode_views(model, v)):
        model.zero_grad()
        image = encode(views)
        (image * torch.linspace(-1, 1, image.shape[1])).sum().backward()
        grads.append((image.detach(), {n: torch.zeros_like(p) if p.grad is None else p.grad.clone()
                                     for n, p in model.visual.named_parameters()}))
    (ours, ours_grad), (theirs, theirs_grad) = grads[1], grads[0]
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-5)
    assert ours_grad["attnpool.k_proj.bias"].abs().max() == 0 and theirs_grad["attnpool.k_proj.bias"].abs().max() < 1e-6
    for name in theirs_grad:
        if name != "attnpool.k_proj.bias":
            torch.testing.assert_close(ours_grad[name], theirs_grad[name], rtol=1e-3, atol=1e-5, msg=name)
    vit = load_encoder(EncoderSpec(model=str(TINY_CONFIG), pretrained="none")).model.eval()
    small = torch.rand(2, 3, vit.visual.image_size[0], vit.visual.image_size[1])
    with torch.no_grad():  # a ViT tower: open_clip's own forward
        assert not pooling.applies(vit) and torch.equal(pooling.encode_views(vit, small), vit.encode_image(small))


def test_a_warm_up_with_no_labelled_pair_says_which_files_it_read(tmp_path: Path) -> None:
    """The hidden-label test split has no answers: a warm-up on it alone has nothing to learn from, and says so
    with the file it read, before decoding a view (it stopped inside torch.stack, naming nothing)."""
    from conftest import unrendered_benchmark

    from snare_features.errors import BadInputError
    from snare_features.producers.warmup import WarmupConfig, contrastive_warmup

    bench = unrendered_benchmark(tmp_path / "bench")
    cfg = WarmupConfig(str(DEMO_CONFIG), ((bench / "screenshots", bench / "folds" / "test.json"),),
                       tmp_path / "w.pt", steps=1)
    with pytest.raises(BadInputError, match=r"test\.json: no annotation with an answer"):
        contrastive_warmup(cfg, progress=False)
    assert not cfg.out.exists()
