"""The feature store: one Zarr v3 group per encoder identity, filled in chunk-aligned units.

Layout of `features.zarr/`:
  <key>/                 encoder group; attrs hold the identity and human-readable metadata
    object_id, image                       (object,) str; (object, view, feature)
    text, text_tokens, text_length,        (text,) str; (text, token, width); (text,)
    text_token_id, text_pooled             (text, token); (text, embed)
  _units/<key>/<kind>/<unit>.json          completion marker, written after the unit's data
  _locks/<key>.lock                        held by the one process that plans and writes a group

Rows come in units of `unit_rows` (= the chunk length), so writers of different units never touch
the same chunk. A row is visible to readers only once its unit's marker exists.
"""

from __future__ import annotations

import json
import os
import socket
import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import fsspec
import numpy as np
import zarr
from zarr.codecs import BloscCodec

from snare_features.errors import MissingFeaturesError, StoreError

DEFAULT_STORE = "cache/features.zarr"
CHUNK_BYTES = 1 << 20  # training reads decode whole chunks: >= 1 MiB each
KINDS = ("object", "text")
_COMPRESSOR = BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")


def package_versions(*packages: str) -> dict[str, str]:
    """Installed versions, recorded in group attrs so a store says what wrote it."""
    versions = {}
    for package in packages:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "unknown"
    return versions


def unit_rows_for(row_bytes: int, target: int = CHUNK_BYTES) -> int:
    """Rows per unit: the smallest power of two whose chunk reaches `target` bytes."""
    rows = 1
    while rows * row_bytes < target:
        rows *= 2
    return rows


@dataclass
class UnitPlan:
    """One unit to (re)write: its index, its ids in row order, and the first row."""

    kind: str
    unit: int
    start: int
    ids: list[str]


@dataclass
class Unit:
    """A completed unit as its marker records it."""

    unit: int
    start: int
    n: int
    bad: dict[int, str] = field(default_factory=dict)  # row offset -> reason


