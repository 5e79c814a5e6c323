"""Writing one encoder group: plan units under the group lock, write a unit's rows, then its marker.

`--force` never rewrites a finished unit in place: each replacement goes to a free unit, and the old
unit is released (its marker replaced by a free marker, `n = 0`) only after the replacement's marker is
written. An interrupted forced run therefore leaves every row readable (old or new), and the same
command finishes it: units already written by that forced run (its generation, in force.json) are not
redone.

Validity (`object_valid`, `text_valid`, for plain zarr / xarray readers) follows the markers: a unit's rows
are marked valid as the last part of its data, just before its marker; a planned unit's rows are marked
invalid before its ids are written, and a released unit's before its free marker (so, after --force, the old
rows turn invalid only once their replacement's marker exists). Each unit is one chunk of each validity array,
so workers writing different units never touch the same chunk.

The first plan of a writer drops the store's consolidated metadata and this group's marker snapshot before it
changes anything, and writes the consolidated metadata again once the arrays have their new shapes
(`metadata`); the lock's release writes both when the run has finished.

This is the one writer of the store: extraction's jobs (`plan`, `write_objects`, `write_texts`), the photo cache
and import-legacy (`add_objects`, `add_texts`: plan and write in one call) and copy between stores
(`begin_changes`, `grow`, `copy_unit`: a unit's chunks as bytes, in the same order) all write through it.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import zarr

from snare_features.errors import BadInputError, StoreError
from snare_features.fileio import parse_json
from snare_features.store import metadata
from snare_features.store.reader import GroupReader
from snare_features.store.schema import (
    EXTRACTIONS,
    KINDS,
    MAX_EXTRACTIONS,
    VALID_ARRAYS,
    WRITE_CONFIG,
    TextFeatures,
    Unit,
    UnitPlan,
    array_attrs,
    create_validity_array,
    create_views_array,
)

FORCE, RETRY_BAD = "force", "retry-bad"  # what a pending replacement run (force.json) re-encodes


class GroupWriter(GroupReader):
    """A group opened for writing; only the process holding the group lock plans and writes."""

    _changing = False  # this writer has dropped the consolidated metadata (its first plan)

    def array(self, name: str) -> zarr.Array:
        """An array to write: every chunk is stored, even one of fill values only, so that a finished unit's
        missing chunk is always a hole (a reader's ChunkError), never a chunk Zarr chose not to store."""
        return super().array(name).with_config(WRITE_CONFIG)

    # -- validity ----------------------------------------------------------------------------------
    def _put_valid(self, kind: str, start: int, valid: np.ndarray | None) -> None:
        """Mark one unit's rows valid where `valid` is True (None: all invalid). Groups written before the
        validity arrays existed have none until a plan adds them (`ensure_validity`)."""
        name = VALID_ARRAYS[kind]
        if name not in self._array_names():
            return
        size = self.unit_rows(kind)
        block = np.zeros(size, dtype=bool)
        if valid is not None:
            block[: len(valid)] = valid
        self.array(name)[start:start + size] = block

    def _array_names(self) -> set[str]:
        if getattr(self, "_names", None) is None:
            self._names = set(self.zgroup.array_keys())
        return self._names

    def ensure_validity(self) -> bool:
        """Add what a group written before them lacks: the validity arrays (filled from the markers), the
        `view` coordinate and the arrays' `coordinates` attributes. Returns whether anything was added."""
        names = self._array_names()
        added = False
        for kind in KINDS:
            if VALID_ARRAYS[kind] in names:
                continue
            n = self.n_allocated(kind)
            arr = create_validity_array(self.zgroup, kind, n, self.unit_rows(kind))
            if n:
                arr[:] = self.valid_mask(kind, refresh=True)
            added = True
        if "view" not in names:
            create_views_array(self.zgroup, np.asarray(self.attrs.get("views") or [], dtype=np.int32))
            added = True
        if added:
            for name in names:
                want = array_attrs(name)
                if want and any(self.array(name).attrs.get(k) != v for k, v in want.items()):
                    self.array(name).attrs.update(want)
            self._names = None
        return added

    def begin_changes(self) -> None:
        """Before the first change: readers may no longer trust the consolidated metadata or this group's
        snapshot (a kill from here on leaves them reading the markers). `plan` calls it; so does a copy."""
        if not self._changing:
            metadata.drop(self.store, self.key)
            self._changing = True

    # -- markers ------------------------------------------------------------------------------------
    def _put_marker(self, kind: str, unit: Unit) -> None:
        path = f"{self._marker_dir(kind)}/{unit.unit:07d}.json"
        self.store.atomic_write(path, json.dumps(unit.marker()).encode())
        self._units.setdefault(kind, {})[unit.unit] = unit

    def write_marker(self, kind: str, plan: UnitPlan, bad: dict[int, str]) -> None:
        """Mark the unit finished; a replacement then releases the unit it replaces."""
        self._put_marker(kind, Unit(plan.unit, plan.start, len(plan.ids), bad, plan.generation, time.time()))
        if plan.replaces is not None:
            self.free_unit(kind, plan.replaces)

    def free_unit(self, kind: str, unit: int) -> None:
        """Release a unit (replaced, or left unfinished and not needed): readers skip it, a plan reuses it.
        Its rows turn invalid first, then its marker says it is free."""
        start = unit * self.unit_rows(kind)
        self._put_valid(kind, start, None)
        self._put_marker(kind, Unit(unit, start, 0, {}, None, time.time()))

    def force_generation(self, mode: str = "force") -> str:
        """The generation of the replacement run under way (`--force`, or `--retry-bad`: its `mode`), started now
        if none is."""
        current = self.pending_force()
        if current is None:
            current = uuid.uuid4().hex[:12]
            self.store.atomic_write(self._force_path(), json.dumps(
                {"generation": current, "started": time.time(), "mode": mode}).encode())
        return current

    def _force_mode(self) -> str:
        """What the pending replacement run is: `force` (also a force.json written before modes were recorded)
        or `retry-bad`."""
        try:
            info = parse_json(self.store.fs.cat_file(self._force_path()), self._force_path())
        except (FileNotFoundError, BadInputError):
            return FORCE
        return RETRY_BAD if isinstance(info, dict) and info.get("mode") == RETRY_BAD else FORCE

    def finish_force(self) -> None:
        if self.store.fs.exists(self._force_path()):
            self.store.fs.rm(self._force_path())

    def record_extraction(self, devices: Mapping[str, Mapping[str, int]]) -> None:
        """Append this run's devices (device -> objects and texts it encoded) to the group's `extractions`
        attribute, which `info` shows: which GPU or CPU computed the features. Keeps the newest runs only; an
        unreadable earlier value (attributes are untrusted) is replaced, not extended."""
        past = self.zgroup.attrs.get(EXTRACTIONS)
        past = past if isinstance(past, list) else []
        entry = {"finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "devices": {str(d): {k: int(v) for k, v in c.items()} for d, c in devices.items()}}
        self.zgroup.attrs[EXTRACTIONS] = [*past[-(MAX_EXTRACTIONS - 1):], entry]
        self.attrs = dict(self.zgroup.attrs)

    # -- planning ----------------------------------------------------------------------------------
    def plan(self, kind: str, ids: Sequence[str], force: bool = False, retry_bad: bool = False
             ) -> tuple[list[UnitPlan], int]:
        """Units to write so that every id in `ids` ends complete; and how many ids are already done.

        Done rows are kept (and skipped) unless `force`; `retry_bad` re-encodes only the units that hold a
        row recorded as bad (`--skip-bad`), by the same never-in-place replacement as `force`, so every other
        unit is left as it is and the good rows of those units stay readable until their replacement is
        written. A forced unit is never rewritten in place: its
        replacement goes to a free unit and names the unit it replaces (see the module docstring); units
        the same interrupted forced run already replaced are skipped. Free units (allocated but never
        finished, or released) are reused first, then new units are appended."""
        self.begin_changes()
        self.ensure_validity()
        units = self.units(kind, refresh=True)
        size = self.unit_rows(kind)
        id_arr = self._id_array(kind)
        stored = self.read_ids(kind) if id_arr.shape[0] else np.array([], dtype=str)
        live = self.live_units(kind)
        unit_ids = {u.unit: [str(x) for x in stored[u.start:u.start + u.n]] for u in live}
        done_rows = {i: u.unit for u in live for i in unit_ids[u.unit]}
        wanted = list(dict.fromkeys(ids))
        replace: list[Unit] = []
        pending = self.pending_force()
        if retry_bad and not force and pending is not None and self._force_mode() != RETRY_BAD:
            raise StoreError(f"{self.store.url}: group {self.key} has an interrupted --force run; finish it first "
                             "(rerun extract --force), then --retry-bad")
        retry_bad = retry_bad and (any(u.bad for u in live) or pending is not None)
        if force or retry_bad:
            generation = self.force_generation(FORCE if force else RETRY_BAD)
            fresh = {i for u in live if u.generation == generation for i in unit_ids[u.unit]}
            for u in live:
                if u.generation != generation and all(i in fresh for i in unit_ids[u.unit]):
                    self.free_unit(kind, u.unit)  # replaced just before a kill released it
            if force:
                redo = {done_rows[i] for i in wanted if i in done_rows and i not in fresh}
            else:  # the units holding a bad row that this retry has not replaced yet
                redo = {u.unit for u in live if u.bad and u.generation != generation}
            replace = [u for u in live if u.unit in redo]
            n_skipped = sum(i in done_rows and (i in fresh or done_rows[i] not in redo) for i in wanted)
        else:
            generation = None
            n_skipped = sum(i in done_rows for i in wanted)
        todo = [i for i in wanted if i not in done_rows]
        n_allocated = -(-len(stored) // size)
        free = [u for u in range(n_allocated) if u not in units or not units[u].n]
        next_unit = n_allocated
        plans: list[UnitPlan] = []

        def take() -> int:
            nonlocal next_unit
            if free:
                return free.pop(0)
            next_unit += 1
            return next_unit - 1

        for old in replace:
            unit = take()
            plans.append(UnitPlan(kind, unit, unit * size, unit_ids[old.unit], old.unit, generation))
        while todo:
            unit = take()
            chunk, todo = todo[:size], todo[size:]
            plans.append(UnitPlan(kind, unit, unit * size, chunk, None, generation))
        for unit in free:
            if unit not in units:  # left unfinished by an interrupted run and not needed now: released
                self.free_unit(kind, unit)
        if next_unit > n_allocated:
            self.grow(kind, next_unit * size)
            id_arr = self._id_array(kind)  # a resized array must be reopened to see its new shape
        for p in plans:
            self._put_valid(kind, p.start, None)  # a reused unit's old rows are not these ids' rows
            block = np.full(size, "", dtype=object)
            block[: len(p.ids)] = p.ids
            id_arr[p.start:p.start + size] = block.astype(str)
        if plans or next_unit > n_allocated:
            metadata.consolidate(self.store, self.key)  # the arrays have their shapes for this run
        return plans, n_skipped

    def grow(self, kind: str, n: int) -> None:
        """Every array of `kind` rows to at least `n` rows (new rows: fill values, in units with no marker).
        Arrays opened before must be reopened (`array`) to see their new shape."""
        for name, of in self.row_arrays().items():
            array = self.zgroup[name]
            if of == kind and array.shape[0] < n:
                array.resize((n, *array.shape[1:]))

    # -- copying a unit as it is stored ----------------------------------------------------------
    def copy_unit(self, kind: str, unit: Unit, chunks: Mapping[str, bytes | None]) -> None:
        """Write a finished unit of another store's group as it is stored there: its rows invalid, then each
        chunk's bytes (key -> bytes below the store root; None: none stored, a chunk of fill values only, as
        groups written before every chunk was stored have), then its rows valid and its marker last (the writers'
        order). The arrays must be grown to hold the unit and the caller checks the bytes decode."""
        rows = self.row_arrays()
        for key in chunks:
            name = key.removeprefix(f"{self.key}/").split("/", 1)[0]
            if not key.startswith(f"{self.key}/") or rows.get(name) != kind or name in VALID_ARRAYS.values():
                raise StoreError(f"{self.store.url}: group {self.key}: {key} is not a chunk of a {kind} array")
        self._put_valid(kind, unit.start, None)
        fs = self.store.fs
        for key, data in chunks.items():
            if data is not None:
                self.store.put_bytes(key, data)
            elif fs.exists(f"{self.store.root}/{key}"):
                fs.rm(f"{self.store.root}/{key}")
        if unit.n:
            self._put_valid(kind, unit.start, np.array([i not in unit.bad for i in range(unit.n)], dtype=bool))
        self._put_marker(kind, unit)

    # -- planning and writing in one call ----------------------------------------------------------
    def add_objects(self, ids: Sequence[str], rows: Callable[[list[str]], np.ndarray]) -> tuple[int, int]:
        """Plan `ids` and write each unit not stored yet, its image rows from `rows(unit's ids)` (n, n_views,
        image_dim); returns (objects written, objects already stored). The caller holds the group lock."""
        plans, skipped = self.plan("object", ids)
        for plan in plans:
            self.write_objects(plan, rows(plan.ids), {})
        return sum(len(p.ids) for p in plans), skipped

    def add_texts(self, texts: Sequence[str], features: Callable[[list[str]], TextFeatures]) -> tuple[int, int]:
        """Plan `texts` and write each unit not stored yet, its rows from `features(unit's texts)`; returns (texts
        written, texts already stored). The caller holds the group lock."""
        plans, skipped = self.plan("text", texts)
        for plan in plans:
            self.write_texts(plan, features(plan.ids))
        return sum(len(p.ids) for p in plans), skipped

    # -- rows --------------------------------------------------------------------------------------
    def write_objects(self, plan: UnitPlan, image: np.ndarray, bad: dict[int, str]) -> None:
        """Write a unit's image rows (bad rows as NaN), then its marker."""
        size = self.unit_rows("object")
        arr = self.array("image")
        block = np.full((size, *arr.shape[1:]), np.nan, dtype=arr.dtype)
        good = np.setdiff1d(np.arange(len(image)), list(bad))
        block[good] = _checked_cast(image[good], arr.dtype, self.key)
        arr[plan.start:plan.start + size] = block
        valid = np.ones(len(plan.ids), dtype=bool)
        valid[list(bad)] = False
        self._put_valid("object", plan.start, valid)
        self.write_marker("object", plan, bad)

    def write_texts(self, plan: UnitPlan, feats: TextFeatures) -> None:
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
        self._put_valid("text", plan.start, np.ones(n, dtype=bool))
        self.write_marker("text", plan, {})


def _checked_cast(values: np.ndarray, dtype: np.dtype, key: str) -> np.ndarray:
    out = values.astype(dtype)
    if not np.isfinite(out).all():
        raise StoreError(f"group {key}: encoder output is not finite in the store dtype {dtype} (overflow?)")
    return out
