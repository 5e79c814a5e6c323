"""How much of each attribute a synthetic benchmark's features carry: linear probes, the acceptance instrument of a
stand-in encoder (a model can only ground a word the encoder kept).

Each probe is an L2 logistic regression fitted on train objects (or train descriptions) and scored on the held-out
(val and test) ones:

- images, views averaged (as MATCH sees an object): colour, the part, the one-sided part, the exact count (also
  split into held-out objects of categories the train objects hold and of the unseen one); pairs of one family
  (the difference of their features): which is taller, wider, has more parts;
- images, one view at a time: the one-sided part at every view position, and summarised over the views that show it
  (``SIDE_SHOWN_IN``) and those that hide it (``SIDE_HIDDEN_IN``): a feature that carries the part only where it is
  visible is what the paper's view context needs;
- the sticker beside or opposite the one-sided part (pairs of objects with the part that differ only in it), from
  the views averaged and from the views that show the part (where the sticker shows too exactly when it is beside
  it): what a view-by-view model can read and a pooled one may not;
- texts (pooled embedding, and the token features MAGiC reads, averaged): what each kind of description says.

Every row carries a 95 % interval: the Wilson interval over its independent units (objects; pairs, not their two
orders; for a summary over views, the objects of one view, since the views of an object are not independent draws),
widened to a bootstrap over the held-out families where that is wider, since a family's objects share most
attributes and a probe misreads them together. The rows that issue 21 sets a threshold for say whether it is met
and whether the interval settles it: on the default demo's 96 held-out objects (14 families) an accuracy of 85 % is
about +- 10 points, so one run cannot tell 80 from 85.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
import torch

from snare_features.producers.synth.language import differing
from snare_features.producers.synth.shapes import SIDE_HIDDEN_IN, SIDE_SHOWN_IN, Attrs

HELD_OUT = ("val", "test")
PAIR_WORDS = {"height": "taller", "width": "wider", "count": "more parts"}
L2_GRID = (1e-3, 1e-2, 1e-1, 1.0)
SHOWN, HIDDEN = "image, views that show it: side", "image, views that hide it: side"
STICKER_POOLED = "image pair: sticker beside the one-sided part"
STICKER_SHOWN = "image pair, views that show the part: sticker beside it"
# the stand-in's acceptance thresholds (issue 21), by row name (a summary row's name before " (view ...)")
TARGETS: dict[str, tuple[str, float]] = {
    "image: colour": (">=", 0.95), "image pair: taller": (">=", 0.95), "image: part": (">=", 0.85),
    "image: count": (">=", 0.75), "image: side": (">=", 0.80), SHOWN: (">=", 0.85), HIDDEN: ("<=", 0.65)}


def interval(accuracy: float, units: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson interval of an accuracy over `units` independent examples (scipy's binomtest)."""
    from scipy.stats import binomtest

    ci = binomtest(round(accuracy * units), units).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


def family_interval(hits: np.ndarray, n: np.ndarray, confidence: float = 0.95) -> tuple[float, float] | None:
    """Percentile bootstrap of hits / n over held-out families, resampled whole (scipy's bootstrap, a fixed seed):
    a family's objects share most attributes, so a probe that misreads one misreads most of them; None under two."""
    if len(n) < 2:
        return None
    from scipy.stats import bootstrap

    def accuracy(h: np.ndarray, k: np.ndarray, axis: int = -1) -> np.ndarray:
        return h.sum(axis) / k.sum(axis)

    ci = bootstrap((hits, n), accuracy, paired=True, vectorized=True, n_resamples=4000, method="percentile",
                   confidence_level=confidence, rng=np.random.default_rng(0)).confidence_interval
    return float(ci.low), float(ci.high)


