"""HTML reports: a page per scene (report/index.html) and one per dataset (<root>/index.html).

facts.py gathers what a page shows from the scene's files, plots.py draws it (SVG), page.py
writes the pages. `d2p-data report PATH` and the end of every ingest and build call them.
"""

from .page import render_dataset, render_path, render_scene, render_tarball

__all__ = ["render_dataset", "render_path", "render_scene", "render_tarball"]
