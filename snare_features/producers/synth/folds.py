"""Objects in families of near-duplicates, adversarial pairs within a family, and object-disjoint splits.

A family is a base object plus variants that each change one different attribute, so a base-variant
pair differs in one attribute and a variant-variant pair in two (SNARE pairs objects of one category).
Splits are drawn per family, so val and test objects never appear in train, and one category (chosen
by the seed) appears only in val and test. Val and test are stratified by category, so a small demo-size
val still spans several categories instead of a few families of one.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from itertools import combinations

import numpy as np

from snare_features.producers.synth.language import ALONE_ATTRIBUTES, describe_with_kind, differing
from snare_features.producers.synth.shapes import CATEGORIES, PALETTE, Attrs

FAMILY_SIZE = 7  # a base, its one-sided-part variant, the sticker variant and four others (make_family)
MIN_OBJECTS = 20
SPLIT_FRACTIONS = {"val": 0.1, "test": 0.2}  # of families; the rest is train
SIZE_RATIO = (1.5, 1.8)  # a changed height or width differs at least this much: clearly visible
P_VISUAL = 0.47  # pairs that differ only in colour must be visual, so ask a little under half
ENTRIES_PER_PAIR = 3
P_EXTRA_ENTRY = 0.17  # about 6.3 entries per object, as SNARE's 50,000 entries over 7,900 objects
# A pair that differs only in the one-sided part is the test of view context (only the views that show the part tell
# the two apart), and it is the only pair whose descriptions may be about that part: every family has one, and it
# gets more descriptions, so the kind holds enough entries to be measured on a demo-size test split. The same holds
# for the pair that differs only in the sticker's side (both with the one-sided part), the test no pooling passes.
SIDE_ONLY_ENTRIES = 6


@dataclass(frozen=True)
class SynthObject:
    """An object of the benchmark with its place in it."""

    object_id: str
    attrs: Attrs
    family: int
    split: str


# bump when a shape builder, the palette or the mix of pairs and descriptions changes (2: every family has a pair
# differing only in the one-sided part, and only such pairs are described by it; more count comparisons. 3: every
# object has a sticker on its +X or -X face, every family a pair differing only in its side, families of 7. 4: the
# sticker is cyan, a colour outside the palette; each split deals out its families' colours, size attributes, and
# counts per category, evenly. 5: the count shows from several views in every category: the bed's pillows and the
# sofa's cushions have gaps between them, and the bookshelf's shelves stand out of its back panel)
GENERATOR_VERSION = 5


def object_id(attrs: Attrs) -> str:
    """A ShapeNetSem-like 32-hex id that identifies the object itself: a hash of the generator's version and every
    attribute its mesh is built from. The same id in two benchmarks (another size or seed) is the same object, so a
    store's features of it are rightly reused; an id never names two different objects."""
    record = json.dumps({"generator": GENERATOR_VERSION, **asdict(attrs)}, sort_keys=True)
    return hashlib.sha256(f"snare-synth/{record}".encode()).hexdigest()[:32]


def sample_base(rng: np.random.Generator, category: str, colour: str, count: int) -> Attrs:
    """A random object of a category with the colour and count given (``balanced_draws``; floats rounded so the JSON
    and the mesh agree exactly)."""
    cat = CATEGORIES[category]
    return Attrs(
        category=category,
        height=round(float(rng.uniform(*cat.height)), 4),
        width=round(float(rng.uniform(*cat.width)), 4),
        count=count,
        part=bool(rng.random() < 0.5),
        side=bool(rng.random() < 0.5),
        colour=colour,
        sticker=int(rng.choice([1, -1])),
    )


