"""Heat field -> per-vertex weights: sampling, sharpness, pruning, influence cap."""

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from worker.asset import PartWeights
from worker.geometry import distance_to_segments
from worker.voxelize import Grid

FALLBACK_CHUNK_ELEMENTS = 2**22
"""Vertex x segment distances computed at a time by the nearest-bone fallback (96 MiB)."""
HOLDER_MAX_PIECES = 4096
"""A mesh of more loose pieces than this (a triangle soup, a scan) is no hard-surface rig: its
pieces are not tested for the filaments they hold (bones x pieces box tests)."""
HOLDER_SLACK_VOXELS = 0.5
"""A piece's box holds a seed voxel's centre up to this far outside it: the grid rounds both."""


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


def sharpen(heat: sp.csr_matrix, sharpness: np.ndarray) -> sp.csr_matrix:
    """Raise each bone's heat to its own power; rows are renormalized later.

    Kept sparse: a vertex hears only the few bones around it, and a dense (V, J) array of a
    million-vertex scan with 200 joints took 8 GiB.

    Parameters
    ----------
    heat : (V, J) csr float64 in [0, 1]
    sharpness : (J,) float64 > 0

    Returns
    -------
    (V, J) csr float64
    """
    out = sp.csr_matrix(heat, copy=True)
    out.data = np.power(np.clip(out.data, 0, None), sharpness[out.indices])
    out.eliminate_zeros()
    return out


