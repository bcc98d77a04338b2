"""`d2p-data models setup`: every model file a kind of scene needs, the best way this machine allows.

For each model, in this order:
1. already there: the cache, or a file an installed package ships (read in place);
2. an export with torch CPU, when torch and the package holding the checkpoint are installed;
3. a download from the official URL with its pinned sha256, when the machine is online.
What was done, and how long it took, is returned per model. A model that none of these provides
is reported with the commands that would.
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass

from ..backends import faces, persons
from ..backends.aliked_lightglue import MATCHER_ADAPTIVE, MATCHER_FIXED, AlikedLightGlueOptions
from ..errors import D2PError, MissingDependencyError
from ..weights import cache, catalogue


def groups() -> dict[str, tuple[tuple[str, ...], ...]]:
    """The models each kind of scene loads, from the code that loads them: the anonymise
    detectors; the default ALIKED and the matchers in the order the sfm stage tries them (the
    adaptive bundle, export only; else COLMAP's fixed-depth graph, export or URL)."""

    return {
        "people": ((faces.MODEL,), (persons.MODEL,)),
        "vegetation": ((AlikedLightGlueOptions().extractor,), (MATCHER_ADAPTIVE, MATCHER_FIXED)),
    }


@dataclass(frozen=True)
class SetupLine:
    model: str
    action: str  # present | exported | fetched | missing
    detail: str
    seconds: float

    @property
    def ok(self) -> bool:
        return self.action != "missing"


def _can_export(name: str) -> bool:
    exports = [s for s in catalogue.spec(name).sources if isinstance(s, catalogue.Export)]
    return (
        bool(exports)
        and importlib.util.find_spec("torch") is not None
        and any(cache.package_file(e.source) is not None for e in exports)
    )


def _has_url(name: str) -> bool:
    return any(isinstance(s, catalogue.Url) for s in catalogue.spec(name).sources)


def provide(name: str) -> SetupLine:
    start = time.perf_counter()
    try:
        path = cache.resolve(name)
        where = "cache" if path.parent == cache.cache_dir() else "installed package"
        return SetupLine(name, "present", f"{path} ({where})", time.perf_counter() - start)
    except MissingDependencyError:
        pass
    failures = []
    ways = (("exported", "export", _can_export, cache.export), ("fetched", "download", _has_url, cache.fetch))
    for action, label, possible, provide_it in ways:
        if not possible(name):
            continue
        try:
            return SetupLine(name, action, str(provide_it(name)), time.perf_counter() - start)
        except D2PError as exc:
            failures.append(f"{label}: {exc.message}")
    hint = cache.missing_message(name).hint or ""
    detail = "; ".join(failures + [hint]) if failures else hint
    return SetupLine(name, "missing", detail, time.perf_counter() - start)


def setup(names: list[str]) -> list[SetupLine]:
    """Provide every model of the named groups (people, vegetation); of alternatives (one of
    several matchers), the first that can be provided."""
    lines: list[SetupLine] = []
    catalogue = groups()
    for group in names:
        for alternatives in catalogue[group]:
            tried = []
            for name in alternatives:
                line = provide(name)
                tried.append(line)
                if line.ok:
                    break
            lines.append(next((t for t in tried if t.ok), tried[0]))
    return lines
