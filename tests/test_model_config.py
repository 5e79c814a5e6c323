"""Model configs are checked before open_clip builds anything (snare_features/model_config.py): config JSON that
would crash, hang or exhaust memory is one BadInputError naming the file and the key, and a config that builds
more parameters than the limit is refused from the config alone. Real open_clip models, tiny config, random init."""

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import ROOT, TINY_CONFIG, tiny_spec

from snare_features.encoders import EncoderSpec, load_encoder
from snare_features.errors import BadInputError

OPEN_CLIP_CONFIGS = Path(__import__("open_clip").__file__).parent / "model_configs"


def write_config(tmp_path: Path, change=None, name: str = "user-clip") -> Path:
    """The tiny config with one change (a function of the dict) written to its own file."""
    config = json.loads(TINY_CONFIG.read_text())
    if change is not None:
        change(config)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(config))
    return path


def load(path: Path):
    return load_encoder(EncoderSpec(model=str(path), pretrained="none", device="cpu"))


def child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def set_in(section: str, key: str, value):
    def change(config):
        (config if section == "" else config[section])[key] = value
    return change


# -- config values are checked before open_clip builds anything --------------------------------------------
@pytest.mark.timeout(60)
@pytest.mark.parametrize("section, key, value", [
    ("", "embed_dim", 0),  # extraction's chunk-size loop divided by this row size: it looped forever
    ("text_cfg", "context_length", 0),  # the same loop over tokens
    ("vision_cfg", "width", "64"),
    ("vision_cfg", "width", 64.0),
    ("vision_cfg", "width", True),
    ("vision_cfg", "patch_size", 0),
    ("text_cfg", "layers", 2.5),
    ("text_cfg", "vocab_size", -1),
])
def test_sizes_must_be_positive_integers(tmp_path, section, key, value):
    path = write_config(tmp_path, set_in(section, key, value))
    with pytest.raises(BadInputError) as err:
        load(path)
    name = f"{section}.{key}" if section else key
    assert str(err.value).startswith(f"{path}: {name} must be a positive integer")
    assert str(err.value).endswith(f", got {value!r}")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("section, values, message", [
    ("vision_cfg", {"image_size": 60}, "vision_cfg.image_size (60) must be a multiple of (and at least) "
                                       "vision_cfg.patch_size (16)"),
    ("vision_cfg", {"image_size": 8}, "vision_cfg.image_size (8) must be a multiple of (and at least)"),
    ("vision_cfg", {"head_width": 48}, "vision_cfg.width (64) must be a multiple of vision_cfg.head_width (48)"),
    ("text_cfg", {"heads": 3}, "text_cfg.width (64) must be a multiple of text_cfg.heads (3)"),
    ("vision_cfg", {"layers": [1, 1, 1, 1], "image_size": 100}, "a ResNet vision_cfg.image_size (100) must be a "
                                                                "multiple of 32"),
    ("vision_cfg", {"layers": [1, 1, 1]}, "vision_cfg.layers must be a positive integer (ViT) or a list of four"),
    ("vision_cfg", {"mlp_ratio": float("nan")}, "vision_cfg.mlp_ratio must be a positive number, got nan"),
    ("text_cfg", {"pad_id": 60000}, "text_cfg.pad_id (60000) must be below text_cfg.vocab_size (49408)"),
])
def test_inconsistent_sizes_name_the_keys(tmp_path, section, values, message):
    """Sizes that open_clip accepts but torch fails on deep inside (or the first image fails on)."""
    path = write_config(tmp_path, lambda config: config[section].update(values))
    with pytest.raises(BadInputError, match="^" + re.escape(f"{path}: {message}")):
        load(path)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("change, words", [
    (set_in("vision_cfg", "colour", "red"), "TypeError: CLIPVisionCfg.__init__() got an unexpected keyword"),
    (set_in("", "colour", "red"), "TypeError: CLIP.__init__() got an unexpected keyword argument 'colour'"),
    (set_in("vision_cfg", "pool_type", "median"), "AssertionError: assert pool_type in"),
    (set_in("text_cfg", "vocab_size", 1000), "text_cfg.vocab_size (1000) is smaller than its tokenizer's"),
])
def test_what_open_clip_refuses_is_bad_input_naming_the_file(tmp_path, change, words):
    path = write_config(tmp_path, change)
    with pytest.raises(BadInputError) as err:
        load(path)
    assert str(err.value).startswith(f"{path}: ") and words in str(err.value)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("raw, words", [
    (b'{"embed_dim": 32, "vision_cfg": {}, "text_cfg": {"x": "\xff\xfe"}}', "not valid JSON"),
    (b"[" * 200_000 + b"]" * 200_000, "JSON nested too deeply"),
    (b'{"embed_dim": 1' + b"0" * 5000 + b', "vision_cfg": {}, "text_cfg": {}}', "not valid JSON"),
    (b'["embed_dim", "vision_cfg", "text_cfg"]', "an open_clip model config needs"),
    (b'{"embed_dim": 32, "vision_cfg": [64], "text_cfg": {}}', "vision_cfg must be an object, got [64]"),
])
def test_junk_config_files_are_one_error_naming_the_file(tmp_path, raw, words):
    path = tmp_path / "junk.json"
    path.write_bytes(raw)
    with pytest.raises(BadInputError) as err:
        load(path)
    assert str(err.value).startswith(f"{path}: ") and words in str(err.value)


