"""Seed sweeps (mean and std per split) and comparisons of two sweeps with Welch's t-test."""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from magic_model.config import TrainConfig
from magic_model.rundir import CONFIG, run_summary
from snare_features.errors import BadInputError
from snare_features.fileio import atomic_write, claim_folder, read_json

SPLITS = ("visual", "blind", "all")
SWEEP, SUMMARY = "sweep.json", "summary.json"
Mapper = Callable[[Callable[[TrainConfig], dict[str, Any]], Iterable[TrainConfig]], Iterable[dict[str, Any]]]


def train_one(config: TrainConfig, progress: bool = False) -> dict[str, Any]:
    """Train (or resume, if it was started with the same options) one run; top-level and picklable, for any map
    (dask too). A run there trained with other options is refused, never reported as this one (nor deleted).
    `progress`: the epoch bar and a line per epoch (one run in the foreground, as the demo's)."""
    from magic_model.train import resume, train

    if (Path(config.out) / CONFIG).exists():
        check_same_options(Path(config.out), config)
        return resume(config.out, progress=progress, changes={"epochs": config.epochs})
    return train(config, progress=progress)


def check_same_options(run: Path, config: TrainConfig) -> None:
    """Refuse to continue the run in `run` for `config` when it was trained with other options (the epochs may
    grow and the device change, as with --resume; an unset encoder means the store's one group)."""
    from magic_model.rundir import read_config

    recorded = TrainConfig.from_dict(read_config(run)["config"], str(run / CONFIG))
    _refuse_differences(run, "a run trained", option_differences(recorded, config))


def option_differences(recorded: TrainConfig, config: TrainConfig, ignore: Sequence[str] = ()
                       ) -> dict[str, tuple[Any, Any]]:
    """The options in which `config` differs from the `recorded` one, both resolved, except those a resumed run
    may change (RESUMABLE_CHANGES), `out` (a folder may move) and an unset encoder (the store's one group)."""
    from magic_model.config import RESUMABLE_CHANGES

    resolved = config.resolved()
    given = {k: v for k, v in resolved.to_dict().items() if k not in ("out", "options", *RESUMABLE_CHANGES, *ignore)
             and not (k == "encoder" and v is None)} | resolved.options
    differ = recorded.resolved().differences(given)
    return {"model": differ["model"]} if "model" in differ else differ  # another model: its options follow


def _refuse_differences(folder: Path, what: str, differ: dict[str, tuple[Any, Any]]) -> None:
    if differ:
        listing = ", ".join(f"{k} = {old!r} (now {new!r})" for k, (old, new) in differ.items())
        raise BadInputError(f"{folder}: holds {what} with other options: {listing}; give another --out, or "
                            f"delete {folder} to train it again")


def seed_configs(config: TrainConfig, seeds: Sequence[int]) -> list[TrainConfig]:
    """One config per seed, each writing `OUT/seed-<s>`."""
    return [replace(config, seed=s, out=str(Path(config.out) / f"seed-{s}")) for s in seeds]


def sweep(config: TrainConfig, seeds: Sequence[int], mapper: Mapper = map, progress: bool = True) -> dict[str, Any]:
    """Train every seed (through `mapper`: the builtin map, or a cluster's) and write `OUT/summary.json`.
    `progress`: one bar over the seeds (each finished run a step; hidden where stderr is not a terminal)."""
    from tqdm import tqdm

    if not seeds:
        raise BadInputError("--seeds: no seed given")
    out = claim_folder(config.out, "a seed sweep", "train --seeds", ours=is_sweep)
    if is_sweep(out):  # checked before sweep.json is rewritten: a refused sweep keeps its record
        _refuse_differences(out, "a seed sweep", option_differences(read_sweep(out)[0], config, ignore=("seed",)))
    for run_config in seed_configs(config, seeds):
        if (Path(run_config.out) / CONFIG).exists():
            check_same_options(Path(run_config.out), run_config)
    atomic_write(out / SWEEP, json.dumps({"config": config.to_dict(), "seeds": list(seeds)}).encode())
    runs = list(tqdm(mapper(train_one, seed_configs(config, seeds)), total=len(seeds), desc="seeds", unit="run",
                     disable=None if progress else True))
    return write_summary(out, runs)


def resume_sweep(sweep_dir: str | Path, mapper: Mapper = map, changes: dict[str, Any] | None = None,
                 progress: bool = True) -> dict[str, Any]:
    """Finish every seed of a sweep started with `sweep` (finished seeds are only re-read); `changes` as
    for `train.resume` (more epochs for every seed)."""
    config, seeds = read_sweep(sweep_dir)
    config = replace(config, out=str(Path(sweep_dir).resolve()))  # where it is now, never where sweep.json says
    config, changed = config.resolved().with_changes(changes or {}, str(Path(sweep_dir) / SWEEP))
    summary = sweep(config, seeds, mapper, progress)
    return {**summary, "changed": changed} if changed else summary


