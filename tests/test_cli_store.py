"""The store commands through the real CLI: extract --json, info --json, verify, export."""

import json

from conftest import TINY_CONFIG, make_screenshots
from typer.testing import CliRunner

from cli.app import expand_multi_values, get_app

runner = CliRunner()
IDS = [f"{i:x}" * 32 for i in range(1, 6)]


def invoke(*args: str):
    return runner.invoke(get_app(), expand_multi_values(list(args)))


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
