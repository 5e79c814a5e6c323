"""What one extraction task does, wherever it runs: encode whole store units and write them.

A job is a picklable description (the group to write, the units, how to decode); `run_job` is the one
worker function that both runners call: the local runner through the builtin `map` (one object job holding
every unit, so one decoding pipeline serves them all), a cluster through `cluster.DaskMapper` (one unit a
task, so a killed worker costs one unit). Why the two give the same store bit for bit: a forward batch
closes at every unit boundary, so a unit's values never depend on its neighbours, and a text job is exactly
one forward batch wherever it runs.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from snare_features.decode import Decoded, Decoder
from snare_features.encoders import Encoder, EncoderSpec, load_encoder
from snare_features.errors import BadInputError, SnareFeatError, StoreError
from snare_features.interrupts import check as check_interrupt
from snare_features.runtime import describe_device
from snare_features.sources import ViewSource
from snare_features.store import FeatureStore, GroupWriter, UnitPlan

TEXT_BATCH = 256  # texts per forward pass; a text job holds the units of one such batch


@dataclass(frozen=True)
class GroupRef:
    """How a worker opens the group and checks that its encoder builds the same identity."""

    store: str
    key: str
    spec: EncoderSpec
    views: tuple[int, ...]
    dtype: str


@dataclass(frozen=True)
class TextJob:
    """The text units of one forward batch."""

    ref: GroupRef
    plans: tuple[UnitPlan, ...]

    @property
    def task_name(self) -> str:
        return f"snare-text-u{self.plans[0].unit}-{self.plans[-1].unit}"


@dataclass(frozen=True)
class ObjectJob:
    """Object units to encode in one task, and how to decode their views (`workers` spawned decoding
    processes, kept for the whole task, or 0: a decoding thread, which is all a daemonic dask worker may use)."""

    ref: GroupRef
    source: ViewSource
    plans: tuple[UnitPlan, ...]
    batch_size: int
    skip_bad: bool
    workers: int = 0

    @property
    def task_name(self) -> str:
        return f"snare-object-u{self.plans[0].unit}-{self.plans[-1].unit}"


@dataclass
class JobResult:
    kind: str
    units: list[int]
    rows: int = 0  # objects or texts written (bad objects included)
    images: int = 0
    truncated: int = 0
    bad: dict[str, str] = field(default_factory=dict)
    error: SnareFeatError | None = None  # a user-facing error, its type and fields kept when pickled; not retried
    pid: int = 0
    device: str = ""  # where the worker encoded (runtime.describe_device): info's "extracted on"

    def raise_error(self) -> None:
        """Raise the user error a job returned (returned rather than raised, so dask does not retry it), as the
        worker raised it: a MissingFeaturesError or LockedError arrives as one."""
        if self.error is not None:
            raise self.error


# -- jobs ---------------------------------------------------------------------------------------------
def text_jobs(ref: GroupRef, plans: Sequence[UnitPlan]) -> list[TextJob]:
    """Text units grouped into forward batches of about TEXT_BATCH texts (whole units each)."""
    jobs, batch = [], []
    for plan in plans:
        batch.append(plan)
        if sum(len(p.ids) for p in batch) >= TEXT_BATCH:
            jobs.append(TextJob(ref, tuple(batch)))
            batch = []
    if batch:
        jobs.append(TextJob(ref, tuple(batch)))
    return jobs


def object_jobs(ref: GroupRef, source: ViewSource, plans: Sequence[UnitPlan], batch_size: int, skip_bad: bool,
                units_per_job: int | None = None, workers: int = 0) -> list[ObjectJob]:
    """Object units in jobs of `units_per_job` units (None: all in one)."""
    size = units_per_job or max(1, len(plans))
    return [ObjectJob(ref, source, tuple(plans[i:i + size]), batch_size, skip_bad, workers)
            for i in range(0, len(plans), size)]


# -- the worker function -----------------------------------------------------------------------------
def run_job(job: TextJob | ObjectJob, encoder: Encoder | None = None,
            on_images: Callable[[int], None] | None = None) -> JobResult:
    """Encode and write the job's units with `encoder` (or this process's cached one for the job's spec,
    checked to build the group's identity). User errors come back in the result, so dask does not retry
    them; `on_images` hears of every encoded batch (a progress bar)."""
    kind = "text" if isinstance(job, TextJob) else "object"
    result = JobResult(kind, [p.unit for p in job.plans], pid=os.getpid())
    try:
        encoder, group = _open(job.ref, encoder)
        result.device = describe_device(encoder.device)
        if isinstance(job, TextJob):
            result.truncated = encode_text_units(encoder, group, job.plans)
        else:
            def count(images: int) -> None:
                result.images += images
                if on_images is not None:
                    on_images(images)

            ahead = max(8, 2 * math.ceil(job.batch_size / max(1, group.n_views)))  # decode the next batch now
            workers = min(job.workers, sum(len(p.ids) for p in job.plans))
            # one decoder (one pool of workers, started once) for the whole job; uint8 views when the
            # preprocess splits, normalised by encode_images on the device; pinned for a CUDA encoder
            with Decoder(job.source, encoder.decode_transform, workers, pin=encoder.device.type == "cuda",
                         ahead=ahead) as decoder:
                result.bad = encode_object_units(encoder, group, job.plans, decoder, job.batch_size, job.skip_bad,
                                                 count)
        result.rows = sum(len(p.ids) for p in job.plans)
    except SnareFeatError as err:
        result.error = err.with_traceback(None)  # the traceback's frames do not cross to the driver
    return result


_ENCODERS: dict[EncoderSpec, Encoder] = {}
_CHECKED: set[tuple[EncoderSpec, tuple[int, ...], str, str]] = set()
_LOAD = threading.Lock()


def worker_encoder(spec: EncoderSpec) -> Encoder:
    """The process's encoder for `spec`, built on first use and kept for every later task."""
    from snare_features.runtime import apply_threads

    with _LOAD:
        encoder = _ENCODERS.get(spec)
        if encoder is None:
            apply_threads()
            encoder = _ENCODERS[spec] = load_encoder(spec)
        return encoder


