"""'Which one?' on new photos: a trained run, a sentence and photos of two or more objects -> the object meant.

`Grounder.load(RUN)` loads the run's best checkpoint and the very encoder its features came from (the run records
its store group; the group records the encoder: `encoder_record.load_group_encoder`, refused unless it rebuilds
the group's identity key). `which(sentence, objects)` encodes the photos and the sentence as extraction encoded the
store's rows (the encoder's own preprocess and precision; features rounded through the group's dtype, as the store
round trip does), and scores them with the run's model: on the screenshots a store row came from, the
probabilities equal `eval`'s for that entry (to float rounding). All models pool each object's views with a max,
so objects may have any number of photos (padding is masked, `view_pad`). Which photos are used (`views`): by
default the run's own views (its group's, e.g. 6-13) where an object's photo files follow ShapeNetSem's
`<id>-<k>.png` naming (a screenshot folder holds views 0-13, and runs are trained and scored on 6-13), otherwise
every photo given; `views="all"` takes every photo, a tuple of view numbers those files. `Answer.photos` names them.

Photos: paths, PIL images, or uint8 arrays H x W (grey), H x W x 3 (RGB, not OpenCV's BGR) or H x W x 4 (RGBA),
decoded by load_rgb's rules (16-bit scaled to 8 bits, alpha composited on white, palette transparency, the pixel
limit read from the header) after EXIF orientation (files and PIL images). Arrays never touch the disk.

With `cache=STORE`, each photo's feature is kept in STORE's group of the run's encoder (object id `photo-<blake2b
of the file's or array's bytes, or of a PIL image's RGB pixels>`, the feature in every view slot of its row),
written under the group lock; a photo found there is not encoded again. Without it nothing is written anywhere.

Thread safety: one Grounder serves concurrent `which` calls from threads of one process; photos are read and
decoded outside its lock, encoding, the forward pass and cache writes inside (one call at a time on the shared
encoder and model).
"""

from __future__ import annotations

import glob
import hashlib
import io
import os
import re
import threading
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, ImageOps

from magic_model.device import autocast, resolve_device, resolve_precision
from magic_model.rundir import BEST
from snare_features.decode import preprocess_sizes
from snare_features.errors import BadInputError, LockedError, NoStoreError, SnareFeatError, StoreError
from snare_features.fileio import atomic_write, open_regular, output_file, read_bytes
from snare_features.sources import (
    DEFAULT_MAX_PIXELS,
    IMAGE_SUFFIXES,
    PIL_DECODE_ERRORS,
    Resized,
    check_size,
    check_text,
    list_images,
    natural_order,
    open_image,
    to_rgb,
)
from snare_features.store.summary import PHOTO_PREFIX  # object ids of cached photos (info counts them apart)

PHOTO_SUFFIXES = IMAGE_SUFFIXES  # sources.list_images: one rule for photos and --views-dir views
ENCODE_BATCH = 64  # images per encoder forward pass, as extraction's default
DECODE_THREADS = 4  # at most, fewer on fewer cores
ImageLike = Any  # str | os.PathLike | PIL.Image.Image | np.ndarray | Photo
VIEW_NAME = re.compile(r"(?P<object>.+)-(?P<view>[0-9]{1,5})")  # a file stem `<id>-<k>`: ShapeNetSem's screenshots
ViewChoice = str | Sequence[int] | None  # None: the run's views where files are named by view; "all"; view numbers


# -- photos ---------------------------------------------------------------------------------------------------
def _check_pixels(width: int, height: int, name: str, max_pixels: int, resized: Resized | None) -> None:
    check_size(name, width, height, max_pixels, resized, "make it smaller or raise the limit (max_pixels)")


