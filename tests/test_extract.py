"""Extraction into the store: equality with direct encoding, incremental reruns, bad input, an interrupted or
out-of-disk --force, Ctrl-C, read-only stores, kill -9 and resume, concurrent writers, and the full 9,260 real
SNARE annotations."""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import (
    ROOT,
    SNARE,
    SNARE_FEAT,
    TINY_CONFIG,
    interruptible,
    make_screenshots,
    one_line_error,
    snare_feat,
    snare_feat_here,
    tiny_spec,
    unit_markers,
)
from PIL import Image

from snare_features.encoders import load_encoder
from snare_features.errors import BadInputError, MissingFeaturesError, StoreError
from snare_features.extract import ExtractConfig, run_extract
from snare_features.sources import ViewSource, load_rgb
from snare_features.store import FeatureStore
from snare_features.store.summary import verify_store

IDS = [f"{i:02d}" + "ab" * 15 for i in range(24)]
SMALL_UNITS = {"object": 4, "text": 16}


def annotations_file(path: Path, ids: list[str]) -> Path:
    entries = [{"visual": i % 2 == 0, "annotation": f"the object number {i}", "objects": [ids[i], ids[i + 1]],
                "ans": i % 2} for i in range(len(ids) - 1)]
    path.write_text(json.dumps(entries))
    return path


def config(tmp_path: Path, store: str = "s.zarr", **kw) -> ExtractConfig:
    shots = tmp_path / "shots"
    if not shots.exists():
        make_screenshots(shots, IDS)
    ann = annotations_file(tmp_path / "ann.json", IDS)
    defaults = dict(source=ViewSource(shots), annotations=[ann], encoder=tiny_spec(), store=str(tmp_path / store),
                    workers=0, unit_rows=SMALL_UNITS, progress=False, dtype="float32")
    return ExtractConfig(**(defaults | kw))


def arrays(store_path: Path) -> dict[str, np.ndarray]:
    group = FeatureStore(store_path).group()
    names = ("object_id", "image", "text", "text_tokens", "text_length", "text_token_id", "text_pooled")
    return {name: group.array(name)[:] for name in names}


def assert_same_store(a: Path, b: Path) -> None:
    left, right = arrays(a), arrays(b)
    for name in left:
        np.testing.assert_array_equal(left[name], right[name], err_msg=name)


def test_store_rows_equal_direct_encoding(tmp_path):
    cfg = config(tmp_path, batch_size=16)
    summary = run_extract(cfg)
    assert (summary.objects_encoded, summary.texts_encoded) == (24, 23)
    group = FeatureStore(cfg.store).group(summary.encoder_key)
    enc = load_encoder(tiny_spec())
    views = torch.stack([enc.preprocess(load_rgb(tmp_path / "shots" / IDS[5] / f"{IDS[5]}-{k}.png"))
                         for k in range(6, 14)])
    np.testing.assert_allclose(group.read_images([IDS[5]])[0], enc.encode_images(views), atol=1e-5)
    texts = ["the object number 3", "the object number 0"]
    feats = group.read_texts(texts)
    with torch.inference_mode():
        pooled = enc.model.encode_text(enc.tokenizer(texts)).numpy()
    np.testing.assert_allclose(feats.pooled, pooled, atol=1e-5)
    assert feats.tokens.shape == (2, int(feats.lengths.max()), enc.text_width)
    assert verify_store(FeatureStore(cfg.store)) == []


def test_float16_default_and_chunks_of_a_megabyte(tmp_path):
    cfg = config(tmp_path, dtype="float16", unit_rows=None)
    run_extract(cfg)
    group = FeatureStore(cfg.store).group()
    image = group.array("image")
    assert image.dtype == np.float16 and image.metadata.dimension_names == ("object", "view", "feature")
    assert np.prod(image.chunks) * 2 >= 2**20 and np.prod(group.array("text_tokens").chunks) * 2 >= 2**20
    xr = pytest.importorskip("xarray")
    ds = xr.open_zarr(cfg.store, group=group.key, consolidated=False)
    assert ds["image"].dims == ("object", "view", "feature")


def test_rerun_encodes_only_what_is_new_and_force_redoes(tmp_path):
    first = config(tmp_path)
    first.annotations = [annotations_file(tmp_path / "part.json", IDS[:10])]
    run_extract(first)
    second = run_extract(config(tmp_path))
    assert (second.objects_encoded, second.objects_skipped) == (14, 10)
    assert (second.texts_encoded, second.texts_skipped) == (14, 9)
    again = run_extract(config(tmp_path))
    assert (again.objects_encoded, again.texts_encoded) == (0, 0)
    forced = run_extract(config(tmp_path, force=True))
    assert forced.objects_encoded == 24 and forced.objects_skipped == 0
    assert sorted(FeatureStore(tmp_path / "s.zarr").group().object_ids()) == sorted(IDS)


