"""Closed sets of option values, as Enums: typer checks them while parsing (before anything heavy loads)
and lists the valid ones in `--help` and in the error; and the small parsers the commands share."""

from __future__ import annotations

from enum import Enum

from magic_model.registry import MODELS
from snare_features.devices import DEVICE_FORMS, PRECISION_CHOICES

# The precisions snare_features.devices accepts (encoder, trainer and CLI alike), auto first.
Precision = Enum("Precision", {p: p for p in PRECISION_CHOICES}, type=str)


class Dtype(str, Enum):
    float16 = "float16"
    float32 = "float32"


# The registered models (magic_model.registry): its names are the choices of --model.
ModelName = Enum("ModelName", {name.replace("-", "_"): name for name in MODELS}, type=str)
MODEL_HELP = "The model to train: " + "; ".join(f"{e.name}: {e.summary}" for e in MODELS.values()) + "."


class Split(str, Enum):
    train = "train"
    val = "val"


class DataOrder(str, Enum):
    file = "file"
    shuffle = "shuffle"


class PredictionFormat(str, Enum):
    """`predict --format`: magic_model.evaluate.PREDICTION_FORMATS (tests check they agree)."""

    leaderboard = "leaderboard"
    flat = "flat"


def check_device(value: str) -> str:
    """--device, refused at parse time by the one device parser (snare_features.devices) with its forms."""
    import typer

    from snare_features import devices
    from snare_features.errors import BadInputError

    try:
        return devices.check_device(value)
    except BadInputError:
        raise typer.BadParameter(f"must be {DEVICE_FORMS}") from None


def check_gpus(value: str | None) -> str | None:
    """--gpus 0,2: positions among the visible GPUs (snare_features.runtime.parse_gpus), refused at parse time."""
    import typer

    from snare_features import runtime
    from snare_features.errors import BadInputError

    try:
        runtime.parse_gpus(value)
    except BadInputError as err:
        raise typer.BadParameter(str(err).split(": ", 1)[-1]) from None
    return value


GPUS_HELP = ("With --parallel / --cluster local:N: which of the visible GPUs the local workers share, e.g. 0,2 "
             "(worker i gets GPU i mod G; default: all). Workers of a cluster started elsewhere keep theirs.")


def parse_seeds(spec: str) -> list[int]:
    """'0-9' -> [0, ..., 9]."""
    import re

    from snare_features.errors import BadInputError

    match = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", spec)
    if not match or int(match.group(1)) > int(match.group(2)):
        raise BadInputError(f"--seeds {spec!r}: expected a range A-B with A <= B, e.g. 0-9")
    return list(range(int(match.group(1)), int(match.group(2)) + 1))


def parse_views(spec: str) -> tuple[int, ...]:
    """'6-13' -> (6, ..., 13); '0,6,8' -> (0, 6, 8): which of the 14 ShapeNetSem views to render."""
    import re

    from snare_features.errors import BadInputError
    from snare_features.producers.render import check_views

    ranged = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", spec)
    if ranged:
        views = list(range(int(ranged.group(1)), int(ranged.group(2)) + 1))
    elif re.fullmatch(r"\s*\d+\s*(,\s*\d+\s*)*", spec):
        views = [int(v) for v in spec.split(",")]
    else:
        raise BadInputError(f"--views {spec!r}: expected a range like 6-13 or numbers like 0,6,8")
    try:
        return check_views(views)
    except BadInputError as err:
        raise BadInputError(f"--views {spec!r}: {str(err).split(': ', 1)[-1]}") from None
