"""The paper's ablation study for any feature store: MAGiC, its three ablations, MATCH and zero-shot CLIP over
several seeds, and MAGiC and MATCH with fewer views; mean +- std per split, Welch's t-test of every variant
against MAGiC, a per-kind breakdown where the benchmark names each description's kind, and a figure.

Every run is an ordinary run directory (`OUT/<variant>/seed-<s>`), trained through `sweep.train_one`, so a
rerun resumes or re-reads what finished, and `--cluster` spreads runs over dask workers like `train --seeds`.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from magic_model.config import TrainConfig
from magic_model.registry import MODELS, model_entry
from magic_model.sweep import Mapper, seed_mean, seed_std, train_one
from snare_features.errors import BadInputError
from snare_features.fileio import atomic_write, claim_folder, read_json

SPLITS = ("visual", "blind", "all")
STUDY, FIGURE, CURVES_FIGURE = "study.json", "study.png", "study_curves.png"
CURVE_KEYS = ("val_all", "train_loss", "train_acc")
KINDS_FILE = "kinds.json"  # beside an annotation file: {split name: [kind of each entry]} (synthetic benchmarks)
REFERENCE = "magic"
VIEWS_MODELS = ("magic", "match")  # the fewer-views study's models: rows <model>-<k>v


@dataclass(frozen=True)
class Variant:
    """One row of the table: a model, its options and its views (None: all stored)."""

    name: str
    model: str
    options: dict[str, Any] = field(default_factory=dict)
    views: int | None = None
    seeded: bool = True  # zero-shot has no training: one run stands for every seed


def study_variants(views: Sequence[int] = (1, 2, 4), only: Sequence[str] | None = None) -> list[Variant]:
    """The paper's Table 2 (MAGiC, - object context, - view context, - both, MATCH, zero-shot) and its
    fewer-views study (MAGiC and MATCH at each of `views`); with `only`, just those rows (MAGiC always: every
    row is tested against it), so a scaled-up study can afford the rows it asks about."""
    rows = [
        Variant("magic", "magic"),
        Variant("no-object-context", "magic", {"object_context": False}),
        Variant("no-view-context", "magic", {"view_context": False}),
        Variant("no-context", "magic", {"object_context": False, "view_context": False}),
        Variant("match", "match"),
        Variant("zero-shot", "zero-shot", seeded=False),
    ]
    for k in views:
        rows += [Variant(f"{model}-{k}v", model, views=k) for model in VIEWS_MODELS]
    if only is None:
        return rows
    unknown = sorted(set(only) - {v.name for v in rows})
    if unknown:
        raise BadInputError(f"--variants: no variant {', '.join(unknown)}; the study has "
                            f"{', '.join(v.name for v in rows)}")
    return [v for v in rows if v.name == REFERENCE or v.name in only]


def unused_views(views: Sequence[int], only: Sequence[str] | None) -> list[int]:
    """The view counts of `views` that no chosen variant trains with (`--variants` without `magic-Kv` or
    `match-Kv` drops the fewer-views rows of K): the study would leave them out without a word."""
    chosen = study_variants(views, only)
    return [k for k in views if not any(v.views == k for v in chosen)]


@dataclass(frozen=True)
class StudyConfig:
    """What `snare-feat study` needs; `base` holds the options every run shares (data, store, epochs, data
    order, seeds aside); its `warmup_steps` is MAGiC's (MATCH and zero-shot keep their recipes')."""

    base: TrainConfig
    seeds: tuple[int, ...]
    test: str | None = None
    views: tuple[int, ...] = (1, 2, 4)
    only: tuple[str, ...] | None = None  # a subset of the variants (MAGiC always runs)

    def __post_init__(self) -> None:
        """`base.options` (`--set`) apply to every row whose model has them; a row's own options define it."""
        defining = sorted({k for v in study_variants(self.views) for k in v.options} & set(self.base.options))
        if defining:
            raise BadInputError(f"--set {defining[0]}: the study's rows set it themselves (its variants)")
        known = {name for entry in MODELS.values() for name in entry.option_names}
        unknown = sorted(set(self.base.options) - known)
        if unknown:
            raise BadInputError(f"--set {unknown[0]}: no model of the study has that option")

    def variants(self) -> list[Variant]:
        return study_variants(self.views, self.only)

    def runs(self) -> list[tuple[Variant, TrainConfig]]:
        """Every run of the study with its config, `OUT/<variant>/seed-<s>` (zero-shot: `OUT/zero-shot`)."""
        out = Path(self.base.out)
        runs = []
        for variant in self.variants():
            entry = model_entry(variant.model)
            shared = {k: v for k, v in self.base.options.items() if k in entry.option_names}
            base = replace(self.base, model=variant.model, options=shared | variant.options, views=variant.views,
                           warmup_steps=self.base.warmup_steps if entry.warms_up else None)
            if not variant.seeded:
                runs.append((variant, replace(base, seed=0, epochs=None, out=str(out / variant.name))))
                continue
            runs += [(variant, replace(base, seed=s, out=str(out / variant.name / f"seed-{s}"))) for s in self.seeds]
        return runs


