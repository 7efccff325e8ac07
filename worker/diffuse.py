"""The heat solve: steady-state diffusion through the solid, one field per bone.

Each bone's field is harmonic in the solid (insulated at the outer surface), 1 on its own
filament and 0 on every other bone's, so the fields of a body sum to 1 and a short head bone
is not swamped by a long spine: the value at a point is the chance that a random walk from it
reaches that bone first.

A bone's heat is negligible beyond the bones around it, so each field is solved only on its
neighbourhood: the geodesic Voronoi cell of its filament plus the cells that touch it. All
neighbourhoods go into one block-diagonal system, solved once by conjugate gradients
preconditioned with a multigrid over the grid's own 2x2x2 blocks.
"""

import math
from collections.abc import Callable

import numpy as np
import pyamg
import scipy.sparse as sp
from scipy.sparse import csgraph

DIRECT_SOLVE_MAX_UNKNOWNS = 20_000
"""Below this many unknowns a sparse direct solve is faster than building a multigrid."""
COARSEST_UNKNOWNS = 500
"""The hierarchy stops coarsening at this many unknowns, solved by sparse LU."""
MAX_CG_ITERATIONS = 200
"""Cap on preconditioned CG iterations (multigrid usually needs under 20)."""
SOLVE_DTYPE = np.float32
"""The solve is memory-bound and its tolerance far above float32 precision: single precision
took 25% less time at 256^3 with the same residual."""


def neighbour_table(index: np.ndarray) -> np.ndarray:
    """Each solid voxel's six face neighbours, in the order their rows run.

    Parameters
    ----------
    index : (X, Y, Z) int32, row of each solid voxel, -1 outside

    Returns
    -------
    (N, 6) int32: rows of the -x, -y, -z, +z, +y, +x neighbours (rows grow with the flat position,
    so each row of the table is sorted), -1 where the neighbour is outside the solid or the grid.
    """
    padded = np.pad(index, 1, constant_values=-1)
    inner = (slice(1, -1),) * 3
    solid = padded[inner] >= 0
    table = np.empty((int(solid.sum()), 6), dtype=np.int32)
    for column, (axis, step) in enumerate([(0, -1), (1, -1), (2, -1), (2, 1), (1, 1), (0, 1)]):
        window = list(inner)
        window[axis] = slice(1 + step, padded.shape[axis] - 1 + step)
        table[:, column] = padded[tuple(window)][solid]
    return table


