"""Render meshes into ShapeNetSem-style screenshots: ``<out>/<id>/<id>-<k>.png`` for k = 0..13.

Views 0..5 look along the axes, the camera on +Y, -Y, +Z, -Z, -X, +X (top, bottom, front, back, left,
right); views 6..13 circle the object at 45-degree azimuth steps and 25 degrees elevation, the 8 views
SNARE and MAGiC use: view 6 from the front (+Z), view 8 from +X, view 12 from -X. Meshes are Y-up (the
OBJ / glTF convention); each is centred and scaled so the longest side of its bounding box is 1.

``render_one`` is a pure per-object function (picklable arguments, one offscreen renderer cached per
process and size); ``render_meshes`` maps it over spawned processes or a dask cluster.
"""

from __future__ import annotations

import glob
import json
import multiprocessing
import numbers
import os
import sys
from collections.abc import Iterator, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from snare_features.fileio import atomic_write, claim_folder
from snare_features.interrupts import check as check_interrupt

if TYPE_CHECKING:
    import trimesh

N_VIEWS = 14
ALL_VIEWS = tuple(range(N_VIEWS))
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".off", ".stl")  # preference order for one id
ELEVATION_DEG = 25.0
YFOV = np.pi / 4.5  # 40 degrees
DISTANCE = float(0.95 / np.tan(YFOV / 2))  # the closest camera at which a unit cube fits every view
FAILURES_FILE = "render_failures.json"
PNG_TAIL = b"IEND\xaeB`\x82"

_RENDERERS: dict[int, Any] = {}


class MeshLoadError(RuntimeError):
    """A mesh file that trimesh cannot turn into renderable triangles."""


@dataclass
class RenderResult:
    """What ``render_one`` did with one object (picklable, so cluster workers can return it)."""

    object_id: str
    path: str
    status: str  # "rendered", "skipped" or "failed"
    error: str = ""


@dataclass
class RenderReport:
    """Ids rendered, skipped as already complete, and failures as ``{"id", "path", "error"}`` records."""

    rendered: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[dict[str, str]] = field(default_factory=list)

    def add(self, result: RenderResult) -> None:
        """File one object's result under its status."""
        if result.status == "failed":
            self.failed.append({"id": result.object_id, "path": result.path, "error": result.error})
        else:
            getattr(self, result.status).append(result.object_id)


def gpu_visible() -> bool:
    """True when an NVIDIA device node is present and not hidden by CUDA_VISIBLE_DEVICES."""
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) in ("", "-1"):
        return False
    return bool(glob.glob("/dev/nvidia[0-9]*"))


def configure_backend(backend: str = "auto") -> str:
    """Choose the headless GL platform; must run before anything imports OpenGL, so call it first.

    ``auto`` keeps a PYOPENGL_PLATFORM the user already set, else picks egl when a GPU is visible and
    osmesa otherwise. Returns the platform in use.
    """
    if backend not in ("auto", "osmesa", "egl"):
        raise ValueError(f"backend must be auto, osmesa or egl, not {backend!r}")
    current = os.environ.get("PYOPENGL_PLATFORM")
    if backend == "auto":
        backend = current or ("egl" if gpu_visible() else "osmesa")
    if "OpenGL" in sys.modules and current != backend:
        raise RuntimeError(
            f"OpenGL was already imported with PYOPENGL_PLATFORM={current!r}; cannot switch to {backend!r}"
            " in this process (call configure_backend before importing pyrender)"
        )
    os.environ["PYOPENGL_PLATFORM"] = backend
    return backend


