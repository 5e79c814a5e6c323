"""One encoder group out as a single file for tools that do not read the store: HDF5 (`export_h5`), or the
xarray view (`dataset.open_dataset`) as one Zarr store or netCDF-4 file (`export_dataset`). Finished, good rows
only, written whole or not at all; a group being written or left unfinished is refused unless `partial`."""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from snare_features.errors import StoreError
from snare_features.fileio import atomic_write
from snare_features.store.dataset import need_xarray, open_dataset
from snare_features.store.feature_store import FeatureStore
from snare_features.store.reader import NOT_DECODING, GroupReader

FORMATS = ("zarr", "netcdf")


def finished_or_partial(group: GroupReader, partial: bool) -> bool:
    """Whether the group is finished (no writer, every unit done, no pending --force); an unfinished one is a
    StoreError unless `partial` (every export format refuses or marks it the same way)."""
    writer = group.writer()
    complete = writer is None and group.complete() and group.pending_force() is None
    if not complete and not partial:
        state = (f"is being written by {writer}" if writer else
                 f"is incomplete (an interrupted run: {group.resume_hint()})")
        raise StoreError(f"{group.store.url}: group {group.key} {state}: {group.progress()}; export it when "
                         "it has finished, or pass --partial to export the finished rows (marked partial)")
    return complete


def _h5_attr(value: Any) -> Any:
    """HDF5 attrs hold scalars and strings; nested values go in as JSON text."""
    if isinstance(value, (bool, int, float, str)):
        return value
    return json.dumps(value, sort_keys=True, default=str)


