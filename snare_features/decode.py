"""Reading views into the encoder's input, ahead of the encoder: a decoding thread of this process (PIL
releases the GIL; the default on CPU and on dask workers, which may not spawn), or a pool of spawned DataLoader
workers (`--workers N`) that stays up for the whole job. Either way objects come back in order, a bad one as
its error message.

What the decoder produces is uint8 whenever the encoder's preprocess splits (`split_preprocess`): the decoder
runs its CPU half (resize, centre crop, RGB: the preprocess's own parameters, on the PIL image as torchvision
does) and stops where ToTensor would turn the uint8 pixels into floats; `Uint8Preprocess.normalise` does the
rest (float, /255, Normalize's mean and std) on the encoder's device. So a quarter of float32's bytes cross the
process boundary and go to the GPU, and the values are the preprocess's own (the split is checked against it
before use). A preprocess holding anything not recognised is applied whole, in float32, as before.
"""

from __future__ import annotations

import ctypes
import logging
import queue
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
from PIL import Image

from snare_features.errors import BadInputError
from snare_features.runtime import quiet_openmp
from snare_features.sources import ViewSource, load_rgb

Decoded = Iterator[tuple[int, torch.Tensor | None, str | None]]  # (position, views, error) in order
Transform = Callable[[Image.Image], torch.Tensor]  # one RGB view -> (3, H, W): uint8, or float32 preprocessed

log = logging.getLogger(__name__)


# -- the preprocess, split at ToTensor ---------------------------------------------------------------------
# The CPU steps below are plain PIL with parameters read off the torchvision transforms (the same calls
# torchvision makes for a PIL image), so decoding workers never import torchvision or open_clip (~2.5 s of a
# worker's start-up). `split_preprocess` checks them against the preprocess itself before they are used.
class _Resize:
    """torchvision Resize on a PIL image: `size` an int (shorter edge) or (h, w)."""

    def __init__(self, size: int | tuple[int, int], resample: int) -> None:
        self.size, self.resample = size, resample

    def output_size(self, w: int, h: int) -> tuple[int, int]:
        """(width, height) of the resized image."""
        if isinstance(self.size, int):  # torchvision's _compute_resized_output_size, no max_size
            short, long = (w, h) if w <= h else (h, w)
            new_short, new_long = self.size, int(self.size * long / short)
            return (new_short, new_long) if w <= h else (new_long, new_short)
        new_h, new_w = self.size
        return new_w, new_h

    def __call__(self, img: Image.Image) -> Image.Image:
        new_w, new_h = self.output_size(*img.size)
        if (new_w, new_h) == img.size:
            return img
        return img.resize((new_w, new_h), self.resample)


class _CenterCrop:
    """torchvision CenterCrop on a PIL image (zero-padded first when the image is smaller than the crop)."""

    def __init__(self, size: tuple[int, int]) -> None:
        self.size = size

    def output_size(self, w: int, h: int) -> tuple[int, int]:
        """(width, height) of the largest image made: the padded one, when the image is smaller than the crop."""
        crop_h, crop_w = self.size
        return max(w, crop_w), max(h, crop_h)

    def __call__(self, img: Image.Image) -> Image.Image:
        crop_h, crop_w = self.size
        w, h = img.size
        if crop_w > w or crop_h > h:
            left, top = (crop_w - w) // 2 if crop_w > w else 0, (crop_h - h) // 2 if crop_h > h else 0
            right, bottom = (crop_w - w + 1) // 2 if crop_w > w else 0, (crop_h - h + 1) // 2 if crop_h > h else 0
            padded = Image.new(img.mode, (w + left + right, h + top + bottom), 0)
            padded.paste(img, (left, top))
            img, (w, h) = padded, padded.size
            if (crop_w, crop_h) == (w, h):
                return img
        top, left = int(round((h - crop_h) / 2.0)), int(round((w - crop_w) / 2.0))
        return img.crop((left, top, left + crop_w, top + crop_h))


class _Convert:
    """open_clip's MaybeConvertMode / _convert_to_rgb on a PIL image."""

    def __init__(self, mode: str) -> None:
        self.mode = mode

    def output_size(self, w: int, h: int) -> tuple[int, int]:
        return w, h

    def __call__(self, img: Image.Image) -> Image.Image:
        return img.convert(self.mode)