def nearest_segment_bone(vertices: np.ndarray, segments: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """The bone whose segment is nearest to each vertex in a straight line.

    Parameters
    ----------
    vertices : (V, 3) float64
    segments : (S, 2, 3) float64, S >= 1
    owner : (S,) int64

    Returns
    -------
    (V,) int64
    """
    rows = max(1, FALLBACK_CHUNK_ELEMENTS // len(segments))
    nearest = [
        owner[distance_to_segments(chunk[:, None], segments[:, 0], segments[:, 1]).argmin(axis=1)]
        for chunk in np.array_split(vertices, max(1, -(-len(vertices) // rows)))
    ]
    return np.concatenate(nearest)


def select(scores: sp.csr_matrix | np.ndarray, max_influences: int, min_weight: float) -> PartWeights:
    """Keep the strongest bones of each vertex and renormalize.

    Parameters
    ----------
    scores : (V, J) csr or array, non-negative, every row with a positive entry
    max_influences : int
    min_weight : float
        Weights below this (after a first normalization) are dropped; the strongest bone of
        each vertex always stays.

    Returns
    -------
    PartWeights with K = min(max_influences, J) columns, sorted by decreasing weight (ties:
    lower joint first)
    """
    scores = sp.csr_matrix(scores)
    scores.eliminate_zeros()
    scores.sort_indices()
    n, k = scores.shape[0], min(max_influences, scores.shape[1])
    row = np.repeat(np.arange(n), np.diff(scores.indptr))
    order = np.lexsort((-scores.data, row))  # by row, then strongest first; stable keeps ties in joint order
    rank = np.arange(len(order)) - scores.indptr[row[order]]
    kept, slot = order[rank < k], rank[rank < k]
    picked = np.zeros((n, k))
    top = np.zeros((n, k), dtype=np.int64)
    picked[row[kept], slot] = scores.data[kept]
    top[row[kept], slot] = scores.indices[kept]
    picked = picked / picked.sum(axis=1, keepdims=True)
    picked[:, 1:][picked[:, 1:] < min_weight] = 0
    picked = picked / picked.sum(axis=1, keepdims=True)
    return PartWeights(joints=np.where(picked > 0, top, 0).astype(np.int64), weights=picked)


def loose_pieces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The connected piece of each vertex, after welding vertices at the same position.

    Parameters
    ----------
    vertices : (V, 3) float64
    faces : (F, 3) int64

    Returns
    -------
    (V,) int64 piece label
    """
    _, welded = np.unique(vertices, axis=0, return_inverse=True)
    welded = welded.ravel()
    ends = welded[faces]
    rows = np.concatenate([ends[:, 0], ends[:, 1]])
    cols = np.concatenate([ends[:, 1], ends[:, 2]])
    n = int(welded.max(initial=-1)) + 1
    graph = sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    return csgraph.connected_components(graph, directed=False)[1][welded]


def rigid_bones(dominant: np.ndarray, pieces: np.ndarray, agreement: float) -> np.ndarray:
    """The bone each vertex of a rigid piece follows alone, -1 where weights stay blended.

    A piece is rigid when at least `agreement` of its vertices have the same strongest bone: a
    robot's plate or a separate joint cap sits within one bone's heat, while a sleeve or a skirt
    that spans a joint has vertices whose strongest bones differ, and keeps its blend.

    Parameters
    ----------
    dominant : (V,) int64, strongest bone of each vertex, -1 where no heat arrives
    pieces : (V,) int64, loose piece of each vertex
    agreement : float in [0, 1]; 0 binds every piece rigidly

    Returns
    -------
    (V,) int64
    """
    heated = dominant >= 0
    if not heated.any():
        return np.full(len(dominant), -1, dtype=np.int64)
    # Sparse: a triangle soup can have millions of pieces, and a rig a thousand bones.
    votes = sp.csr_matrix(
        (np.ones(heated.sum()), (pieces[heated], dominant[heated])),
        shape=(int(pieces.max()) + 1, int(dominant.max()) + 1),
    )
    votes.sum_duplicates()
    size = np.bincount(pieces, minlength=votes.shape[0])
    choice = np.asarray(votes.argmax(axis=1)).ravel()
    rigid = (votes.max(axis=1).toarray().ravel() >= agreement * size) & (np.diff(votes.indptr) > 0)
    return np.where(rigid[pieces], choice[pieces], -1)


@dataclass(frozen=True)
class PieceBoxes:
    """Each loose piece's bounding box and the filaments it holds, for the rules that bind pieces.

    Attributes
    ----------
    pieces : (V,) int64, loose piece of each vertex
    low, high : (P, 3) float64, each piece's box in voxel units
    seeded : (B,) int64, the bones with filament voxels
    holds : (B, P) bool, whether a piece's box holds all of a bone's filament voxels
    tested : bool
        False for a mesh of one piece or of more than HOLDER_MAX_PIECES: no piece is tested.
    """

    pieces: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seeded: np.ndarray
    holds: np.ndarray
    tested: bool


def piece_boxes(seeds: np.ndarray, grid: Grid, vertices: np.ndarray, pieces: np.ndarray) -> PieceBoxes:
    """The boxes of the (V,) pieces of (V, 3) model-unit vertices and the (X, Y, Z) seeds' filaments they hold."""
    n_pieces = int(pieces.max(initial=-1)) + 1
    tested = 1 < n_pieces <= HOLDER_MAX_PIECES
    if not tested:
        nothing = np.zeros((0, 3))
        return PieceBoxes(pieces, nothing, nothing, np.zeros(0, np.int64), np.zeros((0, 0), bool), False)
    low, high = np.full((n_pieces, 3), np.inf), np.full((n_pieces, 3), -np.inf)
    at = grid.to_voxel(vertices)
    np.minimum.at(low, pieces, at)
    np.maximum.at(high, pieces, at)
    cells = np.argwhere(seeds >= 0)
    bones = seeds[tuple(cells.T)].astype(np.int64)
    centres = cells + 0.5
    n_bones = int(bones.max(initial=-1)) + 1
    seed_low, seed_high = np.full((n_bones, 3), np.inf), np.full((n_bones, 3), -np.inf)
    np.minimum.at(seed_low, bones, centres)
    np.maximum.at(seed_high, bones, centres)
    seeded = np.unique(bones)
    holds = np.all(
        (low[None] <= seed_low[seeded, None] + HOLDER_SLACK_VOXELS)
        & (seed_high[seeded, None] <= high[None] + HOLDER_SLACK_VOXELS),
        axis=2,
    )
    return PieceBoxes(pieces, low, high, seeded, holds, True)


def filament_bones(
    boxes: PieceBoxes,
    heads: np.ndarray,
    parents: np.ndarray,
    sources: np.ndarray,
    ends: np.ndarray,
) -> np.ndarray:
    """The one bone each vertex follows, by the filaments and heads its loose piece holds; -1 elsewhere.

    Hard-surface rigs give bones pieces of their own, which the solid welds to their neighbours,
    so that a longer filament next door can out-heat the piece's own bone. A bone's holder is the
    smallest piece (by bounding box) whose box holds all its seed voxels.

    - A piece that holds the filament of exactly one bone with no weighted bone above it (an IK
      foot or hand under the root, a root), and no other bone's head, follows it: a robot's foot
      pad around an IK foot whose head sits where the leg's last bone ends, whose filament runs
      into the pad and out-heated the foot there. A chained bone's piece keeps the heat's blend
      with its parent: the Adventurer's artist gives its shoes to the shins, not the feet.
    - A piece that holds no filament takes the one such bone, held by no piece, whose head its
      box holds: a spike trap's base around its root, a point bone at the spikes' pivot with no
      seed voxel of its own. A chained bone's head does not: a character's thigh piece holds
      the knee, which the artist gives to the thigh.
    - The smallest piece with no filament and no weighted bone's head whose box holds a bone's
      end node follows that bone, unless it is so for two: a tank's track link holds the end of
      its track bone, which starts in the air inside the track's loop, or in a wheel.

    A one-piece character holds every filament in its one piece, and sleeves and plates hold none:
    they keep the weights of the heat (and of `rigid_bones`).

    Parameters
    ----------
    boxes : PieceBoxes
    heads : (J, 3) float64, voxel units
    parents : (J,) int64, -1 for roots
    sources : (J,) bool, the bones that take weight
    ends : (J,) bool, end nodes that end their bone (see `filaments.misleading_end_sites`)

    Returns
    -------
    (V,) int64
    """
    pieces, piece_low, piece_high, seeded, holds = boxes.pieces, boxes.low, boxes.high, boxes.seeded, boxes.holds
    n_pieces = len(piece_low)
    if not boxes.tested or not len(seeded):
        return np.full(len(pieces), -1, dtype=np.int64)
    size = np.prod(piece_high - piece_low, axis=1)
    holder = np.where(holds, size[None], np.inf).argmin(axis=1)
    held = holds.any(axis=1)
    holder, bone = holder[held], seeded[held]
    held_count = np.bincount(holder, minlength=n_pieces)
    in_box = np.all(
        (piece_low[:, None] <= heads[None] + HOLDER_SLACK_VOXELS)
        & (heads[None] <= piece_high[:, None] + HOLDER_SLACK_VOXELS),
        axis=2,
    )  # (pieces, J)
    has_head = in_box & sources
    # The held bone's head must be the only one in its piece's box: a character's head piece holds
    # the neck's filament and the head bone's head, a tank's wheel a track bone's and the hull's.
    unweighted_above = (parents < 0) | ~sources[np.maximum(parents, 0)]
    alone = (
        (held_count[holder] == 1)
        & (has_head.sum(axis=1)[holder] == 1)
        & has_head[holder, bone]
        & unweighted_above[bone]
    )
    follows = np.full(n_pieces, -1, dtype=np.int64)
    follows[holder[alone]] = bone[alone]
    # A bone with no seed (a point bone at a child's head, as a spike trap's root) is held by none.
    free = np.flatnonzero(held_count == 0)
    unheld = has_head[free] & ~np.isin(np.arange(len(sources)), bone) & unweighted_above  # (free, J)
    one = unheld.sum(axis=1) == 1
    follows[free[one]] = unheld[one].argmax(axis=1)
    bare = free[~has_head[free].any(axis=1)]
    ending = np.flatnonzero(ends & (parents >= 0) & sources[np.maximum(parents, 0)])
    holds_end = in_box[np.ix_(bare, ending)]  # (bare, E)
    held_end = holds_end.any(axis=0)
    if held_end.any():
        ending = ending[held_end]
        end_holder = bare[np.where(holds_end[:, held_end], size[bare, None], np.inf).argmin(axis=0)]  # (E,)
        one = np.bincount(end_holder, minlength=n_pieces)[end_holder] == 1
        follows[end_holder[one]] = parents[ending[one]]
    return follows[pieces]


def named_bones(named: np.ndarray, boxes: PieceBoxes) -> np.ndarray:
    """The bone each vertex follows because its piece's object is named after it; -1 elsewhere.

    Hard-surface rigs are built from objects named after the bones they follow (a chest's
    `Chest_Top` lid under its `Chest_Top` bone, a robot's `Arm.L`). The solid welds a lid to its
    box, and a longer filament next door out-heats the lid's own bone, which lies on the seam;
    the name says which bone the artist meant. A piece follows its object's bone when all its
    vertices come from objects named after that one bone and its box holds no other bone's
    filament: a one-object model named after a bone (a `Lever` whose base holds the root's
    filament) or a `Body` around the legs' filaments keeps the heat's weights, and so does a
    piece welded across two objects (a head joined to its neck).

    Parameters
    ----------
    named : (V,) int64, the bone the object of each vertex is named after, -1 for none
    boxes : PieceBoxes

    Returns
    -------
    (V,) int64
    """
    pieces = boxes.pieces
    if not boxes.tested or not (named >= 0).any():
        return np.full(len(pieces), -1, dtype=np.int64)
    n_pieces = len(boxes.low)
    lowest, highest = np.full(n_pieces, np.iinfo(np.int64).max), np.full(n_pieces, -1)
    np.minimum.at(lowest, pieces, named)
    np.maximum.at(highest, pieces, named)
    bone = np.where(lowest == highest, highest, -1)  # (P,): one name over the whole piece
    others = boxes.holds & (boxes.seeded[:, None] != bone[None])  # (B, P)
    bone[others.any(axis=0)] = -1
    return bone[pieces]


def part_scores(heat: sp.csr_matrix, sharpness: np.ndarray, allowed: np.ndarray) -> sp.csr_matrix:
    """(V, J) csr: each allowed bone's sharpened heat at a part's vertices (rows not yet normalized).

    Parameters
    ----------
    heat : (V, J) csr, each bone's heat at each vertex
    sharpness : (J,) float64
    allowed : (J,) bool, the bones this part may bind to
    """
    return sharpen(heat @ sp.diags(allowed.astype(np.float64)), sharpness)


def dominant_bone(scores: sp.csr_matrix) -> np.ndarray:
    """(V,) int64: the bone whose score is strongest at each vertex, -1 where none is."""
    strongest = np.asarray(scores.argmax(axis=1)).ravel()
    return np.where(np.diff(scores.indptr) > 0, strongest, -1)


def vertex_weights(
    scores: sp.csr_matrix,
    allowed: np.ndarray,
    vertices: np.ndarray,
    segments: np.ndarray,
    owner: np.ndarray,
    max_influences: int,
    min_weight: float,
    rigid: np.ndarray | None = None,
) -> tuple[PartWeights, int]:
    """A part's scores (`part_scores`) -> its weights.

    Parameters
    ----------
    scores : (V, J) csr, each allowed bone's sharpened heat at each vertex
    allowed : (J,) bool, the bones this part may bind to
    vertices : (V, 3) float64, for the nearest-bone fallback of vertices no heat reaches
    segments : (S, 2, 3) float64 and owner : (S,) int64, the bone segments
    max_influences, min_weight : as in SkinParams
    rigid : (V,) int64 or None, the one bone of each vertex of a rigid piece (-1 elsewhere)

    Returns
    -------
    (PartWeights, number of vertices that took the fallback)
    """
    cold = np.flatnonzero(np.diff(scores.indptr) == 0)
    if len(cold):
        near = allowed[owner]
        bone = nearest_segment_bone(vertices[cold], segments[near], owner[near])
        scores = scores + sp.csr_matrix((np.ones(len(cold)), (cold, bone)), shape=scores.shape)
    if rigid is not None and (rigid >= 0).any():
        blended = sp.diags((rigid < 0).astype(np.float64)) @ scores
        alone = np.flatnonzero(rigid >= 0)
        scores = blended + sp.csr_matrix((np.ones(len(alone)), (alone, rigid[alone])), shape=scores.shape)
    return select(scores, max_influences, min_weight), len(cold)
