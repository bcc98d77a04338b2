"""Which frame pairs the sfm stage matches when it does not match every pair.

`sequential`: each frame with the next few, plus (loop_closure_stride) every k-th frame.
`retrieval`: neighbours in time, and for every frame the other frames that look most alike
by a cheap signal (loop closure included).

The signal is the number of mutual nearest neighbours between a few hundred descriptors of
each frame (the features the backend already extracted: ALIKED's or SIFT's), one matrix
product per frame against all others. It ranks candidates; the matcher (LightGlue or COLMAP's)
and geometric verification decide what a pair is worth, so a weak candidate costs one matched
pair and nothing else. Exhaustive matching of an 80-frame scene is 3160 pairs; this is a few
per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...io import colmap


@dataclass(frozen=True)
class SelectedPair:
    first: str
    second: str
    reason: str  # "neighbour" (within the time window) or "similar" (ranked by mutual neighbours)
    mutual_neighbours: int

    def as_row(self) -> list:
        return [self.first, self.second, self.reason, self.mutual_neighbours]


def descriptor_sample(descriptors: np.ndarray, count: int) -> np.ndarray:
    """`count` evenly spaced rows (all when fewer), as unit float32 vectors."""
    d = np.asarray(descriptors, np.float32)
    if len(d) > count:
        d = d[np.linspace(0, len(d) - 1, count).round().astype(np.int64)]
    norms = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.where(norms > 0, norms, 1.0)


def mutual_neighbour_counts(samples: list[np.ndarray]) -> np.ndarray:
    """(n, n) symmetric counts of mutual nearest neighbours between every two frames' samples
    (diagonal 0). Deterministic: float32 products, ties broken by the lowest index."""
    n = len(samples)
    counts = np.zeros((n, n), np.int64)
    if n < 2:
        return counts
    sizes = np.array([len(s) for s in samples])
    offsets = np.r_[0, np.cumsum(sizes)]
    everything = np.concatenate(samples)
    for i in range(n - 1):
        rest = everything[offsets[i + 1] :]
        if not len(samples[i]) or not len(rest):
            continue
        sim = samples[i] @ rest.T  # (k_i, sum of the later frames' k)
        for j in range(i + 1, n):
            block = sim[:, offsets[j] - offsets[i + 1] : offsets[j + 1] - offsets[i + 1]]
            if not block.size:
                continue
            forward = block.argmax(axis=1)
            backward = block.argmax(axis=0)
            counts[i, j] = counts[j, i] = int(np.sum(backward[forward] == np.arange(len(forward))))
    return counts


def select_pairs(names: list[str], counts: np.ndarray, neighbours: int, candidates: int) -> list[SelectedPair]:
    """Each frame with its `neighbours` following frames, and with the `candidates` frames outside
    that window with the most mutual neighbours (ties: the earlier frame). Sorted by frame order."""
    n = len(names)
    chosen: dict[tuple[int, int], str] = {}
    for i in range(n):
        for j in range(i + 1, min(n, i + neighbours + 1)):
            chosen[(i, j)] = "neighbour"
    for i in range(n):
        outside = [j for j in range(n) if abs(i - j) > neighbours]
        ranked = sorted(outside, key=lambda j: (-counts[i, j], j))
        for j in ranked[:candidates]:
            chosen.setdefault((min(i, j), max(i, j)), "similar")
    return [SelectedPair(names[i], names[j], reason, int(counts[i, j])) for (i, j), reason in sorted(chosen.items())]


def sequential_pairs(names: list[str], overlap: int, loop_stride: int) -> list[tuple[str, str]]:
    """Pairs of frames close in time, plus (optionally) every frame with every k-th frame."""
    pairs: set[tuple[int, int]] = set()
    n = len(names)
    for i in range(n):
        for j in range(i + 1, min(n, i + overlap + 1)):
            pairs.add((i, j))
        if loop_stride:
            for j in range(0, n, loop_stride):
                if j != i:
                    pairs.add((min(i, j), max(i, j)))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def retrieval_pairs(database, names: list[str], neighbours: int, candidates: int, keypoints: int) -> list[SelectedPair]:
    """Neighbours and look-alike frames from the descriptors already in a COLMAP database, a
    sample of `keypoints` descriptors per frame."""

    images = colmap.database_images(database)
    samples = [descriptor_sample(colmap.read_features(database, images[n][0])[1], keypoints) for n in names]
    return select_pairs(names, mutual_neighbour_counts(samples), neighbours, candidates)