def test_bad_images_are_named_and_skip_bad_records_them(tmp_path):
    cfg = config(tmp_path)
    (tmp_path / "shots" / IDS[6] / f"{IDS[6]}-9.png").write_bytes(b"not a png")
    (tmp_path / "shots" / IDS[13] / f"{IDS[13]}-7.png").unlink()
    with pytest.raises(BadInputError, match=f"{IDS[13]}-7.png: view image not found"):
        run_extract(cfg)  # a missing view is found before anything is encoded: no empty group is left
    assert FeatureStore(cfg.store, writable=True).keys() == []
    make_screenshots(tmp_path / "shots", [IDS[13]], views=[7])
    with pytest.raises(BadInputError, match=f"{IDS[6]}-9.png: not a readable image"):
        run_extract(cfg)
    group = FeatureStore(cfg.store).group()
    assert set(group.object_ids()) == set(IDS[:4])  # the units before the bad one are kept
    (tmp_path / "shots" / IDS[13] / f"{IDS[13]}-7.png").unlink()
    summary = run_extract(config(tmp_path, skip_bad=True))
    assert set(summary.bad) == {IDS[6], IDS[13]} and "view image not found" in summary.bad[IDS[13]]
    group = FeatureStore(cfg.store).group()
    assert set(group.object_ids()) == set(IDS) - {IDS[6], IDS[13]}
    assert set(group.bad()) == {IDS[6], IDS[13]}
    with pytest.raises(MissingFeaturesError, match="recorded as bad"):
        group.read_images([IDS[6]])
    assert verify_store(FeatureStore(cfg.store)) == []  # bad rows are excused, never zero/random


def test_retry_bad_encodes_the_fixed_objects_and_leaves_every_other_unit_as_it_is(tmp_path):
    """A bad object stayed bad: after its file was fixed only --force (every unit) re-encoded it. --retry-bad
    replaces only the units holding bad rows: the fixed object is encoded, as a clean run would, every other unit
    keeps its marker, a rerun does nothing, and one still bad stays recorded (with --skip-bad)."""
    cfg = config(tmp_path, skip_bad=True)
    make_screenshots(tmp_path / "shots", IDS)
    good_file = (tmp_path / "shots" / IDS[6] / f"{IDS[6]}-9.png").read_bytes()
    (tmp_path / "shots" / IDS[6] / f"{IDS[6]}-9.png").write_bytes(b"not a png")
    (tmp_path / "shots" / IDS[17] / f"{IDS[17]}-8.png").write_bytes(b"not a png either")
    assert set(run_extract(cfg).bad) == {IDS[6], IDS[17]}
    info = snare_feat_here("info", "--store", cfg.store)
    assert "--retry-bad" in info.stdout and "2 bad object(s)" in info.stdout
    markers_before = {p.name: p.read_bytes() for p in unit_markers(Path(cfg.store), "object")}
    (tmp_path / "shots" / IDS[6] / f"{IDS[6]}-9.png").write_bytes(good_file)  # fixed; IDS[17] still bad
    assert run_extract(cfg).objects_encoded == 0  # a plain rerun leaves a bad object bad, as before

    summary = run_extract(replace(cfg, retry_bad=True))
    assert summary.objects_encoded + len(summary.bad) == 2 * SMALL_UNITS["object"]  # the two units holding them
    assert set(summary.bad) == {IDS[17]}
    group = FeatureStore(cfg.store).group()
    assert set(group.bad()) == {IDS[17]} and set(group.object_ids()) == set(IDS) - {IDS[17]}
    assert group.pending_force() is None and verify_store(FeatureStore(cfg.store)) == []
    markers_after = {p.name: p.read_bytes() for p in unit_markers(Path(cfg.store), "object")}
    bad_units = {f"{6 // 4:07d}.json", f"{17 // 4:07d}.json"}
    assert {k: v for k, v in markers_after.items() if k not in bad_units and k in markers_before} == {
        k: v for k, v in markers_before.items() if k not in bad_units}  # every other unit untouched
    clean = run_extract(config(tmp_path, store="clean.zarr", skip_bad=True))
    assert set(clean.bad) == {IDS[17]}
    want = FeatureStore(tmp_path / "clean.zarr").group()
    ids = sorted(set(IDS) - {IDS[17]})
    np.testing.assert_array_equal(group.read_images(ids), want.read_images(ids))  # as a clean run encodes them
    assert run_extract(replace(cfg, retry_bad=True)).objects_encoded == 3  # the unit still holding a bad row