def iter_meshes(root: Path) -> Iterator[tuple[str, Path]]:
    """Yield ``(object_id, path)`` for one mesh file or a ShapeNetSem-style folder ``<root>/<id>.<ext>``.

    The id is the file stem. If one id has several formats (``a.obj`` and ``a.glb``), the first in
    MESH_SUFFIXES wins, so companion files never render twice. Sorted by id for reproducible runs.
    """
    root = Path(root)
    if root.is_file():
        yield root.stem, root
        return
    if not root.is_dir():
        raise FileNotFoundError(f"no mesh file or folder at {root}")
    best: dict[str, Path] = {}
    for path in root.iterdir():
        suffix = path.suffix.lower()
        if path.is_file() and suffix in MESH_SUFFIXES:
            old = best.get(path.stem)
            if old is None or MESH_SUFFIXES.index(suffix) < MESH_SUFFIXES.index(old.suffix.lower()):
                best[path.stem] = path
    yield from sorted(best.items())


def load_mesh(path: Path) -> list[trimesh.Trimesh]:
    """Load a mesh file as triangle meshes with scene transforms applied, or raise MeshLoadError."""
    import trimesh

    try:
        scene = trimesh.load(str(path), force="scene")
        meshes = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    except Exception as exc:  # trimesh raises many types (ValueError, KeyError, struct.error, ...)
        raise MeshLoadError(f"{path}: {type(exc).__name__}: {exc}") from exc
    if not meshes:
        raise MeshLoadError(f"{path}: no triangles in the file")
    return meshes


def normalise(meshes: list[trimesh.Trimesh]) -> list[trimesh.Trimesh]:
    """Centre the meshes' joint bounding box at the origin and scale its longest side to 1."""
    lo = np.min([m.bounds[0] for m in meshes], axis=0)
    hi = np.max([m.bounds[1] for m in meshes], axis=0)
    extent = float(np.max(hi - lo))
    if not np.isfinite(extent) or extent <= 0:
        raise MeshLoadError("degenerate bounding box (all vertices at one point, or not finite)")
    out = []
    for m in meshes:
        m = m.copy()
        m.apply_translation(-(lo + hi) / 2)
        m.apply_scale(1.0 / extent)
        out.append(m)
    return out


