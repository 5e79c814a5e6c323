"""Seed sweeps and rendering on a real dask LocalCluster (2 worker processes)."""

import json

import numpy as np
import pytest
import trimesh
from conftest import SMALL_MAGIC_ARGS
from PIL import Image
from typer.testing import CliRunner

from cli.app import get_app
from snare_features.cluster import WORKER_CLOSE_S, connect, patient_nanny
from snare_features.producers.render import render_meshes


@pytest.fixture(scope="module")
def address():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None,
                      worker_class=patient_nanny()) as cluster:  # dask's 5 s to close failed under load
        yield cluster.scheduler_address


def test_seed_sweep_one_seed_a_task_equals_local_sweep(tiny_store, address, one_torch_thread, tmp_path):
    """Dask workers run torch on one thread: results are bitwise equal only at the same thread count."""
    common = ["train", "--train", str(tiny_store.train), "--val", str(tiny_store.val), "--store",
              str(tiny_store.store_path), "--epochs", "1", "--batch-size", "32", "--warmup-steps", "5",
              "--no-progress", "--seeds", "0-1", *SMALL_MAGIC_ARGS]
    runner = CliRunner()
    for name, extra in (("local", []), ("cluster", ["--cluster", address])):
        result = runner.invoke(get_app(), [*common, *extra, "--out", str(tmp_path / name)])
        assert result.exit_code == 0, result.output + repr(result.exception)
    local, cluster = (json.loads((tmp_path / n / "summary.json").read_text()) for n in ("local", "cluster"))
    assert [r["seed"] for r in cluster["runs"]] == [0, 1]
    assert [r["best"] for r in cluster["runs"]] == [r["best"] for r in local["runs"]]


def test_render_on_a_cluster_equals_local_render(address, tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for i, mesh in enumerate((trimesh.creation.box(extents=(1, 2, 0.5)), trimesh.creation.icosphere())):
        mesh.export(meshes / f"{i:032x}.ply")
    on_cluster = render_meshes(meshes, tmp_path / "a", size=32, progress=False, cluster=address)
    render_meshes(meshes, tmp_path / "b", size=32, progress=False)
    assert len(on_cluster.rendered) == 2 and not on_cluster.failed
    for png in sorted((tmp_path / "b").glob("*/*.png")):
        other = tmp_path / "a" / png.relative_to(tmp_path / "b")
        np.testing.assert_array_equal(np.asarray(Image.open(png)), np.asarray(Image.open(other)))


def test_a_local_cluster_starts_no_more_workers_than_tasks():
    """`--parallel 4` (local:4) with one seed started 4 workers, splitting the cores 4 ways for one task: it now
    starts one, which gets every core's threads."""
    import os

    from snare_features.cluster import DaskMapper, at_most
    from snare_features.runtime import THREADS_ENV, available_cores

    assert at_most("local:4", 1) == "local:1" and at_most("local:2", 5) == "local:2"
    (seen,) = DaskMapper("local:4", "threads")(lambda _: os.environ.get(THREADS_ENV), [0])
    assert seen == str(available_cores())


def test_a_closing_local_cluster_lets_a_slow_worker_stop_instead_of_failing():
    """On a loaded machine (2 cores, 2 busy processes beside the suite) a local worker took longer than dask's 5 s
    to stop, and closing the cluster raised TimeoutError after the work was done. Stand-in for the slow stop: a
    worker still finishing a 6 s task when the cluster closes (a worker waits for its running tasks). dask
    SIGKILLed it after 4 s, so the task never finished; the patient Nanny lets it finish and closes cleanly."""
    import time
    from pathlib import Path
    from tempfile import TemporaryDirectory

    assert WORKER_CLOSE_S > 6
    with TemporaryDirectory() as folder:
        started, done = Path(folder, "started"), Path(folder, "done")

        def slow_stop() -> None:
            started.touch()
            time.sleep(6)
            done.touch()

        with connect("local:1") as client:
            client.submit(slow_stop, pure=False)
            deadline = time.monotonic() + 120
            while not started.exists() and time.monotonic() < deadline:
                time.sleep(0.1)
            assert started.exists()
        assert done.exists(), "the worker was killed before it had stopped"