def run_study(cfg: StudyConfig, mapper: Mapper = map) -> dict[str, Any]:
    """Train (or resume, or re-read) every run through `mapper`, score each best checkpoint on val (and test),
    and write `study.json` and `study.png` into the study folder."""
    if not cfg.seeds:
        raise BadInputError("--seeds: no seed given")
    out = claim_folder(cfg.base.out, "a study", "study", ours=lambda folder: (folder / STUDY).exists())
    runs = cfg.runs()
    # one bar over the study's runs (each finished run one step; hidden where stderr is not a terminal)
    list(tqdm(mapper(train_one, [c for _, c in runs]), total=len(runs), desc="study runs", unit="run", disable=None))
    splits = {"val": cfg.base.val} | ({"test": cfg.test} if cfg.test else {})
    kinds = {name: entry_kinds(path) for name, path in splits.items()}
    scores: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for variant, run_cfg in runs:
        for split, path in splits.items():
            scores.setdefault(variant.name, {}).setdefault(split, []).append(
                {"seed": run_cfg.seed, **score_run(Path(run_cfg.out), path, kinds[split], run_cfg.device)})
    n_views = _stored_views(cfg.base)
    result = summarize_study(scores, cfg, cfg.variants(), n_views)
    result["curves"] = learning_curves(runs)
    atomic_write(out / STUDY, (json.dumps(result, indent=2) + "\n").encode())
    plot_study(result, out / FIGURE)
    plot_learning_curves(result["curves"], out / CURVES_FIGURE)
    return result


def learning_curves(runs: list[tuple[Variant, TrainConfig]]) -> dict[str, Any]:
    """Per epoch, mean and std over seeds of validation accuracy, training loss and accuracy, for every
    trained variant with all views: whether a variant is still learning when training stops, or overfits.
    Epochs every seed has finished only."""
    from magic_model.rundir import read_metrics

    per_variant: dict[str, list[list[dict[str, Any]]]] = {}
    for variant, run_cfg in runs:
        if variant.seeded and variant.views is None:
            per_variant.setdefault(variant.name, []).append(read_metrics(Path(run_cfg.out)))
    curves: dict[str, Any] = {}
    for name, seeds in per_variant.items():
        epochs = min(len(m) for m in seeds)
        curves[name] = {"epoch": [seeds[0][e]["epoch"] for e in range(epochs)]}
        for key in CURVE_KEYS:
            columns = [[m[e][key] for m in seeds if m[e].get(key) is not None] for e in range(epochs)]
            curves[name][key] = {"mean": [seed_mean(c) for c in columns], "std": [seed_std(c) for c in columns]}
    return curves


def _stored_views(base: TrainConfig) -> int:
    from snare_features.store import FeatureStore

    return FeatureStore(base.store).group(base.encoder).n_views


def entry_kinds(annotations: str | Path) -> list[str] | None:
    """The kind of each entry's description, if the benchmark says (`kinds.json` beside the file, keyed by
    the file's split name; `test_labelled.json` is the test split)."""
    path = Path(annotations)
    kinds_file = path.with_name(KINDS_FILE)
    if not kinds_file.exists():
        return None
    table = read_json(kinds_file, "kinds file")
    split = path.stem.removesuffix("_labelled")
    kinds = table.get(split) if isinstance(table, dict) else None
    return kinds if isinstance(kinds, list) else None