class Uint8Preprocess:
    """The encoder's preprocess in two halves. Calling it is the CPU half: a view -> (3, H, W) uint8, what
    ToTensor would have read; `normalise` is the device half: uint8 (n, 3, H, W) -> the preprocess's float32."""

    def __init__(self, steps: Sequence[Callable[[Any], Any]], mean: Sequence[float], std: Sequence[float]) -> None:
        self.steps, self.mean, self.std = tuple(steps), tuple(float(m) for m in mean), tuple(float(s) for s in std)

    def __call__(self, img: Image.Image) -> torch.Tensor:
        for step in self.steps:
            img = step(img)
        if not isinstance(img, Image.Image) or img.mode != "RGB":  # ToTensor would read something else
            raise TypeError(f"Uint8Preprocess: the steps gave {type(img).__name__} "
                            f"{getattr(img, 'mode', '')}, not an RGB PIL image")
        # numpy, not torch: in a decoding thread a torch op runs on the intra-op pool the encoder is using, and
        # on a busy machine each small op waited ~25 ms there (2 threads), against 0.2 ms on one thread
        return torch.from_numpy(np.ascontiguousarray(np.asarray(img, dtype=np.uint8).transpose(2, 0, 1)))

    def normalise(self, images: torch.Tensor) -> torch.Tensor:
        """ToTensor's `.to(float32).div(255)` then Normalize's `.sub(mean).div(std)`, on the tensor's own
        device: the same float32 operations, so the same values up to float rounding."""
        mean = torch.tensor(self.mean, dtype=torch.float32, device=images.device).view(1, -1, 1, 1)
        std = torch.tensor(self.std, dtype=torch.float32, device=images.device).view(1, -1, 1, 1)
        return images.to(torch.float32).div_(255).sub_(mean).div_(std)

    def __repr__(self) -> str:
        return f"Uint8Preprocess(steps={[type(s).__name__ for s in self.steps]}, mean={self.mean}, std={self.std})"


class _Unsplittable(Exception):
    pass


def _flatten(transform: Any) -> list[Any]:
    from torchvision.transforms import Compose

    if type(transform) is Compose:
        return [t for inner in transform.transforms for t in _flatten(inner)]
    return [transform]


def _cpu_step(t: Any) -> Callable[[Any], Any]:
    """The PIL step for one transform before ToTensor; anything not known exactly is refused."""
    from torchvision.transforms import CenterCrop, InterpolationMode, Resize
    from torchvision.transforms.functional import pil_modes_mapping

    oc = sys.modules.get("open_clip.transform")  # loaded whenever the preprocess came from open_clip
    kind = type(t)
    if kind is Resize:
        if t.max_size is not None or not isinstance(t.interpolation, InterpolationMode) \
                or t.interpolation not in pil_modes_mapping:
            raise _Unsplittable(f"{t!r}: max_size or interpolation not handled")
        size = t.size
        if isinstance(size, (list, tuple)) and len(size) == 1:
            size = size[0]
        if isinstance(size, int):
            return _Resize(size, pil_modes_mapping[t.interpolation])
        if isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(s, int) for s in size):
            return _Resize((size[0], size[1]), pil_modes_mapping[t.interpolation])
        raise _Unsplittable(f"{t!r}: size not handled")
    if kind is CenterCrop:
        h, w = t.size
        return _CenterCrop((int(h), int(w)))
    if oc is not None and kind is getattr(oc, "MaybeConvertMode", None):
        return _Convert(t.mode)
    if oc is not None and t is getattr(oc, "_convert_to_rgb", None):
        return _Convert("RGB")
    if oc is not None and kind is getattr(oc, "ResizeKeepRatio", None) and not t.random_scale_prob \
            and not t.random_aspect_prob:
        return t  # open_clip's own (PIL in, PIL out, deterministic without the random options)
    if oc is not None and kind is getattr(oc, "CenterCropOrPad", None):
        return t
    raise _Unsplittable(f"{t!r} is not a transform the split knows")


