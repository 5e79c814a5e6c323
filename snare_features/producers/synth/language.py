"""Referring expressions for a target against a distractor of the same category, true by construction.

A description is built from one attribute on which the two objects differ, so it holds for the target
and not for the distractor. Size words are relative (comparatives like "the taller one" need both
objects in view). Visual descriptions always name the target's colour; blind ones never name a colour.
"""

from __future__ import annotations

import re

import numpy as np

from snare_features.producers.synth.shapes import CATEGORIES, Attrs, Category

SHAPE_ATTRIBUTES = ("height", "width", "count", "part", "side", "sticker")
# described only where they are a pair's one shape difference: the tests of view context
ALONE_ATTRIBUTES = ("side", "sticker")
COLOUR_WORDS: dict[str, tuple[str, ...]] = {"grey": ("grey", "gray"), "purple": ("purple", "violet")}
NUMBER_WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight"}

# {np} is a noun phrase ("mug", "red mug", "one", "red one"). Size templates by (attribute, bigger?).
SIZE_TEMPLATES: dict[tuple[str, bool], tuple[str, ...]] = {
    ("height", True): ("the taller {np}", "the {np} that is taller", "a tall {np}", "the higher {np}",
                       "tall {np}", "the {np} that stands taller"),
    ("height", False): ("the shorter {np}", "the {np} that is shorter", "a short {np}", "the lower {np}",
                        "short {np}", "the squatter {np}"),
    ("width", True): ("the wider {np}", "the broader {np}", "a wide {np}", "the {np} that is wider",
                      "wide {np}", "the chunkier {np}"),
    ("width", False): ("the narrower {np}", "the slimmer {np}", "a narrow {np}", "the {np} that is thinner",
                       "narrow {np}", "the skinnier {np}"),
}
NO_NOUN_TEMPLATES: dict[tuple[str, bool], tuple[str, ...]] = {
    ("height", True): ("the taller of the two", "whichever is taller"),
    ("height", False): ("the shorter of the two", "whichever is shorter"),
    ("width", True): ("the wider of the two", "whichever is wider"),
    ("width", False): ("the narrower of the two", "whichever is narrower"),
}
HAS_TEMPLATES = ("the {np} with {a}", "a {np} with {a}", "the {np} that has {a}", "{np} with {a}")
HAS_NOT_TEMPLATES = ("the {np} without {a}", "the {np} with no {bare}", "a {np} without {a}",
                     "{np} with no {bare}", "the {np} that has no {bare}")
SIDE_SUFFIXES = ("", " on one side", " on the side", " on its side")
COUNT_TEMPLATES = ("the {np} with {n} {noun}", "a {np} with {n} {noun}", "the {np} that has {n} {noun}",
                   "{np} with {n} {noun}")
MORE_TEMPLATES = ("the {np} with more {plural}", "the {np} that has more {plural}")
FEWER_TEMPLATES = ("the {np} with fewer {plural}", "the {np} that has fewer {plural}")
P_COUNT_COMPARE = 0.5  # of count descriptions, the share that compares ("more legs"): the rarest kind otherwise
# the sticker against the one-sided part ({side}: its bare noun): no single view's content and no pooling of views
# says which; a view that shows the one-sided part shows the sticker too exactly when they are on the same side
STICKER_TEMPLATES: dict[bool, tuple[str, ...]] = {
    True: ("the {np} with the sticker on the same side as its {side}", "the {np} whose sticker is next to its {side}",
           "the {np} with its {side} and its sticker on one side", "{np} with the sticker by the {side}"),
    False: ("the {np} with the sticker opposite its {side}", "the {np} whose sticker is on the other side from its "
            "{side}", "the {np} with its {side} and its sticker on opposite sides", "{np} with the sticker away "
            "from the {side}"),
}
COLOUR_TEMPLATES = ("the {c} {noun}", "a {c} {noun}", "the {c} one", "the {noun} that is {c}", "{c} {noun}")


def differing(a: Attrs, b: Attrs) -> list[str]:
    """The attributes (of SHAPE_ATTRIBUTES and "colour") on which two objects differ."""
    return [k for k in (*SHAPE_ATTRIBUTES, "colour") if getattr(a, k) != getattr(b, k)]


def pick(rng: np.random.Generator, options: tuple[str, ...] | list[str]) -> str:
    return options[int(rng.integers(len(options)))]


def colour_word(rng: np.random.Generator, colour: str) -> str:
    return pick(rng, COLOUR_WORDS.get(colour, (colour,)))


