"""The console script as a user meets it: `--help` shows what each option defaults to."""

from __future__ import annotations

from conftest import SMALL_MAGIC, SMALL_MAGIC_ARGS, snare_feat, snare_feat_here


def test_the_entry_point_run_in_process_gives_what_the_console_script_gives(tiny_store, tmp_path) -> None:
    """`snare_feat_here`, which most refusal tests use, against the installed script: exit codes 0, 1 and 2."""
    cases = [("info", "--store", tiny_store.store_path), ("info", "--store", tmp_path / "none.zarr"),
             ("eval", tmp_path), ("eval", tmp_path, "--split", "test")]
    for args in cases:
        real, here = snare_feat(*args), snare_feat_here(*args)
        assert (here.returncode, here.stdout, here.stderr) == (real.returncode, real.stdout, real.stderr), args
    assert [snare_feat_here(*args).returncode for args in cases] == [0, 1, 1, 2]


def test_help_shows_the_defaults() -> None:
    """rich took `[default: ViT-B-32]` in a help text for markup and dropped it; demo's options showed none."""
    extract = snare_feat("extract", "--help")
    assert extract.returncode == 0, extract.stderr
    text = " ".join(extract.stdout.split())  # the help wraps at 80 columns
    for shown in ("[default: ViT-B-32]", "[default: openai]", "[default: 6-13]", "[default: float16]",
                  "[default: cache/features.zarr]"):
        assert shown in text, shown
    demo = snare_feat("demo", "--help")
    text = " ".join(demo.stdout.split())
    for shown in ("[default: 320", "[default: 12", "[default: 4000", "[default: 0]", "[default: demo_out]",
                  "[default: 96", "[default: 600"):
        assert shown in text, shown


def test_after_a_demo_the_default_store_points_at_the_demos(tiny_store, tmp_path) -> None:
    """`make demo` leaves demo_out/features.zarr; `info` / `verify` / `export` with the default --store found no store
    and said "run extract": they now name the demo's store."""
    import shutil

    from conftest import one_line_error

    one_line_error(snare_feat_here("info", cwd=tmp_path), "cache/features.zarr: no feature store here",
                   "run `snare-feat extract")
    shutil.copytree(tiny_store.store_path, tmp_path / "demo_out" / "features.zarr")
    for command in ("info", "verify"):
        one_line_error(snare_feat_here(command, cwd=tmp_path), "cache/features.zarr: no feature store here",
                       "--store demo_out/features.zarr")
    assert snare_feat("info", "--store", "demo_out/features.zarr", cwd=tmp_path).returncode == 0


def test_a_warmup_longer_than_the_whole_run_is_warned_about_once(tiny_store, tmp_path) -> None:
    """The paper's 10,000 warm-up steps fit SNARE's 39,104 training entries; on a small benchmark the whole run was
    shorter (the demo's LR never passed 17 % of its peak) and nothing said so. The value is kept as given, with one
    warning line naming the numbers; a warm-up that fits says nothing."""
    import json
    import os
    import subprocess

    from conftest import SNARE_FEAT

    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"} | {"OMP_NUM_THREADS": "1"}
    args = [str(SNARE_FEAT), "train", "--train", str(tiny_store.train), "--val", str(tiny_store.val), "--store",
            str(tiny_store.store_path), "--epochs", "1", "--batch-size", "100", "--device", "cpu", "--no-progress",
            *SMALL_MAGIC_ARGS]
    long = subprocess.run([*args, "--out", str(tmp_path / "long")], capture_output=True, text=True, env=env,
                          timeout=300)
    assert long.returncode == 0, long.stderr
    warned = [line for line in long.stderr.splitlines() if "--warmup-steps" in line]
    assert warned == ["warning: --warmup-steps 10000 is longer than the whole run (1 epochs x 3 batches = 3 steps): "
                      "the learning rate ends at 0.03 % of --lr 0.001; give --warmup-steps 3 or fewer to reach it"]
    assert json.loads((tmp_path / "long" / "config.json").read_text())["config"]["warmup_steps"] == 10000
    fits = subprocess.run([*args, "--warmup-steps", "3", "--out", str(tmp_path / "fits")], capture_output=True,
                          text=True, env=env, timeout=300)
    assert fits.returncode == 0 and "warmup" not in fits.stderr, fits.stderr