def with_interval(row: dict[str, Any], units: int, families: dict[str, list[int]] | None = None) -> dict[str, Any]:
    """The row with its interval (`ci`): the Wilson interval over `units`, the independent examples behind its
    accuracy, widened to the bootstrap over held-out `families` (their hits and examples) where that is wider."""
    ok = row["accuracy"] is not None and units > 0
    ci = list(interval(row["accuracy"], units)) if ok else None
    by_family = family_interval(np.array(families["hits"]), np.array(families["n"])) if ok and families else None
    if ci and by_family:
        ci = [min(ci[0], by_family[0]), max(ci[1], by_family[1])]
    return row | {"units": units, "ci": ci} | ({"families": families} if families else {})


def hits_by_family(correct: np.ndarray, groups: np.ndarray) -> dict[str, list[int]]:
    """Per held-out family (sorted by id), its examples' hits and their number."""
    _, which = np.unique(groups, return_inverse=True)
    return {"hits": np.bincount(which, weights=correct).astype(int).tolist(), "n": np.bincount(which).tolist()}


def target_of(row: dict[str, Any]) -> tuple[str, float] | None:
    """The row's threshold, if the stand-in has one (a summary row is named by what comes before " (view ...)")."""
    return TARGETS.get(row["probe"].split(" (")[0])


def verdict(row: dict[str, Any]) -> str:
    """Against the row's threshold: "met" / "not met", and "(not settled)" where the interval holds the threshold;
    "" for a row without one."""
    target = target_of(row)
    if target is None or row["accuracy"] is None:
        return ""
    sign, threshold = target
    met = row["accuracy"] >= threshold if sign == ">=" else row["accuracy"] <= threshold
    low, high = row["ci"] if row.get("ci") else (row["accuracy"], row["accuracy"])
    return ("met" if met else "not met") + (" (not settled)" if low <= threshold <= high else "")


