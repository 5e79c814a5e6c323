"""Option types several commands share (typer `Annotated` parameters), declared once."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from cli.choices import GPUS_HELP, Precision, check_device, check_gpus

STORE_HELP = "Feature store: a local path or an fsspec URL."
StoreOpt = Annotated[str, typer.Option("--store", help=STORE_HELP)]
RunDir = Annotated[Path, typer.Argument(help="A run directory written by `snare-feat train --out`.")]
DeviceOpt = Annotated[str, typer.Option(help="auto (a GPU when there is one) | cpu | cuda | cuda:N.",
                                        callback=check_device)]
PrecisionOpt = Annotated[Precision | None, typer.Option(help=(
    "Autocast precision (weights, optimizer, loss and metrics stay fp32; fp16 adds loss scaling). Default: bf16 on "
    "CUDA, fp32 on CPU (bf16 autocast is about 1.4x faster on CPUs with bf16 instructions, measured on this "
    "project's 2-core AVX512-BF16 machine, but a CPU run's numbers then depend on the thread count)."))]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print only the result, as one JSON line (for scripts).")]
GpusOpt = Annotated[str | None, typer.Option(help=GPUS_HELP, callback=check_gpus)]
