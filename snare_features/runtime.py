"""Threads and devices for every process snare-feat starts: a fair share of a busy CPU, every GPU of a machine.

Torch's CPU kernels run on an OpenMP pool whose threads spin while they wait for each other (libgomp spins
~300,000 iterations before it sleeps). When another process holds a core, a thread ends up spinning for a
partner that is not scheduled, and a training step measured 4,082 ms instead of 446 ms on this project's 2-core
machine under load 7. `OMP_WAIT_POLICY=PASSIVE` makes waiting threads sleep at once; it only counts when it is in
the environment before torch loads its OpenMP runtime, so the console script sets it first thing
(`quiet_openmp`), and the processes we start (dask workers, decoding workers) inherit it or get it in their
`worker_env`. A user's own OMP_WAIT_POLICY or GOMP_SPINCOUNT is kept.

N workers on one machine share its cores (`threads_per_worker`) and its GPUs: worker i gets GPU `i mod G` of
the G visible ones (`assign_gpus`), through its own CUDA_VISIBLE_DEVICES, set before CUDA initialises there.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import MutableMapping, Sequence

from snare_features.errors import BadInputError

OPENMP_DEFAULTS = {"OMP_WAIT_POLICY": "PASSIVE"}
THREADS_ENV = "SNARE_FEAT_TORCH_THREADS"  # torch intra-op threads in a worker process (read by apply_threads)
VISIBLE = "CUDA_VISIBLE_DEVICES"


def quiet_openmp(env: MutableMapping[str, str] | None = None) -> None:
    """OpenMP threads that sleep while they wait (see the module docstring), unless the user chose otherwise.
    Call it before torch is imported: afterwards it changes nothing in this process, only in its children."""
    env = os.environ if env is None else env
    if "GOMP_SPINCOUNT" in env:  # the user tuned libgomp's spinning themselves
        return
    for name, value in OPENMP_DEFAULTS.items():
        env.setdefault(name, value)


def available_cores() -> int:
    """Cores this process may run on: its CPU affinity (taskset, a batch system's cpuset), bounded by a cgroup
    CPU quota (a container's --cpus) where there is one."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        cores = os.cpu_count() or 1
    try:
        quota, period = open("/sys/fs/cgroup/cpu.max").read().split()[:2]
        if quota != "max":
            cores = min(cores, max(1, int(int(quota) // int(period))))
    except (OSError, ValueError):
        pass
    return max(1, cores)


def threads_per_worker(n_workers: int, cores: int | None = None) -> int:
    """Torch threads for each of `n_workers` processes of one machine: the cores split evenly, at least one."""
    return max(1, (cores or available_cores()) // max(1, n_workers))


def parse_gpus(spec: str | None) -> list[int] | None:
    """`--gpus 0,2` -> [0, 2] (positions among the visible GPUs); None or "" -> None (all of them)."""
    if not spec:
        return None
    try:
        picked = [int(part) for part in spec.split(",")]
    except ValueError:
        raise BadInputError(f"--gpus {spec!r}: expected GPU numbers separated by commas, e.g. 0,2") from None
    if any(i < 0 for i in picked) or len(set(picked)) != len(picked):
        raise BadInputError(f"--gpus {spec!r}: GPU numbers must be distinct and >= 0")
    return picked


def visible_gpus(env: MutableMapping[str, str] | None = None) -> list[str]:
    """The GPUs this process may use, as CUDA_VISIBLE_DEVICES entries: the user's mask when set (indices or
    GPU-UUIDs, in their order), else every GPU torch counts (none without CUDA)."""
    env = os.environ if env is None else env
    if VISIBLE in env:
        return [d.strip() for d in env[VISIBLE].split(",") if d.strip()]
    try:
        import torch

        return [str(i) for i in range(torch.cuda.device_count())]
    except Exception:  # a torch without CUDA support
        return []


def assign_gpus(n_workers: int, visible: Sequence[str], picked: Sequence[int] | None = None) -> list[str | None]:
    """The CUDA_VISIBLE_DEVICES value of each worker: worker i gets GPU `i mod G` of the G visible (or picked)
    ones; None for every worker when there is no GPU. More workers than GPUs share them round-robin (warned)."""
    gpus = list(visible)
    if picked is not None:
        beyond = [i for i in picked if i >= len(gpus)]
        if beyond:
            raise BadInputError(f"--gpus {','.join(map(str, picked))}: GPU {beyond[0]} is not visible here "
                                f"({len(gpus)} visible: {','.join(gpus) or 'none'})")
        gpus = [gpus[i] for i in picked]
    if not gpus:
        return [None] * n_workers
    if n_workers > len(gpus):
        warnings.warn(f"{n_workers} workers share {len(gpus)} GPU(s) round-robin ({VISIBLE} per worker: "
                      f"{', '.join(gpus[i % len(gpus)] for i in range(n_workers))})", stacklevel=2)
    return [gpus[i % len(gpus)] for i in range(n_workers)]


def uses_gpus(device: str) -> bool:
    """Whether workers asked for `device` get a GPU each: `auto` and `cuda` do; `cpu` and an explicit `cuda:N`
    (the user named the device for every worker) do not."""
    return device in ("auto", "cuda")


def side_by_side_warning(n_workers: int, device: str, cores: int | None = None) -> str | None:
    """Why `n_workers` runs side by side on this machine's CPU may lose to the same runs one after another: each
    gets fewer than 2 torch threads. Measured on 2 cores (docs/performance.md): two 1-epoch runs took 18.6 s with
    `--parallel 2` and 9.0 s one after the other, and `make study`'s long runs were 1.7x slower side by side.
    None where the runs are on GPUs or each keeps at least 2 threads."""
    on_gpu = device.startswith("cuda:") or (uses_gpus(device) and bool(visible_gpus()))
    threads = threads_per_worker(n_workers, cores)
    if n_workers < 2 or on_gpu or threads >= 2:
        return None
    return (f"{n_workers} runs side by side on {cores or available_cores()} CPU cores get {threads} torch thread "
            "each; on 2 cores one run after another with every core was about 2x faster (docs/performance.md); "
            "leave out --parallel / --cluster local:N unless the machine has spare cores")


def worker_envs(n_workers: int, device: str = "auto", gpus: Sequence[int] | None = None,
                cores: int | None = None) -> list[dict[str, str]]:
    """The environment of each of `n_workers` local worker processes: the OpenMP wait policy, its share of the
    cores and, for GPU work, its own CUDA_VISIBLE_DEVICES."""
    base = {name: os.environ[name] for name in (*OPENMP_DEFAULTS, "GOMP_SPINCOUNT") if name in os.environ}
    quiet_openmp(base)  # the user's own settings, else ours
    base[THREADS_ENV] = str(threads_per_worker(n_workers, cores))
    devices = assign_gpus(n_workers, visible_gpus(), gpus) if uses_gpus(device) else [None] * n_workers
    return [{**base, **({VISIBLE: d} if d is not None else {})} for d in devices]


def apply_threads() -> int:
    """Set torch's intra-op threads from SNARE_FEAT_TORCH_THREADS (a worker's share of the cores); every task
    calls it first. Returns the count."""
    import torch

    threads = os.environ.get(THREADS_ENV)
    if threads and torch.get_num_threads() != int(threads):
        torch.set_num_threads(int(threads))
    return torch.get_num_threads()


def device_record() -> dict[str, str | None]:
    """Which device this process computes on, for config.json and store records: the GPU torch sees first (its
    name and this process's CUDA_VISIBLE_DEVICES) or the CPU, and the torch threads."""
    import torch

    record: dict[str, str | None] = {"visible_devices": os.environ.get(VISIBLE),
                                     "threads": str(torch.get_num_threads())}
    if torch.cuda.is_available():
        record["gpu"] = torch.cuda.get_device_name(0)
    return record


def describe_device(device: object) -> str:
    """One line naming where this process computes, for records a person reads (`info`, an extract's summary):
    e.g. "cuda:0 (NVIDIA H100 80GB HBM3; CUDA_VISIBLE_DEVICES=2)" or "cpu (2 threads)"."""
    import torch

    device = torch.device(device)  # type: ignore[arg-type]
    if device.type == "cuda" and torch.cuda.is_available():
        index = device.index if device.index is not None else torch.cuda.current_device()
        mask = os.environ.get(VISIBLE)
        where = f"; {VISIBLE}={mask}" if mask is not None else ""
        return f"cuda:{index} ({torch.cuda.get_device_name(index)}{where})"
    if device.type == "cpu":
        threads = torch.get_num_threads()
        return f"cpu ({threads} thread{'' if threads == 1 else 's'})"
    return str(device)