class Photo:
    """One photo of an object: a file, a PIL image or a uint8 array, named for messages. Its `id` (the cache key)
    hashes the file's bytes, the array's shape, dtype and bytes, or a PIL image's RGB pixels as the encoder sees
    them (a palette image's indices alone would make a red and a blue image one); `rgb()` decodes it."""

    def __init__(self, source: ImageLike, name: str | None = None) -> None:
        if isinstance(source, Photo):
            source = source.source
        self.source = source
        self.is_path = isinstance(source, (str, os.PathLike))
        if not self.is_path and not isinstance(source, (Image.Image, np.ndarray)):
            raise BadInputError(f"{name or 'photo'}: a {type(source).__name__}; give a path, a PIL image or a "
                                "uint8 numpy array (H x W, H x W x 3 RGB or H x W x 4 RGBA)")
        self.name = str(source) if self.is_path else (name or "photo")
        self._id: str | None = None
        self._bytes: bytes | None = None
        self._rgb: Image.Image | None = None

    def _read(self) -> bytes:
        if self._bytes is None:
            self._bytes = read_bytes(self.source, "photo")
        return self._bytes

    @property
    def id(self) -> str:
        """`photo-<blake2b-128 hex>` of the photo's bytes: its object id in the cache."""
        if self._id is None:
            digest = hashlib.blake2b(digest_size=16)
            if self.is_path:
                digest.update(self._read())
            elif isinstance(self.source, np.ndarray):
                a = np.ascontiguousarray(self.source)
                digest.update(f"ndarray:{a.dtype.str}:{a.shape}:".encode())
                digest.update(a.tobytes())
            else:  # what the encoder sees: a palette image's colours, its transparency, its orientation
                rgb = self.rgb(max_pixels=1 << 62)  # in memory already: the pixel limit guards decoding files
                digest.update(f"pil-rgb:{rgb.size}:".encode())
                digest.update(rgb.tobytes())
            self._id = PHOTO_PREFIX + digest.hexdigest()
        return self._id

    def rgb(self, max_pixels: int = DEFAULT_MAX_PIXELS, resized: Resized | None = None) -> Image.Image:
        """The photo as 8-bit RGB, upright (EXIF orientation applied to files and PIL images); refused from its
        size when over `max_pixels`, or when `resized` (the encoder's preprocess sizes) makes more of it."""
        if isinstance(self.source, np.ndarray):
            return _array_rgb(self.source, self.name, max_pixels, resized)
        try:
            if not self.is_path:
                _check_pixels(*_upright_size(self.source), self.name, max_pixels, resized)  # before any decoding
                if self._rgb is None:  # converted once: the cache key hashes it, the encoder reads it
                    self._rgb = _upright_rgb(self.source, self.name, 1 << 62, None)
                return self._rgb
            with (io.BytesIO(self._bytes) if self._bytes is not None else open_regular(self.source, "photo")) as f:
                img = open_image(f)  # never a format PIL hands to another program (sources.IMAGE_FORMATS)
                with img:
                    return _upright_rgb(img, self.name, max_pixels, resized)
        except FileNotFoundError:
            raise BadInputError(f"{self.name}: photo not found; check the path") from None
        except IsADirectoryError:
            raise BadInputError(f"{self.name}: a folder, not a photo; give its photos as one object") from None
        except Image.DecompressionBombError as err:
            raise BadInputError(f"{self.name}: refused by PIL as a decompression bomb ({err})") from None
        except PIL_DECODE_ERRORS as err:  # a corrupt file, as load_rgb catches
            raise BadInputError(f"{self.name}: not a readable image ({err}); replace the file or leave it "
                                "out") from None


def _upright_size(img: Image.Image) -> tuple[int, int]:
    """Width and height as the encoder sees the image: an EXIF quarter turn swaps them (read from the header)."""
    width, height = img.size
    return (height, width) if img.getexif().get(0x0112, 1) in (5, 6, 7, 8) else (width, height)


def _upright_rgb(img: Image.Image, name: str, max_pixels: int, resized: Resized | None) -> Image.Image:
    _check_pixels(*_upright_size(img), name, max_pixels, resized)  # from the header, before decoding
    img.load()
    return to_rgb(ImageOps.exif_transpose(img))


def _array_rgb(a: np.ndarray, name: str, max_pixels: int, resized: Resized | None) -> Image.Image:
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)) \
            or 0 in a.shape[:2]:
        raise BadInputError(f"{name}: an array of shape {a.shape} and dtype {a.dtype}; give uint8 H x W (grey), "
                            "H x W x 3 (RGB) or H x W x 4 (RGBA)")
    _check_pixels(a.shape[1], a.shape[0], name, max_pixels, resized)
    a = np.ascontiguousarray(a[..., 0] if a.ndim == 3 and a.shape[2] == 1 else a)
    return to_rgb(Image.fromarray(a))  # uint8 H x W, H x W x 3, H x W x 4: L, RGB, RGBA