def test_view_resized_past_the_pixel_limit_is_one_line_or_skipped_as_bad(tmp_path):
    """A 4000 x 1 view is 4,000 pixels, but the tiny encoder resizes it to 256000 x 64 (16 MP), over
    --max-pixels 100000: one line naming the file; with --skip-bad the object is recorded as bad."""
    cfg = config(tmp_path)
    long = tmp_path / "shots" / IDS[3] / f"{IDS[3]}-8.png"
    Image.new("RGB", (4000, 1), (9, 9, 9)).save(long)
    store = tmp_path / "cli.zarr"
    args = ("extract", "--screenshots", tmp_path / "shots", "--annotations", cfg.annotations[0], "--store", store,
            "--model", TINY_CONFIG, "--pretrained", "none", "--workers", "0", "--max-pixels", "100000")
    one_line_error(snare_feat_here(*args), f"{long}: image is 4000x1", "256000x64", "--max-pixels")
    skipped = snare_feat_here(*args, "--skip-bad")
    assert skipped.returncode == 0, skipped.stderr
    assert set(FeatureStore(store).group().bad()) == {IDS[3]}


@pytest.mark.parametrize("text", ["the object number 1\x00", "the object number \udcff"], ids=["nul", "surrogate"])
def test_text_a_store_cannot_keep_is_refused_before_anything_is_written(tmp_path, text):
    """A trailing NUL was dropped when stored, so every extract added the text again (verify then failed on a
    duplicate text id); a lone surrogate raised from writer.plan after allocating a unit. Both are refused when
    the annotations load: one line, the store as it was, no unfinished unit."""
    cfg = config(tmp_path)
    run_extract(cfg)
    before = {p.relative_to(tmp_path): p.read_bytes() for p in sorted((tmp_path / "s.zarr").rglob("*")) if p.is_file()}
    ann = json.loads(cfg.annotations[0].read_text())
    ann.append({"annotation": text, "objects": [IDS[0], IDS[1]], "ans": 0, "visual": True})
    cfg.annotations[0].write_text(json.dumps(ann))
    for _ in range(2):
        with pytest.raises(BadInputError, match=r"ann\.json: entry 23: 'annotation' .* holds "):
            run_extract(cfg)
    after = {p.relative_to(tmp_path): p.read_bytes() for p in sorted((tmp_path / "s.zarr").rglob("*")) if p.is_file()}
    assert after == before
    assert verify_store(FeatureStore(cfg.store)) == []
    one_line_error(snare_feat_here("extract", "--screenshots", tmp_path / "shots", "--annotations", cfg.annotations[0],
                                   "--store", cfg.store, "--model", TINY_CONFIG, "--pretrained", "none"), "entry 23")


@pytest.mark.parametrize("layout", ["screenshots", "views-dir"])
def test_fifo_named_like_a_view_is_a_bad_view_not_a_hang(tmp_path, layout):
    """Opening a FIFO blocks until something writes to it: extract hung forever, with or without --skip-bad. Only
    regular files are opened: the FIFO is one line naming it, or with --skip-bad a bad view of its object."""
    cfg = config(tmp_path)
    fifo = tmp_path / "shots" / IDS[2] / f"{IDS[2]}-7.png"
    fifo.unlink()
    os.mkfifo(fifo)
    where = ("--screenshots",) if layout == "screenshots" else ("--views-dir",)
    store = tmp_path / "cli.zarr"
    args = ("extract", *where, tmp_path / "shots", "--annotations", cfg.annotations[0], "--store", store,
            "--model", TINY_CONFIG, "--pretrained", "none", "--workers", "0")
    one_line_error(snare_feat(*args, timeout=120), f"{fifo}: is a named pipe (FIFO), not a regular file")
    skipped = snare_feat(*args, "--skip-bad", timeout=120)
    assert skipped.returncode == 0, skipped.stderr
    assert set(FeatureStore(store).group().bad()) == {IDS[2]}
    if layout != "screenshots":
        return  # the annotations are read the same whatever the views' layout: one process start checks it
    annotations_fifo = tmp_path / "fifo.json"
    os.mkfifo(annotations_fifo)
    one_line_error(snare_feat(*args[:3], "--annotations", annotations_fifo, *args[5:], timeout=120),
                   f"{annotations_fifo}: is a named pipe (FIFO)")


