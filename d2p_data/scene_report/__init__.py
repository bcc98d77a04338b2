"""HTML reports: a page per scene (report/index.html) and one per dataset (<root>/index.html).

facts.py gathers what a page shows from the scene's files, plots.py draws it (SVG), page.py
writes a scene's page, dataset.py the dataset page and the report of a tarball. `d2p-data report PATH`
and the end of every ingest and build call them.
"""

from .dataset import render_dataset, render_path, render_tarball
from .page import render_scene

__all__ = ["render_dataset", "render_path", "render_scene", "render_tarball"]
