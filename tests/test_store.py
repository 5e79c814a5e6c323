"""The store on its own, with no encoder: a group made from a GroupSpec, units planned and written by hand,
readers that see finished rows only, forced re-encodes, a module that imports neither torch nor encoders, and
stores that are not ours (a file, junk metadata, an array) as one-line errors of every command."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import TINY_CONFIG, make_screenshots, one_line_error, snare_feat_here

from snare_features.errors import MissingFeaturesError, StoreError
from snare_features.store import FeatureStore, GroupSpec, TextFeatures, unit_rows_for, views_spec
from snare_features.store.schema import CHUNK_BYTES

SPEC = GroupSpec(views=(6, 7, 8), image_dim=4, text_width=3, embed_dim=4, max_tokens=5, dtype="float32",
                 description={"model": "hand-made", "identity": {"what": "test"}},
                 unit_rows={"object": 2, "text": 2})


def new_group(tmp_path, spec: GroupSpec = SPEC, key: str = "g"):
    return FeatureStore(tmp_path / "s.zarr", writable=True).create_group(key, spec)


def images(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, 3, 4)).astype(np.float32)


def texts(ids: list[str], seed: int = 0) -> TextFeatures:
    rng = np.random.default_rng(seed)
    lengths = np.array([2 + i % 3 for i in range(len(ids))], dtype=np.int32)
    tokens = rng.standard_normal((len(ids), int(lengths.max()), 3)).astype(np.float32)
    token_ids = rng.integers(1, 100, (len(ids), int(lengths.max()))).astype(np.int32)
    return TextFeatures(tokens, lengths, token_ids, rng.standard_normal((len(ids), 4)).astype(np.float32))


def test_the_spec_decides_arrays_chunks_and_attributes(tmp_path) -> None:
    group = new_group(tmp_path)
    layout = {name: (arr.shape, arr.chunks, str(arr.dtype), tuple(arr.metadata.dimension_names))
              for name, arr in group.zgroup.arrays()}
    assert layout["image"] == ((0, 3, 4), (2, 3, 4), "float32", ("object", "view", "feature"))
    assert layout["text_tokens"] == ((0, 5, 3), (2, 5, 3), "float32", ("text", "token", "width"))
    assert layout["text_length"][2] == "int32" and layout["text_pooled"][1] == (2, 4)
    assert set(layout) == {"object_id", "image", "text", "text_tokens", "text_length", "text_token_id",
                           "text_pooled", "object_valid", "text_valid", "view"}
    attrs = FeatureStore(tmp_path / "s.zarr").group("g").attrs
    assert attrs["model"] == "hand-made" and attrs["identity"] == {"what": "test"}
    facts = (attrs["views"], attrs["n_views"], attrs["object_unit_rows"], attrs["text_unit_rows"])
    assert facts == ([6, 7, 8], 3, 2, 2)


def test_default_units_are_chunks_of_a_megabyte() -> None:
    spec = GroupSpec(views=tuple(range(6, 14)), image_dim=512, text_width=512, embed_dim=512, max_tokens=77,
                     dtype="float16")
    units = spec.units()
    assert units["object"] * 8 * 512 * 2 >= CHUNK_BYTES > units["object"] // 2 * 8 * 512 * 2
    assert units == {"object": unit_rows_for(8 * 512 * 2), "text": 16}
    with pytest.raises(StoreError, match="positive"):
        GroupSpec(views=(), image_dim=0, text_width=1, embed_dim=1, max_tokens=1, dtype="float16")
    assert views_spec([6, 7, 8, 9, 0, 2, 3]) == "6-9,0,2-3"


def test_rows_are_visible_once_their_unit_is_finished(tmp_path) -> None:
    group = new_group(tmp_path)
    plans, skipped = group.plan("object", ["a", "b", "c"])
    assert skipped == 0 and [(p.unit, p.ids) for p in plans] == [(0, ["a", "b"]), (1, ["c"])]
    reader = FeatureStore(tmp_path / "s.zarr").group("g")
    assert reader.object_ids() == [] and not reader.complete()
    data = images(3)
    group.write_objects(plans[0], data[:2], {})
    assert FeatureStore(tmp_path / "s.zarr").group("g").object_ids() == ["a", "b"]
    group.write_objects(plans[1], data[2:], {0: "c-6.png: not a readable image"})
    reader = FeatureStore(tmp_path / "s.zarr").group("g")
    assert reader.object_ids() == ["a", "b"] and reader.bad() == {"c": "c-6.png: not a readable image"}
    np.testing.assert_array_equal(reader.read_images(["b", "a"]), data[[1, 0]])
    assert np.isnan(reader.array("image")[2]).all()  # a bad row is NaN, never a zero or random row
    with pytest.raises(MissingFeaturesError, match="recorded as bad"):
        reader.read_images(["c"])
    assert reader.complete() and group.plan("object", ["a", "b"])[1] == 2


def test_text_rows_round_trip_with_tokens_cut_to_the_longest(tmp_path) -> None:
    group = new_group(tmp_path)
    ids = ["one", "two", "three"]
    feats = texts(ids)
    plans, _ = group.plan("text", ids)
    start = 0
    for plan in plans:
        group.write_texts(plan, feats.rows(start, start + len(plan.ids)))
        start += len(plan.ids)
    got = FeatureStore(tmp_path / "s.zarr").group("g").read_texts(["two", "one"])
    assert got.tokens.shape == (2, 3, 3)  # the longer of the two (3 tokens), not max_tokens
    np.testing.assert_array_equal(got.lengths, feats.lengths[[1, 0]])
    np.testing.assert_array_equal(got.pooled, feats.pooled[[1, 0]])
    np.testing.assert_array_equal(got.tokens[1, :2], feats.tokens[0, :2])


@pytest.mark.parametrize("count", [99, -1])
def test_a_stored_token_count_past_the_stored_tokens_is_refused(tmp_path, count: int) -> None:
    """Stored data are untrusted like the attributes: a text_length edited past max_tokens made readers return
    that count, and the training data pack a neighbour's tokens into the text. It is a one-line StoreError."""
    from snare_features.store.export import export_h5

    group = new_group(tmp_path)
    ids = ["one", "two"]
    (plan,), _ = group.plan("text", ids)
    group.write_texts(plan, texts(ids))
    url = tmp_path / "s.zarr"
    zarr.open_array(str(url / "g" / "text_length"), mode="r+")[1] = count  # as someone else's store could hold
    reader = FeatureStore(url).group("g")
    assert reader.read_texts(["one"]).lengths.tolist() == [2]
    for read in (lambda: reader.read_texts(["one", "two"]), lambda: export_h5(url, "g", tmp_path / "g.h5")):
        with pytest.raises(StoreError, match=f"group g: text 'two' has a stored token count of {count}, outside 0..5"):
            read()
    assert not (tmp_path / "g.h5").exists()


