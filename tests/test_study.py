"""`snare-feat study` scaled down: a real tiny store, 2 seeds, 1 epoch, one fewer-views setting."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
from conftest import SMALL_MAGIC, SMALL_MAGIC_ARGS, snare_feat_here
from PIL import Image
from scipy import stats

from magic_model.config import TrainConfig
from magic_model.rundir import read_metrics
from magic_model.study import StudyConfig, format_study, run_study, study_variants
from snare_features.errors import BadInputError

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_study_table_json_and_figure(tiny_store, tmp_path: Path) -> None:
    folds = tmp_path / "folds"
    folds.mkdir()
    for name, src in (("train", tiny_store.train), ("val", tiny_store.val)):
        shutil.copy(src, folds / f"{name}.json")
    n_val = len(json.loads(tiny_store.val.read_text()))
    kinds = ["size" if i % 3 else "part" for i in range(n_val)]  # as `snare-feat synth` writes kinds.json
    (folds / "kinds.json").write_text(json.dumps({"val": kinds}))
    base = TrainConfig(train=str(folds / "train.json"), val=str(folds / "val.json"), out=str(tmp_path / "study"),
                       store=str(tiny_store.store_path), epochs=1, batch_size=64, warmup_steps=5,
                       options=SMALL_MAGIC)  # --set: every MAGiC row at this size, MATCH at its own
    cfg = StudyConfig(base, (0, 1), views=(2,))
    result = run_study(cfg)
    options = {name: json.loads((tmp_path / "study" / name / "seed-0" / "config.json").read_text())["config"]
               ["options"] for name in ("no-view-context", "match")}
    assert options["no-view-context"]["width"] == 64 and options["no-view-context"]["view_context"] is False
    assert "width" not in options["match"]  # a shared option goes to the rows whose model has it

    names = [v.name for v in study_variants((2,))]
    assert list(result["variants"]) == names == ["magic", "no-object-context", "no-view-context", "no-context",
                                                 "match", "zero-shot", "magic-2v", "match-2v"]
    magic, no_vc = result["variants"]["magic"]["val"], result["variants"]["no-view-context"]["val"]
    for split in ("visual", "blind", "all"):  # the p-values are scipy's Welch test on the per-seed values
        w = no_vc[split]["vs_magic"]
        ref = stats.ttest_ind(no_vc[split]["values"], magic[split]["values"], equal_var=False)
        assert len(no_vc[split]["values"]) == 2
        if w["p"] is not None:
            assert w["p"] == pytest.approx(ref.pvalue) and w["t"] == pytest.approx(ref.statistic)
            assert w["ci95"][0] <= w["diff"] <= w["ci95"][1]
    run = tmp_path / "study" / "magic" / "seed-1"
    best = max(read_metrics(run), key=lambda m: m["val_all"])
    assert magic["all"]["values"][1] == pytest.approx(best["val_all"])  # the best checkpoint, rescored
    assert set(magic["kinds"]) == {"part/visual", "part/blind", "size/visual", "size/blind"}
    assert result["variants"]["zero-shot"]["seeds"] == [0] and (tmp_path / "study" / "zero-shot").is_dir()
    assert set(result["views_curve"]["magic"]) == {"2", "all"}
    table = format_study(result)
    assert "no-view-context" in table and "p = " in table and "per kind of description" in table
    assert "80 % power" in table and all(row["val"]["all"]["vs_magic"] is None or "detectable" in
                                         row["val"]["all"]["vs_magic"] for row in result["variants"].values())
    saved = json.loads((tmp_path / "study" / "study.json").read_text())
    assert saved["variants"]["match"]["val"]["all"]["values"] == result["variants"]["match"]["val"]["all"]["values"]
    with Image.open(tmp_path / "study" / "study.png") as png:
        assert png.size[0] > 800 and png.size[1] > 300
    curves = result["curves"]  # learning curves: every trained all-views variant, mean over the seeds' epochs
    assert set(curves) == {"magic", "no-object-context", "no-view-context", "no-context", "match"}
    per_seed = [read_metrics(tmp_path / "study" / "match" / f"seed-{s}")[0]["val_all"] for s in (0, 1)]
    assert curves["match"]["epoch"] == [1] and curves["match"]["val_all"]["mean"] == [pytest.approx(
        sum(per_seed) / 2)]
    with Image.open(tmp_path / "study" / "study_curves.png") as png:
        assert png.size[0] > 800

    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "study").glob("*/seed-*/last.pt")}
    again = snare_feat_here("study", "--train", folds / "train.json", "--val", folds / "val.json", "--store",
                            tiny_store.store_path, "--seeds", "0-1", "--epochs", "1", "--warmup-steps", "5",
                            "--views", "2", "--out", tmp_path / "study", *SMALL_MAGIC_ARGS)  # re-reads the runs
    assert again.returncode == 0, again.stderr
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes and "match-2v" in again.stdout


def test_study_variants_runs_only_the_rows_asked_for(tiny_store, tmp_path: Path) -> None:
    out = tmp_path / "study"
    common = ("study", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path,
              "--seeds", "0-1", "--epochs", "1", "--warmup-steps", "5", "--views", "", "--out", out, *SMALL_MAGIC_ARGS)
    done = snare_feat_here(*common, "--variants", "match", "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)  # --json: only the JSON on stdout
    assert list(result["variants"]) == ["magic", "match"]  # MAGiC is every row's reference, so it always runs
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["magic", "match"]
    assert set(result["views_curve"]) == {"magic", "match"} and result["views"] == []
    assert result["variants"]["match"]["val"]["all"]["vs_magic"] is not None
    with Image.open(out / "study.png") as png:  # the bars alone: --views "" leaves no fewer-views curve to draw
        assert 800 < png.size[0] < 1000

    wrong = snare_feat_here(*common, "--variants", "magic,no-such-row")
    assert wrong.returncode != 0 and "--variants: no variant no-such-row" in wrong.stderr
    assert len(wrong.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(("options", "message"), [({"view_context": False}, "--set view_context: the study's rows "
                                                   "set it themselves"),
                                                  ({"depth": 2}, "--set depth: no model of the study has that option")])
def test_a_study_refuses_model_options_that_define_its_rows_or_that_no_model_has(options: dict, message: str) -> None:
    base = TrainConfig(train="train.json", val="val.json", out="study", options=options)
    with pytest.raises(BadInputError, match=message):
        StudyConfig(base, (0,))


def test_detectable_difference_is_found_four_times_in_five() -> None:
    """Simulated studies with the true gap set to `detectable`: Welch's test says p < 0.05 in about 80 % of them
    (independent draws from the ones it was found with)."""
    import numpy as np

    from magic_model.study import detectable_difference

    rng = np.random.default_rng(0)
    for sd_a, sd_b, n in ((0.024, 0.024, 5), (0.02, 0.035, 3), (0.03, 0.03, 10)):
        gap = detectable_difference(sd_a, sd_b, n, n)
        a = rng.normal(gap, sd_a, size=(20000, n))
        b = rng.normal(0.0, sd_b, size=(20000, n))
        found = (stats.ttest_ind(a, b, axis=1, equal_var=False).pvalue < 0.05).mean()
        assert found == pytest.approx(0.8, abs=0.02), (sd_a, sd_b, n, gap, found)
    assert detectable_difference(0.024, 0.024, 42, 42) < detectable_difference(0.024, 0.024, 5, 5) / 3


def test_a_study_rerun_with_another_train_file_refuses_the_runs_trained_on_the_old_one(tiny_store,
                                                                                          tmp_path: Path) -> None:
    """A rerun resumes or re-reads finished runs; runs trained on another --train file are not reported as trained
    on the new one: the rerun stops, naming the run and the option."""
    other = tmp_path / "other-train.json"
    other.write_text(json.dumps(json.loads(tiny_store.train.read_text())[:200]))
    base = TrainConfig(train=str(tiny_store.train), val=str(tiny_store.val), out=str(tmp_path / "study"),
                       store=str(tiny_store.store_path), epochs=1, batch_size=64, warmup_steps=5, options=SMALL_MAGIC)
    run_study(StudyConfig(base, (0,), views=(), only=("magic",)))
    before = (tmp_path / "study" / "magic" / "seed-0" / "config.json").read_bytes()
    again = StudyConfig(replace(base, train=str(other)), (0,), views=(), only=("magic",))
    with pytest.raises(BadInputError, match=f"{tmp_path / 'study' / 'magic' / 'seed-0'}: holds a run trained with "
                                            f"other options: train = '{tiny_store.train}' \\(now '{other}'\\)"):
        run_study(again)
    assert (tmp_path / "study" / "magic" / "seed-0" / "config.json").read_bytes() == before


def test_a_study_into_a_folder_that_is_not_ours_is_refused(tiny_store, tmp_path: Path) -> None:
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("a user's notes")
    result = snare_feat_here("study", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                             tiny_store.store_path, "--seeds", "0-0", "--epochs", "1", "--views", "", "--out", theirs)
    assert result.returncode == 1 and result.stderr.strip().splitlines() == [
        f"error: {theirs}: not empty and not made by snare-feat (no .snare-feat.json in it), so a study is not "
        "written there (nothing in it is replaced or removed); give a new or empty folder"]
    assert [p.name for p in theirs.iterdir()] == ["notes.txt"]


def test_adjusted_p_values_are_benjamini_hochberg_as_scipy_computes_them() -> None:
    """Hand-worked BH on four p-values (m = 4: p * m / rank, then the running minimum from the largest), with a
    missing test left out of the family; and scipy's own function on random ones."""
    import numpy as np

    from magic_model.study import adjust_p

    got = adjust_p([0.01, 0.04, None, 0.03, 0.2])
    assert got[2] is None
    assert got[0] == pytest.approx(0.04) and got[1] == pytest.approx(0.04 * 4 / 3)
    assert got[3] == pytest.approx(0.04 * 4 / 3) and got[4] == pytest.approx(0.2)
    p = np.random.default_rng(1).uniform(0, 0.2, size=9)
    assert adjust_p(list(p)) == pytest.approx(list(stats.false_discovery_control(p, method="bh")))
    assert adjust_p([None, None]) == [None, None] and adjust_p([]) == []


