"""Warm-up of a small open_clip model on rendered views, their descriptions and what the generator knows of them.

Only for settings with no real CLIP weights (the offline demo): random-init encoders give features that carry
little of what the descriptions talk about, and contrastive training alone on a few thousand descriptions teaches
colour and proportions but not parts, counts or the one-sided part. So, besides open_clip's own ClipLoss on
(view of the described object, description) pairs and a within-pair loss against the description's same-family
distractor seen from the same view, the warm-up can use the synthetic benchmark's ground truth (``objects.json``):

- a description of the one-sided part is paired with a view that shows the part (``SIDE_SHOWN_IN``), not a random
  view, so the contrastive pair holds what the words say;
- per-view auxiliary heads on the image embedding (category, colour, part present, exact count, the one-sided
  part visible in this view, and the sticker visible in this view) teach the image tower what is visible (the
  count only from the views that show it, ``COUNT_SHOWN_IN``: from the others it can only be guessed from the
  family, which held-out families do not share; a count description gets such a view too); a
  description of the sticker's side against the one-sided part is paired with a view of the one-sided part, which
  shows the sticker too exactly when they are on one side. The heads exist during the warm-up only: the
  saved state_dict is the open_clip model's alone, so ``--pretrained PATH`` loads it like any checkpoint (and real
  CLIP weights replace it the same way).

The result is a stand-in, clearly not CLIP: ``warmup_record`` says how it was trained, for the encoder's record.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from snare_features.decode import Uint8Preprocess, decode_objects
from snare_features.devices import resolve_device, resolve_precision
from snare_features.encoders import RANDOM_INIT_SEED, EncoderSpec, load_encoder
from snare_features.errors import BadInputError
from snare_features.fileio import atomic_write, read_json
from snare_features.interrupts import check as check_interrupt
from snare_features.producers.pooling import encode_views, fast_average_pools
from snare_features.producers.replicas import Replicas
from snare_features.producers.share_views import Shifts, draw_shifts, share_views
from snare_features.producers.stem_norms import stem_norms_on_nchw
from snare_features.producers.synth.shapes import COUNT_SHOWN_IN, SIDE_SEEN_IN, SIDE_SHOWN_IN, sticker_visible_in
from snare_features.producers.text_context import encode_texts
from snare_features.producers.vocabulary import CompactVocabulary
from snare_features.sources import DEFAULT_VIEWS, ViewSource, load_annotations

RECIPE = ("stand-in v10: contrastive, same-view hard negatives, view-matched one-sided, sticker and count "
          "descriptions, ground-truth heads x10 with the sticker's visibility and the count regressed by one unit "
          "(x0.3), the count taught from the views that show it, the one-sided part's visibility head x3, the "
          "part-present head x2, the proportions regressed by one unit of two outputs (x1); the heads drawn from "
          "the warm-up's seed; the batch in two shares on two replicas, BatchNorm per share")
# how a bf16 warm-up computes its image tower (since 2026-12-25; before, open_clip's forward under autocast, the
# pool in bf16 on torch's flash attention, which back-propagates 10x slower in bf16 than in fp32 on a CPU; the
# stem's BatchNorms on NCHW copies since stop 45): part of the demo's checkpoint settings and of the record, so a
# checkpoint of an older bf16 tower is trained again
BF16_TOWER = ("stem and stages under bf16 autocast, the stem's BatchNorms on NCHW copies "
              "(producers/stem_norms.py), the attention pool for its first token in fp32 (producers/pooling.py)")
# and its text tower (since 2026-12-25; before, over the whole context), recorded and part of the settings likewise
BF16_TEXT = ("open_clip's forward in fp32, each share's descriptions up to the longest one's end of text "
             "(producers/text_context.py)")
# per-view auxiliary targets (warm-up only)
HEADS = ("category", "colour", "part", "count", "side_visible", "sticker_visible")
# the heads a configuration can weigh within the heads' mean, in words for the encoder's record
HEAD_WORDS = {"side_visible": "the one-sided part's visibility head", "part": "the part-present head"}
COUNT_VALUE = "count_value"  # the count regressed by one linear unit: a direction shared by every category
SIZE_VALUE = "size_value"  # log height and log width, standardised within the category: two shared directions
VIEW_MATCHED_KINDS = ("side", "sticker")  # descriptions paired with a view of the one-sided part
COUNT_KINDS = ("count", "count-compare")  # with count_where_visible: paired with a view that shows the count
IGNORE = -100  # cross_entropy's ignore_index: no target for this image (an object without ground truth)
KINDS_FILE = "kinds.json"  # beside a synthetic benchmark's folds: each entry's kind, split by split


@dataclass(frozen=True)
class WarmupConfig:
    model: str  # open_clip model name or config JSON
    sources: tuple[tuple[Path, Path], ...]  # (screenshots folder, labelled SNARE annotation file) pairs
    out: Path  # where the state_dict goes
    steps: int = 300
    batch_size: int = 32  # descriptions a step; each brings its target and its distractor view
    lr: float = 2e-3
    weight_decay: float = 0.1
    augment: bool = True  # random shifts and horizontal flips of the views
    pair_weight: float = 1.0  # weight of the within-pair loss: the description against its own distractor
    seed: int = 0
    views: tuple[int, ...] = DEFAULT_VIEWS
    truth: tuple[Path, ...] = ()  # objects.json files of synthetic benchmarks: the auxiliary heads' targets
    # weight of the mean of the auxiliary heads' losses (0: none). Measured on the default demo (probe, held out,
    # 2,500 steps): x1 part 85 / one-sided part averaged 64 / from the views that show it 67; x4 94 / 79 / 87;
    # x10 98 / 85 / 88 (corpus rendered at the benchmark's 96 px), the hiding view staying near chance (51-57)
    aux_weight: float = 10.0
    # a one-sided-part or sticker description gets a view that shows the one-sided part (needs kinds.json)
    show_described: bool = True
    # also regress the exact count (standardised) with one linear unit, so that the count is one direction of the
    # embedding for every category, not a class per category: what a probe needs to read an unseen category's count.
    # At weight 1 (within the heads' mean) it lifted the unseen category's count by 5-16 points in three paired runs
    # but cost the one-sided part 1-4; at 0.3, on the 800-object benchmark (245 held-out objects): unseen count
    # 61.9 against 47.6, the one-sided part 82.0 against 81.2, taller 95.1 against 94.1 (docs/demo.md)
    count_weight: float = 0.3  # 0: no such head
    # the count's heads learn only from the views that show the count (``COUNT_SHOWN_IN``), and a description of a
    # count is paired with such a view: from the others a count can only be guessed from the family. On the
    # 800-object benchmark (generator 5, 245 held-out objects) the exact count read 78.4 against 70.2 without it,
    # the unseen category's 74.6 against 52.4, the part 96.7 against 91.0 (docs/demo.md)
    count_where_visible: bool = True
    # the one-sided part's visibility head learns "seen" from every view its category shows it from
    # (``SIDE_SEEN_IN``: the profile views 6 and 10 too, for most), not only from the views 7-9 every category shares
    side_where_seen: bool = False
    # the one-sided part's visibility head's loss times this within the heads' mean (1: as every head). At 3, on the
    # default demo, seeds 0-2 paired with 1 (probe, held out): the views that show the part 87.5 / 78.9 / 84.4
    # against 81.9 / 72.1 / 76.9, views averaged 83.3 / 76.5 / 80.6 against 70.8 / 66.3 / 79.6, the other rows
    # within 4 points; 14 of the 21 thresholds met against 12 (docs/demo.md, 2026-12-24)
    side_head_weight: float = 3.0
    # the part-present head's loss times this within the heads' mean (1: as every head). At 3 (with the one-sided
    # part's at 3), on the default demo's seeds 0 / 1 / 2 paired with v8: part 89.6 / 93.9 / 87.8 against 82.3 / 94.9
    # / 81.6, but seed 1 lost colour (-3.0), taller (-4.8) and the one-sided part from the views that show it
    # (-4.8); 14 of 21 thresholds met, as v8. At 2: part 88.5 / 93.9 / 88.8, 16 of 21, but seed 0's taller 89.1
    # against 100.0; on the 800-object benchmark at width 16: part 96.7 against 89.8, count 71.8 against 67.8, taller
    # 90.2 against 87.3, the other rows within 1.2 (docs/demo.md, 2026-12-24). x2 is stand-in v9
    part_head_weight: float = 2.0
    # also regress the object's proportions (log height and log width, each standardised within its category, so
    # a family's size variant differs from its base along one direction) with one linear unit of two outputs, times
    # this within the heads' mean, like the count's (0: no such head). A pair of one family that differs in height
    # is what "the taller one" and the probe's taller-of-a-pair compare. At 1, on the default demo's seeds 0-2
    # paired with v9 (an AVX-512 CPU): taller +6.5 / +4.7 / 0 (at 100), wider +27.8 / +4.8 / +19.4, but 13 of the
    # 21 thresholds met against 14 (seed 0's part 84.4, seed 2's views averaged -8.2; docs/demo.md, 2026-12-24).
    # With the demo's 4,000 steps (2,000 before) it met 7, 6 and 6 of the 7 on seeds 0-2, where 4,000 steps without
    # it met 5 and 4 (colour and taller under): stand-in v10 (docs/demo.md, 2026-12-24)
    size_weight: float = 1.0
    # descriptions of these kinds are drawn this many times as often as the others, e.g. (("side", 2.0),): more
    # same-family pairs that differ only in the one-sided part a step (needs kinds.json; empty: uniform)
    kind_weights: tuple[tuple[str, float], ...] = ()
    # auto | cpu | cuda[:N] (parsed as everywhere, snare_features.devices). The views stay in host memory and a
    # step's batch moves to the device; the weights are saved from the CPU. The demo passes its --device, so on a
    # GPU machine its warm-up (80 % of the demo on a 2-core CPU) runs on the GPU
    device: str = "cpu"
    # the batch's descriptions in this many shares, each (its views and texts) on its own replica of the model, so
    # each share has its own BatchNorm statistics (producers/replicas.py). On a CPU the shares run in threads of one
    # torch thread each: a step 1.16-1.26x faster than one replica on two torch threads (2 cores, paired)
    replicas: int = 2
    # on a CPU, the text tower trains a token table of the rows the descriptions use, and the full table is put
    # back at the end: the same weights to the bit, a step 1.08-1.11x cheaper (producers/vocabulary.py). Off:
    # only for the test that checks the two agree
    compact_vocabulary: bool = True
    # the image tower's autocast: fp32 (none), bf16, or auto (bf16 where the device computes it natively, else fp32:
    # fp16 would need loss scaling). The text tower, the heads and the losses stay fp32. Recorded concrete
    precision: str = "fp32"


def objectives(cfg: WarmupConfig) -> list[str]:
    """The losses this configuration trains with, in words (for the encoder's record)."""
    out = ["open_clip ClipLoss on (a view of the described object, its description)"]
    if cfg.pair_weight:
        out.append(f"x{cfg.pair_weight}: the description against its same-family distractor seen from the same view")
    if cfg.show_described:
        out.append(f"one-sided-part and sticker descriptions paired with a view that shows the one-sided part (views "
                   f"{list(SIDE_SHOWN_IN)})")
    if cfg.truth and cfg.aux_weight:
        heads = [*HEADS, *([f"{COUNT_VALUE} x{cfg.count_weight}"] if cfg.count_weight else [])]
        out.append(f"x{cfg.aux_weight}: per-view auxiliary heads from the generator's ground truth "
                   f"({', '.join(heads)}), dropped before the weights are saved")
    if cfg.truth and cfg.aux_weight and cfg.size_weight:
        out.append(f"{SIZE_VALUE} x{cfg.size_weight}: log height and log width regressed, standardised within the "
                   f"category")
    if cfg.truth and cfg.count_where_visible:
        out.append("the count taught from the views that show it: its heads' targets there only, and count "
                   "descriptions paired with such a view")
    if cfg.truth and cfg.aux_weight and cfg.side_where_seen:
        out.append("the one-sided part's visibility taught from every view its category shows it from")
    if cfg.truth and cfg.aux_weight:
        out += [f"{HEAD_WORDS[h]} x{w} within the heads' mean" for h, w in head_weights(cfg).items() if w != 1.0]
    if cfg.kind_weights:
        out.append("descriptions drawn by kind: " + ", ".join(f"{k} x{w}" for k, w in cfg.kind_weights))
    return out


def head_weights(cfg: WarmupConfig) -> dict[str, float]:
    """The weights of the heads in ``HEAD_WORDS`` within the heads' mean (every other head weighs 1)."""
    return {"side_visible": cfg.side_head_weight, "part": cfg.part_head_weight}


def warmup_record(cfg: WarmupConfig) -> dict[str, Any]:
    """How the stand-in encoder was trained: what the demo writes beside its checkpoint and reports."""
    precision = warmup_precision(cfg.precision, cfg.device)
    return {"stand_in": True, "note": "a small open_clip model trained from random init here; not CLIP",
            "recipe": RECIPE, "model": cfg.model, "steps": cfg.steps, "batch_size": cfg.batch_size, "lr": cfg.lr,
            "seed": cfg.seed, "objectives": objectives(cfg), "augment": cfg.augment,
            "count_scalar": cfg.count_weight > 0, "count_scalar_weight": cfg.count_weight,
            "count_where_visible": cfg.count_where_visible, "side_where_seen": cfg.side_where_seen,
            "side_head_weight": cfg.side_head_weight, "part_head_weight": cfg.part_head_weight,
            "size_weight": cfg.size_weight,
            "kind_weights": [list(kw) for kw in cfg.kind_weights],
            "replicas": cfg.replicas,
            "device": str(resolve_device(cfg.device)), "precision": precision,
            "image_tower": BF16_TOWER if precision == "bf16" else "open_clip's forward in fp32",
            "text_tower": BF16_TEXT if precision == "bf16" else "open_clip's forward in fp32 over the whole context",
            "sources": [[str(s), str(a)] for s, a in cfg.sources], "truth": [str(t) for t in cfg.truth]}


def entry_kinds(annotations: Path, n_entries: int) -> list[str] | None:
    """Each entry's kind from the kinds.json beside a synthetic split (``test_labelled`` is ``test``), or None."""
    path = Path(annotations).with_name(KINDS_FILE)
    if not path.is_file():
        return None
    table = read_json(path, "kinds file")
    kinds = table.get(Path(annotations).stem.removesuffix("_labelled")) if isinstance(table, dict) else None
    if not isinstance(kinds, list) or len(kinds) != n_entries or not all(isinstance(k, str) for k in kinds):
        return None
    return kinds


def load_truth(files: tuple[Path, ...]) -> dict[str, dict[str, Any]]:
    """Object id -> its attribute record, from synthetic benchmarks' objects.json (checked: read from disk)."""
    truth: dict[str, dict[str, Any]] = {}
    for file in files:
        table = read_json(file, "objects file")
        if not isinstance(table, dict):
            raise BadInputError(f"{file}: not a JSON object of object records")
        for object_id, rec in table.items():
            ok = isinstance(rec, dict) and isinstance(rec.get("category"), str) and isinstance(rec.get("colour"), str) \
                and isinstance(rec.get("part"), bool) and isinstance(rec.get("side"), bool) \
                and isinstance(rec.get("count"), int) and not isinstance(rec.get("count"), bool) \
                and rec.get("sticker") in (1, -1) and not isinstance(rec.get("sticker"), bool)
            if not ok:
                raise BadInputError(f"{file}: object {object_id!r} lacks category, colour, part, count, side or "
                                    f"sticker (1 or -1): an objects.json of synth before generator version 3?")
            truth[object_id] = rec
    return truth


def count_shown_at(category: str, views: tuple[int, ...]) -> list[int]:
    """The positions in ``views`` whose screenshot shows the category's count (``COUNT_SHOWN_IN``; every view for a
    category the table lacks)."""
    shown = COUNT_SHOWN_IN.get(category, views)
    return [k for k, v in enumerate(views) if v in shown]


def head_targets(objects: list[tuple[Path, str]], truth: dict[str, dict[str, Any]], views: tuple[int, ...],
                 count_where_visible: bool = False, side_where_seen: bool = False,
                 ) -> tuple[dict[str, torch.Tensor], dict[str, int]]:
    """Per object and view, the class of every head (IGNORE where there is no ground truth), and class counts.
    The one-sided part's visibility is 1 where the view shows it, 0 where the object has none, and unknown (IGNORE)
    where the object has it but the view does not face it: that view is not taught to hide it, only measured. The
    sticker's is 1 from the views that face its face, 0 from those that face the opposite one, unknown between."""
    records = [truth.get(o) for _, o in objects]
    known = [r for r in records if r is not None]
    classes = {h: sorted({r[h] for r in known}, key=str) for h in ("category", "colour", "count")}
    targets = {h: torch.full((len(objects), len(views)), IGNORE, dtype=torch.long) for h in (*HEADS, COUNT_VALUE)}
    shows = torch.tensor([v in SIDE_SHOWN_IN for v in views])
    seen_in = {c: torch.tensor([v in SIDE_SEEN_IN.get(c, SIDE_SHOWN_IN) for v in views])
               for c in classes["category"]} if side_where_seen else {}
    for i, rec in enumerate(records):
        if rec is None:
            continue
        for h, values in classes.items():
            targets[h][i] = values.index(rec[h])
        targets["part"][i] = int(rec["part"])
        targets[COUNT_VALUE][i] = rec["count"]
        if count_where_visible:
            hidden = torch.ones(len(views), dtype=torch.bool)
            hidden[count_shown_at(rec["category"], views)] = False
            targets["count"][i, hidden] = IGNORE
            targets[COUNT_VALUE][i, hidden] = IGNORE
        targets["side_visible"][i] = torch.where(seen_in.get(rec["category"], shows), 1, IGNORE) if rec["side"] else 0
        facing, opposite = sticker_visible_in(rec["sticker"])
        targets["sticker_visible"][i] = torch.tensor([1 if v in facing else 0 if v in opposite else IGNORE
                                                      for v in views])
    sizes = {h: len(v) for h, v in classes.items()} | {"part": 2, "side_visible": 2, "sticker_visible": 2,
                                                        COUNT_VALUE: 1}
    return targets, sizes


def size_targets(objects: list[tuple[Path, str]], truth: dict[str, dict[str, Any]]) -> torch.Tensor:
    """Per object, log height and log width standardised over the known objects of its category (NaN: no ground
    truth, or a record without a finite positive height and width: read from disk): the proportions every view
    shows, a family's size variant one step along them from its base."""
    out = torch.full((len(objects), 2), float("nan"))
    known: dict[str, list[int]] = {}
    for i, (_, o) in enumerate(objects):
        rec = truth.get(o)
        sizes = [rec.get(k) for k in ("height", "width")] if rec is not None else []
        if sizes and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
                         for v in sizes):
            out[i] = torch.tensor(sizes, dtype=torch.float64).log().float()
            known.setdefault(rec["category"], []).append(i)
    for rows in known.values():
        values = out[rows]
        out[rows] = (values - values.mean(0)) / (values.std(0, unbiased=False) + 1e-6)
    return out