def score_run(run: Path, annotations: str | Path, kinds: list[str] | None, device: str = "auto") -> dict[str, Any]:
    """Accuracy of a run's best checkpoint on an annotation file: visual / blind / all, and per kind (every
    view draw one example, as `evaluate` counts)."""
    import torch

    from magic_model.device import resolve_precision
    from magic_model.evaluate import load_run_model, predict_logits, run_dataset
    from magic_model.rundir import fraction

    cfg, model = load_run_model(run, device=device)
    dataset = run_dataset(cfg, annotations, device=device)
    if kinds is not None and len(kinds) != len(dataset):
        raise BadInputError(f"{Path(annotations).with_name(KINDS_FILE)}: {len(kinds)} kinds for {len(dataset)} "
                            f"entries of {annotations}")
    precision = resolve_precision(cfg.precision, dataset.device)
    logits, index = (t.cpu() for t in predict_logits(model, dataset, cfg.eval_batch_size, precision))
    dataset.to(torch.device("cpu"))
    correct = (logits.argmax(dim=1) == dataset.labels[index]) & (dataset.labels[index] >= 0)
    labelled = dataset.labels[index] >= 0
    out: dict[str, Any] = {}
    for split, mask in (("visual", dataset.visual[index]), ("blind", dataset.blind[index]),
                        ("all", torch.ones_like(labelled))):
        out[split] = fraction(int((correct & mask).sum()), int((labelled & mask).sum()))
    if kinds is not None:
        per_row = [kinds[i] for i in index.tolist()]
        out["kind_counts"] = kind_counts(per_row, correct, labelled)
        out["kinds"] = {}
        for kind in sorted(set(kinds)):
            for split, mask in (("visual", dataset.visual[index]), ("blind", dataset.blind[index])):
                rows = torch.tensor([k == kind for k in per_row]) & mask & labelled
                if rows.any():
                    out["kinds"][f"{kind}/{split}"] = fraction(int((correct & rows).sum()), int(rows.sum()))
    return out


def summarize_study(scores: dict[str, dict[str, list[dict[str, Any]]]], cfg: StudyConfig,
                    variants: list[Variant], n_views: int) -> dict[str, Any]:
    """Mean and std over seeds per variant and split, Welch's t-test against MAGiC (p, difference, 95 % CI),
    the per-kind means, and accuracy against views for MAGiC and MATCH."""
    rows: dict[str, Any] = {}
    for variant in variants:
        rows[variant.name] = {"model": variant.model, "options": variant.options, "views": variant.views,
                              "seeds": sorted({s["seed"] for s in scores[variant.name]["val"]})}
        for split, runs in scores[variant.name].items():
            cell: dict[str, Any] = {}
            for part in SPLITS:
                values = [r[part] for r in runs if r[part] is not None]
                ref = [r[part] for r in scores[REFERENCE][split] if r[part] is not None]
                versus = None if variant.name == REFERENCE else welch(values, ref)
                if versus is not None and part == "all":  # what a "not significant" here can still hide
                    versus["detectable"] = detectable_difference(seed_std(values), seed_std(ref), len(values),
                                                                 len(ref))
                cell[part] = {"values": values, "mean": seed_mean(values), "std": seed_std(values),
                              "vs_magic": versus}
            kinds = sorted({k for r in runs for k in r.get("kinds", {})})
            if kinds:
                cell["kinds"] = {k: seed_mean([r["kinds"][k] for r in runs if k in r.get("kinds", {})]) for k in kinds}
            rows[variant.name][split] = cell
    correct_rows(rows)
    views = sorted({v.views for v in variants if v.views is not None})
    curve = {m: {str(k): rows[f"{m}-{k}v"]["val"]["all"] for k in views if f"{m}-{k}v" in rows}
             | {"all": rows[m]["val"]["all"]} for m in VIEWS_MODELS if m in rows}
    return {"variants": rows, "seeds": list(cfg.seeds), "views": views, "views_curve": curve, "n_views": n_views,
            "train": cfg.base.train, "val": cfg.base.val, "test": cfg.test, "store": cfg.base.store,
            "encoder": cfg.base.encoder, "epochs": cfg.base.epochs, "correction": CORRECTION,
            "claims": claim_tests(scores)}