def test_every_clip_config_open_clip_ships_passes_the_checks():
    """The checks know open_clip's fields: ViT, ResNet, timm and HF towers, CoCa and SigLIP configs."""
    from snare_features.model_config import check_model_config

    checked = 0
    for path in sorted(OPEN_CLIP_CONFIGS.glob("*.json")):
        config = json.loads(path.read_text())
        if {"embed_dim", "vision_cfg", "text_cfg"} <= set(config):
            check_model_config(config, str(path))
            checked += 1
    assert checked > 150


@pytest.mark.timeout(120)
@pytest.mark.parametrize("values, message", [
    ({"context_length": 1}, "text_cfg.context_length (1) must be at least 3: a text's start and end tokens and one "
                            "word"),
    ({"context_length": 2}, "text_cfg.context_length (2) must be at least 3"),
    ({"proj_type": "none"}, "text_cfg.proj_type 'none' leaves the pooled text feature text_cfg.width (64) wide, but "
                            "embed_dim is 32"),
], ids=["context-1", "context-2", "no-projection"])
def test_text_config_whose_features_a_store_cannot_hold_is_refused(tmp_path, values, message):
    """context_length 1 built, extracted, then failed verify (text_length 1 below SOT+EOT's 2); 2 stored SOT EOT
    for every text (all annotations alike); proj_type 'none' with width != embed_dim raised a broadcast traceback
    when the pooled rows were written. Refused from the config, naming the key."""
    path = write_config(tmp_path, lambda config: config["text_cfg"].update(values))
    with pytest.raises(BadInputError, match="^" + re.escape(f"{path}: {message}")):
        load(path)


@pytest.mark.timeout(120)
def test_smallest_text_context_and_an_unprojected_text_of_embed_width_store_and_verify(tmp_path):
    """The limits themselves are allowed: context_length 3 and proj_type 'none' with width == embed_dim."""
    from snare_features.extract import ExtractConfig, run_extract
    from snare_features.store import FeatureStore
    from snare_features.store.summary import verify_store

    fits = write_config(tmp_path, lambda config: config["text_cfg"].update({"context_length": 3,
                                                                             "proj_type": "none", "width": 32}))
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps([{"annotation": "the red mug", "objects": ["a"]}, {"annotation": "x", "objects": ["a"]}]))
    with pytest.warns(UserWarning, match="1 annotation.* longer than the 3-token context"):
        run_extract(ExtractConfig(source=None, annotations=[ann], encoder=EncoderSpec(str(fits), "none", device="cpu"),
                                  store=str(tmp_path / "s.zarr"), workers=0, progress=False))
    assert verify_store(FeatureStore(tmp_path / "s.zarr")) == []