def balanced_draws(rng: np.random.Generator, groups: list[str], values: dict[str, list]) -> list:
    """A value per item, each group (``values[group]`` are its choices) dealing its choices out in seeded
    shuffles, a fresh shuffle every len(choices) items: within a group every value comes up as often as the others,
    within one. A family's colour, count and size attribute (height or width) are drawn this way per split (and
    category, for counts), so the split a probe is fitted on holds every colour and count the others hold:
    independent draws left seed 0's 32 train families with 1 pink and 2 orange objects of 225, and the colour probe
    at 90.6 % held out, its misses all pink and orange."""
    dealt: dict[str, list] = {}
    out = []
    for group in groups:
        if not dealt.get(group):
            dealt[group] = [values[group][int(i)] for i in rng.permutation(len(values[group]))]
        out.append(dealt[group].pop())
    return out


def vary(rng: np.random.Generator, base: Attrs, attribute: str) -> Attrs:
    """A copy of ``base`` with one attribute changed by a clearly visible amount."""
    cat = CATEGORIES[base.category]
    value = getattr(base, attribute)
    if attribute in ("height", "width"):
        ratio = float(rng.uniform(*SIZE_RATIO))
        new: object = round(value * ratio if rng.random() < 0.5 else value / ratio, 4)
    elif attribute == "count":
        new = int(rng.choice([c for c in cat.counts if abs(c - value) >= 2]))
    elif attribute == "colour":
        new = str(rng.choice([c for c in PALETTE if c != value]))
    elif attribute == "sticker":
        new = -value
    else:
        new = not value
    fields = {k: getattr(base, k) for k in Attrs.__dataclass_fields__}
    return Attrs(**{**fields, attribute: new})


