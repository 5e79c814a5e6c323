"""A store others can share (issue 11), on real stores written by the real extraction: the xarray view and
what a plain xarray / zarr reader sees, consolidated metadata (after a run, after kill -9), the portable
encoder record (from another working directory), copy between stores (kill -9 and resume, verified), rm under
a lock, and stores written before any of this."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from conftest import (
    ROOT,
    SNARE_FEAT,
    TINY_CONFIG,
    make_screenshots,
    one_line_error,
    snare_feat_here,
    tiny_spec,
    unit_markers,
)

from snare_features.encoder_record import encoder_spec, file_sha256, load_group_encoder
from snare_features.errors import BadInputError
from snare_features.extract import ExtractConfig, run_extract
from snare_features.sources import ViewSource
from snare_features.store import FeatureStore, open_dataset
from snare_features.store.metadata import UNITS_ATTR
from snare_features.store.share import copy_store
from snare_features.store.summary import notes, upgrade, verify_store

xr = pytest.importorskip("xarray")

IDS = [f"{i:02d}" + "5e" * 15 for i in range(36)]
UNITS = {"object": 4, "text": 16}


def annotations(path: Path, ids: list[str], first: int = 0) -> Path:
    entries = [{"visual": i % 2 == 0, "annotation": f"shared thing {first + i}", "objects": [ids[i], ids[i + 1]],
                "ans": i % 2} for i in range(len(ids) - 1)]
    path.write_text(json.dumps(entries))
    return path


def config(tmp_path: Path, ids: list[str], name: str = "ann.json", store: str = "s.zarr", **kw) -> ExtractConfig:
    shots = tmp_path / "shots"
    if not shots.exists():
        make_screenshots(shots, IDS)
    ann = annotations(tmp_path / name, ids, IDS.index(ids[0]))
    defaults = dict(source=ViewSource(shots), annotations=[ann], encoder=tiny_spec(), store=str(tmp_path / store),
                    workers=0, unit_rows=UNITS, progress=False, dtype="float32")
    return ExtractConfig(**(defaults | kw))


def corrupt(tmp_path: Path, object_id: str, view: int) -> None:
    (tmp_path / "shots" / object_id / f"{object_id}-{view}.png").write_bytes(b"not a png")


def interrupted_store(tmp_path: Path) -> tuple[str, set[str]]:
    """24 objects with two bad ones (--skip-bad), then 12 more whose run stops at a bad image: one of their
    three units finished, two allocated and never finished; text units with unwritten rows at their ends."""
    make_screenshots(tmp_path / "shots", IDS)
    corrupt(tmp_path, IDS[2], 9)
    corrupt(tmp_path, IDS[9], 7)
    first = run_extract(config(tmp_path, IDS[:24], skip_bad=True))
    corrupt(tmp_path, IDS[30], 8)
    with pytest.raises(BadInputError, match="not a readable image"):
        run_extract(config(tmp_path, IDS[24:], name="more.json"))
    return str(tmp_path / "s.zarr"), set(first.bad)


def no_warnings_open(url: str, key: str, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return xr.open_zarr(url, group=key, **kw)


def test_xarray_view_holds_exactly_the_good_rows_and_equals_the_readers(tmp_path: Path) -> None:
    store, bad = interrupted_store(tmp_path)
    group = FeatureStore(store).group()
    objects, texts = group.rows("object"), group.rows("text")
    assert len(objects) == 24 - 2 + 4 and group.n_allocated("object") == 36 and bad == {IDS[2], IDS[9]}
    assert group.n_allocated("text") > len(texts)  # rows allocated for whole units, never written

    ds = open_dataset(store)
    ids = [i for i, _ in sorted(objects.items(), key=lambda kv: kv[1])]
    assert ds.object_id.values.tolist() == ids and ds.sizes["object"] == len(ids)
    assert sorted(ds.text.values.tolist()) == sorted(texts) and ds.sizes["text"] == len(texts)
    assert {"object_id", "text", "view"} <= set(ds.indexes) and ds.view.values.tolist() == list(range(6, 14))
    assert ds.image.dims == ("object", "view", "feature")
    assert np.isfinite(ds.image.values).all() and not bad & set(ds.object_id.values.tolist())
    some = [ids[5], ids[0], ids[-1]]
    np.testing.assert_array_equal(ds.image.sel(object_id=some).values, group.read_images(some))
    np.testing.assert_array_equal(ds.image.values, group.read_images(ids))
    chosen = sorted(texts)[:7]
    feats, sel = group.read_texts(chosen), ds.sel(text=chosen)
    cut = feats.tokens.shape[1]
    np.testing.assert_array_equal(sel.text_tokens.values[:, :cut], feats.tokens)
    np.testing.assert_array_equal(sel.text_token_id.values[:, :cut], feats.token_ids)
    np.testing.assert_array_equal(sel.text_length.values, feats.lengths)
    np.testing.assert_array_equal(sel.text_pooled.values, feats.pooled)
    assert set(ds.attrs["bad_objects"]) == bad and ds.attrs["encoder_key"] == group.key
    assert ds.attrs["weights_hash"] == group.attrs["weights_hash"] and ds.attrs["complete"] is False
    assert ds.attrs["model_config"] == json.loads(TINY_CONFIG.read_text())

    # A plain xarray reader: no warning, and the validity coordinates select the very same rows.
    plain = no_warnings_open(store, group.key)
    assert plain.sizes["object"] == 36 and {"object_valid", "object_id", "text_valid"} <= set(plain.coords)
    valid = plain.isel(object=plain.object_valid.values, text=plain.text_valid.values)
    assert valid.object_id.values.tolist() == ids
    assert sorted(valid.text.values.tolist()) == sorted(texts)
    np.testing.assert_array_equal(valid.image.values, ds.image.values)
    assert verify_store(FeatureStore(store))  # the unfinished units are reported, as before


def test_export_zarr_and_netcdf_are_the_view(tmp_path: Path) -> None:
    cfg = config(tmp_path, IDS[:10])
    run_extract(cfg)
    view = open_dataset(cfg.store)
    for fmt, out in (("zarr", tmp_path / "out.zarr"), ("netcdf", tmp_path / "out.nc")):
        result = snare_feat_here("export", "--store", cfg.store, "--format", fmt, "--out", out)
        assert result.returncode == 0, result.stderr
        got = (xr.open_zarr(out) if fmt == "zarr" else xr.open_dataset(out, engine="h5netcdf")).load()
        assert got.object_id.values.tolist() == view.object_id.values.tolist()
        np.testing.assert_array_equal(got.image.values, view.image.values)
        np.testing.assert_array_equal(got.text_tokens.values, view.text_tokens.values)
        assert got.attrs["encoder_key"] == view.attrs["encoder_key"] and got.view.values.tolist() == list(range(6, 14))
    one_line_error(snare_feat_here("export", "--store", cfg.store, "--format", "zarr", "--out", tmp_path / "out.zarr"),
                   "out.zarr", "exists")


WRITER = """
import sys, json
sys.path.insert(0, {tests!r})
from conftest import tiny_spec
from pathlib import Path
from snare_features.extract import ExtractConfig, run_extract
from snare_features.sources import ViewSource
cfg = ExtractConfig(source=ViewSource(Path({shots!r})), annotations=[Path({ann!r})], encoder=tiny_spec(),
                    store={store!r}, workers=0, unit_rows={units!r}, progress=False, dtype="float32", batch_size=8)
