"""Skeleton -> bone segments -> per-bone seed voxels inside the solid."""

import numpy as np
from scipy import ndimage

from worker.asset import Skeleton

LEAF_LENGTH_RATIO = 1.0
"""A true leaf's segment, as a fraction of its parent's segment length."""
SAMPLES_PER_VOXEL = 4
"""Points per voxel length when rasterizing a segment."""
ATTACH_SLACK_VOXELS = 1.0
"""An outside bone binds to solid voxels up to this much farther than its nearest one."""


def bone_segments(skeleton: Skeleton, sources: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The filaments of the heat-source joints: each joint to each of its children.

    Children that take no weight (end sites) still end a segment. A joint with no children
    gets a short segment continuing its parent's direction.

    Parameters
    ----------
    skeleton : Skeleton
    sources : (J,) bool
        Joints that emit heat.

    Returns
    -------
    segments : (S, 2, 3) float64, model units
    owner : (S,) int64, the joint each segment belongs to
    """
    heads, parents = skeleton.heads, skeleton.parents
    segments, owner = [], []
    for joint in np.flatnonzero(sources):
        children = np.flatnonzero(parents == joint)
        if len(children):
            tails = heads[children]
        elif parents[joint] >= 0:
            tails = heads[joint] + LEAF_LENGTH_RATIO * (heads[joint] - heads[parents[joint]])[None]
        else:
            tails = heads[joint][None]
        for tail in tails:
            segments.append((heads[joint], tail))
            owner.append(joint)
    return np.asarray(segments, dtype=np.float64).reshape(-1, 2, 3), np.asarray(owner, dtype=np.int64)


def _distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3) points, (N, 3) segment ends -> (N,) distances, pairwise."""
    ab = b - a
    length2 = np.einsum("ni,ni->n", ab, ab)
    t = np.clip(np.einsum("ni,ni->n", points - a, ab) / np.where(length2 > 0, length2, 1), 0, 1)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def seed_voxels(segments: np.ndarray, owner: np.ndarray, solid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rasterize segments (in voxel units) into the solid; each voxel goes to the nearest bone.

    The part of a segment outside the solid is dropped. A joint none of whose segments touch
    the solid is bound to the solid voxels nearest to it.

    Parameters
    ----------
    segments : (S, 2, 3) float64, voxel units
    owner : (S,) int64
    solid : (X, Y, Z) bool

    Returns
    -------
    seeds : (X, Y, Z) int32
        Owning joint of each seed voxel, -1 elsewhere.
    attached : (A,) int64
        Joints that lay wholly outside the solid and were attached to its surface.
    """
    shape = np.array(solid.shape)
    lengths = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
    counts = np.maximum(np.ceil(lengths * SAMPLES_PER_VOXEL).astype(np.int64), 1) + 1
    seg = np.repeat(np.arange(len(segments)), counts)
    t = (np.arange(len(seg)) - np.repeat(np.cumsum(counts) - counts, counts)) / np.repeat(counts - 1, counts).clip(1)
    points = segments[seg, 0] + t[:, None] * (segments[seg, 1] - segments[seg, 0])
    cells = np.clip(np.floor(points).astype(np.int64), 0, shape - 1)
    inside = solid[cells[:, 0], cells[:, 1], cells[:, 2]]

    outside_joints = np.setdiff1d(owner, owner[seg[inside]])
    attached = []
    if len(outside_joints):
        nearest = ndimage.distance_transform_edt(~solid, return_distances=False, return_indices=True)
        for joint in outside_joints:
            mine = owner[seg] == joint
            hits = nearest[:, cells[mine, 0], cells[mine, 1], cells[mine, 2]].T
            gap = np.linalg.norm(hits + 0.5 - points[mine], axis=1)
            close = gap <= gap.min() + ATTACH_SLACK_VOXELS
            cells = np.concatenate([cells, hits[close]])
            points = np.concatenate([points, hits[close] + 0.5])
            seg = np.concatenate([seg, seg[mine][close]])
            inside = np.concatenate([inside, np.ones(close.sum(), dtype=bool)])
            attached.append(joint)

    cells, seg = cells[inside], seg[inside]
    distance = _distance_to_segments(cells + 0.5, segments[seg, 0], segments[seg, 1])
    flat = np.ravel_multi_index(cells.T, solid.shape)
    order = np.lexsort((distance, flat))
    first = np.unique(flat[order], return_index=True)[1]
    seeds = np.full(solid.shape, -1, dtype=np.int32)
    seeds.ravel()[flat[order][first]] = owner[seg[order][first]]
    return seeds, np.asarray(attached, dtype=np.int64)
