"""What a store holds (`info`), whether it is sound (`verify`), what a store written by an older snare-feat
lacks (`notes`: information, never a failure) and adding it (`upgrade`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from snare_features.errors import ChunkError, StoreError
from snare_features.fileio import lock_holder
from snare_features.store.feature_store import FeatureStore
from snare_features.store.reader import GroupReader
from snare_features.store.schema import EXTRACTIONS, KINDS, LEGACY_SOURCE, VALID_ARRAYS

IMAGE_ARRAYS = ("object_id", "image")
TEXT_ARRAYS = ("text", "text_tokens", "text_length", "text_token_id", "text_pooled")
FLOAT_ARRAYS = ("image", "text_tokens", "text_pooled")
# Object ids of the photos `ask --store` caches in a run's group (magic_model.grounder): not benchmark objects.
PHOTO_PREFIX = "photo-"


def describe_group(group: GroupReader) -> dict[str, Any]:
    """One encoder group's counts, shapes, dtype, size on disk and completeness."""
    fs, root = group.store.fs, group.store.root
    objects = group.rows("object")
    photos = sum(1 for object_id in objects if str(object_id).startswith(PHOTO_PREFIX))
    return {
        "key": group.key,
        "model": group.attrs.get("model"),
        "pretrained": group.attrs.get("pretrained"),
        "precision": group.attrs.get("precision"),
        "views": group.attrs.get("views"),
        "n_objects": len(objects) - photos,
        "n_photos": photos,  # cached by `ask --store`, one row each
        "n_views": group.n_views,
        "image_dim": group.image_dim,
        "n_texts": len(group.rows("text")),
        "text_width": group.text_width,
        "max_tokens": group.max_tokens,
        "dtype": group.attrs.get("dtype"),
        "n_bad_objects": len(group.bad("object")),
        "bytes_on_disk": int(fs.du(f"{root}/{group.key}")),
        "complete": group.complete(),
        "resume": None if group.complete() else group.resume_hint(),
        "created": group.attrs.get("created"),
        "pretrained_path": group.attrs.get("pretrained_path"),
        "pretrained_sha256": group.attrs.get("pretrained_sha256"),
        "weights_hash": group.attrs.get("weights_hash"),
        "validity_arrays": group.has_validity(),
        "consolidated": group.store.consolidated,
        "extracted_on": extracted_on(group.attrs.get(EXTRACTIONS)),
    }


def extracted_on(raw: Any) -> dict[str, dict[str, int]]:
    """Objects and texts encoded per device over the group's recorded extract runs. The attribute is untrusted
    (a store may come from anyone): entries that are not {device: {"objects": n, "texts": n}} are counted
    under "unreadable record" instead of being shown as if they were facts."""
    totals: dict[str, dict[str, int]] = {}
    for entry in raw if isinstance(raw, list) else ([] if raw is None else [raw]):
        devices = entry.get("devices") if isinstance(entry, dict) else None
        if not isinstance(devices, dict):
            devices = {"unreadable record": {}}
        for device, counts in devices.items():
            ok = isinstance(device, str) and device.isprintable() and isinstance(counts, dict) and all(
                k in ("objects", "texts") and type(v) is int and v >= 0 for k, v in counts.items())
            into = totals.setdefault(device[:200] if ok else "unreadable record", {"objects": 0, "texts": 0})
            for k, v in (counts.items() if ok else ()):
                into[k] += v
    return totals


def describe_store(store: FeatureStore) -> list[dict[str, Any]]:
    return [describe_group(store.group(key)) for key in store.keys()]