print(json.dumps(run_extract(cfg).as_dict()))
"""


def markers(store: Path, kind: str = "object") -> list[Path]:
    return unit_markers(store, kind)


def root_doc(store: Path) -> dict:
    return json.loads((store / "zarr.json").read_text())


def test_consolidated_after_extract_and_a_killed_extract_still_opens(tmp_path: Path) -> None:
    ids = [f"{i:02d}" + "7a" * 15 for i in range(64)]  # 16 object units of 4
    make_screenshots(tmp_path / "shots", ids)
    ann = annotations(tmp_path / "ann.json", ids)
    store = tmp_path / "killed.zarr"
    script = WRITER.format(tests=str(ROOT / "tests"), shots=str(tmp_path / "shots"), ann=str(ann), store=str(store),
                           units=UNITS)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    deadline = time.time() + 180
    while len(markers(store)) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 <= len(markers(store)) < 16, "the run must be killed mid-way"
    doc = root_doc(store)
    key = FeatureStore(store).keys()[0]
    assert "consolidated_metadata" in doc  # written once the run had planned: shapes are final for the run
    assert key not in doc["attributes"].get(UNITS_ATTR, {})  # no marker snapshot: readers read the markers

    group = FeatureStore(store).group()
    finished = group.rows("object")
    assert len(finished) == 4 * len(markers(store))
    plain = no_warnings_open(str(store), key)
    assert plain.sizes["object"] == 64
    ds = open_dataset(store)
    assert set(ds.object_id.values.tolist()) == set(finished)
    # Plain readers see every finished row; a unit caught between its validity and its marker has whole rows.
    valid = plain.isel(object=plain.object_valid.values)
    extra = set(valid.object_id.values.tolist()) - set(finished)
    assert set(finished) <= set(valid.object_id.values.tolist()) and len(extra) <= 4
    assert np.isfinite(valid.image.values).all()

    summary = run_extract(ExtractConfig(source=ViewSource(tmp_path / "shots"), annotations=[ann], encoder=tiny_spec(),
                                        store=str(store), workers=0, unit_rows=UNITS, progress=False,
                                        dtype="float32", batch_size=8))
    assert summary.objects_encoded == 64 - len(finished)
    doc = root_doc(store)
    snap = doc["attributes"][UNITS_ATTR][key]
    assert len(snap["object"]) == 16 and snap["force"] is None
    assert set(doc["consolidated_metadata"]["metadata"]) >= {key, f"{key}/image", f"{key}/object_valid"}
    assert verify_store(FeatureStore(store)) == [] and notes(FeatureStore(store)) == []
    plain = no_warnings_open(str(store), key, consolidated=True)
    assert bool(plain.object_valid.values.all()) and plain.sizes["object"] == 64


def test_one_metadata_document_opens_a_store_from_memory_and_file_urls(tmp_path: Path, monkeypatch) -> None:
    from fsspec.implementations.local import LocalFileSystem
    from fsspec.implementations.memory import MemoryFileSystem
    from zarr.storage import LocalStore

    cfg = config(tmp_path, IDS[:10])
    run_extract(cfg)
    memory = f"memory://share-{os.getpid()}/s.zarr"
    copy_store(cfg.store, memory)
    reads: list[str] = []
    for cls in (MemoryFileSystem, LocalFileSystem):
        original = cls.cat_file

        def cat_file(self, path, *a, _original=original, **k):
            reads.append(str(path))
            return _original(self, path, *a, **k)

        monkeypatch.setattr(cls, "cat_file", cat_file)
    get = LocalStore.get

    async def local_get(self, key, *a, **k):
        reads.append(key)
        return await get(self, key, *a, **k)

    monkeypatch.setattr(LocalStore, "get", local_get)
    for url in (memory, f"file://{cfg.store}"):
        reads.clear()
        group = FeatureStore(url).group()
        assert len(group.rows("object")) == 10 and len(group.rows("text")) == 9
        meta = [r for r in reads if r.endswith(".json")]
        assert len(meta) == 1 and meta[0].endswith("s.zarr/zarr.json"), reads  # no node metadata, no marker
        reads.clear()
        ds = xr.open_zarr(url, group=group.key, zarr_format=3, consolidated=True)
        meta = [r for r in reads if r.endswith(".json")]
        assert len(meta) == 1 and meta[0].endswith("zarr.json") and group.key not in meta[0], reads
        assert ds.sizes["object"] == 12
    np.testing.assert_array_equal(open_dataset(memory).image.values, open_dataset(cfg.store).image.values)
    MemoryFileSystem().rm(f"/share-{os.getpid()}", recursive=True)


def test_simplecache_reads_a_store_through_a_local_cache(tmp_path: Path) -> None:
    cfg = config(tmp_path, IDS[:10])
    run_extract(cfg)
    cache = tmp_path / "cache"
    url = f"simplecache::file://{cfg.store}"
    store = FeatureStore(url, simplecache={"cache_storage": str(cache)})
    ds = open_dataset(store)
    np.testing.assert_array_equal(ds.image.values, open_dataset(cfg.store).image.values)
    assert store.group().read_images(IDS[:3]).shape == (3, 8, 32) and any(cache.iterdir())
    plain = no_warnings_open(url, ds.attrs["encoder_key"], storage_options={"simplecache": {
        "cache_storage": str(tmp_path / "cache2")}})
    assert int(plain.object_valid.values.sum()) == 10
    copied = copy_store(url, str(tmp_path / "copy.zarr"))  # copy reads through the cache too
    assert copied[0]["object_units_copied"] == 3 and verify_store(FeatureStore(tmp_path / "copy.zarr")) == []


def save_weights(path: Path, bump: float = 0.0) -> Path:
    """A checkpoint of the tiny model (its fixed random init), a state dict as `--pretrained PATH` loads."""
    from snare_features.encoders import load_encoder

    model = load_encoder(tiny_spec()).model
    state = model.state_dict()
    if bump:
        state["logit_scale"] = state["logit_scale"] + bump
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return path


def test_encoder_record_resolves_from_another_directory_and_refuses_a_wrong_file(tmp_path: Path, monkeypatch) -> None:
    work, elsewhere = tmp_path / "work", tmp_path / "elsewhere"
    elsewhere.mkdir()
    save_weights(work / "weights" / "w.pt")
    save_weights(tmp_path / "other.pt", bump=0.5)
    (work / "cfg").mkdir()
    shutil.copy(TINY_CONFIG, work / "cfg" / "tiny-clip.json")
    make_screenshots(work / "shots", IDS[:12])
    annotations(work / "a.json", IDS[:6])
    common = ["--model", "cfg/tiny-clip.json", "--pretrained", "weights/w.pt", "--workers", "0", "--dtype", "float32"]
    result = snare_feat_here("extract", "--screenshots", "shots", "--annotations", "a.json", "--store", "s.zarr",
                             *common, "--json", cwd=work)
    assert result.returncode == 0, result.stderr
    key = json.loads(result.stdout.splitlines()[-1])["encoder_key"]
    store = str(work / "s.zarr")
    attrs = FeatureStore(store).group(key).attrs
    sha = hashlib.sha256((work / "weights" / "w.pt").read_bytes()).hexdigest()
    assert attrs["pretrained"] == "weights/w.pt" and attrs["pretrained_path"] == str(work / "weights" / "w.pt")
    assert attrs["pretrained_sha256"] == sha == file_sha256(work / "weights" / "w.pt") != attrs["weights_hash"]
    assert attrs["model_path"] == str(work / "cfg" / "tiny-clip.json")
    assert attrs["model_config"] == json.loads(TINY_CONFIG.read_text())

    monkeypatch.chdir(elsewhere)  # relative paths of the run mean nothing here
    group = FeatureStore(store).group(key)
    spec = encoder_spec(group)
    assert spec.pretrained == str(work / "weights" / "w.pt") and spec.model == str(work / "cfg" / "tiny-clip.json")
    assert load_group_encoder(group, device="cpu").key(tuple(range(6, 14)), "float32") == key
    with pytest.raises(BadInputError, match=f"sha256 is {file_sha256(tmp_path / 'other.pt')}.*sha256 {sha}"):
        encoder_spec(group, pretrained=str(tmp_path / "other.pt"))
    (work / "cfg" / "tiny-clip.json").unlink()  # the config is rebuilt from the record
    shutil.move(work / "weights" / "w.pt", tmp_path / "moved.pt")
    with pytest.raises(BadInputError, match=f"sha256 {sha}\\) are not here; pass --pretrained"):
        encoder_spec(group)
    spec = encoder_spec(group, pretrained=str(tmp_path / "moved.pt"))
    assert Path(spec.model).name == "tiny-clip.json" and Path(spec.model).exists()
    assert load_group_encoder(group, pretrained=str(tmp_path / "moved.pt"), device="cpu").spec.model == spec.model

    # A later extract into the same group, from elsewhere, with nothing but the key (and where the weights went).
    annotations(tmp_path / "more.json", IDS[5:12], 5)
    args = ["extract", "--encoder", key, "--annotations", tmp_path / "more.json", "--screenshots", work / "shots",
            "--store", store, "--workers", "0"]
    one_line_error(snare_feat_here(*args, cwd=elsewhere), "weights/w.pt", sha, "--pretrained")
    one_line_error(snare_feat_here(*args, "--views", "0-3", cwd=elsewhere), "--views 0-3", "6-13", "--encoder")
    one_line_error(snare_feat_here(*args, "--pretrained", tmp_path / "other.pt", cwd=elsewhere), "other.pt", sha)
    result = snare_feat_here(*args, "--pretrained", tmp_path / "moved.pt", "--json", cwd=elsewhere)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout.splitlines()[-1])
    assert summary["encoder_key"] == key and summary["objects_encoded"] == 6 and summary["texts_encoded"] == 6
    assert FeatureStore(store).keys() == [key] and len(FeatureStore(store).group().object_ids()) == 12


def copy_cmd(src: str, dst: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    return subprocess.Popen([str(SNARE_FEAT), "copy", src, dst, "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def test_copy_killed_mid_way_resumes_by_unit_and_verifies(tmp_path: Path) -> None:
    cfg = config(tmp_path, IDS[:24])
    run_extract(cfg)
    src, dst = Path(cfg.store), tmp_path / "dst.zarr"
    key = FeatureStore(src).keys()[0]
    chunk = src / key / "image" / "c" / "3" / "0" / "0"  # unit 3 of the object rows
    data = chunk.read_bytes()
    chunk.unlink()
    os.mkfifo(chunk)  # the copy blocks reading it: killed mid-way, every time
    proc = copy_cmd(str(src), f"file://{dst}")
    deadline = time.time() + 120
    while len(markers(dst)) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    chunk.unlink()
    chunk.write_bytes(data)
    assert [p.name for p in markers(dst)] == ["0000000.json", "0000001.json", "0000002.json"]
    half = open_dataset(dst)  # a reader of the destination sees whole units only
    assert half.sizes["object"] == 12 and half.sizes["text"] == 0
    plain = no_warnings_open(str(dst), key)
    assert int(plain.object_valid.values.sum()) == 12

    result = snare_feat_here("copy", src, f"file://{dst}", "--json")
    assert result.returncode == 0, result.stderr
    (summary,) = json.loads(result.stdout.splitlines()[-1])
    assert (summary["object_units_copied"], summary["object_units_skipped"]) == (3, 3)
    assert summary["text_units_copied"] == 2 and summary["problems"] == []
    assert snare_feat_here("verify", "--store", dst).returncode == 0
    a, b = open_dataset(src), open_dataset(dst)
    xr.testing.assert_equal(a.drop_attrs(), b.drop_attrs())
    assert {k: v for k, v in a.attrs.items() if k != "store"} == {k: v for k, v in b.attrs.items() if k != "store"}
    again = copy_store(str(src), str(dst))
    assert again[0]["object_units_copied"] == 0 and again[0]["text_units_copied"] == 0  # nothing left to copy

    run_extract(config(tmp_path, IDS[:24], store="other.zarr"))  # the same group, written there by its own run
    one_line_error(snare_feat_here("copy", src, tmp_path / "other.zarr"), "other.zarr", "unit 0 holds other rows")


def test_rm_is_refused_under_a_lock_then_removes_the_group(tmp_path: Path) -> None:
    cfg = config(tmp_path, IDS[:8])
    run_extract(cfg)
    run_extract(config(tmp_path, IDS[:8], encoder=tiny_spec("bf16")))
    store = FeatureStore(cfg.store, writable=True)
    key, other = store.keys()[0], store.keys()[1]
    with store.lock(key):  # a live writer (this process) holds the group
        one_line_error(snare_feat_here("rm", "--encoder", key, "--store", cfg.store), key, "being written by pid")
    one_line_error(snare_feat_here("rm", "--encoder", "nope", "--store", cfg.store), "no encoder group 'nope'")
    result = snare_feat_here("rm", "--encoder", key, "--store", cfg.store)
    assert result.returncode == 0, result.stderr
    reader = FeatureStore(cfg.store)
    assert reader.keys() == [other] == FeatureStore(cfg.store, writable=True).keys(fresh=True)
    assert not (Path(cfg.store) / key).exists() and not (Path(cfg.store) / "_units" / key).exists()
    assert list(root_doc(Path(cfg.store))["attributes"][UNITS_ATTR]) == [other]
    assert verify_store(reader) == [] and len(open_dataset(cfg.store).object_id) == 8


def test_force_turns_released_rows_invalid_for_plain_readers(tmp_path: Path) -> None:
    cfg = config(tmp_path, IDS[:12])
    run_extract(cfg)
    run_extract(config(tmp_path, IDS[:12], force=True))
    group = FeatureStore(cfg.store).group()
    plain = no_warnings_open(cfg.store, group.key)
    assert plain.sizes["object"] == 24  # each replacement went to a free unit
    valid = plain.isel(object=plain.object_valid.values, text=plain.text_valid.values)
    assert sorted(valid.object_id.values.tolist()) == sorted(IDS[:12])  # no id twice, none missing
    np.testing.assert_array_equal(plain.object_valid.values, group.valid_mask("object"))
    np.testing.assert_array_equal(plain.text_valid.values, group.valid_mask("text"))
    assert verify_store(FeatureStore(cfg.store)) == []


def make_old(store: Path) -> None:
    """The store as snare-feat wrote it before issue 11: no validity arrays, no view coordinate, no coordinates
    attributes, no consolidated metadata or marker snapshot."""
    key = FeatureStore(store).keys()[0]
    for name in ("object_valid", "text_valid", "view"):
        shutil.rmtree(store / key / name)
    for name in ("image", "text_tokens", "text_length", "text_token_id", "text_pooled"):
        path = store / key / name / "zarr.json"
        doc = json.loads(path.read_text())
        doc["attributes"] = {}
        path.write_text(json.dumps(doc))
    (store / "zarr.json").write_text(json.dumps({"attributes": {"snare_feat_store": 1}, "zarr_format": 3,
                                                 "node_type": "group"}))


def test_a_store_written_before_opens_as_today_and_upgrade_adds_what_it_lacks(tmp_path: Path) -> None:
    cfg = config(tmp_path, IDS[:12])
    run_extract(cfg)
    before = open_dataset(cfg.store)
    make_old(Path(cfg.store))
    old = FeatureStore(cfg.store)
    assert not old.consolidated and not old.group().has_validity()
    assert verify_store(old) == [] and len(notes(old)) == 2
    xr.testing.assert_identical(open_dataset(cfg.store).drop_attrs(), before.drop_attrs())
    result = snare_feat_here("verify", "--store", cfg.store)
    assert result.returncode == 0 and "note:" in result.stdout and "--upgrade" in result.stdout, result.stdout
    # An extract into the old group adds the validity arrays from the markers, then its own rows.
    run_extract(config(tmp_path, IDS[:16], name="more.json"))
    group = FeatureStore(cfg.store).group()
    assert group.has_validity() and FeatureStore(cfg.store).consolidated
    np.testing.assert_array_equal(group.array("object_valid")[:], group.valid_mask("object"))
    make_old(Path(cfg.store))
    assert any("validity arrays" in line for line in upgrade(cfg.store))
    plain = no_warnings_open(cfg.store, group.key)
    assert sorted(plain.isel(object=plain.object_valid.values).object_id.values.tolist()) == sorted(IDS[:16])
    assert notes(FeatureStore(cfg.store)) == [] and zarr.open_group(cfg.store, mode="r").attrs[UNITS_ATTR]


@pytest.mark.parametrize("damage", ["missing", "truncated"])
def test_copy_verify_and_export_refuse_a_finished_unit_with_a_missing_or_damaged_chunk(tmp_path: Path,
                                                                                        damage: str) -> None:
    cfg = config(tmp_path, IDS[:12])
    run_extract(cfg)
    src, dst = Path(cfg.store), tmp_path / "dst.zarr"
    key = FeatureStore(src).keys()[0]
    chunk = src / key / "text_tokens" / "c" / "0" / "0" / "0"
    if damage == "missing":
        chunk.unlink()
    else:
        chunk.write_bytes(chunk.read_bytes()[:-7])
    named = f"{key}: text_tokens: text unit 0: chunk {key}/text_tokens/c/0/0/0"
    result = snare_feat_here("verify", "--store", src)
    assert result.returncode == 1 and named in result.stdout, result.stdout
    one_line_error(snare_feat_here("copy", src, dst), named)
    assert not markers(dst, "text")  # the destination's unit is not marked finished with the hole in it
    for fmt, out in (("h5", "f.h5"), ("zarr", "f.zarr"), ("netcdf", "f.nc")):
        one_line_error(snare_feat_here("export", "--store", src, "--format", fmt, "--out", tmp_path / out), named)
        assert not (tmp_path / out).exists()


def half_remove(store: Path, key: str, monkeypatch, files: int) -> None:
    """`rm` killed after removing `files` files of the group (the process dies: nothing after runs)."""
    import fsspec.implementations.local as local

    from snare_features.store.share import remove_group

    class Killed(BaseException):
        pass

    left, original = [files], shutil.rmtree

    def rmtree(path, *args, **kw) -> None:
        for f in sorted(p for p in Path(path).rglob("*") if p.is_file()):
            if not left[0]:
                raise Killed
            f.unlink()
            left[0] -= 1
        original(path)

    with monkeypatch.context() as m:
        m.setattr(local.shutil, "rmtree", rmtree)
        with pytest.raises(Killed):
            remove_group(str(store), key)


@pytest.mark.parametrize("files", [0, 3, 20])
def test_rm_killed_mid_way_leaves_a_store_every_command_copes_with_and_rm_finishes(tmp_path: Path, monkeypatch,
                                                                                  files: int) -> None:
    cfg = config(tmp_path, IDS[:8])
    key = run_extract(cfg).encoder_key  # the group the command below extracts again
    other = run_extract(config(tmp_path, IDS[:8], encoder=tiny_spec("bf16"))).encoder_key
    store = Path(cfg.store)
    half_remove(store, key, monkeypatch, files)
    check_half_removed(tmp_path, store, key, other, cfg)


def test_a_group_half_removed_by_an_older_rm_is_named_and_rm_finishes_it(tmp_path: Path) -> None:
    """What a kill -9 of an older `rm` (no removal marker) left: the group's zarr.json gone, arrays and markers
    left behind (`rm` said "no encoder group", `extract` raised zarr's ContainsArrayError)."""
    cfg = config(tmp_path, IDS[:8])
    key = run_extract(cfg).encoder_key  # the group the command below extracts again
    other = run_extract(config(tmp_path, IDS[:8], encoder=tiny_spec("bf16"))).encoder_key
    store = Path(cfg.store)
    (store / key / "zarr.json").unlink()
    (store / key / "image" / "zarr.json").unlink()
    doc = root_doc(store)
    doc.pop("consolidated_metadata")
    (store / "zarr.json").write_text(json.dumps(doc))
    check_half_removed(tmp_path, store, key, other, cfg)


def check_half_removed(tmp_path: Path, store: Path, key: str, other: str, cfg: ExtractConfig) -> None:
    finish = f"snare-feat rm --encoder {key}"
    info = snare_feat_here("info", "--store", store, "--json")
    assert info.returncode == 0 and [g["key"] for g in json.loads(info.stdout)] == [other], info.stderr
    verify = snare_feat_here("verify", "--store", store)
    assert verify.returncode == 1 and f"group {key} is half removed" in verify.stdout and finish in verify.stdout
    one_line_error(snare_feat_here("export", "--store", store, "--encoder", key, "--out", tmp_path / "x.h5"), finish)
    args = ["--screenshots", tmp_path / "shots", "--annotations", cfg.annotations[0], "--model", TINY_CONFIG,
            "--pretrained", "none", "--workers", "0", "--dtype", "float32", "--precision", "fp32", "--store", store]
    one_line_error(snare_feat_here("extract", *args), "half removed", finish)
    result = snare_feat_here("rm", "--encoder", key, "--store", store)
    assert result.returncode == 0, result.stderr
    assert FeatureStore(store).keys() == [other] and verify_store(FeatureStore(store)) == []
    assert not (store / key).exists() and not (store / "_units" / key).exists()
    assert snare_feat_here("extract", *args).returncode == 0
    assert sorted(FeatureStore(store).keys()) == sorted([key, other]) and verify_store(FeatureStore(store)) == []


def test_copy_holds_the_source_lock_so_extract_force_and_rm_wait_for_it(tmp_path: Path) -> None:
    cfg = config(tmp_path, IDS[:24])
    run_extract(cfg)
    src, dst = Path(cfg.store), tmp_path / "dst.zarr"
    key = FeatureStore(src).keys()[0]
    chunk = src / key / "image" / "c" / "3" / "0" / "0"
    data = chunk.read_bytes()
    chunk.unlink()
    os.mkfifo(chunk)  # the copy blocks reading unit 3: mid-way, every time
    proc = copy_cmd(str(src), str(dst))
    try:
        deadline = time.time() + 120
        while len(markers(dst)) < 3 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.01)
        assert proc.poll() is None, proc.communicate()
        extract = ["extract", "--screenshots", tmp_path / "shots", "--annotations", cfg.annotations[0], "--model",
                   TINY_CONFIG, "--pretrained", "none", "--workers", "0", "--dtype", "float32", "--precision", "fp32",
                   "--store", src]
        one_line_error(snare_feat_here(*extract, "--force"), key, f"being written by pid {proc.pid}")
        one_line_error(snare_feat_here("rm", "--encoder", key, "--store", src), key, f"being written by pid {proc.pid}")
        fifo = chunk.with_name("fifo")
        chunk.rename(fifo)
        chunk.write_bytes(data)
        with open(fifo, "wb") as f:  # the blocked read gets the chunk's bytes
            f.write(data)
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    finally:
        if proc.poll() is None:  # never left blocked on the FIFO
            proc.kill()
            proc.wait()
    (summary,) = json.loads(out.splitlines()[-1])
    assert summary["object_units_copied"] == 6 and summary["problems"] == []
    assert verify_store(FeatureStore(dst)) == [] and FeatureStore(dst).group().rows("object") == \
        FeatureStore(src).group().rows("object")
    assert snare_feat_here("rm", "--encoder", key, "--store", src).returncode == 0  # the lock went with the copy