def read_sweep(sweep_dir: str | Path) -> tuple[TrainConfig, list[int]]:
    """The sweep's shared config and its seeds, from `sweep.json`."""
    path = Path(sweep_dir) / SWEEP
    spec = read_json(path, "sweep file")
    seeds = spec.get("seeds") if isinstance(spec, dict) else None
    if not isinstance(seeds, list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise BadInputError(f"{path}: not a snare-feat sweep file (expected 'config' and a list of 'seeds')")
    return TrainConfig.from_dict(spec.get("config"), str(path)), seeds


def is_sweep(path: str | Path) -> bool:
    return (Path(path) / SWEEP).exists()


def write_summary(out: Path, runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-seed best-validation accuracies, then mean and sample std per split."""
    summary = {
        "runs": runs,
        "mean": {s: seed_mean([r["best"][s] for r in runs if r["best"][s] is not None]) for s in SPLITS},
        "std": {s: seed_std([r["best"][s] for r in runs if r["best"][s] is not None]) for s in SPLITS},
    }
    atomic_write(out / SUMMARY, (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def seed_results(path: str | Path) -> dict[int, dict[str, float]]:
    """Best-validation accuracies per seed of a sweep directory, or of a single run."""
    path = Path(path)
    if is_sweep(path):
        dirs = [path / f"seed-{s}" for s in read_sweep(path)[1]]
    elif (path / CONFIG).exists():
        dirs = [path]
    else:
        raise BadInputError(f"{path}: neither a run nor a seed sweep (no {CONFIG} or {SWEEP})")
    results = {}
    for run in dirs:
        summary = run_summary(run)
        results[summary["seed"]] = summary["best"]
    return results


def compare(run_a: str | Path, run_b: str | Path) -> dict[str, Any]:
    """Per-seed best-val accuracies side by side and Welch's unpaired two-tailed t-test per split."""
    from scipy import stats

    a, b = seed_results(run_a), seed_results(run_b)
    tests = {}
    for split in SPLITS:
        xa = [r[split] for r in a.values() if r[split] is not None]
        xb = [r[split] for r in b.values() if r[split] is not None]
        test = stats.ttest_ind(xa, xb, equal_var=False) if len(xa) > 1 and len(xb) > 1 else None
        tests[split] = {
            "mean_a": seed_mean(xa),
            "mean_b": seed_mean(xb),
            "std_a": seed_std(xa),
            "std_b": seed_std(xb),
            "t": None if test is None else _finite(test.statistic),
            "p": None if test is None else _finite(test.pvalue),
        }
    return {
        "a": str(run_a),
        "b": str(run_b),
        "seeds_a": {str(k): v for k, v in a.items()},
        "seeds_b": {str(k): v for k, v in b.items()},
        "welch": tests,
    }


def format_comparison(result: dict[str, Any]) -> str:
    """The comparison as a terminal table: one row per seed, then means, stds and the t-tests."""

    def cell(value: float | None) -> str:
        return "      -" if value is None else f"{100 * value:7.2f}"

    head = f"{'seed':>6} | " + " ".join(f"{'A ' + s:>7} {'B ' + s:>7}" for s in SPLITS)
    lines = [f"A = {result['a']}", f"B = {result['b']}", head, "-" * len(head)]
    seeds = sorted(set(result["seeds_a"]) | set(result["seeds_b"]), key=int)
    for seed in seeds:
        ra, rb = result["seeds_a"].get(seed, {}), result["seeds_b"].get(seed, {})
        lines.append(f"{seed:>6} | " + " ".join(f"{cell(ra.get(s))} {cell(rb.get(s))}" for s in SPLITS))
    w = result["welch"]
    lines.append("-" * len(head))
    lines.append(
        f"{'mean':>6} | " + " ".join(f"{cell(w[s]['mean_a'])} {cell(w[s]['mean_b'])}" for s in SPLITS)
    )
    lines.append(f"{'std':>6} | " + " ".join(f"{cell(w[s]['std_a'])} {cell(w[s]['std_b'])}" for s in SPLITS))
    lines.append("Welch's t-test (unpaired, two-tailed), accuracies in %:")
    for s in SPLITS:
        t, p = w[s]["t"], w[s]["p"]
        lines.append(
            f"  {s:>6}: " + ("needs >= 2 seeds per side" if t is None and p is None else f"t = {t}, p = {p}")
        )
    return "\n".join(lines)


def seed_mean(values: Sequence[float]) -> float | None:
    return statistics.fmean(values) if values else None


def seed_std(values: Sequence[float]) -> float | None:
    """Sample standard deviation (ddof 1); 0 for one seed."""
    if not values:
        return None
    return statistics.stdev(values) if len(values) > 1 else 0.0


def _finite(value: float) -> float | None:
    """NaN (e.g. both sides constant) becomes None, so the JSON stays valid."""
    return None if value != value else float(value)
