"""Reading one encoder group: which rows are finished (their unit's marker exists), and their features,
each needed chunk decoded once. Readers never write, so a shared read-only store serves them.

The markers are the truth. A reader of a store whose root document holds the group's marker snapshot (written
when its last run finished, see `metadata`) takes the markers from it once one listing of the marker folder
shows the same units; a writer, or a reader of a group whose snapshot is missing or differs, reads them."""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import zarr

from snare_features.errors import BadInputError, ChunkError, MissingFeaturesError, SnareFeatError, StoreError
from snare_features.fileio import is_temp, lock_holder, parse_json
from snare_features.store.schema import (
    DTYPES,
    ID_ARRAYS,
    KINDS,
    LEGACY_SOURCE,
    VALID_ARRAYS,
    TextFeatures,
    Unit,
    views_spec,
)

if TYPE_CHECKING:
    from snare_features.store.feature_store import FeatureStore

# What a read raises that is not a chunk failing to decode (the disk, memory, our own errors): passed on as it is.
NOT_DECODING = (OSError, MemoryError, SnareFeatError)


class GroupReader:
    """One encoder's features as readers see them: only rows of finished units."""

    def __init__(self, store: FeatureStore, key: str) -> None:
        self.store = store
        self.key = key
        self.zgroup = store.open_zarr(key, mode="r+" if store.writable else "r")
        self.attrs: dict[str, Any] = dict(self.zgroup.attrs)
        self._units: dict[str, dict[int, Unit]] = {}
        self._chunk_layouts: dict[str, tuple[Any, list[tuple[int, ...]]]] = {}  # array -> (metadata, other axes)
        self._chunk_listing: dict[str, set[str]] = {}  # array -> its stored chunk keys, from one listing
        self._check_attrs()

    def _check_attrs(self) -> None:
        """The attributes readers rely on (sizes, views, units, dtype) are untrusted input: each must be what the
        arrays say, else a StoreError names it (a hand-edited `n_views` would fail training with a shape error)."""
        a, arrays = self.attrs, dict(self.zgroup.arrays())

        def bad(what: str) -> StoreError:
            return StoreError(f"{self.store.url}: group {self.key}: {what}; the group's attributes were edited or "
                              "damaged: restore them, or remove the group (snare-feat rm) and extract it again")

        facts = {}
        for name, least in (("n_views", 0), ("image_dim", 1), ("text_width", 1), ("embed_dim", 1), ("max_tokens", 1),
                            ("object_unit_rows", 1), ("text_unit_rows", 1)):
            value = a.get(name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise bad(f"attribute {name} is {value!r}, not a whole number >= {least}")
            facts[name] = value
        views = a.get("views")
        if not isinstance(views, list) or any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in views):
            raise bad(f"attribute views is {views!r}, not a list of view numbers")
        if len(views) != facts["n_views"]:
            raise bad(f"attribute n_views is {facts['n_views']}, but attribute views lists {len(views)} views")
        if a.get("dtype") not in DTYPES:
            raise bad(f"attribute dtype is {a.get('dtype')!r}, not one of {', '.join(DTYPES)}")
        n, w, m = facts["n_views"], facts["image_dim"], facts["max_tokens"]
        rows = {"object_id": (), "image": (n, w), "text": (), "text_tokens": (m, facts["text_width"]),
                "text_length": (), "text_token_id": (m,), "text_pooled": (facts["embed_dim"],)}
        rows |= {name: () for name in VALID_ARRAYS.values() if name in arrays}  # groups before them have none
        for name, shape in rows.items():
            arr = arrays.get(name)
            if arr is None:
                raise bad(f"it has no {name} array")
            kind = (arr.metadata.dimension_names or ("",))[0]
            if kind not in KINDS or tuple(arr.shape[1:]) != shape:
                raise bad(f"array {name} has shape {tuple(arr.shape)}, but the attributes (n_views, image_dim, "
                          f"text_width, embed_dim, max_tokens) say ({', '.join(('rows', *map(str, shape)))})")
            if arr.chunks[0] != facts[f"{kind}_unit_rows"]:
                raise bad(f"attribute {kind}_unit_rows is {facts[f'{kind}_unit_rows']}, but array {name} has "
                          f"{arr.chunks[0]} rows per chunk")
        for name in ("image", "text_tokens", "text_pooled"):
            if str(arrays[name].dtype) != a["dtype"]:
                raise bad(f"attribute dtype is {a['dtype']}, but array {name} holds {arrays[name].dtype}")
        if "view" in arrays and tuple(arrays["view"].shape) != (n,):
            raise bad(f"attribute n_views is {n}, but the view coordinate has {arrays['view'].shape[0]} entries")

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

    def _force_path(self) -> str:
        return f"{self.store.root}/_units/{self.key}/force.json"

    def units(self, kind: str, refresh: bool = False) -> dict[int, Unit]:
        """Units with a marker (finished or released) by index."""
        if refresh or kind not in self._units:
            fs, folder = self.store.fs, self._marker_dir(kind)
            try:  # one listing (an object store: one request per 1000 markers); a marker being written is not one
                paths = sorted(p for p in fs.ls(folder, detail=False)
                               if p.endswith(".json") and not is_temp(p.rsplit("/", 1)[-1]))
            except FileNotFoundError:
                paths = []
            snapped = None if refresh else self._snapshot_units(kind, paths)
            if snapped is not None:
                self._units[kind] = snapped
                return snapped
            units = {}
            for path, raw in (fs.cat(paths) if paths else {}).items():
                try:
                    unit = Unit.from_marker(parse_json(raw, path))
                except (KeyError, TypeError, ValueError, AttributeError, BadInputError) as err:
                    raise StoreError(f"{path}: not a valid completion marker ({err}); run `snare-feat verify`"
                                     ) from None
                units[unit.unit] = unit
            self._units[kind] = units
        return self._units[kind]

    def _snapshot_units(self, kind: str, paths: list[str]) -> dict[int, Unit] | None:
        """The units of the store's marker snapshot, when it has one for this group naming the same markers."""
        snap = self.store.units_snapshot(self.key)
        if snap is None or not isinstance(snap.get(kind), list):
            return None
        try:
            units = {u.unit: u for u in (Unit.from_marker(m) for m in snap[kind])}
        except (KeyError, TypeError, ValueError, AttributeError):
            return None
        on_disk = {p.rstrip("/").rsplit("/", 1)[1] for p in paths}
        return units if on_disk == {f"{u:07d}.json" for u in units} else None

    def live_units(self, kind: str, refresh: bool = False) -> list[Unit]:
        """Finished units that hold rows, oldest first (a later replacement wins a duplicate id)."""
        return sorted((u for u in self.units(kind, refresh).values() if u.n), key=lambda u: (u.written, u.unit))

    def pending_force(self) -> str | None:
        """The generation of an interrupted `--force` run, if one is waiting to be finished."""
        snap = self.store.units_snapshot(self.key)
        if snap is not None and "force" in snap:
            return None if snap["force"] is None else str(snap["force"])
        try:
            info = parse_json(self.store.fs.cat_file(self._force_path()), self._force_path())
        except (FileNotFoundError, BadInputError):
            return None
        return str(info["generation"]) if isinstance(info, dict) and "generation" in info else None

    def n_allocated(self, kind: str) -> int:
        return int(self._id_array(kind).shape[0])

    def n_units(self, kind: str) -> int:
        return -(-self.n_allocated(kind) // self.unit_rows(kind))

    def complete(self) -> bool:
        """Every allocated unit has its marker (no interrupted work left)."""
        return all(len(self.units(kind)) == self.n_units(kind) for kind in KINDS)

    def writer(self) -> str | None:
        """The live process writing this group now ("pid P on HOST since T"), if any."""
        return lock_holder(self.store.lock_path(self.key), self.store.fs)

    def resume_hint(self) -> str:
        """How to finish what an interrupted run left of this group: the command that writes it, again."""
        if self.attrs.get("source") == LEGACY_SOURCE:
            return f"rerun snare-feat import-legacy --name {self.key} --store {self.store.url} with the same files"
        return "rerun extract"

    def progress(self) -> str:
        """Finished rows and units per kind, for messages about an incomplete group."""
        return "; ".join(f"{len(self.rows(kind))} {kind} rows finished, {len(self.units(kind))} of "
                         f"{self.n_units(kind)} {kind} units" for kind in KINDS)

    # -- validity (for plain zarr / xarray readers) -----------------------------------------------
    def has_validity(self) -> bool:
        """Whether the group has the per-row validity arrays (groups written before them do not)."""
        names = set(self.zgroup.array_keys())
        return all(name in names for name in VALID_ARRAYS.values())

    def valid_mask(self, kind: str, refresh: bool = False) -> np.ndarray:
        """What the validity array must hold, from the markers: True for the good rows of finished units."""
        mask = np.zeros(self.n_allocated(kind), dtype=bool)
        for u in self.units(kind, refresh).values():
            mask[u.start:u.start + u.n] = True
            for offset in u.bad:
                mask[u.start + offset] = False
        return mask

    # -- chunks: a finished unit's rows are read from its chunks, never from fill values ----------------
    def row_arrays(self) -> dict[str, str]:
        """Array name -> the kind of its rows ('object' or 'text'); the `view` coordinate is not a row array."""
        out = {}
        for name, arr in self.zgroup.arrays():
            first = (arr.metadata.dimension_names or ("",))[0]
            if first in KINDS:
                out[name] = first
        return out

    def chunk_keys(self, name: str, unit: int) -> list[str]:
        """The store keys (below the store's root) of unit `unit`'s chunks of array `name` (one chunk along the
        rows; the other dimensions are whole in a chunk, but allow for more)."""
        layouts = self._chunk_layouts
        if name not in layouts:  # resizing changes the rows only: the key encoding and the other dimensions stay
            arr = self.array(name)
            layouts[name] = (arr.metadata, list(itertools.product(*(range(n) for n in arr.cdata_shape[1:]))))
        meta, rest = layouts[name]
        return [f"{self.key}/{name}/{meta.encode_chunk_key((unit, *r))}" for r in rest]

    def _stored_chunks(self, name: str) -> set[str]:
        """The chunk keys of array `name` that exist, from one listing (kept; a key not seen is looked up)."""
        listing = self._chunk_listing
        if name not in listing:
            root = f"{self.store.root}/"
            try:
                found = self.store.fs.find(f"{root}{self.key}/{name}")
            except FileNotFoundError:
                found = []
            listing[name] = {str(p).removeprefix(root) for p in found}
        return listing[name]

    def fill_only(self, name: str, unit: Unit) -> bool:
        """Whether unit `unit` holds nothing but the fill value in array `name`, so that Zarr may have stored no
        chunk for it (snare-feat writes every chunk since the chunk checks; groups written before stored none
        for such a unit): the images and validity of a unit whose rows are all bad (--skip-bad), the token
        arrays of a pooled-only SNARE-release import. Every other absent chunk of a finished unit is a hole."""
        if name in ("image", VALID_ARRAYS["object"]):
            return unit.n > 0 and len(unit.bad) >= unit.n
        if name in ("text_tokens", "text_token_id", "text_length"):
            return self.attrs.get("text_tokens") is False and self.max_tokens == 1 and self.text_width == 1
        return False

    def _check_stored(self, name: str, kind: str, unit: Unit) -> None:
        """A ChunkError unless every chunk of the finished unit exists (or may be absent: `fill_only`)."""
        stored = self._stored_chunks(name)
        for chunk in self.chunk_keys(name, unit.unit):
            if chunk in stored or self.store.fs.exists(f"{self.store.root}/{chunk}"):
                stored.add(chunk)
                continue
            if not self.fill_only(name, unit):
                raise ChunkError(self.store.url, self.key, name, kind, unit.unit, chunk,
                                 "is missing, so the unit's finished rows cannot be read (deleted, or never copied)")

    def read_block(self, name: str, kind: str, lo: int, hi: int, tail: tuple[slice, ...] = (),
                   finished: dict[int, Unit] | None = None) -> np.ndarray:
        """Rows lo:hi of array `name`: every finished unit among them must have its chunks (a ChunkError names a
        missing one, never fill values), and a chunk that cannot be decoded is a ChunkError naming it."""
        size = self.unit_rows(kind)
        if finished is None:
            finished = {u.unit: u for u in self.live_units(kind)}
        touched = range(lo // size, -(-hi // size)) if hi > lo else range(0)
        for u in touched:
            if u in finished:
                self._check_stored(name, kind, finished[u])
        arr = self.array(name)
        try:
            return arr[(slice(lo, hi), *tail)]
        except NOT_DECODING:
            raise
        except Exception as err:  # noqa: BLE001 (numcodecs and zarr raise RuntimeError, ValueError, ...)
            first = err
        for u in touched:  # which chunk: read unit by unit
            try:
                arr[(slice(max(lo, u * size), min(hi, (u + 1) * size)), *tail)]
            except NOT_DECODING:
                raise
            except Exception as err:  # noqa: BLE001
                raise self._damaged(name, kind, u, err) from None
        raise self._damaged(name, kind, touched[0] if touched else 0, first) from None

    def _damaged(self, name: str, kind: str, unit: int, err: BaseException) -> ChunkError:
        keys = self.chunk_keys(name, unit)
        return ChunkError(self.store.url, self.key, name, kind, unit, keys[0] if len(keys) == 1 else f"{keys[0]} ...",
                          f"cannot be decoded ({type(err).__name__}: {err}): the file is damaged (truncated?)")

    def unit_blocks(self) -> Iterator[tuple[str, str, Unit, np.ndarray | ChunkError]]:
        """(array, kind, unit, its rows or the ChunkError that reading them gave) for every finished unit of every
        row array: each chunk decoded once (what `verify` inspects)."""
        for name, kind in self.row_arrays().items():
            finished = {u.unit: u for u in self.live_units(kind)}
            size = self.unit_rows(kind)
            for u in sorted(finished):
                try:
                    block = self.read_block(name, kind, u * size, u * size + finished[u].n, finished=finished)
                except ChunkError as err:
                    yield name, kind, finished[u], err
                    continue
                yield name, kind, finished[u], block

    def chunk_problems(self, decode: bool = True) -> Iterator[ChunkError]:
        """Every missing (or, with `decode`, undecodable) chunk of every finished unit of every row array, and
        of the `view` coordinate: what `verify` and `copy` check, and `open_dataset` before it gives rows."""
        if decode:
            yield from (got for _, _, _, got in self.unit_blocks() if isinstance(got, ChunkError))
        else:
            for name, kind in self.row_arrays().items():
                for u in self.live_units(kind):
                    try:
                        self._check_stored(name, kind, u)
                    except ChunkError as err:
                        yield err
        problem = self.view_problem(decode)
        if problem is not None:
            yield problem

    def view_problem(self, decode: bool = True) -> ChunkError | None:
        """The `view` coordinate's one chunk is missing (unless every view is 0, the fill value) or damaged."""
        if "view" not in set(self.zgroup.array_keys()):
            return None
        arr = self.array("view")
        if not arr.shape[0]:
            return None
        chunk = f"{self.key}/view/{arr.metadata.encode_chunk_key((0,))}"
        if not self.store.fs.exists(f"{self.store.root}/{chunk}") and any(int(v) for v in self.attrs["views"]):
            return ChunkError(self.store.url, self.key, "view", "", 0, chunk, "is missing (the view numbers)")
        if decode:
            try:
                arr[:]
            except NOT_DECODING:
                raise
            except Exception as err:  # noqa: BLE001
                return ChunkError(self.store.url, self.key, "view", "", 0, chunk,
                                  f"cannot be decoded ({type(err).__name__}: {err}): the file is damaged")
        return None

    def check_unit(self, kind: str, unit: Unit) -> None:
        """Every array's chunks of one finished unit exist and decode (a ChunkError otherwise): `copy` checks
        each unit so before it marks the destination's copy finished."""
        size, finished = self.unit_rows(kind), {unit.unit: unit}
        for name, of in self.row_arrays().items():
            if of == kind:
                self.read_block(name, kind, unit.unit * size, (unit.unit + 1) * size, finished=finished)

    # -- index ----------------------------------------------------------------------------------
    def _id_array(self, kind: str) -> zarr.Array:
        return self.array(ID_ARRAYS[kind])

    def read_ids(self, kind: str) -> np.ndarray:
        """Every allocated row's id (those of finished units checked to be stored)."""
        return self.read_block(ID_ARRAYS[kind], kind, 0, self.n_allocated(kind))

    def rows(self, kind: str, refresh: bool = False) -> dict[str, int]:
        """id -> row of every complete, good row."""
        units = self.live_units(kind, refresh)
        if not units:
            return {}
        ids = self.read_ids(kind)
        index: dict[str, int] = {}
        for u in units:
            for offset in range(u.n):
                if offset not in u.bad:
                    index[str(ids[u.start + offset])] = u.start + offset
        return index

    def bad(self, kind: str = "object") -> dict[str, str]:
        """id -> reason for rows recorded as bad (`--skip-bad`)."""
        units = self.units(kind)
        if not any(u.bad for u in units.values()):
            return {}
        ids = self.read_ids(kind)
        return {str(ids[u.start + off]): reason for u in units.values() for off, reason in u.bad.items()}

    def object_ids(self) -> list[str]:
        return list(self.rows("object"))

    def texts(self) -> list[str]:
        return list(self.rows("text"))

    def extract_hint(self, annotations: str = "FILE", screenshots: bool = True) -> str:
        """The command that adds missing rows to this very group: every option that enters its identity."""
        a = self.attrs
        if a.get("source") == LEGACY_SOURCE:
            return f"re-import them with `snare-feat import-legacy --name {self.key} --store {self.store.url}`"
        views = f" --views {views_spec(a['views'])}" if a.get("views") else ""
        source = "--screenshots DIR " if screenshots else ""
        model, pretrained = a.get("model_path") or a.get("model"), a.get("pretrained_path") or a.get("pretrained")
        hint = (f"add them with `snare-feat extract {source}--annotations {annotations} --model {model} "
                f"--pretrained {pretrained} --precision {a.get('precision')}{views} --dtype {a.get('dtype')} "
                f"--store {self.store.url}`")
        if a.get("model_config") is not None:  # the group records its encoder: --encoder takes the rest from it
            hint += (f" (or `snare-feat extract --encoder {self.key} {source}--annotations {annotations} "
                     f"--store {self.store.url}`)")
        return hint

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
        finished = {u.unit: u for u in self.live_units(kind)}
        for chunk in np.unique(chunk_of):
            sel = np.nonzero(chunk_of == chunk)[0]
            lo, hi = sorted_rows[sel[0]], sorted_rows[sel[-1]] + 1
            block = self.read_block(name, kind, int(lo), int(hi), tail, finished)
            out[order[sel]] = block[sorted_rows[sel] - lo]
        return out

    def _lookup(self, kind: str, ids: Sequence[str]) -> np.ndarray:
        index = self.rows(kind)
        missing = [i for i in dict.fromkeys(ids) if i not in index]
        if missing:
            bad = self.bad(kind)
            why = f" ({len([m for m in missing if m in bad])} recorded as bad images)" if bad else ""
            raise MissingFeaturesError(kind if kind == "object" else "annotation", missing,
                                       f"Group {self.key} of {self.store.url}{why}; "
                                       f"{self.extract_hint(screenshots=kind == 'object')}.")
        return np.fromiter((index[i] for i in ids), dtype=np.int64, count=len(ids))

    def read_images(self, ids: Sequence[str]) -> np.ndarray:
        """(n, n_views, image_dim) in the stored dtype."""
        return self._gather("image", self._lookup("object", ids), "object")

    def checked_lengths(self, stored: np.ndarray, texts: Sequence[str]) -> np.ndarray:
        """Token counts as stored, each within 0..max_tokens, as int32. Stored values are untrusted like the
        attributes: a count past the stored tokens made readers pack a neighbour's tokens into a text."""
        bad = (stored < 0) | (stored > self.max_tokens)
        if bad.any():
            i = int(np.argmax(bad))
            raise StoreError(f"{self.store.url}: group {self.key}: text {texts[i]!r} has a stored token count of "
                             f"{stored[i]}, outside 0..{self.max_tokens} (max_tokens); the group's data were edited "
                             "or damaged: remove the group (snare-feat rm) and extract it again")
        return stored.astype(np.int32)

    def read_texts(self, texts: Sequence[str]) -> TextFeatures:
        """TextFeatures for the given annotations, tokens cut to the longest of them."""
        rows = self._lookup("text", texts)
        lengths = self.checked_lengths(self._gather("text_length", rows, "text"), texts)
        cut = int(lengths.max()) if len(lengths) else 1
        return TextFeatures(
            tokens=self._gather("text_tokens", rows, "text", trim=cut),
            lengths=lengths,
            token_ids=self._gather("text_token_id", rows, "text", trim=cut).astype(np.int32),
            pooled=self._gather("text_pooled", rows, "text"),
        )