def _step_size(step: Any, w: int, h: int) -> tuple[int, int]:
    """(width, height) of the largest image one CPU step (a `_cpu_step`) makes of a w x h image."""
    if hasattr(step, "output_size"):
        return step.output_size(w, h)
    oc = sys.modules["open_clip.transform"]  # _cpu_step passes open_clip's own steps only when it is loaded
    if type(step) is oc.ResizeKeepRatio:  # its own size rule, on a zero-stride stand-in of the image's shape
        new_h, new_w = oc.ResizeKeepRatio.get_params(torch.empty(1, 1, 1).expand(1, h, w), step.size, step.longest)
        return new_w, new_h
    crop_h, crop_w = step.size  # CenterCropOrPad: padded up to the crop, then cropped
    return max(w, crop_w), max(h, crop_h)


class _Sizes:
    """The largest image (width, height) the CPU steps of a preprocess make of an image of a given size: what
    decoding it costs, known before decoding (sources.check_size). Picklable, for spawned decoding workers."""

    def __init__(self, steps: Sequence[Any]) -> None:
        self.steps = tuple(steps)

    def __call__(self, width: int, height: int) -> tuple[int, int]:
        largest, (w, h) = (width, height), (width, height)
        for step in self.steps:
            w, h = _step_size(step, w, h)
            largest = max(largest, (w, h), key=lambda s: s[0] * s[1])
        return largest


def preprocess_sizes(preprocess: Any) -> _Sizes | None:
    """The sizes `preprocess` (a Uint8Preprocess, or an open_clip/torchvision preprocess used whole) resizes an
    image to, or None when it holds a step whose sizes are not known (then only the input's pixels are bounded)."""
    if isinstance(preprocess, Uint8Preprocess):
        return _Sizes(preprocess.steps)
    try:
        from torchvision.transforms import ToTensor

        oc = sys.modules.get("open_clip.transform")
        to_tensor = (ToTensor, getattr(oc, "MaybeToTensor", ToTensor))
        steps = _flatten(preprocess)
        cut = next(i for i, t in enumerate(steps) if type(t) in to_tensor)
        return _Sizes([_cpu_step(t) for t in steps[:cut]])
    except (_Unsplittable, StopIteration, ImportError, AttributeError, TypeError, ValueError):
        return None


def _split(preprocess: Any) -> Uint8Preprocess:
    from torchvision.transforms import Normalize, ToTensor

    oc = sys.modules.get("open_clip.transform")
    to_tensor = (ToTensor, getattr(oc, "MaybeToTensor", ToTensor))
    steps = _flatten(preprocess)
    cut = [i for i, t in enumerate(steps) if type(t) in to_tensor]
    if len(cut) != 1:
        raise _Unsplittable(f"{len(cut)} ToTensor steps, not one")
    tail = steps[cut[0] + 1:]
    if len(tail) != 1 or type(tail[0]) is not Normalize:
        raise _Unsplittable(f"after ToTensor: {tail!r}, not one Normalize")
    mean, std = (tuple(np.asarray(x, dtype=np.float64).reshape(-1).tolist()) for x in (tail[0].mean, tail[0].std))
    if len(mean) not in (1, 3) or len(std) not in (1, 3) or 0.0 in std:
        raise _Unsplittable(f"Normalize mean {mean} / std {std} not handled")
    return Uint8Preprocess([_cpu_step(t) for t in steps[:cut[0]]], mean, std)


# Probe images the split must reproduce exactly (width, height): odd aspect ratios either way (crop offsets
# x.5, which Python rounds to even), larger and smaller than any model's input, and square.
_PROBES = ((332, 201), (201, 333), (97, 512), (7, 5), (64, 64), (224, 224))


def split_preprocess(preprocess: Any) -> Uint8Preprocess | None:
    """The preprocess as uint8 decoding + on-device normalisation, or None (use it whole, float32) when it holds
    a step not recognised, or when the split does not reproduce it on probe images to 1e-5."""
    try:
        split = _split(preprocess)
        rng = np.random.default_rng(0)
        probes = [Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for w, h in _PROBES]
        want = [np.asarray(preprocess(img)) for img in probes]
        cpu = [split(img) for img in probes]
        if len({tuple(c.shape) for c in cpu}) != 1:
            raise _Unsplittable("its output size depends on the input's")
        got = split.normalise(torch.from_numpy(np.stack([c.numpy() for c in cpu]))).numpy()  # one batch
        for (w, h), a, b in zip(_PROBES, want, got, strict=True):
            if a.shape != b.shape or not np.allclose(a, b, rtol=0, atol=1e-5):
                raise _Unsplittable(f"differs from the preprocess on a {w}x{h} probe")
    except Exception as why:  # _Unsplittable, or anything a step it took for known did: never guess
        log.info("preprocess used whole (float32 decoding): %s", why)
        return None
    return split