def fit_probe(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, l2: float = 1e-3) -> np.ndarray:
    """Predicted classes of `x_test` from a multinomial logistic regression (standardised inputs, LBFGS)."""
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    xt = torch.tensor((x_train - mean) / std, dtype=torch.float64)
    classes, y = np.unique(y_train, return_inverse=True)
    yt = torch.tensor(y)
    generator = torch.Generator().manual_seed(0)  # the same fit every time
    linear = torch.nn.Linear(xt.shape[1], len(classes), dtype=torch.float64)
    with torch.no_grad():
        linear.weight.copy_(torch.randn(linear.weight.shape, generator=generator, dtype=torch.float64) * 0.01)
        linear.bias.zero_()
    optim = torch.optim.LBFGS(linear.parameters(), max_iter=300, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        optim.zero_grad()
        loss = torch.nn.functional.cross_entropy(linear(xt), yt) + l2 * linear.weight.pow(2).sum()
        loss.backward()
        return loss

    optim.step(closure)
    with torch.no_grad():
        scores = linear(torch.tensor((x_test - mean) / std, dtype=torch.float64))
    return classes[scores.argmax(1).numpy()]


def choose_l2(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 3) -> float:
    """The L2 weight of L2_GRID with the best accuracy in cross-validation over the train examples, folds by group
    (a family's objects stay together): a few hundred train objects and 64+ features overfit a weak penalty."""
    fold = np.unique(groups, return_inverse=True)[1] % folds
    best, best_acc = L2_GRID[0], -1.0
    for l2 in L2_GRID:
        hits = 0
        for k in range(folds):
            test = fold == k
            if test.all() or not test.any() or len(np.unique(y[~test])) < 2:
                continue
            hits += int((fit_probe(x[~test], y[~test], x[test], l2) == y[test]).sum())
        if hits > best_acc:
            best, best_acc = l2, hits
    return best


def score(name: str, x: np.ndarray, y: np.ndarray, held: np.ndarray,
          groups: np.ndarray | None = None, orders: int = 1) -> dict[str, Any]:
    """One probe's row: held-out accuracy, the majority rate (the train split's most common class on the held-out
    examples), the count and the interval (over n / `orders`: pairs are scored in both orders); accuracy None where
    train or held-out is empty or train has one class. The L2 weight is chosen on train alone (`choose_l2`, folds by
    `groups`) where groups are given."""
    units = int(held.sum()) // orders
    if held.all() or not held.any() or len(np.unique(y[~held])) < 2:
        return with_interval({"probe": name, "accuracy": None, "majority": None, "n": int(held.sum())}, units)
    l2 = choose_l2(x[~held], y[~held], groups[~held]) if groups is not None else L2_GRID[0]
    predicted = fit_probe(x[~held], y[~held], x[held], l2)
    values, counts = np.unique(y[~held], return_counts=True)
    correct = predicted == y[held]
    return with_interval({"probe": name, "accuracy": float(correct.mean()),
                          "majority": float((y[held] == values[counts.argmax()]).mean()), "n": int(held.sum())}, units,
                         hits_by_family(correct, groups[held]) if groups is not None else None)


def summary_row(name: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean accuracy and majority over some per-view rows (their probes are fitted view by view); the interval is
    over one view's units, the same objects seen again from the other views not counted as new ones, and over the
    families, their hits summed over the views."""
    done = [r for r in rows if r["accuracy"] is not None]
    units = max((r["units"] for r in rows), default=0)
    if not done:
        return with_interval({"probe": name, "accuracy": None, "majority": None, "n": sum(r["n"] for r in rows)}, units)
    families = None
    if all("families" in r for r in done) and len({len(r["families"]["n"]) for r in done}) == 1:
        families = {k: np.sum([r["families"][k] for r in done], axis=0).tolist() for k in ("hits", "n")}
    return with_interval({"probe": name, "accuracy": float(np.mean([r["accuracy"] for r in done])),
                          "majority": float(np.mean([r["majority"] for r in done])), "n": sum(r["n"] for r in done)},
                         units, families)


def image_probes(objects: dict[str, dict], images: np.ndarray, ids: list[str],
                 views: Sequence[int] | None = None) -> list[dict[str, Any]]:
    """Probes of the image features `images` (objects x views x dim, rows in `ids` order); `views` are the
    screenshot indices of the view positions (default: SNARE's 6..13). Per-view rows are named by position
    (view 0 is the first stored view: screenshot 6 for SNARE's ring)."""
    views = list(views) if views is not None else list(range(6, 6 + images.shape[1]))
    pooled = images.mean(1)
    held = np.array([objects[i]["split"] in HELD_OUT for i in ids])
    family = np.array([objects[i]["family"] for i in ids])
    rows = [score(f"image: {a}", pooled, np.array([str(objects[i][a]) for i in ids]), held, family)
            for a in ("colour", "part", "side", "count")]
    rows += count_by_category(objects, pooled, ids, held, family)
    attrs = {i: Attrs(**{k: objects[i][k] for k in Attrs.__dataclass_fields__ if k in objects[i]}) for i in ids}
    row = {i: k for k, i in enumerate(ids)}
    for attribute in ("height", "width", "count"):
        pairs = [(a, b) for a, b in combinations(ids, 2) if objects[a]["family"] == objects[b]["family"]
                 and attribute in differing(attrs[a], attrs[b])]
        pairs += [(b, a) for a, b in pairs]  # both orders: no side is the bigger one by position
        if not pairs:
            rows.append(with_interval({"probe": f"image pair: {PAIR_WORDS[attribute]}", "accuracy": None,
                                       "majority": None, "n": 0}, 0))
            continue
        x = np.stack([pooled[row[a]] - pooled[row[b]] for a, b in pairs])
        y = np.array([getattr(attrs[a], attribute) > getattr(attrs[b], attribute) for a, b in pairs])
        rows.append(score(f"image pair: {PAIR_WORDS[attribute]}", x, y, np.array([held[row[a]] for a, _ in pairs]),
                          np.array([objects[a]["family"] for a, _ in pairs]), orders=2))
    side = np.array([str(objects[i]["side"]) for i in ids])
    per_view = [score(f"image view {k}: side", images[:, k], side, held, family) for k in range(len(views))]
    for name, chosen in ((SHOWN, SIDE_SHOWN_IN), (HIDDEN, SIDE_HIDDEN_IN)):  # named by view position, like the rows
        positions = [k for k, v in enumerate(views) if v in chosen]
        rows.append(summary_row(f"{name} (view {', '.join(map(str, positions))})", [per_view[k] for k in positions]))
    return rows + sticker_probes(objects, attrs, images, ids, views, held, family) + per_view


def sticker_probes(objects: dict[str, dict], attrs: dict[str, Attrs], images: np.ndarray, ids: list[str],
                   views: list[int], held: np.ndarray, family: np.ndarray) -> list[dict[str, Any]]:
    """Whether the sticker is on the one-sided part's side (benchmarks of generator version 3 on), for the pairs the
    descriptions ask about: two objects of a family with the part that differ only in the sticker's face, from the
    difference of their features (both orders), views averaged and view by view over the views that show the part.
    Pairs, not objects: a family's objects mostly share one sticker, so an object probe would learn families."""
    row = {i: k for k, i in enumerate(ids)}
    pairs = [(a, b) for a, b in combinations(ids, 2) if objects[a]["family"] == objects[b]["family"]
             and attrs[a].side and differing(attrs[a], attrs[b]) == ["sticker"]]
    if not pairs:
        return []
    pairs += [(b, a) for a, b in pairs]
    first, second = np.array([row[a] for a, _ in pairs]), np.array([row[b] for _, b in pairs])
    beside = np.array([attrs[a].sticker == 1 for a, _ in pairs])
    h, g = held[first], family[first]
    positions = [k for k, v in enumerate(views) if v in SIDE_SHOWN_IN]
    diff = images[first] - images[second]
    per_view = [score(f"image pair view {k}: sticker beside it", diff[:, k], beside, h, g, orders=2) for k in positions]
    return [score(STICKER_POOLED, diff.mean(1), beside, h, g, orders=2),
            summary_row(f"{STICKER_SHOWN} (view {', '.join(map(str, positions))})", per_view)]


def count_by_category(objects: dict[str, dict], pooled: np.ndarray, ids: list[str], held: np.ndarray,
                      family: np.ndarray) -> list[dict[str, Any]]:
    """The exact count split into held-out objects of categories the probe's train objects hold and of those they
    lack (the benchmark's unseen category): a probe fitted without a category must carry its count over from
    others, which says how category-invariant the count is, not only whether the features hold it."""
    category = np.array([objects[i]["category"] for i in ids])
    seen = np.isin(category, category[~held])
    count = np.array([str(objects[i]["count"]) for i in ids])
    return [score(f"image: count, {name}", pooled[keep], count[keep], held[keep], family[keep])
            for name, keep in (("categories in train", ~held | seen), ("categories not in train", ~held | ~seen))]


def text_labels(kind: str, target: dict, other: dict) -> str | None:
    """What a description of `kind` says about its target (None: a kind without a fixed answer here)."""
    if kind == "colour":
        return target["colour"]
    if kind == "size":
        attribute = "height" if target["height"] != other["height"] else "width"
        return f"{attribute} {'bigger' if target[attribute] > other[attribute] else 'smaller'}"
    if kind in ("part", "side"):
        return str(target[kind])
    if kind == "sticker":
        return "beside" if target.get("sticker") == 1 else "opposite"
    if kind == "count":
        return str(target["count"])
    if kind == "count-compare":
        return "more" if target["count"] > other["count"] else "fewer"
    return None


def labelled_splits(folds: Path) -> dict[str, list[dict]]:
    """train, val and test entries with labels (test's joined from test_answers.json)."""
    out = {s: json.loads((folds / f"{s}.json").read_text()) for s in ("train", "val")}
    answers = json.loads((folds / "test_answers.json").read_text())
    out["test"] = [e | a for e, a in zip(json.loads((folds / "test.json").read_text()), answers, strict=True)]
    return out


def text_probes(objects: dict[str, dict], folds: Path,
                read: Callable[[list[str]], tuple[dict, dict]]) -> list[dict[str, Any]]:
    """Probes of the text features `read(texts)` returns (pooled, mean of tokens), kind by kind."""
    kinds = json.loads((folds / "kinds.json").read_text())
    entries = []
    for split, split_entries in labelled_splits(folds).items():
        for entry, kind in zip(split_entries, kinds[split], strict=True):
            target, other = (objects[o] for o in (entry["objects"][entry["ans"]], entry["objects"][1 - entry["ans"]]))
            entries.append((entry["annotation"], kind, text_labels(kind, target, other), split in HELD_OUT))
    pooled, tokens = read(sorted({e[0] for e in entries}))
    rows = []
    for kind in sorted({e[1] for e in entries}):
        chosen = [e for e in entries if e[1] == kind and e[2] is not None]
        y, held = np.array([e[2] for e in chosen]), np.array([e[3] for e in chosen])
        for name, table in (("pooled", pooled), ("tokens", tokens)):
            rows.append(score(f"text {name}: {kind}", np.stack([table[e[0]] for e in chosen]), y, held))
    return rows


def probe_store(benchmark: Path, store: str, encoder: str | None = None, texts: bool = True) -> list[dict[str, Any]]:
    """Every probe of a synthetic benchmark's features in a store (its objects that the store holds)."""
    from snare_features.store import FeatureStore

    objects = json.loads((Path(benchmark) / "objects.json").read_text())
    group = FeatureStore(store).group(encoder)
    stored = set(group.object_ids())
    ids = [i for i in objects if i in stored]
    images = group.read_images(ids).astype(np.float32)
    views = group.attrs.get("views")
    views = [int(v) for v in views] if isinstance(views, list) and len(views) == images.shape[1] else None

    def read(chosen: list[str]) -> tuple[dict, dict]:
        got = group.read_texts(chosen)
        valid = np.arange(got.tokens.shape[1])[None, :] < got.lengths[:, None]
        mean_tokens = (got.tokens.astype(np.float32) * valid[..., None]).sum(1) / valid.sum(1, keepdims=True)
        return (dict(zip(chosen, got.pooled.astype(np.float32), strict=True)),
                dict(zip(chosen, mean_tokens, strict=True)))

    rows = image_probes(objects, images, ids, views)
    return rows + (text_probes(objects, Path(benchmark) / "folds", read) if texts else [])


def format_probes(rows: list[dict[str, Any]]) -> str:
    """The table: held-out accuracy, its 95 % interval, the majority-class rate beside it, the number of held-out
    examples, and the threshold and verdict where the stand-in has one."""
    width = max(28, *(len(r["probe"]) for r in rows))
    lines = [f"{'probe':<{width}} {'held-out acc':>12} {'95 % CI':>11} {'majority':>9} {'n':>6}  target  verdict"]
    for r in rows:
        acc = "-" if r["accuracy"] is None else f"{100 * r['accuracy']:.1f}"
        ci = "-" if not r.get("ci") else f"{100 * r['ci'][0]:.0f}-{100 * r['ci'][1]:.0f}"
        maj = "-" if r["majority"] is None else f"{100 * r['majority']:.1f}"
        target = target_of(r)
        goal = f"{target[0]} {100 * target[1]:.0f}" if target else ""
        lines.append(f"{r['probe']:<{width}} {acc:>12} {ci:>11} {maj:>9} {r['n']:>6}  {goal:<6}  {verdict(r)}".rstrip())
    return "\n".join(lines)
