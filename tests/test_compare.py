"""`snare-feat diff` (issue 19): two groups compared row for row, on real stores: an fp32 and a bf16 extraction
of the same objects with the tiny encoder, and SNARE's json.gz release format written from the fp32 features
and imported (pooled text only, float16, another set of views)."""

from __future__ import annotations

import gzip
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import SNARE, make_screenshots, one_line_error, snare_feat, snare_feat_here, tiny_spec

from snare_features.extract import ExtractConfig, run_extract
from snare_features.legacy import import_legacy
from snare_features.sources import ViewSource
from snare_features.store import FeatureStore
from snare_features.store.compare import cosine_rows, diff_groups, format_diff, split_store_key

RELEASE_VIEWS = (13, 6, 9, 7)  # a subset, in another order: compared by view number, not position


@dataclass
class Groups:
    store: Path
    fp32: str
    bf16: str
    release: Path  # a store holding the import of the fp32 features
    objects: list[str]
    texts: list[str]
    base: Path

    def spec(self, key: str) -> str:
        return f"{self.store}:{key}"


def write_json_gz(path: Path, data: dict[str, list[float]]) -> Path:
    with gzip.open(path, "wt", encoding="utf-8") as f:
        json.dump(data, f)
    return path


def write_release(base: Path, group, objects: list[str], texts: list[str], dim: int | None = None,
                  views: dict[int, int] | None = None) -> tuple[Path, Path]:
    """SNARE's release files from a group's features: frames {"<id>-<k>": [floats]}, langfeat {text: [floats]}.
    `dim` cuts the vectors (a release of another size); `views` maps release view numbers to the group's."""
    images = group.read_images(objects).astype(np.float32)
    stored = list(group.attrs["views"])
    views = views or {v: v for v in stored}
    frames = {f"{o}-{k}": images[n, stored.index(v), :dim].tolist() for n, o in enumerate(objects)
              for k, v in views.items()}
    pooled = group.read_texts(texts).pooled.astype(np.float32)
    lang = {t: pooled[n, :dim].tolist() for n, t in enumerate(texts)}
    return write_json_gz(base / "frames.json.gz", frames), write_json_gz(base / "langfeat.json.gz", lang)


@pytest.fixture(scope="module")
def groups(tmp_path_factory: pytest.TempPathFactory) -> Groups:
    base = tmp_path_factory.mktemp("compare")
    entries = json.loads((SNARE / "val.json").read_text())[:12]
    (base / "ann.json").write_text(json.dumps(entries))
    objects = list(dict.fromkeys(o for e in entries for o in e["objects"]))
    shots = make_screenshots(base / "shots", objects)
    store = base / "features.zarr"
    keys = []
    for precision in ("fp32", "bf16"):
        summary = run_extract(ExtractConfig(source=ViewSource(shots), annotations=[base / "ann.json"],
                                            encoder=tiny_spec(precision), store=str(store), workers=0,
                                            progress=False, dtype="float32", unit_rows={"object": 4, "text": 4}))
        keys.append(summary.encoder_key)
    fp32 = FeatureStore(store).group(keys[0])
    texts = fp32.texts()
    frames, lang = write_release(base, fp32, objects, texts)
    import_legacy(str(base / "release.zarr"), frames, lang, "snare-release", views=RELEASE_VIEWS)
    return Groups(store, keys[0], keys[1], base / "release.zarr", objects, texts, base)


def test_a_group_against_itself_is_identical(groups: Groups) -> None:
    result = diff_groups(groups.spec(groups.fp32), groups.spec(groups.fp32), tolerance=0.0)
    for part in ("image", "text_pooled", "text_tokens"):
        assert result[part]["cosine"]["min"] == 1.0 and result[part]["max_abs_diff"]["max"] == 0.0, part
        assert result[part]["nonfinite"] == 0
    assert result["image"]["rows"] == len(groups.objects) * 8 and result["text_pooled"]["rows"] == len(groups.texts)
    assert result["record"] == [] and result["within_tolerance"] is True
    cli = snare_feat_here("diff", groups.spec(groups.fp32), groups.spec(groups.fp32), "--tolerance", "0")
    assert cli.returncode == 0, cli.stderr
    assert "record fields that differ: none" in cli.stdout and cli.stdout.rstrip().endswith("yes")


