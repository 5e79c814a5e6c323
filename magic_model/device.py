"""Where and in what precision a run computes: `--device auto|cpu|cuda[:N]` and `--precision auto|fp32|bf16|fp16`
(parsed by `snare_features.devices`, as for the encoder and the CLI), as torch's own autocast (master weights,
optimizer state, loss and metrics stay fp32; fp16 adds a gradient scaler). auto (the default) is what the device
computes natively (`snare_features.devices.auto_precision`): bf16 on CUDA and on CPUs with native bf16, fp32 on
other CPUs, where bf16 is emulated and several times slower. A new run records the concrete precision."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from snare_features import devices
from snare_features.devices import PRECISIONS, resolve_device

__all__ = ["autocast", "grad_scaler", "resolve_device", "resolve_precision", "to_cpu"]  # resolve_device: devices'

DTYPES = dict(zip(PRECISIONS, (None, torch.bfloat16, torch.float16), strict=True))  # fp32: no autocast


def resolve_precision(precision: str | None, device: torch.device) -> str:
    """The concrete precision on `device`: auto as `devices.resolve_precision`; None (what runs recorded before
    auto) as it then was: bf16 on CUDA (fp16 where the GPU has no bf16), fp32 on CPU."""
    if precision is None:
        if device.type != "cuda":
            return "fp32"
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return devices.resolve_precision(precision, device)


@contextlib.contextmanager
def autocast(device: torch.device, precision: str) -> Iterator[None]:
    """Mixed precision for the forward pass (and the loss), nothing for fp32."""
    dtype = DTYPES[precision]
    with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
        yield


def grad_scaler(device: torch.device, precision: str) -> torch.amp.GradScaler | None:
    """fp16 gradients underflow without loss scaling; bf16 and fp32 need none."""
    return torch.amp.GradScaler(device.type) if precision == "fp16" else None


def to_cpu(state: object) -> object:
    """A (nested) state dict with every tensor on the CPU: checkpoints are device-neutral."""
    if isinstance(state, torch.Tensor):
        return state.detach().cpu()
    if isinstance(state, dict):
        return {k: to_cpu(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(to_cpu(v) for v in state)
    return state
