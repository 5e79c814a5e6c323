"""Parametric object categories built from trimesh primitives (no booleans: parts simply overlap).

Every category has the same seven attributes, so pairs and descriptions are generic: a height and a width
(proportions; renders are scaled to a unit box), a part count, an optional part, a part on the +X side
only (seen from some of the ring views, hidden by the body from the others), a palette colour, and a sticker
on the +X or the -X face. Which side the sticker is on, against the one-sided part, is a fact no single view
and no pooling of views states: only a view that shows both, or none of them, tells "on the same side" from
"on the opposite side" (``sticker_visible_in``).
Objects are built Z-up with the front facing -Y, then turned Y-up for export (the OBJ / glTF convention).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector
from trimesh.transformations import rotation_matrix, translation_matrix

# Named colours (RGB). No white: the background is white.
PALETTE: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 30),
    "orange": (235, 125, 20),
    "yellow": (230, 205, 35),
    "green": (40, 150, 55),
    "blue": (30, 75, 205),
    "purple": (125, 50, 165),
    "pink": (240, 125, 175),
    "brown": (120, 72, 32),
    "black": (30, 30, 30),
    "grey": (135, 135, 135),
}
SIDE = "side"  # name of the one-sided part, so tests and analysis can find it
# Screenshot indices (ShapeNetSem's ring 6..13 at 45-degree steps; view 8 looks from +X, view 12 from -X) from which
# the one-sided part on +X faces the camera, and from which the body hides it. Measured with the part drawn in a
# flag colour at 64 px, 6 objects of every category: it covers 6-118 px in views 7-9 and 0-2 px in view 12; views 11
# and 13 see a sliver of it (0-43 px) and views 6 and 10 its profile (0-105 px), so they are neither.
SIDE_SHOWN_IN = (7, 8, 9)
SIDE_HIDDEN_IN = (12,)
# the ring views from which a category's one-sided part covers 10 px or more at 96 px at every corner of its
# proportions (tests/test_synth.py renders them; its count and part, tried too, change none): the profile views 6
# and 10 as well, for most, and the slivers of 11 and 13 where they are large; the lamp's switch box is the
# smallest, 12-24 px in views 7-9. What the warm-up's visibility head can learn from
# (``WarmupConfig.side_where_seen``); the probe's showing views stay SIDE_SHOWN_IN, shared by every category
SIDE_SEEN_IN: dict[str, tuple[int, ...]] = {
    "bed": (6, 7, 8, 9, 10), "bench": (6, 7, 8, 9, 10, 11, 13), "bookshelf": (6, 7, 8, 9, 10),
    "bottle": (6, 7, 8, 9, 10), "chair": (6, 7, 8, 9, 10), "dresser": (6, 7, 8, 9, 10), "lamp": (6, 7, 8, 9, 10),
    "mug": (6, 7, 8, 9, 10), "sofa": (7, 8, 9), "table": (6, 7, 8, 9, 10, 11, 13), "trash_can": (6, 7, 8, 9, 10),
    "vase": (6, 7, 8, 9, 10)}
# the ring views from which a category's count shows: each two of its counts differ by 20 px or more at 96 px
# (proportions the category's mean, with and without the part; tests/test_synth.py renders them). A dresser's
# drawers, a bed's pillows behind its headboard, a sofa's cushions behind its back are not there to count from behind
COUNT_SHOWN_IN: dict[str, tuple[int, ...]] = {
    "bed": (6, 7, 13), "bench": (6, 7, 9, 10, 11, 13), "bookshelf": (6, 7, 8, 12, 13), "bottle": (6, 7, 8, 13),
    "chair": (6, 7, 9, 10, 11, 13), "dresser": (6, 7, 13), "lamp": tuple(range(6, 14)), "mug": tuple(range(6, 14)),
    "sofa": (6, 7, 13), "table": tuple(range(6, 14)), "trash_can": tuple(range(6, 14)),
    "vase": (6, 7, 9, 10, 11, 13)}
STICKER = "sticker"  # name of the sticker part: a flat square on the +X face (sticker=1) or the -X face (-1)
STICKER_SIZE = 0.16  # its side, of the object's longest extent (renders scale that to 1): about 12 px at 96 px
# its colour, cyan: outside the palette, so no object's colour is ever the sticker's (generator 3 painted it yellow,
# blue on yellow objects)
STICKER_PAINT = (30, 205, 215)
Z_UP_TO_Y_UP = rotation_matrix(-np.pi / 2, [1, 0, 0])


@dataclass(frozen=True)
class Attrs:
    """One object's attributes; ``count``, ``part`` and ``side`` mean what its Category names them."""

    category: str
    height: float
    width: float
    count: int
    part: bool
    side: bool
    colour: str
    sticker: int = 1  # +1: on the +X face, the side of the one-sided part; -1: on the -X face