def _dataset(h5: Any, name: str, shape: tuple[int, ...], dtype: Any, **kw: Any) -> Any:
    """Chunked (~1 MiB along the row axis) and gzip-compressed, unless empty (HDF5 cannot chunk 0-size)."""
    if 0 in shape:
        return h5.create_dataset(name, shape=shape, dtype=dtype, **kw)
    item = np.dtype(dtype)
    row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * (64 if item.kind == "O" else item.itemsize)
    rows = max(1, min(shape[0], (1 << 20) // max(1, row_bytes)))
    return h5.create_dataset(name, shape=shape, dtype=dtype, chunks=(rows, *shape[1:]), compression="gzip",
                             compression_opts=4, shuffle=True, **kw)


def _sorted_rows(group: GroupReader, kind: str) -> list[str]:
    return [k for k, _ in sorted(group.rows(kind).items(), key=lambda kv: kv[1])]


def export_h5(store_url: str | Path, key: str | None, out_path: str | Path, block: int = 2048,
              partial: bool = False) -> Path:
    """Write one encoder group's complete, good rows as one HDF5 file; atomic (temp file + rename).

    A group that a live process is writing, or that an interrupted run left incomplete, is refused unless
    `partial`: then the finished rows are written and the file says so (attribute `complete = False`)."""
    import h5py

    out_path = Path(out_path)
    group = FeatureStore(store_url, writable=False).group(key)
    complete = finished_or_partial(group, partial)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    strings = h5py.string_dtype("utf-8")

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as h5:
            for k, v in group.attrs.items():
                h5.attrs[k] = _h5_attr(v)
            h5.attrs["encoder_key"] = group.key
            h5.attrs["exported_from"] = str(store_url)
            h5.attrs["complete"] = complete
            ids = _sorted_rows(group, "object")
            img_dt = group.array("image").dtype
            image = _dataset(h5, "image", (len(ids), group.n_views, group.image_dim), img_dt)
            image.attrs["dims"] = "object,view,feature"
            _dataset(h5, "object_id", (len(ids),), strings, data=np.array(ids, dtype=object))
            for lo in range(0, len(ids), block):
                image[lo:lo + block] = group.read_images(ids[lo:lo + block])
            text_rows = sorted(group.rows("text").items(), key=lambda kv: kv[1])
            texts = [t for t, _ in text_rows]
            n = len(texts)
            all_lengths = (group.read_block("text_length", "text", 0, group.n_allocated("text")) if n
                           else np.zeros(0, np.int32))
            lengths = group.checked_lengths(all_lengths[[r for _, r in text_rows]], texts) if n else all_lengths
            max_len = int(lengths.max()) if n else 0
            tok_dt = group.array("text_tokens").dtype
            _dataset(h5, "text", (n,), strings, data=np.array(texts, dtype=object))
            tokens = _dataset(h5, "text_tokens", (n, max_len, group.text_width), tok_dt)
            tokens.attrs["dims"] = "text,token,width"
            token_id = _dataset(h5, "text_token_id", (n, max_len), np.int32)
            _dataset(h5, "text_length", (n,), np.int32, data=lengths)
            pooled = _dataset(h5, "text_pooled", (n, group.embed_dim), group.array("text_pooled").dtype)
            for lo in range(0, n, block):
                feats = group.read_texts(texts[lo:lo + block])
                cut = feats.tokens.shape[1]
                hi = lo + len(feats.lengths)
                if cut:
                    tokens[lo:hi, :cut] = feats.tokens
                    token_id[lo:hi, :cut] = feats.token_ids
                pooled[lo:hi] = feats.pooled

    atomic_write(out_path, write)
    return out_path


def _plain_attrs(attrs: dict[str, Any]) -> dict[str, Any]:
    """netCDF attributes hold numbers and strings: nested values go in as JSON text; None as ''."""
    out = {}
    for k, v in attrs.items():
        if isinstance(v, (bool, np.bool_)):
            out[k] = int(v)
        elif isinstance(v, (int, float, str)):
            out[k] = v
        elif v is None:
            out[k] = ""
        else:
            out[k] = json.dumps(v, sort_keys=True, default=str)
    return out


def export_dataset(store_url: str | Path, key: str | None, out: str | Path, fmt: str,
                   partial: bool = False) -> Path:
    """Write the group's xarray view as one Zarr store (`fmt="zarr"`, a plain xarray dataset: no markers, no
    unwritten rows) or one netCDF-4 file (`"netcdf"`, via h5netcdf); atomically (a temp path, then renamed).
    A group being written or left incomplete is refused unless `partial`, as for HDF5."""
    if fmt not in FORMATS:
        raise StoreError(f"--format {fmt!r}: choose {' or '.join(FORMATS)}")
    group = FeatureStore(store_url).group(key)
    complete = finished_or_partial(group, partial)
    ds = open_dataset(group).reset_index("object_id")  # files keep no index of a non-dimension coordinate
    ds = ds.chunk({"object": group.unit_rows("object"), "text": group.unit_rows("text")})
    for var in ds.variables.values():
        var.encoding = {}  # the store's codecs and chunks are not the output's
    ds.attrs.update(complete=complete, exported_from=str(store_url))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "netcdf":
        need_xarray()
        try:
            import h5netcdf  # noqa: F401
        except ImportError:
            raise StoreError("--format netcdf needs h5netcdf: pip install h5netcdf") from None
        ds.attrs = _plain_attrs(ds.attrs)
        encoding = {name: {"compression": "gzip", "compression_opts": 4, "shuffle": True}
                    for name, var in ds.variables.items() if var.dtype.kind == "f" and var.ndim > 1}
        with _named_damage(group):
            atomic_write(out, lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf", encoding=encoding))
        return out
    if out.exists():
        raise StoreError(f"{out}: exists; choose another --out (a Zarr export is a folder, not overwritten)")
    tmp = out.with_name(f".{out.name}.partial")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part")  # zarr's note
        with _named_damage(group):
            ds.to_zarr(str(tmp), zarr_format=3, consolidated=True, mode="w")
    tmp.rename(out)
    return out


@contextmanager
def _named_damage(group: GroupReader) -> Iterator[None]:
    """A chunk that fails to decode while dask writes the view: the ChunkError naming it, not numcodecs' error."""
    try:
        yield
    except NOT_DECODING:
        raise
    except Exception:  # noqa: BLE001 (whatever the codec raised, inside a dask task)
        for problem in group.chunk_problems(decode=True):
            raise problem from None
        raise
