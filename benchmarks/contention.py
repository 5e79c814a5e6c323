"""Speed on a busy CPU: each figure measured side by side with torch's OpenMP threads spinning while they wait
(libgomp's default, what snare-feat ran with before `runtime.quiet_openmp`) and sleeping (OMP_WAIT_POLICY=PASSIVE,
what it runs with now), on a quiet machine and with 1 and 2 CPU burners beside it.

    python benchmarks/contention.py [--burners 0,1,2] [--figures warmup,train-fp32,train-bf16,extract,parallel]

Each measurement is a fresh process (the wait policy only counts when torch loads its OpenMP runtime); the two
policies alternate inside each burner level, so they see the same machine. Fair share with k burners on c cores
is a slowdown of (c + k) / c; the target is within 1.5x of it, and a quiet machine no more than 5 % slower.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
POLICIES = {"spin (before)": {"GOMP_SPINCOUNT": "300000"},  # libgomp's own default, spelled out: kept as the user's
            "passive (now)": {},  # the console script / runtime.quiet_openmp default
            "short spin": {"GOMP_SPINCOUNT": "10000"},  # a candidate middle way: spin briefly, then sleep
            "spin 1000": {"GOMP_SPINCOUNT": "1000"}}  # a shorter one
DEFAULT_POLICIES = ("spin (before)", "passive (now)")
FIGURES = ("warmup", "train-fp32", "train-bf16", "extract", "parallel", "sequential")
UNITS = {"warmup": "ms/step", "train-fp32": "samples/s", "train-bf16": "samples/s", "extract": "images/s",
         "parallel": "s", "sequential": "s"}
HIGHER_IS_BETTER = {"warmup": False, "train-fp32": True, "train-bf16": True, "extract": True, "parallel": False,
                    "sequential": False}


# -- the figures, each run in its own process ------------------------------------------------------------------
def figure_warmup(steps: int = 8) -> float:
    """One step of the demo encoder's contrastive warm-up as the demo runs it (benchmarks/warmup_step.py: batch 32
    descriptions, 64 views, on two replicas in threads that split torch's threads, WarmupConfig.replicas)."""
    import torch

    from snare_features.producers.warmup import WarmupConfig

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from warmup_step import demo_inputs, warmup_steps

    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))
    inputs = demo_inputs()
    optimizer = torch.optim.AdamW(inputs.model.parameters(), lr=1e-3, fused=True)
    with warmup_steps(inputs, optimizer, WarmupConfig.replicas) as step:
        step()  # the first step allocates
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        return 1000 * (time.perf_counter() - t0) / steps


def figure_train(precision: str, batches: int = 12) -> float:
    """MAGiC's real training loop (`train.train_epoch`) at batch 64 on SNARE-shaped random features."""
    import numpy as np
    import torch

    spec = importlib.util.spec_from_file_location("bench_train", ROOT / "benchmarks" / "train.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)  # type: ignore[union-attr]
    from magic_model.config import TrainConfig
    from magic_model.data import SnareDataset
    from magic_model.models import build_model
    from magic_model.train import make_optimizer, train_epoch

    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))
    rng = np.random.default_rng(0)
    entries = bench.split(4_000, 800, 3_000, rng, "tr")
    ids = list(dict.fromkeys(o for e in entries for o in e.objects))
    texts = list(dict.fromkeys(e.annotation for e in entries))
    group = bench.RandomGroup(ids, texts, rng.integers(6, 18, size=len(texts)))
    data = SnareDataset(entries, group, train=True, seed=0)
    torch.manual_seed(0)
    model = build_model("magic", image_dim=512, text_width=512, embed_dim=512)
    opt, sched = make_optimizer(TrainConfig(train="-", val="-", out="-").resolved(), model)
    kw = dict(batch_size=64, label_smoothing=0.1, precision=precision, scaler=None)
    train_epoch(model, opt, sched, data, epoch=0, max_batches=2, **kw)
    stats = train_epoch(model, opt, sched, data, epoch=1, max_batches=batches, **kw)
    return stats.samples / stats.seconds


def figure_extract(work: Path) -> float:
    """`run_extract` images/s with the demo's stand-in encoder, PNG -> store, its decoding thread."""
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import make_screenshots

    from snare_features.encoders import EncoderSpec
    from snare_features.extract import ExtractConfig, run_extract
    from snare_features.sources import ViewSource

    shots = work / "shots"
    ids = [f"obj{i:03d}" for i in range(24)]
    if not shots.exists():
        make_screenshots(shots, ids, size=128)
    ann = work / "ann.json"
    ann.write_text(json.dumps([{"annotation": f"thing {i}", "objects": [ids[i], ids[i + 1]], "ans": 0,
                                "visual": True} for i in range(len(ids) - 1)]))
    store = Path(tempfile.mkdtemp(dir=work)) / "features.zarr"
    spec = EncoderSpec(model=str(ROOT / "snare_features/configs/demo-clip.json"), pretrained="none", device="cpu")
    t0 = time.perf_counter()
    run_extract(ExtractConfig(source=ViewSource(shots), annotations=[ann], encoder=spec, store=str(store),
                              workers=0, progress=False))
    return len(ids) * 8 / (time.perf_counter() - t0)


