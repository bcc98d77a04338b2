"""Turn a stage's frozen options dataclass into typer options (help from field docstrings)."""

from __future__ import annotations

import dataclasses
import inspect
import typing
from typing import Annotated, Any, Literal, Optional, get_origin

import typer

from ..options import field_help


def flag_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def option_parameters(options_type: type) -> list[inspect.Parameter]:
    """One keyword parameter per field, default None (= not given on the command line)."""
    hints = typing.get_type_hints(options_type)
    params = []
    for f in dataclasses.fields(options_type):
        tp = hints[f.name]
        if not on_command_line(f, tp):
            continue
        default = f.default
        help_text = f"{field_help(options_type, f.name)} [default: {default}]"
        if get_origin(tp) is tuple:  # a repeatable flag: --person-sizes 640 --person-sizes 1280
            item = typing.get_args(tp)[0]
            info = typer.Option(flag_name(f.name), help=help_text + " (repeat the flag for each value)",
                                show_default=False)
            annotation = Annotated[Optional[list[item]], info]
        elif get_origin(tp) is Literal:
            info = typer.Option(flag_name(f.name), help=help_text, show_default=False)
            annotation: Any = Annotated[Optional[tp], info]
        elif tp is bool:
            info = typer.Option(f"{flag_name(f.name)}/--no-{f.name.replace('_', '-')}", help=help_text,
                                show_default=False)
            annotation = Annotated[Optional[bool], info]
        else:
            info = typer.Option(flag_name(f.name), help=help_text, show_default=False)
            annotation = Annotated[Optional[tp], info]
        params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=None,
                                        annotation=annotation))
    return params


def on_command_line(f: dataclasses.Field, tp: Any) -> bool:
    """Mappings (manifest only) and fields the tool sets itself (metadata cli=False) get no flag."""
    return f.metadata.get("cli", True) and get_origin(tp) is not dict and tp is not dict


def given_values(options_type: type, kwargs: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(options_type)}
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in kwargs.items()
            if k in names and v is not None and v != []}


def parse_set(values: list[str]) -> dict[str, dict[str, Any]]:
    """--set stage.option=value (value parsed as YAML: 2, 0.5, true, sequential)."""
    import yaml

    out: dict[str, dict[str, Any]] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        stage, dot, option = key.partition(".")
        if not sep or not dot or not stage or not option:
            raise typer.BadParameter(f"{item!r}: expected STAGE.OPTION=VALUE, e.g. sfm.matching=sequential",
                                     param_hint="--set")
        out.setdefault(stage, {})[option] = yaml.safe_load(raw) if raw else ""
    return out
