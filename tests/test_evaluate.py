"""Evaluation and the leaderboard file: `predict` writes what the SNARE organisers' scorer reads, and that scorer
gives `eval`'s accuracy on the same labelled file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import SMALL_MAGIC, one_line_error, snare_feat_here

from cli.choices import PredictionFormat
from magic_model.config import TrainConfig
from magic_model.evaluate import PREDICTION_FORMATS, evaluate, predict
from magic_model.train import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def organisers_test_metrics(answers_path: Path, output_path: Path) -> dict[str, float]:
    """The reading rules of SNARE's `scripts/aggregate_results.py: compute_test_metrics` (snaredataset/snare),
    written anew: for each view 0..7 it reads `output[str(view)]`, requires each entry's `objects` to equal the
    answers file's entry at the same position, counts `pred_ans == ans` (and 1/num_steps of it for the pl_
    figures) per visual / non-visual entry, and pools the counts of the 8 lists."""
    answers = json.loads(answers_path.read_text())
    output = json.loads(output_path.read_text())
    counts = dict(correct=0, pl=0.0, total=0, visual_correct=0, visual_total=0, nonvis_correct=0, nonvis_total=0)
    for view in range(8):
        entries = output[str(view)]
        for idx, entry in enumerate(entries):
            truth = answers[idx]
            assert entry["objects"] == truth["objects"], (view, idx)
            correct = entry["pred_ans"] == truth["ans"]
            side = "visual" if truth["visual"] else "nonvis"
            counts["correct"] += correct
            counts["pl"] += correct / entry["num_steps"]
            counts["total"] += 1
            counts[f"{side}_correct"] += correct
            counts[f"{side}_total"] += 1
    return {"acc": counts["correct"] / counts["total"], "pl_acc": counts["pl"] / counts["total"],
            "acc_visual": counts["visual_correct"] / counts["visual_total"],
            "acc_nonvis": counts["nonvis_correct"] / counts["nonvis_total"]}


@pytest.fixture(scope="module")
def one_run(tiny_store, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("evaluate") / "run"
    train(TrainConfig(train=str(tiny_store.train), val=str(tiny_store.val), store=str(tiny_store.store_path),
                      out=str(out), epochs=2, batch_size=32, warmup_steps=5, seed=3, options=SMALL_MAGIC),
          progress=False)
    return out


def test_leaderboard_file_scores_as_eval_with_the_organisers_reading_rules(one_run, tiny_store, tmp_path) -> None:
    out = tmp_path / "magic_test_results.json"
    rows = predict(one_run, tiny_store.val, out)
    document = json.loads(out.read_text())
    assert list(document) == [str(v) for v in range(8)]
    answers = json.loads(tiny_store.val.read_text())
    assert all(len(document[v]) == len(answers) for v in document)  # one prediction per input entry, in order
    assert document["5"][0].keys() == {"annotation", "objects", "pred_ans", "num_steps"}
    assert [e["annotation"] for e in document["0"]] == [a["annotation"] for a in answers]
    assert [dict(e, num_steps=1) for e in rows] == document["7"]
    scored = organisers_test_metrics(tiny_store.val, out)
    acc = evaluate(one_run, annotations=tiny_store.val)
    assert scored["acc"] == pytest.approx(acc["all"]) and scored["pl_acc"] == pytest.approx(acc["all"])
    assert scored["acc_visual"] == pytest.approx(acc["visual"])
    assert scored["acc_nonvis"] == pytest.approx(acc["blind"])


def test_flat_predictions_stay_available_and_an_unknown_format_writes_nothing(one_run, tiny_store, tmp_path) -> None:
    assert {f.value for f in PredictionFormat} == set(PREDICTION_FORMATS)
    rows = predict(one_run, tiny_store.test, tmp_path / "flat.json", format="flat")
    assert json.loads((tmp_path / "flat.json").read_text()) == rows and len(rows) == 100
    result = snare_feat_here("predict", one_run, "--annotations", tiny_store.test, "--out", tmp_path / "x.json",
                             "--format", "csv")
    assert result.returncode == 2 and "csv" in result.stderr and not (tmp_path / "x.json").exists()
    result = snare_feat_here("predict", one_run, "--annotations", tmp_path / "missing.json", "--out",
                             tmp_path / "y.json")
    one_line_error(result, "missing.json")
    assert not (tmp_path / "y.json").exists()
