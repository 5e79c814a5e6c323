"""How much of each attribute the stored features carry: linear probes on a synthetic benchmark's store.

A model can only ground a word the encoder kept. This fits an L2 logistic regression on train objects (or
train descriptions) and scores it on the val and test ones, for each attribute of the benchmark:

- images (views averaged, as MATCH sees an object): colour, the part, the one-sided part, the exact count;
  pairs of one family (the images' difference): which is taller, wider, has more parts;
- images, one view at a time: the one-sided part per view position (it faces one side, so some views hide it);
- texts (pooled embedding, and the token features MAGiC reads, averaged): what each kind of description says
  (the colour word, bigger or smaller, with or without the part, the number, more or fewer).

    python benchmarks/probe.py --benchmark demo_out/benchmark --store demo_out/features.zarr

Prints a table: held-out accuracy, the majority-class rate beside it, and the number of held-out examples.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from itertools import combinations
from pathlib import Path

import numpy as np
import torch

from snare_features.errors import SnareFeatError
from snare_features.producers.synth.language import differing
from snare_features.producers.synth.shapes import Attrs
from snare_features.store import FeatureStore

HELD_OUT = ("val", "test")
PAIR_WORDS = {"height": "taller", "width": "wider", "count": "more parts"}


def fit_probe(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, l2: float = 1e-3) -> np.ndarray:
    """Predicted classes of `x_test` from a multinomial logistic regression (standardised inputs, LBFGS)."""
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    xt = torch.tensor((x_train - mean) / std, dtype=torch.float64)
    classes, y = np.unique(y_train, return_inverse=True)
    yt = torch.tensor(y)
    linear = torch.nn.Linear(xt.shape[1], len(classes), dtype=torch.float64)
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


def score(name: str, x: np.ndarray, y: np.ndarray, held: np.ndarray) -> dict:
    """One probe's row: held-out accuracy, the majority rate (the train split's most common class on the
    held-out examples) and the count."""
    if held.all() or not held.any() or len(np.unique(y[~held])) < 2:
        return {"probe": name, "accuracy": None, "majority": None, "n": int(held.sum())}
    predicted = fit_probe(x[~held], y[~held], x[held])
    values, counts = np.unique(y[~held], return_counts=True)
    return {"probe": name, "accuracy": float((predicted == y[held]).mean()),
            "majority": float((y[held] == values[counts.argmax()]).mean()), "n": int(held.sum())}


def image_probes(objects: dict[str, dict], images: np.ndarray, ids: list[str]) -> list[dict]:
    pooled = images.mean(1)
    held = np.array([objects[i]["split"] in HELD_OUT for i in ids])
    rows = [score(f"image: {a}", pooled, np.array([str(objects[i][a]) for i in ids]), held)
            for a in ("colour", "part", "side", "count")]
    attrs = {i: Attrs(**{k: objects[i][k] for k in Attrs.__dataclass_fields__}) for i in ids}
    row = {i: k for k, i in enumerate(ids)}
    for attribute in ("height", "width", "count"):
        pairs = [(a, b) for a, b in combinations(ids, 2) if objects[a]["family"] == objects[b]["family"]
                 and attribute in differing(attrs[a], attrs[b])]
        pairs += [(b, a) for a, b in pairs]  # both orders: no side is the bigger one by position
        x = np.stack([pooled[row[a]] - pooled[row[b]] for a, b in pairs])
        y = np.array([getattr(attrs[a], attribute) > getattr(attrs[b], attribute) for a, b in pairs])
        rows.append(score(f"image pair: {PAIR_WORDS[attribute]}", x, y, np.array([held[row[a]] for a, _ in pairs])))
    side = np.array([str(objects[i]["side"]) for i in ids])
    for v in range(images.shape[1]):
        rows.append(score(f"image view {v}: side", images[:, v], side, held))
    return rows


def text_labels(kind: str, target: dict, other: dict) -> str | None:
    """What a description of `kind` says about its target (None: a kind without a fixed answer here)."""
    if kind == "colour":
        return target["colour"]
    if kind == "size":
        attribute = "height" if target["height"] != other["height"] else "width"
        return f"{attribute} {'bigger' if target[attribute] > other[attribute] else 'smaller'}"
    if kind in ("part", "side"):
        return str(target[kind])
    if kind == "count":
        return str(target["count"])
    if kind == "count-compare":
        return "more" if target["count"] > other["count"] else "fewer"
    return None


def text_probes(objects: dict[str, dict], folds: Path, read: Callable[[list[str]], tuple]) -> list[dict]:
    kinds = json.loads((folds / "kinds.json").read_text())
    entries = []
    for split in ("train", *HELD_OUT):
        file = folds / ("test_labelled.json" if split == "test" else f"{split}.json")
        for entry, kind in zip(json.loads(file.read_text()), kinds[split], strict=True):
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", type=Path, default=Path("demo_out/benchmark"))
    parser.add_argument("--store", default="demo_out/features.zarr")
    parser.add_argument("--encoder", default=None)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    objects = json.loads((args.benchmark / "objects.json").read_text())
    group = FeatureStore(args.store).group(args.encoder)
    stored = set(group.object_ids())
    ids = [i for i in objects if i in stored]
    images = group.read_images(ids).astype(np.float32)

    def read(texts: list[str]) -> tuple[dict, dict]:
        got = group.read_texts(texts)
        valid = np.arange(got.tokens.shape[1])[None, :] < got.lengths[:, None]
        mean_tokens = (got.tokens.astype(np.float32) * valid[..., None]).sum(1) / valid.sum(1, keepdims=True)
        return (dict(zip(texts, got.pooled.astype(np.float32), strict=True)),
                dict(zip(texts, mean_tokens, strict=True)))

    rows = image_probes(objects, images, ids) + text_probes(objects, args.benchmark / "folds", read)
    print(f"{'probe':<28} {'held-out acc':>12} {'majority':>9} {'n':>6}")
    for r in rows:
        acc = "-" if r["accuracy"] is None else f"{100 * r['accuracy']:.1f}"
        maj = "-" if r["majority"] is None else f"{100 * r['majority']:.1f}"
        print(f"{r['probe']:<28} {acc:>12} {maj:>9} {r['n']:>6}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    try:
        main()
    except (SnareFeatError, OSError, KeyError, ValueError) as error:  # one line, not a traceback
        raise SystemExit(f"probe: {error}") from None
