"""Where views and annotations come from: ShapeNetSem screenshot folders, generic view folders,
SNARE annotation files. Everything here is pure I/O with clear errors; no model code."""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from PIL import Image, UnidentifiedImageError

from snare_features.errors import BadInputError

SCREENSHOT_VIEWS = tuple(range(14))
DEFAULT_VIEWS = tuple(range(6, 14))


@dataclass(frozen=True)
class Annotation:
    """One SNARE entry. `ans` and `visual` are None in test files (labels hidden)."""

    annotation: str
    objects: tuple[str, ...]
    ans: int | None
    visual: bool | None
    index: int


def parse_views(spec: str) -> tuple[int, ...]:
    """'6-13' or '0,2,6-9' -> view indices, in the order given (duplicates are an error)."""
    views: list[int] = []
    for part in spec.replace(" ", "").split(","):
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not match:
            raise BadInputError(f"--views {spec!r}: expected a list or ranges like '6-13' or '0,2,6-9'")
        start = int(match.group(1))
        stop = int(match.group(2)) if match.group(2) is not None else start
        step = 1 if stop >= start else -1
        views.extend(range(start, stop + step, step))
    if len(set(views)) != len(views):
        raise BadInputError(f"--views {spec!r}: a view is listed twice")
    return tuple(views)


def load_annotations(path: str | Path) -> list[Annotation]:
    """Read a SNARE annotation file (train/val with labels, test without), validating every entry."""
    path = Path(path)
    try:
        entries = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BadInputError(f"{path}: annotation file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BadInputError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(entries, list):
        raise BadInputError(f"{path}: expected a JSON list of SNARE entries, got {type(entries).__name__}")
    return [_parse_entry(path, i, entry) for i, entry in enumerate(entries)]


def _parse_entry(path: Path, index: int, entry: object) -> Annotation:
    def bad(what: str) -> BadInputError:
        return BadInputError(f"{path}: entry {index}: {what}")

    if not isinstance(entry, dict):
        raise bad(f"expected an object, got {type(entry).__name__}")
    text = entry.get("annotation")
    if not isinstance(text, str) or not text.strip():
        raise bad("'annotation' must be a non-empty string")
    objects = entry.get("objects")
    if not isinstance(objects, list) or not objects or not all(isinstance(o, str) and o for o in objects):
        raise bad("'objects' must be a non-empty list of object id strings")
    ans = entry.get("ans")
    if ans is not None and (isinstance(ans, bool) or not isinstance(ans, int) or not 0 <= ans < max(len(objects), 2)):
        raise bad(f"'ans' must be an object index, got {ans!r}")
    visual = entry.get("visual")
    if visual is not None and not isinstance(visual, bool):
        raise bad(f"'visual' must be true or false, got {visual!r}")
    return Annotation(text, tuple(objects), ans, visual, index)


def annotation_objects(annotations: Iterable[Annotation]) -> list[str]:
    """Unique object ids in first-seen order."""
    return list(dict.fromkeys(obj for a in annotations for obj in a.objects))


def annotation_texts(annotations: Iterable[Annotation]) -> list[str]:
    """Unique annotation strings in first-seen order."""
    return list(dict.fromkeys(a.annotation for a in annotations))


@dataclass(frozen=True)
class ViewSource:
    """Finds the image files of an object's views.

    `layout="screenshots"`: ShapeNetSem `<root>/<id>/<id>-<k>.png` for the chosen k.
    `layout="folder"`: `<root>/<id>/*.png` sorted by name (any dataset); `views` then selects positions.
    """

    root: Path
    views: tuple[int, ...] = DEFAULT_VIEWS
    layout: str = "screenshots"

    def object_ids(self) -> list[str]:
        """Every object folder under the root, sorted."""
        if not self.root.is_dir():
            raise BadInputError(f"{self.root}: views folder not found")
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))

    def view_paths(self, object_id: str) -> list[Path]:
        folder = self.root / object_id
        if not folder.is_dir():
            raise BadInputError(f"{folder}: no folder for object {object_id!r} under {self.root}")
        if self.layout == "screenshots":
            return [folder / f"{object_id}-{k}.png" for k in self.views]
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in {".png", ".jpg", ".jpeg"})
        if len(files) <= max(self.views):
            raise BadInputError(f"{folder}: {len(files)} images, but view {max(self.views)} was asked for")
        return [files[k] for k in self.views]

    def check_objects(self, object_ids: Sequence[str]) -> None:
        """Fail early, naming the first object whose folder is missing (an unknown object id)."""
        missing = [o for o in object_ids if not (self.root / o).is_dir()]
        if missing:
            raise BadInputError(
                f"{self.root}: {len(missing)} object(s) referenced by the annotations have no folder, "
                f"e.g. {missing[0]!r}"
            )


def load_rgb(path: Path) -> Image.Image:
    """Open any PNG/JPEG as RGB; transparency is composited on white (ShapeNetSem screenshots are RGBA)."""
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode in ("RGBA", "LA") or (img.mode == "P" and "transparency" in img.info):
                rgba = img.convert("RGBA")
                canvas = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
                return Image.alpha_composite(canvas, rgba).convert("RGB")
            return img.convert("RGB")
    except FileNotFoundError:
        raise BadInputError(f"{path}: view image not found") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise BadInputError(f"{path}: not a readable image ({err})") from None
