"""An extract's config from what a user gives, the same for the CLI and a notebook: `extract_config` for a new
encoder group (what is left out takes `EncoderSpec`'s, `ViewSource`'s and `ExtractConfig`'s defaults), and
`extract_config_for_group` for more rows of an existing group, whose record decides the encoder, its precision,
the views and the dtype (an option that contradicts the record is refused)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from snare_features.devices import AUTO
from snare_features.encoders import Encoder, EncoderSpec
from snare_features.errors import BadInputError
from snare_features.extract import ExtractConfig
from snare_features.sources import (
    DEFAULT_MAX_PIXELS,
    ViewSource,
    annotation_objects,
    load_annotations,
    parse_views,
)

Views = str | Sequence[int]  # '6-13', '0,2,6-9', or the view numbers


def _view_numbers(views: Views) -> tuple[int, ...]:
    return parse_views(views) if isinstance(views, str) else tuple(int(v) for v in views)


def _views_root(screenshots: str | Path | None, views_dir: str | Path | None,
                annotations: Sequence[str | Path]) -> tuple[Path | None, str]:
    """Where the views are and their layout; something must be given to encode."""
    if screenshots and views_dir:
        raise BadInputError("give one of --screenshots DIR or --views-dir DIR, not both")
    if not (screenshots or views_dir or annotations):
        raise BadInputError("nothing to encode: give --screenshots DIR (or --views-dir DIR) and/or --annotations FILE")
    root = screenshots or views_dir
    return (Path(root) if root else None), ("screenshots" if screenshots else "folder")


def extract_config(*, screenshots: str | Path | None = None, views_dir: str | Path | None = None,
                   annotations: Sequence[str | Path] = (), views: Views | None = None, model: str | None = None,
                   pretrained: str | None = None, precision: str | None = None, dtype: str | None = None,
                   device: str = "auto", max_pixels: int = DEFAULT_MAX_PIXELS, **settings: Any) -> ExtractConfig:
    """A new encoder group's extract: ShapeNetSem `screenshots` or a generic `views_dir`, and/or `annotations`.
    Encoder options left out (None) take `EncoderSpec`'s defaults (but precision auto, which the encoder resolves),
    `views` `ViewSource`'s and `dtype`
    `ExtractConfig`'s; `settings` are the other `ExtractConfig` fields (store, batch_size, workers, force ...)."""
    root, layout = _views_root(screenshots, views_dir, annotations)
    spec = EncoderSpec(device=device)
    source = None
    if root is not None:
        source = ViewSource(root, layout=layout, max_pixels=max_pixels,
                            **({"views": _view_numbers(views)} if views is not None else {}))
    encoder = EncoderSpec(spec.model if model is None else model, spec.pretrained if pretrained is None else pretrained,
                          device, AUTO if precision is None else precision)  # extract's default: the device's native
    return ExtractConfig(source=source, annotations=[Path(a) for a in annotations], encoder=encoder,
                         **({"dtype": dtype} if dtype is not None else {}), **settings)


def extract_config_for_group(store: str, key: str, *, screenshots: str | Path | None = None,
                             views_dir: str | Path | None = None, annotations: Sequence[str | Path] = (),
                             views: Views | None = None, model: str | None = None, pretrained: str | None = None,
                             precision: str | None = None, dtype: str | None = None, device: str = "auto",
                             max_pixels: int = DEFAULT_MAX_PIXELS, **settings: Any) -> tuple[ExtractConfig, Encoder]:
    """More rows for group `key` of `store` (`extract --encoder KEY`): the config and the group's very encoder,
    loaded from its record (`pretrained`: where its weights are now, checked by sha256; `model` is checked too).
    `views`, `precision` and `dtype` may be given only as the group has them (precision auto means "as the group
    has it": its features are all made at one concrete precision). Without a views source the
    annotations add texts only (`objects_left_out` names the objects they then miss). Run it with
    `run_extract(cfg, encoder=encoder)`."""
    from snare_features.encoder_record import load_group_encoder
    from snare_features.store import FeatureStore, views_spec

    root, layout = _views_root(screenshots, views_dir, annotations)
    group = FeatureStore(store).group(key)
    attrs = group.attrs
    recorded_views = tuple(int(v) for v in attrs.get("views") or ())
    for option, value, recorded in (("views", views, recorded_views), ("precision", precision, attrs.get("precision")),
                                    ("dtype", dtype, attrs.get("dtype"))):
        if value is None or (option == "precision" and value == AUTO):
            continue
        mine = _view_numbers(value) if option == "views" else value
        if mine != recorded:
            shown = views_spec(recorded) if option == "views" else recorded
            given = value if isinstance(value, str) else views_spec(mine)
            raise BadInputError(f"--{option} {given}: group {key} was made with --{option} {shown}; leave it out "
                                "(--encoder takes it from the group)")
    encoder = load_group_encoder(group, pretrained, model, device)
    source = ViewSource(root, recorded_views, layout, max_pixels) if root is not None else None
    cfg = ExtractConfig(source=source, annotations=[Path(a) for a in annotations], store=store,
                        dtype=str(attrs["dtype"]), encoder=encoder.spec, group_views=recorded_views, **settings)
    return cfg, encoder


def objects_left_out(cfg: ExtractConfig, key: str) -> list[str]:
    """Objects of the annotations that group `key` lacks and that `cfg` will not encode (it has no views
    source): their texts are encoded all the same."""
    if cfg.source is not None or not cfg.annotations:
        return []
    from snare_features.store import FeatureStore

    stored = FeatureStore(cfg.store).group(key).rows("object")
    return [o for o in annotation_objects([a for path in cfg.annotations for a in load_annotations(path)])
            if o not in stored]