def test_unknown_object_id_fails_before_encoding(tmp_path):
    cfg = config(tmp_path)
    ann = json.loads(cfg.annotations[0].read_text())
    ann.append({"annotation": "ghost", "objects": ["f" * 32, IDS[0]], "ans": 0, "visual": True})
    cfg.annotations[0].write_text(json.dumps(ann))
    with pytest.raises(BadInputError, match="have no folder, e.g. 'f{32}'"):
        run_extract(cfg)


def test_all_real_snare_annotations(tmp_path):
    """Every unique annotation of the real val and test files (9,260), tiny model."""
    cfg = ExtractConfig(annotations=[SNARE / "val.json", SNARE / "test.json"], encoder=tiny_spec(),
                        store=str(tmp_path / "s.zarr"), progress=False)
    summary = run_extract(cfg)
    assert summary.texts_encoded == 9260 and summary.texts_truncated == 0
    group = FeatureStore(cfg.store).group()
    curly = next(t for t in group.texts() if not t.isascii())
    feats = group.read_texts([curly, group.texts()[0]])
    enc = load_encoder(tiny_spec())
    with torch.inference_mode():
        pooled = enc.model.encode_text(enc.tokenizer([curly])).numpy()
    np.testing.assert_allclose(feats.pooled[:1].astype(np.float32), pooled, atol=2e-3, rtol=2e-3)
    assert int(group.array("text_length")[:].max()) <= 40


# -- interrupted and failing runs: --force killed or out of disk, Ctrl-C, read-only stores, refused options ------
SNARE_FEAT_CMD = str(SNARE_FEAT)
# fp32 as the Python API's EncoderSpec: the CLI's default, auto, is bf16 on a CPU with AVX512-BF16
TINY = ["--model", str(TINY_CONFIG), "--pretrained", "none", "--workers", "0", "--precision", "fp32"]


def image_rows(store: str) -> dict[str, np.ndarray]:
    group = FeatureStore(store).group()
    ids = sorted(group.object_ids())
    return dict(zip(ids, group.read_images(ids), strict=True))