def test_writing_through_a_caching_file_system_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    cfg = config(tmp_path, IDS[:4])
    run_extract(cfg)
    dst = tmp_path / "dst.zarr"
    for protocol in ("simplecache", "filecache", "blockcache"):
        one_line_error(snare_feat_here("copy", cfg.store, f"{protocol}::file://{dst}"), f"{protocol}::", f"file://{dst}")
        assert not dst.exists()  # no partial destination
    args = ["--screenshots", tmp_path / "shots", "--model", TINY_CONFIG, "--pretrained", "none", "--workers", "0"]
    one_line_error(snare_feat_here("extract", *args, "--store", f"simplecache::file://{dst}"), "simplecache::")
    assert not dst.exists()
    assert copy_store(f"simplecache::file://{cfg.store}", str(dst))[0]["problems"] == []  # reading through it is fine


def test_copy_of_every_group_skips_those_being_written_or_left_unfinished(tmp_path: Path) -> None:
    from snare_features.store import GroupSpec

    spec = GroupSpec(views=(6, 7), image_dim=4, text_width=3, embed_dim=4, max_tokens=5, dtype="float32",
                     unit_rows={"object": 2, "text": 2})
    src = FeatureStore(tmp_path / "src.zarr", writable=True)
    for key in ("busy", "done", "half"):
        group = src.create_group(key, spec)
        plans, _ = group.plan("object", ["a", "b", "c"])
        for plan in plans[: 1 if key == "half" else None]:  # "half": an interrupted run's unit left
            group.write_objects(plan, np.ones((len(plan.ids), 2, 4), np.float32), {})
    with src.lock("busy"):
        results = copy_store(str(tmp_path / "src.zarr"), str(tmp_path / "dst.zarr"))
    skipped = {r["key"]: r["skipped"] for r in results if "skipped" in r}
    assert [r["key"] for r in results if "skipped" not in r] == ["done"]
    assert "being written by pid" in skipped["busy"] and "incomplete" in skipped["half"]
    assert FeatureStore(tmp_path / "dst.zarr").keys() == ["done"]
