"""The heat solve: steady-state diffusion through the solid, one field per bone.

Each bone's field is harmonic in the solid (insulated at the outer surface), 1 on its own
filament and 0 on every other bone's, so the fields of a body sum to 1 and a short head bone
is not swamped by a long spine: the value at a point is the chance that a random walk from it
reaches that bone first.

A bone's heat is small beyond the bones around it, so each field is solved only on its
neighbourhood: the geodesic Voronoi cell of its filament plus the cells that touch it, and where
those are far bigger than its own cell (a tank's track link beside the hull), only the part of
them near its own. Beyond that cut the field is taken to fall linearly to 0 on the way to the
filament that owns the voxel across it, rather than to be 0 there at once. All neighbourhoods
go into one block-diagonal system, solved once by conjugate gradients preconditioned with a
multigrid over the grid's own 2x2x2 blocks.
"""

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

COARSEST_UNKNOWNS = 500
"""The hierarchy stops coarsening at this many unknowns, solved by sparse LU."""
MAX_CG_ITERATIONS = 200
"""Cap on preconditioned CG iterations (multigrid usually needs under 20)."""
CUT_FALL = 0.5
"""Beyond a field's neighbourhood the field falls linearly to 0 over this share of the way to the
filament that owns the voxel across the cut. `bench.quality` at 128 (zoo / shared random-pose
ratio to nearest bone): held at 0 at the cut, 0.496 / 0.588; 1, 0.483 / 0.594; 0.5, 0.484 / 0.586.
A harmonic field falls faster than linearly away from its bone."""
FAR_NEIGHBOURHOOD_RATIO = 16
REACH_PER_CELL_SIZE = 3.0
"""A field whose neighbourhood holds more than FAR_NEIGHBOURHOOD_RATIO times the voxels of its own
cell reaches into the cells beside it only REACH_PER_CELL_SIZE times the cube root of its cell's
voxels (face steps from its cell): a tank's 44 track links each took the whole hull, 27 unknowns
per solid voxel, while their heat 20 steps into the hull was below 0.03. The shared characters'
fields keep 99-100% of their unknowns, the tanks' 30-40%."""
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


def voxel_index(solid: np.ndarray) -> np.ndarray:
    """(X, Y, Z) int32: the row of each solid voxel, in C order, -1 outside."""
    index = np.full(solid.shape, -1, dtype=np.int32)  # int32: a 512^3 grid would take 1 GiB in int64
    index[solid] = np.arange(int(solid.sum()))
    return index


def _csr_from_table(neighbours: np.ndarray, values: np.ndarray, n_columns: int, first_column: int = 0) -> sp.csr_matrix:
    """(n, n_columns) csr from an (n, k) neighbour table (-1: no neighbour) and its (n, k) values,
    built row by row (no detour through COO); column c of the matrix is neighbour c + first_column."""
    inside = neighbours >= 0
    indptr = np.concatenate([[0], np.cumsum(_row_counts(inside), dtype=np.int64)])
    columns = neighbours[inside] - first_column
    return sp.csr_matrix((values[inside], columns, indptr), shape=(len(neighbours), n_columns))


