"""Real offscreen rendering (OSMesa on CPU): views, one-sided parts, formats, failures, incremental runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import snare_feat, snare_feat_here
from PIL import Image
from typer.testing import CliRunner

from snare_features.errors import BadInputError
from snare_features.producers.render import (
    N_VIEWS,
    get_renderer,
    is_complete,
    iter_meshes,
    render_meshes,
    render_views,
    view_paths,
)

SIZE = 64


def coloured(mesh: trimesh.Trimesh, rgba: tuple[int, int, int, int]) -> trimesh.Trimesh:
    mesh.visual.face_colors = rgba
    return mesh


def mug(handle_rgba: tuple[int, int, int, int] = (0, 0, 255, 255)) -> list[trimesh.Trimesh]:
    """A Y-up grey mug with a handle on +X only (a torus whose inner half is hidden in the body)."""
    body = coloured(trimesh.creation.cylinder(radius=0.4, height=1.0, sections=32), (150, 150, 150, 255))
    handle = trimesh.creation.torus(major_radius=0.25, minor_radius=0.06, major_sections=24, minor_sections=8)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.4, 0, 0])
    to_y_up = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])
    return [m.apply_transform(to_y_up) for m in (body, coloured(handle, handle_rgba))]


def blue_pixels(image: np.ndarray) -> int:
    """Pixels that are clearly blue (shading darkens them but keeps red and green low)."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return int(np.sum((b > 120) & (b > r + 60) & (b > g + 60)))


def non_white(image: np.ndarray) -> float:
    return float(np.mean(np.any(image < 245, axis=-1)))


def test_views_nonblank_differ_across_azimuths_and_repeat_exactly() -> None:
    views = render_views(mug(), SIZE)
    assert len(views) == N_VIEWS
    for view in views:
        assert view.shape == (SIZE, SIZE, 3) and view.dtype == np.uint8
        assert 0.02 < non_white(view) < 0.9
        assert tuple(view[0, 0]) == (255, 255, 255)  # white background
    ring = views[6:]
    for a, b in zip(ring, ring[1:] + ring[:1], strict=True):
        assert np.abs(a.astype(int) - b.astype(int)).sum() > 0
    again = render_views(mug(), SIZE)
    assert all(np.array_equal(a, b) for a, b in zip(views, again, strict=True))


def test_a_subset_of_views_renders_those_views_pixels_and_files_alone(tmp_path: Path) -> None:
    """The warm-up's corpus renders the 8 views it reads: each the same pixels as in a render of all 14, only its
    files written, complete for those views and not for all 14; a wrong choice is refused before any folder."""
    every = render_views(mug(), SIZE)
    some = render_views(mug(), SIZE, np.array([13, 6, 9]))  # numpy integers are view numbers too
    assert all(np.array_equal(a, every[k]) for a, k in zip(some, (13, 6, 9), strict=True))
    meshes, out, ring = tmp_path / "meshes", tmp_path / "shots", tuple(range(6, 14))
    write_formats(meshes)
    first = render_meshes(meshes, out, size=SIZE, progress=False, views=ring)
    assert sorted(first.rendered) == ["cone", "sphere", "textured"]
    assert sorted(p.name for p in (out / "cone").iterdir()) == sorted(f"cone-{k}.png" for k in ring)
    assert is_complete(out, "cone", ring) and not is_complete(out, "cone")
    assert sorted(render_meshes(meshes, out, size=SIZE, progress=False, views=ring).skipped) == sorted(first.rendered)
    whole = render_meshes(meshes, out, size=SIZE, progress=False)  # all 14 asked for: the rest rendered
    assert sorted(whole.rendered) == sorted(first.rendered) and is_complete(out, "cone")
    for wrong in ((14,), (), (3, 3), (-1, 2)):
        with pytest.raises(BadInputError, match="distinct view numbers from 0 to 13"):
            render_meshes(meshes, tmp_path / "never", size=SIZE, progress=False, views=wrong)
    assert not (tmp_path / "never").exists()
    cli = snare_feat_here("render", meshes, "--out", tmp_path / "cli", "--size", str(SIZE), "--workers", "0",
                          "--views", "6,8")
    assert cli.returncode == 0, cli.stderr
    assert sorted(p.name for p in (tmp_path / "cli" / "cone").iterdir()) == ["cone-6.png", "cone-8.png"]
    for spec in ("9-2", "6-14", "six", "1,1"):
        refused = snare_feat_here("render", meshes, "--out", tmp_path / "never", "--views", spec)
        assert refused.returncode == 1 and f"--views {spec!r}" in refused.stderr, refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "never").exists()


