"""Commands for models: train (one seed, a seed sweep, or --resume), eval, predict, compare.

The commands only parse options and call `magic_model` functions; torch is imported inside them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from cli.app import app, on_interrupt
from cli.choices import MODEL_HELP, DataOrder, ModelName, PredictionFormat, Split, parse_seeds
from cli.options import DeviceOpt, GpusOpt, JsonOpt, PrecisionOpt, RunDir, RunPrecisionOpt, SetOpt, StoreOpt
from magic_model.config import DEFAULT_STORE, EVAL_VIEW_DRAWS, absolute
from magic_model.hparams import MagicConfig
from magic_model.registry import MODELS, model_entry


def _recipes(field: str) -> str:
    """'75 (MAGiC), 50 (MATCH)': a recipe field of each trained model, for --help."""
    return ", ".join(f"{e.recipe[field]} ({e.title})" for e in MODELS.values() if e.trains)


def _accuracy_line(name: str, acc: dict[str, Any]) -> str:
    def pct(v: float | None) -> str:
        return "   -" if v is None else f"{100 * v:5.1f}"

    return f"{name:<12} visual {pct(acc['visual'])}  blind {pct(acc['blind'])}  all {pct(acc['all'])}"


def _given_options(ctx: typer.Context, values: dict[str, Any]) -> dict[str, Any]:
    """Options typed on the command line together with --resume, as config fields (`resume_changes`); --out and
    --seeds name a new run, so they cannot go with --resume."""
    from magic_model.config import resume_changes
    from snare_features.errors import BadInputError

    given = [n for n in ctx.params if getattr(ctx.get_parameter_source(n), "name", "") == "COMMANDLINE"]
    for name in ("out", "seeds"):
        if name in given:
            raise BadInputError(f"--{name} starts a new run; --resume continues {values['resume']} where it is")
    return resume_changes({name: values[name] for name in given})


def interrupt_hint(out: Path | None) -> str:
    """What Ctrl-C left of a run (or a seed sweep) in `out`, read at the interrupt: finished epochs only where a
    checkpoint exists ("finished epochs are kept" before the first one promised what was not there)."""
    from magic_model.rundir import CONFIG, LAST, METRICS

    folder = Path(out or ".")
    runs = [folder, *sorted(folder.glob("seed-*"))]
    if any((r / LAST).exists() or (r / METRICS).is_file() and (r / METRICS).stat().st_size for r in runs):
        return f"finished epochs are kept in {folder}; continue with `snare-feat train --resume {folder}`"
    if any((r / CONFIG).exists() for r in runs):
        return f"no epoch had finished; `snare-feat train --resume {folder}` starts training from the first"
    return "no epoch had finished and no run was written; run the same command again"


def _report_training(result: dict[str, Any], json_out: bool) -> None:
    if json_out:
        typer.echo(json.dumps(result))
    elif "runs" in result:  # a seed sweep
        for run in result["runs"]:
            typer.echo(_accuracy_line(f"seed {run['seed']}", run["best"]))
        typer.echo(_accuracy_line("mean", result["mean"]))
        if len(result["runs"]) > 1:
            typer.echo(_accuracy_line("std", result["std"]))
        else:  # one seed has no spread: a std of 0.0 would claim one
            typer.echo(f"{'std':<12} - (1 run)")
    else:
        typer.echo(
            f"{result['run_dir']}: {result['epochs_done']}/{result['epochs']} epochs, "
            f"{result['n_parameters']:,} parameters, best epoch {result['best_epoch']}"
        )
        typer.echo(_accuracy_line("best val", result["best"]))
        typer.echo(_accuracy_line("last val", result["last"]))


@app.command("train")
def train_cmd(
    ctx: typer.Context,
    train: Annotated[
        Path | None, typer.Option("--train", help="Training annotation file (SNARE JSON).")
    ] = None,
    val: Annotated[
        Path | None, typer.Option(help="Validation annotation file, evaluated every epoch.")
    ] = None,
    store: StoreOpt = DEFAULT_STORE,
    encoder: Annotated[
        str | None, typer.Option(help="Encoder group key; optional if the store has one.")
    ] = None,
    model: Annotated[ModelName, typer.Option(help=MODEL_HELP)] = ModelName.magic,
    no_object_context: Annotated[
        bool,
        typer.Option(
            "--no-object-context", help="MAGiC ablation: each object with the language in its own sequence."
        ),
    ] = False,
    no_view_context: Annotated[
        bool,
        typer.Option(
            "--no-view-context", help="MAGiC ablation: views max-pooled to one token before the transformer."
        ),
    ] = False,
    views: Annotated[int | None, typer.Option(min=1, help=(
        "K random views per object (default: all stored); validation then scores each entry on "
        f"{EVAL_VIEW_DRAWS} seeded view draws, pooled, as the authors' evaluation does."))] = None,
    objects: Annotated[
        int, typer.Option(min=2, help="M candidate objects per entry (distractors from the split).")
    ] = 2,
    epochs: Annotated[int | None, typer.Option(
        min=1, help=f"Default: {_recipes('epochs')}. With --resume: train on to this many epochs.")] = None,
    batch_size: Annotated[int, typer.Option(min=1, help="Training batch size.")] = 64,
    lr: Annotated[float, typer.Option(help="Learning rate.")] = 1e-3,
    warmup_steps: Annotated[
        int | None, typer.Option(help=f"Linear warm-up steps; default {_recipes('warmup_steps')}.")
    ] = None,
    data_order: Annotated[DataOrder, typer.Option(
        help="Training order: the file's, as the authors' code (shuffle: False), or shuffled every epoch.")
    ] = DataOrder.file,
    view_mask: Annotated[float | None, typer.Option(
        help=f"Per-view masking probability in training (MAGiC; default {MagicConfig.view_mask}).")] = None,
    lang_mask: Annotated[float | None, typer.Option(
        help=f"Per-token language masking probability in training (MAGiC; default {MagicConfig.lang_mask}).")
    ] = None,
    dropout: Annotated[float | None, typer.Option(
        help=f"Dropout of the model (default {MagicConfig.dropout}, as the authors').")] = None,
    settings: SetOpt = None,
    seed: Annotated[int | None, typer.Option(help="Seed of one run (default 0).")] = None,
    seeds: Annotated[
        str | None, typer.Option(help="Seed sweep A-B: OUT/seed-<s> each, OUT/summary.json.")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Run directory to create (or sweep directory with --seeds).")
    ] = None,
    resume: Annotated[
        Path | None, typer.Option(help="Continue a killed run or sweep from its checkpoints.")
    ] = None,
    cluster: Annotated[str | None, typer.Option(
        help="Seed sweeps on dask, one seed a task: 'local:N' worker processes or a scheduler address.")] = None,
    parallel: Annotated[int | None, typer.Option(min=1, help=(
        "Seed sweeps: train N seeds side by side on this machine's device (N processes sharing the GPU, or the "
        "CPU's cores split N ways); each seed's metrics equal training it alone with the same threads."))] = None,
    gpus: GpusOpt = None,
    device: DeviceOpt = "auto",
    precision: PrecisionOpt = None,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    json_out: JsonOpt = False,
) -> None:
    """Train MAGiC (or an ablation, MATCH, zero-shot) from the feature store; keep best and last checkpoints.

    Examples:

      snare-feat train --train train.json --val val.json --out runs/magic

      snare-feat train --train train.json --val val.json --seeds 0-9 --out runs/magic10

      snare-feat train --train train.json --val val.json --no-view-context --out runs/no-vc

      snare-feat train --train train.json --val val.json --model match --out runs/match

      snare-feat train --val val.json --model zero-shot --out runs/clip

      snare-feat train --train train.json --val val.json --views 4 --objects 3 --out runs/v4

      snare-feat train --train train.json --val val.json --seeds 0-9 --cluster local:2 --out runs/magic10

      snare-feat train --resume runs/magic

      snare-feat train --resume runs/magic --epochs 100

    A resumed run keeps the options in its config.json; only --epochs may change (more epochs). One
    process writes a run directory at a time.
    """
    from magic_model.config import TrainConfig, model_options, parse_settings
    from magic_model.sweep import is_sweep, resume_sweep, sweep
    from magic_model.train import resume as resume_run
    from magic_model.train import train as train_run
    from snare_features.cluster import runs_mapper
    from snare_features.errors import BadInputError
    from snare_features.runtime import parse_gpus

    mapper = runs_mapper(cluster, parallel, "seeds", device, parse_gpus(gpus))
    if resume is not None:
        on_interrupt(lambda: interrupt_hint(resume))
        changes = _given_options(ctx, locals())
        result = (resume_sweep(resume, mapper, changes, progress) if is_sweep(resume)
                  else resume_run(resume, progress=progress, changes=changes))
        for name, change in result.get("changed", {}).items():
            typer.echo(f"{resume}: {name} {change['was']} -> {change['now']} (recorded in its config)", err=True)
        _report_training(result, json_out)
        return
    on_interrupt(lambda: interrupt_hint(out))
    model = model.value
    if (train is None and model_entry(model).trains) or val is None or out is None:
        raise BadInputError("train needs --train FILE --val FILE --out RUN_DIR (or --resume RUN_DIR)")
    if seed is not None and seeds is not None:
        raise BadInputError("give --seed S or --seeds A-B, not both")
    cfg = TrainConfig(
        train=absolute(train) if train is not None else "",
        val=absolute(val),
        out=absolute(out),
        store=absolute(store),
        encoder=encoder,
        model=model,
        options=model_options(no_object_context=no_object_context, no_view_context=no_view_context,
                              view_mask=view_mask, lang_mask=lang_mask, dropout=dropout,
                              settings=parse_settings(settings)),
        views=views,
        objects=objects,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=warmup_steps,
        data_order=data_order.value,
        seed=seed or 0,
        device=device,
        precision=precision.value if precision else "auto",
    ).resolved()
    result = (sweep(cfg, parse_seeds(seeds), mapper, progress) if seeds is not None
              else train_run(cfg, progress=progress))
    _report_training(result, json_out)


def _check_split(value: str) -> str:
    """--split: a split the run records; `test` gets the way to score one (SNARE's test.json has no labels)."""
    if value not in {s.value for s in Split}:
        hint = (": a run records no test file, and SNARE's test.json hides its labels; score a labelled test file "
                "with --annotations FILE (the demo writes folds/test_labelled.json)") if value == "test" else ""
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(repr(s.value) for s in Split)}{hint}")
    return value