CORRECTION = ("Benjamini-Hochberg (scipy.stats.false_discovery_control), over the rows' p-values of one split; "
              "the claim tests are corrected among themselves the same way")


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims as a test: MAGiC against the row without the ingredient, on the kinds of
    description where the ingredient should matter (None: every entry)."""

    name: str
    variant: str
    kinds: tuple[str, ...] | None


CLAIMS = (
    Claim("view context on one-sided parts", "no-view-context", ("side",)),
    # only a view that shows the one-sided part and the sticker together says they are on one side: the mean of
    # the views (MATCH) holds both parts either way; the ablation's max over projected views can tell only through
    # a projection that weighs both
    Claim("view context on the sticker's side against the one-sided part", "no-view-context", ("sticker",)),
    Claim("views, not their mean, on the sticker's side (vs MATCH)", "match", ("sticker",)),
    Claim("object context on comparatives and count comparisons", "no-object-context", ("size", "count-compare")),
    Claim("MAGiC vs MATCH, every entry", "match", None),
)


# the paper's view claim as the fewer-views rows measure it: MAGiC's per-seed gain from one view to all of them
# against MATCH's (Welch on the gains); tested where both 1-view rows ran (`--views` holding 1)
VIEWS_CLAIM = "gain from 1 view to all, MAGiC's against MATCH's"


def kind_counts(per_row: list[str], correct: Any, labelled: Any) -> dict[str, list[int]]:
    """Per kind, [correct, labelled] entries (every view draw counted): what a claim over several kinds pools."""
    out: dict[str, list[int]] = {}
    for kind, ok, known in zip(per_row, correct.tolist(), labelled.tolist(), strict=True):
        if known:
            cell = out.setdefault(kind, [0, 0])
            cell[0] += int(ok)
            cell[1] += 1
    return out


def adjust_p(pvalues: Sequence[float | None]) -> list[float | None]:
    """Benjamini-Hochberg adjusted p-values (scipy) of the given ones; a None (no test) stays None and is not
    counted among the tests."""
    from scipy import stats

    tested = [i for i, p in enumerate(pvalues) if p is not None]
    out: list[float | None] = [None] * len(pvalues)
    if tested:
        adjusted = stats.false_discovery_control([float(pvalues[i]) for i in tested], method="bh")
        for i, value in zip(tested, adjusted, strict=True):
            out[i] = float(value)
    return out


def correct_rows(rows: dict[str, Any]) -> None:
    """Add `p_adjusted` beside `p` to every row's "all" test against MAGiC, split by split (one family a split:
    the table's rows)."""
    for split in ("val", "test"):
        add_adjusted_p([row[split]["all"]["vs_magic"] for row in rows.values() if split in row])


def add_adjusted_p(tests: Sequence[dict[str, Any] | None]) -> None:
    """Give each Welch test of one family (None: not tested) its BH-adjusted p beside the raw one."""
    tested = [t for t in tests if t is not None]
    for test, adjusted in zip(tested, adjust_p([t["p"] for t in tested]), strict=True):
        test["p_adjusted"] = adjusted


def claim_accuracy(run: dict[str, Any], kinds: tuple[str, ...] | None) -> float | None:
    """One run's accuracy on the entries of `kinds` (pooled counts), or on all (None)."""
    if kinds is None:
        return run.get("all")
    counts = run.get("kind_counts") or {}
    got = [counts[k] for k in kinds if k in counts]
    total = sum(c[1] for c in got)
    return sum(c[0] for c in got) / total if total else None


def claim_tests(scores: dict[str, dict[str, list[dict[str, Any]]]]) -> list[dict[str, Any]]:
    """Each claim whose row ran: per split, MAGiC's and the row's per-seed accuracy on the claim's kinds, Welch's
    test (difference MAGiC minus the row: positive is the paper's direction) and its BH-adjusted p among the
    claims of that split."""
    out = []
    for claim in CLAIMS:
        if claim.variant not in scores or REFERENCE not in scores:
            continue
        result: dict[str, Any] = {"claim": claim.name, "variant": claim.variant,
                                  "kinds": list(claim.kinds) if claim.kinds else None}
        for split in scores[REFERENCE]:
            magic = [a for a in (claim_accuracy(r, claim.kinds) for r in scores[REFERENCE][split]) if a is not None]
            other = [a for a in (claim_accuracy(r, claim.kinds) for r in scores[claim.variant].get(split, []))
                     if a is not None]
            result[split] = {"magic": magic, "variant": other, "magic_mean": seed_mean(magic),
                             "variant_mean": seed_mean(other), "test": welch(magic, other)}
        out.append(result)
    if all(name in scores for model in VIEWS_MODELS for name in (model, f"{model}-1v")):
        out.append(views_claim(scores))
    for split in ("val", "test"):
        add_adjusted_p([c[split]["test"] for c in out if split in c])
    return out


