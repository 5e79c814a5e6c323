"""Commands that make screenshots: ``render`` (meshes -> ShapeNetSem layout), ``synth`` (procedural SNARE)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.app import app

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
) -> None:
    """Render meshes into 14 ShapeNetSem-style views each (6 axis views, then 8 around at 45 degrees).

    Objects whose 14 PNGs are complete are skipped, so an interrupted run resumes. Files that fail to
    load are named at the end and in <out>/render_failures.json; the exit code is 1 if any failed.

    Examples:

        snare-feat render ShapeNetSem/models --out screenshots

        snare-feat render chair.glb --out shots --size 512 --backend egl --force
    """
    from snare_features.render import render_meshes

    report = render_meshes(meshes, out, size=size, backend=backend, force=force)
    typer.echo(f"rendered {len(report.rendered)}, skipped {len(report.skipped)}, failed {len(report.failed)}")
    for failure in report.failed:
        typer.echo(f"FAILED {failure['path']}: {failure['error']}", err=True)
    if report.failed:
        raise typer.Exit(1)
