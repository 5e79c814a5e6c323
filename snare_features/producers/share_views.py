"""A warm-up share's views, made in its replica's thread: gathered from the decoded uint8 views, shifted and
flipped, normalised, channels-last.

Why: the main thread made each step's whole batch (64 views gathered, normalised, shifted by 64 slices and
flipped, then each share's channels-last copy: 11-13 ms a step at one thread, 2026-12-25) while both cores'
replicas waited for it. Each replica now makes its own 32 views, at the same time as the other, in 3-4 ms.

The values are the same to the bit: the shift and the flip only choose which pixel goes where (one gather from a
precomputed index, with the edge pixels repeated as the replicate padding repeated them), and the normalisation is
per channel and per element, so it gives the same values before or after them. The random draws are made on the
main thread, in the order ``augment_views`` made them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

PAD = 4  # the largest shift, in pixels


@dataclass(frozen=True)
class Shifts:
    """Each view's random translation (``dy``, ``dx`` in 0..2*pad: the crop's corner in the view padded by its
    edge pixels) and horizontal flip."""

    dy: np.ndarray
    dx: np.ndarray
    flip: np.ndarray
    pad: int = PAD

    def take(self, rows: np.ndarray) -> Shifts:
        """The shifts of the views at ``rows`` (a share of the batch)."""
        return Shifts(self.dy[rows], self.dx[rows], self.flip[rows], self.pad)


def draw_shifts(rng: np.random.Generator, n: int, pad: int = PAD) -> Shifts:
    """The shifts and flips of ``n`` views, drawn as the warm-up has drawn them since stand-in v1."""
    dy, dx = rng.integers(0, 2 * pad + 1, size=(2, n))
    return Shifts(dy, dx, rng.random(n) < 0.5, pad)


def shift_views(images: torch.Tensor, shifts: Shifts) -> torch.Tensor:
    """``images`` (n, C, H, W) translated (edge pixels repeated) and flipped left-right as ``shifts`` say."""
    n, channels, h, w = images.shape
    ys = (torch.arange(h) + torch.from_numpy(shifts.dy).view(-1, 1) - shifts.pad).clamp_(0, h - 1)
    xs = torch.arange(w).expand(n, w)
    xs = torch.where(torch.from_numpy(shifts.flip).view(-1, 1), w - 1 - xs, xs)  # the flip is applied last
    xs = (xs + torch.from_numpy(shifts.dx).view(-1, 1) - shifts.pad).clamp_(0, w - 1)
    source = (ys.view(n, h, 1) * w + xs.view(n, 1, w)).view(n, 1, h * w).expand(n, channels, h * w)
    index = source.to(images.device)
    return torch.gather(images.flatten(2), 2, index).view(n, channels, h, w)


def augment_views(images: torch.Tensor, rng: np.random.Generator, pad: int = PAD) -> torch.Tensor:
    """Random translation by up to ``pad`` px (edge pixels repeated) and horizontal flips; colours and proportions
    kept."""
    return shift_views(images, draw_shifts(rng, len(images), pad))


def share_views(images: torch.Tensor, rows: torch.Tensor, views: torch.Tensor, shifts: Shifts | None,
                normalise: Callable[[torch.Tensor], torch.Tensor] | None) -> torch.Tensor:
    """Views ``views`` of objects ``rows`` of ``images`` (objects, views, C, H, W), shifted (unless ``shifts`` is
    None) and normalised (unless ``normalise`` is None: the images are the preprocess's already), as a float
    channels-last batch, the image tower's layout."""
    batch = images[rows, views]
    batch = shift_views(batch, shifts) if shifts is not None else batch
    batch = normalise(batch) if normalise is not None else batch  # NCHW: 6x faster here than channels-last
    return batch.contiguous(memory_format=torch.channels_last)
