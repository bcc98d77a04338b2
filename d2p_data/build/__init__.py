"""Building a whole manifest: every scene, locally (a process per scene) or on a Ray cluster.

dataset.py: build_dataset, the entry; scene.py: one scene's build in its own process (what a
worker runs); progress.py: the dataset's progress bar and time estimate; ray.py: the same
builds as Ray tasks (docs/cluster.md).
"""

from .dataset import build_dataset

__all__ = ["build_dataset"]