def test_shaders_compile_once_per_renderer() -> None:
    """Regression: pyrender keyed shaders by a context object PyOpenGL re-creates per call (3 MB a frame)."""
    render_views(mug(), SIZE)
    cache = get_renderer(SIZE)._renderer._program_cache
    compiled = len(cache._program_cache)
    render_views(mug(), SIZE)
    assert len(cache._program_cache) == compiled


def test_a_unit_cube_fits_every_view() -> None:
    for view in render_views(coloured(trimesh.creation.box(), (200, 0, 0, 255)), SIZE):
        border = np.concatenate([view[0], view[-1], view[:, 0], view[:, -1]])
        assert (border == 255).all()


def test_one_sided_part_is_visible_in_some_ring_views_only() -> None:
    counts = [blue_pixels(v) for v in render_views(mug(), SIZE)[6:]]
    # Handle on +X: azimuth 90 (view 8) faces it, azimuth 270 (view 12) has the body in front of it.
    assert counts[2] > 50
    assert counts[6] == 0
    assert sum(c > 20 for c in counts) >= 3 and sum(c == 0 for c in counts) >= 1


def write_formats(folder: Path) -> None:
    """One object per format: a textured OBJ with MTL, a GLB and a PLY with face colours."""
    folder.mkdir()
    box = trimesh.creation.box(extents=[1.0, 0.6, 0.4])
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    texture = Image.new("RGB", (8, 8), (0, 200, 0))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=texture)
    box.export(folder / "textured.obj")
    coloured(trimesh.creation.icosphere(subdivisions=2), (200, 0, 0, 255)).export(folder / "sphere.glb")
    coloured(trimesh.creation.cone(radius=0.5, height=1.0), (0, 0, 220, 255)).export(folder / "cone.ply")


def test_obj_mtl_glb_and_ply_render_in_shapenetsem_layout(tmp_path: Path) -> None:
    meshes = tmp_path / "meshes"
    write_formats(meshes)
    assert (meshes / "material.mtl").exists()  # trimesh names the MTL after the material
    assert [i for i, _ in iter_meshes(meshes)] == ["cone", "sphere", "textured"]
    out = tmp_path / "shots"
    report = render_meshes(meshes, out, size=SIZE, progress=False)
    assert sorted(report.rendered) == ["cone", "sphere", "textured"] and not report.failed
    for object_id, channel in (("textured", 1), ("sphere", 0), ("cone", 2)):
        paths = view_paths(out, object_id)
        assert [p.name for p in paths] == [f"{object_id}-{k}.png" for k in range(N_VIEWS)]
        image = np.asarray(Image.open(paths[10]).convert("RGB")).astype(int)
        mask = np.any(image < 245, axis=-1)
        mean = image[mask].mean(axis=0)
        assert mean.argmax() == channel, (object_id, mean)  # texture / face colour reached the render
    assert json.loads((out / "render_failures.json").read_text()) == []