def voxel_graph(solid: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
    """Number the solid voxels and connect face neighbours.

    Parameters
    ----------
    solid : (X, Y, Z) bool

    Returns
    -------
    index : (X, Y, Z) int32
        Row of each solid voxel, -1 outside.
    adjacency : (N, N) csr, symmetric, ones where two solid voxels share a face.
    """
    index = np.full(solid.shape, -1, dtype=np.int32)  # int32: a 512^3 grid would take 1 GiB in int64
    index[solid] = np.arange(int(solid.sum()))
    return index, _adjacency(neighbour_table(index))


def _adjacency(table: np.ndarray) -> sp.csr_matrix:
    """(N, N) csr of ones from a (N, 6) neighbour table, built row by row (no detour through COO)."""
    inside = table >= 0
    indptr = np.concatenate([[0], np.cumsum(inside.sum(axis=1))])
    return sp.csr_matrix((np.ones(int(indptr[-1])), table[inside], indptr), shape=(len(table), len(table)))


def nearest_bone(adjacency: sp.csr_matrix, seed_rows: np.ndarray, seed_bone: np.ndarray) -> np.ndarray:
    """Geodesic Voronoi partition of the voxels by the bone whose filament is nearest.

    Parameters
    ----------
    adjacency : (N, N) csr
    seed_rows : (S,) int64
    seed_bone : (S,) int64

    Returns
    -------
    (N,) int64: owning bone, -1 for voxels no filament reaches (islands).
    """
    _, _, sources = csgraph.dijkstra(
        adjacency, indices=seed_rows, min_only=True, unweighted=True, return_predecessors=True
    )
    owner = np.full(adjacency.shape[0], -1, dtype=np.int64)
    reached = sources >= 0
    lookup = np.full(adjacency.shape[0], -1, dtype=np.int64)
    lookup[seed_rows] = seed_bone
    owner[reached] = lookup[sources[reached]]
    return owner


def neighbourhoods(table: np.ndarray, owner: np.ndarray, n_bones: int) -> np.ndarray:
    """Which bones' fields each bone's neighbourhood must hold.

    Parameters
    ----------
    table : (N, 6) int32, from `neighbour_table`
    owner : (N,) int64, from `nearest_bone`
    n_bones : int

    Returns
    -------
    (B, B) bool: ``near[i, j]`` when cell j is cell i or touches it.
    """
    near = np.eye(n_bones, dtype=bool)
    for column in range(3, 6):  # the +z, +y, +x columns hold every face once
        b = np.append(owner, -1)[table[:, column]]  # the table's -1 reads the appended -1
        keep = (owner >= 0) & (b >= 0) & (owner != b)
        near[owner[keep], b[keep]] = True
        near[b[keep], owner[keep]] = True
    return near


def block_system(
    table: np.ndarray, bone_of: np.ndarray, owner: np.ndarray, near: np.ndarray
) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray, np.ndarray]:
    """One bone's field per diagonal block: the graph Laplacian on the bone's free neighbourhood.

    Solid neighbours outside a field's neighbourhood, and other bones' filaments, count in a
    voxel's degree and hold the field at 0; the bone's own filament holds it at 1 (the right-hand
    side). Rows run bone by bone and, within a bone, in voxel order, so each row's columns are
    sorted.

    Parameters
    ----------
    table : (N, 6) int32, from `neighbour_table`
    bone_of : (N,) int64, bone of each filament voxel, -1 elsewhere
    owner : (N,) int64, from `nearest_bone`
    near : (B, B) bool, from `neighbourhoods`

    Returns
    -------
    matrix : (U, U) csr SOLVE_DTYPE, symmetric positive definite
    rhs : (U,) SOLVE_DTYPE
    voxel, bone : (U,) int64, the voxel row and the bone of each unknown
    """
    degree = (table >= 0).sum(axis=1).astype(SOLVE_DTYPE)
    bone_of_neighbour = np.append(bone_of, -1)[table]
    local = np.full(len(table) + 1, -1, dtype=np.int32)  # the extra slot answers the table's -1
    by_owner = np.argsort(owner, kind="stable")
    cell_starts = np.searchsorted(owner[by_owner], np.arange(near.shape[0] + 1))
    rows, rhs, unknown_voxel, unknown_bone = [], [], [], []
    offset = 0
    for bone in np.unique(bone_of[bone_of >= 0]):
        region = np.sort(
            np.concatenate([by_owner[cell_starts[c] : cell_starts[c + 1]] for c in np.flatnonzero(near[bone])])
        )
        free = region[bone_of[region] < 0]
        local[free] = np.arange(offset, offset + len(free))
        # -x, -y, -z, self, +z, +y, +x: columns stay sorted
        rows.append(np.concatenate([local[table[free, :3]], local[free, None], local[table[free, 3:]]], axis=1))
        local[free] = -1
        rhs.append((bone_of_neighbour[free] == bone).sum(axis=1).astype(SOLVE_DTYPE))
        unknown_voxel.append(free)
        unknown_bone.append(np.full(len(free), bone))
        offset += len(free)
    voxel, bone = np.concatenate(unknown_voxel), np.concatenate(unknown_bone)
    columns = np.concatenate(rows)
    inside = columns >= 0
    indptr = np.concatenate([[0], np.cumsum(inside.sum(axis=1))])
    data = np.full(int(indptr[-1]), -1, dtype=SOLVE_DTYPE)
    data[indptr[:-1] + inside[:, :3].sum(axis=1)] = degree[voxel]
    matrix = sp.csr_matrix((data, columns[inside], indptr.astype(np.int32)), shape=(len(voxel),) * 2)
    matrix.has_sorted_indices = True
    return matrix, np.concatenate(rhs), voxel, bone


class _ResidualProgress(list):
    """pyamg's residual history, reporting each CG iteration as the share of the way, in orders of
    magnitude, from the first residual to the tolerance."""

    def __init__(self, tolerance: float, report: Callable[[float], None]) -> None:
        super().__init__()
        self.tolerance, self.report, self.best = tolerance, report, 0.0

    def append(self, norm: float) -> None:
        super().append(norm)
        if self[0] > 0 and norm > 0:
            self.best = max(self.best, min(1.0, math.log(norm / self[0]) / math.log(self.tolerance)))
            self.report(self.best)


def grid_aggregates(cells: np.ndarray, max_coarse: int) -> list[sp.csr_matrix]:
    """Aggregation operators of a geometric hierarchy: each coarse unknown is a 2x2x2 block of
    voxels of one field, halving the grid per level until at most `max_coarse` unknowns remain.

    Parameters
    ----------
    cells : (U, 4) int64
        Field (block of the matrix) and x, y, z voxel of each unknown.
    max_coarse : int

    Returns
    -------
    list of (U_l, U_l+1) csr float32, ones mapping each unknown of level l to its aggregate
    """
    aggregates = []
    while len(cells) > max_coarse:
        coarse = cells // [1, 2, 2, 2]
        extent = coarse.max(axis=0) + 1
        key = ((coarse[:, 0] * extent[1] + coarse[:, 1]) * extent[2] + coarse[:, 2]) * extent[3] + coarse[:, 3]
        _, first, parent = np.unique(key, return_index=True, return_inverse=True)
        if len(first) == len(cells):  # one voxel per field is left: no block to merge
            break
        n = len(cells)
        aggregates.append(
            sp.csr_matrix(
                (np.ones(n, dtype=np.float32), parent.astype(np.int32), np.arange(n + 1, dtype=np.int32)),
                shape=(n, len(first)),
            )
        )
        cells = coarse[first]
    return aggregates