# -- decoding ------------------------------------------------------------------------------------------------
def decode_object(source: ViewSource, object_id: str, preprocess: Transform) -> torch.Tensor:
    """All chosen views of one object through `preprocess` (the encoder's `decode_transform`, or any
    image -> tensor callable): (views, 3, H, W)."""
    sizes = preprocess_sizes(preprocess)
    views = [preprocess(load_rgb(path, source.max_pixels, sizes)) for path in source.view_paths(object_id)]
    return torch.from_numpy(np.stack([v.numpy() for v in views]))  # numpy: no torch op in a decoding thread


def decode_objects(items: Sequence[tuple[ViewSource, str]], preprocess: Transform, threads: int) -> torch.Tensor:
    """Every view of every (source, object id) as one (objects, views, 3, H, W) tensor, for a job that keeps them
    all in memory (the encoder's warm-up): allocated once and filled by ``threads`` threads (PIL and numpy release
    the GIL; the copies are numpy's, no torch op in a thread), not stacked from a list, which held each view twice
    (0.8 GB of float32 views for the demo's warm-up). A bad view raises its BadInputError."""
    first = decode_object(*items[0], preprocess).numpy()
    out = np.empty((len(items), *first.shape), dtype=first.dtype)
    out[0] = first

    def fill(i: int) -> None:
        out[i] = decode_object(*items[i], preprocess).numpy()

    with ThreadPoolExecutor(max(1, threads)) as pool:
        list(pool.map(fill, range(1, len(items))))
    return torch.from_numpy(out)


def _decode_item(source: ViewSource, object_id: str, preprocess: Transform,
                 i: int) -> tuple[int, torch.Tensor | None, str | None]:
    try:
        return i, decode_object(source, object_id, preprocess), None
    except BadInputError as err:
        return i, None, str(err)


class ObjectViews(torch.utils.data.Dataset):
    """Decodes one object per item; a bad object yields its error message instead of a tensor."""

    def __init__(self, source: ViewSource, object_ids: Sequence[str], preprocess: Transform) -> None:
        self.source, self.object_ids, self.preprocess = source, list(object_ids), preprocess

    def __len__(self) -> int:
        return len(self.object_ids)

    def __getitem__(self, i: int) -> tuple[int, torch.Tensor | None, str | None]:
        return _decode_item(self.source, self.object_ids[i], self.preprocess, i)


class _KeyedViews(torch.utils.data.Dataset):
    """Items keyed (position, object id), so one pool of workers serves any list of objects."""

    def __init__(self, source: ViewSource, preprocess: Transform) -> None:
        self.source, self.preprocess = source, preprocess

    def __getitem__(self, key: tuple[int, str]) -> tuple[int, torch.Tensor | None, str | None]:
        return _decode_item(self.source, key[1], self.preprocess, key[0])


class _Keys(torch.utils.data.Sampler):
    """The keys of the current call; samplers run in this process, so a persistent pool sees each call's."""

    def __init__(self) -> None:
        self.keys: list[tuple[int, str]] = []

    def __iter__(self) -> Iterator[tuple[int, str]]:
        return iter(self.keys)

    def __len__(self) -> int:
        return len(self.keys)


def _init_worker(_: int) -> None:
    torch.set_num_threads(1)  # decoding workers must not fight the encoder for cores
    _keep_freed_memory()


