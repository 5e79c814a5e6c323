"""Extraction on a real dask LocalCluster (worker processes, no mocks) must give the sequential store, bit for bit,
also when a worker is killed mid-task or the whole cluster dies and the run is resumed."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
import torch
from conftest import unit_markers
from distributed.diagnostics.plugin import WorkerPlugin
from PIL import Image

from snare_features import cluster as dist
from snare_features import jobs
from snare_features.decode import iter_decoded
from snare_features.encoders import Encoder, EncoderSpec
from snare_features.errors import BadInputError, StoreError
from snare_features.extract import ExtractConfig, ExtractSummary, open_encoder_group, run_extract
from snare_features.jobs import encode_object_units
from snare_features.sources import ViewSource
from snare_features.store import FeatureStore

pytestmark = pytest.mark.timeout(420)  # generous: a busy 2-core machine restarts killed workers slowly

ROOT = Path(__file__).resolve().parents[1]
SPEC = EncoderSpec(model=str(ROOT / "tests/data/tiny-clip.json"), pretrained="none", device="cpu")
N_OBJECTS = 40
UNITS = {"object": 8, "text": 16}
FIFO_OBJECT, FIFO_UNIT = "obj035", 4  # plan order is first-seen order: obj032..obj039 form the last unit


# -- fixtures ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """40 objects x 14 random RGBA 48x48 views (ShapeNetSem layout) and 40 annotations over them."""
    root = tmp_path_factory.mktemp("snare")
    views = root / "views"
    rng = np.random.default_rng(0)
    ids = [f"obj{i:03d}" for i in range(N_OBJECTS)]
    for oid in ids:
        (views / oid).mkdir(parents=True)
        for k in range(14):
            pixels = rng.integers(0, 256, (48, 48, 4), dtype=np.uint8)
            Image.fromarray(pixels, "RGBA").save(views / oid / f"{oid}-{k}.png")
    colours = ("red", "blue", "green")
    ann = [{"annotation": f"a small {colours[i % 3]} thing number {i}", "ans": 0, "visual": True,
            "objects": [ids[i], ids[(i + 1) % N_OBJECTS]]} for i in range(N_OBJECTS)]
    (root / "ann.json").write_text(json.dumps(ann))
    return views, root / "ann.json"


def run_extract_dask(cfg: ExtractConfig, cluster: str) -> ExtractSummary:
    """The one runner with the cluster's mapper (what `extract --cluster/--scheduler` calls)."""
    return run_extract(cfg, mapper=dist.DaskMapper(cluster, "extract"))


def config(data: tuple[Path, Path], store: str | Path, views: Path | None = None, **kw: Any) -> ExtractConfig:
    return ExtractConfig(source=ViewSource(views or data[0]), annotations=[data[1]], encoder=SPEC, store=str(store),
                         workers=0, unit_rows=UNITS, progress=False, **kw)