def look_at(eye: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world pose for a camera at ``eye`` looking at the origin (pyrender cameras look down -Z)."""
    z = eye / np.linalg.norm(eye)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = eye
    return pose


def camera_poses() -> list[np.ndarray]:
    """The 14 camera poses: 6 axis views, then 8 at 45-degree azimuth steps (azimuth 0 = front, +Z)."""
    y, z = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    axis_views = [  # (direction from the object to the camera, image up)
        (y, -z), (-y, z), (z, y), (-z, y), (-np.array([1.0, 0, 0]), y), (np.array([1.0, 0, 0]), y),
    ]
    poses = [look_at(DISTANCE * d, up) for d, up in axis_views]
    el = np.radians(ELEVATION_DEG)
    for k in range(8):
        az = np.radians(45.0 * k)
        d = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        poses.append(look_at(DISTANCE * d, y))
    return poses


def stable_program_cache() -> Any:
    """A pyrender shader cache keyed by shaders and defines only, not by the GL context object.

    pyrender keys compiled shaders by ``OpenGL.contextdata.getContext()``; with PyOpenGL >= 3.1.9 on
    OSMesa that returns a new pointer object on every call, so every frame recompiled its shaders and
    leaked about 3 MB (40 MB an object). One renderer owns one context, so the context adds nothing.
    """
    from pyrender.shader_program import ShaderProgramCache

    class StableProgramCache(ShaderProgramCache):
        def __init__(self) -> None:
            super().__init__()
            self._stable: dict[tuple, Any] = {}

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            key = (vertex_shader, fragment_shader, geometry_shader, tuple(sorted((defines or {}).items())))
            if key not in self._stable:
                self._stable[key] = super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)
            return self._stable[key]

        def clear(self) -> None:
            super().clear()
            self._stable = {}

    return StableProgramCache()


def get_renderer(size: int) -> Any:
    """One offscreen renderer per process and size: creating a GL context costs far more than a view."""
    if size not in _RENDERERS:
        configure_backend("auto")
        import pyrender

        renderer = pyrender.OffscreenRenderer(size, size)
        renderer._renderer._program_cache = stable_program_cache()  # see stable_program_cache
        _RENDERERS[size] = renderer
    return _RENDERERS[size]


def check_views(views: Sequence[int]) -> tuple[int, ...]:
    """``views`` as a tuple of distinct view numbers in 0..13, in their order; a BadInputError otherwise."""
    chosen = tuple(views)
    wrong = [v for v in chosen if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not 0 <= v < N_VIEWS]
    if wrong or not chosen or len(set(chosen)) != len(chosen):
        from snare_features.errors import BadInputError

        raise BadInputError(f"views {list(chosen)}: give distinct view numbers from 0 to {N_VIEWS - 1}")
    return tuple(int(v) for v in chosen)


def render_views(
    mesh: trimesh.Trimesh | list[trimesh.Trimesh] | Path | str, size: int = 224, views: Sequence[int] = ALL_VIEWS
) -> list[np.ndarray]:
    """The 14 views of a mesh (or mesh file), or those numbered in ``views``, as ``size x size x 3`` uint8 RGB
    arrays, white background: a view is the same pixels whichever others are rendered with it.

    Lighting: a headlight at the camera, a fixed key light from above-front-right and ambient light,
    with flat shading, so faces at different angles (and so parts) get different brightness.
    """
    renderer = get_renderer(size)
    import pyrender

    if isinstance(mesh, (str, Path)):
        meshes = load_mesh(Path(mesh))
    else:
        meshes = mesh if isinstance(mesh, list) else [mesh]
    scene = pyrender.Scene(bg_color=[1.0, 1.0, 1.0, 1.0], ambient_light=[0.3, 0.3, 0.3])
    scene.add(pyrender.Mesh.from_trimesh(normalise(meshes), smooth=False))
    key = look_at(np.array([1.0, 2.0, 1.5]), np.array([0.0, 1.0, 0.0]))
    scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.0), pose=key)
    camera = scene.add(pyrender.PerspectiveCamera(yfov=YFOV, aspectRatio=1.0, znear=0.05, zfar=10.0))
    headlight = scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=1.2))
    flags = pyrender.RenderFlags.SKIP_CULL_FACES  # ShapeNet meshes often have inconsistent winding
    poses = camera_poses()
    images = []
    for k in check_views(views):
        scene.set_pose(camera, poses[k])
        scene.set_pose(headlight, poses[k])
        color, _ = renderer.render(scene, flags=flags)
        images.append(np.ascontiguousarray(color[..., :3]))
    return images


def view_paths(out: Path, object_id: str, views: Sequence[int] = ALL_VIEWS) -> list[Path]:
    """The 14 screenshot paths of one object in the ShapeNetSem layout (or those of ``views``)."""
    return [Path(out) / object_id / f"{object_id}-{k}.png" for k in views]


def is_complete(out: Path, object_id: str, views: Sequence[int] = ALL_VIEWS) -> bool:
    """True when all 14 PNGs (or those of ``views``) exist and each ends with the IEND chunk (no truncated
    file)."""
    for path in view_paths(out, object_id, views):
        try:
            with open(path, "rb") as f:
                f.seek(-len(PNG_TAIL), os.SEEK_END)
                if f.read() != PNG_TAIL:
                    return False
        except OSError:
            return False
    return True


def write_png(image: np.ndarray, path: Path) -> None:
    """Write atomically: a temp name then os.replace, so a kill never leaves a truncated PNG. Not fsynced: an
    fsync a view was a tenth of rendering one (6.6 of 69 ms an object at 96 px, 2026-12-25), and a view a power
    cut left empty or cut short fails ``is_complete``, so the next run renders it again."""
    from PIL import Image

    atomic_write(path, lambda tmp: Image.fromarray(image).save(tmp, format="PNG"), durable=False)


def render_one(
    mesh_path: Path,
    out: Path,
    size: int = 224,
    force: bool = False,
    object_id: str | None = None,
    backend: str = "auto",
    views: Sequence[int] = ALL_VIEWS,
) -> RenderResult:
    """Render one mesh file to ``<out>/<id>/<id>-<k>.png`` (k in ``views``: all 14 by default) unless complete;
    a bad mesh becomes a result.

    Anything that goes wrong with this one file (loading, or pyrender refusing its materials) is
    reported with the file's path, so a batch or a cluster map carries on with the other objects.
    """
    configure_backend(backend)
    mesh_path, out = Path(mesh_path), Path(out)
    object_id = object_id or mesh_path.stem
    views = check_views(views)
    if not force and is_complete(out, object_id, views):
        return RenderResult(object_id, str(mesh_path), "skipped")
    try:
        images = render_views(load_mesh(mesh_path), size, views)
    except Exception as exc:  # one bad file must not stop the batch
        error = str(exc) if isinstance(exc, MeshLoadError) else f"{type(exc).__name__}: {exc}"
        error = error if error.startswith(str(mesh_path)) else f"{mesh_path}: {error}"
        return RenderResult(object_id, str(mesh_path), "failed", error)
    (out / object_id).mkdir(parents=True, exist_ok=True)
    for image, path in zip(images, view_paths(out, object_id, views), strict=True):
        write_png(image, path)
    return RenderResult(object_id, str(mesh_path), "rendered")


def _render_item(item: tuple[str, Path], out: Path, size: int, force: bool, backend: str,
                 views: tuple[int, ...]) -> RenderResult:
    object_id, path = item
    check_interrupt()  # sequential rendering: a Ctrl-C a library swallowed (an extension's import) stops here
    return render_one(path, out, size=size, force=force, object_id=object_id, backend=backend, views=views)


def spawned_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes (at least one) for meshes and renders: spawned, not forked, so none inherits
    an OpenGL context or torch's threads. They start at the first task, so an unused pool costs nothing."""
    return ProcessPoolExecutor(max(1, workers), mp_context=multiprocessing.get_context("spawn"))


def pool_or_spawned(pool: Executor | None, workers: int) -> AbstractContextManager[Executor]:
    """The caller's ``pool``, left running for its next work, else a ``spawned_pool`` of ``workers`` for this
    block alone."""
    return nullcontext(pool) if pool is not None else spawned_pool(workers)


def render_meshes(
    meshes: Path,
    out: Path,
    size: int = 224,
    backend: str = "auto",
    force: bool = False,
    progress: bool = True,
    workers: int = 1,
    cluster: str | None = None,
    pool: Executor | None = None,
    views: Sequence[int] = ALL_VIEWS,
) -> RenderReport:
    """Render every mesh under ``meshes`` (a file or folder) into ``out`` (all 14 views, or those of ``views``),
    failures to render_failures.json.

    A bad file is reported with its path and reason while the others render. The failures file is
    rewritten on every run, so it always lists the last run's failures (an empty list when none).
    Rendering runs in ``workers`` spawned processes (0: in this process), on ``pool`` (spawned processes the
    caller keeps for more work), or on a dask ``cluster``:
    besides using more cores, this keeps OpenGL out of the caller, since loading torchvision's
    extension after an OSMesa context exists crashes the process.
    """
    from tqdm import tqdm

    configure_backend(backend)  # checks the choice here; spawned workers inherit PYOPENGL_PLATFORM
    views = check_views(views)  # before any folder is claimed
    out = claim_folder(out, "screenshots", "render")
    report = RenderReport()
    items = list(iter_meshes(Path(meshes)))
    job = partial(_render_item, out=out, size=size, force=force, backend=backend, views=views)
    if cluster:
        from snare_features.cluster import map_on_dask

        results = map_on_dask(job, items, cluster, "render", progress=progress)
    elif items and (pool is not None or workers > 0):
        with pool_or_spawned(pool, min(workers, len(items))) as chosen:
            results = list(tqdm(chosen.map(job, items, chunksize=4), total=len(items), desc="render", unit="obj",
                                disable=not progress))
    else:
        results = [job(item) for item in tqdm(items, desc="render", unit="obj", disable=not progress)]
    for result in results:
        report.add(result)
    atomic_write(out / FAILURES_FILE, (json.dumps(report.failed, indent=1) + "\n").encode())
    return report