def view_gains(scores: dict[str, dict[str, list[dict[str, Any]]]], model: str, split: str) -> list[float]:
    """Per seed that both rows ran, `model`'s accuracy (all entries) with every stored view minus with one."""
    one = {r["seed"]: r["all"] for r in scores[f"{model}-1v"].get(split, []) if r["all"] is not None}
    return [r["all"] - one[r["seed"]] for r in scores[model].get(split, [])
            if r["all"] is not None and r["seed"] in one]


def views_claim(scores: dict[str, dict[str, list[dict[str, Any]]]]) -> dict[str, Any]:
    """The claim that MAGiC's accuracy grows with the number of views more than MATCH's: per split, the two
    models' per-seed gains from one view to all, and Welch's test of MAGiC's against MATCH's (positive: the
    paper's direction)."""
    result: dict[str, Any] = {"claim": VIEWS_CLAIM, "variant": "match", "kinds": None}
    for split in scores[REFERENCE]:
        magic, match = view_gains(scores, REFERENCE, split), view_gains(scores, "match", split)
        result[split] = {"magic": magic, "variant": match, "magic_mean": seed_mean(magic),
                         "variant_mean": seed_mean(match), "test": welch(magic, match)}
    return result


def welch(values: list[float], reference: list[float]) -> dict[str, Any] | None:
    """Welch's unpaired two-tailed t-test of `values` against `reference` (scipy), with the difference of
    the means and its 95 % confidence interval; None with fewer than 2 values on a side."""
    from scipy import stats

    if len(values) < 2 or len(reference) < 2:
        return None
    test = stats.ttest_ind(values, reference, equal_var=False)
    diff = statistics.fmean(values) - statistics.fmean(reference)
    if not math.isfinite(test.pvalue):  # both sides constant: no spread to test against
        return {"diff": diff, "p": None, "t": None, "ci95": None}
    low, high = test.confidence_interval(0.95)
    return {"diff": diff, "p": float(test.pvalue), "t": float(test.statistic), "ci95": [float(low), float(high)]}


def detectable_difference(sd_a: float, sd_b: float, n_a: int, n_b: int, power: float = 0.8,
                          alpha: float = 0.05, simulations: int = 4000) -> float | None:
    """The smallest true difference of means that this Welch test (these seeds, this spread) finds with
    p < alpha in `power` of repeated studies: a gap below it can be real and still come out "not significant".

    Simulated (normal seeds, fixed random draws, scipy's own test), because the usual noncentral-t formula
    overstates the power of Welch's test with 2-5 seeds by several points."""
    import numpy as np
    from scipy import optimize, stats

    se = math.sqrt(sd_a**2 / n_a + sd_b**2 / n_b)
    if se == 0:
        return None
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((simulations, n_a)) * sd_a, rng.standard_normal((simulations, n_b)) * sd_b

    def shortfall(diff: float) -> float:
        return float((stats.ttest_ind(a + diff, b, axis=1, equal_var=False).pvalue < alpha).mean()) - power

    high = 4 * se
    while shortfall(high) < 0:
        high *= 2
    return float(optimize.brentq(shortfall, 0.0, high, xtol=se * 1e-3))


