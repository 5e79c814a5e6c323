"""The procedural benchmark: SNARE schema, truthful descriptions, disjoint splits, reproducibility, renders."""

from __future__ import annotations

import json
import re
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import one_line_error, snare_feat_here
from typer.testing import CliRunner

from snare_features.producers.render import is_complete, render_views
from snare_features.producers.synth import synthesize
from snare_features.producers.synth.folds import make_benchmark
from snare_features.producers.synth.language import COLOUR_WORDS
from snare_features.producers.synth.shapes import (
    CATEGORIES,
    COUNT_SHOWN_IN,
    PALETTE,
    SIDE,
    SIDE_SEEN_IN,
    SIDE_SHOWN_IN,
    STICKER_PAINT,
    Attrs,
    build_mesh,
    shade,
)
from snare_features.sources import ViewSource, load_annotations, load_rgb

COLOURS = set(PALETTE) | {w for words in COLOUR_WORDS.values() for w in words} | {"white", "gold", "silver"}
NUMBERS = {"one": 1, "a single": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "eight": 8}
FIELDS = set(Attrs.__dataclass_fields__)


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    synthesize(out, n_objects=30, seed=3, size=32, progress=False)
    return out


def read(path: Path) -> object:
    return json.loads(path.read_text(encoding="utf-8"))


def labelled(bench: Path, split: str) -> list[dict]:
    """Entries with labels; test's come from the separate answer file."""
    if split != "test":
        return read(bench / "folds" / f"{split}.json")
    answers = read(bench / "folds" / "test_answers.json")
    return [{**e, **a} for e, a in zip(read(bench / "folds" / "test.json"), answers, strict=True)]


def attrs_of(record: dict) -> Attrs:
    return Attrs(**{k: v for k, v in record.items() if k in FIELDS})


def holds(text: str, obj: Attrs, other: Attrs, record: dict) -> bool:
    """An independent reading of a description: every property it states is true of ``obj``."""
    cat = CATEGORIES[obj.category]
    text = f" {text} "
    for noun in sorted(cat.nouns, key=len, reverse=True):
        text = re.sub(rf"\b{noun}\b", "<noun>", text)
    text = re.sub(rf"\b{record['part_noun']}\b", "<part>", text)
    text = re.sub(rf"\b{record['side_noun']}\b", "<side>", text)
    words = set(re.findall(r"[a-z<>]+", text))
    checks = []
    for word in words & COLOURS:
        checks.append(word in COLOUR_WORDS.get(obj.colour, (obj.colour,)))
    for attribute, up, down in (("height", {"taller", "tall", "higher"}, {"shorter", "short", "lower", "squatter"}),
                                ("width", {"wider", "broader", "wide", "chunkier"},
                                 {"narrower", "slimmer", "narrow", "thinner", "skinnier"})):
        if words & up:
            checks.append(getattr(obj, attribute) > getattr(other, attribute))
        if words & down:
            checks.append(getattr(obj, attribute) < getattr(other, attribute))
    singular, plural = cat.count_noun
    for number, n in NUMBERS.items():
        if re.search(rf" {number} ({singular}|{plural}) ", text):
            checks.append(obj.count == n)
    if re.search(rf" more {plural} ", text):
        checks.append(obj.count > other.count)
    if re.search(rf" fewer {plural} ", text):
        checks.append(obj.count < other.count)
    if "sticker" in words:  # said against the one-sided part, which is on +X: "same side" is sticker == 1
        same = re.search(r" (same side|next to|on one side|by the) ", text)
        opposite = re.search(r" (opposite|other side|away from) ", text)
        checks.append(bool(same) != bool(opposite) and obj.side and (obj.sticker == 1) == bool(same))
    for token, attribute in (("<part>", "part"), ("<side>", "side")):
        if re.search(rf"(without|no) (an? )?{token}", text):
            checks.append(not getattr(obj, attribute))
        elif re.search(rf"(with|has) (an? )?{token}", text):
            checks.append(getattr(obj, attribute))
    return bool(checks) and all(checks)


