"""Running many independent tasks on dask.distributed: connecting (a LocalCluster started here, a scheduler
address or a scheduler file), and a `map` whose items run as tasks on the workers.

Nothing here knows what the tasks do: extraction (one task per store unit), rendering (one per mesh) and
seed sweeps (one per seed) all hand their worker function and items to `DaskMapper` or `map_on_dask`.
"""

from __future__ import annotations

import contextlib
import time
import uuid
import warnings
from collections.abc import Callable, Iterable, Iterator
from functools import cache, partial
from pathlib import Path
from typing import Any, TypeVar

import fsspec
from tqdm.auto import tqdm

from snare_features.errors import BadInputError
from snare_features.interrupts import check as check_interrupt
from snare_features.runtime import apply_threads, side_by_side_warning, worker_envs

T = TypeVar("T")
R = TypeVar("R")

LOCAL = "local:"
RETRIES = 3  # re-runs of a task that raised an unexpected error (a killed worker is rescheduled by dask itself)


@contextlib.contextmanager
def connect(cluster: str, *, timeout: str = "30s", device: str = "auto", gpus: list[int] | None = None
            ) -> Iterator[Any]:
    """A `distributed.Client` for `local:N` (N worker processes started here and closed after, each with its
    share of the cores and, for `device` auto or cuda, its own GPU: `runtime.worker_envs`), a scheduler address
    (`tcp://host:8786`, an existing `dask scheduler`, dask-jobqueue or dask-kubernetes cluster) or a scheduler
    JSON file (`dask scheduler --scheduler-file`). Workers of a cluster started elsewhere keep the devices and
    environment they were started with."""
    from distributed import Client

    if cluster.startswith(LOCAL):
        n = local_workers(cluster) or 0
        if n < 1:
            raise BadInputError(f"--cluster {cluster!r}: expected local:N with N >= 1 worker processes")
        with local_cluster(worker_envs(n, device, gpus)) as local, Client(local) as client:
            yield client
        return
    try:
        if cluster.endswith(".json") and Path(cluster).is_file():
            client = Client(scheduler_file=cluster, timeout=timeout)
        else:
            client = Client(cluster, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as err:
        raise BadInputError(f"--scheduler {cluster!r}: could not reach a dask scheduler ({err}); start one with "
                            "`dask scheduler` and workers with `dask worker ADDRESS`, or use --cluster local:N"
                            ) from None
    with client:
        yield client


def local_cluster(envs: list[dict[str, str]]) -> Any:
    """A cluster of one single-threaded worker process (a dask Nanny) per environment in `envs`, on this machine:
    dask's LocalCluster gives every worker the same environment, so the spec is spelled out worker by worker.
    Its workers get `WORKER_CLOSE_S` to stop when it closes (`patient_nanny`)."""
    import logging

    from distributed import Scheduler, SpecCluster

    workers = {i: {"cls": patient_nanny(), "options": {"nthreads": 1, "env": env, "memory_limit": "auto"}}
               for i, env in enumerate(envs)}
    return SpecCluster(workers=workers, scheduler={"cls": Scheduler, "options": {"dashboard_address": ":0"}},
                       silence_logs=logging.WARNING, name="snare-feat-local")


WORKER_CLOSE_S = 60.0  # how long a closing local worker may take to stop; dask's own 5 s expire on a busy machine


@cache
def patient_nanny() -> type:
    """dask's Nanny, giving its worker process `WORKER_CLOSE_S` to stop instead of dask's 5 s (4 s to stop, then
    SIGKILL and 5 s to see it gone). On a loaded machine (2 cores, 2 other busy processes) a worker that had
    finished its work took longer, and the whole close raised TimeoutError after the work was done. A worker
    that still has not gone after that is reported with a warning: the results are already written."""
    from distributed import Nanny

    class PatientNanny(Nanny):
        async def close(self, timeout: float = WORKER_CLOSE_S, reason: str = "nanny-close") -> Any:
            try:
                return await super().close(timeout=timeout, reason=reason)  # reaches "closed" even if it raises
            except TimeoutError:
                warnings.warn(f"a local dask worker ({self.address_safe}) had not stopped {timeout:.0f} s after "
                              "it was asked to, and was killed", stacklevel=1)
                return "OK"

    return PatientNanny


def _with_worker_threads(fn: Callable[[T], R], item: T) -> R:
    apply_threads()
    return fn(item)


class DaskMapper:
    """A drop-in for the builtin `map` that runs each item as one task on `cluster` and yields the results
    (in completion order, or item order with `ordered`). When the consumer stops early (an error, Ctrl-C)
    the tasks left are cancelled and the ones still running are waited for, so a later run never overlaps
    them. `fn` must be picklable (module-level, or a partial of one)."""

    distributed = True  # runners check this: paths must then be reachable from every worker

    def __init__(self, cluster: str, desc: str, *, retries: int = RETRIES, ordered: bool = False,
                 progress: bool = False, device: str = "auto", gpus: list[int] | None = None,
                 warn_side_by_side: bool = False) -> None:
        self.cluster, self.desc, self.retries, self.ordered, self.progress = cluster, desc, retries, ordered, progress
        self.device, self.gpus = device, gpus  # what local workers are given (`connect`)
        self.warn_side_by_side = warn_side_by_side  # training runs: say when local workers starve each other

    def __call__(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
        items = list(items)
        if not items:
            return
        cluster = at_most(self.cluster, len(items))
        warning = side_by_side_warning(local_workers(cluster) or 0, self.device) if self.warn_side_by_side else None
        if warning:
            warnings.warn(warning, stacklevel=2)
        client_of = connect(cluster, device=self.device, gpus=self.gpus)
        with client_of as client, contextlib.closing(  # closed (cancel, drain) before the client
                _stream(client, partial(_with_worker_threads, fn), items, self.desc, self.retries)) as stream:
            with tqdm(total=len(items), desc=self.desc, unit="task", disable=not self.progress) as bar:
                if not self.ordered:
                    for _, result in stream:
                        check_interrupt()
                        bar.update(1)
                        yield result
                    return
                results: dict[int, R] = {}
                for index, result in stream:
                    check_interrupt()
                    results[index] = result
                    bar.update(1)
            yield from (results[i] for i in range(len(items)))


def at_most(cluster: str, tasks: int) -> str:
    """`local:N` with no more workers than tasks (`--parallel 4` with one seed starts one); an address as it is."""
    n = local_workers(cluster)
    if n is not None and n > tasks >= 1:
        return f"{LOCAL}{tasks}"
    return cluster  # an address, or a malformed local:N that connect refuses


def local_workers(cluster: str) -> int | None:
    """N of `local:N`; None for an address or a malformed local:N."""
    if not cluster.startswith(LOCAL):
        return None
    try:
        return int(cluster.removeprefix(LOCAL))
    except ValueError:
        return None


def _stream(client: Any, fn: Callable[[T], R], items: list[T], desc: str, retries: int) -> Iterator[tuple[int, R]]:
    """(item index, result) as tasks finish; unfinished tasks are cancelled and drained if the caller stops."""
    from distributed import as_completed

    run = uuid.uuid4().hex[:8]
    names = [getattr(item, "task_name", desc) for item in items]  # items may name their tasks (the dashboard)
    futures = client.map(fn, items, key=[f"{name}-{run}-{i}" for i, name in enumerate(names)], pure=False,
                         retries=retries)
    index = {f.key: i for i, f in enumerate(futures)}
    unfinished = {f.key: f for f in futures}
    try:
        for future in as_completed(futures):
            result = future.result()
            future.release()  # a finished task is never recomputed if the worker holding its result dies
            del unfinished[future.key]
            yield index[future.key], result
    except BaseException:  # GeneratorExit included: the consumer stopped early
        client.cancel(list(unfinished.values()))
        _drain(client, set(unfinished))
        raise


def _drain(client: Any, keys: set[str], timeout: float = 120.0) -> None:
    """Wait until none of `keys` still runs on a worker: a cancelled task may be writing its output."""
    deadline = time.monotonic() + timeout
    while keys and time.monotonic() < deadline:
        running = client.run(lambda dask_worker: [str(ts.key) for ts in dask_worker.state.executing])
        if not keys & {k for ks in running.values() for k in ks}:
            return
        time.sleep(0.2)
    if keys:
        warnings.warn(f"{len(keys)} task(s) may still be running after {timeout:.0f} s", stacklevel=3)


def map_on_dask(fn: Callable[[T], R], items: Iterable[T], cluster: str, desc: str, *, retries: int = RETRIES,
                progress: bool = True) -> list[R]:
    """`[fn(x) for x in items]` on a cluster (`local:N` or a scheduler address), results in item order, with a
    progress bar fed by finished tasks; the first failing item's exception is raised here."""
    return list(DaskMapper(cluster, desc, retries=retries, ordered=True, progress=progress)(fn, items))


def dask_mapper(cluster: str, desc: str, device: str = "auto", gpus: list[int] | None = None) -> DaskMapper:
    """The mapper for seed sweeps: one seed a task, results in seed order, one retry (a seed resumes from
    its own checkpoints); local workers get a GPU each for `device` auto or cuda (`connect`)."""
    return DaskMapper(cluster, desc, retries=1, ordered=True, progress=True, device=device, gpus=gpus,
                      warn_side_by_side=True)


def runs_mapper(cluster: str | None, parallel: int | None, desc: str, device: str = "auto",
                gpus: list[int] | None = None) -> Callable[..., Any]:
    """How `train --seeds` and `study` spread their runs: builtin `map` one after another, `--parallel N`
    side by side on this machine (a LocalCluster of N, worker i on GPU i mod G), or `--cluster` (a dask
    scheduler or local:N)."""
    if parallel is not None:
        if cluster is not None:
            from snare_features.errors import BadInputError

            raise BadInputError("give --parallel N (this machine) or --cluster (dask), not both")
        cluster = f"local:{parallel}"
    return map if cluster is None else dask_mapper(cluster, desc, device, gpus)


def shared_path(path: str | Path) -> str:
    """A local path as an absolute one, so workers started in another folder find the same file."""
    return str(Path(path).resolve()) if Path(path).exists() else str(path)


def shared_url(url: str) -> str:
    """A store URL every worker can open: local paths absolute; memory:// (one process only) refused."""
    protocol = fsspec.core.split_protocol(url)[0]
    if protocol is None:
        return str(Path(url).resolve())
    if protocol == "memory":
        raise BadInputError(f"--store {url}: memory:// stores live inside one process, so cluster workers cannot "
                            "write them; use a local path or a shared URL (file://, s3://, gs://)")
    return url


def worker_peak_rss(client: Any) -> dict[str, int]:
    """Peak resident memory (bytes) of every worker process, for benchmarks and capacity planning."""
    return client.run(_peak_rss)


def _peak_rss() -> int:
    """VmHWM of this process. Not getrusage's ru_maxrss: Linux carries that across exec, so a worker
    spawned (fork + exec) by a nanny living in a big driver process would report the driver's peak."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # KiB on Linux, bytes on macOS