def count_view_choices(kinds: list[str | None], targets: list[tuple[Path, str]], records: dict[str, dict[str, Any]],
                       cfg: WarmupConfig) -> dict[int, list[int]]:
    """Description index -> the view positions that show its target's count, for the count descriptions whose
    target has ground truth (``show_described`` on); the others keep a random view."""
    if not cfg.show_described:
        return {}
    out = {}
    for i, (kind, (_, target)) in enumerate(zip(kinds, targets, strict=True)):
        if kind in COUNT_KINDS and target in records:
            out[i] = count_shown_at(records[target]["category"], cfg.views) or list(range(len(cfg.views)))
    return out


def draw_weights(kinds: list[str | None], kind_weights: tuple[tuple[str, float], ...]) -> np.ndarray | None:
    """Each description's probability of being drawn, from its kind's weight (1 for the others); None: uniform."""
    if not kind_weights:
        return None
    weight = dict(kind_weights)
    if any(not w > 0 for w in weight.values()):
        raise BadInputError(f"kind weights must be positive: {dict(kind_weights)}")
    p = np.array([weight.get(k, 1.0) if k is not None else 1.0 for k in kinds])
    return p / p.sum()


def share_layout(batch_size: int, replicas: int) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    """How a step's batch splits over the replicas: each share's description positions, the rows of its views in
    the batch (its descriptions' targets, then their distractors: the batch holds all targets, then all
    distractors), and the permutation that puts the shares' concatenated views back in the batch's order."""
    shares = [torch.from_numpy(s) for s in np.array_split(np.arange(batch_size), min(replicas, batch_size))]
    share_rows = [torch.cat([s, s + batch_size]) for s in shares]
    return shares, share_rows, torch.cat(share_rows).argsort()


