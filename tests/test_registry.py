"""The model registry answers every per-model question, and no other module of the package tests a model's name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from magic_model.config import TrainConfig
from magic_model.registry import DIMS, MODELS, model_entry
from magic_model.rundir import CHECKPOINT_FORMAT
from snare_features.errors import BadInputError

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("magic_model", "cli", "snare_features")
REGISTRY = Path("magic_model") / "registry.py"


def _names_in(node: ast.AST) -> list[str]:
    """Model names written as string constants in `node`: itself, or the items of a literal tuple, list or set."""
    items = node.elts if isinstance(node, (ast.Tuple, ast.List, ast.Set)) else [node]
    return [i.value for i in items if isinstance(i, ast.Constant) and i.value in MODELS]


def model_name_tests(root: Path) -> list[str]:
    """`file:line: code` of every comparison with a model's name in the package sources under `root`, but the
    registry's: `x == "magic"`, `x != "zero-shot"`, `x in ("magic", "match")`, `case "magic":`, `x.startswith(...)`."""
    found = []
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            if path.relative_to(root) == REGISTRY:
                continue
            source = path.read_text()
            for node in ast.walk(ast.parse(source)):
                tested: list[ast.AST] = []
                if isinstance(node, ast.Compare):
                    tested = [node.left, *node.comparators]
                elif isinstance(node, ast.MatchValue):
                    tested = [node.value]
                elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                      and node.func.attr in ("startswith", "endswith")):
                    tested = list(node.args)
                if any(_names_in(n) for n in tested):
                    found.append(f"{path.relative_to(root)}:{node.lineno}: {ast.get_source_segment(source, node)}")
    return found


def test_no_model_name_is_tested_outside_the_registry() -> None:
    assert model_name_tests(ROOT) == []


def test_the_scan_finds_a_model_name_test(tmp_path: Path) -> None:
    """The scan itself sees each form of test (so an empty answer above means something)."""
    (tmp_path / "cli").mkdir()
    (tmp_path / "cli" / "x.py").write_text(
        'def f(m):\n    a = m == "magic"\n    b = m not in ("match", "other")\n    c = m.startswith("zero-shot")\n'
        '    match m:\n        case "magic":\n            pass\n    return "magic", a, b, c\n')
    assert [line.split(": ", 1)[0] for line in model_name_tests(tmp_path)] == [
        "cli/x.py:2", "cli/x.py:3", "cli/x.py:4", "cli/x.py:6"]


def test_zero_shot_does_not_train_and_takes_no_epochs() -> None:
    assert [name for name, entry in MODELS.items() if not entry.trains] == ["zero-shot"]
    cfg = TrainConfig(train="", val="v.json", out="o", model="zero-shot").resolved()
    assert cfg.epochs == 0 and cfg.optimizer == "none"
    with pytest.raises(BadInputError, match="trains for at least 1 epoch"):
        TrainConfig(train="t", val="v", out="o", model="match", epochs=0).resolved()


def test_only_magic_warms_the_learning_rate_up() -> None:
    assert [name for name, entry in MODELS.items() if entry.warms_up] == ["magic"]


def test_a_checkpoint_before_magics_layer_change_is_reported_as_older() -> None:
    magic, match = model_entry("magic"), model_entry("match")
    assert magic.layer_change is not None and magic.layer_change.format <= CHECKPOINT_FORMAT
    assert magic.predated_change(magic.layer_change.format - 1) is magic.layer_change
    assert magic.predated_change(CHECKPOINT_FORMAT) is None
    assert match.predated_change(0) is None  # MATCH's layers never changed


def test_options_are_the_config_fields_but_the_input_sizes() -> None:
    assert model_entry("magic").option_names[:3] == ["width", "layers", "heads"]
    assert model_entry("zero-shot").option_names == []
    for entry in MODELS.values():
        assert not set(entry.option_names) & set(DIMS)
        assert set(entry.default_options()) == set(entry.option_names)


def test_models_that_read_tokens_take_the_text_width() -> None:
    assert {name: entry.reads_tokens for name, entry in MODELS.items()} == {
        "magic": True, "match": False, "zero-shot": False}
