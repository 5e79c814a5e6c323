"""What a feature-store group holds, decided in one place: its arrays (names, dimensions, dtypes, fill
values), its chunk and unit lengths, its attributes, and the row types that travel in and out.

A `GroupSpec` is all a producer (extraction, a legacy import) says about a new group; the store turns it
into arrays and attributes (`create_arrays`, with the codecs below), so no producer decides chunking,
compression or attribute names itself; `GroupSpec.from_attrs` reads a spec back from a group's attributes.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec, ZstdCodec

from snare_features.errors import BadInputError, StoreError

DEFAULT_STORE = "cache/features.zarr"
DEMO_STORE = "demo_out/features.zarr"  # where `snare-feat demo` (make demo) writes its store by default
CHUNK_BYTES = 1 << 20  # training reads decode whole chunks: >= 1 MiB each
KINDS = ("object", "text")
DTYPES = ("float16", "float32")
EXTRACTIONS = "extractions"  # attribute: where each extract run encoded (device -> objects, texts), newest last
MAX_EXTRACTIONS = 20  # the attribute keeps the newest runs only
LEGACY_SOURCE = "SNARE release"  # attribute `source` of a group import-legacy wrote (SNARE's released features)
ID_ARRAYS = {"object": "object_id", "text": "text"}
# Per-row validity, written with each unit's data just before its marker: True where the row is finished and
# good. Markers stay the truth for snare-feat's readers; these let a plain xarray / zarr reader tell rows apart.
VALID_ARRAYS = {"object": "object_valid", "text": "text_valid"}
# Every chunk ends in a CRC-32C checksum (a standard Zarr v3 codec): a truncated or damaged chunk fails to decode,
# where Blosc alone decodes a short chunk it stored uncompressed into whatever memory follows it.
COMPRESSORS = (BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"), Crc32cCodec())
STRING_COMPRESSORS = (ZstdCodec(level=0), Crc32cCodec())  # zarr's default for strings, and the checksum
# Writers store every chunk, even one of fill values only: a finished unit's missing chunk is then always a hole.
WRITE_CONFIG = {"write_empty_chunks": True}
# The attributes `GroupSpec.attrs` adds to the description: the facts readers rely on.
FACTS = ("views", "n_views", "image_dim", "text_width", "embed_dim", "max_tokens", "dtype", "object_unit_rows",
         "text_unit_rows", "created")
VALID_HELP = ("True where the row is finished and good (its unit's marker is written, not a --skip-bad object); "
              "other rows are unwritten, released or bad: select rows with ds.isel({dim}=ds.{name}.values)")


@dataclass(frozen=True)
class GroupSpec:
    """A new group: its views, feature sizes and stored dtype, and how to describe its encoder (the
    identity and human-readable facts, kept in the group's attributes)."""

    views: tuple[int, ...]
    image_dim: int
    text_width: int
    embed_dim: int
    max_tokens: int
    dtype: str
    description: dict[str, Any] = field(default_factory=dict)
    unit_rows: dict[str, int] | None = None  # override (tests, tuning); else rows for >= CHUNK_BYTES chunks

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise StoreError(f"dtype {self.dtype!r}: a store holds {' or '.join(DTYPES)}")
        for name in ("image_dim", "text_width", "embed_dim", "max_tokens"):
            if getattr(self, name) < 1:
                raise StoreError(f"a store group needs a positive {name}, got {getattr(self, name)}")

    def units(self) -> dict[str, int]:
        """Rows per unit (= chunk length) of each kind."""
        if self.unit_rows:
            return dict(self.unit_rows)
        item = np.dtype(self.dtype).itemsize
        return {"object": unit_rows_for(max(1, len(self.views)) * self.image_dim * item),
                "text": unit_rows_for(self.max_tokens * (self.text_width * item + 4) + self.embed_dim * item)}

    def arrays(self) -> dict[str, tuple[str, tuple[int, ...], Any, tuple[str, ...], Any]]:
        """name -> (kind, row shape, dtype, dimension names, fill value): the group's whole layout."""
        n_views, d = len(self.views), self.dtype
        return {
            "object_id": ("object", (), str, ("object",), ""),
            "image": ("object", (n_views, self.image_dim), d, ("object", "view", "feature"), np.nan),
            "text": ("text", (), str, ("text",), ""),
            "text_tokens": ("text", (self.max_tokens, self.text_width), d, ("text", "token", "width"), 0),
            "text_length": ("text", (), "int32", ("text",), 0),
            "text_token_id": ("text", (self.max_tokens,), "int32", ("text", "token"), 0),
            "text_pooled": ("text", (self.embed_dim,), d, ("text", "embed"), np.nan),
            "object_valid": ("object", (), "bool", ("object",), False),
            "text_valid": ("text", (), "bool", ("text",), False),
        }

    def views_array(self) -> np.ndarray:
        """The `view` coordinate: the ShapeNetSem view number of each position along the view axis."""
        return np.asarray(self.views, dtype=np.int32)

    def attrs(self) -> dict[str, Any]:
        """The group's attributes: the encoder description, then the facts readers rely on."""
        units = self.units()
        return {
            **self.description,
            "views": list(self.views),
            "n_views": len(self.views),
            "image_dim": self.image_dim,
            "text_width": self.text_width,
            "embed_dim": self.embed_dim,
            "max_tokens": self.max_tokens,
            "dtype": self.dtype,
            "object_unit_rows": units["object"],
            "text_unit_rows": units["text"],
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> GroupSpec:
        """The spec that makes a group like the one with these attributes (the inverse of `attrs`, but for the
        time it is created): the facts, and everything else as the description. Attributes are untrusted: ones
        that make no spec are a StoreError."""
        try:
            return cls(views=tuple(int(v) for v in attrs["views"]), image_dim=int(attrs["image_dim"]),
                       text_width=int(attrs["text_width"]), embed_dim=int(attrs["embed_dim"]),
                       max_tokens=int(attrs["max_tokens"]), dtype=str(attrs["dtype"]),
                       description={k: v for k, v in attrs.items() if k not in FACTS},
                       unit_rows={kind: int(attrs[f"{kind}_unit_rows"]) for kind in KINDS})
        except (KeyError, TypeError, ValueError) as err:
            raise StoreError(f"group attributes that describe no group ({type(err).__name__}: {err})") from None


@dataclass
class TextFeatures:
    """Per-annotation text features. tokens[i, :lengths[i]] are the SOT..EOT post-ln_final outputs."""

    tokens: np.ndarray  # (n, L, width)
    lengths: np.ndarray  # (n,) int32
    token_ids: np.ndarray  # (n, L) int32
    pooled: np.ndarray  # (n, embed_dim): what encode_text returns
    n_truncated: int = 0

    def rows(self, start: int, stop: int) -> TextFeatures:
        return TextFeatures(self.tokens[start:stop], self.lengths[start:stop], self.token_ids[start:stop],
                            self.pooled[start:stop])


@dataclass
class UnitPlan:
    """One unit to write: its index, its ids in row order, and the first row. A forced re-encode also
    names the finished unit it replaces (released once this one is written) and its generation."""

    kind: str
    unit: int
    start: int
    ids: list[str]
    replaces: int | None = None
    generation: str | None = None


@dataclass
class Unit:
    """A unit as its marker records it: finished with `n` rows, or free (`n == 0`, released by --force)."""

    unit: int
    start: int
    n: int
    bad: dict[int, str] = field(default_factory=dict)  # row offset -> reason
    generation: str | None = None
    written: float = 0.0

    @classmethod
    def from_marker(cls, m: dict[str, Any]) -> Unit:
        return cls(int(m["unit"]), int(m["start"]), int(m["n"]), {int(k): str(v) for k, v in m["bad"].items()},
                   m.get("generation"), float(m.get("written", 0.0)))

    def marker(self) -> dict[str, Any]:
        out = {"unit": self.unit, "start": self.start, "n": self.n, "bad": self.bad, "written": self.written}
        return out | ({"generation": self.generation} if self.generation is not None else {})


def array_attrs(name: str) -> dict[str, Any]:
    """Attributes of an array that tell a plain xarray reader its coordinates (CF `coordinates`: the ids and
    the validity of the rows) and what a validity array means."""
    for kind, valid in VALID_ARRAYS.items():
        if name == valid:
            return {"description": VALID_HELP.format(dim=kind, name=valid)}
    if name == "image":
        return {"coordinates": "object_id object_valid"}
    if name in ("text_tokens", "text_length", "text_token_id", "text_pooled"):
        return {"coordinates": "text_valid"}
    return {}


def create_arrays(group: zarr.Group, spec: GroupSpec) -> None:
    """A new group's arrays, empty, from `spec`: chunked one unit along the rows, compressed and checksummed,
    with their fill values and attributes; and the `view` coordinate with its values."""
    units = spec.units()
    for name, (kind, row, dtype, dims, fill) in spec.arrays().items():
        group.create_array(name, shape=(0, *row), chunks=(units[kind], *row), dtype=dtype, dimension_names=dims,
                           fill_value=fill, attributes=array_attrs(name),
                           compressors=COMPRESSORS if dtype is not str else STRING_COMPRESSORS)
    create_views_array(group, spec.views_array())


def create_validity_array(group: zarr.Group, kind: str, n: int, unit_rows: int) -> zarr.Array:
    """The validity array of `kind` (see VALID_ARRAYS) for a group written before it existed: `n` rows."""
    name = VALID_ARRAYS[kind]
    arr = group.create_array(name, shape=(n,), chunks=(unit_rows,), dtype="bool", dimension_names=(kind,),
                             fill_value=False, compressors=COMPRESSORS, attributes=array_attrs(name))
    return arr.with_config(WRITE_CONFIG)


def create_views_array(group: zarr.Group, views: Any) -> None:
    """The `view` coordinate of a group: its view numbers, one chunk."""
    arr = group.create_array("view", shape=(len(views),), chunks=(max(1, len(views)),), dtype="int32",
                             dimension_names=("view",), fill_value=0, compressors=Crc32cCodec(),
                             attributes={"description": "ShapeNetSem view number of each position along view"})
    if len(views):
        arr.with_config(WRITE_CONFIG)[:] = views  # stored even when every view is 0


def check_group_key(key: str, quiet: bool = False) -> bool:
    """A group key is one non-empty path component, not starting with '_' or '.' (the store's own folders, '..'):
    never a path that leads elsewhere. `quiet`: say whether, never raise."""
    ok = isinstance(key, str) and bool(key) and not any(c in key for c in "/\\\0") and not key.startswith(("_", "."))
    if not ok and not quiet:
        raise BadInputError(f"encoder group {key!r}: a group key is one name: not empty, without '/' or '\\', not "
                            "starting with '_' or '.'")
    return ok


def unit_rows_for(row_bytes: int, target: int = CHUNK_BYTES) -> int:
    """Rows per unit: the smallest power of two whose chunk reaches `target` bytes."""
    if row_bytes < 1:
        raise StoreError(f"a store row of {row_bytes} bytes: the encoder's feature sizes must be positive")
    rows = 1
    while rows * row_bytes < target:
        rows *= 2
    return rows


def views_spec(views: Sequence[int]) -> str:
    """[6, 7, 8, 9, 0] -> '6-9,0': the `--views` text that selects these views in this order."""
    parts: list[str] = []
    run: list[int] = []
    for v in [int(x) for x in views] + [None]:
        if run and v is not None and v == run[-1] + 1:
            run.append(v)
            continue
        if run:
            parts.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
        run = [v] if v is not None else []
    return ",".join(parts)


def package_versions(*packages: str) -> dict[str, str]:
    """Installed versions, recorded in group attrs so a store says what wrote it."""
    versions = {}
    for package in packages:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "unknown"
    return versions
