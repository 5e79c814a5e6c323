"""A procedural SNARE: parametric objects, adversarial pairs and descriptions, written as SNARE's files.

Layout under ``out``: ``meshes/<id>.ply`` (per-face colours), ``screenshots/<id>/<id>-<k>.png`` (the
ShapeNetSem layout, from ``producers.render``), ``folds/{train,val,test}.json`` (SNARE's schema; test
without labels, which are in ``folds/test_answers.json`` in the same order), ``folds/kinds.json`` (each
entry's kind of description, split by split, in entry order: colour, size, count, count-compare, part, side,
sticker) and ``objects.json`` (each object's category, split and attributes). The same seed and size give
byte-identical JSON and meshes.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from snare_features.fileio import atomic_write, claim_folder
from snare_features.interrupts import check as check_interrupt
from snare_features.producers.render import ALL_VIEWS, pool_or_spawned, spawned_pool
from snare_features.producers.synth.folds import SynthObject, make_benchmark
from snare_features.producers.synth.shapes import CATEGORIES, Attrs, build_mesh

__all__ = ["KINDS_FILE", "SynthReport", "spawned_pool", "synthesize"]
KINDS_FILE = "kinds.json"  # beside the folds: what each entry's description is about, entry by entry


@dataclass
class SynthReport:
    """What ``synthesize`` wrote: object and entry counts per split, the unseen categories, render result."""

    out: Path
    objects: dict[str, int]
    entries: dict[str, int]
    unseen_categories: list[str]
    render_failures: list[dict[str, str]] = field(default_factory=list)


def dump_json(path: Path, value: object) -> None:
    atomic_write(path, (json.dumps(value, indent=1, ensure_ascii=False) + "\n").encode())


def object_record(obj: SynthObject) -> dict:
    """objects.json entry: generic attribute names plus what they are called for this category."""
    cat = CATEGORIES[obj.attrs.category]
    return {"split": obj.split, "family": obj.family, **asdict(obj.attrs), "count_noun": cat.count_noun[1],
            "part_noun": cat.part_noun[1], "side_noun": cat.side_noun[1]}


def check_meshes_folder(folder: Path, ids: set[str]) -> None:
    """Refuse to mix benchmarks: stale meshes of another seed or size would be rendered too."""
    stale = sorted(p.name for p in folder.glob("*.ply") if p.stem not in ids) if folder.is_dir() else []
    if stale:
        raise ValueError(f"{folder} holds {len(stale)} meshes of another benchmark (e.g. {stale[0]}); "
                         "use an empty --out folder")


def write_mesh(attrs: Attrs, path: Path) -> None:
    """Build one object's mesh and write it (atomically: a file there is a finished mesh)."""
    atomic_write(path, build_mesh(attrs).export(file_type="ply"))


def write_meshes(objects: list[SynthObject], folder: Path, workers: int, progress: bool,
                 pool: Executor | None = None) -> None:
    """The meshes not yet written (an id names its mesh, so a file there is this object's finished mesh: a rerun
    builds only what an interrupted one left), on ``pool``, else in ``workers`` spawned processes (0 or 1: in
    this one)."""
    todo = [(o.attrs, folder / f"{o.object_id}.ply") for o in objects if not (folder / f"{o.object_id}.ply").exists()]
    bar = tqdm(total=len(todo), desc="meshes", unit="obj", disable=not progress)
    if todo and (pool is not None or (workers > 1 and len(todo) > 1)):
        with pool_or_spawned(pool, min(workers, len(todo))) as chosen:
            for _ in chosen.map(write_mesh, *zip(*todo, strict=True), chunksize=8):
                check_interrupt()
                bar.update()
    else:
        for attrs, path in todo:
            check_interrupt()
            write_mesh(attrs, path)
            bar.update()
    bar.close()


def synthesize(
    out: Path,
    n_objects: int = 100,
    seed: int = 0,
    render: bool = True,
    size: int = 224,
    backend: str = "auto",
    progress: bool = True,
    workers: int = 0,
    pool: Executor | None = None,
    views: Sequence[int] = ALL_VIEWS,
) -> SynthReport:
    """Write the benchmark under ``out``; ``render=False`` skips the screenshots (fast, for large sizes), ``views``
    renders only those of the 14 (the warm-up's corpus: the 8 it reads). Meshes
    are built in ``workers`` spawned processes (0 or 1: in this one) and rendered in as many (at least one:
    rendering keeps OpenGL out of this process), or both on ``pool`` (``spawned_pool``: the demo's benchmark and
    corpus share one, so its processes start once and each creates its OpenGL context once)."""
    objects, folds = make_benchmark(n_objects, seed)
    out = claim_folder(out, "a synthetic benchmark", "synth")
    meshes = out / "meshes"
    check_meshes_folder(meshes, {o.object_id for o in objects})
    meshes.mkdir(parents=True, exist_ok=True)
    (out / "folds").mkdir(exist_ok=True)
    write_meshes(objects, meshes, workers, progress, pool)
    dump_json(out / "objects.json", {o.object_id: object_record(o) for o in objects})
    for split in ("train", "val"):
        dump_json(out / "folds" / f"{split}.json", [{k: v for k, v in e.items() if k != "kind"} for e in folds[split]])
    dump_json(out / "folds" / KINDS_FILE, {split: [e["kind"] for e in entries] for split, entries in folds.items()})
    dump_json(out / "folds" / "test.json", [{"annotation": e["annotation"], "objects": e["objects"]}
                                            for e in folds["test"]])
    dump_json(out / "folds" / "test_answers.json", [{"ans": e["ans"], "visual": e["visual"]} for e in folds["test"]])
    report = SynthReport(
        out=out,
        objects={s: sum(o.split == s for o in objects) for s in folds},
        entries={s: len(v) for s, v in folds.items()},
        unseen_categories=sorted({o.attrs.category for o in objects} - {o.attrs.category for o in objects
                                                                         if o.split == "train"}),
    )
    if render:
        from snare_features.producers.render import render_meshes

        report.render_failures = render_meshes(meshes, out / "screenshots", size=size, backend=backend,
                                               progress=progress, workers=max(workers, 1), pool=pool,
                                               views=views).failed
    return report