def solve(
    matrix: sp.csr_matrix,
    rhs: np.ndarray,
    cells: np.ndarray,
    tolerance: float,
    progress: Callable[[float], None] | None = None,
) -> np.ndarray:
    """Solve the SPD system on voxels: direct when small, else CG preconditioned by a multigrid
    W-cycle over the grid's own 2x2x2 hierarchy.

    Parameters
    ----------
    matrix : (U, U) csr, symmetric positive definite, coupling only face neighbours of one field
    rhs : (U,) float
    cells : (U, 4) int64
        Field and x, y, z voxel of each unknown.
    tolerance : float, relative residual
    progress : called with the fraction of the solve done, after each CG iteration

    Returns
    -------
    (U,), the dtype of rhs
    """
    if matrix.shape[0] <= DIRECT_SOLVE_MAX_UNKNOWNS:
        return sp.linalg.spsolve(matrix.tocsc(), rhs)
    # Measured on Soldier at 256^3 (2M unknowns), each choice against the alternatives:
    # - aggregates are the grid's 2x2x2 blocks, not pyamg's: 12 CG iterations against 19
    #   (its star-shaped aggregates interpolate a smooth field worse) and no aggregation pass;
    # - no prolongation smoothing: 4 iterations instead of 12, but 9.6 s of setup against 0.5 s;
    # - a W-cycle: 7 iterations against the V-cycle's 12, and each level holds a seventh of the
    #   one above, so visiting the coarse levels twice costs a fifth more per cycle;
    # - one forward Gauss-Seidel sweep before and one backward after: a symmetric cycle, as CG
    #   needs, at half the smoothing work of symmetric sweeps;
    # - a sparse LU on the small coarsest level beats the dense pseudo-inverse.
    hierarchy = pyamg.smoothed_aggregation_solver(
        matrix,
        symmetry="symmetric",
        strength=None,
        aggregate=[("predefined", {"AggOp": a}) for a in grid_aggregates(cells, COARSEST_UNKNOWNS)],
        smooth=None,
        improve_candidates=None,
        coarse_solver="splu",
        presmoother=("gauss_seidel", {"sweep": "forward"}),
        postsmoother=("gauss_seidel", {"sweep": "backward"}),
    )
    # pyamg keeps coarse levels as BSR with 1x1 blocks, where its Gauss-Seidel and the
    # transfers run at half the speed of CSR (V-cycle 0.23 s -> 0.16 s at 256^3).
    for level in hierarchy.levels:
        level.A = sp.csr_matrix(level.A)
        if hasattr(level, "P"):
            level.P, level.R = sp.csr_matrix(level.P), sp.csr_matrix(level.R)
    residuals = _ResidualProgress(tolerance, progress) if progress else None
    return hierarchy.solve(rhs, tol=tolerance, accel="cg", cycle="W", maxiter=MAX_CG_ITERATIONS, residuals=residuals)


def heat(
    solid: np.ndarray,
    seeds: np.ndarray,
    n_bones: int,
    tolerance: float,
    progress: Callable[[float], None] | None = None,
) -> tuple[np.ndarray, sp.csr_matrix]:
    """Steady heat of every bone at every solid voxel.

    Parameters
    ----------
    solid : (X, Y, Z) bool
    seeds : (X, Y, Z) int32
        Bone of each filament voxel, -1 elsewhere; bones are 0..n_bones-1.
    n_bones : int
    tolerance : float
        Relative residual of the linear solve.
    progress : called with the fraction of the solve done, as it goes

    Returns
    -------
    index : (X, Y, Z) int32
        Row of each solid voxel in `fields`, -1 outside the solid.
    fields : (N, n_bones) csr float64
        Heat in [0, 1]; rows of voxels that no filament reaches are empty.
    """
    index = np.full(solid.shape, -1, dtype=np.int32)
    index[solid] = np.arange(int(solid.sum()))
    table = neighbour_table(index)
    adjacency = _adjacency(table)
    bone_of = np.full(len(table), -1, dtype=np.int64)
    seed_rows = index[seeds >= 0]
    bone_of[seed_rows] = seeds[seeds >= 0]
    owner = nearest_bone(adjacency, seed_rows, bone_of[seed_rows])
    near = neighbourhoods(table, owner, n_bones)
    matrix, rhs, voxel, bone = block_system(table, bone_of, owner, near)
    cells = np.column_stack([bone, *np.unravel_index(np.flatnonzero(solid)[voxel], solid.shape)])
    values = solve(matrix, rhs, cells, tolerance, progress) if len(voxel) else voxel

    fixed = seed_rows
    rows = np.concatenate([voxel, fixed])
    cols = np.concatenate([bone, bone_of[fixed]])
    data = np.concatenate([np.clip(values, 0, 1), np.ones(len(fixed))])
    fields = sp.csr_matrix((data, (rows, cols)), shape=(len(table), n_bones))
    fields.eliminate_zeros()
    return index, fields