def format_study(result: dict[str, Any]) -> str:
    """The table: one row per variant, mean +- std (%) per split, and vs MAGiC on all per split (diff, 95 % CI,
    p). Val also chose each run's best epoch, so test is the split without selection bias."""
    splits = [s for s in ("val", "test") if s in result["variants"][REFERENCE]]
    head = f"{'variant':<18}" + "".join(f" | {s + ' visual':>13} {s + ' blind':>13} {s + ' all':>13}"
                                        for s in splits) + "".join(f" | vs MAGiC, {s} all: diff [95% CI], p (BH)"
                                                                   for s in splits)
    lines = [head, "-" * len(head)]
    for name, row in result["variants"].items():
        cells = "".join(" | " + " ".join(_pm(row[s][p]) for p in SPLITS) for s in splits)
        versus = "".join(f" | {_versus(row[s]['all']['vs_magic']):<48}" for s in splits)
        lines.append(f"{name:<18}{cells}{versus}".rstrip())
    for split in splits:
        gaps = [row[split]["all"]["vs_magic"].get("detectable") for row in result["variants"].values()
                if row[split]["all"]["vs_magic"]]
        gaps = [g for g in gaps if g is not None]
        if gaps:
            lines.append(f"{split}: with these seeds a true gap to MAGiC is found (p < 0.05, 80 % power) only from "
                         f"{100 * min(gaps):.1f} to {100 * max(gaps):.1f} points on, depending on the row's spread")
    if any(row[s]["all"]["vs_magic"] for row in result["variants"].values() for s in splits):
        lines.append(f"p: Welch's test, raw; (BH): adjusted, {result.get('correction', CORRECTION)}")
    lines += format_claims(result.get("claims") or [], splits)
    kinds = sorted({k for row in result["variants"].values() for s in splits for k in row[s].get("kinds", {})})
    if kinds:
        split = splits[-1]
        lines += ["", f"per kind of description ({split}, mean over seeds, %):",
                  f"{'variant':<18} " + " ".join(f"{k:>18}" for k in kinds)]
        for name, row in result["variants"].items():
            got = row[split].get("kinds", {})
            lines.append(f"{name:<18} " + " ".join(f"{_pct(got.get(k)):>18}" for k in kinds))
    return "\n".join(lines)


def plot_study(result: dict[str, Any], path: Path) -> None:
    """Bars with error bars (mean +- std over seeds, val and test all) for the main variants, and, where the
    study ran fewer views, accuracy against the number of views for MAGiC and MATCH."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from magic_model.plots import save_figure

    rows = result["variants"]
    main = [n for n, r in rows.items() if r["views"] is None]
    splits = [s for s in ("val", "test") if s in rows[REFERENCE]]
    if result["views"]:
        fig, (ax_bars, ax_views) = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [3, 2]})
        plot_views(ax_views, result, splits)
    else:  # a study run with --views "": no fewer-views rows, so no panel of one point
        fig, ax_bars = plt.subplots(figsize=(8.5, 4.8))
    width = 0.8 / len(splits)
    for i, split in enumerate(splits):
        means = [100 * (rows[n][split]["all"]["mean"] or math.nan) for n in main]
        stds = [100 * (rows[n][split]["all"]["std"] or 0) for n in main]
        xs = [j + (i - (len(splits) - 1) / 2) * width for j in range(len(main))]
        ax_bars.bar(xs, means, width, yerr=stds, capsize=3, label=f"{split} (all)")
    ax_bars.axhline(50, color="grey", linestyle=":", linewidth=1, label="chance")
    ax_bars.set_xticks(range(len(main)), main, rotation=20, ha="right")
    highs = [100 * (rows[n][s]["all"]["mean"] or 50) for n in main for s in splits]
    # chance in view (bars cut higher would overstate gaps), and room for the legend over the highest bar: capped at
    # 100, bars at 96-98 ran under it (docs/study-800-v10.png before this)
    top = max(highs) + 10
    ax_bars.set_ylim(45, top)
    ax_bars.set_yticks(range(50, int(min(top, 100)) + 1, 10))  # within the limits: ticks outside would widen them
    ax_bars.set(ylabel="accuracy (%)", title=f"ablations: mean \u00b1 std over {len(result['seeds'])} seeds")
    ax_bars.legend(loc="upper center", ncol=3)  # above the bars, not over one
    ax_bars.grid(alpha=0.3)
    save_figure(fig, path)


def plot_views(ax: Any, result: dict[str, Any], splits: list[str]) -> None:
    """Accuracy against the number of views for MAGiC and MATCH (mean +- std over seeds), one line a split."""
    rows, views = result["variants"], result["views"]
    every = result.get("n_views", 8)
    for colour, model in zip(("tab:blue", "tab:orange"), VIEWS_MODELS, strict=True):
        for split, style in zip(splits, ("-", "--"), strict=False):
            points = [(k, rows[f"{model}-{k}v"]) for k in views if f"{model}-{k}v" in rows]
            points += [(every, rows[model])] if model in rows else []
            if not points:  # a study run with --variants leaving MATCH out
                continue
            cells = [row[split]["all"] for _, row in points]
            ax.errorbar([k for k, _ in points], [100 * (c["mean"] or math.nan) for c in cells],
                        yerr=[100 * (c["std"] or 0) for c in cells], marker="o", capsize=3, color=colour,
                        linestyle=style, label=f"{model} ({split})")
    ax.set_xscale("log", base=2)
    ax.set_xticks([*views, every], [*map(str, views), f"{every} (all)"])
    ax.set(xlabel="views per object", ylabel="accuracy, all (%)", title="fewer views")
    ax.legend()
    ax.grid(alpha=0.3)


def plot_learning_curves(curves: dict[str, Any], path: Path) -> None:
    """Validation accuracy and training loss against epochs, mean over seeds with a +- std band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    from magic_model.plots import save_figure

    fig, (ax_val, ax_loss) = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, curve in curves.items():
        for ax, key, scale in ((ax_val, "val_all", 100), (ax_loss, "train_loss", 1)):
            pairs = [(e, m, s or 0) for e, m, s in zip(curve["epoch"], curve[key]["mean"], curve[key]["std"],
                                                       strict=True) if m is not None]
            if not pairs:
                continue
            epochs, means, stds = (list(v) for v in zip(*pairs, strict=True))
            line = ax.plot(epochs, [scale * m for m in means], label=name)[0]
            ax.fill_between(epochs, [scale * (m - s) for m, s in zip(means, stds, strict=True)],
                            [scale * (m + s) for m, s in zip(means, stds, strict=True)], color=line.get_color(),
                            alpha=0.15)
    ax_val.axhline(50, color="grey", linestyle=":", linewidth=1)
    ax_val.set(xlabel="epoch", ylabel="val accuracy, all (%)", title="validation (mean \u00b1 std over seeds)")
    ax_loss.set(xlabel="epoch", ylabel="training loss", title="training loss")
    for ax in (ax_val, ax_loss):
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    save_figure(fig, path)


