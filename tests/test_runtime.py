"""Threads and devices per worker: the assignment rule (N workers, G GPUs, a user's mask or --gpus), the OpenMP
wait policy, and real dask worker processes that each see the environment they were given."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from snare_features import cluster, runtime
from snare_features.errors import BadInputError


@pytest.mark.parametrize("n, visible, picked, expected", [
    (4, ["0", "1"], None, ["0", "1", "0", "1"]),
    (3, ["0", "1", "2", "3"], None, ["0", "1", "2"]),
    (3, ["2", "5"], None, ["2", "5", "2"]),  # a user's CUDA_VISIBLE_DEVICES=2,5: its entries, in its order
    (2, ["GPU-aa", "GPU-bb"], None, ["GPU-aa", "GPU-bb"]),  # UUID masks pass through
    (4, ["0", "1", "2", "3"], [0, 2], ["0", "2", "0", "2"]),  # --gpus 0,2
    (2, ["4", "6", "7"], [2], ["7", "7"]),  # --gpus counts among the visible ones
    (3, [], None, [None, None, None]),  # no GPU: nothing is set
])
def test_worker_i_gets_gpu_i_mod_g_of_the_visible_or_picked_ones(n, visible, picked, expected) -> None:
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert runtime.assign_gpus(n, visible, picked) == expected
    gpus = len(picked) if picked is not None else len(visible)
    shared = [w for w in caught if "round-robin" in str(w.message)]
    assert len(shared) == (1 if 0 < gpus < n else 0)  # more workers than GPUs is said, once


def test_gpus_beyond_the_visible_ones_or_malformed_are_refused() -> None:
    with pytest.raises(BadInputError, match="GPU 2 is not visible"):
        runtime.assign_gpus(2, ["0", "1"], [0, 2])
    for spec in ("0,x", "1,1", "-1"):
        with pytest.raises(BadInputError, match="--gpus"):
            runtime.parse_gpus(spec)
    assert runtime.parse_gpus("0,2") == [0, 2] and runtime.parse_gpus(None) is None


def test_the_users_mask_decides_which_gpus_are_visible() -> None:
    assert runtime.visible_gpus({"CUDA_VISIBLE_DEVICES": "3, 1"}) == ["3", "1"]
    assert runtime.visible_gpus({"CUDA_VISIBLE_DEVICES": ""}) == []


def test_cores_are_split_between_local_workers() -> None:
    assert [runtime.threads_per_worker(n, cores=16) for n in (1, 2, 3, 16, 32)] == [16, 8, 5, 1, 1]
    assert 1 <= runtime.available_cores() <= (os.cpu_count() or 1)


def test_openmp_threads_sleep_while_waiting_unless_the_user_chose() -> None:
    env: dict[str, str] = {}
    runtime.quiet_openmp(env)
    assert env == {"OMP_WAIT_POLICY": "PASSIVE"}
    mine = {"OMP_WAIT_POLICY": "ACTIVE"}
    runtime.quiet_openmp(mine)
    assert mine == {"OMP_WAIT_POLICY": "ACTIVE"}
    tuned = {"GOMP_SPINCOUNT": "10000"}
    runtime.quiet_openmp(tuned)
    assert tuned == {"GOMP_SPINCOUNT": "10000"}


def test_worker_envs_give_each_worker_its_share_and_only_gpu_work_a_gpu(monkeypatch) -> None:
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1,2")
    envs = runtime.worker_envs(2, "auto", cores=4)
    assert [e["CUDA_VISIBLE_DEVICES"] for e in envs] == ["0", "1"]
    assert all(e["SNARE_FEAT_TORCH_THREADS"] == "2" and e["OMP_WAIT_POLICY"] == "PASSIVE" for e in envs)
    assert all("CUDA_VISIBLE_DEVICES" not in e for e in runtime.worker_envs(2, "cpu", cores=4))
    assert all("CUDA_VISIBLE_DEVICES" not in e for e in runtime.worker_envs(2, "cuda:1", cores=4))


def _worker_view() -> dict[str, str | None]:
    import torch

    from snare_features.runtime import apply_threads

    return {"visible": os.environ.get("CUDA_VISIBLE_DEVICES"), "omp": os.environ.get("OMP_WAIT_POLICY"),
            "threads": str(apply_threads()), "torch_threads": str(torch.get_num_threads())}


@pytest.mark.timeout(300)
def test_local_cluster_workers_each_see_the_environment_they_were_given(monkeypatch) -> None:
    """Real worker processes: each reads back its own CUDA_VISIBLE_DEVICES (worker i: GPU i mod 3 of the user's
    mask) and its share of the cores, set before torch loaded there."""
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1,2")
    with cluster.connect("local:4", device="auto") as client:
        seen = client.run(_worker_view)
    visible = sorted(v["visible"] for v in seen.values())
    assert len(seen) == 4 and visible == ["0", "0", "1", "2"]
    share = str(runtime.threads_per_worker(4))
    assert all(v["omp"] == "PASSIVE" and v["threads"] == v["torch_threads"] == share for v in seen.values())


def test_the_console_script_sets_the_wait_policy_before_torch_loads() -> None:
    """The console script's entry point puts the policy in the environment before any command imports torch
    (libgomp reads it once, when torch loads it); a user's own setting is left alone."""
    code = ("import os, sys; sys.argv = ['snare-feat', '--help']\n"
            "from cli.app import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "print('policy', os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.stdout.strip().endswith("policy PASSIVE False"), out.stdout + out.stderr
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**env, "OMP_WAIT_POLICY": "ACTIVE"})
    assert out.stdout.strip().endswith("policy ACTIVE False"), out.stdout + out.stderr


def test_runs_side_by_side_on_too_few_cores_are_warned_about() -> None:
    """Two 1-thread runs took 2x as long as the same runs one after another on 2 cores (docs/performance.md)."""
    warning = runtime.side_by_side_warning(2, "cpu", cores=2)
    assert warning and "1 torch thread" in warning and "2 CPU cores" in warning
    assert runtime.side_by_side_warning(3, "cpu", cores=4) is not None  # 1 thread each
    assert runtime.side_by_side_warning(2, "cpu", cores=4) is None  # 2 threads each
    assert runtime.side_by_side_warning(1, "cpu", cores=1) is None  # nothing side by side
    assert runtime.side_by_side_warning(2, "cuda:0", cores=2) is None  # the runs are on a GPU


def test_sweeps_studies_and_extraction_hand_the_device_and_gpus_to_their_workers() -> None:
    """`--parallel N --gpus 0,2` reaches the workers' environments through the mapper; a malformed --gpus is a
    usage error before anything starts."""
    from conftest import snare_feat_here

    mapper = cluster.runs_mapper(None, 2, "seeds", "cuda", [0, 2])
    assert (mapper.cluster, mapper.device, mapper.gpus) == ("local:2", "cuda", [0, 2])
    assert cluster.runs_mapper(None, None, "seeds", "auto", None) is map
    for command in (("train", "--val", "v.json"), ("study", "--train", "t.json", "--val", "v.json"),
                    ("extract", "--screenshots", "s")):
        result = snare_feat_here(*command, "--gpus", "0,x")
        assert result.returncode == 2 and "--gpus" in result.stderr, result.stderr