def object_photos(spec: str | Path) -> list[Path]:
    """The photos of one object: every PNG/JPEG of a folder, the files a glob pattern matches, or one file;
    sorted by name (numbers in order)."""
    text = str(spec)
    path = Path(text)
    if path.is_dir():
        files = list_images(path)
        if not files:
            raise BadInputError(f"{text}: no PNG or JPEG photos in this folder; put the object's photos there or "
                                "give a glob such as 'DIR/*.jpg'")
        return files
    if glob.has_magic(text):
        files = [Path(p) for p in glob.glob(text) if not Path(p).is_dir()]  # a FIFO or device: refused when read
        if not files:
            raise BadInputError(f"{text}: the pattern matches no file; check it (quote it so the shell leaves it "
                                "to snare-feat)")
        return natural_order(files)
    if path.exists():  # a file, or a FIFO or device that reading it refuses, naming it
        return [path]
    raise BadInputError(f"{text}: no such folder or file; give a folder of the object's photos or a glob")


def photo_view(photo: Photo) -> tuple[str, int] | None:
    """`(id, k)` of a photo file named `<id>-<k>.<ext>` (ShapeNetSem's screenshots), else None."""
    match = VIEW_NAME.fullmatch(Path(photo.source).stem) if photo.is_path else None
    return (match["object"], int(match["view"])) if match else None


def select_views(photos: list[Photo], views: ViewChoice, run_views: Sequence[int], where: str) -> list[Photo]:
    """The photos of one object to use: `views` None takes the run's views when the photos are one object's
    screenshots (files `<id>-<k>.png`, one id) holding every view of the run, else every photo; "all" every photo;
    view numbers exactly those files (each must be there, named so)."""
    if isinstance(views, str):
        if views != "all":
            raise BadInputError(f"views {views!r}: give None (the run's), 'all' or view numbers")
        return photos
    by_view: dict[int, Photo] = {}
    ids = set()
    for p in photos:
        named = photo_view(p)
        k = named[1] if named else None
        ids.add(named[0] if named else None)
        if k is None or k in by_view or len(ids) > 1:  # not one object's screenshots: the selection cannot apply
            if views is None:
                return photos
            raise BadInputError(f"{where}: {p.name} is not named <id>-<view>.png with the others' id (or repeats a "
                                "view); --views picks screenshot files by their view number: give --views all for "
                                "these photos")
        by_view[k] = p
    if views is None:
        return [by_view[k] for k in run_views] if run_views and set(run_views) <= set(by_view) else photos
    missing = [k for k in views if k not in by_view]
    if missing:
        raise BadInputError(f"{where}: no photo of view(s) {', '.join(map(str, missing))} (it has views "
                            f"{', '.join(map(str, sorted(by_view)))})")
    return [by_view[k] for k in views]


# -- answers --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Answer:
    """The object meant (`choice`, an index into the objects given), `probabilities` (the softmax of the model's
    `logits`, one per object), how many photos each object used (`views`) and which (`photos`: their names, the
    file paths for files; see `select_views`), how many distinct photos were encoded and how many came from the
    cache, and the call's seconds per part (`decode`: open and the
    preprocess's CPU half, `image`: the image encoder, `text`, `model`, `cache`; for `which_many`, the whole
    call's)."""

    sentence: str
    choice: int
    probabilities: list[float]
    logits: list[float]
    views: list[int]
    encoded: int = 0
    cached: int = 0
    seconds: dict[str, float] = field(default_factory=dict)
    photos: list[list[str]] = field(default_factory=list)


@dataclass
class _Question:
    sentence: str
    photos: list[list[Photo]]


