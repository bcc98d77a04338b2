"""scene_manifest.yaml loading and option handling: strict keys, types, lines; CLI help in sync."""

from __future__ import annotations

import dataclasses
import textwrap
import typing
from pathlib import Path

import pytest

from d2p_data.cli.options import on_command_line
from d2p_data.errors import InputError, ManifestError
from d2p_data.ingest import resolve_options
from d2p_data.manifest import load_manifest
from d2p_data.options import field_docs, options_from_dict
from d2p_data.stages import STAGES
from d2p_data.stages.sfm import SfmOptions
from support import REPO


def _write(tmp_path: Path, text: str) -> Path:
    (tmp_path / "clip.mp4").write_bytes(b"")
    path = tmp_path / "scene_manifest.yaml"
    path.write_text(textwrap.dedent(text))
    return path


GOOD = """\
    version: 1
    categories:
      indoor:
        sfm: {matching: sequential, sequential_overlap: 5}
    scenes:
      - name: hall
        category: indoor
        source: clip.mp4
        device: Pixel 9
        options:
          frames: {fps: 2}
      - name: fountain
        category: statues
        source: clip.mp4
"""


def test_repo_manifest_loads():
    manifest = load_manifest(REPO / "scene_manifest.yaml")
    assert manifest.scene("orbit").source.is_file()
    # the presets have one home (d2p_data/categories.py): the bundled manifest restates none
    assert manifest.categories == {}


def test_good_manifest_and_layering(tmp_path):
    manifest = load_manifest(_write(tmp_path, GOOD))
    hall = manifest.scene("hall")
    opts = resolve_options(
        hall.category,
        manifest_categories=manifest.categories,
        scene_options=hall.options,
        overrides={"sfm": {"seed": 3}},
    )
    assert opts["frames"].fps == 2.0 and isinstance(opts["frames"].fps, float)
    assert opts["sfm"].matching == "sequential" and opts["sfm"].sequential_overlap == 5
    assert opts["sfm"].seed == 3
    statues = resolve_options("statues")
    assert statues["sfm"].feature_backend == "sift" and statues["sfm"].matching == "retrieval"
    assert (statues["sfm"].retrieval_neighbours, statues["sfm"].retrieval_candidates) == (10, 5)
    assert resolve_options("vegetation")["sfm"].feature_backend == "aliked_lightglue"


@pytest.mark.parametrize(
    "text, line, needle",
    [
        (
            "scenes:\n  - name: a\n    category: statues\n    source: clip.mp4\n    colour: red\n",
            5,
            "unknown key 'colour'",
        ),
        ("scenes:\n  - name: a\n    category: statues\n    source: missing.mp4\n", 4, "file not found"),
        (
            "scenes:\n  - name: a\n    category: statues\n    source: clip.mp4\n    options:\n      frames: "
            "{fps: fast}\n",
            6,
            "expected a number",
        ),
        (
            "scenes:\n  - name: a\n    category: statues\n    source: clip.mp4\n    options:\n      sfm: {colour: 1}\n",
            6,
            "unknown option 'colour'",
        ),
        (
            "scenes:\n  - name: a\n    category: statues\n    source: clip.mp4\n    options:\n      sfm: "
            "{matching: random}\n",
            6,
            "expected one of",
        ),
        ("scenes:\n  - name: a\n    category: planets\n    source: clip.mp4\n", 3, "unknown category 'planets'"),
        ("scenes:\n  - name: a\n    source: clip.mp4\n", 2, "missing key 'category'"),
        (
            "scenes:\n  - {name: a, category: statues, source: clip.mp4}\n  - "
            "{name: a, category: statues, source: clip.mp4}\n",
            3,
            "listed twice",
        ),
        (
            "scenes:\n  - name: a\n    category: statues\n    source: clip.mp4\n    anonymise: maybe\n",
            5,
            "expected a bool",
        ),
        ("scenes: [\n", 2, "not valid YAML"),
        ("version: 2\nscenes: []\n", 1, "only version 1"),
        ("stages: []\n", 1, "unknown key 'stages'"),
    ],
)
def test_manifest_errors_name_file_key_and_line(tmp_path, text, line, needle):
    path = _write(tmp_path, text)
    with pytest.raises(ManifestError) as info:
        load_manifest(path)
    message = info.value.one_line()
    assert f"{path}:{line}" in message, message
    assert needle in message


