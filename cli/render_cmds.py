"""Commands that make screenshots: ``render`` (meshes -> ShapeNetSem layout), ``synth`` (procedural SNARE)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, on_interrupt

BACKEND_HELP = "osmesa (CPU), egl (GPU) or auto: egl when a GPU is visible, else osmesa."
SIZE_HELP = "Width and height of each view in pixels."


def check_backend(backend: str) -> str:
    """Refuse an unknown backend before any work starts."""
    if backend not in ("auto", "osmesa", "egl"):
        raise typer.BadParameter("must be auto, osmesa or egl", param_hint="--backend")
    return backend


@app.command("render")
def render(
    meshes: Annotated[Path, typer.Argument(help="A mesh file, or a folder of <id>.obj / .glb / .ply files.")],
    out: Annotated[Path, typer.Option("--out", help="Screenshot folder: <out>/<id>/<id>-<k>.png, k 0..13.")],
    size: Annotated[int, typer.Option("--size", min=8, help=SIZE_HELP)] = 224,
    backend: Annotated[str, typer.Option("--backend", help=BACKEND_HELP, callback=check_backend)] = "auto",
    force: Annotated[bool, typer.Option("--force", help="Re-render objects already complete.")] = False,
    workers: Annotated[int, typer.Option(help="Rendering processes (spawned); 0 renders in this process.")] = 1,
    cluster: Annotated[str | None, typer.Option(
        help="Render on dask: 'local:N' worker processes or a scheduler address.")] = None,
    views: Annotated[str, typer.Option(
        "--views", help="Which of the 14 views to render: a range like 6-13 (the 8 SNARE and MAGiC read) or numbers "
                        "like 0,6,8.")] = "0-13",
) -> None:
    """Render meshes into 14 ShapeNetSem-style views each (6 axis views, then 8 around at 45 degrees), or the
    --views chosen.

    Objects whose PNGs (of those views) are complete are skipped, so an interrupted run resumes.

    Files that fail to load are named at the end and in <out>/render_failures.json; exit code 1 then.

    Examples:

        snare-feat render ShapeNetSem/models --out screenshots

        snare-feat render chair.glb --out shots --size 512 --backend egl --force

        snare-feat render ShapeNetSem/models --out screenshots --views 6-13

        snare-feat render ShapeNetSem/models --out screenshots --cluster local:8
    """
    from cli.choices import parse_views
    from snare_features.producers.render import render_meshes

    chosen = parse_views(views)
    on_interrupt(f"finished objects are kept in {out}; run the same command again to render the rest")
    report = render_meshes(meshes, out, size=size, backend=backend, force=force, workers=workers, cluster=cluster,
                           views=chosen)
    typer.echo(f"rendered {len(report.rendered)}, skipped {len(report.skipped)}, failed {len(report.failed)}")
    for failure in report.failed:
        typer.echo(f"FAILED {failure['path']}: {failure['error']}", err=True)
    if report.failed:
        raise typer.Exit(1)


@app.command("synth")
def synth(
    out: Annotated[Path, typer.Option("--out", help="Benchmark folder: meshes/, screenshots/, folds/, objects.json.")],
    objects: Annotated[int, typer.Option("--objects", min=20, help="Number of objects (SNARE has ~7,900).")] = 100,
    seed: Annotated[int, typer.Option("--seed", help="Same seed and size: byte-identical JSON and meshes.")] = 0,
    render: Annotated[bool, typer.Option("--render/--no-render", help="Render the screenshots too.")] = True,
    size: Annotated[int, typer.Option("--size", min=8, help=SIZE_HELP)] = 224,
    backend: Annotated[str, typer.Option("--backend", help=BACKEND_HELP, callback=check_backend)] = "auto",
    workers: Annotated[int, typer.Option(min=0, help="Processes (spawned) that build meshes and render them; 0 or 1 "
                                                     "build in this process and render in one.")] = 1,
) -> None:
    """Write a procedural SNARE benchmark: parametric objects, adversarial pairs, visual and blind descriptions.

    Annotations follow SNARE's schema: folds/{train,val,test}.json, test labels in folds/test_answers.json.

    Val and test objects never appear in train; at least one category is unseen in training.

    Meshes and renders are incremental: a rerun builds and renders only what is missing.

    Examples:

        snare-feat synth --out data/synth --objects 100 --seed 0

        snare-feat synth --out data/synth-full --objects 7900 --no-render
    """
    from snare_features.producers.synth import synthesize

    on_interrupt(f"finished files are kept in {out}; run the same command again to resume")
    try:
        report = synthesize(out, n_objects=objects, seed=seed, render=render, size=size, backend=backend,
                            workers=workers)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    typer.echo(f"objects {report.objects}, entries {report.entries}, unseen in train: {report.unseen_categories}")
    for failure in report.render_failures:
        typer.echo(f"FAILED {failure['path']}: {failure['error']}", err=True)
    if report.render_failures:
        raise typer.Exit(1)