def figure_parallel(work: Path, parallel: bool = True) -> float:
    """Wall time of `snare-feat train --seeds 0-1 --parallel 2` (1 epoch each) on a small real store; with
    `parallel` False the same two runs one after the other in one process with all the cores (the "sequential"
    figure, to tell whether two workers of cores/2 threads beat one of all of them)."""
    store = work / "parallel-store"
    sys.path.insert(0, str(ROOT / "tests"))
    if not (store / "features.zarr").exists():
        from conftest import make_screenshots

        from snare_features.encoders import EncoderSpec
        from snare_features.extract import ExtractConfig, run_extract
        from snare_features.sources import ViewSource

        ids = [f"obj{i:03d}" for i in range(60)]
        make_screenshots(store / "shots", ids)
        entries = [{"annotation": f"a thing numbered {i % 40}", "objects": [ids[i % 60], ids[(i + 7) % 60]],
                    "ans": i % 2, "visual": bool(i % 3)} for i in range(600)]
        (store / "train.json").write_text(json.dumps(entries[:500]))
        (store / "val.json").write_text(json.dumps(entries[500:]))
        tiny = EncoderSpec(model=str(ROOT / "tests/data/tiny-clip.json"), pretrained="none", device="cpu")
        run_extract(ExtractConfig(source=ViewSource(store / "shots"), annotations=[store / "train.json",
                                  store / "val.json"], encoder=tiny, store=str(store / "features.zarr"), workers=0,
                                  progress=False))
    out = Path(tempfile.mkdtemp(dir=work)) / "runs"
    t0 = time.perf_counter()
    subprocess.run([str(Path(sys.executable).with_name("snare-feat")), "train", "--train", str(store / "train.json"),
                    "--val", str(store / "val.json"), "--store", str(store / "features.zarr"), "--seeds", "0-1",
                    *(["--parallel", "2"] if parallel else []), "--epochs", "1", "--warmup-steps", "5",
                    "--no-progress", "--out", str(out)],
                   check=True, capture_output=True)
    return time.perf_counter() - t0


def child(name: str, work: Path) -> float:
    if name == "warmup":
        return figure_warmup()
    if name.startswith("train-"):
        return figure_train(name.removeprefix("train-"))
    if name == "extract":
        return figure_extract(work)
    return figure_parallel(work, parallel=name == "parallel")


# -- the side-by-side table ------------------------------------------------------------------------------------
def measure(name: str, policy: dict[str, str], work: Path) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    if not policy:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    env.update(policy)
    out = subprocess.run([sys.executable, __file__, "--child", name, "--work", str(work)], env=env, check=True,
                         capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def burners(k: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(k)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--burners", default="0,1,2")
    parser.add_argument("--figures", default=",".join(FIGURES))
    parser.add_argument("--policies", default=",".join(DEFAULT_POLICIES), help=f"of {', '.join(POLICIES)}")
    parser.add_argument("--repeats", type=int, default=1, help="measurements per cell (the table shows the median)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(child(args.child, args.work))
        return
    figures = args.figures.split(",")
    levels = [int(k) for k in args.burners.split(",")]
    cores = os.cpu_count() or 1
    results: dict[tuple[str, str, int], float] = {}
    loads: dict[int, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name in figures:  # set-up (screenshots, a store) outside the timed runs
            if name in ("extract", "parallel", "sequential"):
                measure(name, POLICIES["passive (now)"], work)
        for k in levels:
            procs = burners(k)
            try:
                time.sleep(2)
                for name in figures:
                    for label, policy in ((p, POLICIES[p]) for p in args.policies.split(",")):
                        loads.setdefault(k, []).append(os.getloadavg()[0])
                        results[name, label, k] = statistics.median(
                            measure(name, policy, work) for _ in range(max(1, args.repeats)))
                        print(f"  {name:<11} {label:<14} burners={k}: {results[name, label, k]:.1f} "
                              f"{UNITS[name]} (load {loads[k][-1]:.1f})", file=sys.stderr)
            finally:
                for p in procs:
                    p.kill()
    print(f"\n{cores} cores; load average (1 min) while measuring: "
          + ", ".join(f"{k} burner(s) {min(v):.1f}-{max(v):.1f}" for k, v in loads.items()))
    print("\n| figure | policy | " + " | ".join(f"{k} burner(s)" for k in levels) + " | slowdown vs fair share |")
    print("|---|---|" + "---:|" * len(levels) + "---|")
    policies = args.policies.split(",")
    for name in figures:
        for label in policies:
            cells, worst = [], 0.0
            for k in levels:
                value = results[name, label, k]
                base = results[name, label, levels[0]]
                slow = (base / value) if HIGHER_IS_BETTER[name] else (value / base)
                fair = (cores + k) / cores
                worst = max(worst, slow / fair)
                cells.append(f"{value:,.1f}" + (f" ({slow:.1f}x)" if k else ""))
            print(f"| {name} ({UNITS[name]}) | {label} | " + " | ".join(cells) + f" | {worst:.2f}x |")
    if levels[0] == 0 and set(DEFAULT_POLICIES) <= set(policies):
        print("\nquiet machine, passive vs spin: " + ", ".join(
            f"{name} {_ratio(results, name, levels[0]):+.0%}" for name in figures))


def _ratio(results: dict, name: str, k: int) -> float:
    """How much slower (positive) the passive policy is than spinning, at burner level k."""
    spin, passive = results[name, "spin (before)", k], results[name, "passive (now)", k]
    return (spin / passive - 1) if HIGHER_IS_BETTER[name] else (passive / spin - 1)


if __name__ == "__main__":
    main()