def test_study_warns_about_views_that_no_chosen_variant_uses(tiny_store, tmp_path) -> None:
    """`study --variants magic,match --views 2` dropped the 2-view rows without a word (they are magic-2v and
    match-2v): --help names them, and a --views value none of the chosen variants uses is warned about."""
    import json

    text = " ".join(snare_feat_here("study", "--help").stdout.split())
    assert "magic-Kv, match-Kv" in text and "magic-2v" in text
    args = ["study", "--train", tiny_store.train, "--val", tiny_store.val, "--store", tiny_store.store_path,
            "--seeds", "0-0", "--epochs", "1", "--warmup-steps", "5", "--device", "cpu", *SMALL_MAGIC_ARGS, "--json"]
    result = snare_feat_here(*args, "--variants", "magic", "--views", "2,4", "--out", tmp_path / "study")
    assert result.returncode == 0, result.stderr
    assert [line for line in result.stderr.splitlines() if line.startswith("warning:")] == [
        "warning: --views 2,4: none of the --variants trains with them; add magic-2v, match-2v, magic-4v, match-4v "
        "to --variants for those rows"]
    assert set(json.loads(result.stdout)["variants"]) == {"magic"}
    kept = snare_feat_here(*args, "--variants", "magic,magic-2v", "--views", "2", "--out", tmp_path / "study")
    assert kept.returncode == 0 and "warning:" not in kept.stderr, kept.stderr
    assert set(json.loads(kept.stdout)["variants"]) == {"magic", "magic-2v"}
    # the table of one seed: "+- 0.0" claimed a spread that one run cannot have (the runs are re-read, not trained)
    table = snare_feat_here(*args[:-1], "--variants", "magic,magic-2v", "--views", "2", "--out", tmp_path / "study")
    assert table.returncode == 0 and "(1 run)" in table.stdout and "+- 0.0" not in table.stdout, table.stdout


def test_help_shows_metavars_not_python_types() -> None:
    """`--annotations <list[Path]>` and `--object <list[str]>` showed Python types where a user reads what to type."""
    extract, ask = (" ".join(snare_feat(c, "--help").stdout.split()) for c in ("extract", "ask"))
    assert "--annotations FILE" in extract and "--object PHOTOS" in ask
    assert "list[" not in extract + ask and "<bool>" not in extract + ask


def test_eval_split_test_points_at_the_labelled_test_file(tmp_path) -> None:
    """`eval --split test` said only "'test' is not one of 'train', 'val'": it now says how to score a test file."""
    result = snare_feat("eval", tmp_path, "--split", "test")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    text = " ".join(result.stderr.split())
    assert "'test' is not one of 'train', 'val'" in text and "--annotations FILE" in text, text


def test_a_one_seed_sweep_says_one_run_instead_of_a_std_of_zero(tiny_store, tmp_path) -> None:
    result = snare_feat_here("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                             tiny_store.store_path, "--epochs", "1", "--warmup-steps", "5", "--device", "cpu",
                             "--seeds", "0-0", "--out", tmp_path / "sweep", "--no-progress", *SMALL_MAGIC_ARGS)
    assert result.returncode == 0, result.stderr
    (std,) = [line for line in result.stdout.splitlines() if line.startswith("std")]
    assert std.split() == ["std", "-", "(1", "run)"]


def test_train_json_keeps_stdout_for_the_result_and_epochs_in_percent(tiny_store, tmp_path) -> None:
    """With progress on (the default), the per-epoch line went to stdout before `--json`'s line, and printed
    fractions (val all 0.530) where the summary prints percent: it goes to stderr, in percent."""
    import json

    result = snare_feat_here("train", "--train", tiny_store.train, "--val", tiny_store.val, "--store",
                             tiny_store.store_path, "--epochs", "1", "--warmup-steps", "5", "--device", "cpu", "--out",
                             tmp_path / "run", *SMALL_MAGIC_ARGS, "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)  # the one line on stdout
    (line,) = [line for line in result.stderr.splitlines() if line.startswith("epoch 1/1")]
    assert f"val all {100 * summary['best']['all']:.1f} %" in line and "train acc " in line


def test_ctrl_c_before_the_first_epoch_does_not_promise_finished_epochs(tiny_store, tmp_path) -> None:
    """Ctrl-C while the data loaded said "finished epochs are kept": what the hint says is read at the interrupt,
    from the run folder (a checkpoint, only a config, nothing), for a run and for a seed sweep."""
    import shutil

    from cli.train_cmds import interrupt_hint
    from magic_model.config import TrainConfig
    from magic_model.train import train

    assert "no run was written" in interrupt_hint(tmp_path / "nothing")
    run = tmp_path / "sweep" / "seed-0"
    train(TrainConfig(train=str(tiny_store.train), val=str(tiny_store.val), out=str(run),
                      store=str(tiny_store.store_path), epochs=1, warmup_steps=5, device="cpu", options=SMALL_MAGIC),
          progress=False)
    for folder in (run, tmp_path / "sweep"):
        assert interrupt_hint(folder).startswith(f"finished epochs are kept in {folder}")
    started = tmp_path / "started"
    started.mkdir()
    shutil.copy(run / "config.json", started / "config.json")  # killed after config.json, before epoch 1
    hint = interrupt_hint(started)
    assert "no epoch had finished" in hint and f"train --resume {started}" in hint and "kept" not in hint
