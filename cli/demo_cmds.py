"""`snare-feat demo`: the whole pipeline on the built-in synthetic benchmark."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.app import app, on_interrupt
from cli.options import DemoPrecisionOpt, DeviceOpt
from magic_model.demo import DemoConfig

_DEFAULT = DemoConfig()  # the built-in default, shown in --help


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for every artefact (benchmark, features, runs, report).")] = Path(
        "demo_out"),
    objects: Annotated[int, typer.Option(min=20, help="Objects in the synthetic benchmark.")] = _DEFAULT.objects,
    model: Annotated[str, typer.Option(help="open_clip model name or config JSON (with --pretrained).")
                     ] = _DEFAULT.model,
    pretrained: Annotated[str | None, typer.Option(
        help="Real weights (tag, checkpoint, local-dir:PATH): skips the contrastive warm-up. [default: none: the "
             "demo's small encoder, warmed up here; not CLIP]")] = None,
    epochs: Annotated[int, typer.Option(min=1, help="Training epochs for MAGiC and MATCH.")] = _DEFAULT.epochs,
    warmup_steps: Annotated[int, typer.Option(
        min=1, help="Contrastive warm-up steps of the small encoder (without --pretrained).")] = _DEFAULT.warmup_steps,
    render_size: Annotated[int, typer.Option(
        min=8, help="Pixels of a rendered view's side (the encoder resizes views to its own input).")
                           ] = _DEFAULT.render_size,
    pretrain_objects: Annotated[int, typer.Option(
        min=0, help="Objects of the warm-up's own corpus (other synthetic objects, none in the benchmark; without "
                    "--pretrained).")] = _DEFAULT.pretrain_objects,
    seed: Annotated[int, typer.Option(help="Seed of the benchmark, the warm-up and training.")] = _DEFAULT.seed,
    device: DeviceOpt = "auto",
    precision: DemoPrecisionOpt = None,
) -> None:
    """Synthesise a SNARE-format benchmark, render it, extract features, train MAGiC and MATCH, report.

    Each stage skips work already done, so a rerun after an interruption continues.

    Examples:

        snare-feat demo

        snare-feat demo --out /tmp/demo-seed1 --seed 1

        snare-feat demo --out /tmp/demo --model ViT-B-32 --pretrained ~/weights/vit-b-32-openai.pt
    """
    from magic_model.demo import run_demo

    on_interrupt(f"finished stages are kept in {out}; run `snare-feat demo --out {out}` again to resume")
    run_demo(DemoConfig(out=out, objects=objects, render_size=render_size, model=model, pretrained=pretrained,
                        epochs=epochs, warmup_steps=warmup_steps, pretrain_objects=pretrain_objects, seed=seed,
                        device=device, precision=precision.value if precision else "auto"))
