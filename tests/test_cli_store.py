"""The store commands through the real CLI: extract --json, info --json, verify, export, and their exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr
from conftest import TINY_CONFIG, make_screenshots, one_line_error, snare_feat, snare_feat_here, tiny_spec
from typer.testing import CliRunner

from cli.app import expand_multi_values, get_app
from snare_features.extract import ExtractConfig, run_extract
from snare_features.sources import ViewSource
from snare_features.store import FeatureStore

runner = CliRunner()
IDS = [f"{i:x}" * 32 for i in range(1, 6)]


def invoke(*args: str):
    return runner.invoke(get_app(), expand_multi_values(list(args)))


def extracted_store(tmp_path: Path) -> str:
    """A finished store of the five objects, extracted with the tiny model."""
    shots = make_screenshots(tmp_path / "shots", IDS)
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps([{"annotation": f"the thing number {i}", "objects": IDS[i:i + 2], "ans": 0,
                                "visual": True} for i in range(len(IDS) - 1)]))
    cfg = ExtractConfig(source=ViewSource(shots), annotations=[ann], encoder=tiny_spec(),
                        store=str(tmp_path / "s.zarr"), workers=0, progress=False, dtype="float32")
    run_extract(cfg)
    return cfg.store


def test_verify_finding_nan_rows_or_no_store_exits_1(tmp_path: Path) -> None:
    store = extracted_store(tmp_path)
    image = zarr.open_array(f"{store}/{FeatureStore(store).keys()[0]}/image", mode="r+")
    image[2, 3] = np.nan
    result = snare_feat("verify", "--store", store)
    assert result.returncode == 1 and "NaN/inf" in result.stdout, result.stdout + result.stderr
    assert snare_feat("verify", "--store", tmp_path / "missing.zarr").returncode == 1


def test_usage_and_input_errors_of_extract_and_info_exit_non_zero(tmp_path: Path) -> None:
    assert snare_feat("extract", "--bogus").returncode == 2
    assert snare_feat("extract", "--precision", "fp8").returncode == 2
    one_line_error(snare_feat_here("extract", "--store", tmp_path / "s.zarr"), "nothing to encode")
    assert snare_feat("info", "--store", tmp_path / "none.zarr").returncode == 1


def test_extract_info_verify_export(tmp_path):
    shots = make_screenshots(tmp_path / "shots", IDS)
    ann = [tmp_path / "a.json", tmp_path / "b.json"]
    ann[0].write_text(json.dumps([{"annotation": "a red mug", "objects": IDS[:2], "ans": 0, "visual": True}]))
    ann[1].write_text(json.dumps([{"annotation": "the tall one", "objects": IDS[2:4]}]))
    store = str(tmp_path / "s.zarr")
    common = ["--model", str(TINY_CONFIG), "--pretrained", "none", "--store", store, "--workers", "0"]
    result = invoke("extract", "--screenshots", str(shots), "--annotations", *map(str, ann), *common, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["objects_encoded"] == 4 and summary["texts_encoded"] == 2
    assert {"objects_skipped", "texts_skipped", "encoder_key"} <= set(summary)

    info = json.loads(invoke("info", "--store", store, "--json").stdout)
    assert len(info) == 1 and info[0]["key"] == summary["encoder_key"]
    assert {k: info[0][k] for k in ("n_objects", "n_views", "image_dim", "n_texts", "text_width", "complete")} == {
        "n_objects": 4, "n_views": 8, "image_dim": 32, "n_texts": 2, "text_width": 64, "complete": True}
    assert info[0]["pretrained"] == "none" and info[0]["model"].endswith("tiny-clip.json")
    assert invoke("verify", "--store", store).exit_code == 0

    out = tmp_path / "f.h5"
    assert invoke("export", "--store", store, "--format", "h5", "--out", str(out)).exit_code == 0
    assert out.stat().st_size > 0

    all_objects = invoke("extract", "--screenshots", str(shots), *common, "--json")  # no annotations: every folder
    assert json.loads(all_objects.stdout.strip().splitlines()[-1])["objects_encoded"] == 1

    marker = next((tmp_path / "s.zarr" / "_units").glob("*/object/*.json"))
    marker.unlink()  # as if the run had been killed before this unit finished
    broken = invoke("verify", "--store", store)
    assert broken.exit_code == 1 and "allocated but not finished" in broken.stdout


def test_usage_errors_are_clear(tmp_path):
    result = invoke("extract", "--store", str(tmp_path / "s.zarr"))
    assert result.exit_code == 1 and "nothing to encode" in str(result.exception)
    assert "Examples" in invoke("extract", "--help").stdout
