"""Heat field -> per-vertex weights: sampling, sharpness, pruning, influence cap."""

import numpy as np
import scipy.sparse as sp

from worker.asset import PartWeights
from worker.voxelize import Grid


def sampling_matrix(grid: Grid, index: np.ndarray, vertices: np.ndarray) -> sp.csr_matrix:
    """Trilinear interpolation from the solid voxel centres around each vertex.

    Corners outside the solid are left out and the rest renormalized, so a vertex on the
    surface reads only the body it lies on.

    Parameters
    ----------
    grid : Grid
    index : (X, Y, Z) int32, row of each solid voxel, -1 outside
    vertices : (V, 3) float64, model units

    Returns
    -------
    (V, N) csr float64, rows summing to 1
    """
    position = grid.to_voxel(vertices) - 0.5
    base = np.floor(position).astype(np.int64)
    frac = position - base
    shape = np.array(index.shape)
    rows, cols, vals = [], [], []
    for corner in np.ndindex(2, 2, 2):
        cell = np.clip(base + corner, 0, shape - 1)
        weight = np.prod(np.where(np.array(corner) == 1, frac, 1 - frac), axis=1) + 1e-6
        row = index[cell[:, 0], cell[:, 1], cell[:, 2]]
        keep = row >= 0
        rows.append(np.flatnonzero(keep))
        cols.append(row[keep])
        vals.append(weight[keep])
    matrix = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(len(vertices), index.max() + 1)
    )
    total = np.asarray(matrix.sum(axis=1)).ravel()
    return sp.diags(1 / np.where(total > 0, total, 1)) @ matrix


def sharpen(heat: np.ndarray, sharpness: np.ndarray) -> np.ndarray:
    """Raise each bone's heat to its own power; rows are renormalized later.

    Parameters
    ----------
    heat : (V, J) float64 in [0, 1]
    sharpness : (J,) float64 > 0

    Returns
    -------
    (V, J) float64
    """
    return np.power(np.clip(heat, 0, None), sharpness[None, :])


def nearest_bone_fallback(vertices: np.ndarray, segments: np.ndarray, owner: np.ndarray, n_joints: int) -> np.ndarray:
    """One-hot weights on the bone whose segment is nearest in straight-line distance.

    Parameters
    ----------
    vertices : (V, 3) float64
    segments : (S, 2, 3) float64
    owner : (S,) int64
    n_joints : int

    Returns
    -------
    (V, J) float64
    """
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    length2 = np.where((ab**2).sum(axis=1) > 0, (ab**2).sum(axis=1), 1)
    t = np.clip(((vertices[:, None, :] - a[None]) * ab[None]).sum(axis=2) / length2, 0, 1)
    gap = np.linalg.norm(vertices[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2)
    out = np.zeros((len(vertices), n_joints))
    if len(segments):
        out[np.arange(len(vertices)), owner[gap.argmin(axis=1)]] = 1
    return out


def select(scores: np.ndarray, max_influences: int, min_weight: float) -> PartWeights:
    """Keep the strongest bones of each vertex and renormalize.

    Parameters
    ----------
    scores : (V, J) float64, non-negative, every row with a positive entry
    max_influences : int
    min_weight : float
        Weights below this (after a first normalization) are dropped; the strongest bone of
        each vertex always stays.

    Returns
    -------
    PartWeights with K = min(max_influences, J) columns, sorted by decreasing weight
    """
    k = min(max_influences, scores.shape[1])
    top = np.argsort(-scores, axis=1, kind="stable")[:, :k]
    picked = np.take_along_axis(scores, top, axis=1)
    picked = picked / picked.sum(axis=1, keepdims=True)
    picked[:, 1:][picked[:, 1:] < min_weight] = 0
    picked = picked / picked.sum(axis=1, keepdims=True)
    return PartWeights(joints=np.where(picked > 0, top, 0).astype(np.int64), weights=picked)