def made_up_scores() -> dict:
    """Per-seed scores as `score_run` returns them, for four rows and three seeds (no training)."""
    accuracy = {"magic": (0.80, 0.82, 0.81), "no-view-context": (0.78, 0.77, 0.80),
                "no-object-context": (0.70, 0.75, 0.72), "match": (0.81, 0.79, 0.83)}
    side = {"magic": (30, 32, 35), "no-view-context": (20, 25, 22), "no-object-context": (30, 31, 29),
            "match": (26, 24, 28)}  # correct of 40 one-sided-part entries
    sticker = {"magic": (25, 27, 26), "no-view-context": (18, 16, 20), "no-object-context": (24, 26, 25),
               "match": (15, 17, 14)}  # correct of 30 sticker entries
    scores: dict = {}
    for name, values in accuracy.items():
        for split, shift in (("val", 0.0), ("test", -0.01)):
            scores.setdefault(name, {})[split] = [
                {"seed": seed, "visual": a + shift + 0.02, "blind": a + shift - 0.02, "all": a + shift,
                 "kinds": {"side/visual": side[name][seed] / 40},
                 "kind_counts": {"side": [side[name][seed], 40], "size": [int(60 * (a + shift)), 60],
                                 "count-compare": [10 + seed, 20], "sticker": [sticker[name][seed], 30]}}
                for seed, a in enumerate(values)]
    return scores


