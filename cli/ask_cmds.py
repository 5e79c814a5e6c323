"""`snare-feat ask`: which of the objects in these photos does the sentence mean? (magic_model.grounder)

The command only parses options and calls `Grounder`; torch and open_clip are imported inside it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from cli.app import app
from cli.options import DeviceOpt, JsonOpt, RunDir, RunPrecisionOpt

ObjectOpt = Annotated[list[str] | None, typer.Option("--object", metavar="PHOTOS", help=(
    "The photos of one object: a folder (every PNG/JPEG in it, sorted), a quoted glob ('shots/a/*.jpg') or one "
    "file. Give it once per object, 2 or more objects; any number of photos per object (all models pool an "
    "object's views with a max). Which of them are used: see --views."))]
ViewsOpt = Annotated[str, typer.Option(metavar="run|all|VIEWS", help=(
    "Which photos of each object are used. run: the run's own views (e.g. 6-13) where an object's files are "
    "ShapeNetSem screenshots named <id>-<k>.png holding all of them, as train and eval use them; otherwise every "
    "photo. all: every photo. '6-13' or '0,2,6-9': those views' <id>-<k>.png files (each must be there)."))]
StoreOpt = Annotated[str | None, typer.Option(help=(
    "Cache the photos' features in this feature store, in the group of the run's encoder (ids photo-<hash of "
    "the file>), so asking again about the same photos does not encode them; when the run's own store is gone, "
    "the encoder's record is read from here. Without it nothing is written."))]


@app.command("ask")
def ask_cmd(
    run_dir: RunDir,
    sentence: Annotated[str, typer.Argument(help="What the person said, e.g. \"the mug with the thinner handle\".")],
    objects: ObjectOpt = None,
    store: StoreOpt = None,
    pretrained: Annotated[str | None, typer.Option(help=(
        "Where the encoder's weights are now, if they moved: checked against the run's encoder (sha256 and identity "
        "key)."))] = None,
    show: Annotated[Path | None, typer.Option(help=(
        "Write a PNG: the sentence as the title, one row of photos per object with its probability, the choice "
        "framed."))] = None,
    views: ViewsOpt = "run",
    max_pixels: Annotated[int, typer.Option(help="Largest photo (width x height) decoded.")] = 50_000_000,
    device: DeviceOpt = "auto",
    precision: RunPrecisionOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Which object does the sentence mean? Scores each object's photos with a trained run (MAGiC, its ablations,
    MATCH or zero-shot), encoding them with the run's own encoder; prints the choice and a probability per object.

    Examples:

      snare-feat ask runs/magic/seed-0 "the mug with the thinner handle" --object photos/left/ --object photos/right/

      snare-feat ask runs/magic/seed-0 "the taller one" --object 'shots/a/*.jpg' --object 'shots/b/*.jpg' --json
    """
    from snare_features.errors import BadInputError

    if not sentence.strip():
        raise BadInputError("the sentence is empty; say which object you mean, e.g. \"the taller one\"")
    specs = objects or []
    if len(specs) < 2:
        raise BadInputError(f"{len(specs)} object(s) given; give at least 2, each with --object FOLDER (its photos)")

    from magic_model.grounder import Grounder, object_photos, render_answer
    from snare_features.fileio import output_file
    from snare_features.sources import parse_views

    if show is not None:
        output_file(show, "the picture")  # a folder there is refused now, naming it, not after the answer
    chosen = None if views == "run" else "all" if views == "all" else parse_views(views)
    photos = [object_photos(spec) for spec in specs]
    grounder = Grounder.load(run_dir, device=device, precision=precision.value if precision else None,
                             pretrained=pretrained, cache=store, max_pixels=max_pixels, views=chosen)
    answer = grounder.which(sentence, photos)
    if show is not None:
        render_answer(show, answer, answer.photos, specs, max_pixels=max_pixels)
    if not json_out:
        typer.echo(f"{run_dir} ({grounder.cfg.model}, encoder {grounder.key}): \u201c{sentence}\u201d")
        width = max(len(s) for s in specs)
        for j, (spec, p, used) in enumerate(zip(specs, answer.probabilities, answer.photos, strict=True)):
            typer.echo(f"{'>' if j == answer.choice else ' '} {j}  {spec:<{width}}  p = {p:.3f}  "
                       f"({len(used)} photos: {photo_names(used)})")
        took = answer.seconds
        typer.echo(f"choice: {answer.choice} {specs[answer.choice]}   ({answer.encoded} photos encoded, "
                   f"{answer.cached} from the cache; {sum(took.values()):.2f} s: images "
                   f"{took['decode'] + took['image']:.2f}, text {took['text']:.2f}, model {took['model']:.3f}, "
                   f"cache {took['cache']:.2f})")
        if show is not None:
            typer.echo(f"picture: {show}")
        return
    typer.echo(json.dumps({"choice": answer.choice, "objects": specs, "probabilities": answer.probabilities,
                           "views": answer.views, "photos": answer.photos, "sentence": sentence, "run": str(run_dir),
                           "encoder_key": grounder.key, "encoded": answer.encoded, "cached": answer.cached}))


def photo_names(paths: list[str]) -> str:
    """The photos an object used, short: their views when they are one object's screenshots, else file names."""
    from magic_model.grounder import VIEW_NAME
    from snare_features.store import views_spec

    matches = [VIEW_NAME.fullmatch(Path(p).stem) for p in paths]
    if all(matches) and len({m["object"] for m in matches}) == 1:
        return f"views {views_spec([int(m['view']) for m in matches])}"
    return ", ".join(Path(p).name for p in paths)
