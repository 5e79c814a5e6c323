"""Commands for the feature store: extract, info, verify, import-legacy, export, copy, rm."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, on_interrupt
from cli.choices import Dtype, Precision, check_device
from cli.options import GpusOpt, StoreOpt
from snare_features.sources import DEFAULT_MAX_PIXELS
from snare_features.store.schema import DEFAULT_STORE


class ExportTo(str, Enum):
    h5 = "h5"
    zarr = "zarr"
    netcdf = "netcdf"
    npy = "npy"


@app.command()
def extract(
    screenshots: Annotated[Path | None, typer.Option(help="ShapeNetSem screenshots: <DIR>/<id>/<id>-<k>.png.")] = None,
    views_dir: Annotated[Path | None, typer.Option(
        help="Generic layout instead: <DIR>/<id>/*.png (or JPEG ...), in natural order (2.png before 10.png).")] = None,
    annotations: Annotated[list[Path] | None, typer.Option(metavar="FILE",
        help="SNARE annotation file(s); their objects and texts are encoded. Repeat the option for several. "
             "Without any, every object folder is encoded.")] = None,
    views: Annotated[str | None, typer.Option(
        help="Views to encode, in order: '6-13', '0,2,6-9' (screenshots: 0..13). [default: 6-13]")] = None,
    model: Annotated[str | None, typer.Option(
        help="open_clip model name or a model-config JSON path. [default: ViT-B-32]")] = None,
    pretrained: Annotated[str | None, typer.Option(
        help="open_clip tag, checkpoint path, local-dir:PATH, or 'none' (random init, fixed seed); with --encoder, "
             "a copy of the group's weights (checked by sha256). [default: openai]")] = None,
    encoder: Annotated[str | None, typer.Option(
        help="Extend this encoder group: model, weights, precision, views and dtype come from its record in the "
             "store (an option that contradicts it is refused).")] = None,
    store: StoreOpt = DEFAULT_STORE,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda | cuda:N", callback=check_device)] = "auto",
    precision: Annotated[Precision | None, typer.Option(
        help="Autocast precision, recorded in the group (part of its key). auto: bf16 on CUDA and on CPUs with native "
             "bf16 (AVX512-BF16 or AMX), fp32 on other CPUs, where bf16 is emulated and slower (an AMD EPYC without "
             "AVX-512 extracted 62 images/s in bf16 against 138 in fp32). [default: auto]")] = None,
    dtype: Annotated[Dtype | None, typer.Option(help="Stored dtype. [default: float16]")] = None,
    batch_size: Annotated[int, typer.Option(min=1, help="Images per forward pass.")] = 64,
    workers: Annotated[int | None, typer.Option(
        min=0, help="Spawned image-decoding processes; 0: a decoding thread (default on CPU; on CUDA cores-1).")
    ] = None,
    max_pixels: Annotated[int, typer.Option(
        min=1, help="Largest image (width x height) decoded; bigger ones are bad views (decompression bombs).")
    ] = DEFAULT_MAX_PIXELS,
    skip_bad: Annotated[bool, typer.Option(help="Record bad objects in the store and leave them out.")] = False,
    force: Annotated[bool, typer.Option(help="Re-encode what is already stored.")] = False,
    retry_bad: Annotated[bool, typer.Option(
        help="Re-encode the objects recorded as bad (after fixing their files), and only the units holding them; "
             "every other row is left as it is.")] = False,
    cluster: Annotated[str | None, typer.Option(help="Run on dask: 'local:N' worker processes.")] = None,
    scheduler: Annotated[str | None, typer.Option(help="Run on an existing dask scheduler ADDRESS.")] = None,
    gpus: GpusOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print a JSON summary as the last line.")] = False,
) -> None:
    """Encode views and annotations with open_clip once, into the shared feature store.

    Object ids must be one folder name (letters, digits, '_', '-', '.'). Annotation text beyond the
    model's context (77 tokens for CLIP) is cut, as CLIP's tokenizer does.

    A rerun encodes only what is missing; Ctrl-C or kill -9 keep every finished unit. --force re-encodes
    unit by unit: the old rows stay readable until their replacement is written, and the same command
    finishes an interrupted --force.

    Examples:

      snare-feat extract --screenshots screenshots/ --annotations folds_adversarial/train.json \\
          --annotations folds_adversarial/val.json --annotations folds_adversarial/test.json

      snare-feat extract --views-dir my_robot_views/ --model ViT-B-16 --pretrained ckpt.pt --precision bf16

      snare-feat extract --screenshots shots/ --model tiny.json --pretrained none --cluster local:2

      snare-feat extract --encoder KEY --annotations more.json --screenshots shots/ --store s3://bucket/f.zarr
    """
    from snare_features.extract import run_extract
    from snare_features.extract_config import extract_config, extract_config_for_group, objects_left_out

    on_interrupt(f"finished units are kept in {store}; run the same command again to resume")
    given = dict(screenshots=screenshots, views_dir=views_dir, annotations=list(annotations or []), views=views,
                 model=model, pretrained=pretrained, precision=precision.value if precision else None,
                 dtype=dtype.value if dtype else None, device=device, max_pixels=max_pixels, batch_size=batch_size,
                 workers=workers, skip_bad=skip_bad, force=force, retry_bad=retry_bad, progress=not json_out)
    loaded = None
    if encoder is not None:
        cfg, loaded = extract_config_for_group(store, encoder, **given)
        missing = objects_left_out(cfg, encoder)
        if missing:
            typer.echo(f"note: {len(missing)} object(s) of the annotations are not in group {encoder} and are not "
                       "encoded (no --screenshots / --views-dir given); their texts are", err=True)
    else:
        cfg = extract_config(store=store, **given)
    mapper = None
    if cluster or scheduler:
        from snare_features.cluster import DaskMapper
        from snare_features.runtime import parse_gpus

        mapper = DaskMapper(cluster or scheduler, "extract", device=device, gpus=parse_gpus(gpus))
    summary = run_extract(cfg, encoder=loaded, mapper=mapper)
    info = summary.as_dict()
    typer.echo(f"encoder group {info['encoder_key']} in {store}: {info['objects_encoded']} objects encoded, "
               f"{info['objects_skipped']} already stored, {info['objects_bad']} bad; {info['texts_encoded']} "
               f"texts encoded, {info['texts_skipped']} already stored ({info['images_per_s']} images/s)", err=True)
    for device, counts in summary.devices.items():
        typer.echo(f"  on {device}: {counts['objects']} objects, {counts['texts']} texts", err=True)
    for object_id, reason in summary.bad.items():
        typer.echo(f"  bad object {object_id}: {reason}", err=True)
    if json_out:
        typer.echo(json.dumps(info))


@app.command()
def info(store: StoreOpt = DEFAULT_STORE,
         json_out: Annotated[bool, typer.Option("--json", help="A JSON list, one object per group.")] = False) -> None:
    """Encoder groups in the store with their counts, shapes, dtype, size on disk, completeness.

    Example: snare-feat info --store cache/features.zarr --json
    """
    from snare_features.store import FeatureStore
    from snare_features.store.summary import describe_store

    groups = describe_store(FeatureStore(store))
    if json_out:
        typer.echo(json.dumps(groups))
        return
    if not groups:
        typer.echo(f"{store}: no encoder groups")
    for g in groups:
        typer.echo(f"{g['key']}  model={g['model']} pretrained={g['pretrained']} precision={g['precision']}\n"
                   f"  objects {g['n_objects']} x views {g['n_views']} x {g['image_dim']}  | texts {g['n_texts']} "
                   f"x tokens {g['max_tokens']} x {g['text_width']}  | {g['dtype']}, "
                   f"{g['bytes_on_disk'] / 2**20:.1f} MiB, bad objects {g['n_bad_objects']}, "
                   f"{'complete' if g['complete'] else 'INCOMPLETE (' + g['resume'] + ')'}"
                   + (f"\n  {g['n_photos']} photos cached by `ask --store` (not counted as objects)"
                      if g.get("n_photos") else ""))
        if g["extracted_on"]:
            typer.echo("  extracted on: " + "; ".join(f"{device}: {c['objects']} objects, {c['texts']} texts"
                                                      for device, c in g["extracted_on"].items()))
        if g["n_bad_objects"]:
            typer.echo(f"  {g['n_bad_objects']} bad object(s), left out (`snare-feat verify` names them): fix their "
                       "files, then rerun the extract command with --retry-bad to encode them and nothing else")


@app.command()
def verify(store: StoreOpt = DEFAULT_STORE,
           upgrade: Annotated[bool, typer.Option(
               help="First add what a store written by an older snare-feat lacks (per-row validity arrays, the view "
                    "coordinate, consolidated metadata), group by group under its lock.")] = False) -> None:
    """Check shapes, completion markers, validity arrays and NaN/inf; exit 1 with the problems listed.

    Lines starting with 'note:' are information (what an older store lacks), not problems.

    Example: snare-feat verify --store cache/features.zarr
    """
    from snare_features.store import FeatureStore
    from snare_features.store.summary import notes, verify_store
    from snare_features.store.summary import upgrade as upgrade_store

    if upgrade:
        for line in upgrade_store(store):
            typer.echo(line)
    opened = FeatureStore(store)
    problems = verify_store(opened)
    for line in notes(opened):
        typer.echo(line)
    for p in problems:
        typer.echo(p)
    if problems:
        raise typer.Exit(1)
    typer.echo(f"{store}: OK")


@app.command("import-legacy")
def import_legacy(
    frames: Annotated[Path, typer.Option(help="SNARE's shapenet-clipViT32-frames.json.gz")],
    langfeat: Annotated[Path | None, typer.Option(help="SNARE's langfeat-512-clipViT32.json.gz")] = None,
    name: Annotated[str, typer.Option(help="Encoder group name for the imported features.")] = "snare-release-vit32",
    views: Annotated[str, typer.Option(help="Views to keep, in order.")] = "6-13",
    dtype: Annotated[Dtype, typer.Option(help="Stored dtype (float32 holds values beyond float16's 65504).")
                     ] = Dtype.float16,
    store: StoreOpt = DEFAULT_STORE,
) -> None:
    """Import SNARE's released CLIP features (pooled text only: no token features, so MATCH/zero-shot only).

    Example: snare-feat import-legacy --frames shapenet-clipViT32-frames.json.gz \\
        --langfeat langfeat-512-clipViT32.json.gz
    """
    from snare_features.legacy import import_legacy as run
    from snare_features.sources import parse_views

    on_interrupt(f"finished units are kept in {store}; run the same command again to resume")
    typer.echo(json.dumps(run(store, frames, langfeat, name, views=parse_views(views), dtype=dtype.value)))


@app.command()
def export(
    out: Annotated[Path, typer.Option(help="Output file (a new or empty folder for --format zarr and npy).")],
    store: StoreOpt = DEFAULT_STORE,
    encoder: Annotated[str | None, typer.Option(help="Group key; optional when the store holds one.")] = None,
    format: Annotated[ExportTo, typer.Option(
        help="h5: HDF5; zarr: a plain xarray dataset (Zarr v3); netcdf: netCDF-4 (h5netcdf); npy: clip-retrieval's "
             "img_emb/ text_emb/ .npy shards with parquet metadata (embedding-reader, autofaiss).")] = ExportTo.h5,
    partial: Annotated[bool, typer.Option(
        help="Export the finished rows of a group still being written or left incomplete (marked complete=false)."
    )] = False,
    rows_per_shard: Annotated[int | None, typer.Option(
        min=1, help="npy: rows per .npy / parquet shard. [default: 1000000, as clip-retrieval]")] = None,
    normalize: Annotated[bool | None, typer.Option(
        "--normalize/--no-normalize", help="npy: L2-normalise each row, as clip-retrieval does, or write the "
                                           "features as stored. [default: --normalize]")] = None,
) -> None:
    """Write one encoder group's finished, good rows as one file for tools that do not read the store.

    h5 is the HDF5 layout of `snare-feat export` so far; zarr and netcdf are the xarray view
    (snare_features.store.open_dataset): object_id and text as coordinates, view numbers, encoder attrs.
    A group that extract is still writing, or that an interrupted run left incomplete, is refused unless
    --partial. The output appears whole or not at all.

    Examples:

      snare-feat export --format h5 --out features.h5

      snare-feat export --format netcdf --out features.nc --encoder KEY

      snare-feat export --format npy --out embeddings/ --rows-per-shard 100000
    """
    if format is not ExportTo.npy and (rows_per_shard is not None or normalize is not None):
        from snare_features.errors import BadInputError

        raise BadInputError("--rows-per-shard and --normalize/--no-normalize are options of --format npy")
    if format is ExportTo.npy:
        from snare_features.store.export_npy import DEFAULT_ROWS_PER_SHARD, export_npy

        path = export_npy(store, out, encoder, rows_per_shard or DEFAULT_ROWS_PER_SHARD,
                          normalize is not False, partial=partial)["out"]
    elif format is ExportTo.h5:
        from snare_features.store.export import export_h5

        path = export_h5(store, encoder, out, partial=partial)
    else:
        from snare_features.store.export import export_dataset

        path = export_dataset(store, encoder, out, format.value, partial=partial)
    if partial:
        typer.echo(f"{path}: exported the finished rows; attribute complete tells whether that is all", err=True)
    typer.echo(str(path))


@app.command()
def copy(
    src: Annotated[str, typer.Argument(help="Store to copy from: a path or an fsspec URL.")],
    dst: Annotated[str, typer.Argument(help="Store to copy into (created when missing).")],
    encoder: Annotated[str | None, typer.Option(help="Copy only this group (default: every finished group).")
                       ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print a JSON list, one object per group.")] = False,
) -> None:
    """Copy finished encoder groups between stores (any fsspec URLs), unit by unit, and verify the copy.

    A unit's marker is written after its data, so a reader of DST never sees half a unit and an interrupted
    copy resumes: run the same command again, units already copied are skipped. A group being written, or
    left incomplete, is refused when named (skipped otherwise). A DST unit holding other rows (another run
    wrote it) is never overwritten.

    Examples:

      snare-feat copy cache/features.zarr s3://bucket/features.zarr --encoder KEY

      snare-feat copy simplecache::s3://bucket/features.zarr cache/features.zarr
    """
    from snare_features.store.share import copy_store

    on_interrupt(f"units copied so far are kept in {dst}; run the same command again to resume")
    results = copy_store(src, dst, encoder)
    for r in results:
        if "skipped" in r:
            typer.echo(f"skipped: {r['skipped']}", err=True)
        else:
            typer.echo(f"group {r['key']} -> {dst}: {r['object_units_copied']} object and {r['text_units_copied']} "
                       f"text units copied, {r['object_units_skipped'] + r['text_units_skipped']} already there; "
                       "verified", err=True)
    if json_out:
        typer.echo(json.dumps(results))


@app.command()
def rm(
    encoder: Annotated[str, typer.Option(help="The encoder group to remove (required).")],
    store: StoreOpt = DEFAULT_STORE,
) -> None:
    """Remove one encoder group (its arrays and markers) from the store; refused while a writer holds its lock.

    Example: snare-feat rm --encoder ViT-B-32-0123456789abcdef --store cache/features.zarr
    """
    from snare_features.store.share import remove_group

    remove_group(store, encoder)
    typer.echo(f"removed group {encoder} from {store}", err=True)


@app.command()
def diff(
    a: Annotated[str, typer.Argument(metavar="STORE_A[:KEY]", help="The first group: a store (path or fsspec URL), "
                                     "':KEY' after it when it holds several groups.")],
    b: Annotated[str, typer.Argument(metavar="STORE_B[:KEY]", help="The second group, the same way.")],
    tolerance: Annotated[float, typer.Option(
        min=0.0, max=2.0, help="Exit 0 when, in every compared part (image, pooled text, text tokens), the smallest "
                               "per-row cosine similarity is >= 1 - TOLERANCE and no row is non-finite.")] = 0.01,
    worst: Annotated[int, typer.Option(min=0, help="Rows named per part, lowest cosine first.")] = 5,
    json_out: Annotated[bool, typer.Option("--json", help="Print the comparison as one JSON object instead.")
                        ] = False,
) -> None:
    """Compare two encoder groups row for row: cosine similarity and max |difference| of image features (per
    object and view, for the views both hold), pooled text and token features, and the encoder-record fields
    that differ. Only the finished, good rows both groups hold are compared.

    The key is what follows ':' in the last part of the store path (fsspec protocols such as file:// and
    s3:// stay the store's): cache/features.zarr:KEY, s3://bucket/features.zarr:KEY. A local path that exists
    as given is a store, ':' in its name or not. Without a key, the store must hold one group.

    Exit codes, as diff(1): 0 within --tolerance, 1 beyond it, 2 when the groups cannot be compared (a
    missing store or key, a group being written, different feature sizes, no rows in common).

    Examples:

      snare-feat diff cache/features.zarr:ViT-B-32-0123456789abcdef cache/features.zarr:snare-release-vit32

      snare-feat diff cache/features.zarr:KEY other/features.zarr --tolerance 0.001 --json
    """
    from cli.app import describe_os_error
    from snare_features.errors import SnareFeatError
    from snare_features.store.compare import diff_groups, format_diff

    try:
        result = diff_groups(a, b, tolerance=tolerance, worst=worst)
    except (SnareFeatError, OSError) as err:
        typer.echo(f"error: {describe_os_error(err) if isinstance(err, OSError) else err}", err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps(result, allow_nan=False) if json_out else format_diff(result))
    raise typer.Exit(0 if result["within_tolerance"] else 1)
