"""Option types several commands share (typer `Annotated` parameters), declared once."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.choices import GPUS_HELP, Precision, check_device, check_gpus
from magic_model.registry import MODELS

STORE_HELP = "Feature store: a local path or an fsspec URL."
StoreOpt = Annotated[str, typer.Option("--store", help=STORE_HELP)]
RunDir = Annotated[Path, typer.Argument(help="A run directory written by `snare-feat train --out`.")]
DeviceOpt = Annotated[str, typer.Option(help="auto (a GPU when there is one) | cpu | cuda | cuda:N.",
                                        callback=check_device)]
PRECISION_HELP = (
    "Autocast precision of training (weights, optimizer, loss and metrics stay fp32; fp16 adds loss scaling). "
    "auto: bf16 on CUDA (fp16 on GPUs without bf16) and on CPUs with native bf16 (AVX512-BF16 or AMX), fp32 on "
    "other CPUs, where bf16 is emulated and slower (an AMD EPYC without AVX-512 trained at 13-16 samples/s in bf16 "
    "against 188 in fp32); a CPU run's bf16 numbers depend on the thread count. The run records the concrete "
    "precision.")
PrecisionOpt = Annotated[Precision | None, typer.Option(help=PRECISION_HELP + " [default: auto]")]
DemoPrecisionOpt = Annotated[Precision | None, typer.Option(help=(
    PRECISION_HELP + " In the demo also of the warm-up's image tower (fp16: fp32 there); its record says which. "
    "[default: auto]"))]
RunPrecisionOpt = Annotated[Precision | None, typer.Option(help=(
    "Autocast precision (auto: the device's native one, as in train). [default: the run's]"))]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print only the result, as one JSON line (for scripts).")]
GpusOpt = Annotated[str | None, typer.Option(help=GPUS_HELP, callback=check_gpus)]
SetOpt = Annotated[list[str] | None, typer.Option("--set", metavar="NAME=VALUE", help=(
    "A model hyper-parameter by name, repeatable: --set width=128 --set layers=2; VALUE is JSON (a number, "
    "true/false, a list). " + "; ".join(f"{m.title}'s: {', '.join(m.option_names)}" for m in MODELS.values()
                                       if m.option_names)
    + ". The defaults are the authors'; the run's config.json records every value."))]