def test_files_follow_the_snare_schema_and_layout(bench: Path) -> None:
    objects = read(bench / "objects.json")
    for split in ("train", "val"):
        entries = read(bench / "folds" / f"{split}.json")
        assert entries and all(list(e) == ["visual", "annotation", "objects", "ans"] for e in entries)
        assert all(isinstance(e["visual"], bool) and e["ans"] in (0, 1) and len(e["objects"]) == 2 for e in entries)
        loaded = load_annotations(bench / "folds" / f"{split}.json")
        assert [(a.annotation, list(a.objects), a.ans, a.visual) for a in loaded] == [
            (e["annotation"], e["objects"], e["ans"], e["visual"]) for e in entries]
    test = read(bench / "folds" / "test.json")
    assert test and all(list(e) == ["annotation", "objects"] for e in test)
    assert all(a.ans is None and a.visual is None for a in load_annotations(bench / "folds" / "test.json"))
    answers = read(bench / "folds" / "test_answers.json")
    assert len(answers) == len(test) and all(list(a) == ["ans", "visual"] for a in answers)
    assert len(objects) == 30
    for object_id in objects:
        assert re.fullmatch(r"[0-9a-f]{32}", object_id)
        assert (bench / "meshes" / f"{object_id}.ply").is_file()
        assert is_complete(bench / "screenshots", object_id)
    used = {o for s in ("train", "val", "test") for e in labelled(bench, s) for o in e["objects"]}
    assert used == set(objects)
    views = ViewSource(bench / "screenshots")  # the loader the feature extraction uses
    assert views.object_ids() == sorted(objects)
    views.check_objects(sorted(used))
    assert all(load_rgb(p).size == (32, 32) for p in views.view_paths(sorted(objects)[0]))


def test_every_description_is_true_of_the_target_and_false_of_the_distractor(bench: Path) -> None:
    objects = read(bench / "objects.json")
    for split in ("train", "val", "test"):
        for e in labelled(bench, split):
            target, other = (attrs_of(objects[o]) for o in (e["objects"][e["ans"]], e["objects"][1 - e["ans"]]))
            record = objects[e["objects"][e["ans"]]]
            assert holds(e["annotation"], target, other, record), e
            assert not holds(e["annotation"], other, target, record), e


def test_blind_descriptions_name_no_colour_and_visual_ones_do() -> None:
    _, folds = make_benchmark(400, seed=11)
    entries = [e for split in folds.values() for e in split]
    for e in entries:
        words = set(re.findall(r"[a-z]+", e["annotation"]))
        assert bool(words & COLOURS) == e["visual"], e
    visual = np.mean([e["visual"] for e in entries])
    assert 0.4 < visual < 0.6
    texts = [e["annotation"] for e in entries]
    assert any(re.search(r"\b(taller|wider|shorter|narrower) of the two\b", t) for t in texts)  # comparative
    assert sum(any(f" {c.side_noun[0]}" in t for c in CATEGORIES.values()) for t in texts) > 50  # one-sided


def test_splits_are_object_disjoint_with_an_unseen_category_and_adversarial_pairs(bench: Path) -> None:
    objects = read(bench / "objects.json")
    ids = {s: {o for e in labelled(bench, s) for o in e["objects"]} for s in ("train", "val", "test")}
    for a, b in combinations(ids.values(), 2):
        assert not a & b
    for split, members in ids.items():
        assert all(objects[o]["split"] == split for o in members)
    categories = {s: {objects[o]["category"] for o in members} for s, members in ids.items()}
    assert (categories["val"] | categories["test"]) - categories["train"]
    for split in ("train", "val", "test"):
        for e in labelled(bench, split):
            a, b = (attrs_of(objects[o]) for o in e["objects"])
            assert a.category == b.category
            diff = [k for k in FIELDS - {"category"} if getattr(a, k) != getattr(b, k)]
            assert 1 <= len(diff) <= 2, e
            for k in set(diff) & {"height", "width"}:
                assert max(getattr(a, k), getattr(b, k)) / min(getattr(a, k), getattr(b, k)) >= 1.4
            if "count" in diff:
                assert abs(a.count - b.count) >= 2


@pytest.mark.parametrize("n_objects, seed", [(160, 0), (320, 0), (320, 1), (1000, 2)])
def test_val_and_test_spread_over_categories_and_the_unseen_one_weighs_least(n_objects: int, seed: int) -> None:
    from collections import Counter

    objects, _ = make_benchmark(n_objects, seed)
    family = {o.family: (o.attrs.category, o.split) for o in objects}
    per_category = Counter(c for c, _ in family.values())
    (unseen,) = {c for c, _ in family.values()} - {c for c, s in family.values() if s == "train"}
    assert per_category[unseen] == min(per_category.values())
    for split in ("val", "test"):
        seen = Counter(c for c, s in family.values() if s == split and c != unseen)
        # a category gives a second family only once every seen category has given one
        if len(seen) < len(CATEGORIES) - 1:
            assert max(seen.values()) == 1
        else:
            assert max(seen.values()) - min(seen.values()) <= 1