def test_study_summary_corrects_the_rows_p_values_and_tests_each_claim_on_its_kinds(tmp_path: Path) -> None:
    from magic_model.study import CORRECTION, summarize_study

    base = TrainConfig(train="train.json", val="val.json", out=str(tmp_path / "study"), store="s.zarr")
    variants = [v for v in study_variants(()) if v.name in ("magic", "no-view-context", "no-object-context",
                                                            "match")]
    scores = made_up_scores()
    result = summarize_study(scores, StudyConfig(base, (0, 1, 2), views=()), variants, 8)
    for split in ("val", "test"):
        tests = [result["variants"][n][split]["all"]["vs_magic"] for n in ("no-object-context", "no-view-context",
                                                                             "match")]
        raw = [stats.ttest_ind([s["all"] for s in scores[n][split]], [s["all"] for s in scores["magic"][split]],
                               equal_var=False).pvalue for n in ("no-object-context", "no-view-context", "match")]
        assert [t["p"] for t in tests] == pytest.approx(raw)  # the raw p kept beside the adjusted one
        assert [t["p_adjusted"] for t in tests] == pytest.approx(list(stats.false_discovery_control(raw)))
        assert result["variants"]["magic"][split]["all"]["vs_magic"] is None
    assert result["correction"] == CORRECTION and "Benjamini-Hochberg" in CORRECTION
    by_name = {c["claim"]: c for c in result["claims"]}
    assert len(by_name) == 5
    claims = {c["variant"]: c for c in result["claims"] if c["kinds"] != ["sticker"]}
    assert set(claims) == {"no-view-context", "no-object-context", "match"}
    sticker = [c for c in result["claims"] if c["kinds"] == ["sticker"]]
    assert [c["variant"] for c in sticker] == ["no-view-context", "match"]
    assert sticker[1]["test"]["variant"] == pytest.approx([15 / 30, 17 / 30, 14 / 30])  # MATCH, per seed
    view = claims["no-view-context"]["test"]  # MAGiC vs no view context on the one-sided part only
    assert view["magic"] == pytest.approx([30 / 40, 32 / 40, 35 / 40])
    expected = stats.ttest_ind([30 / 40, 32 / 40, 35 / 40], [20 / 40, 25 / 40, 22 / 40], equal_var=False)
    assert view["test"]["p"] == pytest.approx(expected.pvalue) and view["test"]["diff"] > 0
    objects = claims["no-object-context"]["val"]["magic"]  # comparatives and count comparisons pooled
    assert objects[0] == pytest.approx((int(60 * 0.80) + 10) / 80)
    claim_p = [c["test"]["test"]["p"] for c in result["claims"]]  # the five claims corrected among themselves
    assert [c["test"]["test"]["p_adjusted"] for c in result["claims"]] == \
        pytest.approx(list(stats.false_discovery_control(claim_p)))
    table = format_study(result)
    assert "p (BH)" in table and "Benjamini-Hochberg" in table
    assert "view context on one-sided parts (vs no-view-context, kinds side)" in table
    line = next(x for x in table.splitlines() if x.startswith("no-view-context"))
    assert f"p = {tests[1]['p']:.3g} ({tests[1]['p_adjusted']:.3g})" in line