class EncoderGroup:
    """One encoder's features. Readers see only completed units; writers go through plans."""

    def __init__(self, store: FeatureStore, key: str) -> None:
        self.store = store
        self.key = key
        self.zgroup = zarr.open_group(store.zarr_store, path=key, mode="r+" if store.writable else "r")
        self.attrs: dict[str, Any] = dict(self.zgroup.attrs)
        self._units: dict[str, dict[int, Unit]] = {}

    # -- shape facts ----------------------------------------------------------------------------
    @property
    def n_views(self) -> int:
        return int(self.attrs["n_views"])

    @property
    def image_dim(self) -> int:
        return int(self.attrs["image_dim"])

    @property
    def text_width(self) -> int:
        return int(self.attrs["text_width"])

    @property
    def embed_dim(self) -> int:
        return int(self.attrs["embed_dim"])

    @property
    def max_tokens(self) -> int:
        return int(self.attrs["max_tokens"])

    def unit_rows(self, kind: str) -> int:
        return int(self.attrs[f"{kind}_unit_rows"])

    def array(self, name: str) -> zarr.Array:
        return self.zgroup[name]

    # -- completion markers ---------------------------------------------------------------------
    def _marker_dir(self, kind: str) -> str:
        return f"{self.store.root}/_units/{self.key}/{kind}"

    def units(self, kind: str, refresh: bool = False) -> dict[int, Unit]:
        """Completed units by index (read from their markers)."""
        if refresh or kind not in self._units:
            fs, folder = self.store.fs, self._marker_dir(kind)
            paths = fs.glob(f"{folder}/*.json") if fs.exists(folder) else []
            units = {}
            for raw in (fs.cat(paths) if paths else {}).values():
                m = json.loads(raw)
                units[m["unit"]] = Unit(m["unit"], m["start"], m["n"], {int(k): v for k, v in m["bad"].items()})
            self._units[kind] = units
        return self._units[kind]

    def write_marker(self, kind: str, plan: UnitPlan, bad: dict[int, str]) -> None:
        marker = {"unit": plan.unit, "start": plan.start, "n": len(plan.ids), "bad": bad, "written": time.time()}
        self.store.atomic_write(f"{self._marker_dir(kind)}/{plan.unit:07d}.json", json.dumps(marker).encode())
        self._units.setdefault(kind, {})[plan.unit] = Unit(plan.unit, plan.start, len(plan.ids), bad)

    def remove_marker(self, kind: str, unit: int) -> None:
        path = f"{self._marker_dir(kind)}/{unit:07d}.json"
        if self.store.fs.exists(path):
            self.store.fs.rm(path)
        self._units.get(kind, {}).pop(unit, None)

    # -- index ----------------------------------------------------------------------------------
    def _id_array(self, kind: str) -> zarr.Array:
        return self.array("object_id" if kind == "object" else "text")

    def rows(self, kind: str, refresh: bool = False) -> dict[str, int]:
        """id -> row of every complete, good row."""
        units = self.units(kind, refresh)
        if not units:
            return {}
        ids = self._id_array(kind)[:]
        index: dict[str, int] = {}
        for u in units.values():
            for offset in range(u.n):
                if offset not in u.bad:
                    index[str(ids[u.start + offset])] = u.start + offset
        return index

    def bad(self, kind: str = "object") -> dict[str, str]:
        """id -> reason for rows recorded as bad (`--skip-bad`)."""
        units = self.units(kind)
        if not any(u.bad for u in units.values()):
            return {}
        ids = self._id_array(kind)[:]
        return {str(ids[u.start + off]): reason for u in units.values() for off, reason in u.bad.items()}

    def object_ids(self) -> list[str]:
        return list(self.rows("object"))

    def texts(self) -> list[str]:
        return list(self.rows("text"))

    def n_allocated(self, kind: str) -> int:
        return int(self._id_array(kind).shape[0])

    def complete(self) -> bool:
        """Every allocated unit has its marker (no interrupted work left)."""
        for kind in KINDS:
            n_units = -(-self.n_allocated(kind) // self.unit_rows(kind))
            if len(self.units(kind)) != n_units:
                return False
        return True

    # -- reads ----------------------------------------------------------------------------------
    def _gather(self, name: str, rows: np.ndarray, kind: str, trim: int | None = None) -> np.ndarray:
        """Rows of an array, reading each needed chunk once (per-row reads would decode whole chunks)."""
        arr = self.array(name)
        unit = self.unit_rows(kind)
        tail = (slice(0, trim),) if trim is not None else ()
        out = np.empty((len(rows), *arr.shape[1:]) if trim is None else (len(rows), trim, *arr.shape[2:]),
                       dtype=arr.dtype)
        order = np.argsort(rows, kind="stable")
        sorted_rows = rows[order]
        chunk_of = sorted_rows // unit
        for chunk in np.unique(chunk_of):
            sel = np.nonzero(chunk_of == chunk)[0]
            lo, hi = sorted_rows[sel[0]], sorted_rows[sel[-1]] + 1
            block = arr[(slice(int(lo), int(hi)), *tail)]
            out[order[sel]] = block[sorted_rows[sel] - lo]
        return out

    def _lookup(self, kind: str, ids: Sequence[str]) -> np.ndarray:
        index = self.rows(kind)
        missing = [i for i in dict.fromkeys(ids) if i not in index]
        if missing:
            what = "--screenshots/--views-dir DIR --annotations FILE" if kind == "object" else "--annotations FILE"
            bad = self.bad(kind)
            why = f" ({len([m for m in missing if m in bad])} recorded as bad images)" if bad else ""
            raise MissingFeaturesError(
                kind if kind == "object" else "annotation", missing,
                f"Group {self.key} of {self.store.url}{why}; add them with `snare-feat extract {what} "
                f"--model {self.attrs.get('model')} --pretrained {self.attrs.get('pretrained')} "
                f"--store {self.store.url}`.",
            )
        return np.fromiter((index[i] for i in ids), dtype=np.int64, count=len(ids))

    def read_images(self, ids: Sequence[str]) -> np.ndarray:
        """(n, n_views, image_dim) in the stored dtype."""
        return self._gather("image", self._lookup("object", ids), "object")

    def read_texts(self, texts: Sequence[str]):
        """TextFeatures for the given annotations, tokens cut to the longest of them."""
        from snare_features.encoders import TextFeatures

        rows = self._lookup("text", texts)
        lengths = self._gather("text_length", rows, "text").astype(np.int32)
        cut = int(lengths.max()) if len(lengths) else 1
        return TextFeatures(
            tokens=self._gather("text_tokens", rows, "text", trim=cut),
            lengths=lengths,
            token_ids=self._gather("text_token_id", rows, "text", trim=cut).astype(np.int32),
            pooled=self._gather("text_pooled", rows, "text"),
        )

    # -- planning and writes ----------------------------------------------------------------------
    def plan(self, kind: str, ids: Sequence[str], force: bool = False) -> tuple[list[UnitPlan], int]:
        """Units to write so that every id in `ids` ends complete; and how many ids are already done.

        Done rows are kept (and skipped) unless `force`; forced units are rewritten in place. Units an
        interrupted run allocated but never finished are reused first, then new units are appended.
        Only the process holding the group lock may call this."""
        units = self.units(kind, refresh=True)
        size = self.unit_rows(kind)
        id_arr = self._id_array(kind)
        stored = id_arr[:] if id_arr.shape[0] else np.array([], dtype=str)
        done_rows = {str(stored[u.start + o]): u.unit for u in units.values() for o in range(u.n)}
        wanted = list(dict.fromkeys(ids))
        plans: list[UnitPlan] = []
        if force:
            for unit in sorted({done_rows[i] for i in wanted if i in done_rows}):
                u = units[unit]
                self.remove_marker(kind, unit)
                plans.append(UnitPlan(kind, unit, u.start, [str(x) for x in stored[u.start:u.start + u.n]]))
        todo = [i for i in wanted if i not in done_rows]
        n_skipped = 0 if force else len(wanted) - len(todo)
        free = [u for u in range(-(-len(stored) // size)) if u not in units]
        next_unit = -(-len(stored) // size)
        new_rows = 0
        while todo:
            if free:
                unit = free.pop(0)
            else:
                unit, next_unit = next_unit, next_unit + 1
                new_rows += size
            chunk, todo = todo[:size], todo[size:]
            plans.append(UnitPlan(kind, unit, unit * size, chunk))
        if new_rows:
            self._resize(kind, len(stored) + new_rows)
            id_arr = self._id_array(kind)  # a resized array must be reopened to see its new shape
        for p in plans:
            if not force or p.ids != [str(x) for x in stored[p.start:p.start + len(p.ids)]]:
                block = np.full(size, "", dtype=object)
                block[: len(p.ids)] = p.ids
                id_arr[p.start:p.start + size] = block.astype(str)
        return plans, n_skipped

    def _resize(self, kind: str, n: int) -> None:
        names = ("object_id", "image") if kind == "object" else (
            "text", "text_tokens", "text_length", "text_token_id", "text_pooled")
        for name in names:
            arr = self.array(name)
            arr.resize((n, *arr.shape[1:]))

    def write_objects(self, plan: UnitPlan, image: np.ndarray, bad: dict[int, str]) -> None:
        """Write a unit's image rows (bad rows as NaN), then its marker."""
        size = self.unit_rows("object")
        arr = self.array("image")
        block = np.full((size, *arr.shape[1:]), np.nan, dtype=arr.dtype)
        good = np.setdiff1d(np.arange(len(image)), list(bad))
        block[good] = _checked_cast(image[good], arr.dtype, self.key)
        arr[plan.start:plan.start + size] = block
        self.write_marker("object", plan, bad)

    def write_texts(self, plan: UnitPlan, feats) -> None:
        """Write a unit's text rows (tokens padded with zeros to max_tokens), then its marker."""
        size, n, cut = self.unit_rows("text"), len(plan.ids), feats.tokens.shape[1]
        tokens = np.zeros((size, self.max_tokens, self.text_width), dtype=self.array("text_tokens").dtype)
        tokens[:n, :cut] = _checked_cast(feats.tokens, tokens.dtype, self.key)
        token_ids = np.zeros((size, self.max_tokens), dtype=np.int32)
        token_ids[:n, :cut] = feats.token_ids
        lengths = np.zeros(size, dtype=np.int32)
        lengths[:n] = feats.lengths
        pooled = np.full((size, self.embed_dim), np.nan, dtype=self.array("text_pooled").dtype)
        pooled[:n] = _checked_cast(feats.pooled, pooled.dtype, self.key)
        region = slice(plan.start, plan.start + size)
        self.array("text_tokens")[region] = tokens
        self.array("text_token_id")[region] = token_ids
        self.array("text_length")[region] = lengths
        self.array("text_pooled")[region] = pooled
        self.write_marker("text", plan, {})


def _checked_cast(values: np.ndarray, dtype: np.dtype, key: str) -> np.ndarray:
    out = values.astype(dtype)
    if not np.isfinite(out).all():
        raise StoreError(f"group {key}: encoder output is not finite in the store dtype {dtype} (overflow?)")
    return out


class FeatureStore:
    """A Zarr v3 hierarchy of encoder groups at a local path or any fsspec URL."""

    def __init__(self, url: str | Path = DEFAULT_STORE, writable: bool = False, **storage_options: Any) -> None:
        self.url = str(url)
        self.writable = writable
        self.fs, self.root = fsspec.core.url_to_fs(self.url, **storage_options)
        self.root = self.root.rstrip("/")
        if isinstance(self.fs, fsspec.implementations.local.LocalFileSystem):
            self.zarr_store = zarr.storage.LocalStore(self.root, read_only=not writable)
        else:
            self.zarr_store = zarr.storage.FsspecStore.from_url(
                self.url, storage_options=storage_options or None, read_only=not writable)
        if not writable and not self.exists():
            raise StoreError(f"{self.url}: no feature store here (run `snare-feat extract --store {self.url}` first)")

    def exists(self) -> bool:
        return self.fs.exists(f"{self.root}/zarr.json")

    def keys(self) -> list[str]:
        if not self.exists():
            return []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # _units/ and _locks/ are ours, not Zarr nodes
            root = zarr.open_group(self.zarr_store, mode="r")
            return sorted(k for k in root.group_keys() if not k.startswith("_"))

    def group(self, key: str | None = None) -> EncoderGroup:
        """The named encoder group; with no key, the only one (else a clear error listing them)."""
        keys = self.keys()
        if key is None:
            if len(keys) != 1:
                listing = ", ".join(keys) if keys else "none"
                raise StoreError(f"{self.url}: holds {len(keys)} encoder groups ({listing}); pass --encoder KEY")
            key = keys[0]
        if key not in keys:
            raise StoreError(f"{self.url}: no encoder group {key!r} (groups: {', '.join(keys) or 'none'})")
        return EncoderGroup(self, key)

    def create_group(self, key: str, attrs: dict[str, Any], object_row: tuple[int, ...], text_row: tuple[int, ...],
                     dtype: str, unit_rows: dict[str, int]) -> EncoderGroup:
        """Create the group and its empty arrays, or open it if it exists with the same identity."""
        root = zarr.open_group(self.zarr_store, mode="a", attributes={"snare_feat_store": 1})
        if key in self.keys():
            return EncoderGroup(self, key)
        group = root.create_group(key, attributes=attrs)
        n_views, dim = object_row
        max_tokens, width, embed = text_row
        ou, tu = unit_rows["object"], unit_rows["text"]

        def make(name: str, shape: tuple[int, ...], chunks: tuple[int, ...], dt: Any, dims: tuple[str, ...],
                 fill: Any) -> None:
            group.create_array(name, shape=shape, chunks=chunks, dtype=dt, dimension_names=dims,
                               compressors=_COMPRESSOR if dt is not str else "auto", fill_value=fill)

        make("object_id", (0,), (ou,), str, ("object",), "")
        make("image", (0, n_views, dim), (ou, n_views, dim), dtype, ("object", "view", "feature"), np.nan)
        make("text", (0,), (tu,), str, ("text",), "")
        make("text_tokens", (0, max_tokens, width), (tu, max_tokens, width), dtype, ("text", "token", "width"), 0)
        make("text_length", (0,), (tu,), "int32", ("text",), 0)
        make("text_token_id", (0, max_tokens), (tu, max_tokens), "int32", ("text", "token"), 0)
        make("text_pooled", (0, embed), (tu, embed), dtype, ("text", "embed"), np.nan)
        return EncoderGroup(self, key)

    def atomic_write(self, path: str, data: bytes) -> None:
        """Write a small file so that readers see either nothing or all of it."""
        self.fs.makedirs(path.rsplit("/", 1)[0], exist_ok=True)
        if isinstance(self.fs, fsspec.implementations.local.LocalFileSystem):
            tmp = f"{path}.tmp-{os.getpid()}"
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        else:  # object stores put whole objects atomically
            self.fs.pipe_file(path, data)

    @contextmanager
    def lock(self, key: str) -> Iterator[None]:
        """Exclusive right to plan and write one group. A lock left by a killed process on this host
        is taken over; a live one is a clear error naming its owner."""
        path = f"{self.root}/_locks/{key}.lock"
        self.fs.makedirs(path.rsplit("/", 1)[0], exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        for _ in range(2):
            try:
                with self.fs.open(path, "xb") as f:
                    f.write(json.dumps(me).encode())
                break
            except FileExistsError:
                owner = _read_json(self.fs, path)
                if owner and _alive(owner):
                    raise StoreError(
                        f"{self.url}: encoder group {key} is being written by pid {owner['pid']} on "
                        f"{owner['host']} since {owner['since']}; wait for it to finish (or, if that process "
                        f"is gone, delete {path})"
                    ) from None
                self.fs.rm(path)  # stale: its owner died (kill -9); take it over
        else:
            raise StoreError(f"{self.url}: could not take the lock {path}")
        try:
            yield
        finally:
            if (_read_json(self.fs, path) or {}).get("pid") == me["pid"]:
                self.fs.rm(path)


def _read_json(fs: fsspec.AbstractFileSystem, path: str) -> dict[str, Any] | None:
    try:
        return json.loads(fs.cat_file(path))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _alive(owner: dict[str, Any]) -> bool:
    """Whether a lock owner still runs. Owners on other hosts are assumed alive."""
    if owner.get("host") != socket.gethostname():
        return True
    try:
        os.kill(int(owner["pid"]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
