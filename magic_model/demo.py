"""`snare-feat demo`: the whole pipeline on a built-in synthetic benchmark, in minutes on a laptop.

synth (meshes + SNARE-format folds) -> render -> [contrastive warm-up of a small open_clip model,
when no real weights are given] -> extract -> train MAGiC and MATCH -> evaluate -> report."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from magic_model.config import TrainConfig
from magic_model.registry import model_entry
from snare_features.errors import BadInputError
from snare_features.fileio import atomic_write, claim_folder, made_by
from snare_features.store.schema import DEMO_STORE

DEMO_CONFIG = Path(__file__).resolve().parents[1] / "snare_features" / "configs" / "demo-clip.json"
MODELS = ("magic", "match")
DEMO = "demo"  # what the demo's output folders record as their maker (fileio.MARKER)


@dataclass
class DemoConfig:
    out: Path = Path(DEMO_STORE).parent  # demo_out: the default --store of info / verify points here after a demo
    objects: int = 320  # 46 families of 7: val gets 5 (about 300 entries), test 9; 160 left val at 3 families
    seed: int = 0
    render_size: int = 96
    model: str = str(DEMO_CONFIG)  # open_clip name or config JSON
    pretrained: str | None = None  # real weights: skip the warm-up
    # contrastive warm-up steps (only without real weights); 400 left test at chance. The encoder sees the renders'
    # 96 px (64 before): exact count held out 65-66 against 54-60 at 64 px, at 1,800 and 2,500 steps (2026-12-22).
    # 2,000 with the ResNet of width 12 on two replicas: 1,500 at width 16 fitted 10 minutes but lost the one-sided
    # part from the views that show it (70.5 against 81.9 at 2,200), width 12 steps 1.3x faster (docs/demo.md).
    # 4,000 since stand-in v10 (with the proportions head): seeds 0 and 1 met 7 and 6 of the probe's 7 thresholds
    # against v9's 5 and 3 at 2,000 (seed 2: 6 and 6), on an AVX-512 CPU where the warm-up ran 6-10 steps/s by the hour
    # (docs/demo.md). Where the CPU computes bf16 natively (--precision auto) the image tower warms up in bf16 with
    # its attention pool for its first token in fp32 (producers/pooling.py): seeds 0-2 met 7, 5 and 6 (18 of 21;
    # v10 in fp32 19), at 3,600 steps 6, 6 and 5 (seed 0's colour one object short); with the text cut and the
    # stem's BatchNorms on NCHW copies (stem_norms.py, today's) 7, 6 and 5. `--precision fp32` is v10 as it was
    # validated
    warmup_steps: int = 4000
    # warm-up corpus: other synthetic objects (seed + 1000), disjoint from the benchmark. 936 instead (the encoder then
    # sees 1,160 objects, as the 800-object demo's) is no reliable gain: seeds 0-2 moved the one-sided part averaged
    # over views by +19.8, +11.2 and -3.1 points, taller by -13.0, -2.4 and 0 (docs/demo.md, 2026-12-23)
    pretrain_objects: int = 600
    # At 20 epochs MAGiC's best validation came at epoch 9, MATCH's at 7 (the LR is constant after its warm-up, so a
    # 12-epoch run is the first 12 epochs of a 20-epoch one); 12 kept the 64-px demo near 10 minutes (the 96-px one
    # takes about 26 here, mostly its warm-up: docs/demo.md)
    epochs: int = 12
    lr_warmup_steps: int = 100  # the paper's 10k steps are longer than the whole demo
    workers: int = 1
    # processes that build and render the meshes (spawned): with 2, the benchmark took 35.8 s and the corpus 64.3 s
    # here, against 143 s for both in one (2026-12-22)
    synth_workers: int = field(default_factory=lambda: min(os.cpu_count() or 1, 8))
    device: str = "auto"  # training and evaluation
    precision: str | None = "auto"  # training autocast (auto: the device's native precision, recorded concrete)
    progress: bool = True
    say: Any = field(default=print, repr=False)


def labelled_test_file(folds: Path) -> Path:
    """test.json joined with test_answers.json, so the demo can score the hidden-label split."""
    test = json.loads((folds / "test.json").read_text())
    answers = json.loads((folds / "test_answers.json").read_text())
    out = folds / "test_labelled.json"
    atomic_write(out, json.dumps([e | a for e, a in zip(test, answers, strict=True)]).encode())
    return out


def warmup_settings(cfg: DemoConfig) -> dict[str, Any]:
    """What the warm-up checkpoint depends on (its recipe included); a checkpoint made with other settings is
    trained again."""
    from snare_features.producers.warmup import BF16_TEXT, BF16_TOWER, RECIPE

    config = Path(cfg.model)  # a config file's content, not only its name: an edited file is another model
    content = hashlib.sha256(config.read_bytes()).hexdigest() if config.is_file() else None
    settings = {"model": cfg.model, "model_config_sha256": content, "steps": cfg.warmup_steps, "seed": cfg.seed,
                "objects": cfg.objects, "render_size": cfg.render_size, "pretrain_objects": cfg.pretrain_objects,
                "recipe": RECIPE}
    precision = demo_warmup_precision(cfg)
    return settings if precision == "fp32" else settings | {"precision": precision, "image_tower": BF16_TOWER,
                                                                   "text_tower": BF16_TEXT}


def demo_warmup_precision(cfg: DemoConfig) -> str:
    """The warm-up's image-tower precision: the demo's --precision resolved for its device (None, what runs
    recorded before auto, and fp16, which would need loss scaling: fp32). An fp32 warm-up keeps the settings, and
    so the cached checkpoint, it had before the warm-up had a precision."""
    from snare_features.producers.warmup import warmup_precision

    return warmup_precision("fp32" if cfg.precision in (None, "fp16") else cfg.precision, cfg.device)


def read_warmup_record(path: Path, settings: dict[str, Any]) -> dict[str, Any] | None:
    """The record beside a warm-up checkpoint if it was made with these settings, else None (train again). The
    file is read as data only; anything unexpected in it means "not these settings"."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    ok = isinstance(saved, dict) and saved.get("settings") == settings and isinstance(saved.get("record"), dict)
    return saved["record"] if ok else None