def sticker_visible_in(sticker: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The ring views that face the sticker's face, and those that face the opposite one (+X: views 7-9, where the
    one-sided part shows; -X: 11-13; view 8 looks from +X, view 12 from -X). The sticker is placed so that the first
    see it and the second do not (``sticker_part``): a view of the one-sided part shows the sticker exactly when
    the two are on one side."""
    plus, minus = SIDE_SHOWN_IN, tuple(20 - v for v in reversed(SIDE_SHOWN_IN))
    return (plus, minus) if sticker == 1 else (minus, plus)


@dataclass(frozen=True)
class Part:
    """A named piece of an object; accent pieces get a darker shade of the object's colour, a painted one the RGB
    it names."""

    name: str
    mesh: trimesh.Trimesh
    accent: bool = False
    paint: tuple[int, int, int] | None = None


@dataclass(frozen=True)
class Category:
    """A parametric category: attribute ranges, the words for its parts, and its builder."""

    name: str
    nouns: tuple[str, ...]
    height: tuple[float, float]
    width: tuple[float, float]
    count_noun: tuple[str, str]  # singular, plural
    counts: tuple[int, ...]
    part_noun: tuple[str, str]  # with an article ("a lid"), bare ("lid")
    side_noun: tuple[str, str]
    build: Callable[[Attrs], list[Part]]


# --- primitives (Z up) -----------------------------------------------------------------------------


def box(size: tuple[float, float, float], center: tuple[float, float, float]) -> trimesh.Trimesh:
    """An axis-aligned box of the given extents centred at ``center``."""
    return trimesh.creation.box(extents=size, transform=translation_matrix(center))


def disc(radius: float, height: float, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> trimesh.Trimesh:
    """A Z-axis cylinder standing on height z."""
    return trimesh.creation.cylinder(
        radius=radius, height=height, sections=20, transform=translation_matrix((x, y, z + height / 2))
    )


def rod(start: tuple[float, float, float], end: tuple[float, float, float], radius: float) -> trimesh.Trimesh:
    """A thin cylinder between two points (poles, rails, stems)."""
    return trimesh.creation.cylinder(radius=radius, segment=np.array([start, end]), sections=10)


def ball(radius: float, center: tuple[float, float, float]) -> trimesh.Trimesh:
    """A coarse sphere (knobs, bulbs, flowers)."""
    return trimesh.creation.icosphere(subdivisions=1, radius=radius).apply_translation(center)


def loop(major: float, minor: float, center: tuple[float, float, float]) -> trimesh.Trimesh:
    """A ring standing in the XZ plane (a handle seen from the front)."""
    ring = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=20, minor_sections=6)
    return ring.apply_transform(rotation_matrix(np.pi / 2, [1, 0, 0])).apply_translation(center)


def lathe(profile: list[tuple[float, float]]) -> trimesh.Trimesh:
    """A closed solid of revolution about Z from (radius, z) points going up (ends on the axis)."""
    return trimesh.creation.revolve(np.array([(0.0, profile[0][1]), *profile, (0.0, profile[-1][1])]), sections=20)


def spread(n: int, lo: float, hi: float) -> np.ndarray:
    """n positions evenly inside (lo, hi), excluding the ends."""
    return np.linspace(lo, hi, n + 2)[1:-1]


# --- categories ------------------------------------------------------------------------------------


def mug(a: Attrs) -> list[Part]:
    h, r = a.height, a.width / 2
    parts = [Part("body", disc(r, h))]
    parts += [Part("band", disc(r * 1.07, 0.07 * h, z=z), True) for z in spread(a.count, 0, h) - 0.035 * h]
    if a.part:
        parts += [Part("lid", disc(r * 1.08, 0.06 * h, z=h), True), Part("lid", ball(0.2 * r, (0, 0, 1.07 * h)), True)]
    if a.side:
        parts.append(Part(SIDE, loop(0.3 * h, 0.055 * h, (r, 0, 0.5 * h)), True))
    return parts


def chair(a: Attrs) -> list[Part]:
    w, h, d, seat = a.width, a.height, 0.45, 0.45
    parts = [Part("seat", box((w, d, 0.05), (0, 0, seat)))]
    parts += [Part("leg", box((0.04, 0.04, seat), (x, y, seat / 2))) for x in (-w / 2 + 0.03, w / 2 - 0.03)
              for y in (-d / 2 + 0.03, d / 2 - 0.03)]
    parts += [Part("post", box((0.04, 0.04, h - seat), (x, d / 2 - 0.03, (h + seat) / 2))) for x in (-w / 2 + 0.03,
              w / 2 - 0.03)]
    parts.append(Part("rail", box((w, 0.05, 0.08), (0, d / 2 - 0.03, h - 0.04))))
    parts += [Part("slat", box((0.05, 0.03, h - seat - 0.08), (x, d / 2 - 0.03, (h + seat - 0.08) / 2)), True)
              for x in spread(a.count, -w / 2, w / 2)]
    if a.part:
        for x in (-w / 2 - 0.03, w / 2 + 0.03):
            parts += [Part("arm", box((0.06, d, 0.04), (x, 0, seat + 0.25))),
                      Part("arm", box((0.04, 0.04, 0.25), (x, -d / 2 + 0.03, seat + 0.125)))]
    if a.side:  # a height lever under the seat; the seat hides it from the other side
        parts += [Part(SIDE, rod((w / 2 - 0.12, 0, seat - 0.06), (w / 2 + 0.1, -0.06, seat - 0.06), 0.025), True),
                  Part(SIDE, ball(0.065, (w / 2 + 0.1, -0.06, seat - 0.06)), True)]
    return parts


def table(a: Attrs) -> list[Part]:
    w, h, d = a.width, a.height, 0.7
    parts = [Part("top", box((w, d, 0.05), (0, 0, h - 0.025)))]
    if a.count == 1:
        parts += [Part("leg", disc(0.06, h - 0.05)), Part("leg", disc(0.3, 0.04))]
    else:
        xs = (-w / 2 + 0.06, w / 2 - 0.06) if a.count == 4 else (-w / 2 + 0.06, 0.0, w / 2 - 0.06)
        parts += [Part("leg", box((0.06, 0.06, h - 0.05), (x, y, (h - 0.05) / 2))) for x in xs
                  for y in (-d / 2 + 0.06, d / 2 - 0.06)]
    if a.part:
        parts.append(Part("shelf", box((w * 0.85, d * 0.8, 0.03), (0, 0, 0.2 * h)), True))
    if a.side:
        parts += [Part(SIDE, box((0.32, 0.5, 0.12), (w / 2 - 0.22, 0, h - 0.11)), True),
                  Part(SIDE, ball(0.03, (w / 2 - 0.05, 0, h - 0.11)), True)]
    return parts


def lamp(a: Attrs) -> list[Part]:
    h, w = a.height, a.width
    base_r, base_h = 0.17, 0.3
    parts = [Part("base", lathe([(0.12, 0), (base_r, 0.1), (base_r, 0.22), (0.08, base_h)])),
             Part("pole", rod((0, 0, base_h), (0, 0, h), 0.02))]
    xs = [0.0] if a.count == 1 else [-0.9 * w, 0.0, 0.9 * w]
    if len(xs) > 1:
        parts.append(Part("pole", rod((xs[0], 0, h), (xs[-1], 0, h), 0.02)))
    for x in xs:
        parts.append(Part("bulb", ball(0.15 * w, (x, 0, h + 0.05)), True))
        if a.part:
            parts.append(Part("shade", lathe([(w / 2, h - 0.1), (w / 4, h + 0.25)]).apply_translation((x, 0, 0))))
    if a.side:  # a switch box on the thick base
        parts.append(Part(SIDE, box((0.14, 0.12, 0.12), (base_r + 0.03, 0, 0.13)), True))
    return parts


def bottle(a: Attrs) -> list[Part]:
    h, r = a.height, a.width / 2
    parts = [Part("body", lathe([(r, 0), (r, 0.65 * h), (0.35 * r, 0.85 * h), (0.3 * r, h)]))]
    parts += [Part("ridge", disc(r * 1.06, 0.04 * h, z=z), True) for z in spread(a.count, 0, 0.6 * h)]
    if a.part:
        parts.append(Part("cap", disc(0.38 * r, 0.1 * h, z=h), True))
    if a.side:
        parts.append(Part(SIDE, loop(0.15 * h, 0.03 * h, (r, 0, 0.45 * h)), True))
    return parts


def bookshelf(a: Attrs) -> list[Part]:
    w, h, d = a.width, a.height, 0.35
    parts = [Part("panel", box((0.03, d, h), (x, 0, h / 2))) for x in (-w / 2, w / 2)]
    parts += [Part("board", box((w, d, 0.03), (0, 0, z))) for z in (0.015, h - 0.015)]
    parts.append(Part("back", box((w, 0.02, h), (0, d / 2 - 0.01, h / 2))))
    # the shelves run through the back panel and stand out of it, so the back views count them too (generator 5)
    parts += [Part("shelf", box((w, d + 0.06, 0.025), (0, 0.03, z)), True) for z in spread(a.count, 0, h)]
    if a.part:  # a row of books on the bottom board
        n = max(3, int(w / 0.08))
        parts += [Part("book", box((0.05, d * 0.7, 0.18), (x, 0, 0.12)), True)
                  for x in spread(n, -w / 2, w / 2 - 0.15 * w)]
    if a.side:
        parts += [Part(SIDE, rod((w / 2 + 0.04, y, 0), (w / 2 + 0.04, y, 0.85 * h), 0.015), True)
                  for y in (-0.11, 0.11)]
        parts += [Part(SIDE, rod((w / 2 + 0.04, -0.11, z), (w / 2 + 0.04, 0.11, z), 0.012), True)
                  for z in np.arange(0.2, 0.85 * h, 0.22)]
    return parts


def dresser(a: Attrs) -> list[Part]:
    w, h, d = a.width, a.height, 0.45
    parts = [Part("body", box((w, d, h), (0, 0, h / 2)))]
    step = (h - 0.1) / a.count
    for i in range(a.count):
        z = 0.05 + step * (i + 0.5)
        parts += [Part("drawer", box((w * 0.9, 0.02, step * 0.8), (0, -d / 2 - 0.01, z)), True),
                  Part("drawer", ball(0.025, (0, -d / 2 - 0.03, z)))]
    if a.part:
        parts.append(Part("mirror", box((w * 0.7, 0.03, 0.5 * h), (0, d / 2 - 0.05, h * 1.25)), True))
    if a.side:
        parts += [Part(SIDE, box((0.16, d * 0.8, 0.03), (w / 2 + 0.08, 0, 0.5 * h)), True),
                  Part(SIDE, box((0.03, d * 0.8, 0.12), (w / 2 + 0.015, 0, 0.5 * h - 0.06)), True)]
    return parts


def sofa(a: Attrs) -> list[Part]:
    w, h, d, seat = a.width, a.height, 0.85, 0.4
    parts = [Part("base", box((w, d, seat), (0, 0, seat / 2))),
             Part("back", box((w, 0.2, h - seat), (0, d / 2 - 0.1, (h + seat) / 2)))]
    # seat and back cushions with clear gaps: generator 4's seat cushions touched, so one and three looked alike
    # (generator 5)
    cw = (w - 0.04) / a.count
    xs = [-w / 2 + 0.02 + cw * (i + 0.5) for i in range(a.count)]
    back = h - seat - 0.05
    parts += [Part("cushion", box((cw * 0.8, d - 0.25, 0.12), (x, -0.1, seat + 0.06)), True) for x in xs]
    parts += [Part("cushion", box((cw * 0.8, 0.08, back * 0.7), (x, d / 2 - 0.24, seat + 0.12 + back * 0.35)), True)
              for x in xs]
    edge = w / 2
    if a.part:
        parts += [Part("arm", box((0.18, d, 0.62), (x, 0, 0.31))) for x in (-w / 2 - 0.09, w / 2 + 0.09)]
        edge += 0.18
    if a.side:  # a magazine pocket hanging on the outside of the +X end
        parts.append(Part(SIDE, box((0.06, 0.45, 0.25), (edge + 0.03, -0.05, 0.2)), True))
    return parts


def vase(a: Attrs) -> list[Part]:
    h, r = a.height, a.width / 2
    foot = 0.12 * h if a.part else 0.0
    parts = [Part("body", lathe([(0.6 * r, foot), (r, foot + 0.4 * h), (0.45 * r, foot + 0.85 * h),
                                  (0.55 * r, foot + h)]))]
    if a.part:
        parts += [Part("foot", disc(0.7 * r, 0.03 * h), True), Part("foot", disc(0.3 * r, foot))]
    for x in spread(a.count, -0.5 * r, 0.5 * r):
        parts += [Part("stem", rod((0, 0, foot + 0.6 * h), (x, 0, foot + 1.35 * h), 0.012)),
                  Part("flower", ball(0.09 * h, (x, 0, foot + 1.35 * h)), True)]
    if a.side:  # a spout pointing +X at mid height
        spout = trimesh.creation.cone(radius=0.12 * h, height=0.3 * h, sections=16)
        spout.apply_transform(rotation_matrix(np.pi / 2, [0, 1, 0])).apply_translation((0.85 * r, 0, foot + 0.45 * h))
        parts.append(Part(SIDE, spout, True))
    return parts


def bench(a: Attrs) -> list[Part]:
    w, h, d = a.width, a.height, 0.4
    parts = [Part("seat", box((w, d, 0.05), (0, 0, h - 0.025)))]
    xs = np.linspace(-w / 2 + 0.05, w / 2 - 0.05, a.count // 2)
    parts += [Part("leg", box((0.05, 0.05, h - 0.05), (x, y, (h - 0.05) / 2))) for x in xs for y in (-0.15, 0.15)]
    if a.part:
        parts += [Part("back", box((w, 0.04, 0.3), (0, d / 2 - 0.02, h + 0.25)), True)]
        parts += [Part("back", box((0.04, 0.04, 0.4), (x, d / 2 - 0.02, h + 0.15))) for x in (xs[0], xs[-1])]
    if a.side:  # a storage box under the +X end of the seat
        parts.append(Part(SIDE, box((0.3, 0.3, 0.14), (w / 2 - 0.2, 0, h - 0.12)), True))
    return parts


def bed(a: Attrs) -> list[Part]:
    w, h, length = a.width, a.height, 2.0
    parts = [Part("frame", box((w, length, 0.3), (0, 0, 0.15))),
             Part("mattress", box((w * 0.96, length * 0.95, 0.2), (0, 0, 0.4)), True),
             Part("headboard", box((w, 0.06, h), (0, length / 2, h / 2)))]
    # pillows with gaps between them, high enough to show above the mattress: at 96 px generator 4's touched and
    # lay flat, so one pillow and three looked alike from every view (generator 5)
    pw = w * 0.9 / a.count
    parts += [Part("pillow", box((pw * 0.6, 0.35, 0.18), (x, length / 2 - 0.3, 0.59))) for x in
              spread(a.count, -w * 0.45 - pw / 2, w * 0.45 + pw / 2)]
    if a.part:
        parts.append(Part("footboard", box((w, 0.05, 0.6), (0, -length / 2, 0.3))))
    if a.side:  # a low nightstand by the head on the +X side
        parts.append(Part(SIDE, box((0.3, 0.35, 0.3), (w / 2 + 0.15, length / 2 - 0.3, 0.15)), True))
    return parts


def trash_can(a: Attrs) -> list[Part]:
    h, r = a.height, a.width / 2
    parts = [Part("body", lathe([(0.85 * r, 0), (r, h)]))]
    parts += [Part("band", disc(r * 1.05, 0.05 * h, z=z), True) for z in spread(a.count, 0, 0.9 * h)]
    if a.part:
        parts += [Part("lid", disc(1.05 * r, 0.05 * h, z=h), True),
                  Part("lid", box((0.5 * r, 0.06, 0.06), (0, 0, 1.08 * h)), True)]
    if a.side:  # a foot pedal at the bottom of the +X side
        parts += [Part(SIDE, box((0.18, 0.2, 0.04), (0.85 * r + 0.06, 0, 0.04)), True)]
    return parts


CATEGORIES: dict[str, Category] = {c.name: c for c in (
    Category("mug", ("mug", "cup", "coffee mug"), (0.8, 1.2), (0.6, 0.9), ("band", "bands"), (1, 3),
             ("a lid", "lid"), ("a handle", "handle"), mug),
    Category("chair", ("chair", "dining chair", "side chair"), (0.85, 1.1), (0.4, 0.6), ("slat", "slats"),
             (1, 3, 5), ("armrests", "armrests"), ("a lever", "lever"), chair),
    Category("table", ("table", "desk table", "dining table"), (0.5, 0.8), (0.9, 1.3), ("leg", "legs"),
             (1, 4, 6), ("a lower shelf", "lower shelf"), ("a drawer", "drawer"), table),
    Category("lamp", ("lamp", "table lamp", "desk lamp"), (0.65, 0.9), (0.35, 0.55), ("bulb", "bulbs"), (1, 3),
             ("a shade", "shade"), ("a switch box", "switch box"), lamp),
    Category("bottle", ("bottle", "flask", "jug"), (1.0, 1.5), (0.4, 0.65), ("ridge", "ridges"), (1, 3),
             ("a cap", "cap"), ("a handle", "handle"), bottle),
    Category("bookshelf", ("bookshelf", "bookcase", "shelving unit"), (1.0, 1.6), (0.6, 1.0),
             ("shelf", "shelves"), (1, 3, 5), ("books", "books"), ("a ladder", "ladder"), bookshelf),
    Category("dresser", ("dresser", "chest of drawers", "cabinet"), (0.6, 1.1), (0.6, 1.1), ("drawer", "drawers"),
             (1, 3, 5), ("a mirror", "mirror"), ("a side shelf", "side shelf"), dresser),
    Category("sofa", ("sofa", "couch", "settee"), (0.7, 1.0), (1.4, 2.0), ("cushion", "cushions"), (1, 3),
             ("armrests", "armrests"), ("a side pocket", "side pocket"), sofa),
    Category("vase", ("vase", "urn", "pot"), (0.8, 1.3), (0.4, 0.7), ("flower", "flowers"), (1, 3),
             ("a foot", "foot"), ("a spout", "spout"), vase),
    Category("bench", ("bench", "park bench", "seat bench"), (0.35, 0.55), (1.0, 1.6), ("leg", "legs"), (4, 6, 8),
             ("a backrest", "backrest"), ("a storage box", "storage box"), bench),
    Category("bed", ("bed", "single bed", "cot"), (0.8, 1.2), (0.9, 1.5), ("pillow", "pillows"), (1, 3),
             ("a footboard", "footboard"), ("a nightstand", "nightstand"), bed),
    Category("trash_can", ("trash can", "bin", "garbage can"), (0.6, 1.0), (0.35, 0.6), ("band", "bands"), (1, 3),
             ("a lid", "lid"), ("a pedal", "pedal"), trash_can),
)}


def shade(colour: str, accent: bool) -> np.ndarray:
    """RGBA of a palette colour; accents are darker (black ones lighter) so parts stand apart."""
    rgb = np.array(PALETTE[colour], dtype=float)
    if accent:
        rgb = rgb * 0.6 if rgb.mean() > 60 else rgb + 60
    return np.append(np.clip(rgb, 0, 255), 255).astype(np.uint8)


def build_parts(attrs: Attrs) -> list[Part]:
    """The object's named parts, Z up (front -Y, the one-sided part on +X, the sticker on the face it names)."""
    parts = CATEGORIES[attrs.category].build(attrs)
    return parts + [sticker_part(attrs, parts)]