def nearest_bone(table: np.ndarray, seed_rows: np.ndarray, seed_bone: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic Voronoi partition of the voxels by the bone whose filament is nearest, breadth first
    over the face neighbours, a layer at a time (half the time of scipy's Dijkstra with its
    adjacency matrix built for it, and no matrix: 43 against 78 ms for the zoo's studio character at
    128). A voxel as near to two filaments takes the bone of one of them.

    Parameters
    ----------
    table : (N, 6) int32, from `neighbour_table`
    seed_rows : (S,) int64
    seed_bone : (S,) int64

    Returns
    -------
    owner : (N,) int64, owning bone, -1 for voxels no filament reaches (islands)
    steps : (N,) float64, face steps to the nearest filament (0 on one, inf on islands)
    """
    owner = np.full(len(table) + 1, -1, dtype=np.int64)  # the extra slot answers the table's -1
    owner[seed_rows] = seed_bone
    steps = np.full(len(table), np.inf)
    steps[seed_rows] = 0
    slot = np.zeros(len(table) + 1, dtype=np.int32)
    frontier, layer = np.asarray(seed_rows), 0
    while len(frontier):
        layer += 1
        step = np.take(table, frontier, axis=0).ravel()
        source = np.repeat(frontier, table.shape[1])
        open_ = (step >= 0) & (owner[step] < 0)
        step, source = step[open_], source[open_]
        first = _first_of_each(step, slot)
        frontier = step[first]
        owner[frontier] = owner[source[first]]
        steps[frontier] = layer
    return owner[:-1], steps


def _first_of_each(rows: np.ndarray, slot: np.ndarray) -> np.ndarray:
    """(R,) bool: True at one position of each distinct row in `rows`, without a sort: of a row's
    positions, the one whose write stays reads itself back. `slot` is (N + 1,) int32 scratch."""
    position = np.arange(len(rows), dtype=np.int32)
    slot[rows] = position
    return slot[rows] == position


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
    padded = np.append(owner, -1)  # the table's -1 reads the appended -1
    owned = owner >= 0
    for column in range(3, 6):  # the +z, +y, +x columns hold every face once
        b = padded[table[:, column]]
        keep = owned & (b >= 0) & (owner != b)
        near[owner[keep], b[keep]] = True
        near[b[keep], owner[keep]] = True
    return near


def _row_counts(mask: np.ndarray) -> np.ndarray:
    """(n,) uint8: True entries per row of an (n, k <= 255) bool array, as a product of its bytes
    (4x faster than summing along the rows)."""
    return mask.view(np.uint8) @ np.ones(mask.shape[1], dtype=np.uint8)


@dataclass(frozen=True)
class GridOperator:
    """A symmetric positive definite operator that couples each voxel of a field only with the
    face neighbours in the same field: a 7-point stencil on irregular regions of the grid. The
    stencil survives coarsening (two aggregates of 2x2x2 voxels touch only through a face), so
    every level of the multigrid is one of these.

    Attributes
    ----------
    neighbours : (U, 6) int32
        Unknown of the -x, -y, -z, +z, +y, +x neighbour, -1 where none is in the field.
    couplings : (U, 6) float, 0 where there is no neighbour
    diagonal : (U,) float, positive
    cells : (U, 4) int32, field and x, y, z voxel of each unknown
    """

    neighbours: np.ndarray
    couplings: np.ndarray
    diagonal: np.ndarray
    cells: np.ndarray

    @cached_property
    def colour(self) -> np.ndarray:
        """(U,) int32: 0 for a red unknown (even x + y + z), 1 for a black one; kept, as the
        solve and each level ask for it."""
        return (self.cells[:, 1:] @ np.ones(3, dtype=self.cells.dtype)) & 1

    def to_csr(self) -> sp.csr_matrix:
        """(U, U) csr of the operator."""
        off = _csr_from_table(self.neighbours, self.couplings, len(self.diagonal))
        return (off + sp.diags(self.diagonal)).tocsr()

    def permuted(self, order: np.ndarray) -> "GridOperator":
        """The same operator with unknown `order[i]` renumbered i."""
        position = np.full(len(order) + 1, -1, dtype=np.int32)  # the extra slot answers -1
        position[order] = np.arange(len(order))
        return GridOperator(
            position[self.neighbours[order]], self.couplings[order], self.diagonal[order], self.cells[order]
        )

    def coarsened(self) -> tuple[np.ndarray, "GridOperator"]:
        """Galerkin coarse operator (P^T A P) over aggregates of one field's voxels in one 2x2x2
        block, numbered with the red ones (even x + y + z) first.

        Returns
        -------
        parent : (U,) int32, aggregate of each unknown
        coarse : GridOperator of the aggregates
        """
        # Column by column, contiguous (every pass below reads them), and gathers by np.take: the
        # studio character's first coarsening 132 -> 113 ms against shifting the (U, 4) cells at
        # once, transposing them and indexing strided columns.
        fine = [np.ascontiguousarray(self.cells[:, axis]) for axis in range(1, 4)]
        columns = [self.cells[:, 0].copy()] + [column >> 1 for column in fine]  # field and halved x, y, z
        extents = [int(column.max()) + 1 for column in columns]
        # int32 keys where they fit (at 256^3 they do): half the memory, and argsort twice as fast
        key_dtype = np.int32 if 2 * math.prod(extents) <= np.iinfo(np.int32).max else np.int64
        key = ((columns[1] + columns[2] + columns[3]) & 1).astype(key_dtype)  # red aggregates sort first
        for column, extent in zip(columns, extents, strict=True):
            key *= extent
            key += column
        order = np.argsort(key, kind="stable")  # timsort: the unknowns come in runs of rising keys (1.7x faster)
        sorted_key = np.take(key, order)
        new_block = np.empty(len(key), dtype=bool)
        new_block[0] = True
        np.not_equal(sorted_key[1:], sorted_key[:-1], out=new_block[1:])
        parent = np.empty(len(key), dtype=np.int32)
        parent[order] = np.cumsum(new_block, dtype=np.int32) - 1
        first = order[new_block]
        n = len(first)
        neighbours = np.full((n, 6), -1, dtype=np.int32)
        couplings = np.zeros((n, 6), dtype=self.couplings.dtype)
        for k in range(3, 6):  # each face once, from its -x, -y or -z side: the operator is symmetric
            # Only an unknown at an odd coordinate along the face's axis (z for k = 3, y, x) has its
            # neighbour on that side in the next block: the others' lies in their own aggregate.
            across = self.neighbours[:, k]
            crossing = np.flatnonzero((fine[5 - k] & 1).astype(bool) & (across >= 0))
            below = np.take(parent, crossing)
            neighbours[below, k] = np.take(parent, np.take(across, crossing))  # one aggregate lies across each face
            couplings[:, k] = np.bincount(below, weights=np.take(self.couplings[:, k], crossing), minlength=n)
            # The other side's coupling is the same face seen from across: mirror it on the coarse level.
            here = np.flatnonzero(neighbours[:, k] >= 0)
            neighbours[neighbours[here, k], 5 - k] = here
            couplings[neighbours[here, k], 5 - k] = couplings[here, k]
        # P^T A P sums A's row sums over each aggregate (each row of P holds one 1), so the
        # diagonal is what the aggregate's row sum leaves after its couplings.
        # einsum: twice as fast as a sum along the rows, and unlike a BLAS product it wakes no
        # OpenBLAS threads, whose spinning slowed the CG after it by 20% on 2 busy cores
        row_sums = self.diagonal + np.einsum("ij->i", self.couplings)
        diagonal = np.bincount(parent, weights=row_sums, minlength=n) - couplings.sum(axis=1, dtype=np.float64)
        diagonal = diagonal.astype(self.diagonal.dtype)
        coarse_cells = np.stack([np.take(column, first) for column in columns], axis=1)
        return parent, GridOperator(neighbours, couplings, diagonal, coarse_cells)


def block_system(
    table: np.ndarray,
    coordinates: np.ndarray,
    bone_of: np.ndarray,
    owner: np.ndarray,
    steps: np.ndarray,
    near: np.ndarray,
) -> tuple[GridOperator, np.ndarray, np.ndarray]:
    """One bone's field per block: the graph Laplacian on the bone's free neighbourhood.

    Other bones' filaments hold the field at 0 and the bone's own at 1 (the right-hand side). A
    solid neighbour outside the neighbourhood, `steps` s from its own filament, is taken to hold
    d / (d + 1) of the voxel's value, d = CUT_FALL * s, as if the field fell linearly to 0 on
    the way there: its face adds 1 / (d + 1) to the voxel's degree, where a filament (s = 0)
    adds 1. Held at 0 instead, as the neighbourhood's edge once was, the fields lost most of
    their heat at the cut (under half of it reached 51% of a big-headed skull's vertices, 8%
    now), and a head lost its cap to the ear chains on it. Unknowns run red voxels (even
    x + y + z) first, as the multigrid's sweeps want them, then bone by bone, then in voxel order.

    Parameters
    ----------
    table : (N, 6) int32, from `neighbour_table`
    coordinates : (N, 3) int32, voxel of each solid row
    bone_of : (N,) int64, bone of each filament voxel, -1 elsewhere
    owner, steps : (N,) int64 and (N,) float64, from `nearest_bone`
    near : (B, B) bool, from `neighbourhoods`

    Returns
    -------
    operator : GridOperator of U unknowns, SOLVE_DTYPE; its cells' field is the bone
    rhs : (U,) SOLVE_DTYPE
    voxel : (U,) int64, the solid row of each unknown
    """
    by_owner = np.argsort(owner, kind="stable")
    cell_starts = np.searchsorted(owner[by_owner], np.arange(near.shape[0] + 1))
    red = coordinates.sum(axis=1) % 2 == 0
    bones = np.unique(bone_of[bone_of >= 0])
    free_of_bone = []
    for bone in bones:
        cells = np.flatnonzero(near[bone])
        # Each cell's rows come sorted (a stable argsort): timsort merges the runs (1.7x faster).
        region = np.sort(np.concatenate([by_owner[cell_starts[c] : cell_starts[c + 1]] for c in cells]), kind="stable")
        own = by_owner[cell_starts[bone] : cell_starts[bone + 1]]
        if len(region) > FAR_NEIGHBOURHOOD_RATIO * len(own):
            region = region[_within_steps(table, own, region, REACH_PER_CELL_SIZE * len(own) ** (1 / 3))]
        free = region[bone_of[region] < 0]
        free_of_bone.append((free[red[free]], free[~red[free]]))
    # Every red unknown before every black one, as the multigrid's sweeps want them.
    voxel = np.concatenate([f[colour] for colour in (0, 1) for f in free_of_bone])
    bone = np.concatenate(
        [
            np.full(len(f[colour]), b, dtype=np.int32)
            for colour in (0, 1)
            for b, f in zip(bones, free_of_bone, strict=True)
        ]
    )
    neighbours = np.empty((len(voxel), table.shape[1]), dtype=np.int32)
    rhs = np.zeros(len(voxel), dtype=SOLVE_DTYPE)
    local = np.full(len(table) + 1, -1, dtype=np.int32)  # the extra slot answers the table's -1
    starts = np.cumsum([0] + [len(f[colour]) for colour in (0, 1) for f in free_of_bone])
    seed_rows = np.flatnonzero(bone_of >= 0)
    for i, (b, (red_free, black_free)) in enumerate(zip(bones, free_of_bone, strict=True)):
        red_span = slice(starts[i], starts[i + 1])
        black_span = slice(starts[len(bones) + i], starts[len(bones) + i + 1])
        local[red_free] = np.arange(red_span.start, red_span.stop)
        local[black_free] = np.arange(black_span.start, black_span.stop)
        # np.take, here and below: three to four times faster than fancy indexing for these gathers
        np.take(local, np.take(table, red_free, axis=0), out=neighbours[red_span])
        np.take(local, np.take(table, black_free, axis=0), out=neighbours[black_span])
        # The bone's own filament voxels feed each free face neighbour one unit of heat.
        touched = local[table[seed_rows[bone_of[seed_rows] == b]]]
        np.add.at(rhs, touched[touched >= 0], 1)
        local[red_free] = -1
        local[black_free] = -1
    in_field = neighbours >= 0
    degree = _row_counts(in_field).astype(SOLVE_DTYPE)
    solid_degree = _row_counts(table >= 0)
    # Only unknowns with a face out of their field's free voxels (to a filament or across the
    # cut) need their faces' steps: 7% of the studio character's million, 9% of the Soldier's.
    edge = np.flatnonzero(degree < np.take(solid_degree, voxel))
    across = np.take(table, np.take(voxel, edge), axis=0)
    leak = np.where((across >= 0) & ~in_field[edge], 1 / (1 + CUT_FALL * np.take(steps, across)), 0)
    degree[edge] += leak.sum(axis=1, dtype=SOLVE_DTYPE)
    couplings = in_field.astype(SOLVE_DTYPE)
    np.negative(couplings, out=couplings)  # a third of the time np.where takes
    voxel_cells = np.empty((len(table), 4), dtype=np.int32)
    voxel_cells[:, 1:] = coordinates
    cells = np.take(voxel_cells, voxel, axis=0)
    cells[:, 0] = bone
    operator = GridOperator(neighbours=neighbours, couplings=couplings, diagonal=degree, cells=cells)
    return operator, rhs, voxel


def _within_steps(table: np.ndarray, start: np.ndarray, region: np.ndarray, reach: float) -> np.ndarray:
    """(R,) bool: which of the `region` rows lie at most `reach` face steps from the `start` rows,
    on paths through the region (breadth first, a layer at a time).

    Parameters
    ----------
    table : (N, 6) int32, from `neighbour_table`
    start : (S,) int64 rows, within the region
    region : (R,) int64 rows
    reach : float
    """
    inside = np.zeros(len(table) + 1, dtype=bool)  # the extra slot answers the table's -1, never inside
    inside[region] = True
    reached = np.zeros(len(table) + 1, dtype=bool)
    reached[start] = True
    slot = np.zeros(len(table) + 1, dtype=np.int32)  # rows are int32, as the table's
    frontier = start
    for _ in range(int(reach)):
        step = np.take(table, frontier, axis=0).ravel()
        step = step[inside[step] & ~reached[step]]
        if not len(step):
            break
        frontier = step[_first_of_each(step, slot)]
        reached[frontier] = True
    return reached[region]


class _Level:
    """One level of the multigrid, its unknowns red (even x + y + z) first: a red voxel's face
    neighbours are all black and a black one's all red, so a Gauss-Seidel sweep is two
    half-size products, each colour from the other's latest values.

    The couplings are stored scaled by minus the inverse diagonal, so a colour's update is
    ``x = rhs / diagonal + S @ x_other``: one product added to the scaled right-hand side, in
    place, with no division and one half-size temporary per colour.

    Attributes
    ----------
    red_rows : (R, U - R) csr, -couplings of the red unknowns to the black / red diagonal
    black_rows : (U - R, R) csr, the same for the black unknowns
    diagonal, inverse_diagonal : (U,)
    parent : (U,) int32, aggregate of each unknown on the next level, of which there are n_coarse
    """

    def __init__(self, operator: GridOperator, parent: np.ndarray, n_coarse: int) -> None:
        n, self.n_red = len(operator.diagonal), int(np.count_nonzero(operator.colour == 0))
        self.diagonal, self.inverse_diagonal = operator.diagonal, 1 / operator.diagonal
        self.red_rows = self._rows(operator, slice(0, self.n_red), self.n_red, n - self.n_red)
        self.black_rows = self._rows(operator, slice(self.n_red, n), 0, self.n_red)
        self.parent, self.n_coarse = parent, n_coarse

    def _rows(self, operator: GridOperator, rows: slice, first_column: int, n_columns: int) -> sp.csr_matrix:
        scaled = operator.couplings[rows] * self.inverse_diagonal[rows, None]
        np.negative(scaled, out=scaled)
        return _csr_from_table(operator.neighbours[rows], scaled, n_columns, first_column)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        n = self.n_red
        product = np.concatenate([self.red_rows @ x[n:], self.black_rows @ x[:n]])
        np.subtract(x, product, out=product)
        product *= self.diagonal
        return product

    def cycle_start(self, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The forward sweep from a zero start, red then black (the red update reads only zeros,
        so it is the scaled right-hand side itself), and the coarse level's share of the
        residual it leaves: none on the black unknowns, and on the red ones the diagonal times
        what the next red update would add.

        Returns
        -------
        x : (U,), after the sweep
        coarse_rhs : (n_coarse,)
        """
        n = self.n_red
        x = rhs * self.inverse_diagonal
        x[n:] += self.black_rows @ x[:n]
        red = self.red_rows @ x[n:]
        red *= self.diagonal[:n]
        coarse_rhs = np.bincount(self.parent[:n], weights=red, minlength=self.n_coarse).astype(rhs.dtype)
        return x, coarse_rhs

    def backward_sweep(self, x: np.ndarray, rhs: np.ndarray) -> None:
        """Black then red, in place, as the forward sweep in reverse (so the cycle is symmetric).
        The scaled right-hand side is formed again, half by half, rather than held through the
        coarse correction: one vector less at the peak."""
        n, inverse = self.n_red, self.inverse_diagonal
        product = self.black_rows @ x[:n]
        np.multiply(rhs[n:], inverse[n:], out=x[n:])
        x[n:] += product
        product = self.red_rows @ x[n:]
        np.multiply(rhs[:n], inverse[:n], out=x[:n])
        x[:n] += product


class _Multigrid:
    """Geometric multigrid on a GridOperator: aggregates of 2x2x2 voxels, one forward red-black
    Gauss-Seidel sweep before the coarse correction and one backward after (a symmetric cycle,
    as CG needs), W-cycles, sparse LU on the coarsest level."""

    def __init__(self, operator: GridOperator) -> None:
        self.levels: list[_Level] = []
        while len(operator.diagonal) > COARSEST_UNKNOWNS:
            parent, coarse = operator.coarsened()
            if len(coarse.diagonal) == len(operator.diagonal):  # no block holds two unknowns of a field
                break
            self.levels.append(_Level(operator, parent, len(coarse.diagonal)))
            operator = coarse
        self.coarsest = splu(operator.to_csr().tocsc().astype(np.float64))

    def cycle(self, rhs: np.ndarray, depth: int = 0) -> np.ndarray:
        """Approximate solution of level `depth`'s system from a zero start (a W-cycle)."""
        if depth == len(self.levels):
            return self.coarsest.solve(rhs.astype(np.float64)).astype(rhs.dtype)
        level = self.levels[depth]
        x, coarse_rhs = level.cycle_start(rhs)
        correction = self.cycle(coarse_rhs, depth + 1)
        if depth + 1 < len(self.levels):  # a second pass on what the first left of the coarse residual
            correction += self.cycle(coarse_rhs - self.levels[depth + 1].matvec(correction), depth + 1)
        x += correction[level.parent]
        level.backward_sweep(x, rhs)
        return x


def _progress_share(first: float, norm: float, tolerance: float) -> float:
    """Share of the way, in orders of magnitude, from the first residual to the tolerance."""
    return min(1.0, math.log(norm / first) / math.log(tolerance)) if first > 0 and norm > 0 else 0.0


def solve(
    operator: GridOperator, rhs: np.ndarray, tolerance: float, progress: Callable[[float], None] | None = None
) -> np.ndarray:
    """Solve the SPD system by CG preconditioned with the grid multigrid (exactly, by its coarsest
    level's LU, when it has no level above that).

    Parameters
    ----------
    operator : GridOperator of U unknowns
    rhs : (U,) float
    tolerance : float, residual relative to the rhs
    progress : called with the fraction of the solve done, after each CG iteration

    Returns
    -------
    (U,), the dtype of rhs
    """
    # A sparse direct solve of a few thousand unknowns, once thought cheaper, took 0.62 s where
    # this took 0.027 s (a 1 x 1 x 4 box at resolution 48, 8,000 voxels): LU of a 3D grid fills in.
    # Measured on Soldier against pyamg's smoothed aggregation solver with plain aggregation
    # (19 CG iterations at 256^3, 4.0 s of CPU with its setup): the grid's own 2x2x2 aggregates
    # interpolate a smooth field better than pyamg's stars, red-black sweeps smooth better than
    # lexicographic ones and the hierarchy is built by bincounts, not sparse products. V-cycles
    # took 13 iterations at 256^3 and 21 at 512^3 (2.5 and 37 s of CPU), W-cycles 8 and 10 (2.1
    # and 26 s): each level holds a seventh of the one above, so a second visit is cheap.
    # Smoothing the prolongation took 4 iterations but 9.6 s of setup at 256^3; over-correcting
    # the coarse level no fewer iterations.
    colour = operator.colour
    in_order = bool(np.all(colour[:-1] <= colour[1:]))  # block_system numbers them red first
    red_first = np.arange(len(rhs)) if in_order else np.argsort(colour, kind="stable")
    multigrid = _Multigrid(operator if in_order else operator.permuted(red_first))
    b = rhs[red_first]
    # With no level above the coarsest (coarsening stalled at once) its direct solve is exact.
    x = _conjugate_gradients(multigrid, b, tolerance, progress) if multigrid.levels else multigrid.cycle(b)
    out = np.empty_like(x)
    out[red_first] = x
    return out


def _conjugate_gradients(
    multigrid: _Multigrid, b: np.ndarray, tolerance: float, progress: Callable[[float], None] | None
) -> np.ndarray:
    """CG on the finest level's system, preconditioned by one multigrid cycle per iteration."""
    fine = multigrid.levels[0]
    x, r = np.zeros_like(b), b.copy()
    z = multigrid.cycle(r)
    direction, rz = z.copy(), float(r @ z)
    target, first = tolerance * float(np.linalg.norm(b)), float(np.linalg.norm(r))
    for _ in range(MAX_CG_ITERATIONS):
        product = fine.matvec(direction)
        step = rz / float(direction @ product)
        x += step * direction
        r -= step * product
        norm = float(np.linalg.norm(r))
        if progress:
            progress(_progress_share(first, norm, tolerance))
        if norm <= target:
            break
        z = multigrid.cycle(r)
        rz, previous = float(r @ z), rz
        direction *= rz / previous
        direction += z
    return x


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
    index = voxel_index(solid)
    table = neighbour_table(index)
    bone_of = np.full(len(table), -1, dtype=np.int64)
    seed_rows = index[seeds >= 0]
    bone_of[seed_rows] = seeds[seeds >= 0]
    owner, steps = nearest_bone(table, seed_rows, bone_of[seed_rows])
    near = neighbourhoods(table, owner, n_bones)
    operator, rhs, voxel = block_system(table, np.argwhere(solid).astype(np.int32), bone_of, owner, steps, near)
    bone = operator.cells[:, 0]
    values = solve(operator, rhs, tolerance, progress) if len(voxel) else rhs

    fixed = seed_rows
    rows = np.concatenate([voxel, fixed])
    cols = np.concatenate([bone, bone_of[fixed]])
    data = np.concatenate([np.clip(values, 0, 1), np.ones(len(fixed))])
    fields = sp.csr_matrix((data, (rows, cols)), shape=(len(table), n_bones))
    fields.eliminate_zeros()
    return index, fields