def test_broken_mesh_is_named_and_others_still_render(tmp_path: Path) -> None:
    meshes = tmp_path / "meshes"
    write_formats(meshes)
    (meshes / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    (meshes / "empty.obj").write_text("# no faces here\n")
    (meshes / "point.obj").write_text("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n")
    out = tmp_path / "shots"
    report = render_meshes(meshes, out, size=SIZE, progress=False)
    assert sorted(report.rendered) == ["cone", "sphere", "textured"]
    failed = {f["id"]: f for f in report.failed}
    assert sorted(failed) == ["broken", "empty", "point"]
    for object_id, name in (("broken", "broken.glb"), ("empty", "empty.obj"), ("point", "point.obj")):
        assert name in failed[object_id]["error"]
    assert json.loads((out / "render_failures.json").read_text()) == report.failed
    assert not (out / "broken").exists()


def test_incremental_skip_truncated_rerender_and_force(tmp_path: Path) -> None:
    meshes = tmp_path / "meshes"
    write_formats(meshes)
    out = tmp_path / "shots"
    render_meshes(meshes, out, size=SIZE, progress=False)
    stamp = view_paths(out, "cone")[0].stat().st_mtime_ns
    again = render_meshes(meshes, out, size=SIZE, progress=False)
    assert again.rendered == [] and sorted(again.skipped) == ["cone", "sphere", "textured"]
    assert view_paths(out, "cone")[0].stat().st_mtime_ns == stamp
    truncated = view_paths(out, "sphere")[7]
    truncated.write_bytes(truncated.read_bytes()[:40])
    view_paths(out, "textured")[13].unlink()
    view_paths(out, "cone")[3].write_bytes(b"")  # what a power cut can leave of a view not fsynced (write_png)
    assert not is_complete(out, "sphere") and not is_complete(out, "cone")
    third = render_meshes(meshes, out, size=SIZE, progress=False)
    assert sorted(third.rendered) == ["cone", "sphere", "textured"] and third.skipped == []
    assert is_complete(out, "sphere") and is_complete(out, "textured") and is_complete(out, "cone")
    forced = render_meshes(meshes, out, size=SIZE, force=True, progress=False)
    assert sorted(forced.rendered) == ["cone", "sphere", "textured"]
    assert not list(out.rglob("*.tmp"))


def test_render_cli(tmp_path: Path) -> None:
    import cli.render_cmds  # noqa: F401  registers the commands on the shared app
    from cli.app import app

    meshes = tmp_path / "meshes"
    write_formats(meshes)
    (meshes / "broken.glb").write_bytes(b"not a mesh")
    out = tmp_path / "shots"
    result = CliRunner().invoke(app, ["render", str(meshes), "--out", str(out), "--size", str(SIZE)])
    assert result.exit_code == 1, result.output  # one failure: non-zero exit, the others rendered
    assert "broken.glb" in result.output
    assert all(is_complete(out, i) for i in ("cone", "sphere", "textured"))
    one = ["render", str(meshes / "cone.ply"), "--out", str(out), "--size", str(SIZE)]
    result = CliRunner().invoke(app, one)
    assert result.exit_code == 0 and "skipped 1" in result.output
    result = CliRunner().invoke(app, [*one, "--backend", "vulkan"])
    assert result.exit_code == 2 and "osmesa" in result.output


def test_render_with_failed_meshes_exits_1(tmp_path: Path) -> None:
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "broken.obj").write_text("v 0 0 0\nf 1 2 3 garbage\n")
    (meshes / "junk.ply").write_bytes(b"ply\nformat nonsense\n")
    result = snare_feat("render", meshes, "--out", tmp_path / "shots", "--workers", "0", "--size", "16")
    assert result.returncode == 1 and "failed 2" in result.stdout, result.stdout + result.stderr


def test_unknown_backend_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="osmesa"):
        render_meshes(tmp_path, tmp_path, backend="vulkan")


def test_rendering_keeps_opengl_out_of_the_caller(tmp_path):
    """torchvision's extension segfaults if it loads after an OSMesa context exists in the process:
    render_meshes renders in spawned workers, so the caller can go on to encode with open_clip."""
    import subprocess
    import sys

    mesh = tmp_path / "box.ply"
    mesh.write_bytes(trimesh.creation.box().export(file_type="ply"))
    script = ("import sys; from pathlib import Path; from snare_features.producers.render import render_meshes\n"
              "r = render_meshes(Path(sys.argv[1]), Path(sys.argv[2]), size=32, progress=False)\n"
              "assert len(r.rendered) == 1\nimport torchvision, open_clip\nprint('ok')\n")
    run = subprocess.run([sys.executable, "-c", script, str(mesh), str(tmp_path / "out")], capture_output=True,
                         text=True, cwd=Path(__file__).resolve().parents[1])
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-2000:]


def test_render_into_a_folder_that_is_not_ours_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    meshes = tmp_path / "meshes"
    write_formats(meshes)
    theirs = tmp_path / "screenshots"
    (theirs / "cone").mkdir(parents=True)
    (theirs / "cone" / "cone-0.png").write_bytes(b"a user's screenshot")
    with pytest.raises(BadInputError, match=f"{theirs}: not empty and not made by snare-feat"):
        render_meshes(meshes, theirs, size=SIZE, progress=False)
    assert sorted(p.name for p in theirs.rglob("*")) == ["cone", "cone-0.png"]