def test_unfinished_units_are_reused_and_unneeded_ones_released(tmp_path) -> None:
    group = new_group(tmp_path)
    group.plan("object", ["a", "b", "c", "d", "e"])  # an interrupted run: three units allocated, none written
    assert not group.complete()
    plans, _ = group.plan("object", ["a", "x"])  # the rerun needs one unit; the other two are released
    assert [(p.unit, p.ids) for p in plans] == [(0, ["a", "x"])]
    group.write_objects(plans[0], images(2), {})
    reader = FeatureStore(tmp_path / "s.zarr").group("g")
    assert reader.complete() and sorted(reader.object_ids()) == ["a", "x"] and reader.n_allocated("object") == 6


def test_force_writes_replacements_elsewhere_and_resumes_its_generation(tmp_path) -> None:
    group = new_group(tmp_path)
    plans, _ = group.plan("object", ["a", "b", "c", "d"])
    for plan, data in zip(plans, (images(2, 1), images(2, 2)), strict=True):
        group.write_objects(plan, data, {})
    forced, skipped = group.plan("object", ["a", "b", "c", "d"], force=True)
    assert skipped == 0 and [(p.unit, p.replaces) for p in forced] == [(2, 0), (3, 1)]
    new = images(2, 3)
    group.write_objects(forced[0], new, {})  # then a kill: unit 1's replacement never written
    reader = FeatureStore(tmp_path / "s.zarr").group("g")
    assert sorted(reader.object_ids()) == ["a", "b", "c", "d"] and reader.pending_force() is not None
    np.testing.assert_array_equal(reader.read_images(["a", "b"]), new)  # replaced rows: the new ones
    np.testing.assert_array_equal(reader.read_images(["c", "d"]), images(2, 2))  # the rest: still the old ones
    again, skipped = group.plan("object", ["a", "b", "c", "d"], force=True)  # the same forced run, resumed
    assert skipped == 2 and [(p.ids, p.replaces) for p in again] == [(["c", "d"], 1)]
    group.write_objects(again[0], images(2, 4), {})
    group.finish_force()
    reader = FeatureStore(tmp_path / "s.zarr").group("g")
    assert reader.pending_force() is None and reader.complete()
    assert {u.unit for u in reader.live_units("object")} == {2, again[0].unit}