# -- a config that builds more than MAX_PARAMETERS is refused from the config alone ------------------------
@pytest.mark.parametrize("name", ["tiny", "ViT-B-32", "RN50"])
def test_parameter_estimate_is_within_15_percent_of_the_built_model(name):
    import open_clip

    from snare_features.model_config import estimate_parameters

    if name == "tiny":
        config = json.loads(TINY_CONFIG.read_text())
        model = load_encoder(tiny_spec()).model
    else:  # on the meta device: the architecture without memory, in milliseconds
        config = open_clip.get_model_config(name)
        with torch.device("meta"):
            model = open_clip.create_model(name, pretrained=None, device="meta")
    real = sum(p.numel() for p in model.parameters())
    assert sum(estimate_parameters(config).values()) == pytest.approx(real, rel=0.15)


REFUSE_IN_CHILD = """
import json, resource, sys, time
import open_clip
from snare_features.encoders import EncoderSpec, load_encoder
from snare_features.errors import BadInputError
resource.setrlimit(resource.RLIMIT_DATA, (6 << 30, 6 << 30))  # old code fails here instead of eating the host
for path in sys.argv[1:]:
    start = time.perf_counter()
    try:
        load_encoder(EncoderSpec(model=path, pretrained="none", device="cpu"))
        print(json.dumps([path, "LOADED"]), flush=True)
    except BadInputError as err:
        print(json.dumps([path, "REFUSED", time.perf_counter() - start, str(err)]), flush=True)
"""


@pytest.fixture(scope="module")
def refusals(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, list | None, str]]:
    """Each huge config loaded in one child process with a 6 GB data limit, where old code's growth cannot take
    this test's memory (one child for all: its start, importing torch and open_clip, is most of the time)."""
    folder = tmp_path_factory.mktemp("huge-configs")
    paths = {"deep": write_config(folder, set_in("vision_cfg", "layers", 1_000_000_000), name="deep"),
             "narrow": write_config(folder, lambda config: config["text_cfg"].update(layers=1_000_000, width=8,
                                                                                     heads=1), name="narrow")}
    try:
        run = subprocess.run([sys.executable, "-c", REFUSE_IN_CHILD, *map(str, paths.values())], capture_output=True,
                             text=True, timeout=120, cwd=ROOT, env=child_env())
        out, err = run.stdout, run.stderr
    except subprocess.TimeoutExpired as timeout:
        out, err = timeout.stdout or "", "not refused within 120 s"
        out = out.decode() if isinstance(out, bytes) else out
    outcomes = {line[0]: line[1:] for line in map(json.loads, out.splitlines())}
    return {name: (path, outcomes.get(str(path)), out + err[-2000:]) for name, path in paths.items()}


def refusal(refusals: dict, name: str) -> tuple[Path, float, str]:
    """The config's path, and the seconds and message of its refusal in the child."""
    path, outcome, output = refusals[name]
    assert outcome is not None and outcome[0] == "REFUSED", output
    return path, float(outcome[1]), outcome[2].strip()


def test_a_billion_layers_are_refused_at_once(refusals):
    """1e9 layers grew to 9.4 GB before it was stopped; now refused in milliseconds, nothing allocated."""
    path, seconds, message = refusal(refusals, "deep")
    assert seconds < 0.5
    assert message == f"{path}: this config builds about 5.0e13 parameters (limit 1e10); check vision_cfg.layers"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("section, values, key", [
    ("text_cfg", {"width": 1_000_000, "heads": 1}, "text_cfg.layers"),  # 12 w^2 per layer
    ("text_cfg", {"vocab_size": 10 ** 9, "width": 64}, "text_cfg.vocab_size"),
    ("text_cfg", {"context_length": 200_000}, "text_cfg.context_length"),  # its causal mask is context^2
    ("vision_cfg", {"image_size": 240_000}, "vision_cfg.image_size"),  # (image / patch)^2 positions
])
def test_each_size_counts_towards_the_parameter_limit(tmp_path, section, values, key):
    path = write_config(tmp_path, lambda config: config[section].update(values))
    start = time.perf_counter()
    with pytest.raises(BadInputError, match=rf"parameters \(limit 1e10\); check {key}$"):
        load(path)
    assert time.perf_counter() - start < 0.5


def test_deep_narrow_towers_are_refused(refusals):
    """10^6 blocks of width 8 are few parameters but take hours and gigabytes of Python objects to build."""
    path, seconds, message = refusal(refusals, "narrow")
    assert seconds < 0.5 and message == f"{path}: text_cfg.layers builds 1000000 blocks (limit 1024)"