def warmup_precision(precision: str, device: str) -> str:
    """The image tower's concrete precision in a warm-up on ``device``: ``precision`` (auto, fp32 or bf16)
    resolved, auto's fp16 (a GPU without bf16) as fp32."""
    if precision not in ("auto", "fp32", "bf16"):
        raise BadInputError(f"warm-up precision {precision!r}: choose auto, fp32 or bf16")
    return "bf16" if resolve_precision(precision, resolve_device(device)) == "bf16" else "fp32"


def one_cycle(optimizer: torch.optim.Optimizer, lr: float, steps: int) -> torch.optim.lr_scheduler.OneCycleLR:
    """torch's one-cycle schedule, its first 10 % rising. torch divides by that phase's length in steps less one,
    0 for a 10-step warm-up (a ZeroDivisionError at the first step): there the rise takes 11 %."""
    rise = 0.1 if steps * 0.1 != 1 else 0.11
    return torch.optim.lr_scheduler.OneCycleLR(optimizer, lr, total_steps=steps, pct_start=rise)


def encode_share(model: torch.nn.Module, views: torch.Tensor, tokens: torch.Tensor,
                 precision: str = "fp32") -> tuple[torch.Tensor, ...]:
    """A share of a warm-up step on its replica: its views' raw image embeddings (fp32, whatever the tower's
    autocast), its descriptions' normalised text embeddings. Autocast is per thread: entered (by encode_views)
    in the replica's own thread. In bf16 (another draw of the recipe anyway) a ModifiedResNet's attention pool is
    computed for the one token it returns, in fp32 (producers/pooling.py), and the text tower runs up to the
    share's longest description (producers/text_context.py): the same math; fp32 runs open_clip's forward as
    stand-in v10 was validated."""
    views = views.contiguous(memory_format=torch.channels_last)
    if precision == "bf16":
        return encode_views(model, views, bf16=True), encode_texts(model, tokens)
    return model.encode_image(views), model.encode_text(tokens, normalize=True)