@app.command("eval")
def eval_cmd(
    run_dir: RunDir,
    split: Annotated[str, typer.Option(metavar="[train|val]", callback=_check_split, help=(
        "The annotation file recorded in the run's config."))] = Split.val.value,
    annotations: Annotated[
        Path | None, typer.Option(help="Evaluate on this annotation file instead.")
    ] = None,
    device: DeviceOpt = "auto",
    precision: RunPrecisionOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Accuracy (visual, blind, all) of a run's best-validation checkpoint.

    Examples:

      snare-feat eval runs/magic --split val

      snare-feat eval runs/magic --annotations subset.json --json
    """
    from magic_model.evaluate import evaluate

    acc = evaluate(run_dir, split, annotations, device=device, precision=precision.value if precision else None)
    if json_out:
        typer.echo(json.dumps(acc))
    else:
        typer.echo(_accuracy_line(str(annotations or split), acc) + f"  (n = {acc['n']})")


@app.command("predict")
def predict_cmd(
    run_dir: RunDir,
    annotations: Annotated[Path, typer.Option(help="Annotation file to predict (labels not needed).")],
    out: Annotated[Path, typer.Option(help="Prediction file to write.")],
    format: Annotated[PredictionFormat, typer.Option(
        "--format", help="leaderboard: the file the SNARE leaderboard scores, {\"0\": [...], ..., \"7\": [...]} "
        "as SNARE's code writes it; flat: one list.")] = PredictionFormat.leaderboard,
    device: DeviceOpt = "auto",
    precision: RunPrecisionOpt = None,
) -> None:
    """Predict every entry of a SNARE file; by default write the file the SNARE leaderboard scores.

    The leaderboard file is what SNARE's models/single_cls.py test_epoch_end writes: a JSON object keyed by view
    "0".."7", each a list in the input file's order of {"annotation", "objects", "pred_ans", "num_steps"}. Our
    models see all views at once, so the 8 lists hold the same predictions. --format flat writes one list of
    {"annotation", "objects", "pred_ans"}.

    Examples:

      snare-feat predict runs/magic/seed-0 --annotations folds/test.json --out magic_test_results.json
    """
    from magic_model.evaluate import predict

    on_interrupt(f"nothing was written to {out} (it is written whole or not at all)")
    rows = predict(run_dir, annotations, out, device=device, precision=precision.value if precision else None,
                   format=format.value)
    typer.echo(f"{len(rows)} predictions written to {out} ({format.value} format)")


@app.command("compare")
def compare_cmd(
    run_a: Annotated[Path, typer.Argument(help="A run or seed-sweep directory.")],
    run_b: Annotated[Path, typer.Argument(help="Another run or seed-sweep directory.")],
    json_out: JsonOpt = False,
) -> None:
    """Best-validation accuracies per seed side by side, and Welch's unpaired two-tailed t-test per split.

    Examples:

      snare-feat compare runs/magic runs/no-vc

      snare-feat compare runs/magic runs/match --json
    """
    from magic_model.sweep import compare, format_comparison

    result = compare(run_a, run_b)
    typer.echo(json.dumps(result) if json_out else format_comparison(result))
