"""Issue 9, the store side, tried as a hostile user would: each test is named after its case and failed on
the code before the fix. Real stores on disk, the real console script for exit codes and messages."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import (
    ROOT,
    SNARE,
    TINY_CONFIG,
    interruptible,
    make_screenshots,
    one_line_error,
    snare_feat,
    tiny_spec,
    unit_markers,
)

from snare_features.errors import BadInputError
from snare_features.extract import ExtractConfig, run_extract
from snare_features.sources import ViewSource, load_annotations
from snare_features.store import FeatureStore
from snare_features.store.summary import verify_store

IDS = [f"{i:02d}" + "cd" * 15 for i in range(24)]
UNITS = {"object": 4, "text": 16}
SNARE_FEAT_CMD = str(Path(sys.executable).with_name("snare-feat"))
TINY = ["--model", str(TINY_CONFIG), "--pretrained", "none", "--workers", "0"]


def write_annotations(path: Path, ids: list[str]) -> Path:
    entries = [{"visual": i % 2 == 0, "annotation": f"the thing number {i}", "objects": [ids[i], ids[i + 1]],
                "ans": i % 2} for i in range(len(ids) - 1)]
    path.write_text(json.dumps(entries))
    return path


def config(tmp_path: Path, **kw) -> ExtractConfig:
    shots = tmp_path / "shots"
    if not shots.exists():
        make_screenshots(shots, IDS)
    ann = tmp_path / "ann.json"
    if not ann.exists():
        write_annotations(ann, IDS)
    defaults = dict(source=ViewSource(shots), annotations=[ann], encoder=tiny_spec(), store=str(tmp_path / "s.zarr"),
                    workers=0, unit_rows=UNITS, progress=False, dtype="float32")
    return ExtractConfig(**(defaults | kw))


def images(store: str) -> dict[str, np.ndarray]:
    group = FeatureStore(store).group()
    ids = sorted(group.object_ids())
    return dict(zip(ids, group.read_images(ids), strict=True))


# -- 2: --force interrupted ----------------------------------------------------------------------------------
def test_case2_interrupted_force_keeps_a_complete_store_and_a_rerun_finishes_it(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    run_extract(cfg)
    before = images(cfg.store)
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
    after_kill = images(cfg.store)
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
    final = images(cfg.store)
    for object_id in IDS:
        np.testing.assert_array_equal(final[object_id], before[object_id])
    assert run_extract(config(tmp_path)).objects_encoded == 0  # and an ordinary rerun has nothing to do


def test_case2_disk_full_during_force_loses_nothing(tmp_path: Path) -> None:
    """ENOSPC in the middle of a forced re-encode (a real small tmpfs): every row stays readable."""
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rm", "true"]).returncode != 0:
        pytest.skip("needs unshare -rm (user and mount namespaces) to mount a small tmpfs")
    make_screenshots(tmp_path / "shots", IDS)
    write_annotations(tmp_path / "ann.json", IDS)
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


# -- 3: ids that are paths -------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad_id", ["../outside", "/abs/path", "a/b", "..", ".hidden", "a\\b"])
def test_case3_object_ids_that_leave_the_views_folder_are_refused(tmp_path: Path, bad_id: str) -> None:
    make_screenshots(tmp_path / "outside", ["outside"])  # a real folder the id would reach
    make_screenshots(tmp_path / "shots" / "x", ["y"])
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps([{"annotation": "the left one", "objects": [bad_id, "y"], "ans": 0, "visual": True}]))
    with pytest.raises(BadInputError, match=r"entry 0: object id .*one folder name"):
        load_annotations(ann)
    with pytest.raises(BadInputError, match="one folder name"):
        ViewSource(tmp_path / "shots" / "x").view_paths(bad_id)
    result = snare_feat("extract", "--screenshots", tmp_path / "shots" / "x", "--annotations", ann,
                        "--store", tmp_path / "s.zarr", *TINY)
    one_line_error(result, str(ann), "entry 0", "letters, digits")
    assert not (tmp_path / "s.zarr").exists()


def test_case3_shapenet_ids_and_real_snare_files_still_load() -> None:
    assert len(load_annotations(SNARE / "val.json")) == 2310 and len(load_annotations(SNARE / "test.json")) == 8751


# -- 5: exit codes through the console script -----------------------------------------------------------------
def test_case5_verify_finding_nan_rows_exits_1(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    run_extract(cfg)
    image = zarr.open_array(f"{cfg.store}/{FeatureStore(cfg.store).keys()[0]}/image", mode="r+")
    image[2, 3] = np.nan
    result = snare_feat("verify", "--store", cfg.store)
    assert result.returncode == 1 and "NaN/inf" in result.stdout, result.stdout + result.stderr
    assert snare_feat("verify", "--store", tmp_path / "missing.zarr").returncode == 1


def test_case5_render_with_failed_meshes_exits_1(tmp_path: Path) -> None:
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "broken.obj").write_text("v 0 0 0\nf 1 2 3 garbage\n")
    (meshes / "junk.ply").write_bytes(b"ply\nformat nonsense\n")
    result = snare_feat("render", meshes, "--out", tmp_path / "shots", "--workers", "0", "--size", "16")
    assert result.returncode == 1 and "failed 2" in result.stdout, result.stdout + result.stderr


def test_case5_ctrl_c_during_extract_exits_130_and_says_how_to_resume(tmp_path: Path) -> None:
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


def test_case5_usage_and_input_errors_exit_non_zero(tmp_path: Path) -> None:
    assert snare_feat("extract", "--bogus").returncode == 2
    assert snare_feat("extract", "--precision", "fp8").returncode == 2
    one_line_error(snare_feat("extract", "--store", tmp_path / "s.zarr"), "nothing to encode")
    assert snare_feat("info", "--store", tmp_path / "none.zarr").returncode == 1


# -- 6: export while extract writes ------------------------------------------------------------------------
def test_case6_export_of_a_group_being_written_or_incomplete_is_refused_or_marked(tmp_path: Path) -> None:
    import h5py

    cfg = config(tmp_path)
    run_extract(cfg)
    store = FeatureStore(cfg.store, writable=True)
    key = store.keys()[0]
    out = tmp_path / "f.h5"
    with store.lock(key):  # a live writer (this process) holds the group, as extract does while it writes
        one_line_error(snare_feat("export", "--store", cfg.store, "--out", out), "being written by pid")
    assert not out.exists()
    next(Path(cfg.store).glob("_units/*/object/0000003.json")).unlink()  # an interrupted run's unit
    one_line_error(snare_feat("export", "--store", cfg.store, "--out", out), "incomplete", "--partial")
    assert not out.exists()
    result = snare_feat("export", "--store", cfg.store, "--out", out, "--partial")
    assert result.returncode == 0, result.stderr
    with h5py.File(out) as h5:
        assert h5.attrs["complete"] == False  # noqa: E712 (numpy bool)
        assert len(h5["object_id"]) == 20
    run_extract(cfg)
    assert snare_feat("export", "--store", cfg.store, "--out", out).returncode == 0
    with h5py.File(out) as h5:
        assert h5.attrs["complete"] == True and len(h5["object_id"]) == 24  # noqa: E712


# -- 15: verify on a unit of bad rows only ----------------------------------------------------------------------
def test_case15_verify_copes_with_a_unit_of_bad_rows_only(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    for object_id in IDS[4:8]:  # plan order is first-seen order: these four fill unit 1
        for png in (tmp_path / "shots" / object_id).glob("*.png"):
            png.write_bytes(b"not a png")
    summary = run_extract(config(tmp_path, skip_bad=True))
    assert set(summary.bad) == set(IDS[4:8])
    assert verify_store(FeatureStore(cfg.store)) == []
    assert snare_feat("verify", "--store", cfg.store).returncode == 0


# -- 16: one line, not a traceback --------------------------------------------------------------------------
def test_case16_bad_stores_are_one_line_errors(tmp_path: Path) -> None:
    make_screenshots(tmp_path / "shots", IDS[:3])
    args = ["extract", "--screenshots", tmp_path / "shots", *TINY]
    a_file = tmp_path / "a-file"
    a_file.write_text("hello")
    one_line_error(snare_feat(*args, "--store", a_file), str(a_file), "is a file")
    one_line_error(snare_feat("info", "--store", a_file), str(a_file))
    junk = tmp_path / "junk.zarr"
    junk.mkdir()
    (junk / "zarr.json").write_text("{nonsense")
    one_line_error(snare_feat(*args, "--store", junk), "zarr.json", "not valid Zarr metadata")
    one_line_error(snare_feat("info", "--store", junk), "zarr.json")
    (junk / "zarr.json").write_text("[" * 100_000 + "]" * 100_000)
    one_line_error(snare_feat("verify", "--store", junk), "zarr.json")
    array = tmp_path / "array.zarr"
    zarr.create_array(str(array), shape=(3,), dtype="f4")
    one_line_error(snare_feat(*args, "--store", array), "array where a feature-store group belongs")
    one_line_error(snare_feat(*args, "--store", "foo://x"), "foo://x", "Protocol not known")
    nested = tmp_path / "nested.json"
    nested.write_text("[" * 100_000 + "]" * 100_000)
    one_line_error(snare_feat(*args, "--annotations", nested, "--store", tmp_path / "s.zarr"), str(nested),
                   "nested too deeply")
    assert a_file.read_text() == "hello" and (junk / "zarr.json").exists()


def test_case16_read_only_store_serves_a_rerun_and_refuses_writes_in_one_line(tmp_path: Path) -> None:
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


# -- 17: smaller ones ------------------------------------------------------------------------------------------
def test_case17_nonsense_sizes_are_refused_while_parsing(tmp_path: Path) -> None:
    make_screenshots(tmp_path / "shots", IDS[:3])
    args = ["extract", "--screenshots", tmp_path / "shots", "--store", tmp_path / "s.zarr", *TINY[:4]]
    for option in (["--batch-size", "0"], ["--batch-size", "-5"], ["--workers", "-1"], ["--max-pixels", "0"]):
        result = snare_feat(*args, *option)
        assert result.returncode == 2 and option[0] in result.stderr, result.stderr
    with pytest.raises(BadInputError, match="--batch-size"):
        ExtractConfig(batch_size=0)
    assert not (tmp_path / "s.zarr").exists()


def test_case17_three_object_entries_are_refused_by_extract_as_by_train(tmp_path: Path) -> None:
    make_screenshots(tmp_path / "shots", IDS[:3])
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps([{"annotation": "the third", "objects": IDS[:3], "ans": 2, "visual": True}]))
    one_line_error(snare_feat("extract", "--screenshots", tmp_path / "shots", "--annotations", ann, "--store",
                              tmp_path / "s.zarr", *TINY), str(ann), "entry 0", "lists 3 objects")
    assert not (tmp_path / "s.zarr").exists()


def test_case17_bad_views_leave_no_empty_group(tmp_path: Path) -> None:
    make_screenshots(tmp_path / "shots", IDS[:3])
    one_line_error(snare_feat("extract", "--screenshots", tmp_path / "shots", "--views", "99", "--store",
                              tmp_path / "s.zarr", *TINY), "--views", "0..13")
    folder = tmp_path / "folder"
    for object_id in IDS[:3]:
        shutil.copytree(tmp_path / "shots" / object_id, folder / object_id)
    one_line_error(snare_feat("extract", "--views-dir", folder, "--views", "20", "--store", tmp_path / "s.zarr",
                              *TINY), "view 20 was asked for")
    assert not (tmp_path / "s.zarr").exists() or FeatureStore(tmp_path / "s.zarr").keys() == []
