"""The matches a reference export carries: `<scene>_<matcher>.h5` in each scene's work folder,
the file the reference's `eval_pose.py --matches <matcher>` opens.

They are d2p-eval's matches (d2p_eval/matches.py): computed with one of its matchers (and cached
under OUT/.d2p-cache/matches, so a second export reuses them), or copied from the output
folder of a `d2p-eval run`, after checking that they were made for this scene's images and
cover every pair the export lists.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from d2p_data.errors import InputError
from d2p_data.io.fsutil import temp_sibling
from d2p_data.io.reference_layout import read_matches_h5
from d2p_data.scene import SceneDir

from .dataset import load_scene
from .matches import cached_matches_path, check_matcher, compute_matches, matcher_names, scene_content

CACHE_DIR = Path(".d2p-cache") / "matches"


@dataclass(frozen=True)
class MatchesSource:
    matcher: str | None  # compute with this matcher ...
    folder: Path | None  # ... or copy from this folder of a d2p-eval run (its matches/)
    cache_dir: Path | None

    @classmethod
    def parse(cls, value: str, out: Path) -> MatchesSource:
        if value in matcher_names():
            check_matcher(value)  # its models, before any scene is exported
            return cls(value, None, Path(out) / CACHE_DIR)
        path = Path(value)
        if path.is_dir():
            return cls(None, path / "matches" if (path / "matches").is_dir() else path, None)
        raise InputError(
            f"--matches {value!r} is neither a matcher ({', '.join(matcher_names())}) nor the folder of a d2p-eval run",
            hint="e.g. --matches sift, or --matches res (the --out of d2p-eval run)",
        )

    def write(self, scene: SceneDir, work_dir: Path) -> Path:
        """Put the scene's matches file into its work folder; returns its path."""
        evaluated = load_scene(scene.root)
        if self.matcher is not None:
            compute_matches(evaluated, self.matcher, self.cache_dir)
            source, matcher = cached_matches_path(evaluated, self.matcher, self.cache_dir), self.matcher
        else:
            source, matcher = self._find(evaluated)
        target = Path(work_dir) / f"{scene.name}_{matcher}.h5"
        tmp = temp_sibling(target)
        try:
            tmp.write_bytes(source.read_bytes())
            os.replace(tmp, target)
        finally:
            tmp.unlink(missing_ok=True)
        return target

    def _find(self, evaluated) -> tuple[Path, str]:
        import h5py

        found = [(cached_matches_path(evaluated, m, self.folder), m) for m in matcher_names()]
        found = [(path, m) for path, m in found if path.is_file()]
        if not found:
            raise InputError(
                f"holds no matches of scene {evaluated.category}/{evaluated.name}",
                path=self.folder,
                hint="run d2p-eval on this dataset first, or give --matches sift",
            )
        path, matcher = found[0]
        with h5py.File(path, "r") as fh:
            made_for = dict(fh["metadata"].attrs).get("content_sha256") if "metadata" in fh else None
        if made_for is not None and str(made_for) != scene_content(evaluated):
            raise InputError(
                f"the matches of {evaluated.category}/{evaluated.name} were made for other images",
                path=path,
                hint="run d2p-eval again on the current scenes",
            )
        read_matches_h5(path, evaluated.pairs)  # raises unless every pair is there
        return path, matcher
