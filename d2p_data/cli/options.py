"""Turn a stage's frozen options dataclass into typer options (help from field docstrings)."""

from __future__ import annotations

import dataclasses
import inspect
import typing
from typing import Annotated, Any, Optional, get_origin

import typer

from ..errors import InputError
from ..options import field_help, nested_options
from ..readable import default_text
from ..stages import STAGE_NAMES, stage_by_name


def flag_name(field: str) -> str:
    return "--" + field.replace("_", "-")


# A nested options dataclass's field (sfm.aliked_lightglue.max_keypoints) becomes one flag,
# --aliked-lightglue-max-keypoints, whose parameter name joins the two with this.
NESTED = "__"


def option_parameters(options_type: type, prefix: str = "") -> list[inspect.Parameter]:
    """One keyword parameter per field, default None (= not given on the command line)."""
    hints = typing.get_type_hints(options_type)
    nested = nested_options(options_type)
    params = []
    for f in dataclasses.fields(options_type):
        tp = hints[f.name]
        if f.name in nested:
            params += option_parameters(tp, prefix=f"{prefix}{f.name}{NESTED}")
            continue
        doc = field_help(options_type, f.name)
        if prefix:  # a nested setting says whose it is: "aliked_lightglue: most keypoints per image"
            doc = f"{prefix.removesuffix(NESTED)}: {doc[:1].lower()}{doc[1:]}"
        if not on_command_line(f, tp):
            continue
        default = f.default
        name = f"{prefix}{f.name}"
        flag = flag_name(name.replace(NESTED, "_"))
        help_text = f"{doc} [default: {default_text(default)}]"
        annotation: Any
        if get_origin(tp) is tuple:  # a repeatable flag: --person-sizes 640 --person-sizes 1280
            item = typing.get_args(tp)[0]
            info = typer.Option(flag, help=help_text + " (repeat the flag for each value)", show_default=False)
            annotation = Annotated[Optional[list[item]], info]
        elif tp is bool:
            info = typer.Option(f"{flag}/--no-{flag[2:]}", help=help_text, show_default=False)
            annotation = Annotated[Optional[bool], info]
        else:  # a Literal becomes a choice, the rest typed values
            info = typer.Option(flag, help=help_text, show_default=False)
            annotation = Annotated[Optional[tp], info]
        params.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=annotation))
    return params


def on_command_line(f: dataclasses.Field, tp: Any) -> bool:
    """Mappings (manifest only) and fields the tool sets itself (metadata cli=False) get no flag."""
    return f.metadata.get("cli", True) and get_origin(tp) is not dict and tp is not dict


def given_values(options_type: type, kwargs: dict[str, Any]) -> dict[str, Any]:
    """The options given on the command line, a nested dataclass's as a mapping of its own."""
    names = {f.name for f in dataclasses.fields(options_type)}
    out: dict[str, Any] = {}
    for key, value in kwargs.items():
        if value is None or value == []:
            continue
        value = tuple(value) if isinstance(value, list) else value
        outer, nested, inner = key.partition(NESTED)
        if outer not in names:
            continue
        if nested:
            out.setdefault(outer, {})[inner] = value
        else:
            out[key] = value
    return out


def parse_set(values: list[str]) -> dict[str, dict[str, Any]]:
    """--set stage.option=value (value parsed as YAML: 2, 0.5, true, sequential)."""
    import yaml

    out: dict[str, dict[str, Any]] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        stage, dot, option = key.partition(".")
        if not sep or not dot or not stage or not option:
            raise typer.BadParameter(
                f"{item!r}: expected STAGE.OPTION=VALUE, e.g. sfm.matching=sequential", param_hint="--set"
            )
        try:
            value = yaml.safe_load(raw) if raw else ""
        except yaml.YAMLError:
            raise typer.BadParameter(f"{item!r}: the value is not a plain YAML value", param_hint="--set") from None
        outer, nested, inner = option.partition(".")  # sfm.aliked_lightglue.max_keypoints=1024
        _check_set_target(item, stage, outer, inner if nested else None)
        if nested:
            out.setdefault(stage, {}).setdefault(outer, {})[inner] = value
        else:
            out.setdefault(stage, {})[option] = value
    return out


def _check_set_target(item: str, stage: str, option: str, inner: str | None) -> None:
    """--set names a stage and an option it has (a nested setting: one of that backend's), as
    the manifest requires; anything else is an input error (one `error:` line, exit 2) before
    any work."""

    where = f"--set {item!r}"
    if stage not in STAGE_NAMES:
        raise InputError(f"{where}: unknown stage {stage!r}", hint=f"stages: {', '.join(STAGE_NAMES)}")
    options_type = stage_by_name(stage).options_type
    fields = {f.name for f in dataclasses.fields(options_type)}
    if option not in fields:
        renamed = getattr(options_type, "RENAMED", {}).get(option)
        if renamed:
            raise InputError(f"{where}: unknown option {option!r} of the {stage} stage (it is {renamed!r} now)")
        raise InputError(
            f"{where}: unknown option {option!r} of the {stage} stage", hint=f"options: {', '.join(sorted(fields))}"
        )
    nested = nested_options(options_type)
    if inner is not None:
        if option not in nested:
            raise InputError(f"{where}: {stage}.{option} is not a group of settings")
        known = {f.name for f in dataclasses.fields(nested[option])}
        if inner not in known:
            raise InputError(
                f"{where}: {stage}.{option} has no setting {inner!r}", hint=f"settings: {', '.join(sorted(known))}"
            )