def test_bf16_differs_from_fp32_but_stays_close(groups: Groups) -> None:
    result = diff_groups(groups.spec(groups.fp32), groups.spec(groups.bf16))
    for part in ("image", "text_pooled", "text_tokens"):
        cos = result[part]["cosine"]
        assert 0.99 < cos["min"] <= cos["p1"] <= cos["median"] < 1.0, (part, cos)
        assert result[part]["max_abs_diff"]["max"] > 0
    assert result["common"] == {"objects": len(groups.objects), "texts": len(groups.texts),
                                "views": list(range(6, 14))}
    assert result["text_tokens"]["compared"] is True and result["text_tokens"]["length_mismatch"] == 0
    fields = {r["field"]: (r["a"], r["b"]) for r in result["record"]}
    assert fields["precision"] == ("fp32", "bf16") and fields["identity.features.precision"] == ("fp32", "bf16")
    assert "weights_hash" not in fields and "model" not in fields  # the same weights, the same model

    # The worst image row is named, and its numbers are those of its two stored vectors.
    worst = result["image"]["worst"][0]
    a = FeatureStore(groups.store).group(groups.fp32)
    b = FeatureStore(groups.store).group(groups.bf16)
    k = list(a.attrs["views"]).index(worst["view"])
    va = a.read_images([worst["object_id"]])[0, k].astype(np.float64)
    vb = b.read_images([worst["object_id"]])[0, k].astype(np.float64)
    assert worst["cosine"] == pytest.approx(float(va @ vb / np.linalg.norm(va) / np.linalg.norm(vb)), abs=1e-12)
    assert worst["cosine"] == result["image"]["cosine"]["min"]
    assert worst["max_abs_diff"] == float(np.abs(va - vb).max())
    assert f"{worst['object_id']} view {worst['view']}" in format_diff(result)

    loose = snare_feat_here("diff", groups.spec(groups.fp32), groups.spec(groups.bf16), "--tolerance", "0.01")
    assert loose.returncode == 0, loose.stderr
    assert "precision: fp32 | bf16" in loose.stdout
    tight = snare_feat_here("diff", groups.spec(groups.fp32), groups.spec(groups.bf16), "--tolerance", "0", "--json")
    assert tight.returncode == 1, tight.stderr
    parsed = json.loads(tight.stdout)  # only the JSON on stdout
    assert parsed["within_tolerance"] is False and parsed["tolerance"] == 0
    assert {f.split(":")[0] for f in parsed["failing"]} == {"image", "text_pooled", "text_tokens"}
    assert parsed["image"]["cosine"]["min"] == pytest.approx(result["image"]["cosine"]["min"])


def test_release_import_of_the_same_features_matches_within_float16_rounding(groups: Groups) -> None:
    result = diff_groups(groups.spec(groups.fp32), groups.release)  # the release store holds one group: no key
    assert result["common"]["views"] == [6, 7, 9, 13]  # the views both hold, in A's order
    assert [v["view"] for v in result["image"]["per_view"]] == [6, 7, 9, 13]
    a = FeatureStore(groups.store).group(groups.fp32)
    images, pooled = a.read_images(groups.objects), a.read_texts(groups.texts).pooled
    # float32 features stored as float16: each value moves by at most half a float16 step (2^-11 relative)
    for part, values in (("image", images), ("text_pooled", pooled)):
        bound = float(np.abs(values).max()) * 2.0 ** -11
        assert 0 < result[part]["max_abs_diff"]["max"] <= bound, part
        assert 1 - 1e-5 < result[part]["cosine"]["min"] < 1.0, part
    assert result["text_tokens"]["compared"] is False and "snare-release" in result["text_tokens"]["why"]
    fields = {r["field"]: (r["a"], r["b"]) for r in result["record"]}
    assert fields["source"] == (None, "SNARE release") and fields["dtype"] == ("float32", "float16")
    assert fields["weights_hash"][0] == a.attrs["weights_hash"] and fields["weights_hash"][1] is None
    assert {"precision", "pretrained", "model", "views", "text_tokens"} <= set(fields)

    cli = snare_feat_here("diff", groups.spec(groups.fp32), f"file://{groups.release}")  # a URL without a key
    assert cli.returncode == 0, cli.stderr
    assert "not compared: no token features" in cli.stdout and "source: (none) | SNARE release" in cli.stdout