def _keep_freed_memory() -> None:
    """In a fresh (spawned) process glibc hands each freed multi-MB decoding buffer back to the kernel, and the
    next view faults it in again, zeroed: ~1,300 page faults a 512x512 view, 9-11 instead of 6.5-7 CPU-ms
    (measured). Keep freed memory for reuse: allocations under 32 MiB from the heap, trimmed beyond 128 MiB."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD (its maximum on 64-bit)
        libc.mallopt(-1, 128 << 20)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


_END = object()


def prefetch_decoded(source: ViewSource, object_ids: Sequence[str], preprocess: Transform,
                     depth: int, pin: bool = False) -> Decoded:
    """Decoded objects in order, decoding in a thread of this process at most `depth` objects ahead (PIL
    releases the GIL); `pin` puts them in pinned memory (for a CUDA encoder). On CPU this beats spawned
    workers, which cost seconds of imports each and share the same cores; dask worker processes are daemonic
    and may not spawn DataLoader workers at all."""
    out: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def decode() -> None:
        try:
            for i, object_id in enumerate(object_ids):
                item: Any = _decode_item(source, object_id, preprocess, i)
                if pin and item[1] is not None:
                    item = (i, item[1].pin_memory(), None)
                if not put(item):
                    return
            put(_END)
        except BaseException as err:  # surfaces in the consumer, with its traceback
            put(err)

    thread = threading.Thread(target=decode, name="snare-decode", daemon=True)
    thread.start()
    try:
        while True:
            item = out.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


class Decoder:
    """Decodes objects' views in order, call after call (`decoder(ids)`, one call at a time).

    workers = 0: a thread of this process for each call. workers > 0: one pool of spawned DataLoader workers,
    started here and kept (persistent_workers) for every call until `close()`, so their start-up (a process
    each, importing torch: seconds) is paid once per job; they hand over the decoded views in shared memory,
    uint8 when `preprocess` is the split one, pinned when `pin` (a CUDA encoder). `ahead`: objects decoded in
    advance."""

    def __init__(self, source: ViewSource, preprocess: Transform, workers: int = 0, pin: bool = False,
                 ahead: int = 8) -> None:
        self.source, self.preprocess, self.workers, self.pin = source, preprocess, max(0, workers), pin
        self.ahead = max(1, ahead)
        self._keys = _Keys()
        self._call = 0
        self._loader: torch.utils.data.DataLoader | None = None
        if self.workers:
            quiet_openmp()  # spawned workers inherit the environment: their OpenMP threads sleep while they wait
            self._loader = torch.utils.data.DataLoader(
                _KeyedViews(source, preprocess), batch_size=None, sampler=self._keys, num_workers=self.workers,
                multiprocessing_context="spawn", worker_init_fn=_init_worker, persistent_workers=True,
                prefetch_factor=max(2, -(-self.ahead // self.workers)), pin_memory=pin)
            iter(self._loader)  # spawn now: the workers start up while this process goes on

    def __call__(self, object_ids: Sequence[str]) -> Decoded:
        self._call += 1
        if not self.workers:
            return prefetch_decoded(self.source, object_ids, self.preprocess, self.ahead, self.pin)
        if self._loader is None:
            raise RuntimeError("Decoder is closed")
        return self._from_pool(list(object_ids), self._call)

    def _from_pool(self, object_ids: list[str], call: int) -> Decoded:
        self._keys.keys = list(enumerate(object_ids))
        assert self._loader is not None
        for position, views, error in iter(self._loader):  # iter() sends the persistent workers this call's keys
            if call != self._call:
                raise RuntimeError("Decoder: a newer call took over the workers of this one")
            yield position, views, error

    def close(self) -> None:
        """Stop the workers (also done when the decoder is garbage-collected)."""
        loader, self._loader = self._loader, None
        iterator = getattr(loader, "_iterator", None)
        if iterator is not None and hasattr(iterator, "_shutdown_workers"):
            iterator._shutdown_workers()

    def __enter__(self) -> Decoder:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def iter_decoded(source: ViewSource, object_ids: Sequence[str], preprocess: Transform, workers: int,
                 pin: bool = False, ahead: int = 8) -> Decoded:
    """Decoded objects in order: `workers` spawned decoding processes beside the encoder (started for this
    call only), or with workers = 0 a decoding thread of this process; `ahead` objects are decoded in advance."""
    with Decoder(source, preprocess, min(workers, len(object_ids)), pin, ahead) as decoder:
        yield from decoder(object_ids)