def contrastive_warmup(cfg: WarmupConfig, progress: bool = True) -> Path:
    """Train the stand-in encoder (see the module docstring) and save its open_clip state_dict; returns the file."""
    import open_clip

    encoder = load_encoder(EncoderSpec(model=cfg.model, pretrained="none", device=cfg.device))
    device = encoder.device
    precision = warmup_precision(cfg.precision, cfg.device)
    # channels-last: a demo warm-up step took 131-171 ms against 198-235 contiguous, quiet (contention.py)
    model = encoder.model.train().to(memory_format=torch.channels_last)
    if device.type == "cpu":
        fast_average_pools(model)  # the same values, faster on a CPU (pooling.py)
        if precision == "bf16":
            stem_norms_on_nchw(model)  # another rounding, faster on a CPU (stem_norms.py)
    texts: list[str] = []
    kinds: list[str | None] = []
    targets: list[tuple[Path, str]] = []
    distractors: list[tuple[Path, str]] = []
    for screenshots, labelled in cfg.sources:
        annotations = load_annotations(labelled)
        file_kinds = entry_kinds(labelled, len(annotations)) or [None] * len(annotations)
        chosen = [(a, k) for a, k in zip(annotations, file_kinds, strict=True)
                  if a.ans is not None and len(a.objects) == 2]
        texts += [a.annotation for a, _ in chosen]
        kinds += [k for _, k in chosen]
        targets += [(Path(screenshots), a.objects[a.ans]) for a, _ in chosen]
        distractors += [(Path(screenshots), a.objects[1 - a.ans]) for a, _ in chosen]
    if not texts:
        raise BadInputError(f"{', '.join(str(a) for _, a in cfg.sources) or 'no annotation files'}: no annotation "
                            "with an answer and two objects to warm the encoder up on")
    objects = list(dict.fromkeys(targets + distractors))
    row = {o: i for i, o in enumerate(objects)}
    sources = {s: ViewSource(s, cfg.views) for s, _ in cfg.sources}
    # (objects, views, 3, H, W), decoded once: uint8 where the preprocess splits at ToTensor (a quarter of float32's
    # memory: 0.2 GB for the demo), each step's batch normalised as the preprocess does (the same values)
    decode = encoder.decode_transform
    split = decode if isinstance(decode, Uint8Preprocess) else None
    images = decode_objects([(sources[s], o) for s, o in objects], decode, threads=min(8, os.cpu_count() or 1))
    tokens = encoder.tokenizer(texts)
    vocabulary = None
    if cfg.compact_vocabulary and device.type == "cpu" and CompactVocabulary.applies(model):
        vocabulary = CompactVocabulary(model, tokens)  # before the optimizer and the replicas see the model
        tokens = vocabulary.remap(tokens)
    target_rows = torch.tensor([row[t] for t in targets])
    distractor_rows = torch.tensor([row[d] for d in distractors])
    showing = [k for k, v in enumerate(cfg.views) if v in SIDE_SHOWN_IN]
    view_matched = np.array([k in VIEW_MATCHED_KINDS for k in kinds]) if cfg.show_described and showing \
        else np.zeros(len(texts), bool)
    records = load_truth(cfg.truth) if cfg.truth else {}
    count_views = count_view_choices(kinds, targets, records, cfg) if cfg.count_where_visible else {}
    use_heads = bool(cfg.truth) and cfg.aux_weight > 0
    # seeded before the heads are drawn: torch seeds its global generator at random in every process
    torch.manual_seed(cfg.seed + RANDOM_INIT_SEED)
    truth, heads = {}, torch.nn.ModuleDict()
    if use_heads:
        truth, sizes = head_targets(objects, records, cfg.views, cfg.count_where_visible, cfg.side_where_seen)
        counts = truth[COUNT_VALUE][truth[COUNT_VALUE] != IGNORE].float()
        count_mean, count_std = (counts.mean(), counts.std() + 1e-6) if counts.numel() > 1 else (0.0, 1.0)
        if not cfg.count_weight:
            del truth[COUNT_VALUE], sizes[COUNT_VALUE]
        if cfg.size_weight:
            proportions = size_targets(objects, records)
            sizes[SIZE_VALUE] = 2
        width = model.visual.output_dim
        heads = torch.nn.ModuleDict({h: torch.nn.Linear(width, n) for h, n in sizes.items()}).to(device)
    head_weight = {h: 1.0 for h in HEADS} | head_weights(cfg)
    loss_fn = open_clip.ClipLoss()
    optimizer = torch.optim.AdamW([*model.parameters(), *heads.parameters()], lr=cfg.lr,
                                  weight_decay=cfg.weight_decay, fused=True)  # one kernel: 5 ms a step on CPU
    schedule = one_cycle(optimizer, cfg.lr, cfg.steps)
    rng = np.random.default_rng(cfg.seed)
    batch_size = min(cfg.batch_size, len(texts))
    draw = draw_weights(kinds, cfg.kind_weights)
    shares, share_rows, unshare = share_layout(batch_size, cfg.replicas)
    unshare = unshare.to(device)
    learning_rates: list[float] = []  # each step's, for the token rows no description uses (vocabulary.py)
    normalise = split.normalise if split is not None else None

    def encode(replica: torch.nn.Module, rows: torch.Tensor, views: torch.Tensor, shifts: Shifts | None,
               share_tokens: torch.Tensor) -> tuple[torch.Tensor, ...]:  # in the replica's thread (share_views.py)
        batch = share_views(images, rows, views, shifts, normalise)
        return encode_share(replica, batch.to(device), share_tokens.to(device), precision)

    with Replicas(model, len(shares), threads=device.type == "cpu") as replicas:
        bar = tqdm(range(cfg.steps), desc="encoder warm-up", disable=not progress)
        for _ in bar:
            check_interrupt()
            pick_np = rng.choice(len(texts), size=batch_size, replace=False, p=draw)
            view_np = rng.integers(0, len(cfg.views), size=len(pick_np))
            matched = view_matched[pick_np]
            view_np[matched] = rng.choice(showing, size=int(matched.sum())) if matched.any() else view_np[matched]
            for j, text in enumerate(pick_np):  # a count's description with a view that shows the count
                if text in count_views:
                    view_np[j] = rng.choice(count_views[text])
            pick, view = torch.from_numpy(pick_np), torch.from_numpy(view_np)
            rows = torch.cat([target_rows[pick], distractor_rows[pick]])
            views = torch.cat([view, view])  # the distractor from the same view: the pair differs in what is said
            shifts = draw_shifts(rng, len(rows)) if cfg.augment else None
            outputs = replicas.forward(encode, [
                (rows[r], views[r], None if shifts is None else shifts.take(r.numpy()), tokens[pick[share]])
                for r, share in zip(share_rows, shares, strict=True)])
            raw = torch.cat([image for image, _ in outputs])[unshare]
            image_features = torch.nn.functional.normalize(raw, dim=-1)
            text_features = torch.cat([text for _, text in outputs])
            scale = model.logit_scale.exp()
            target, distractor = image_features.chunk(2)
            loss = loss_fn(target, text_features, scale)
            if cfg.pair_weight:  # hard negatives: which of the two objects of its pair the description names
                logits = scale * torch.stack([(target * text_features).sum(-1),
                                              (distractor * text_features).sum(-1)], 1)
                first = torch.zeros(len(pick), dtype=torch.long, device=device)  # the target is the first of the two
                loss = loss + cfg.pair_weight * torch.nn.functional.cross_entropy(logits, first)
            if use_heads:  # the targets are gathered on the host: which heads have one is known without a GPU sync
                now = {h: t[rows, views] for h, t in truth.items()}
                aux = [head_weight[h] * torch.nn.functional.cross_entropy(heads[h](raw), now[h].to(device),
                                                                          ignore_index=IGNORE)
                       for h in HEADS if (now[h] != IGNORE).any()]
                if COUNT_VALUE in now and (known_now := now[COUNT_VALUE] != IGNORE).any():
                    value = (now[COUNT_VALUE][known_now].float() - count_mean) / count_std
                    known_rows = known_now.nonzero().squeeze(1).to(device)  # an index, not a mask: no sync on a GPU
                    aux.append(cfg.count_weight * torch.nn.functional.mse_loss(
                        heads[COUNT_VALUE](raw[known_rows]).squeeze(-1), value.to(device)))
                if cfg.size_weight and (known_size := ~(size_now := proportions[rows]).isnan().any(1)).any():
                    size_rows = known_size.nonzero().squeeze(1)
                    aux.append(cfg.size_weight * torch.nn.functional.mse_loss(
                        heads[SIZE_VALUE](raw[size_rows.to(device)]), size_now[size_rows].to(device)))
                loss = loss + cfg.aux_weight * torch.stack(aux).mean()
            optimizer.zero_grad(set_to_none=True)
            replicas.backward(loss)
            learning_rates.append(optimizer.param_groups[0]["lr"])
            optimizer.step()
            replicas.sync()
            schedule.step()
            bar.set_postfix(loss=f"{loss.item():.3f}", refresh=False)  # drawn at the bar's own pace
    if vocabulary is not None:
        vocabulary.restore(learning_rates, cfg.weight_decay)
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    model = model.cpu().to(memory_format=torch.contiguous_format)  # an ordinary checkpoint, whatever loads it
    atomic_write(cfg.out, lambda tmp: torch.save(model.state_dict(), tmp))  # the heads are not part of it
    return cfg.out


def write_record(path: Path, record: dict[str, Any]) -> None:
    """The warm-up's record as JSON (beside its checkpoint)."""
    atomic_write(path, (json.dumps(record, indent=1) + "\n").encode())