# -- the grounder ---------------------------------------------------------------------------------------------
class Grounder:
    """A run's model and its encoder, loaded once, answering 'which one?' about photos (see the module
    docstring; thread-safe)."""

    def __init__(self, run: Path, info: dict[str, Any], cfg: Any, model: torch.nn.Module, encoder: Any,
                 group_attrs: dict[str, Any], device: torch.device, precision: str, cache: str | None,
                 max_pixels: int, batch_size: int, views: ViewChoice = None) -> None:
        self.run, self.info, self.cfg, self.model, self.encoder = run, info, cfg, model, encoder
        self.key = str(info["encoder"])
        self.group_attrs = group_attrs
        self.dtype = np.dtype(str(group_attrs.get("dtype") or "float16"))
        self.n_views = int(group_attrs["n_views"])
        self.run_views = tuple(int(v) for v in group_attrs.get("views") or ())  # the views its rows came from
        self.views = views if views is None or isinstance(views, str) else tuple(int(v) for v in views)
        self.device, self.precision, self.cache = device, precision, cache
        self.max_pixels, self.batch_size = max_pixels, batch_size
        self._lock = threading.Lock()
        # PIL decodes and resizes without the GIL: a call's photos decode side by side, one per core
        self._decoders = ThreadPoolExecutor(max(1, min(DECODE_THREADS, os.cpu_count() or 1)), "grounder-decode")

    @classmethod
    def load(cls, run_dir: str | Path, *, device: str = "auto", precision: str | None = None,
             pretrained: str | None = None, cache: str | None = None, checkpoint: str = BEST,
             max_pixels: int = DEFAULT_MAX_PIXELS, batch_size: int = ENCODE_BATCH, views: ViewChoice = None
             ) -> Grounder:
        """The run's `checkpoint` (best validation) and its encoder, on `device`, the model in `precision`
        (default: the run's, resolved for the device; the encoder keeps its group's). `pretrained`: where the
        encoder's weights are now, when they moved (checked against the group's record and identity key).
        `cache`: a feature store for encoded photos (see the module docstring). `views`: which photos of each
        object are used (`select_views`; default: the run's views where the files are named by view)."""
        from magic_model.run import Run
        from snare_features.encoder_record import load_group_encoder

        run = Path(run_dir)
        opened = Run.open(run)  # config.json, read once
        info = opened.info
        if not (run / checkpoint).is_file():
            raise BadInputError(f"{run}: no {checkpoint} (the best checkpoint): the run has not finished an epoch; "
                                f"finish it with `snare-feat train --resume {run}`, or give a finished run")
        group = _run_group(run, info, cache)
        dev = resolve_device(device)
        cfg, model = opened.config, opened.load_model(checkpoint, device=str(dev))
        precision = resolve_precision(precision or cfg.precision, dev)
        try:
            encoder = load_group_encoder(group, pretrained=pretrained, device=str(dev))
        except SnareFeatError as err:
            raise type(err)(f"{run} expects encoder {info['encoder']} (its features' store group): {err}") from None
        found = {"image_dim": encoder.image_dim, "text_width": encoder.text_width, "embed_dim": encoder.image_dim}
        if found != info["dims"]:
            raise BadInputError(f"{run}: its config records input sizes {info['dims']}, but encoder {group.key} "
                                f"gives {found}; was config.json replaced?")
        return cls(run, info, cfg, model, encoder, dict(group.attrs), dev, precision, cache, max_pixels, batch_size,
                   views)

    def __repr__(self) -> str:
        return (f"Grounder({str(self.run)!r}, model={self.cfg.model}, encoder={self.key}, device={self.device}, "
                f"precision={self.precision}, cache={self.cache!r})")

    # -- the API ------------------------------------------------------------------------------------------
    def which(self, sentence: str, objects: Sequence[Sequence[ImageLike]]) -> Answer:
        """Which of `objects` (each a list of its photos, any number, at least 2 objects) the sentence means."""
        return self.which_many([(sentence, objects)])[0]

    def which_many(self, questions: Sequence[tuple[str, Sequence[Sequence[ImageLike]]]]) -> list[Answer]:
        """Several questions at once: their photos encoded in batches, their sentences in one pass, the models'
        forward in batches of questions with the same number of objects. Answers in the questions' order."""
        seconds = dict.fromkeys(("decode", "image", "text", "model", "cache"), 0.0)
        qs = [self._question(i, q, len(questions)) for i, q in enumerate(questions)]
        if not qs:
            return []
        unique: dict[str, Photo] = {}
        for q in qs:
            for photos in q.photos:
                for p in photos:
                    unique.setdefault(self._photo_key(p), p)
        cached: dict[str, np.ndarray] = {}
        if self.cache is not None:
            t = time.perf_counter()
            cached = self._cache_lookup(list(unique))
            seconds["cache"] += time.perf_counter() - t
        todo = [k for k in unique if k not in cached]
        transform = self.encoder.decode_transform
        sizes = preprocess_sizes(transform)  # a photo it would resize past max_pixels is refused before decoding
        fresh: list[np.ndarray] = []
        for start in range(0, len(todo), self.batch_size):  # decode a batch outside the lock, encode it inside
            t = time.perf_counter()
            pixels = list(self._decoders.map(lambda k: transform(unique[k].rgb(self.max_pixels, sizes)),
                                             todo[start:start + self.batch_size]))
            seconds["decode"] += time.perf_counter() - t
            with self._lock:
                t = time.perf_counter()
                fresh.extend(self.encoder.encode_images(torch.stack(pixels)))
                seconds["image"] += time.perf_counter() - t
        with self._lock:
            t = time.perf_counter()
            texts = self._encode_texts(list(dict.fromkeys(q.sentence for q in qs)))
            seconds["text"] += time.perf_counter() - t
            feats = {**cached, **dict(zip(todo, fresh, strict=True))}
            t = time.perf_counter()
            logits = self._score(qs, feats, texts)
            seconds["model"] += time.perf_counter() - t
            if self.cache is not None and todo:
                t = time.perf_counter()
                self._cache_write(todo, fresh)
                seconds["cache"] += time.perf_counter() - t
        answers = []
        for q, row in zip(qs, logits, strict=True):
            keys = {self._photo_key(p) for photos in q.photos for p in photos}
            answers.append(Answer(q.sentence, int(row.argmax()), torch.softmax(row, dim=0).tolist(), row.tolist(),
                                  [len(photos) for photos in q.photos], encoded=len(keys - cached.keys()),
                                  cached=len(keys & cached.keys()), seconds=dict(seconds),
                                  photos=[[p.name for p in photos] for photos in q.photos]))
        return answers

    # -- steps --------------------------------------------------------------------------------------------
    def _question(self, i: int, question: Any, n: int) -> _Question:
        where = f"question {i}: " if n > 1 else ""
        try:
            sentence, objects = question
        except (TypeError, ValueError):
            raise BadInputError(f"{where}expected (sentence, objects), got {type(question).__name__}") from None
        if not isinstance(sentence, str) or not sentence.strip():
            raise BadInputError(f"{where}the sentence is empty; say which object you mean, e.g. \"the taller one\"")
        try:
            check_text(sentence)
        except BadInputError as err:
            raise BadInputError(f"{where}the sentence {err}") from None
        single = isinstance(objects, (str, bytes, os.PathLike, np.ndarray, Image.Image, Photo))
        try:
            objects = [objects] if single else list(objects)
        except TypeError:
            raise BadInputError(f"{where}objects: a {type(objects).__name__}; give a list of objects, each a list of "
                                "its photos") from None
        if len(objects) < 2:
            raise BadInputError(f"{where}{len(objects)} object(s) given; give at least 2 objects to choose between, "
                                "each a list of its photos (--object DIR for each)")
        photos = []
        for j, views in enumerate(objects):
            if isinstance(views, (str, os.PathLike, np.ndarray, Image.Image, Photo)):
                views = [views]
            views = list(views)
            if not views:
                raise BadInputError(f"{where}object {j} has no photos; give at least one photo of every object")
            given = [Photo(v, f"{where}object {j} photo {k}") for k, v in enumerate(views)]
            photos.append(select_views(given, self.views, self.run_views, f"{where}object {j}"))
        return _Question(sentence, photos)

    def _photo_key(self, photo: Photo) -> str:
        """What makes two photos of a call one: with a cache the content hash (its key there); without one, no
        hashing: the same file path, or the very same array or PIL image object."""
        if self.cache is not None:
            return photo.id
        return f"path:{os.path.abspath(photo.source)}" if photo.is_path else f"object:{id(photo.source)}"

    def _round(self, x: np.ndarray) -> torch.Tensor:
        """float32 features as the store returns them: through the group's dtype and back."""
        return torch.from_numpy(np.asarray(x, dtype=np.float32).astype(self.dtype).astype(np.float32))

    def _encode_texts(self, sentences: list[str]) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """sentence -> (tokens (length, width), pooled (embed,)), rounded as stored."""
        from snare_features.jobs import TEXT_BATCH

        out = {}
        for start in range(0, len(sentences), TEXT_BATCH):
            chunk = sentences[start:start + TEXT_BATCH]
            feats = self.encoder.encode_texts(chunk)
            for i, s in enumerate(chunk):
                n = int(feats.lengths[i])
                out[s] = (self._round(feats.tokens[i, :n]), self._round(feats.pooled[i]))
        return out

    @torch.no_grad()
    def _score(self, qs: list[_Question], feats: dict[str, np.ndarray],
               texts: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> list[torch.Tensor]:
        """Logits per question: batches of questions with the same number of objects, views padded to the
        batch's most (`view_pad`, passed only when some object has fewer), tokens padded as the dataset does."""
        self.model.eval()
        rounded = {k: self._round(v) for k, v in feats.items()}
        logits: list[torch.Tensor | None] = [None] * len(qs)
        by_objects: dict[int, list[int]] = {}
        for i, q in enumerate(qs):
            by_objects.setdefault(len(q.photos), []).append(i)
        step = max(1, int(getattr(self.cfg, "eval_batch_size", 256)))
        for m, members in by_objects.items():
            for start in range(0, len(members), step):
                batch = members[start:start + step]
                k = max(len(p) for i in batch for p in qs[i].photos)
                length = max(texts[qs[i].sentence][0].shape[0] for i in batch)
                first = next(iter(rounded.values()))
                images = torch.zeros(len(batch), m, k, first.shape[-1])
                view_pad = torch.ones(len(batch), m, k, dtype=torch.bool)
                tokens = torch.zeros(len(batch), length, self.encoder.text_width)
                token_pad = torch.ones(len(batch), length, dtype=torch.bool)
                pooled = torch.zeros(len(batch), texts[qs[batch[0]].sentence][1].shape[0])
                for b, i in enumerate(batch):
                    for j, photos in enumerate(qs[i].photos):
                        images[b, j, :len(photos)] = torch.stack([rounded[self._photo_key(p)] for p in photos])
                        view_pad[b, j, :len(photos)] = False
                    tok, pool = texts[qs[i].sentence]
                    tokens[b, :len(tok)] = tok
                    token_pad[b, :len(tok)] = False
                    pooled[b] = pool
                args = [t.to(self.device) for t in (images, tokens, token_pad, pooled)]
                if view_pad.any():
                    args.append(view_pad.to(self.device))
                with autocast(self.device, self.precision):
                    out = self.model(*args).float().cpu()
                for b, i in enumerate(batch):
                    logits[i] = out[b]
        return logits  # type: ignore[return-value]

    # -- the cache ----------------------------------------------------------------------------------------
    def _cache_lookup(self, keys: list[str]) -> dict[str, np.ndarray]:
        """Features of the photos the cache store holds (view 0 of their rows; every view holds the same)."""
        from snare_features.store import FeatureStore

        try:
            store = FeatureStore(self.cache)
            if self.key not in store.keys():
                return {}
            group = store.group(self.key)
            rows = group.rows("object")
            hits = [k for k in keys if k in rows]
            if not hits:
                return {}
            images = group.read_images(hits)[:, 0]
        except StoreError:  # no store there yet (or one that cannot be read: the write says why)
            return {}
        return {k: np.asarray(v, dtype=np.float32) for k, v in zip(hits, images, strict=True)}

    def _cache_write(self, keys: list[str], feats: list[np.ndarray]) -> None:
        """Each photo's feature in every view slot of its row, under the group lock (a live writer holding it:
        a warning, and the answer goes without caching)."""
        from snare_features.store import FeatureStore, GroupSpec

        by_key = dict(zip(keys, feats, strict=True))

        def rows(ids: list[str]) -> np.ndarray:
            return np.stack([np.broadcast_to(by_key[k], (self.n_views, by_key[k].shape[-1])) for k in ids])

        try:
            store = FeatureStore(self.cache, writable=True)
            if self.key not in store.keys(fresh=True):  # the run's group, in the cache store: made like it
                store.create_group(self.key, GroupSpec.from_attrs(self.group_attrs))
            with store.lock(self.key):
                store.writer(self.key).add_objects(keys, rows)
        except (LockedError, StoreError, OSError) as err:
            warnings.warn(f"photos not cached in {self.cache}: {err}", stacklevel=3)


def _run_group(run: Path, info: dict[str, Any], cache: str | None) -> Any:
    """The store group a run's features came from (its encoder's record); when the run's store no longer holds
    it, the cache store's copy of it."""
    from snare_features.store import FeatureStore

    url, key = str(info.get("store") or ""), str(info.get("encoder") or "")
    if not key:
        raise BadInputError(f"{run}: its config.json names no encoder group; was it written by snare-feat train?")
    why = ""
    for where in dict.fromkeys(u for u in (url, cache) if u):
        try:
            store = FeatureStore(where)
            if key in store.keys():
                return store.group(key)
            found = f"it holds {', '.join(store.keys()) or 'no group'}"
        except NoStoreError:
            found = "no feature store there"
        except StoreError as err:
            found = str(err)
        why = why or f"{where}: {found}"
    raise StoreError(f"{run}: its store group {key} is gone ({why}), and with it the record of the encoder its "
                     f"features came from; restore it (`snare-feat copy SRC {url} --encoder {key}`) or pass --store "
                     f"S holding group {key}")


# -- the picture ----------------------------------------------------------------------------------------------
def render_answer(path: str | Path, answer: Answer, objects: Sequence[Sequence[ImageLike]],
                  labels: Sequence[str] | None = None, thumb: int = 128, max_pixels: int = DEFAULT_MAX_PIXELS) -> Path:
    """A PNG: the sentence as the title, one row of views per object with its probability, the choice framed."""
    from PIL import ImageDraw, ImageFont

    labels = list(labels) if labels is not None else [f"object {j}" for j in range(len(objects))]
    font, small = ImageFont.load_default(18), ImageFont.load_default(14)
    pad, label_w, title_h = 10, 220, 44
    most = max(len(v) if isinstance(v, (list, tuple)) else 1 for v in objects)
    width = pad + label_w + most * (thumb + pad) + pad
    height = title_h + len(objects) * (thumb + 3 * pad)
    canvas = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(canvas)
    title = answer.sentence if len(answer.sentence) <= 110 else answer.sentence[:107] + "..."
    draw.text((pad, pad), f"\u201c{title}\u201d", fill="black", font=font)
    for j, views in enumerate(objects):
        views = list(views) if isinstance(views, (list, tuple)) else [views]
        top = title_h + j * (thumb + 3 * pad)
        chosen = j == answer.choice
        if chosen:
            draw.rectangle([pad // 2, top, width - pad // 2, top + thumb + 2 * pad], outline=(0, 160, 60), width=5)
        p = answer.probabilities[j]
        label = labels[j] if len(labels[j]) <= 24 else "..." + labels[j][-21:]  # a path's end tells objects apart
        draw.text((2 * pad, top + pad), f"{'> ' if chosen else ''}{j}: {label}", fill="black", font=small)
        draw.text((2 * pad, top + pad + 24), f"p = {p:.3f}", fill=(0, 120, 40) if chosen else "black", font=font)
        bar = int((label_w - 3 * pad) * p)
        draw.rectangle([2 * pad, top + pad + 54, 2 * pad + bar, top + pad + 66], fill=(0, 160, 60) if chosen
                       else (150, 150, 150))
        for k, view in enumerate(views):
            img = ImageOps.contain(Photo(view, f"object {j} photo {k}").rgb(max_pixels), (thumb, thumb))
            x = pad + label_w + k * (thumb + pad)
            canvas.paste(img, (x + (thumb - img.width) // 2, top + pad + (thumb - img.height) // 2))
            draw.rectangle([x - 1, top + pad - 1, x + thumb, top + pad + thumb], outline=(200, 200, 200))
    out = output_file(path, "the picture")  # a folder there: refused naming it (not our temp file)
    buf = io.BytesIO()
    canvas.save(buf, format="PNG")
    atomic_write(out, buf.getvalue())
    return out