@pytest.mark.parametrize("n_objects, seed", [(320, 0), (320, 1), (800, 0)])
def test_every_split_deals_out_colours_and_counts_evenly(n_objects: int, seed: int) -> None:
    """A probe or a model fitted on train meets in val and test only colours, counts and sizes train holds about as
    often as the others: per split, families' base colours and their height / width variants, and base counts per
    category, differ by one at most."""
    from collections import Counter

    objects, _ = make_benchmark(n_objects, seed)
    bases = [o for k, o in enumerate(objects) if k == 0 or objects[k - 1].family != o.family]
    for split in ("train", "val", "test"):
        colours = Counter(o.attrs.colour for o in bases if o.split == split)
        if len(colours) == len(PALETTE):
            assert max(colours.values()) - min(colours.values()) <= 1, (split, colours)
        else:  # fewer families than colours: no colour twice
            assert max(colours.values()) == 1, (split, colours)
        sized = [b for b in bases if b.split == split and sum(o.family == b.family for o in objects) >= 5]
        sizes = Counter("height" if any(o.family == b.family and o.attrs.height != b.attrs.height for o in objects)
                        else "width" for b in sized)  # families of 5 on hold a height or a width variant
        assert abs(sizes["height"] - sizes["width"]) <= 1, (split, sizes)
        for category, cat in CATEGORIES.items():
            counts = Counter(o.attrs.count for o in bases if o.split == split and o.attrs.category == category)
            if counts:
                spread = [counts.get(c, 0) for c in cat.counts]
                assert max(spread) - min(spread) <= 1, (split, category, counts)


def test_same_seed_gives_identical_bytes_and_another_seed_other_ids(tmp_path: Path) -> None:
    """Built in this process or in two spawned ones, the same seed gives the same bytes."""
    runs = [tmp_path / name for name in ("a", "b", "c")]
    for out, seed, workers in zip(runs, (5, 5, 6), (0, 2, 0), strict=True):
        synthesize(out, n_objects=25, seed=seed, render=False, workers=workers)
    files = sorted(p.relative_to(runs[0]) for p in runs[0].rglob("*") if p.is_file())
    assert len(files) == 25 + 7  # meshes; objects.json, train, val, test, test_answers, kinds.json; the marker
    assert sorted(p.relative_to(runs[1]) for p in runs[1].rglob("*") if p.is_file()) == files
    assert all((runs[0] / f).read_bytes() == (runs[1] / f).read_bytes() for f in files)
    assert not set(read(runs[0] / "objects.json")) & set(read(runs[2] / "objects.json"))
    with pytest.raises(ValueError, match="another benchmark"):
        synthesize(runs[0], n_objects=25, seed=6, render=False)
    with pytest.raises(ValueError, match="at least"):
        make_benchmark(10, seed=0)


def test_an_object_id_names_one_object_across_benchmark_sizes_and_seeds() -> None:
    """Ids identify the object (its attributes, from which its mesh is built): where two benchmarks share an id,
    it is the same object, so a store's features of it are rightly reused; a different object never shares one."""
    attrs: dict[str, Attrs] = {}
    for n_objects, seed in ((100, 0), (320, 0), (100, 1)):
        objects, _ = make_benchmark(n_objects, seed)
        assert len({o.object_id for o in objects}) == len(objects)
        for o in objects:
            assert attrs.setdefault(o.object_id, o.attrs) == o.attrs, (n_objects, seed, o.object_id)


