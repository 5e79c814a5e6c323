"""The console script as a user meets it: `--help` shows what each option defaults to."""

from __future__ import annotations

from conftest import snare_feat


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
    for shown in ("[default: 320", "[default: 20", "[default: 2500", "[default: 0]", "[default: demo_out]"):
        assert shown in text, shown


def test_after_a_demo_the_default_store_points_at_the_demos(tiny_store, tmp_path) -> None:
    """`make demo` leaves demo_out/features.zarr; `info` / `verify` / `export` with the default --store found no store
    and said "run extract": they now name the demo's store."""
    import shutil

    from conftest import one_line_error

    one_line_error(snare_feat("info", cwd=tmp_path), "cache/features.zarr: no feature store here",
                   "run `snare-feat extract")
    shutil.copytree(tiny_store.store_path, tmp_path / "demo_out" / "features.zarr")
    for command in ("info", "verify"):
        one_line_error(snare_feat(command, cwd=tmp_path), "cache/features.zarr: no feature store here",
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
            str(tiny_store.store_path), "--epochs", "1", "--batch-size", "100", "--device", "cpu", "--no-progress"]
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