def ring_direction(view: int) -> np.ndarray:
    """Unit vector from the object towards the camera of ring view 6..13, in the builders' Z-up frame: the
    renderer's ``camera_poses`` direction turned back by ``Z_UP_TO_Y_UP`` (here x = x_up, y = -z_up, z = y_up)."""
    from snare_features.producers.render import ELEVATION_DEG

    el, az = np.radians(ELEVATION_DEG), np.radians(45.0 * (view - 6))
    return np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])


def sticker_part(attrs: Attrs, parts: list[Part]) -> Part:
    """A flat square (or a strip up to 3:1, on thin edges) on the object's +X (sticker=1) or -X face. In order of
    preference: clear of the one-sided part (so the views that show both show both); unseen from the opposite view;
    seen from the views that face it and from few opposite ones (rays cast from its corners to those cameras; open
    frames such as chairs let some through); on a flat patch of the face; the largest; nearest the face's middle."""
    from snare_features.producers.render import DISTANCE

    body = trimesh.util.concatenate([p.mesh for p in parts])
    rays = RayMeshIntersector(body)  # Embree, named: trimesh would fall back to another engine without a word
    lo, hi = body.bounds
    longest = float((hi - lo).max())
    sign = 1.0 if attrs.sticker == 1 else -1.0
    side_parts = [p.mesh for p in parts if p.name == SIDE]
    side_box = trimesh.util.concatenate(side_parts).bounds if side_parts and sign > 0 else None
    middle = np.array([(lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2])
    shown, hidden = sticker_visible_in(attrs.sticker)
    cameras = (lo + hi) / 2 + DISTANCE * longest * np.stack([ring_direction(v) for v in (*shown, *hidden)])
    thickness = 0.008 * longest
    best_key, best = None, None
    shapes = sorted(((s, a) for s in (1.0, 0.75, 0.5, 0.35, 0.25) for a in (1, 2, 3)), key=lambda p: -p[0] ** 2 / p[1])
    for scale, aspect in shapes:  # largest first, so a perfect place ends the search
        if best_key is not None and best_key[:4] == (True, True, 12, True):
            break  # nothing smaller can beat a clear, hidden, well-seen, flat place: the rest would only cost rays
        size = np.array([1.0, 1.0 / aspect]) * STICKER_SIZE * scale * longest  # along y, along z
        centres, face, flat, clear = _face_patches(body, rays, sign, size, side_box)
        keep = np.flatnonzero(~np.isnan(face))
        if not len(keep):
            continue
        offsets = np.array([(0, 0), (-0.3, -0.3), (-0.3, 0.3), (0.3, -0.3), (0.3, 0.3)]) * size
        x = face[keep] + sign * (thickness + 1e-3 * longest)
        points = np.concatenate([np.column_stack([np.full(len(offsets), x[k]), centres[i] + offsets])
                                 for k, i in enumerate(keep)])
        origins = np.repeat(points, len(cameras), axis=0)
        towards = np.tile(cameras, (len(points), 1)) - origins
        blocked = rays.intersects_any(origins, towards / np.linalg.norm(towards, axis=1, keepdims=True))
        seen = (~blocked).reshape(len(keep), len(offsets), len(cameras)).sum(1)  # points seen, per camera
        for row, i in enumerate(keep):  # cameras: the facing views, then the opposite ones (the middle direct)
            facing, opposite = seen[row, :len(shown)], seen[row, len(shown):]
            key = (bool(clear[i]), opposite[1] == 0, min(int(facing.sum()), 12) - 2 * int(opposite.sum()),
                   bool(flat[i]), float(size.prod()), -float(np.linalg.norm(centres[i] - middle)))
            if best_key is None or key > best_key:
                best_key, best = key, (size, centres[i], float(face[i]))
    if best is None:  # no ray met it (a few thin rods): the outermost vertex on that side
        x, y, z = body.vertices[np.argmax(sign * body.vertices[:, 0])]
        best = (np.full(2, STICKER_SIZE * 0.25 * longest), np.array([y, z]), float(x))
    size, (y, z), x = best
    return Part(STICKER, box((thickness, *size), (x + sign * thickness / 2, y, z)), paint=STICKER_PAINT)


def _face_patches(body: trimesh.Trimesh, rays: RayMeshIntersector, sign: float, size: np.ndarray,
                  side_box: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidate (y, z) centres on a grid over the body's face towards sign * X, the x where a ray from outside
    first meets the body at each (NaN: a miss, or a meeting in the inner part of the body), whether the rectangle
    of sides `size` (y, z) there lies on a flat patch (its corners meet the body within a quarter of its smaller
    side of each other) and whether it is clear of `side_box`."""
    lo, hi = body.bounds
    ys, zs = np.meshgrid(np.linspace(lo[1] + size[0] / 2, hi[1] - size[0] / 2, 9),
                         np.linspace(lo[2] + size[1] / 2, hi[2] - size[1] / 2, 13))
    centres = np.stack([ys.ravel(), zs.ravel()], 1)
    corners = np.array([(0, 0), (-1, -1), (-1, 1), (1, -1), (1, 1)]) * size / 2
    points = (centres[:, None, :] + corners[None]).reshape(-1, 2)
    start = np.column_stack([np.full(len(points), sign * (abs(hi[0]) + abs(lo[0]) + 1)), points])
    hits, which, _ = rays.intersects_location(start, np.tile([-sign, 0.0, 0.0], (len(points), 1)))
    first = np.full(len(points), np.nan)
    for x, ray in zip(hits[:, 0], which, strict=True):
        if np.isnan(first[ray]) or sign * x > sign * first[ray]:
            first[ray] = x
    outer = float(np.max(sign * body.vertices[:, 0]))
    first[sign * first < 0.4 * outer] = np.nan  # deep inside (under a table top): not on this face
    first = first.reshape(len(centres), len(corners))
    met = ~np.isnan(first).any(1)
    spread_ = np.where(met, np.ptp(np.where(met[:, None], first, 0.0), axis=1), np.inf)
    flat = met & (spread_ <= 0.25 * size.min())
    clear = ~np.isnan(first[:, 0])
    if side_box is not None:
        mid, extent = side_box.mean(0)[1:], side_box[1, 1:] - side_box[0, 1:]
        clear &= (np.abs(centres - mid) >= (extent + size) / 2).any(1)
    return centres, first[:, 0], flat, clear


def build_mesh(attrs: Attrs, colours: dict[str, tuple[int, int, int, int]] | None = None) -> trimesh.Trimesh:
    """One Y-up mesh with per-face colours; ``colours`` overrides the colour of parts by name (for tests)."""
    meshes = []
    for part in build_parts(attrs):  # freshly built, so colour in place
        mesh = part.mesh
        override = (colours or {}).get(part.name)
        colour = np.array([*part.paint, 255], np.uint8) if part.paint else shade(attrs.colour, part.accent)
        mesh.visual.face_colors = override if override is not None else colour
        meshes.append(mesh)
    mesh = trimesh.util.concatenate(meshes)
    return mesh.apply_transform(Z_UP_TO_Y_UP)
