"""`snare-feat study`: the paper's ablation table (and fewer-views study) for any feature store."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, on_interrupt
from cli.choices import DataOrder, parse_seeds
from cli.options import DeviceOpt, GpusOpt, PrecisionOpt, SetOpt, StoreOpt
from magic_model.config import DEFAULT_STORE, absolute


@app.command("study")
def study_cmd(
    train: Annotated[Path, typer.Option("--train", help="Training annotation file (SNARE JSON).")],
    val: Annotated[Path, typer.Option(help="Validation annotation file (the best epoch is chosen on it).")],
    out: Annotated[Path, typer.Option(help="Study folder: one run directory per variant and seed.")],
    seeds: Annotated[str, typer.Option(help="Seeds A-B; every trained variant runs each seed.")] = "0-4",
    test: Annotated[Path | None, typer.Option(help="A labelled test file, scored with each best checkpoint.")
                    ] = None,
    store: StoreOpt = DEFAULT_STORE,
    encoder: Annotated[str | None, typer.Option(help="Encoder group key; optional if the store has one.")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, help="Epochs of every trained run (default: each recipe's).")
                      ] = None,
    warmup_steps: Annotated[int | None, typer.Option(min=0, help="MAGiC's linear warm-up (default 10000).")] = None,
    batch_size: Annotated[int, typer.Option(min=1, help="Training batch size.")] = 64,
    data_order: Annotated[DataOrder, typer.Option(help="Training order (the authors': file).")] = DataOrder.file,
    views: Annotated[str | None, typer.Option(help=(
        "The fewer-views study: MAGiC and MATCH at each of these view counts K, the rows magic-Kv and match-Kv "
        "(with --variants, name them: magic-2v). [default: 1,2,4]"))] = None,
    variants: Annotated[str | None, typer.Option(help=(
        "Only these rows, comma-separated; MAGiC always runs. The rows: magic, no-object-context, "
        "no-view-context, no-context, match, zero-shot, and per --views K magic-Kv, match-Kv (e.g. "
        "magic,match,magic-2v)."))] = None,
    settings: SetOpt = None,
    cluster: Annotated[str | None, typer.Option(
        help="Spread the runs over dask: 'local:N' worker processes or a scheduler address.")] = None,
    parallel: Annotated[int | None, typer.Option(min=1, help="Train N runs side by side on this machine's device."
                                                 )] = None,
    gpus: GpusOpt = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print only study.json's content, as JSON.")] = False,
) -> None:
    """Train MAGiC, - object context, - view context, - both, MATCH (each seed) and zero-shot, and MAGiC and
    MATCH with fewer views; print mean +- std per split and Welch's t-test of each variant against MAGiC.

    Writes OUT/study.json, OUT/study.png and OUT/study_curves.png (learning curves); a rerun resumes or
    re-reads finished runs. Where the benchmark names each description's kind (kinds.json beside the
    annotation files, as `snare-feat synth` writes), the table is broken down by kind too.

    Examples:

      snare-feat study --train folds/train.json --val folds/val.json --test folds/test_labelled.json \\
          --seeds 0-4 --out runs/study

      snare-feat study --train train.json --val val.json --seeds 0-9 --cluster local:2 --out runs/study10
    """
    from magic_model.config import TrainConfig, parse_settings
    from magic_model.study import StudyConfig, format_study, run_study, unused_views
    from snare_features.errors import BadInputError

    on_interrupt(f"finished runs are kept in {out}; run the same command again to resume")
    given_views, views = views is not None, "1,2,4" if views is None else views
    try:
        view_counts = tuple(int(v) for v in views.split(",") if v.strip())  # "" : no fewer-views rows
    except ValueError:
        raise BadInputError(f"--views {views!r}: expected view counts like 1,2,4") from None
    base = TrainConfig(train=absolute(train), val=absolute(val), out=absolute(out), store=absolute(store),
                       encoder=encoder, options=parse_settings(settings), epochs=epochs, warmup_steps=warmup_steps,
                       batch_size=batch_size,
                       data_order=data_order.value, device=device, precision=precision.value if precision else "auto")
    from snare_features.cluster import runs_mapper
    from snare_features.runtime import parse_gpus

    mapper = runs_mapper(cluster, parallel, "study", device, parse_gpus(gpus))
    only = tuple(v.strip() for v in variants.split(",") if v.strip()) if variants is not None else None
    unused = unused_views(view_counts, only) if given_views else []
    if unused:
        rows = ", ".join(f"{m}-{k}v" for k in unused for m in ("magic", "match"))
        typer.echo(f"warning: --views {','.join(map(str, unused))}: none of the --variants trains with "
                   f"{'it' if len(unused) == 1 else 'them'}; add {rows} to --variants for those rows", err=True)
    result = run_study(StudyConfig(base, tuple(parse_seeds(seeds)), absolute(test) if test else None,
                                   view_counts, only), mapper)
    typer.echo(json.dumps(result) if json_out else format_study(result))
    typer.echo(f"{out / 'study.json'}, {out / 'study.png'}, {out / 'study_curves.png'}", err=True)
