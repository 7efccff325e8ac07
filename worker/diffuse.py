"""The heat solve: steady-state diffusion through the solid, one field per bone.

Each bone's field is harmonic in the solid (insulated at the outer surface), 1 on its own
filament and 0 on every other bone's, so the fields of a body sum to 1 and a short head bone
is not swamped by a long spine: the value at a point is the chance that a random walk from it
reaches that bone first.

A bone's heat is negligible beyond the bones around it, so each field is solved only on its
neighbourhood: the geodesic Voronoi cell of its filament plus the cells that touch it. All
neighbourhoods go into one block-diagonal system, solved once with algebraic multigrid as the
preconditioner of conjugate gradients.
"""

import math
from collections.abc import Callable

import numpy as np
import pyamg
import scipy.sparse as sp
from scipy.sparse import csgraph

DIRECT_SOLVE_MAX_UNKNOWNS = 20_000
"""Below this many unknowns a sparse direct solve is faster than building a multigrid."""
MAX_CG_ITERATIONS = 200
"""Cap on preconditioned CG iterations (multigrid usually needs under 20)."""
SOLVE_DTYPE = np.float32
"""The solve is memory-bound and its tolerance far above float32 precision: single precision
took 25% less time at 256^3 with the same residual."""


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
    rows, cols = [], []
    for axis in range(3):
        lower = [slice(None)] * 3
        upper = [slice(None)] * 3
        lower[axis], upper[axis] = slice(0, -1), slice(1, None)
        a, b = index[tuple(lower)], index[tuple(upper)]
        both = (a >= 0) & (b >= 0)
        rows.append(a[both])
        cols.append(b[both])
    r, c = np.concatenate(rows), np.concatenate(cols)
    n = len(index[solid])
    adjacency = sp.coo_matrix(
        (np.ones(2 * len(r), dtype=np.float64), (np.concatenate([r, c]), np.concatenate([c, r]))),
        shape=(n, n),
    ).tocsr()
    return index, adjacency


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


def neighbourhoods(adjacency: sp.csr_matrix, owner: np.ndarray, n_bones: int) -> np.ndarray:
    """Which bones' fields each bone's neighbourhood must hold.

    Returns
    -------
    (B, B) bool: ``near[i, j]`` when cell j is cell i or touches it.
    """
    coo = adjacency.tocoo()
    a, b = owner[coo.row], owner[coo.col]
    keep = (a >= 0) & (b >= 0)
    near = np.eye(n_bones, dtype=bool)
    near[a[keep], b[keep]] = True
    return near


def block_diagonal(blocks: list[sp.csr_matrix]) -> sp.csr_matrix:
    """Stack square CSR blocks on the diagonal without scipy's detour through COO (1.4 s at 256^3)."""
    starts = np.cumsum([0] + [b.shape[0] for b in blocks])
    nnz = np.cumsum([0] + [b.nnz for b in blocks])
    index_dtype = np.int32 if nnz[-1] < 2**31 else np.int64  # int64 indices would double the largest arrays
    indptr = np.concatenate([[0]] + [(b.indptr[1:] + nnz[i]).astype(index_dtype) for i, b in enumerate(blocks)])
    indices = np.concatenate([b.indices.astype(index_dtype) + index_dtype(starts[i]) for i, b in enumerate(blocks)])
    data = np.concatenate([b.data for b in blocks])
    return sp.csr_matrix((data, indices, indptr), shape=(starts[-1], starts[-1]))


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


def solve(
    matrix: sp.csr_matrix, rhs: np.ndarray, tolerance: float, progress: Callable[[float], None] | None = None
) -> np.ndarray:
    """Solve the SPD system: direct when small, else CG preconditioned by smoothed aggregation.

    Parameters
    ----------
    matrix : (U, U) csr, symmetric positive definite
    rhs : (U,) float
    tolerance : float, relative residual
    progress : called with the fraction of the solve done, after each CG iteration

    Returns
    -------
    (U,), the dtype of rhs
    """
    if matrix.shape[0] <= DIRECT_SOLVE_MAX_UNKNOWNS:
        return sp.linalg.spsolve(matrix.tocsc(), rhs)
    # Measured on Soldier at 256^3 (2M unknowns), each choice against pyamg's defaults:
    # - plain aggregation (no prolongation smoothing): 19 CG iterations against 6, but 0.5 s of
    #   setup against 8 s;
    # - no strength filter: every coupling of a voxel Laplacian is equally strong, so the
    #   filter keeps them all and only costs time (1.3 s);
    # - one forward Gauss-Seidel sweep before and one backward after: a symmetric V-cycle, as CG
    #   needs, at half the smoothing work of symmetric sweeps;
    # - a sparse LU on the small coarsest level beats the dense pseudo-inverse.
    hierarchy = pyamg.smoothed_aggregation_solver(
        matrix,
        symmetry="symmetric",
        strength=None,
        smooth=None,
        improve_candidates=None,
        max_coarse=500,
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
    return hierarchy.solve(rhs, tol=tolerance, accel="cg", maxiter=MAX_CG_ITERATIONS, residuals=residuals)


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
    index, adjacency = voxel_graph(solid)
    n = adjacency.shape[0]
    bone_of = np.full(n, -1, dtype=np.int64)
    seed_rows = index[seeds >= 0]
    bone_of[seed_rows] = seeds[seeds >= 0]
    owner = nearest_bone(adjacency, seed_rows, bone_of[seed_rows])
    near = neighbourhoods(adjacency, owner, n_bones)
    # Solid neighbours outside a field's neighbourhood count in the degree: held at 0 there.
    laplacian = (sp.diags(np.diff(adjacency.indptr).astype(SOLVE_DTYPE)) - adjacency.astype(SOLVE_DTYPE)).tocsr()

    blocks, rhs, unknown_voxel, unknown_bone = [], [], [], []
    for bone in np.unique(bone_of[seed_rows]):
        region = np.isin(owner, np.flatnonzero(near[bone]))
        free = np.flatnonzero(region & (bone_of < 0))
        rows = laplacian[free]
        blocks.append(rows[:, free])
        rhs.append(-(rows @ (bone_of == bone).astype(SOLVE_DTYPE)))
        unknown_voxel.append(free)
        unknown_bone.append(np.full(len(free), bone))
    voxel, bone = np.concatenate(unknown_voxel), np.concatenate(unknown_bone)
    values = solve(block_diagonal(blocks), np.concatenate(rhs), tolerance, progress) if len(voxel) else voxel

    fixed = seed_rows
    rows = np.concatenate([voxel, fixed])
    cols = np.concatenate([bone, bone_of[fixed]])
    data = np.concatenate([np.clip(values, 0, 1), np.ones(len(fixed))])
    fields = sp.csr_matrix((data, (rows, cols)), shape=(n, n_bones))
    fields.eliminate_zeros()
    return index, fields
