"""Retrieval pair selection (d2p_data.retrieval) on descriptors with a known overlap structure."""

from __future__ import annotations

import numpy as np

from d2p_data.stages.sfm.pair_selection import descriptor_sample, mutual_neighbour_counts, select_pairs


def _orbit_descriptors(rng, frames=12, per_frame=64, dim=32):
    """An orbit that returns to its start: frame i sees the places i-1, i, i+1 (mod the orbit),
    each place a set of descriptors (seen with a little noise)."""
    places = [rng.normal(size=(per_frame, dim)) for _ in range(frames)]
    out = []
    for i in range(frames):
        seen = np.concatenate([places[(i + k) % frames] for k in (-1, 0, 1)])
        out.append(seen + 0.05 * rng.normal(size=seen.shape))
    return out


def test_mutual_neighbours_follow_the_overlap_and_are_symmetric():
    rng = np.random.default_rng(0)
    samples = [descriptor_sample(d, 128) for d in _orbit_descriptors(rng)]
    counts = mutual_neighbour_counts(samples)
    assert np.array_equal(counts, counts.T) and not np.diag(counts).any()
    # neighbours share two places of three, frames two apart one, farther frames none
    assert counts[0, 1] > counts[0, 2] > counts[0, 5]
    assert counts[0, 11] > counts[0, 5]  # the orbit closes: the last frame overlaps the first
    assert np.array_equal(mutual_neighbour_counts(samples), counts)


def test_select_pairs_takes_neighbours_and_closes_the_loop():
    rng = np.random.default_rng(1)
    names = [f"frame_{i:05d}.jpg" for i in range(12)]
    counts = mutual_neighbour_counts([descriptor_sample(d, 128) for d in _orbit_descriptors(rng)])
    pairs = select_pairs(names, counts, neighbours=1, candidates=1)
    chosen = {(p.first, p.second): p for p in pairs}
    assert all((names[i], names[i + 1]) in chosen for i in range(11))
    assert chosen[(names[0], names[1])].reason == "neighbour"
    loop = chosen.get((names[0], names[11]))
    assert loop is not None and loop.reason == "similar" and loop.mutual_neighbours == counts[0, 11]
    assert len(pairs) < 12 * 11 // 2 and len(set(chosen)) == len(pairs)
    assert [p.as_row() for p in pairs] == sorted(p.as_row() for p in pairs)


def test_descriptor_sample_is_even_and_unit_length():
    d = np.arange(1000 * 4, dtype=np.float32).reshape(1000, 4) + 1
    s = descriptor_sample(d, 10)
    assert s.shape == (10, 4) and np.allclose(np.linalg.norm(s, axis=1), 1)
    assert descriptor_sample(d[:5], 10).shape == (5, 4)
    assert select_pairs(["a"], np.zeros((1, 1), int), 3, 3) == []