def test_the_views_claim_compares_magics_gain_from_one_view_with_matchs_where_the_one_view_rows_ran(
        tmp_path: Path) -> None:
    """MAGiC's accuracy should grow with the views more than MATCH's: per seed, all views minus one view for each
    model, Welch's test of the two gains (scipy), corrected with the other claims; no such claim without the
    1-view rows (the test above: five claims)."""
    from magic_model.study import VIEWS_CLAIM, summarize_study

    scores = made_up_scores()
    one_view = {"magic-1v": (0.70, 0.74, 0.72), "match-1v": (0.80, 0.77, 0.83)}
    for name, values in one_view.items():
        scores[name] = {split: [{"seed": seed, "visual": a, "blind": a, "all": a + shift} for seed, a in
                                enumerate(values)] for split, shift in (("val", 0.0), ("test", -0.01))}
    base = TrainConfig(train="train.json", val="val.json", out=str(tmp_path / "study"), store="s.zarr")
    names = ("magic", "no-view-context", "no-object-context", "match", "magic-1v", "match-1v")
    variants = [v for v in study_variants((1,)) if v.name in names]
    result = summarize_study(scores, StudyConfig(base, (0, 1, 2), views=(1,)), variants, 8)
    assert len(result["claims"]) == 6
    views = next(c for c in result["claims"] if c["claim"] == VIEWS_CLAIM)["test"]
    magic_gain = [0.80 - 0.70, 0.82 - 0.74, 0.81 - 0.72]  # the test split's shift cancels within a model
    match_gain = [0.81 - 0.80, 0.79 - 0.77, 0.83 - 0.83]
    assert views["magic"] == pytest.approx(magic_gain) and views["variant"] == pytest.approx(match_gain)
    expected = stats.ttest_ind(magic_gain, match_gain, equal_var=False)
    assert views["test"]["p"] == pytest.approx(expected.pvalue) and views["test"]["diff"] > 0
    claim_p = [c["test"]["test"]["p"] for c in result["claims"]]
    assert [c["test"]["test"]["p_adjusted"] for c in result["claims"]] == \
        pytest.approx(list(stats.false_discovery_control(claim_p)))
    assert VIEWS_CLAIM in format_study(result)