def test_opening_errors_name_the_store(tmp_path) -> None:
    new_group(tmp_path, key="one")
    new_group(tmp_path, key="two")
    store = FeatureStore(tmp_path / "s.zarr")
    with pytest.raises(StoreError, match=r"holds 2 encoder groups \(one, two\); pass --encoder KEY"):
        store.group()
    with pytest.raises(StoreError, match="no encoder group 'three'"):
        store.group("three")
    with pytest.raises(StoreError, match="opened read-only"):
        store.writer("one")
    with pytest.raises(StoreError, match="no feature store here"):
        FeatureStore(tmp_path / "none.zarr")


IDS = [f"{i:02d}" + "cd" * 15 for i in range(3)]
TINY = ["--model", str(TINY_CONFIG), "--pretrained", "none", "--workers", "0"]


def test_bad_stores_are_one_line_errors_of_every_command(tmp_path: Path) -> None:
    make_screenshots(tmp_path / "shots", IDS[:3])
    args = ["extract", "--screenshots", tmp_path / "shots", *TINY]
    a_file = tmp_path / "a-file"
    a_file.write_text("hello")
    one_line_error(snare_feat_here(*args, "--store", a_file), str(a_file), "is a file")
    one_line_error(snare_feat_here("info", "--store", a_file), str(a_file))
    junk = tmp_path / "junk.zarr"
    junk.mkdir()
    (junk / "zarr.json").write_text("{nonsense")
    one_line_error(snare_feat_here(*args, "--store", junk), "zarr.json", "not valid Zarr metadata")
    one_line_error(snare_feat_here("info", "--store", junk), "zarr.json")
    (junk / "zarr.json").write_text("[" * 100_000 + "]" * 100_000)
    one_line_error(snare_feat_here("verify", "--store", junk), "zarr.json")
    array = tmp_path / "array.zarr"
    zarr.create_array(str(array), shape=(3,), dtype="f4")
    one_line_error(snare_feat_here(*args, "--store", array), "array where a feature-store group belongs")
    one_line_error(snare_feat_here(*args, "--store", "foo://x"), "foo://x", "Protocol not known")
    nested = tmp_path / "nested.json"
    nested.write_text("[" * 100_000 + "]" * 100_000)
    one_line_error(snare_feat_here(*args, "--annotations", nested, "--store", tmp_path / "s.zarr"), str(nested),
                   "nested too deeply")
    assert a_file.read_text() == "hello" and (junk / "zarr.json").exists()