def verify_group(group: GroupReader) -> list[str]:
    """Problems found: shape mismatches, unfinished units, missing or damaged chunks of finished units,
    non-finite values in visible rows, validity arrays that disagree with the markers."""
    problems: list[str] = []
    where = f"group {group.key}"
    for kind, names in zip(KINDS, (IMAGE_ARRAYS, TEXT_ARRAYS), strict=True):
        lengths = {name: group.array(name).shape[0] for name in names}
        if len(set(lengths.values())) != 1:
            problems.append(f"{where}: {kind} arrays disagree on length: {lengths}")
            continue
        size = group.unit_rows(kind)
        n_units = -(-next(iter(lengths.values())) // size)
        units = group.units(kind, refresh=True)
        unfinished = sorted(set(range(n_units)) - set(units))
        if unfinished:
            how = ("an interrupted --force, every row still readable: rerun extract --force" if group.pending_force()
                   else f"interrupted run; {group.resume_hint()}")
            problems.append(f"{where}: {len(unfinished)} {kind} unit(s) allocated but not finished ({how}): "
                            f"{unfinished[:10]}")
        stray = sorted(set(units) - set(range(n_units)))
        if stray:
            problems.append(f"{where}: markers for {kind} units beyond the arrays: {stray[:10]}")
        try:
            rows = group.rows(kind)
        except ChunkError:  # listed with the other chunks below
            continue
        if len(rows) != sum(u.n - len(u.bad) for u in units.values()):
            why = " (an interrupted --force: rerun it)" if group.pending_force() else ""
            problems.append(f"{where}: an {kind} id appears in more than one finished row{why}")
        if group.has_validity():
            problems += _check_validity(group, kind, units)
    problems += _check_units(group)
    return problems


def _check_units(group: GroupReader) -> list[str]:
    """Every chunk of every finished unit is stored and decodes; its good rows are finite, and their token
    counts within [2, max_tokens] (groups with token features)."""
    problems: list[str] = []
    where = f"group {group.key}"
    damaged: dict[str, list[str]] = {}
    text_tokens = group.attrs.get("text_tokens", True) is not False
    for name, _, unit, got in group.unit_blocks():
        if isinstance(got, ChunkError):
            damaged.setdefault(name, []).append(f"{where}: {got.where} {got.problem}")
            continue
        ok = np.ones(unit.n, dtype=bool)
        ok[list(unit.bad)] = False
        if not ok.any():  # a unit whose rows are all bad (--skip-bad)
            continue
        if name in FLOAT_ARRAYS:
            finite = np.isfinite(got[ok].reshape(int(ok.sum()), -1)).all(axis=1)
            if not finite.all():
                problems.append(f"{where}: {name}: {int((~finite).sum())} row(s) with NaN/inf in unit {unit.unit}")
        elif name == "text_length" and text_tokens:
            if (got[ok] < 2).any() or (got[ok] > group.max_tokens).any():
                problems.append(f"{where}: text_length outside [2, {group.max_tokens}] in text unit {unit.unit}")
    for lines in damaged.values():
        problems += lines[:10] + ([f"{where}: ... and {len(lines) - 10} more such chunks"] if len(lines) > 10 else [])
    view = group.view_problem()
    if view is not None:
        problems.append(f"{where}: {view.where} {view.problem}")
    elif "view" in set(group.zgroup.array_keys()):
        numbers = [int(v) for v in group.array("view")[:]]
        if numbers != list(group.attrs["views"]):
            problems.append(f"{where}: attribute views is {group.attrs['views']}, but the view coordinate holds "
                            f"{numbers} (an edited attribute?)")
    return problems


def _check_validity(group: GroupReader, kind: str, units: dict) -> list[str]:
    """The validity array agrees with the markers in every unit that has one (an unfinished unit is reported
    above; its validity is set again when a run plans it)."""
    name = VALID_ARRAYS[kind]
    arr = group.array(name)
    if arr.shape[0] != group.n_allocated(kind):
        return [f"group {group.key}: {name} has {arr.shape[0]} rows, the {kind} arrays {group.n_allocated(kind)}"]
    try:
        stored = group.read_block(name, kind, 0, arr.shape[0])
    except ChunkError:  # listed with the other chunks
        return []
    expected = group.valid_mask(kind)
    size = group.unit_rows(kind)
    wrong = sorted(u for u in units if u * size < len(stored)
                   and (stored[u * size:(u + 1) * size] != expected[u * size:(u + 1) * size]).any())
    if not wrong:
        return []
    return [f"group {group.key}: {name} disagrees with the markers in {kind} unit(s) {wrong[:10]} (plain zarr / "
            "xarray readers would take the wrong rows); rerun extract on this group"]


def notes(store: FeatureStore) -> list[str]:
    """What the store lacks that a newer snare-feat writes (information, not problems): consolidated metadata,
    per-row validity arrays, a portable encoder record."""
    out: list[str] = []
    keys = store.keys()
    if keys and not store.consolidated:
        busy = [k for k in keys if lock_holder(store.lock_path(k), store.fs)]
        why = (f"group(s) {', '.join(busy)} being written now" if busy else
               "written by an older snare-feat, or its last run was interrupted")
        out.append(f"note: {store.url}: no consolidated metadata ({why}): every open reads each array's "
                   "metadata; `snare-feat verify --upgrade` writes it")
    for key in keys:
        try:
            group = store.group(key)
        except StoreError:  # verify lists it
            continue
        if not group.has_validity():
            out.append(f"note: group {key}: no per-row validity arrays (written by an older snare-feat): plain "
                       "xarray readers cannot tell unfinished or bad rows; `snare-feat verify --upgrade` adds them")
        if group.attrs.get("source") != LEGACY_SOURCE and group.attrs.get("model_config") is None:
            out.append(f"note: group {key}: no portable encoder record (weights' sha256 and absolute path, "
                       f"open_clip config): recorded pretrained={group.attrs.get('pretrained')}")
    return out


def upgrade(store_url: str) -> list[str]:
    """Add what a store written by an older snare-feat lacks, group by group under its lock: the validity
    arrays (from the markers), the view coordinate, and consolidated metadata with marker snapshots."""
    store = FeatureStore(store_url, writable=True)
    done = []
    for key in store.keys():
        with store.lock(key):  # a group being written is refused (LockedError names its writer)
            added = store.writer(key).ensure_validity()
        done.append(f"group {key}: " + ("validity arrays and view coordinate added" if added else "up to date"))
    state = "written" if FeatureStore(store_url).consolidated else "not written (a group is being written)"
    return [*done, f"{store_url}: consolidated metadata {state}"]


def verify_store(store: FeatureStore) -> list[str]:
    keys = store.keys()
    problems = [f"{store.url}: group {key} is half removed (an interrupted snare-feat rm); finish it: snare-feat rm "
                f"--encoder {key} --store {store.url}" for key in store.half_removed()]
    if not keys:
        return [*problems, f"{store.url}: holds no encoder group"]
    for key in keys:
        try:
            group = store.group(key)  # its attributes are checked against its arrays
        except StoreError as err:
            problems.append(str(err))
            continue
        problems += verify_group(group)
    return problems