def warmup_checkpoint(out: Path, settings: dict[str, Any]) -> Path:
    """Where the warm-up weights of these settings live: named by a hash of the settings, so a rerun with other
    settings writes new weights beside the old ones and never replaces weights a store group was made with."""
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    return out / "encoder" / f"warmup-{digest}.pt"


def clear_stale_run(run: Path, cfg: TrainConfig, say: Any) -> None:
    """A run the demo made with other settings (another encoder, other epochs) is trained again, not resumed: it
    is removed under its run lock. A run the demo did not make (no demo marker) is never removed: refused."""
    from magic_model.rundir import CONFIG, lock_run, read_config

    # compared as a resumed run compares options: precision auto takes what the run made of it
    if (run / CONFIG).exists() and TrainConfig.from_dict(read_config(run)["config"], str(run / CONFIG)).differences(
            cfg.resolved().to_dict()):
        if made_by(run) != DEMO:
            raise BadInputError(f"{run}: holds a run with other settings that the demo did not make; it is left as "
                                "it is: move it away, or give the demo another --out")
        with lock_run(run):  # a process writing it (a train --resume) is refused, not pulled from under
            say(f"{run}: settings changed since it was trained; training it again")
            shutil.rmtree(run)
    claim_folder(run, "a demo run", DEMO)


def make_corpus(cfg: DemoConfig, corpus: Path, bench: Path, pool: Executor) -> None:
    """The warm-up's corpus: other synthetic objects (seed + 1000), rendered as the benchmark (the 8 views the
    warm-up reads), none of them in it, its test split joined with its answers (the warm-up learns from every split
    of it)."""
    from snare_features.producers.synth import synthesize
    from snare_features.sources import DEFAULT_VIEWS  # the warm-up's (WarmupConfig.views)

    # only the views the warm-up reads (6-13, SNARE's): the other 6 would be 6 of each object's 14 renders
    synthesize(corpus, n_objects=cfg.pretrain_objects, seed=cfg.seed + 1000, size=cfg.render_size,
               progress=cfg.progress, pool=pool, views=DEFAULT_VIEWS)
    ids = json.loads((corpus / "objects.json").read_text()).keys()
    if set(ids) & set(json.loads((bench / "objects.json").read_text())):
        raise RuntimeError("the pretraining corpus shares objects with the benchmark")
    labelled_test_file(corpus / "folds")


