"""Small geometry helpers that more than one stage needs: distances to bone segments, and runs of
items expanded into one flat index."""

import numpy as np


def distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances from points to segments a-b, broadcast over the leading axes.

    A segment of length 0 is its point `a`.

    Parameters
    ----------
    points, a, b : (..., 3) float64, broadcastable, any one unit

    Returns
    -------
    (...) float64, the same unit
    """
    ab = b - a
    length2 = (ab * ab).sum(axis=-1)
    t = np.clip(((points - a) * ab).sum(axis=-1) / np.where(length2 > 0, length2, 1), 0, 1)
    return np.linalg.norm(points - (a + t[..., None] * ab), axis=-1)


def expand_runs(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each of N runs of `counts` items, laid out one after another.

    Parameters
    ----------
    counts : (N,) int64 >= 0

    Returns
    -------
    owner : (M,) int64, the run of each item, M = counts.sum()
    local : (M,) int64, its place in that run, from 0
    """
    owner = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(len(owner)) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, local
