"""Extraction: sources -> encoder -> store, resumable at unit granularity, locally or on a cluster.

`run_extract` is the one runner: it plans the units under the group lock, builds the text and object jobs
once (`jobs`), and hands them with the worker function `jobs.run_job` to a mapper: the builtin `map` here,
or a `cluster.DaskMapper` whose tasks run on dask workers. The store decides the group's layout (`GroupSpec`);
decoding (`decode`) and writing (`store.GroupWriter`) are the jobs' business.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from snare_features.encoders import Encoder, EncoderSpec, load_encoder
from snare_features.errors import BadInputError, NoStoreError
from snare_features.interrupts import check as check_interrupt
from snare_features.jobs import GroupRef, JobResult, ObjectJob, TextJob, object_jobs, run_job, text_jobs
from snare_features.sources import ViewSource, annotation_objects, annotation_texts, load_annotations
from snare_features.store import DEFAULT_STORE, DTYPES, FeatureStore, GroupReader, GroupSpec, GroupWriter, UnitPlan
from snare_features.store import package_versions as versions_of

Mapper = Callable[[Callable[..., JobResult], Iterable[TextJob | ObjectJob]], Iterable[JobResult]]


@dataclass
class ExtractConfig:
    """Everything one `snare-feat extract` run needs."""

    source: ViewSource | None = None
    annotations: list[Path] = field(default_factory=list)
    encoder: EncoderSpec = field(default_factory=EncoderSpec)
    store: str = DEFAULT_STORE
    dtype: str = "float16"
    batch_size: int = 64  # images per forward pass
    workers: int | None = None  # spawned decoding processes; None: 0 on CPU (a decoding thread), cores-1 on CUDA
    skip_bad: bool = False
    force: bool = False
    retry_bad: bool = False  # re-encode only the units holding rows recorded as bad (a fixed view file)
    unit_rows: dict[str, int] | None = None  # override chunk/unit lengths (tests, tuning)
    progress: bool = True
    group_views: tuple[int, ...] | None = None  # an existing group's views: annotations alone add texts to it
    encoder_training: dict[str, Any] | None = None  # how a stand-in encoder was trained (the demo's warm-up record)

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise BadInputError(f"--dtype {self.dtype!r}: choose {' or '.join(DTYPES)}")
        if self.batch_size < 1:
            raise BadInputError(f"--batch-size {self.batch_size}: must be at least 1")
        if self.workers is not None and self.workers < 0:
            raise BadInputError(f"--workers {self.workers}: must be 0 (a decoding thread) or more")
        if self.group_views is not None and self.source is not None and self.source.views != self.group_views:
            raise BadInputError(f"--views {list(self.source.views)}: the group has views {list(self.group_views)}")

    @property
    def views(self) -> tuple[int, ...]:
        """The group's views: those of the views source, or the existing group's (`group_views`)."""
        if self.group_views is not None:
            return self.group_views
        return self.source.views if self.source else ()


@dataclass
class ExtractSummary:
    encoder_key: str
    store: str
    objects_encoded: int = 0
    objects_skipped: int = 0
    objects_bad: int = 0
    texts_encoded: int = 0
    texts_skipped: int = 0
    texts_truncated: int = 0
    images: int = 0
    seconds: float = 0.0
    bad: dict[str, str] = field(default_factory=dict)
    devices: dict[str, dict[str, int]] = field(default_factory=dict)  # where the units were encoded, and how many

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["images_per_s"] = round(self.images / self.seconds, 2) if self.seconds else 0.0
        return out


def group_spec(encoder: Encoder, cfg: ExtractConfig) -> GroupSpec:
    """The store group this encoder's features go in: its sizes, and the identity and facts a reader of the
    store needs to know what the features are, with the portable record of where the encoder came from (the
    weights' absolute path and sha256, the open_clip config: `encoder_record`)."""
    from snare_features.encoder_record import record

    return GroupSpec(
        views=cfg.views, image_dim=encoder.image_dim, text_width=encoder.text_width, embed_dim=encoder.image_dim,
        max_tokens=encoder.context_length, dtype=cfg.dtype, unit_rows=cfg.unit_rows, description={
            "model": encoder.spec.model,
            "model_name": encoder.model_name,
            "pretrained": encoder.spec.pretrained,
            "precision": encoder.spec.precision,
            "identity": encoder.identity(cfg.views, cfg.dtype),
            "weights_hash": encoder.weights_hash,
            **record(encoder.spec, encoder.model_name, encoder.model_config),
            "versions": versions_of("snare-feat", "open_clip_torch", "torch", "zarr", "numpy"),
        } | ({"encoder_training": cfg.encoder_training} if cfg.encoder_training else {}))


def open_encoder_group(cfg: ExtractConfig, encoder: Encoder, key: str | None = None) -> GroupWriter:
    """Create (or reopen) the encoder's group in the store."""
    key = key or encoder.key(cfg.views, cfg.dtype)
    return FeatureStore(cfg.store, writable=True).create_group(key, group_spec(encoder, cfg))


def requested(cfg: ExtractConfig) -> tuple[list[str], list[str]]:
    """Object ids and unique annotation texts this run must cover."""
    annotations = [a for path in cfg.annotations for a in load_annotations(path)]
    if annotations:
        objects = annotation_objects(annotations)
    else:
        objects = cfg.source.object_ids() if cfg.source else []
    return (objects if cfg.source else []), annotation_texts(annotations)


def begin_extract(cfg: ExtractConfig, encoder: Encoder, object_ids: list[str], texts: list[str],
                  summary: ExtractSummary) -> GroupWriter | None:
    """The group to write, or None when a read-only look finds everything already stored (so a read-only
    shared store serves a rerun without a write). A first run checks every object's views before it
    creates the group, so a bad input never leaves an empty group behind."""
    existing = _existing_group(cfg.store, summary.encoder_key)
    if existing is not None and not cfg.force and not cfg.retry_bad and existing.pending_force() is None:
        objects, stored_texts = existing.rows("object"), existing.rows("text")
        if all(o in objects for o in object_ids) and all(t in stored_texts for t in texts):
            summary.objects_skipped, summary.texts_skipped = len(object_ids), len(texts)
            return None
    if existing is None and cfg.source is not None and not cfg.skip_bad:
        cfg.source.check_objects(object_ids)
    return open_encoder_group(cfg, encoder, summary.encoder_key)


def _existing_group(url: str, key: str) -> GroupReader | None:
    try:
        store = FeatureStore(url)
    except NoStoreError:
        return None
    return store.group(key) if key in store.keys() else None


def plan_extract(cfg: ExtractConfig, group: GroupWriter, object_ids: list[str], texts: list[str],
                 summary: ExtractSummary) -> tuple[list[UnitPlan], list[UnitPlan], list[str]]:
    """Under the group lock: the text and object units to write, and the objects to encode (checked to
    have their views unless bad ones are skipped). Counts what is already stored into `summary`."""
    text_plans, summary.texts_skipped = group.plan("text", texts, cfg.force)
    object_plans, summary.objects_skipped = group.plan("object", object_ids, cfg.force, cfg.retry_bad)
    todo = [i for p in object_plans for i in p.ids]
    if cfg.source is not None and not cfg.skip_bad:
        cfg.source.check_objects(todo)
    return text_plans, object_plans, todo


def run_extract(cfg: ExtractConfig, encoder: Encoder | None = None, mapper: Mapper | None = None) -> ExtractSummary:
    """Encode everything the config asks for that the store does not hold yet.

    `mapper` runs the jobs: None (the builtin `map`, in this process, with the encoder loaded here) or a
    `cluster.DaskMapper` (one unit a task on dask workers, each loading the encoder once). Both call
    `jobs.run_job` on the same jobs, so both write the same store."""
    started = time.perf_counter()
    distributed = getattr(mapper, "distributed", False)
    object_ids, texts = requested(cfg)
    encoder = encoder or load_encoder(cfg.encoder)
    summary = ExtractSummary(encoder_key=encoder.key(cfg.views, cfg.dtype), store=cfg.store)
    group = begin_extract(cfg, encoder, object_ids, texts, summary)
    if group is None:
        summary.seconds = time.perf_counter() - started
        return summary
    # encoder.spec: its precision resolved here (auto made concrete), so every worker computes the planned group
    ref, source = GroupRef(cfg.store, group.key, encoder.spec, cfg.views, cfg.dtype), cfg.source
    if distributed:  # paths every worker reaches; workers build their own encoder
        from snare_features.cluster import shared_path, shared_url

        ref = replace(ref, store=shared_url(cfg.store), spec=portable_spec(encoder.spec))
        source = replace(source, root=Path(shared_path(source.root))) if source else None
    context_length, workers = encoder.context_length, _decode_workers(cfg, encoder)
    with group.store.lock(group.key):
        text_plans, object_plans, todo = plan_extract(cfg, group, object_ids, texts, summary)
        jobs: list[TextJob | ObjectJob] = [*text_jobs(ref, text_plans)]
        if object_plans:
            jobs += object_jobs(ref, source, object_plans, cfg.batch_size, cfg.skip_bad,
                                units_per_job=1 if distributed else None, workers=0 if distributed else workers)
        n_texts = sum(len(p.ids) for p in text_plans)
        with tqdm(total=n_texts, desc="texts", unit="txt", disable=not cfg.progress or not n_texts) as texts_bar, \
                tqdm(total=len(todo) * group.n_views, desc="images", unit="img",
                     disable=not cfg.progress or not todo) as images_bar:
            fn = run_job if distributed else partial(run_job, encoder=encoder, on_images=images_bar.update)
            del encoder  # on a cluster the driver needed it for the key only
            results: list[JobResult] = []
            stream = (mapper or map)(fn, jobs)
            try:
                for result in stream:
                    check_interrupt()
                    result.raise_error()
                    results.append(result)
                    if result.kind == "text":
                        texts_bar.update(result.rows)
                    elif distributed:
                        images_bar.update(result.images)
            finally:
                getattr(stream, "close", lambda: None)()  # a cluster cancels (and drains) what is left
        if cfg.force or cfg.retry_bad:
            group.finish_force()  # every unit is written: nothing is left to resume
        summary.devices = encoded_on(results)
        if summary.devices:
            group.record_extraction(summary.devices)
    summary.texts_encoded = n_texts
    summary.texts_truncated = sum(r.truncated for r in results)
    if summary.texts_truncated:
        warnings.warn(f"{summary.texts_truncated} annotation(s) were longer than the {context_length}-token "
                      "context and were truncated", stacklevel=2)
    order = {p.unit: i for i, p in enumerate(object_plans)}
    for r in sorted((r for r in results if r.kind == "object"), key=lambda r: order[r.units[0]]):
        summary.bad.update(r.bad)  # in plan order, however the tasks finished
    summary.objects_bad = len(summary.bad)
    summary.objects_encoded = len(todo) - summary.objects_bad
    summary.images = summary.objects_encoded * group.n_views
    summary.seconds = time.perf_counter() - started
    return summary


def encoded_on(results: Sequence[JobResult]) -> dict[str, dict[str, int]]:
    """Objects and texts encoded per device (one line per worker device, `runtime.describe_device`)."""
    devices: dict[str, dict[str, int]] = {}
    for r in results:
        counts = devices.setdefault(r.device or "unknown", {"objects": 0, "texts": 0})
        counts["objects" if r.kind == "object" else "texts"] += r.rows - (len(r.bad) if r.kind == "object" else 0)
    return devices


def _decode_workers(cfg: ExtractConfig, encoder: Encoder) -> int:
    """Spawned decoding processes: as asked, else 0 on CPU and cores-1 (at most 8) beside a GPU. On CPU the
    thread (about 150 images/s on one core, 512x512 PNGs to ViT-B-32's uint8 input) outruns the encoder
    (10-50 images/s) and workers would cost seconds of start-up on the encoder's own cores; a GPU encoder takes
    thousands of images/s, which only several decoding processes can feed."""
    if cfg.workers is not None:
        return cfg.workers
    return min(8, (os.cpu_count() or 2) - 1) if encoder.device.type == "cuda" else 0


def portable_spec(spec: EncoderSpec) -> EncoderSpec:
    """The spec with local file paths made absolute, for workers whose working directory differs."""
    from snare_features.cluster import shared_path

    model = shared_path(spec.model) if spec.model.endswith(".json") else spec.model
    pretrained = spec.pretrained
    if pretrained.startswith("local-dir:"):
        pretrained = "local-dir:" + shared_path(pretrained.removeprefix("local-dir:"))
    elif pretrained.lower() != "none":
        pretrained = shared_path(pretrained)
    return replace(spec, model=model, pretrained=pretrained)