def test_the_store_needs_neither_torch_nor_the_encoders() -> None:
    code = ("import sys, snare_features.store, snare_features.store.export, snare_features.store.summary; "
            "print(sorted(m for m in ('torch', 'open_clip', 'snare_features.encoders') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def finished_group(tmp_path):
    """Objects a, b, c (units 0 and 1) and texts one, two, three (units 0 and 1), every unit finished."""
    group = new_group(tmp_path)
    plans, _ = group.plan("object", ["a", "b", "c"])
    data = images(3)
    for plan, block in zip(plans, (data[:2], data[2:]), strict=True):
        group.write_objects(plan, block, {})
    ids = ["one", "two", "three"]
    feats = texts(ids)
    plans, _ = group.plan("text", ids)
    for plan, (lo, hi) in zip(plans, ((0, 2), (2, 3)), strict=True):
        group.write_texts(plan, feats.rows(lo, hi))
    return tmp_path / "s.zarr"


def reads_of(url, dataset: bool = True) -> dict:
    """Every way a finished row is read: the reader, verify, the xarray view (which checks at open that every
    finished unit's chunks exist; a chunk that fails to decode fails later, in dask: `export` names it)."""
    from snare_features.store import open_dataset
    from snare_features.store.summary import verify_store

    out = {}
    reads = [("images", lambda g: g.read_images(["a", "b", "c"])),
             ("texts", lambda g: g.read_texts(["one", "two", "three"]))]
    for name, read in reads + ([("dataset", lambda g: open_dataset(g).load())] if dataset else []):
        try:
            read(FeatureStore(url).group("g"))
            out[name] = "read"
        except StoreError as err:
            out[name] = str(err)
    out["verify"] = verify_store(FeatureStore(url))
    return out


@pytest.mark.parametrize(("array", "chunk"), [("text_tokens", "c/1/0/0"), ("text_token_id", "c/1/0"),
                                              ("text_length", "c/0"), ("object_id", "c/1"), ("view", "c/0"),
                                              ("image", "c/0/0/0"), ("text_valid", "c/1")])
def test_missing_chunk_of_a_finished_unit_is_an_error(tmp_path, array: str, chunk: str) -> None:
    url = finished_group(tmp_path)
    assert all(v in ("read", []) for v in reads_of(url).values())
    (url / "g" / array / chunk).unlink()
    got = reads_of(url)
    where = f"{url}: group g: {array}: "
    unit = f"{'text' if array.startswith('text') else 'object'} unit {chunk.split('/')[1]}: " if array != "view" else ""
    named = f"{where}{unit}chunk g/{array}/{chunk} is missing"
    assert got["dataset"].startswith(named)
    assert any(line.startswith(f"group g: {array}: {unit}chunk g/{array}/{chunk} is missing") for line in got["verify"])
    readers = {"images": ("image", "object_id"), "texts": ("text_tokens", "text_token_id", "text_length", "text")}
    for name, arrays in readers.items():
        if array in arrays:
            assert got[name].startswith(named), got[name]


def test_damaged_chunk_is_named_not_a_codec_traceback(tmp_path) -> None:
    url = finished_group(tmp_path)
    for array, chunk in (("text_tokens", "c/0/0/0"), ("image", "c/1/0/0")):
        path = url / "g" / array / chunk
        path.write_bytes(path.read_bytes()[:20])  # truncated
    from snare_features.errors import ChunkError

    with pytest.raises(ChunkError, match=r"group g: text_tokens: text unit 0: chunk g/text_tokens/c/0/0/0 cannot be "
                                         r"decoded .*damaged"):
        FeatureStore(url).group("g").read_texts(["two"])
    with pytest.raises(ChunkError, match=r"group g: image: object unit 1: chunk g/image/c/1/0/0 cannot be decoded"):
        FeatureStore(url).group("g").read_images(["c"])
    assert FeatureStore(url).group("g").read_images(["a"]).shape == (1, 3, 4)  # the sound units still read
    problems = reads_of(url, dataset=False)["verify"]
    assert [p.split(" cannot")[0] for p in problems if "cannot be decoded" in p] == [
        "group g: image: object unit 1: chunk g/image/c/1/0/0", "group g: text_tokens: text unit 0: chunk "
        "g/text_tokens/c/0/0/0"]


def test_chunks_of_fill_values_only_are_stored_and_old_groups_without_them_still_read(tmp_path) -> None:
    """A unit of bad rows only is all fill values (NaN images, False validity); so are the view numbers [0].
    snare-feat stores their chunks now; a group written before (no such chunk) reads as it did."""
    spec = GroupSpec(views=(0,), image_dim=4, text_width=3, embed_dim=4, max_tokens=5, dtype="float32",
                     unit_rows={"object": 2, "text": 2})
    group = new_group(tmp_path, spec)
    plans, _ = group.plan("object", ["a", "b", "c", "d"])
    group.write_objects(plans[0], images(2)[:, :1], {0: "bad", 1: "bad"})
    group.write_objects(plans[1], images(2)[:, :1], {})
    url = tmp_path / "s.zarr"
    for chunk in ("image/c/0/0/0", "object_valid/c/0", "view/c/0"):
        assert (url / "g" / chunk).is_file()
        (url / "g" / chunk).unlink()  # as a group written before
    from snare_features.store.summary import verify_store

    reader = FeatureStore(url).group("g")
    assert reader.object_ids() == ["c", "d"] and reader.read_images(["c"]).shape == (1, 1, 4)
    assert verify_store(FeatureStore(url)) == []


def edit_attrs(url, key: str, **changes) -> None:
    """Change a group's attributes by hand, where readers find them: its zarr.json and the consolidated copy."""
    import json

    path = url / key / "zarr.json"
    doc = json.loads(path.read_text())
    doc["attributes"].update(changes)
    path.write_text(json.dumps(doc))
    root = json.loads((url / "zarr.json").read_text())
    if "consolidated_metadata" in root:
        root["consolidated_metadata"]["metadata"][key]["attributes"].update(changes)
        (url / "zarr.json").write_text(json.dumps(root))


@pytest.mark.parametrize(("attr", "value", "needle"), [
    ("n_views", 2, "attribute n_views is 2"), ("image_dim", 5, "array image has shape (4, 3, 4), but the attributes"),
    ("max_tokens", 4, "array text_tokens has shape"), ("object_unit_rows", 4, "attribute object_unit_rows is 4"),
    ("dtype", "float16", "attribute dtype is float16"), ("n_views", "3", "attribute n_views is '3'"),
    ("views", [6, 7], "attribute n_views is 3, but attribute views lists 2")])
def test_attributes_that_disagree_with_the_arrays_are_refused(tmp_path, attr: str, value, needle: str) -> None:
    from snare_features.store.summary import verify_store

    url = finished_group(tmp_path)
    edit_attrs(url, "g", **{attr: value})
    for open_group in (lambda: FeatureStore(url).group("g"), lambda: FeatureStore(url, writable=True).writer("g")):
        with pytest.raises(StoreError, match="group g: .*edited or damaged") as err:
            open_group()
        assert needle in str(err.value)
    (problem,) = verify_store(FeatureStore(url))
    assert needle in problem


def test_view_numbers_that_disagree_with_the_view_coordinate_fail_verify(tmp_path) -> None:
    from snare_features.store.summary import verify_store

    url = finished_group(tmp_path)
    edit_attrs(url, "g", views=[6, 7, 9])
    assert verify_store(FeatureStore(url)) == ["group g: attribute views is [6, 7, 9], but the view coordinate holds "
                                               "[6, 7, 8] (an edited attribute?)"]


def test_no_module_calls_a_private_method_of_the_writer_reader_or_store() -> None:
    """The writing protocol lives in GroupWriter alone: copy, the photo cache and import-legacy use its public
    operations, so no other module calls a private method of it (or of GroupReader, FeatureStore)."""
    import ast
    from pathlib import Path

    from snare_features.store import GroupReader, GroupWriter

    def private(cls: type) -> set[str]:
        return {n for n in vars(cls) if n.startswith("_") and not n.startswith("__")}

    root = Path(__file__).resolve().parents[1]
    allowed = {name: {"writer.py"} for name in private(GroupWriter)}
    allowed |= {name: {"reader.py", "writer.py"} for name in private(GroupReader)}
    allowed |= {name: {"feature_store.py"} for name in private(FeatureStore)}
    found = []
    for folder in ("snare_features", "magic_model", "cli", "benchmarks", "tests"):
        for path in sorted((root / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Attribute) and node.attr in allowed and path.name not in allowed[node.attr] \
                        and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                    found.append(f"{path.relative_to(root)}:{node.lineno}: .{node.attr}")
    assert len(allowed) > 10 and found == []
