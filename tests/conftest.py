"""Shared fixtures: real SNARE annotation files, screenshot folders made with PIL in the exact
ShapeNetSem layout, and a real feature store written by the extract pipeline (tiny open_clip)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import struct
import subprocess
import sys
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from snare_features import runtime

# As the console script does, before torch loads: OpenMP threads that sleep while they wait. `make test` runs
# `pytest -n auto --dist loadgroup`, one worker process per core; each gets its share of the cores (cores / workers
# torch threads, as snare-feat gives N local workers), so the suite on a busy machine slows by its fair share, not
# 10x.
runtime.quiet_openmp()

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import torchvision  # noqa: E402, F401
from PIL import Image, ImageDraw  # noqa: E402

torch.set_num_threads(runtime.threads_per_worker(int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))))

from snare_features.encoders import EncoderSpec  # noqa: E402
from snare_features.extract import ExtractConfig, run_extract  # noqa: E402
from snare_features.fileio import is_temp  # noqa: E402
from snare_features.sources import ViewSource  # noqa: E402

# torchvision is imported above on purpose: some tests render with OSMesa in the pytest process, and
# torchvision's extension segfaults when it first loads after an OSMesa context exists (any test order).
ROOT = Path(__file__).resolve().parents[1]
SNARE = ROOT / "tests" / "data" / "snare" / "folds_adversarial"  # the real SNARE files (tests/data/snare/README.md)
TINY_CONFIG = ROOT / "tests" / "data" / "tiny-clip.json"
# MAGiC at a quarter of the authors' width, one layer (34 k parameters of 1.5 M): for the tests of training's
# plumbing (run files, resume, sweeps, clusters, refusals), which need a real MAGiC but not the authors' size; a
# 2-epoch tiny-store run takes 2-4 s instead of 10. The recipe's and the model's own tests keep the defaults.
SMALL_MAGIC = {"width": 64, "heads": 4, "feedforward": 64, "head_hidden": 32, "layers": 1}
SMALL_MAGIC_ARGS = tuple(arg for name, value in SMALL_MAGIC.items() for arg in ("--set", f"{name}={value}"))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests marked ``long`` first (in their order): xdist hands tests out in collection order, so a test of minutes
    collected last would run alone at the end while the other worker idles."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)


def tiny_spec(precision: str = "fp32") -> EncoderSpec:
    """The tiny open_clip config with random init: builds in milliseconds, same weights every time."""
    return EncoderSpec(model=str(TINY_CONFIG), pretrained="none", device="cpu", precision=precision)


def make_screenshots(root: Path, object_ids: Iterable[str], size: int = 32, views: Iterable[int] = range(14)) -> Path:
    """RGBA screenshots `<root>/<id>/<id>-<k>.png`: a shape whose colour depends on the object and
    whose position depends on the view, on a transparent background (as ShapeNetSem's are)."""
    for object_id in object_ids:
        seed = int(hashlib.md5(object_id.encode()).hexdigest()[:8], 16)
        rng = np.random.default_rng(seed)
        colour = tuple(int(c) for c in rng.integers(0, 256, 3)) + (255,)
        folder = root / object_id
        folder.mkdir(parents=True, exist_ok=True)
        for k in views:
            img = Image.new("RGBA", (size, size), (0, 0, 0, 0))
            x = (k * 5 + seed) % (size // 2)
            ImageDraw.Draw(img).ellipse([x, size // 4, x + size // 2, size - 2], fill=colour)
            img.save(folder / f"{object_id}-{k}.png")
    return root


def unrendered_benchmark(root: Path, n_objects: int = 24) -> Path:
    """A synthetic benchmark's folds and ground truth, its views drawn with PIL by `make_screenshots` instead of
    rendered (no renderer needed): what a warm-up reads, in seconds."""
    from snare_features.producers.synth import synthesize

    synthesize(root, n_objects=n_objects, render=False, progress=False)
    make_screenshots(root / "screenshots", json.loads((root / "objects.json").read_text()))
    return root


# -- image files written byte by byte (Pillow cannot save 16-bit RGB, RGBA or LA PNGs) ---------------------------
# PNG colour types (IHDR): channels per pixel.
GREY, RGB, GREY_ALPHA, RGBA = 0, 2, 4, 6
CHANNELS = {GREY: 1, RGB: 3, GREY_ALPHA: 2, RGBA: 4}


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png(width: int, height: int, depth: int, colour_type: int, rows: object) -> bytes:
    """A PNG from an iterable of raw rows (filter type 0), compressed as a stream: a huge image of one colour
    costs no memory to write. Written by hand because Pillow cannot save 16-bit RGB, RGBA or LA PNGs."""
    packer = zlib.compressobj(9)
    idat = b"".join(packer.compress(b"\0" + row) for row in rows) + packer.flush()
    header = struct.pack(">IIBBBBB", width, height, depth, colour_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def write_png(path: Path, pixels: np.ndarray, colour_type: int) -> Path:
    """Write `pixels` (H, W) or (H, W, C), uint8 or uint16, as a PNG of that bit depth, big-endian as PNG is."""
    depth = 16 if pixels.dtype == np.uint16 else 8
    assert pixels.dtype in (np.uint8, np.uint16) and (pixels.ndim == 2) == (CHANNELS[colour_type] == 1)
    data = pixels.astype(">u2" if depth == 16 else np.uint8).reshape(pixels.shape[0], -1)
    path.write_bytes(_png(pixels.shape[1], pixels.shape[0], depth, colour_type, (r.tobytes() for r in data)))
    return path


def write_flat_png(path: Path, width: int, height: int, colour_type: int, depth: int, pixel: bytes) -> Path:
    """A width x height PNG of one colour (`pixel`: the raw bytes of one pixel), streamed row by row."""
    row = pixel * width if depth >= 8 else pixel * ((width * depth + 7) // 8)
    path.write_bytes(_png(width, height, depth, colour_type, (row for _ in range(height))))
    return path


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """torch on one thread: tiny models run fastest so, a busy 2-core machine makes 2 threads spin, and
    training is bitwise reproducible only at a fixed thread count (dask workers use one)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def snare_entries(name: str) -> list[dict]:
    return json.loads((SNARE / name).read_text())


@dataclass
class TinyStore:
    store_path: Path
    key: str
    train: Path
    val: Path
    test: Path
    screenshots: Path
    spec: EncoderSpec


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory: pytest.TempPathFactory) -> TinyStore:
    """A real store over slices of the real SNARE files: val keeps its six one-object entries."""
    base = tmp_path_factory.mktemp("tiny_store")
    val_all = snare_entries("val.json")
    folds = {
        "train": val_all[200:500],
        "val": val_all[:120] + [e for e in val_all if len(e["objects"]) == 1],
        "test": snare_entries("test.json")[:100],
    }
    paths = {}
    for name, entries in folds.items():
        paths[name] = base / f"{name}.json"
        paths[name].write_text(json.dumps(entries))
    objects = list(dict.fromkeys(o for entries in folds.values() for e in entries for o in e["objects"]))
    shots = make_screenshots(base / "screenshots", objects)
    spec = tiny_spec()
    summary = run_extract(ExtractConfig(source=ViewSource(shots), annotations=list(paths.values()), encoder=spec,
                                        store=str(base / "features.zarr"), workers=0, progress=False))
    return TinyStore(base / "features.zarr", summary.encoder_key, paths["train"], paths["val"], paths["test"],
                     shots, spec)


@pytest.fixture(scope="session")
def trained_run(tiny_store: TinyStore, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One finished MAGiC run (SMALL_MAGIC) of 2 epochs on the tiny store (seed 3, batch 32, 5 warm-up steps),
    trained once on one torch thread for the whole session: tests read it or copy it before changing anything."""
    import torch

    from magic_model.config import TrainConfig
    from magic_model.train import train

    run = tmp_path_factory.mktemp("trained_run") / "run"
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(TrainConfig(train=str(tiny_store.train), val=str(tiny_store.val), store=str(tiny_store.store_path),
                          out=str(run), epochs=2, batch_size=32, warmup_steps=5, seed=3, options=SMALL_MAGIC),
              progress=False)
    finally:
        torch.set_num_threads(before)
    return run


SNARE_FEAT = Path(sys.executable).with_name("snare-feat")  # the installed console script


def unit_markers(store: Path, kind: str) -> list[Path]:
    """The finished units' markers of every group of `store` (a writer's hidden temp marker is not one;
    pathlib's glob would match it)."""
    return sorted(p for p in Path(store).glob(f"_units/*/{kind}/*.json") if not is_temp(p.name))


def interruptible() -> None:
    """`preexec_fn` of a console script that a test Ctrl-Cs: SIGINT at its default, so Python installs its
    KeyboardInterrupt handler even when the suite itself runs with SIGINT ignored (a `cmd &` of a shell without
    job control, as `nohup make test &` gives), which the child would inherit and ignore the test's signal."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def snare_feat(*args: str, cwd: Path | None = None, timeout: float = 300, warnings: bool = False
               ) -> subprocess.CompletedProcess:
    """Run the real console script; its exit code and its stderr are what a user sees (Python's warnings only with
    `warnings`: the libraries' own would bury what a test looks for)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "default" if warnings else "ignore"}
    return subprocess.run([str(SNARE_FEAT), *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, env=env)


def snare_feat_here(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run the console script's entry point (`cli.app.main`, what `snare-feat` calls) in this process, as
    `snare_feat` would run it: its exit code, stdout and stderr, with Python's warnings ignored. It skips the
    2-5 s in which a new interpreter imports torch and open_clip, so the dozens of refusals a test checks cost
    what the check costs. What only a process shows (signals, hangs, interpreter exit, the environment torch
    loads with) stays with `snare_feat`; test_cli checks that the two give the same exit code and output."""
    import contextlib
    import io
    import warnings

    from cli import app
    from snare_features import interrupts

    argv, environ, on_sigint = sys.argv, dict(os.environ), signal.getsignal(signal.SIGINT)
    hint, threads, here = list(app._INTERRUPT_HINT), torch.get_num_threads(), os.getcwd()
    out, err = io.StringIO(), io.StringIO()
    code: object = 0
    try:  # catch_warnings restores the filters and the showwarning hook that main() replaces
        os.chdir(cwd or here)  # contextlib.chdir needs Python 3.11; the project supports 3.10
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # as PYTHONWARNINGS=ignore does for `snare_feat`
            torch.set_num_threads(1)  # as its OMP_NUM_THREADS=1 does
            sys.argv = ["snare-feat", *map(str, args)]
            try:
                app.main()
            except SystemExit as done:
                code = done.code
    finally:
        os.chdir(here)
        sys.argv = argv
        os.environ.clear()
        os.environ.update(environ)
        signal.signal(signal.SIGINT, on_sigint)
        app._INTERRUPT_HINT[:] = hint
        torch.set_num_threads(threads)
        interrupts._received = False
    returncode = code if isinstance(code, int) else (0 if code is None else 1)
    return subprocess.CompletedProcess(["snare-feat", *map(str, args)], returncode, out.getvalue(), err.getvalue())


def one_line_error(result: subprocess.CompletedProcess, *needles: str) -> str:
    """A failure as the brief wants it: non-zero exit, no traceback, and one `error:` line (progress bars may
    come before it) that names the problem."""
    assert result.returncode != 0, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and result.stderr.rstrip().endswith(errors[0]), result.stderr
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]