def test_options_are_strict():
    with pytest.raises(InputError, match="unknown option 'fsp'"):
        options_from_dict(SfmOptions, {"fsp": 1})
    with pytest.raises(InputError, match="expected an integer"):
        options_from_dict(SfmOptions, {"max_image_size": 12.5})
    with pytest.raises(InputError, match="expected true or false|expected one of"):
        options_from_dict(SfmOptions, {"camera_mode": True})


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.name)
def test_every_option_is_documented_and_frozen(stage):
    docs = field_docs(stage.options_type)
    fields = [f.name for f in dataclasses.fields(stage.options_type)]
    assert fields and all(docs.get(name) for name in fields), set(fields) - set(docs)
    opts = stage.options_type()
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(opts, fields[0], None)


@pytest.mark.parametrize("stage", STAGES, ids=lambda s: s.name)
def test_cli_help_comes_from_field_docstrings(cli, stage):
    import re

    result = cli(stage.name, "--help")
    assert result.exit_code == 0
    text = re.sub(r"[\s│╭╮╰╯─]+", " ", result.output)
    hints = typing.get_type_hints(stage.options_type)
    flagged = {f.name for f in dataclasses.fields(stage.options_type) if on_command_line(f, hints[f.name])}
    for name, doc in field_docs(stage.options_type).items():
        if name not in flagged:  # mappings are manifest-only; the anonymise switch is the scene's
            assert "--" + name.replace("_", "-") + " " not in text
            continue
        assert "--" + name.replace("_", "-")[:12] in text
        assert " ".join(doc.split()[:3]) in text, (name, doc)


def test_docs_cover_every_option_and_command():
    stages_doc = (REPO / "docs" / "stages.md").read_text()
    for stage in STAGES:
        for f in dataclasses.fields(stage.options_type):
            assert f"`{f.name}`" in stages_doc, f"docs/stages.md misses {stage.name}.{f.name}"
    cli_doc = (REPO / "docs" / "cli.md").read_text()
    from d2p_data.cli.commands import app

    for command in app.registered_commands:
        name = command.name or command.callback.__name__
        assert f"d2p-data {name}" in cli_doc or f"|{name}|" in cli_doc.replace(" ", ""), name


def test_backend_settings_are_one_nested_mapping(tmp_path):
    """sfm.aliked_lightglue: the manifest's mapping, a category preset and the command line
    layer key by key; the backend receives the one typed object."""
    from d2p_data.backends.aliked_lightglue import AlikedLightGlueOptions

    opts = resolve_options(
        "vegetation",
        manifest_categories={"vegetation": {"sfm": {"aliked_lightglue": {"max_keypoints": 1024, "adaptive": False}}}},
        overrides={"sfm": {"aliked_lightglue": {"max_keypoints": 512}}},
    )["sfm"]
    assert opts.aliked_lightglue == AlikedLightGlueOptions(max_keypoints=512, adaptive=False)
    with pytest.raises(InputError, match="expected a mapping"):
        options_from_dict(SfmOptions, {"aliked_lightglue": 1024})
    with pytest.raises(InputError, match=r"aliked_lightglue: max_image_size >= 64"):
        options_from_dict(SfmOptions, {"aliked_lightglue": {"max_image_size": 8}})
    path = _write(
        tmp_path,
        "scenes:\n  - name: a\n    category: vegetation\n    source: clip.mp4\n    options:\n"
        "      sfm: {feature_backend: aliked_light}\n",
    )
    with pytest.raises(
        ManifestError, match="feature_backend: expected one of 'aliked_lightglue', 'sift', got 'aliked_light'"
    ) as info:
        load_manifest(path)
    assert f"{path}:6" in info.value.one_line()
