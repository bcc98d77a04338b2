"""One command per stage: `d2p-data frames VIDEO --out SCENE`, `d2p-data sfm SCENE`, ... with the
stage's options as flags (help from the options dataclass's field docstrings)."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Annotated

import typer

from ..api import run_stages
from ..ingest import IngestResult
from ..ingest import ingest as run_ingest
from ..manifest import SceneSpec
from ..scene import SceneDir
from ..stages import STAGES
from ..stages.frames import FramesOptions
from .options import given_values, option_parameters
from .output import EXIT_CODES, exit_for, handle_errors, print_outcomes


def _frames_command(app: typer.Typer) -> None:

    def frames(video: Path, out: Path, category: str, force: bool, **kwargs) -> None:
        """Sample sharp frames from a video (or an image folder) into the scene folder OUT."""

        overrides = {"frames": given_values(FramesOptions, kwargs)}
        out = Path(out)
        spec = SceneSpec(name=out.name, category=category, source=Path(video))
        result = run_ingest(spec, out.parent, overrides=overrides, force=force, until="frames", scene_root=out)
        print_outcomes(result)

    params = [
        inspect.Parameter(
            "video",
            inspect.Parameter.POSITIONAL_OR_KEYWORD,
            annotation=Annotated[Path, typer.Argument(help="Video file (or image folder).")],
        ),
        inspect.Parameter(
            "out",
            inspect.Parameter.KEYWORD_ONLY,
            annotation=Annotated[
                Path, typer.Option("--out", help="Scene folder to write (frames/ and frames.json go inside).")
            ],
        ),
        inspect.Parameter(
            "category",
            inspect.Parameter.KEYWORD_ONLY,
            default="statues",
            annotation=Annotated[str, typer.Option(help="Scene category recorded in scene.json.")],
        ),
        inspect.Parameter(
            "force",
            inspect.Parameter.KEYWORD_ONLY,
            default=False,
            annotation=Annotated[bool, typer.Option(help="Rerun even when unchanged.")],
        ),
        *option_parameters(FramesOptions),
    ]
    frames.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    app.command("frames", epilog=EXIT_CODES, short_help="Sample sharp frames from a video or an image folder.")(
        handle_errors(frames)
    )


def _stage_command(app: typer.Typer, stage) -> None:
    def command(scene_dir: Path, force: bool, **kwargs) -> None:

        scene = SceneDir(Path(scene_dir))
        outcomes = run_stages(
            scene, [stage.name], options={stage.name: given_values(stage.options_type, kwargs)}, force=force
        )
        result = IngestResult(scene, outcomes)
        print_outcomes(result)
        exit_for(result)

    command.__doc__ = (
        f"Run the {stage.name} stage alone on a scene folder: {stage.summary}. Options not given "
        "keep the scene's recorded values (scene.json); the defaults shown are the built-in ones."
    )
    params = [
        inspect.Parameter(
            "scene_dir",
            inspect.Parameter.POSITIONAL_OR_KEYWORD,
            annotation=Annotated[Path, typer.Argument(help="A scene folder.")],
        ),
        inspect.Parameter(
            "force",
            inspect.Parameter.KEYWORD_ONLY,
            default=False,
            annotation=Annotated[bool, typer.Option(help="Rerun even when unchanged.")],
        ),
        *option_parameters(stage.options_type),
    ]
    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    # the list of commands shows one sentence whole: the stage's summary (click cuts a longer help)
    app.command(stage.name, epilog=EXIT_CODES, short_help=f"{stage.summary[0].upper()}{stage.summary[1:]}.")(
        handle_errors(command)
    )


def register(app: typer.Typer) -> None:
    """The frames command (it creates a scene folder) and one command per later stage."""

    _frames_command(app)
    for stage in STAGES:
        if stage.name != "frames":
            _stage_command(app, stage)