def family_sizes(n_objects: int) -> list[int]:
    """Families of FAMILY_SIZE; a remainder of 2-4 is its own family, a lone remainder joins the last."""
    if n_objects < MIN_OBJECTS:
        raise ValueError(f"need at least {MIN_OBJECTS} objects for train, val and test, got {n_objects}")
    sizes = [FAMILY_SIZE] * (n_objects // FAMILY_SIZE)
    rest = n_objects % FAMILY_SIZE
    if rest == 1:
        sizes[-1] += 1
    elif rest:
        sizes.append(rest)
    return sizes


def make_family(rng: np.random.Generator, category: str, size: int, colour: str, count: int,
                size_attribute: str) -> list[Attrs]:
    """A base object and size - 1 variants, each changing a different attribute: always the one-sided part, so the
    family holds a pair that differs in it alone, then (size 3 on) the sticker's side of whichever of those two has
    the one-sided part, so it holds a pair of objects with the part that differ only in the sticker's side, then
    the count, the height or the width, the part and the colour, as far as the size goes: a split of a few
    families holds every kind of description."""
    base = sample_base(rng, category, colour, count)
    family = [base, vary(rng, base, "side")] if size >= 2 else [base]
    if size >= 3:
        family.append(vary(rng, family[0] if base.side else family[1], "sticker"))
    others = ["count", size_attribute, "part", "colour"][: max(0, size - 3)]  # every kind in every full family
    return family + [vary(rng, base, a) for a in others]


def assign_splits(rng: np.random.Generator, categories: list[str], unseen: str) -> list[str]:
    """A split per family: the unseen category's families go to val and test, the quotas fill from the rest.

    Each of val and test takes its seen families round robin over the categories (the category it holds fewest
    of first, ties in a seeded order), so a small val or test split spans as many categories as it has families
    and a large one holds every category within one family of the others.
    """
    n = len(categories)
    quota = {s: max(1, round(f * n)) for s, f in SPLIT_FRACTIONS.items()}
    splits = ["train"] * n
    held = [i for i, c in enumerate(categories) if c == unseen]
    for k, i in enumerate(held):  # alternate val / test in proportion to the quotas
        splits[i] = "val" if k % (1 + quota["test"] // quota["val"]) == 0 else "test"
    pool: dict[str, list[int]] = {}
    for i in rng.permutation(n):
        if categories[i] != unseen:
            pool.setdefault(categories[i], []).append(int(i))
    order = list(pool)  # categories in the seeded order of their first family
    spare = {c: pool[c][:1] for c in order}  # one family of every seen category stays in train, while it can
    pool = {c: pool[c][1:] for c in order}
    for split in ("val", "test"):
        taken = dict.fromkeys(order, 0)
        for _ in range(max(0, quota[split] - splits.count(split))):
            left = [c for c in order if pool[c]] or [c for c in order if spare[c]]  # a tiny benchmark: spares too
            if not left:
                break
            category = min(left, key=lambda c: taken[c])  # min keeps the first of equals: the seeded order
            splits[(pool[category] or spare[category]).pop()] = split
            taken[category] += 1
    if "train" not in splits:
        raise ValueError("too few families for a train split")
    return splits


def pair_entries(rng: np.random.Generator, a: SynthObject, b: SynthObject) -> list[dict]:
    """SNARE entries for one pair: a few descriptions, each of a random target, visual or blind."""
    diff = differing(a.attrs, b.attrs)
    shape = [k for k in diff if k != "colour"]
    alone = diff == shape and len(shape) == 1 and shape[0] in ALONE_ATTRIBUTES
    n = SIDE_ONLY_ENTRIES if alone else ENTRIES_PER_PAIR + int(rng.random() < P_EXTRA_ENTRY)
    # told apart only by the one-sided part or the sticker and something else: described by colour (visual) where
    # that is the something else, never by the part or the sticker, so every description of either is of a pair
    # that differs in nothing else; a pair differing in both and nothing else is not described
    has_shape_difference = bool(shape) and (alone or not set(shape) <= set(ALONE_ATTRIBUTES))
    if len(diff) > 2 or (not has_shape_difference and "colour" not in diff):  # pairs differ in one or two things
        return []
    entries: list[dict] = []
    seen: set[tuple[str, str]] = set()
    for _ in range(4 * n):
        if len(entries) == n:
            break
        target, other = (a, b) if rng.random() < 0.5 else (b, a)
        visual = not has_shape_difference or bool(rng.random() < P_VISUAL)
        text, kind = describe_with_kind(rng, target.attrs, other.attrs, visual)
        if (text, target.object_id) in seen:
            continue
        seen.add((text, target.object_id))
        order = [target, other] if rng.random() < 0.5 else [other, target]
        entries.append({"visual": visual, "annotation": text, "objects": [o.object_id for o in order],
                        "ans": order.index(target), "kind": kind})
    return entries


def make_benchmark(n_objects: int, seed: int) -> tuple[list[SynthObject], dict[str, list[dict]]]:
    """All objects and the labelled entries of each split, reproducible from the seed."""
    rng = np.random.default_rng(seed)
    order = [str(c) for c in rng.permutation(list(CATEGORIES))]
    unseen = order[-1]  # the last category gets the fewest families (round robin), so it weighs least in val / test
    sizes = family_sizes(n_objects)
    categories = [order[i % len(order)] for i in range(len(sizes))]
    splits = assign_splits(rng, categories, unseen)
    colours = balanced_draws(rng, splits, dict.fromkeys(splits, list(PALETTE)))
    per_category = [f"{s}/{c}" for s, c in zip(splits, categories, strict=True)]
    counts = balanced_draws(rng, per_category, {g: list(CATEGORIES[g.split("/")[1]].counts) for g in per_category})
    size_attributes = balanced_draws(rng, splits, dict.fromkeys(splits, ["height", "width"]))
    objects: list[SynthObject] = []
    folds: dict[str, list[dict]] = {"train": [], "val": [], "test": []}
    for family, (category, size, split) in enumerate(zip(categories, sizes, splits, strict=True)):
        attrs_list = make_family(rng, category, size, colours[family], int(counts[family]), size_attributes[family])
        members = [SynthObject(object_id(attrs), attrs, family, split) for attrs in attrs_list]
        objects += members
        for a, b in combinations(members, 2):
            folds[split] += pair_entries(rng, a, b)
    ids = [o.object_id for o in objects]
    if len(set(ids)) != len(ids):  # two identical objects (continuous sizes make it all but impossible)
        raise ValueError(f"synth seed {seed}, {n_objects} objects: two objects came out identical; use another seed")
    return objects, folds