def test_a_store_path_names_its_group_after_the_last_colon(groups: Groups, tmp_path: Path) -> None:
    assert split_store_key("file:///x/f.zarr") == ("file:///x/f.zarr", None)
    assert split_store_key("s3://bucket/f.zarr") == ("s3://bucket/f.zarr", None)
    assert split_store_key("s3://bucket/f.zarr:ViT-B-32-0123") == ("s3://bucket/f.zarr", "ViT-B-32-0123")
    assert split_store_key("simplecache::s3://b/f.zarr") == ("simplecache::s3://b/f.zarr", None)
    assert split_store_key("cache/f.zarr:hf-hub:org_model-01") == ("cache/f.zarr", "hf-hub:org_model-01")
    assert split_store_key("f.zarr:_units") == ("f.zarr:_units", None)  # not a group key
    odd = tmp_path / "store:v2.zarr"
    odd.mkdir()
    assert split_store_key(str(odd)) == (str(odd), None)  # a local path that exists is a store
    result = diff_groups(f"file://{groups.store}:{groups.fp32}", groups.spec(groups.fp32))
    assert result["a"]["key"] == groups.fp32 and result["within_tolerance"]


def files_of(*stores: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for s in stores for p in sorted(s.rglob("*"))
            if p.is_file()}


def test_groups_that_cannot_be_compared_are_one_line_errors(groups: Groups) -> None:
    base = groups.base
    a = groups.spec(groups.fp32)
    fp32 = FeatureStore(groups.store).group(groups.fp32)
    frames, _ = write_release(base, fp32, groups.objects, groups.texts, dim=16)  # another encoder size
    import_legacy(str(base / "small.zarr"), frames, None, "small")
    other = [f"{n:032x}" for n in range(3)]
    make_screenshots(base / "other-shots", other)
    run_extract(ExtractConfig(source=ViewSource(base / "other-shots"), encoder=tiny_spec(), workers=0,
                              store=str(base / "other.zarr"), progress=False, dtype="float32"))  # no text either
    frames, _ = write_release(base, fp32, groups.objects, groups.texts, views={0: 6, 1: 7})
    import_legacy(str(base / "views.zarr"), frames, None, "views01", views=(0, 1))  # no view in common, no text
    before = files_of(groups.store, groups.release)
    cases = [
        ((str(base / "missing.zarr"), a), ("missing.zarr", "no feature store")),
        ((f"{groups.store}:no-such-group", a), ("no encoder group 'no-such-group'",)),
        ((str(groups.store), a), ("holds 2 encoder groups", ":KEY")),
        ((a, str(base / "small.zarr")), ("32 dimensions", "16", "different encoders")),
        ((a, str(base / "other.zarr")), ("no rows in common",)),
        ((a, str(base / "views.zarr")), ("no rows in common", "none in common")),
    ]
    for args, needles in cases:
        result = snare_feat_here("diff", *args)
        one_line_error(result, *needles)
        assert result.returncode == 2 and result.stdout == "", args
    with FeatureStore(groups.store).lock(groups.bf16):  # as a running extract holds it
        one_line_error(result := snare_feat("diff", a, groups.spec(groups.bf16), "--json"), "being written by pid")
        assert result.returncode == 2 and result.stdout == ""
    assert files_of(groups.store, groups.release) == before  # diff writes nothing


def test_cosine_of_rows_is_exact_for_equal_rows_and_defined_for_zero_rows() -> None:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((50, 7)).astype(np.float16)
    assert (cosine_rows(a, a) == 1.0).all()
    b = rng.standard_normal((50, 7))
    want = np.sum(a.astype(np.float64) * b, axis=1) / np.linalg.norm(a.astype(np.float64), axis=1) / np.linalg.norm(
        b, axis=1)
    np.testing.assert_allclose(cosine_rows(a, b), want, atol=1e-12)
    zero = np.zeros((1, 7))
    assert cosine_rows(zero, zero)[0] == 1.0 and cosine_rows(zero, b[:1])[0] == 0.0


def test_odd_attribute_values_are_reported_as_strict_json(groups: Groups, tmp_path: Path) -> None:
    """Attributes are untrusted: a NaN in someone's group record is reported as text, the JSON stays valid."""
    import shutil

    import zarr

    from snare_features.store import metadata

    copy = tmp_path / "release.zarr"
    shutil.copytree(groups.release, copy)
    zarr.open_group(str(copy / "snare-release"), mode="r+", zarr_format=3).attrs["weights_hash"] = float("nan")
    metadata.drop(FeatureStore(copy, writable=True), "snare-release")  # readers read the group's own zarr.json
    result = snare_feat_here("diff", groups.spec(groups.fp32), copy, "--json")
    assert result.returncode == 0, result.stderr
    fields = {r["field"]: r for r in json.loads(result.stdout, parse_constant=pytest.fail)["record"]}
    assert fields["weights_hash"]["b"] == "nan"