def test_an_interrupted_force_keeps_a_complete_store_and_the_same_command_finishes_it(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    run_extract(cfg)
    before = image_rows(cfg.store)
    # a forced re-encode killed (kill -9) right after its second unit is written: deterministic, in the real code
    code = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        from snare_features.store import GroupWriter
        from snare_features.extract import ExtractConfig, run_extract
        from snare_features.sources import ViewSource
        from snare_features.encoders import EncoderSpec
        done = []
        original = GroupWriter.write_marker
        def write_marker(self, kind, plan, bad):
            original(self, kind, plan, bad)
            if kind == "object":
                done.append(plan.unit)
                if len(done) == 2:
                    os.kill(os.getpid(), signal.SIGKILL)
        GroupWriter.write_marker = write_marker
        run_extract(ExtractConfig(source=ViewSource(Path({str(tmp_path / 'shots')!r})),
                    annotations=[Path({str(tmp_path / 'ann.json')!r})],
                    encoder=EncoderSpec({str(TINY_CONFIG)!r}, "none", "cpu"), store={cfg.store!r},
                    workers=0, progress=False, dtype="float32", force=True))
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == -signal.SIGKILL
    store = FeatureStore(cfg.store)
    assert sorted(store.group().object_ids()) == sorted(IDS)  # every row still readable after the kill
    after_kill = image_rows(cfg.store)
    for object_id in IDS:
        np.testing.assert_array_equal(after_kill[object_id], before[object_id])
    assert store.group().pending_force() is not None
    problems = verify_store(store)  # the store is sound; what is left to do is named
    assert len(problems) == 1 and "allocated but not finished (an interrupted --force" in problems[0]

    summary = run_extract(config(tmp_path, force=True))  # the same command finishes it
    assert summary.objects_skipped == 8 and summary.objects_encoded == 16  # the 2 replaced units are not redone
    group = FeatureStore(cfg.store).group()
    assert group.pending_force() is None and group.complete() and verify_store(FeatureStore(cfg.store)) == []
    assert all(u.generation is not None for u in group.live_units("object"))  # every row is a fresh one
    final = image_rows(cfg.store)
    for object_id in IDS:
        np.testing.assert_array_equal(final[object_id], before[object_id])
    assert run_extract(config(tmp_path)).objects_encoded == 0  # and an ordinary rerun has nothing to do


def test_disk_full_during_force_loses_nothing(tmp_path: Path) -> None:
    """ENOSPC in the middle of a forced re-encode (a real small tmpfs): every row stays readable."""
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rm", "true"]).returncode != 0:
        pytest.skip("needs unshare -rm (user and mount namespaces) to mount a small tmpfs")
    make_screenshots(tmp_path / "shots", IDS)
    annotations_file(tmp_path / "ann.json", IDS)
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    store = mnt / "s.zarr"
    extract = [SNARE_FEAT_CMD, "extract", "--screenshots", str(tmp_path / "shots"),
               "--annotations", str(tmp_path / "ann.json"), "--store", str(store), *TINY, "--dtype", "float32",
               "--json"]
    script = textwrap.dedent(f"""
        set -u
        mount -t tmpfs -o size=1200k tmpfs {mnt}
        {' '.join(extract)} > {tmp_path}/first.json 2>/dev/null || exit 11
        # fill the disk but for a few KB, then force a re-encode
        {sys.executable} -c "
    import os
    fd = os.open('{mnt}/filler', os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b'x' * 4096)
    except OSError:
        pass
    os.ftruncate(fd, max(0, os.fstat(fd).st_size - 40000))
    os.close(fd)
    "
        {' '.join(extract)} --force > /dev/null 2> {tmp_path}/force.err
        echo $? > {tmp_path}/force.rc
        cp -r {store} {tmp_path}/after
        rm {mnt}/filler
        {' '.join(extract)} --force > {tmp_path}/rerun.json 2> {tmp_path}/rerun.err
        echo $? > {tmp_path}/rerun.rc
        cp -r {store} {tmp_path}/final
    """)
    subprocess.run(["unshare", "-rm", "bash", "-c", script], check=True, timeout=300,
                   env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"})
    assert (tmp_path / "force.rc").read_text().strip() == "1"
    err = (tmp_path / "force.err").read_text()
    assert "No space left on device" in err and "Traceback" not in err, err
    assert sorted(FeatureStore(tmp_path / "after").group().object_ids()) == sorted(IDS)
    assert (tmp_path / "rerun.rc").read_text().strip() == "0", (tmp_path / "rerun.err").read_text()
    final = FeatureStore(tmp_path / "final")
    assert verify_store(final) == [] and sorted(final.group().object_ids()) == sorted(IDS)


def test_ctrl_c_during_extract_exits_130_and_says_how_to_resume(tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    proc = subprocess.Popen([SNARE_FEAT_CMD, "extract", "--annotations",
                             SNARE / "val.json", SNARE / "test.json", "--store", store, *TINY[:4]],
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=interruptible)
    deadline = time.time() + 120
    while not unit_markers(store, "text") and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, "the command ended before the test could interrupt it"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.rstrip().splitlines()[-1] == f"interrupted: finished units are kept in {store}; run the same " \
                                            "command again to resume"
    assert 0 < len(FeatureStore(store).group().texts()) < 9260  # it was stopped mid-way, the finished part kept


def test_a_writers_hidden_temp_marker_is_not_taken_for_a_finished_unit(tmp_path: Path) -> None:
    """A marker is written to a hidden temp (".N.json.tmp-PID-TID.json", then renamed); a listing sees it, so
    a reader beside the writer (or the test above, which waited for a marker and once caught a temp one that
    the Ctrl-C then removed) read it as a marker: half written, the whole store was "not a valid marker"."""
    cfg = config(tmp_path)
    run_extract(cfg)
    marker = unit_markers(Path(cfg.store), "text")[0]
    before = FeatureStore(cfg.store).group().texts()
    (marker.parent / f".{marker.name}.tmp-999999-1.json").write_text('{"unit": ')  # caught mid-write
    assert unit_markers(Path(cfg.store), "text")[0] == marker
    assert FeatureStore(cfg.store).group().texts() == before and before


def test_verify_copes_with_a_unit_of_bad_rows_only(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    for object_id in IDS[4:8]:  # plan order is first-seen order: these four fill unit 1
        for png in (tmp_path / "shots" / object_id).glob("*.png"):
            png.write_bytes(b"not a png")
    summary = run_extract(config(tmp_path, skip_bad=True))
    assert set(summary.bad) == set(IDS[4:8])
    assert verify_store(FeatureStore(cfg.store)) == []
    assert snare_feat_here("verify", "--store", cfg.store).returncode == 0


def test_a_read_only_store_serves_a_rerun_and_refuses_writes_in_one_line(tmp_path: Path) -> None:
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rm", "true"]).returncode != 0:
        pytest.skip("needs unshare -rm (user and mount namespaces) for a read-only bind mount")
    cfg = config(tmp_path)
    run_extract(cfg)
    results = tmp_path.parent / f"{tmp_path.name}-results"  # outside the read-only mount
    results.mkdir()
    extract = f"{SNARE_FEAT_CMD} extract --screenshots shots --annotations ann.json --store s.zarr {' '.join(TINY)}"
    script = textwrap.dedent(f"""
        mount --bind {tmp_path} {tmp_path} && mount -o remount,bind,ro {tmp_path} || exit 11
        cd {tmp_path}
        {extract} --dtype float32 --json > {results}/same.out 2> {results}/same.err; echo $? > {results}/same.rc
        {extract} --dtype float16 > {results}/other.out 2> {results}/other.err; echo $? > {results}/other.rc
    """)
    subprocess.run(["unshare", "-rm", "bash", "-c", script], check=True, timeout=300,
                   env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"})
    assert (results / "same.rc").read_text().strip() == "0", (results / "same.err").read_text()
    summary = json.loads((results / "same.out").read_text().splitlines()[-1])
    assert summary["objects_skipped"] == 24 and summary["objects_encoded"] == 0
    assert (results / "other.rc").read_text().strip() == "1"
    err = (results / "other.err").read_text()
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Read-only file system" in errors[0] and "Traceback" not in err, err


def test_nonsense_extract_sizes_are_refused_while_parsing(tmp_path: Path) -> None:
    make_screenshots(tmp_path / "shots", IDS[:3])
    args = ["extract", "--screenshots", tmp_path / "shots", "--store", tmp_path / "s.zarr", *TINY[:4]]
    for option in (["--batch-size", "0"], ["--batch-size", "-5"], ["--workers", "-1"], ["--max-pixels", "0"]):
        result = snare_feat_here(*args, *option)
        assert result.returncode == 2 and option[0] in result.stderr, result.stderr
    with pytest.raises(BadInputError, match="--batch-size"):
        ExtractConfig(batch_size=0)
    assert not (tmp_path / "s.zarr").exists()


def test_three_object_entries_are_refused_by_extract_as_by_train(tmp_path: Path) -> None:
    make_screenshots(tmp_path / "shots", IDS[:3])
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps([{"annotation": "the third", "objects": IDS[:3], "ans": 2, "visual": True}]))
    one_line_error(snare_feat_here("extract", "--screenshots", tmp_path / "shots", "--annotations", ann, "--store",
                                   tmp_path / "s.zarr", *TINY), str(ann), "entry 0", "lists 3 objects")
    assert not (tmp_path / "s.zarr").exists()


def test_bad_views_leave_no_empty_group(tmp_path: Path) -> None:
    make_screenshots(tmp_path / "shots", IDS[:3])
    one_line_error(snare_feat_here("extract", "--screenshots", tmp_path / "shots", "--views", "99", "--store",
                                   tmp_path / "s.zarr", *TINY), "--views", "0..13")
    folder = tmp_path / "folder"
    for object_id in IDS[:3]:
        shutil.copytree(tmp_path / "shots" / object_id, folder / object_id)
    one_line_error(snare_feat_here("extract", "--views-dir", folder, "--views", "20", "--store", tmp_path / "s.zarr",
                                   *TINY), "view 20 was asked for")
    assert not (tmp_path / "s.zarr").exists() or FeatureStore(tmp_path / "s.zarr").keys() == []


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


def writer(tmp_path: Path, store: str) -> subprocess.Popen:
    cfg = config(tmp_path)
    script = WRITER.format(tests=str(ROOT / "tests"), shots=str(cfg.source.root), ann=str(cfg.annotations[0]),
                           store=str(tmp_path / store), units=SMALL_UNITS)
    return subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)


def markers(store: Path) -> list[Path]:
    return unit_markers(store, "object")


def test_kill_9_then_rerun_equals_clean_run_without_redoing_units(tmp_path):
    global IDS
    ids_before, IDS = IDS, [f"{i:02d}" + "cd" * 15 for i in range(64)]  # 16 units of 4 objects
    try:
        store = tmp_path / "killed.zarr"
        proc = writer(tmp_path, "killed.zarr")
        deadline = time.time() + 120
        while len(markers(store)) < 3 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        finished = {p.name: p.read_bytes() for p in markers(store)}
        assert 3 <= len(finished) < 16, "the run must be killed mid-way"
        resumed = run_extract(config(tmp_path, store="killed.zarr", batch_size=8))
        assert resumed.objects_encoded == 64 - 4 * len(finished)  # finished units are not recomputed
        assert all(p.read_bytes() == finished[p.name] for p in markers(store) if p.name in finished)
        run_extract(config(tmp_path, store="clean.zarr", batch_size=8))
        assert_same_store(store, tmp_path / "clean.zarr")
        assert verify_store(FeatureStore(store)) == []
    finally:
        IDS = ids_before


def test_second_writer_on_the_same_group_is_refused_clearly(tmp_path):
    global IDS
    ids_before, IDS = IDS, [f"{i:02d}" + "ef" * 15 for i in range(48)]
    try:
        store = tmp_path / "shared.zarr"
        first = writer(tmp_path, "shared.zarr")
        deadline = time.time() + 120
        while not list(store.glob("_locks/*.lock")) and time.time() < deadline and first.poll() is None:
            time.sleep(0.005)
        with pytest.raises(StoreError, match=r"is being written by pid \d+"):
            run_extract(config(tmp_path, store="shared.zarr"))
        out, err = first.communicate(timeout=120)
        assert first.returncode == 0, err
        assert json.loads(out.splitlines()[-1])["objects_encoded"] == 48
        assert run_extract(config(tmp_path, store="shared.zarr")).objects_skipped == 48
        assert verify_store(FeatureStore(store)) == []
    finally:
        IDS = ids_before


def test_two_processes_on_different_groups_of_one_store(tmp_path):
    cfg = config(tmp_path)
    other = config(tmp_path, encoder=tiny_spec("bf16"))
    proc = writer(tmp_path, "s.zarr")
    run_extract(other)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    store = FeatureStore(cfg.store)
    assert len(store.keys()) == 2 and verify_store(store) == []
    assert all(len(store.group(k).object_ids()) == 24 for k in store.keys())


def test_rgba_screenshot_row_equals_encode_image_of_that_file(tmp_path):
    shots = tmp_path / "shots"
    oid = "9" * 32
    (shots / oid).mkdir(parents=True)
    for k in range(14):
        rgba = np.zeros((40, 40, 4), np.uint8)
        rgba[5:30, 5 + k:25 + k] = (15 * k, 200, 90, 255)
        Image.fromarray(rgba, "RGBA").save(shots / oid / f"{oid}-{k}.png")
    summary = run_extract(ExtractConfig(source=ViewSource(shots), encoder=tiny_spec(), store=str(tmp_path / "s.zarr"),
                                        workers=1, progress=False, dtype="float32"))
    assert summary.objects_encoded == 1
    enc = load_encoder(tiny_spec())
    white = Image.new("RGB", (40, 40), "white")
    white.paste(Image.open(shots / oid / f"{oid}-6.png").convert("RGB"),
                mask=Image.open(shots / oid / f"{oid}-6.png").getchannel("A"))
    expected = enc.encode_images(enc.preprocess(white)[None])[0]
    np.testing.assert_allclose(FeatureStore(tmp_path / "s.zarr").group().read_images([oid])[0, 0], expected,
                               atol=1e-5)


def test_a_workers_error_keeps_its_type_and_fields_across_the_process_boundary() -> None:
    """A job returns its user error (dask must not retry it), pickled to the driver as dask pickles results:
    it is raised there as the very type the worker raised, with its fields, so callers can branch on it."""
    import pickle

    from snare_features.errors import ChunkError, LockedError, NoStoreError
    from snare_features.jobs import JobResult

    errors = [MissingFeaturesError("object", ["a", "b"], "add them"), LockedError("g is being written by pid 1"),
              ChunkError("s.zarr", "g", "image", "object", 3, "g/image/c/3/0/0", "is missing"),
              NoStoreError("s.zarr: no feature store here")]
    for err in errors:
        result = pickle.loads(pickle.dumps(JobResult("object", [0], error=err)))
        with pytest.raises(type(err)) as raised:
            result.raise_error()
        assert str(raised.value) == str(err) and vars(raised.value) == vars(err)
    assert raised.value.filename is None and isinstance(raised.value, FileNotFoundError)


def test_no_caller_branches_on_an_error_messages_text() -> None:
    """Callers tell errors apart by type (NoStoreError, LockedError, UnfinishedGroupError ...), never by testing
    their message text, which changes with every better message."""
    import re

    pattern = re.compile(r"""["'][^"']*["']\s+(not\s+)?in\s+str\((err|error|exc|e)\)""")
    found = [f"{path.relative_to(ROOT)}:{i}" for folder in ("snare_features", "magic_model", "cli")
             for path in sorted((ROOT / folder).rglob("*.py"))
             for i, line in enumerate(path.read_text().splitlines(), 1) if pattern.search(line)]
    assert found == []


def test_each_run_records_the_device_it_encoded_on_and_info_shows_the_totals(tmp_path):
    """Issue 20 item 2: which device computed the features is part of the store's record (newest runs kept)."""
    from snare_features.runtime import describe_device
    from snare_features.store.summary import describe_group

    first = config(tmp_path)
    first.annotations = [annotations_file(tmp_path / "part.json", IDS[:10])]
    run_extract(first)
    summary = run_extract(config(tmp_path))
    here = describe_device("cpu")
    assert summary.devices == {here: {"objects": 14, "texts": 14}}
    group = FeatureStore(tmp_path / "s.zarr").group()
    assert [e["devices"] for e in group.attrs["extractions"]] == [{here: {"objects": 10, "texts": 9}},
                                                                  {here: {"objects": 14, "texts": 14}}]
    assert describe_group(group)["extracted_on"] == {here: {"objects": 24, "texts": 23}}
    out = snare_feat_here("info", "--store", str(tmp_path / "s.zarr"))
    assert out.returncode == 0 and f"extracted on: {here}: 24 objects, 23 texts" in out.stdout


@pytest.mark.parametrize("raw", [["junk"], {"devices": 3}, [{"devices": {"gpu\x1b[2J": {"objects": 1}}}],
                                 [{"devices": {"cpu": {"objects": -1, "evil": "x"}}}]])
def test_an_unreadable_extractions_record_is_named_so_not_shown_as_fact(raw):
    from snare_features.store.summary import extracted_on

    assert set(extracted_on(raw)) == {"unreadable record"}


def test_a_new_groups_config_takes_the_library_defaults_for_what_is_left_out(tmp_path):
    from snare_features.encoders import EncoderSpec
    from snare_features.extract_config import extract_config
    from snare_features.sources import DEFAULT_VIEWS

    cfg = extract_config(screenshots=tmp_path, store=str(tmp_path / "s.zarr"), workers=0)
    assert cfg.encoder == EncoderSpec(precision="auto")
    assert cfg.views == DEFAULT_VIEWS and cfg.dtype == ExtractConfig().dtype
    assert cfg.source.layout == "screenshots" and cfg.workers == 0
    mine = extract_config(views_dir=tmp_path, views="0,2", model="m.json", pretrained="none", precision="bf16",
                          dtype="float32", device="cpu")
    assert mine.encoder == EncoderSpec("m.json", "none", "cpu", "bf16") and mine.views == (0, 2)
    assert mine.source.layout == "folder" and mine.dtype == "float32"
    with pytest.raises(BadInputError, match="nothing to encode"):
        extract_config()
    with pytest.raises(BadInputError, match="not both"):
        extract_config(screenshots=tmp_path, views_dir=tmp_path)


def test_more_rows_for_a_group_from_python_with_nothing_but_its_key(tmp_path):
    """What `extract --encoder KEY` does, called from a notebook: the group's record decides the encoder, the
    views and the dtype; an option that contradicts it is refused; annotations alone add their texts only."""
    from snare_features.extract_config import extract_config_for_group, objects_left_out

    first = config(tmp_path)
    first.annotations = [annotations_file(tmp_path / "part.json", IDS[:10])]
    key = run_extract(first).encoder_key
    more = tmp_path / "more.json"
    more.write_text(json.dumps([{"annotation": f"another object {i}", "objects": IDS[i:i + 2]} for i in range(8, 15)]))
    with pytest.raises(BadInputError, match="--precision bf16: group .* was made with --precision fp32"):
        extract_config_for_group(first.store, key, annotations=[more], precision="bf16", device="cpu")
    with pytest.raises(BadInputError, match="--views 0-3: group .* was made with --views 6-13"):
        extract_config_for_group(first.store, key, annotations=[more], views="0-3", device="cpu")

    texts_only, encoder = extract_config_for_group(first.store, key, annotations=[more], device="cpu",
                                                   precision="auto", progress=False, unit_rows=SMALL_UNITS)
    assert texts_only.encoder.precision == "fp32"  # auto: as the group has it
    assert texts_only.views == tuple(range(6, 14)) and texts_only.dtype == "float32"
    assert objects_left_out(texts_only, key) == IDS[10:16]
    summary = run_extract(texts_only, encoder=encoder)
    assert summary.encoder_key == key and (summary.objects_encoded, summary.texts_encoded) == (0, 7)

    cfg, encoder = extract_config_for_group(first.store, key, screenshots=tmp_path / "shots", annotations=[more],
                                            device="cpu", workers=0, progress=False, unit_rows=SMALL_UNITS)
    assert objects_left_out(cfg, key) == []
    summary = run_extract(cfg, encoder=encoder)
    assert summary.encoder_key == key and summary.objects_encoded == 6
    assert FeatureStore(first.store).keys() == [key]
    assert sorted(FeatureStore(first.store).group().object_ids()) == sorted(IDS[:16])