@pytest.fixture(scope="module")
def reference(data: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[str, ExtractSummary]:
    store = tmp_path_factory.mktemp("ref") / "features.zarr"
    return str(store), run_extract(config(data, store))


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """A real LocalCluster of 2 worker processes, encoders preloaded, shared by the fault tests."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0",
                      worker_class=dist.patient_nanny()) as local, \
            Client(local) as client:
        client.run(jobs.worker_encoder, SPEC)
        yield client


@pytest.fixture
def fifo_views(data: tuple[Path, Path], cluster: Any, tmp_path: Path) -> Iterator[tuple[Path, Path, bytes]]:
    """A copy of the views where one view of the last unit is a named pipe: a task reading it blocks (really, in the
    worker's decode thread) until the test writes the PNG's bytes into it, so faults land mid-task every time."""
    views = tmp_path / "views"
    shutil.copytree(data[0], views)
    path = views / FIFO_OBJECT / f"{FIFO_OBJECT}-6.png"
    png = path.read_bytes()
    path.unlink()
    os.mkfifo(path)
    cluster.register_plugin(AllowPipe(path))  # every worker, restarted ones too
    yield views, path, png
    # A failed test must not leave a task blocked on this pipe: the next test would take it for its own run's task.
    deadline = time.monotonic() + 30
    while running_snare_tasks(cluster) and time.monotonic() < deadline:
        feed_nonblocking(path, png)
        time.sleep(0.2)
    if running_snare_tasks(cluster):
        cluster.restart()
    cluster.unregister_worker_plugin(AllowPipe.name)


class AllowPipe(WorkerPlugin):
    """A worker plugin that lets this test's named pipe through the views' regular-file check (which refuses a
    FIFO named like a view, so that it cannot hang extract) in every worker process, restarted ones included: the
    task then really blocks reading it, in the worker's decode thread, until the test feeds it, as a stalled disk
    would. Every other path goes through the real check."""

    name = "snare-test-allow-pipe"

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def setup(self, worker: Any) -> None:
        from snare_features import sources

        checked, pipe = sources.open_regular, self.path

        def open_view(path: Any, what: str) -> Any:
            return open(path, "rb") if str(path) == pipe else checked(path, what)

        open_view.checked = checked  # type: ignore[attr-defined]
        sources.open_regular = open_view

    def teardown(self, worker: Any) -> None:
        from snare_features import sources

        sources.open_regular = getattr(sources.open_regular, "checked", sources.open_regular)


def feed_until(path: Path, png: bytes, done: Callable[[], bool], timeout: float = 240.0) -> None:
    """Serve the view to every task that opens the pipe until `done()`: a retry, a second open by the same task, or
    a reader that died holding the pipe each get a fresh copy, so no single write can be lost with a killed worker
    (the CI hang). Never blocks past `timeout` (a test's thread pool must not hang)."""
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        if not feed_nonblocking(path, png):
            time.sleep(0.05)


def gone(pid: int) -> bool:
    """The process has exited (its files closed), even if its parent has not reaped it yet."""
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def feed_nonblocking(path: Path, png: bytes) -> bool:
    """Write the view into the pipe if a process has it open to read now; False (nothing written) if none has."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)  # ENXIO while no process has the pipe open to read
    except OSError:
        return False
    os.set_blocking(fd, True)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(png)
    except BrokenPipeError:  # the reader went (killed, or done with an earlier copy): the next opener gets one
        return False
    return True


# -- helpers -------------------------------------------------------------------------------------------
def snapshot(url: str) -> dict[str, Any]:
    """Every array (raw bytes, shape, dtype), the group attrs and every marker (minus its timestamp)."""
    store = FeatureStore(url)
    group = store.group()
    out: dict[str, Any] = {"key": group.key, "complete": group.complete()}
    for name in ("object_id", "image", "text", "text_tokens", "text_length", "text_token_id", "text_pooled"):
        arr = group.array(name)[:]
        out[name] = (arr.shape, str(arr.dtype), arr.tolist() if arr.dtype.kind in "OTU" else arr.tobytes())
    out["attrs"] = {k: v for k, v in group.attrs.items() if k not in ("created", "extractions")}  # when and where
    for kind in ("object", "text"):
        paths = sorted(store.fs.glob(f"{store.root}/_units/{group.key}/{kind}/*.json"))
        out[f"markers/{kind}"] = {p.rsplit("/", 1)[1]: {k: v for k, v in json.loads(store.fs.cat_file(p)).items()
                                                          if k != "written"} for p in paths}
    out["locks"] = store.fs.glob(f"{store.root}/_locks/*.lock")
    return out


def assert_same_store(url: str, reference: str) -> None:
    got, want = snapshot(url), snapshot(reference)
    assert got["complete"] and want["complete"]
    assert got["locks"] == [] and want["locks"] == []
    for name in want:
        if name != "locks":
            assert got[name] == want[name], f"{name} differs from the sequential store"


def counts(summary: ExtractSummary) -> dict[str, Any]:
    return {k: v for k, v in summary.as_dict().items() if k not in ("seconds", "images_per_s", "store", "devices")}


@contextlib.contextmanager
def background() -> Iterator[ThreadPoolExecutor]:
    """Threads for runs and feeds that a failing test leaves behind instead of joining (the fixture teardown then
    unblocks them), so a failure is reported instead of hanging in the pool's shutdown."""
    pool = ThreadPoolExecutor(2)
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def result_within(future: Any, client: Any, timeout: float) -> Any:
    """The run's result, or a failure that says which extraction tasks were still running."""
    try:
        return future.result(timeout=timeout)
    except TimeoutError:
        raise AssertionError(f"run not done after {timeout:.0f} s; running: {running_snare_tasks(client)}") from None


def wait_for(check: Callable[[], Any], timeout: float = 60.0, what: str = "") -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def running_snare_tasks(client: Any) -> dict[str, list[str]]:
    """Keys of the extraction tasks each worker is executing now (workers with none left out)."""
    running = client.run(lambda dask_worker: [str(ts.key) for ts in dask_worker.state.executing])
    return {addr: [k for k in keys if k.startswith("snare-")] for addr, keys in running.items()
            if any(k.startswith("snare-") for k in keys)}


def worker_running_unit(client: Any, unit: int) -> str | None:
    """Address of the worker now executing the object task that holds `unit`."""
    running = running_snare_tasks(client)
    return next((addr for addr, keys in running.items() if any(f"snare-object-u{unit}-" in k for k in keys)), None)


def markers(store: str, kind: str = "object") -> int:
    return len(unit_markers(Path(store), kind))


# -- tests ---------------------------------------------------------------------------------------------
def test_cluster_run_equals_sequential_bit_for_bit(data, reference, cluster, tmp_path):
    store = f"file://{tmp_path}/features.zarr"  # an fsspec URL, shared by the worker processes
    summary = run_extract_dask(config(data, store), cluster.scheduler.address)
    assert counts(summary) == counts(reference[1])
    assert summary.images == N_OBJECTS * 8 and summary.texts_encoded == N_OBJECTS
    assert_same_store(store, reference[0])


def test_tasks_batch_exactly_like_the_sequential_runner(data, batch_size: int = 24):
    """Forward passes of the tasks (one unit each, decoding in a thread) must be exactly the sequential
    runner's (24 images = 3 objects: batches close inside units and at unit ends); in-process on memory://."""

    class Recording(Encoder):
        def encode_images(self, images: torch.Tensor) -> np.ndarray:
            self.batches.append(len(images))
            return super().encode_images(images)

    encoder = Recording(SPEC)
    ids = [f"obj{i:03d}" for i in range(3 * UNITS["object"])]
    source = ViewSource(data[0])

    def fresh(url: str):
        group = open_encoder_group(config(data, url, batch_size=batch_size), encoder)
        return group, group.plan("object", ids)[0]

    encoder.batches = []
    seq, plans = fresh(f"memory://seq-{batch_size}.zarr")
    encode_object_units(encoder, seq, plans, lambda ids: iter_decoded(source, ids, encoder.preprocess, 0),
                        batch_size, False)
    sequential_batches = encoder.batches
    assert sequential_batches == [24, 24, 16] * 3  # 3 objects of 8 views, closed early at each unit's end

    encoder.batches = []
    group, plans = fresh(f"memory://dist-{batch_size}.zarr")
    ref = jobs.GroupRef(group.store.url, group.key, SPEC, source.views, "float16")
    tasks = jobs.object_jobs(ref, source, plans, batch_size, False, units_per_job=1)  # as a cluster gets them
    assert [[p.unit for p in j.plans] for j in tasks] == [[0], [1], [2]]
    jobs._ENCODERS[SPEC] = encoder  # this process's worker cache: the recording encoder serves the tasks
    try:
        results = [jobs.run_job(job) for job in tasks]
    finally:
        jobs._ENCODERS.pop(SPEC)
    assert all(r.error is None for r in results)
    assert encoder.batches == sequential_batches
    assert group.array("image")[:].tobytes() == seq.array("image")[:].tobytes()
    assert {u: (m.start, m.n) for u, m in group.units("object", refresh=True).items()} == \
        {u: (m.start, m.n) for u, m in seq.units("object", refresh=True).items()}


def test_memory_store_in_one_process_and_refused_on_a_cluster(data, reference):
    summary = run_extract(config(data, "memory://one.zarr"))
    assert counts(summary) == counts(reference[1])
    assert_same_store("memory://one.zarr", reference[0])
    with pytest.raises(BadInputError, match="memory:// stores live inside one process"):
        run_extract_dask(config(data, "memory://two.zarr"), "local:2")


def test_worker_killed_mid_task_store_complete_and_identical(data, reference, cluster, fifo_views, tmp_path):
    views, fifo, png = fifo_views
    store = str(tmp_path / "features.zarr")
    pids_before = set(cluster.run(os.getpid).values())
    with background() as pool:
        run = pool.submit(run_extract_dask, config(data, store, views), cluster.scheduler.address)
        victim = wait_for(lambda: worker_running_unit(cluster, FIFO_UNIT), what="the last unit's task to run")
        pid = cluster.run(os.getpid)[victim]
        os.kill(pid, signal.SIGKILL)  # mid-task: it is blocked reading one of its views
        # Feed once the victim has exited, and keep feeding: a write made while it dies pairs with it and is lost.
        wait_for(lambda: gone(pid), timeout=60, what=f"the killed worker (pid {pid}) to exit")
        pool.submit(feed_until, fifo, png, run.done)  # the retry (on either worker) reads the view
        summary = result_within(run, cluster, 240)
    assert pid in pids_before and pid not in cluster.run(os.getpid).values()
    assert counts(summary) == counts(reference[1])
    assert_same_store(store, reference[0])


def test_second_writer_refused_while_a_cluster_run_holds_the_group(data, reference, cluster, fifo_views, tmp_path):
    views, fifo, png = fifo_views
    store = str(tmp_path / "features.zarr")
    with background() as pool:
        first = pool.submit(run_extract_dask, config(data, store, views), cluster.scheduler.address)
        wait_for(lambda: worker_running_unit(cluster, FIFO_UNIT), what="the first run's last unit to run")
        with pytest.raises(StoreError, match="is being written by pid"):
            run_extract_dask(config(data, store), cluster.scheduler.address)  # a second cluster run
        with pytest.raises(StoreError, match="is being written by pid"):
            run_extract(config(data, store))  # or a sequential one
        pool.submit(feed_until, fifo, png, first.done)
        result_within(first, cluster, 120)
    assert_same_store(store, reference[0])


def test_bad_images_skipped_like_sequential_or_stop_the_run(data, cluster, tmp_path):
    views = tmp_path / "views"
    shutil.copytree(data[0], views)
    (views / "obj010" / "obj010-7.png").write_bytes(b"not a png")
    want = run_extract(config(data, tmp_path / "seq.zarr", views, skip_bad=True))
    got = run_extract_dask(config(data, tmp_path / "dask.zarr", views, skip_bad=True), cluster.scheduler.address)
    assert list(got.bad) == list(want.bad) == ["obj010"] and counts(got) == counts(want)
    assert_same_store(str(tmp_path / "dask.zarr"), str(tmp_path / "seq.zarr"))
    with pytest.raises(BadInputError, match="obj010-7.png: not a readable image"):  # returned, not retried
        run_extract_dask(config(data, tmp_path / "stop.zarr", views), cluster.scheduler.address)
    assert not FeatureStore(tmp_path / "stop.zarr").fs.glob(f"{tmp_path}/stop.zarr/_locks/*.lock")


DRIVER = textwrap.dedent("""
    import sys
    from pathlib import Path
    from snare_features.cluster import DaskMapper
    from snare_features.encoders import EncoderSpec
    from snare_features.extract import ExtractConfig, run_extract
    from snare_features.sources import ViewSource

    views, ann, model, store = sys.argv[1:]
    cfg = ExtractConfig(source=ViewSource(Path(views)), annotations=[Path(ann)], workers=0, progress=False,
                        encoder=EncoderSpec(model, "none", "cpu"), store=store, unit_rows={"object": 8, "text": 16})
    run_extract(cfg, mapper=DaskMapper("local:1", "extract"))
""")


def test_whole_cluster_killed_then_rerun_resumes(data, reference, cluster, fifo_views, tmp_path):
    views, fifo, png = fifo_views
    store = str(tmp_path / "features.zarr")
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, str(views), str(data[1]), SPEC.model, store],
                              cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:  # the one worker finishes every unit but the blocked last one; then driver, scheduler and worker die at once
        wait_for(lambda: markers(store) == N_OBJECTS // UNITS["object"] - 1 or driver.poll() is not None,
                 timeout=120, what="the other units")
        assert driver.poll() is None, driver.stderr.read().decode()[-3000:]
        group = [driver.pid] + [p.pid for p in psutil.Process(driver.pid).children(recursive=True)]
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    wait_for(lambda: not any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
                             for p in group), timeout=30, what="the killed cluster's processes to go")
    assert not FeatureStore(store).group().complete()
    fifo.unlink()
    fifo.write_bytes(png)
    summary = run_extract_dask(config(data, store, views), cluster.scheduler.address)  # takes the stale lock
    assert summary.objects_encoded == UNITS["object"] and summary.objects_skipped == N_OBJECTS - UNITS["object"]
    assert summary.texts_encoded == 0 and summary.texts_skipped == N_OBJECTS
    assert_same_store(store, reference[0])


def test_map_on_dask_keeps_order_and_raises_task_errors(cluster):
    assert dist.map_on_dask(partial(pow, exp=2), range(25), "local:2", "squares", progress=False) == \
        [i * i for i in range(25)]  # its own LocalCluster, closed after
    address = cluster.scheduler.address
    assert dist.map_on_dask(lambda s: s.upper(), ["a", "b"], address, "upper", progress=False) == ["A", "B"]
    with pytest.raises(ZeroDivisionError):
        dist.map_on_dask(partial(divmod, 1), [1, 0, 2], address, "divide", progress=False, retries=0)


def test_cluster_argument_errors():
    with pytest.raises(BadInputError, match="local:N"):
        with dist.connect("local:zero"):
            pass
    with pytest.raises(BadInputError, match="could not reach a dask scheduler"):
        with dist.connect("tcp://127.0.0.1:9", timeout="1s"):
            pass


def test_local_and_cluster_runs_call_the_same_job_function(data, reference, cluster, tmp_path):
    """One runner: whatever the mapper, it is handed `jobs.run_job` and the same kind of jobs."""
    seen: dict[str, list[Any]] = {"local": [], "cluster": []}

    def recording(name: str, inner: Any) -> Any:
        def mapper(fn: Any, items: Any) -> Any:
            items = list(items)
            seen[name].append((getattr(fn, "func", fn), [type(j).__name__ for j in items]))
            return inner(fn, items)

        mapper.distributed = getattr(inner, "distributed", False)
        return mapper

    local = run_extract(config(data, tmp_path / "local.zarr"), mapper=recording("local", map))
    on_cluster = run_extract(config(data, tmp_path / "cluster.zarr"),
                             mapper=recording("cluster", dist.DaskMapper(cluster.scheduler.address, "extract")))
    (fn_local, kinds_local), = seen["local"]
    (fn_cluster, kinds_cluster), = seen["cluster"]
    assert fn_local is fn_cluster is jobs.run_job
    assert set(kinds_local) == set(kinds_cluster) == {"TextJob", "ObjectJob"}
    assert kinds_local.count("ObjectJob") == 1 and kinds_cluster.count("ObjectJob") == N_OBJECTS // UNITS["object"]
    assert counts(local) == counts(on_cluster) == counts(reference[1])
    assert_same_store(str(tmp_path / "local.zarr"), reference[0])
    assert_same_store(str(tmp_path / "cluster.zarr"), reference[0])


def test_info_names_the_device_each_cluster_worker_encoded_on(data, cluster, tmp_path):
    """Issue 20: the store records where its features were computed (per worker device), and `info` shows it."""
    from snare_features.runtime import describe_device
    from snare_features.store.summary import describe_group

    store = f"file://{tmp_path}/features.zarr"
    summary = run_extract_dask(config(data, store), cluster.scheduler.address)
    on_workers = set(cluster.run(describe_device, "cpu").values())
    assert set(summary.devices) <= on_workers and summary.devices
    assert sum(c["objects"] for c in summary.devices.values()) == N_OBJECTS
    assert sum(c["texts"] for c in summary.devices.values()) == N_OBJECTS
    assert describe_group(FeatureStore(store).group())["extracted_on"] == summary.devices