def _open(ref: GroupRef, encoder: Encoder | None) -> tuple[Encoder, GroupWriter]:
    """The encoder (the runner's, or this worker's, checked once to build the planned group's identity) and
    the group to write."""
    check = (ref.spec, ref.views, ref.dtype, ref.key)
    if encoder is None:
        encoder = worker_encoder(ref.spec)
    else:
        _CHECKED.add(check)  # the runner computed the key with this very encoder
    if check not in _CHECKED:
        key = encoder.key(ref.views, ref.dtype)
        if key != ref.key:  # other weights, open_clip or preprocess on this worker: never mix them in
            raise StoreError(f"worker pid {os.getpid()}: its encoder has identity {key}, but the driver planned "
                             f"group {ref.key}; install the same open_clip/torch and weights on every worker")
        _CHECKED.add(check)
    return encoder, FeatureStore(ref.store, writable=True).writer(ref.key)


# -- encode and write ----------------------------------------------------------------------------------
class _UnitBuffer:
    """Collects one unit's rows as they are encoded; written once all are in."""

    def __init__(self, plan: UnitPlan, n_views: int, dim: int) -> None:
        self.plan = plan
        self.image = np.full((len(plan.ids), n_views, dim), np.nan, dtype=np.float32)
        self.left = len(plan.ids)
        self.bad: dict[int, str] = {}


def encode_object_units(encoder: Encoder, group: GroupWriter, plans: Sequence[UnitPlan],
                        decode: Callable[[list[str]], Decoded], batch_size: int, skip_bad: bool,
                        on_batch: Callable[[int], None] | None = None) -> dict[str, str]:
    """Encode and write whole object units; returns the bad objects (id -> reason) when skipping.

    `decode(ids)` yields `(position, views, error)` in order. A batch closes at `batch_size` images and at
    every unit's end, so a unit's values never depend on its neighbours."""
    buffers = [_UnitBuffer(p, group.n_views, group.image_dim) for p in plans]
    items = [(b, offset) for b in buffers for offset in range(len(b.plan.ids))]
    pending: list[tuple[_UnitBuffer, int, torch.Tensor]] = []
    bad: dict[str, str] = {}

    def done(buf: _UnitBuffer) -> None:
        buf.left -= 1
        if buf.left == 0:
            group.write_objects(buf.plan, buf.image, buf.bad)

    def flush() -> None:
        check_interrupt()  # between forward batches: a Ctrl-C a library swallowed stops here
        if not pending:
            return
        feats = encoder.encode_images(torch.cat([t for _, _, t in pending]))
        feats = feats.reshape(len(pending), group.n_views, -1)
        for (buf, offset, _), row in zip(pending, feats, strict=True):
            buf.image[offset] = row
            done(buf)
        if on_batch is not None:
            on_batch(len(pending) * group.n_views)
        pending.clear()

    ids = [b.plan.ids[o] for b, o in items]
    for i, views, error in decode(ids):
        buf, offset = items[i]
        if pending and pending[0][0] is not buf:
            flush()
        if error is not None:
            if not skip_bad:
                raise BadInputError(error)
            buf.bad[offset] = bad[ids[i]] = error
            done(buf)
            continue
        pending.append((buf, offset, views.to(encoder.device, non_blocking=True)))  # from pinned memory: async
        if len(pending) * group.n_views >= batch_size:
            flush()
    flush()
    return bad


def encode_text_units(encoder: Encoder, group: GroupWriter, plans: Sequence[UnitPlan]) -> int:
    """Encode the units' texts in one forward pass and write each unit; returns how many were truncated."""
    feats = encoder.encode_texts([t for p in plans for t in p.ids])
    start = 0
    for plan in plans:
        group.write_texts(plan, feats.rows(start, start + len(plan.ids)))
        start += len(plan.ids)
    return feats.n_truncated