def run_demo(cfg: DemoConfig) -> dict[str, Any]:
    """Run every stage (each resumable: a rerun skips finished work) and return the report."""
    from magic_model.evaluate import evaluate
    from magic_model.plots import plot_comparison
    from magic_model.rundir import METRICS, read_metrics
    from magic_model.sweep import train_one
    from snare_features.encoders import EncoderSpec
    from snare_features.extract import ExtractConfig, run_extract
    from snare_features.producers.synth import spawned_pool, synthesize
    from snare_features.producers.warmup import WarmupConfig, contrastive_warmup, warmup_record, write_record
    from snare_features.sources import ViewSource

    started = time.perf_counter()
    stages: dict[str, float] = {}

    def lap(stage: str) -> None:  # seconds since the previous lap: where a demo's time goes
        stages[stage] = round(time.perf_counter() - started - sum(stages.values()), 1)

    out, say = claim_folder(cfg.out, "the demo", DEMO), cfg.say
    redone: list[str] = []  # the stages that did work (a rerun that finds everything done keeps the old timings)
    bench, folds = out / "benchmark", out / "benchmark" / "folds"
    say(f"[1/5] synthetic benchmark: {cfg.objects} objects, rendered at {cfg.render_size} px -> {bench}")
    pretrained = cfg.pretrained
    corpus = out / "pretrain" / f"{cfg.pretrain_objects}-objects-{cfg.render_size}px"  # rendered as the benchmark
    encoder_record = None
    if pretrained is None:  # the stand-in's checkpoint of these settings, if a run made it
        settings = warmup_settings(cfg)
        checkpoint = warmup_checkpoint(out, settings)
        settings_file = checkpoint.with_suffix(".json")
        encoder_record = read_warmup_record(settings_file, settings) if checkpoint.exists() else None
    warm_up = pretrained is None and encoder_record is None
    with spawned_pool(cfg.synth_workers) as pool:  # the benchmark and the corpus on the same processes
        synthesize(bench, n_objects=cfg.objects, seed=cfg.seed, size=cfg.render_size, progress=cfg.progress,
                   pool=pool)
        if warm_up and cfg.pretrain_objects:
            say(f"      the warm-up's corpus: {cfg.pretrain_objects} other objects, seed {cfg.seed + 1000} -> {corpus}")
            make_corpus(cfg, corpus, bench, pool)
    lap("synth+render")
    if pretrained is None:
        say(
            f"[2/5] NO CLIP WEIGHTS: the encoder is a stand-in, a small open_clip model ({Path(cfg.model).name}) "
            f"trained from random init for {cfg.warmup_steps} steps with open_clip's contrastive loss and per-view "
            f"heads that read the generator's ground truth (part, count, colour, one-sided part and sticker in view; "
            f"dropped before features are written) on renders and descriptions of a separate corpus of "
            f"{cfg.pretrain_objects} other synthetic objects (seed {cfg.seed + 1000}, none of them in the "
            f"benchmark) plus the benchmark's TRAIN split; val and test objects are never seen. It is not CLIP; "
            f"accuracies are not comparable to the paper's."
        )
        if warm_up:
            sources, truth = [(bench / "screenshots", folds / "train.json")], [bench / "objects.json"]
            if cfg.pretrain_objects:
                sources += [(corpus / "screenshots", corpus / "folds" / f"{s}.json")
                            for s in ("train", "val", "test_labelled")]
                truth.append(corpus / "objects.json")
            # ground truth is looked up for the warm-up's own objects only: the benchmark's TRAIN objects and the corpus
            warmup = WarmupConfig(cfg.model, tuple(sources), checkpoint, steps=cfg.warmup_steps, seed=cfg.seed,
                                  truth=tuple(truth), device=cfg.device, precision=demo_warmup_precision(cfg))
            contrastive_warmup(warmup, progress=cfg.progress)
            redone.append("warm-up")
            encoder_record = warmup_record(warmup)
            write_record(settings_file, {"settings": settings, "record": encoder_record})  # after the checkpoint
        pretrained = str(checkpoint)
    else:
        say(f"[2/5] encoder: {cfg.model} with weights {pretrained}")
    lap("warm-up")
    store = out / "features.zarr"
    test_labelled = labelled_test_file(folds)
    splits = [folds / f"{s}.json" for s in ("train", "val", "test")]
    say(f"[3/5] extract image and token features -> {store}")
    summary = run_extract(
        ExtractConfig(
            source=ViewSource(bench / "screenshots"),
            annotations=splits,
            encoder=EncoderSpec(cfg.model, pretrained, "auto", "fp32"),
            encoder_training=encoder_record,
            store=str(store),
            workers=cfg.workers,
            progress=cfg.progress,
        )
    )
    lap("extract")
    if summary.objects_encoded or summary.texts_encoded:
        redone.append("extract")
    results: dict[str, Any] = {}
    for model in MODELS:
        run = out / "runs" / model
        say(f"[4/5] train {model} for {cfg.epochs} epochs -> {run}")
        train_cfg = TrainConfig(
            train=str(folds / "train.json"),
            val=str(folds / "val.json"),
            out=str(run),
            store=str(store),
            encoder=summary.encoder_key,
            model=model,
            epochs=cfg.epochs,
            warmup_steps=cfg.lr_warmup_steps if model_entry(model).warms_up else 0,
            seed=cfg.seed,
            device=cfg.device,
            precision=cfg.precision,
        )
        clear_stale_run(run, train_cfg, say)
        before = len(read_metrics(run)) if (run / METRICS).exists() else 0
        train_one(train_cfg, progress=cfg.progress)
        if len(read_metrics(run)) != before:
            redone.append(model)  # an epoch bar and a line per epoch: minutes, not silence
        results[model] = {
            "val": evaluate(run, "val", device=cfg.device),
            "test": evaluate(run, annotations=test_labelled, device=cfg.device),
            "curves": str(run / "curves.png"),
        }
        lap(f"train+eval {model}")
    curves = out / "curves.png"
    plot_comparison({m: read_metrics(out / "runs" / m) for m in MODELS}, curves, chance=0.5)  # 2 objects an entry
    report = {
        "results": results,
        "curves": str(curves),
        "store": str(store),
        "encoder_key": summary.encoder_key,
        "benchmark": str(bench),
        "encoder_weights": pretrained,
        "encoder_training": encoder_record,
        "seconds": round(time.perf_counter() - started),
        "stage_seconds": stages,
    }
    kept = None if redone else _timings(out / "report.json")
    if kept is not None:  # nothing was redone: the report keeps the timings of the run that did the work
        report["seconds"], report["stage_seconds"] = kept
    atomic_write(out / "report.json", json.dumps(report, indent=2).encode())
    say("[5/5] results (best-validation checkpoint; chance = 50%)\n" + format_table(results))
    say(
        f"artefacts: benchmark {bench}/ (meshes, screenshots, folds), features {store}, runs {out / 'runs'}/, "
        f"curves {curves}, report {out / 'report.json'}"
    )
    if kept is not None:
        say(f"time: {round(time.perf_counter() - started)} s, every stage found its work done; report.json keeps "
            f"the timings of the run that did it ({report['seconds']} s)")
    else:
        say(f"time: {report['seconds']} s (" + ", ".join(f"{k} {v:.0f} s" for k, v in stages.items()) + ")")
    return report


def _timings(path: Path) -> tuple[int, dict[str, float]] | None:
    """`seconds` and `stage_seconds` of an earlier report.json, or None where there is none or they are junk (the
    file is read as untrusted input)."""
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(old, dict):
        return None
    seconds, stages = old.get("seconds"), old.get("stage_seconds")
    if not isinstance(seconds, (int, float)) or not isinstance(stages, dict) or not all(
            isinstance(k, str) and isinstance(v, (int, float)) for k, v in stages.items()):
        return None
    return seconds, stages


def format_table(results: dict[str, Any]) -> str:
    def pct(v: float | None) -> str:
        return "  -  " if v is None else f"{100 * v:5.1f}"

    lines = [f"{'model':<8} {'split':<5} {'visual':>6} {'blind':>6} {'all':>6} {'n':>5}"]
    for model, res in results.items():
        for split in ("val", "test"):
            acc = res[split]
            lines.append(
                f"{model:<8} {split:<5} {pct(acc['visual']):>6} {pct(acc['blind']):>6} "
                f"{pct(acc['all']):>6} {acc['n']:>5}"
            )
    return "\n".join(lines)