def count_phrase(rng: np.random.Generator, cat: Category, target: Attrs, other: Attrs, np_: str) -> str:
    """Exact counts ("with three legs") or comparisons ("with more legs")."""
    singular, plural = cat.count_noun
    if rng.random() < P_COUNT_COMPARE:
        return pick(rng, MORE_TEMPLATES if target.count > other.count else FEWER_TEMPLATES).format(
            np=np_, plural=plural)
    n = target.count
    words = ("one", "a single") if n == 1 else (NUMBER_WORDS[n],)
    return pick(rng, COUNT_TEMPLATES).format(np=np_, n=pick(rng, words), noun=singular if n == 1 else plural)


def part_phrase(rng: np.random.Generator, nouns: tuple[str, str], present: bool, np_: str, side: bool) -> str:
    """Presence or absence of a part; the one-sided part may say where it is."""
    a, bare = nouns
    if present:
        return pick(rng, HAS_TEMPLATES).format(np=np_, a=a) + (pick(rng, SIDE_SUFFIXES) if side else "")
    return pick(rng, HAS_NOT_TEMPLATES).format(np=np_, a=a, bare=bare)


def tidy(text: str) -> str:
    """Fix articles: "a one with a lid" / "one with a lid" -> "the one ...", "a orange" -> "an orange"."""
    for start in ("a one ", "one "):
        if text.startswith(start):
            text = "the one " + text[len(start):]
    return re.sub(r"\ba ([aeiou])", r"an \1", text)


# What a description talks about: the study's per-kind breakdown (where object and view context matter).
KINDS = ("colour", "size", "count", "count-compare", "part", "side", "sticker")


def describe(rng: np.random.Generator, target: Attrs, other: Attrs, visual: bool) -> str:
    """A tidied description, see ``phrase``."""
    return describe_with_kind(rng, target, other, visual)[0]


def describe_with_kind(rng: np.random.Generator, target: Attrs, other: Attrs, visual: bool) -> tuple[str, str]:
    """A tidied description and its kind (one of KINDS); the same draws as ``describe``."""
    text, kind = phrase(rng, target, other, visual, with_kind=True)
    return tidy(text), kind


def phrase(rng: np.random.Generator, target: Attrs, other: Attrs, visual: bool,
           with_kind: bool = False) -> str | tuple[str, str]:
    """A description true of ``target`` and false of ``other``; visual ones name the target's colour (and,
    with ``with_kind``, what it is about: colour, a comparative size, an exact count or a count comparison,
    a part, the one-sided part, which only some views show, or the sticker's side against it, which only a view
    showing both tells; only a pair differing in nothing else of its shape is described by either).

    Raises ValueError for a blind description of a pair that differs only in colour.
    """
    text, kind = _phrase(rng, target, other, visual)
    return (text, kind) if with_kind else text


def _phrase(rng: np.random.Generator, target: Attrs, other: Attrs, visual: bool) -> tuple[str, str]:
    cat = CATEGORIES[target.category]
    diff = differing(target, other)
    shape = [k for k in diff if k != "colour"]
    if not visual and not shape:
        raise ValueError("a blind description needs a shape difference")
    noun = pick(rng, cat.nouns) if rng.random() < 0.75 else "one"
    if visual and "colour" in diff and (set(shape) <= set(ALONE_ATTRIBUTES) or rng.random() < 0.5):
        colour = pick(rng, COLOUR_TEMPLATES).format(c=colour_word(rng, target.colour), noun=pick(rng, cat.nouns))
        return colour, "colour"
    # the one-sided part and the sticker are described only where one is the one shape difference
    attribute = pick(rng, [k for k in shape if k not in ALONE_ATTRIBUTES] or shape)
    np_ = f"{colour_word(rng, target.colour)} {noun}" if visual else noun
    if attribute in ("height", "width"):
        key = (attribute, getattr(target, attribute) > getattr(other, attribute))
        if not visual and rng.random() < 0.2:
            return pick(rng, NO_NOUN_TEMPLATES[key]), "size"
        return pick(rng, SIZE_TEMPLATES[key]).format(np=np_), "size"
    if attribute == "count":
        text = count_phrase(rng, cat, target, other, np_)
        return text, "count-compare" if any(w in text.split() for w in ("more", "fewer")) else "count"
    if attribute == "sticker":
        if not (target.side and other.side):
            raise ValueError("the sticker is described against the one-sided part: both objects need it")
        same = target.sticker == 1  # the one-sided part is on +X
        return pick(rng, STICKER_TEMPLATES[same]).format(np=np_, side=cat.side_noun[1]), "sticker"
    nouns = cat.part_noun if attribute == "part" else cat.side_noun
    return part_phrase(rng, nouns, getattr(target, attribute), np_, side=attribute == "side"), attribute