def _pm(cell: dict[str, Any]) -> str:
    if cell["mean"] is None:
        return "            -"
    if len(cell.get("values") or ()) == 1:  # one run has no spread: "+- 0.0" would claim one
        return f"{100 * cell['mean']:5.1f} (1 run)"
    return f"{100 * cell['mean']:6.1f} +-{100 * cell['std']:4.1f}"


def format_claims(claims: list[dict[str, Any]], splits: list[str]) -> list[str]:
    """The claim tests: per split, MAGiC's and the row's mean on the claim's entries, the difference (MAGiC minus
    the row), its 95 % CI, raw p and BH-adjusted p among the claims."""
    if not claims:
        return []
    lines = ["", "claims (MAGiC minus the row on the entries the claim is about; Welch, p raw and BH-adjusted):"]
    for claim in claims:
        kinds = "every entry" if not claim["kinds"] else "kinds " + " + ".join(claim["kinds"])
        cells = []
        for split in splits:
            cell = claim.get(split)
            if cell is None:
                continue
            cells.append(f"{split}: {_pct(cell['magic_mean'])} vs {_pct(cell['variant_mean'])}, "
                         f"{_versus(cell['test']) or 'not tested (fewer than 2 seeds)'}")
        lines.append(f"  {claim['claim']} (vs {claim['variant']}, {kinds}): " + "; ".join(cells))
    return lines


def _versus(w: dict[str, Any] | None) -> str:
    if w is None:
        return ""
    if w["p"] is None:
        return f"{100 * w['diff']:+.1f}, p = -"
    adjusted = w.get("p_adjusted")
    return (f"{100 * w['diff']:+.1f} [{100 * w['ci95'][0]:+.1f}, {100 * w['ci95'][1]:+.1f}], p = {w['p']:.3g}"
            + (f" ({adjusted:.3g})" if adjusted is not None else ""))


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"