def test_meshes_are_y_up_with_face_colours(bench: Path) -> None:
    objects = read(bench / "objects.json")
    object_id, record = next(iter(objects.items()))
    mesh = trimesh.load(bench / "meshes" / f"{object_id}.ply")
    assert mesh.visual.kind == "face"
    found = {tuple(int(v) for v in c) for c in np.unique(mesh.visual.face_colors, axis=0)}
    main, accent = (tuple(int(v) for v in shade(record["colour"], a)) for a in (False, True))
    sticker = (*STICKER_PAINT, 255)
    assert {main, sticker} <= found <= {main, accent, sticker}
    assert mesh.bounds[0][1] == pytest.approx(0.0, abs=1e-6)  # stands on y = 0


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_one_sided_part_is_seen_from_some_ring_views_and_hidden_from_others(category: str) -> None:
    cat = CATEGORIES[category]
    attrs = Attrs(category, float(np.mean(cat.height)), float(np.mean(cat.width)), max(cat.counts), True, True,
                  "grey")
    views = render_views(build_mesh(attrs, {SIDE: (255, 0, 255, 255)}), 48)[6:]
    r, g, b = (np.stack(views)[..., i].astype(int) for i in range(3))
    counts = ((r > 100) & (b > 100) & (g < 80)).sum(axis=(1, 2))
    assert counts[2] >= 5, counts  # azimuth 90 faces the +X side
    assert counts[6] == 0, counts  # azimuth 270: the body is in front of it


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_the_one_sided_part_is_seen_exactly_from_the_views_its_category_names(category: str) -> None:
    """The warm-up teaches "the one-sided part is in view" from SIDE_SEEN_IN: at the demo's 96 px the part covers 10
    px or more there at every corner of the category's proportions, and less than 10 px in some corner elsewhere, so
    the table names what the renders show; it holds the views 7-9 that every category shares."""
    cat = CATEGORIES[category]
    covered = []
    for height in cat.height:
        for width in cat.width:
            attrs = Attrs(category, float(height), float(width), max(cat.counts), True, True, "grey")
            views = np.stack(render_views(build_mesh(attrs, {SIDE: (255, 0, 255, 255)}), 96)[6:]).astype(int)
            r, g, b = (views[..., i] for i in range(3))
            covered.append(((r > 100) & (b > 100) & (g < 80)).sum(axis=(1, 2)))
    seen = tuple(int(k) + 6 for k in np.nonzero(np.min(covered, axis=0) >= 10)[0])
    assert seen == SIDE_SEEN_IN[category], np.min(covered, axis=0)
    assert set(SIDE_SHOWN_IN) <= set(seen) and 12 not in seen


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_the_count_shows_from_the_views_the_table_names_and_from_three_at_least(category: str) -> None:
    """A description's count ("the bed with three pillows") must be there to see: every two successive counts of a
    category differ by at least 20 px at the demo's 96 px, with and without the part, in each view COUNT_SHOWN_IN
    names (the warm-up teaches the count from those), and those are 3 of the 8 ring views at least (generator 4's
    bed and sofa showed it in none: their pillows and cushions touched)."""
    cat = CATEGORIES[category]
    differing_px = []
    for part in (False, True):
        renders = [np.stack(render_views(build_mesh(Attrs(category, float(np.mean(cat.height)),
                                                          float(np.mean(cat.width)), n, part, False, "grey")),
                                         96)[6:]).astype(int) for n in cat.counts]
        differing_px += [(np.abs(a - b).max(-1) > 30).sum(axis=(1, 2))
                         for a, b in zip(renders, renders[1:], strict=False)]
    shown = np.min(differing_px, axis=0) >= 20
    assert len(COUNT_SHOWN_IN[category]) >= 3
    assert all(shown[v - 6] for v in COUNT_SHOWN_IN[category]), np.min(differing_px, axis=0)


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_the_sticker_is_seen_from_the_views_on_its_side_and_hidden_from_the_opposite_one(category: str) -> None:
    """Which face the sticker is on is view-dependent like the one-sided part: a view on that side shows it, the
    opposite view does not, and it leaves the one-sided part in sight (sticker_visible_in)."""
    from snare_features.producers.synth.shapes import STICKER, sticker_visible_in

    cat = CATEGORIES[category]
    for sticker in (1, -1):
        attrs = Attrs(category, float(np.mean(cat.height)), float(np.mean(cat.width)), max(cat.counts), True, True,
                      "grey", sticker)
        views = np.stack(render_views(build_mesh(attrs, {STICKER: (255, 0, 255, 255), SIDE: (0, 255, 0, 255)}),
                                      64)[6:])
        r, g, b = (views[..., i].astype(int) for i in range(3))
        on_sticker = ((r > 100) & (b > 100) & (g < 80)).sum(axis=(1, 2))
        on_side = ((g > 150) & (r < 80) & (b < 80)).sum(axis=(1, 2))
        shown, hidden = sticker_visible_in(sticker)
        # open frames (chair, bench) and the bookshelf's ladder leave room for a small one only: 2-4 px at 64 px
        assert on_sticker[shown[1] - 6] >= 2 and max(on_sticker[v - 6] for v in hidden) <= 2, (sticker, on_sticker)
        # a view on the +X side shows the one-sided part and the sticker together exactly when both are on +X
        together = [v for v in SIDE_SHOWN_IN if on_side[v - 6] >= 5 and on_sticker[v - 6] >= 2]
        assert bool(together) == (sticker == 1), (sticker, on_side, on_sticker)


