"""The one parser of `--device` and `--precision`, shared by the encoder (extraction, ask), the trainer and the CLI:
a value is accepted or refused the same way everywhere, at parse time, with the accepted forms; and the one rule of
`--precision auto` (`auto_precision`: the device's native precision). Torch-free until a device or a precision is
resolved (the CLI checks values before anything heavy loads)."""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from snare_features.errors import BadInputError

if TYPE_CHECKING:
    import torch

DEVICE_FORMS = "auto, cpu, cuda or cuda:N"
PRECISIONS = ("fp32", "bf16", "fp16")  # autocast dtypes; fp32: none
AUTO = "auto"  # the precision the device computes natively: resolved (`resolve_precision`) before it is recorded
PRECISION_CHOICES = (AUTO, *PRECISIONS)
# CPU features with native bf16 arithmetic. Without them bf16 autocast is emulated, and slower than fp32: on this
# project's AMD EPYC (AVX2, no AVX-512) bf16 trained at 13-16 samples/s against 188 in fp32, extracted 62 img/s
# against 138.
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


def check_device(name: object) -> str:
    """`name` if it is one of the accepted forms (auto: a GPU when there is one), else one clear refusal."""
    if not isinstance(name, str) or not _DEVICE.fullmatch(name):
        raise BadInputError(f"--device {name!r}: choose {DEVICE_FORMS}")
    return name


def check_precision(precision: object) -> str:
    """`precision` if it is auto or one of PRECISIONS, else one clear refusal."""
    if precision not in PRECISION_CHOICES:
        raise BadInputError(f"--precision {precision!r}: choose {', '.join(PRECISION_CHOICES)}")
    return str(precision)


def native_bf16(flags: Iterable[str]) -> bool:
    """Whether a CPU with these feature flags computes bf16 natively (AVX512-BF16 or AMX-BF16)."""
    return not set(NATIVE_BF16_FLAGS).isdisjoint(flags)


def cpu_flags() -> set[str]:
    """This CPU's feature flags: torch's own query (`torch.cpu.get_capabilities`, what its kernels dispatch on)
    where this torch has it, else the Linux kernel's /proc/cpuinfo flags; empty when neither says."""
    import torch

    query = getattr(torch.cpu, "get_capabilities", None)
    if query is not None:
        return {name for name, value in query().items() if value is True}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    return {flag for line in text.splitlines() if line.startswith("flags") for flag in line.split(":", 1)[1].split()}


def auto_precision(device: torch.device) -> str:
    """The precision `device` computes fastest without emulation: bf16 on a CUDA GPU with native bf16 (fp16 on
    one without), bf16 on a CPU with native bf16 (`native_bf16`), fp32 on any other CPU."""
    import torch

    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported(including_emulation=False) else "fp16"
    return "bf16" if device.type == "cpu" and native_bf16(cpu_flags()) else "fp32"


def resolve_precision(precision: str, device: torch.device) -> str:
    """A checked precision made concrete for `device`: auto becomes `auto_precision(device)`, the others stay.
    What is recorded (a store group's attributes, a run's config.json) is always the concrete one."""
    check_precision(precision)
    return auto_precision(device) if precision == AUTO else precision


def resolve_device(name: str) -> torch.device:
    """The torch device of a checked name: auto is the first GPU when there is one, else the CPU; cuda[:N] is
    refused where no GPU is visible (or N is not one of them)."""
    import torch

    check_device(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise BadInputError(f"--device {name}: no CUDA device is visible here (torch.cuda.is_available() is "
                                "False)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise BadInputError(f"--device {name}: there are {torch.cuda.device_count()} CUDA device(s) here "
                                f"(cuda:0 to cuda:{torch.cuda.device_count() - 1})")
    return device
