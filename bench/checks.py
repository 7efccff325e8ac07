"""Checks of a skinning that need no artist's weights: seams that tear, heat that bled across a
gap, and how often the strongest bone is the nearest one through the body.

Each takes the skinned vertices, their dense (V, J) weights and the volume the pipeline kept
(`pipeline.skin(..., keep_volume=True)`).
"""

import numpy as np
from scipy import ndimage

from worker import diffuse
from worker.pipeline import Volume

SEAM_TOLERANCE = 1e-6
"""Weights of vertices at one position may differ by this much (float rounding)."""


def torn_seam_vertices(vertices: np.ndarray, weights: np.ndarray) -> int:
    """Vertices whose weights differ from another vertex's at the very same position (a split seam
    that would open when the model bends).

    Parameters
    ----------
    vertices : (V, 3) float64
    weights : (V, J) float64
    """
    _, group = np.unique(vertices, axis=0, return_inverse=True)
    group = group.ravel()
    lowest = np.full((group.max() + 1, weights.shape[1]), np.inf)
    highest = np.full_like(lowest, -np.inf)
    np.minimum.at(lowest, group, weights)
    np.maximum.at(highest, group, weights)
    torn = (highest - lowest).max(axis=1) > SEAM_TOLERANCE
    return int(torn[group].sum())


def _vertex_voxels(volume: Volume, vertices: np.ndarray) -> np.ndarray:
    """(V, 3) int64: the solid voxel each vertex reads most from (its nearest solid voxel centre)."""
    nearest = ndimage.distance_transform_edt(~volume.solid, return_distances=False, return_indices=True)
    cells = np.clip(np.floor(volume.grid.to_voxel(vertices)).astype(np.int64), 0, np.array(volume.solid.shape) - 1)
    return nearest[:, cells[:, 0], cells[:, 1], cells[:, 2]].T


def bled_vertices(volume: Volume, vertices: np.ndarray, weights: np.ndarray) -> int:
    """Vertices weighted to a bone whose filament lies in another connected piece of the solid than
    the vertex (heat cannot cross a gap; only the nearest-bone fallback of unreached pieces may).

    Parameters
    ----------
    volume : Volume
    vertices : (V, 3) float64
    weights : (V, J) float64
    """
    pieces, _ = ndimage.label(volume.solid)
    seeded = volume.seeds >= 0
    bone_pieces = np.zeros((weights.shape[1], pieces.max() + 1), dtype=bool)
    bone_pieces[volume.seeds[seeded], pieces[seeded]] = True
    cells = _vertex_voxels(volume, vertices)
    own = pieces[cells[:, 0], cells[:, 1], cells[:, 2]]
    reached = bone_pieces[:, own].T  # (V, J): the bone's filament is in the vertex's piece
    unreached_piece = ~reached.any(axis=1)  # no filament there: the fallback binds it
    return int(((weights > 0) & ~reached).any(axis=1)[~unreached_piece].sum())


def strongest_is_nearest_through_solid(volume: Volume, vertices: np.ndarray, weights: np.ndarray) -> float:
    """Share of vertices whose strongest bone is the bone nearest to them along paths inside the body
    (of the vertices on pieces that some filament reaches)."""
    index = diffuse.voxel_index(volume.solid)
    rows = index[volume.seeds >= 0]
    owner, _ = diffuse.nearest_bone(
        diffuse.neighbour_table(index), rows, volume.seeds[volume.seeds >= 0].astype(np.int64)
    )
    cells = _vertex_voxels(volume, vertices)
    nearest = owner[index[cells[:, 0], cells[:, 1], cells[:, 2]]]
    reached = nearest >= 0
    return float((weights.argmax(axis=1) == nearest)[reached].mean()) if reached.any() else 0.0