def test_a_rerun_builds_only_the_meshes_an_interrupted_run_left(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    synthesize(out, n_objects=20, seed=2, render=False)
    meshes = sorted((out / "meshes").glob("*.ply"))
    lost, kept = meshes[0], meshes[1:]
    built = lost.read_bytes()
    lost.unlink()  # as a kill between two meshes leaves it
    stamps = [p.stat().st_mtime_ns for p in kept]
    synthesize(out, n_objects=20, seed=2, render=False)
    assert lost.read_bytes() == built
    assert [p.stat().st_mtime_ns for p in kept] == stamps


def test_synth_cli(tmp_path: Path) -> None:
    import cli.render_cmds  # noqa: F401  registers the commands on the shared app
    from cli.app import app

    out = tmp_path / "bench"
    result = CliRunner().invoke(app, ["synth", "--out", str(out), "--objects", "20", "--seed", "1", "--no-render"])
    assert result.exit_code == 0, result.output
    assert "unseen in train" in result.output
    assert len(read(out / "objects.json")) == 20 and not (out / "screenshots").exists()
    result = CliRunner().invoke(app, ["synth", "--out", str(out), "--objects", "5"])
    assert result.exit_code != 0


def test_synth_into_a_folder_that_is_not_ours_is_refused_and_nothing_is_overwritten(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    (out / "folds").mkdir(parents=True)
    (out / "folds" / "train.json").write_text('["a user\'s annotations"]')
    (out / "objects.json").write_text('{"a user\'s": "objects"}')
    one_line_error(snare_feat_here("synth", "--out", out, "--objects", "20", "--no-render"),
                   f"{out}: not empty and not made by snare-feat")
    assert (out / "folds" / "train.json").read_text() == '["a user\'s annotations"]'
    assert (out / "objects.json").read_text() == '{"a user\'s": "objects"}'
    assert sorted(p.name for p in out.rglob("*")) == ["folds", "objects.json", "train.json"]


def pairs_described_by(kind: str) -> tuple[list, dict, list[dict]]:
    """The default benchmark's objects, by id, and its entries of `kind`, each checked to be a same-family pair that
    differs in that attribute alone."""
    from snare_features.producers.synth.language import differing

    objects, folds = make_benchmark(320, seed=0)
    by_id = {o.object_id: o for o in objects}
    entries = [e for split in folds.values() for e in split if e["kind"] == kind]
    assert entries
    for e in entries:
        a, b = (by_id[o] for o in e["objects"])
        assert a.family == b.family and differing(a.attrs, b.attrs) == [kind], e
    return objects, by_id, entries


def test_one_sided_part_descriptions_are_of_pairs_that_differ_in_nothing_else() -> None:
    """View context is tested where only the views that show the one-sided part tell the pair apart: every entry
    about it is a same-family pair differing in that part alone, and every family holds such a pair."""
    objects, by_id, side = pairs_described_by("side")
    families = {o.family for o in objects}
    with_pair = {by_id[e["objects"][0]].family for e in side}
    assert with_pair == families


def test_sticker_descriptions_are_of_pairs_with_the_part_that_differ_only_in_the_stickers_side() -> None:
    """The test of view context no pooling passes: every entry about the sticker is a same-family pair, both with
    the one-sided part, differing in the sticker's face alone, and every family of 3 or more holds such a pair."""
    objects, by_id, sticker = pairs_described_by("sticker")
    for e in sticker:
        a, b = (by_id[o] for o in e["objects"])
        assert a.attrs.side and b.attrs.side and {a.attrs.sticker, b.attrs.sticker} == {1, -1}, e
    sizes = {f: sum(o.family == f for o in objects) for f in {o.family for o in objects}}
    assert {by_id[e["objects"][0]].family for e in sticker} == {f for f, n in sizes.items() if n >= 3}


def test_every_kind_has_enough_entries_in_val_and_test_at_the_demo_size() -> None:
    """The default demo benchmark (320 objects, seed 0) asks every kind often enough to be measured per kind, and
    comparatives and count comparisons are in both held-out splits."""
    from collections import Counter

    from snare_features.producers.synth.language import KINDS

    _, folds = make_benchmark(320, seed=0)
    for split, least in (("val", 20), ("test", 35)):
        counts = Counter(e["kind"] for e in folds[split])
        assert set(counts) == set(KINDS) and min(counts.values()) >= least, (split, counts)
