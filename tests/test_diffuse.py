import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse import csgraph

from worker import diffuse


def _voxel_graph(solid: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
    """The solid's row numbers and (N, N) adjacency of face neighbours, for scipy's graph searches."""
    index = diffuse.voxel_index(solid)
    table = diffuse.neighbour_table(index)
    return index, diffuse._csr_from_table(table, np.broadcast_to(1.0, table.shape), len(table))


def _box_with_two_bones(n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    solid = np.zeros((n, 8, 8), dtype=bool)
    solid[1:-1, 1:-1, 1:-1] = True
    seeds = np.full(solid.shape, -1)
    seeds[2:6, 4, 4] = 0
    seeds[n - 6 : n - 2, 4, 4] = 1
    return solid, seeds


def test_fields_are_a_partition_of_unity_and_decay_away_from_each_bone():
    solid, seeds = _box_with_two_bones()
    index, fields = diffuse.heat(solid, seeds, 2, 1e-8)
    dense = fields.toarray()
    assert np.allclose(dense.sum(axis=1), 1, atol=1e-6)
    between = dense[index[5:-5, 4, 4]]
    assert between[0, 0] == 1 and between[-1, 1] == 1
    assert np.all(np.diff(between[:, 0]) < 0)


def test_unreached_island_gets_no_heat():
    solid, seeds = _box_with_two_bones()
    solid[:, :, 0] = False
    island = np.zeros_like(solid)
    island[5, 2, 0] = True
    solid |= island
    solid[5, 2, 1] = False
    index, fields = diffuse.heat(solid, seeds, 2, 1e-8)
    assert fields[index[5, 2, 0]].nnz == 0


def _grid_operator(solid: np.ndarray, field: int, shift: float) -> diffuse.GridOperator:
    """The graph Laplacian of a solid plus `shift` on the diagonal, as one field."""
    index = np.full(solid.shape, -1, dtype=np.int32)
    index[solid] = np.arange(solid.sum())
    table = diffuse.neighbour_table(index)
    return diffuse.GridOperator(
        neighbours=table,
        couplings=np.where(table >= 0, -1.0, 0.0),
        diagonal=(table >= 0).sum(axis=1) + shift,
        cells=np.column_stack([np.full(len(table), field), np.argwhere(solid)]).astype(np.int32),
    )


def _stacked(operators: list[diffuse.GridOperator]) -> diffuse.GridOperator:
    offsets = np.cumsum([0] + [len(o.diagonal) for o in operators])
    return diffuse.GridOperator(
        neighbours=np.concatenate(
            [np.where(o.neighbours >= 0, o.neighbours + f, -1) for o, f in zip(operators, offsets[:-1], strict=True)]
        ),
        couplings=np.concatenate([o.couplings for o in operators]),
        diagonal=np.concatenate([o.diagonal for o in operators]),
        cells=np.concatenate([o.cells for o in operators]),
    )


def test_multigrid_matches_a_direct_solve():
    """Two fields on overlapping voxels, as the heat solve stacks them: the grid hierarchy must
    keep their unknowns apart."""
    rng = np.random.default_rng(3)
    solids = [rng.random((30, 30, 30)) < 0.9, rng.random((30, 30, 30)) < 0.8]
    operator = _stacked([_grid_operator(s, f, 1e-2) for f, s in enumerate(solids)])
    rhs = rng.random(len(operator.diagonal))
    assert len(rhs) > 20 * diffuse.COARSEST_UNKNOWNS, "must exercise the multigrid's levels"
    expected = spla.spsolve(operator.to_csr().tocsc(), rhs)
    got = diffuse.solve(operator, rhs, 1e-8)
    assert np.allclose(got, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())


@pytest.mark.parametrize("far", [0, 1 << 28], ids=["int32 keys", "int64 keys"])
def test_coarsening_is_galerkin_over_2x2x2_blocks_of_one_field(far: int):
    """`far` moves the second field's voxels along x, so that aggregate keys outgrow int32."""
    rng = np.random.default_rng(5)
    solids = [rng.random((9, 8, 7)) < 0.7, rng.random((9, 8, 7)) < 0.6]
    fine = _stacked([_grid_operator(s, f, 0.5) for f, s in enumerate(solids)])
    fine.cells[fine.cells[:, 0] == 1, 1] += far  # an even shift keeps every voxel's colour and block
    parent, coarse = fine.coarsened()
    n = len(coarse.diagonal)
    prolongation = sp.csr_matrix((np.ones(len(parent)), (np.arange(len(parent)), parent)), shape=(len(parent), n))
    galerkin = (prolongation.T @ fine.to_csr() @ prolongation).toarray()
    assert np.allclose(coarse.to_csr().toarray(), galerkin)
    block = np.column_stack([fine.cells[:, 0], fine.cells[:, 1:] // 2])
    assert np.array_equal(coarse.cells[parent], block), "each aggregate is one field's 2x2x2 block"
    assert len(np.unique(block, axis=0)) == n
    colour = coarse.cells[:, 1:].sum(axis=1) % 2
    assert np.all(np.diff(colour) >= 0), "red aggregates first"


def test_each_voxel_goes_to_a_nearest_filament_through_the_solid():
    """The breadth-first partition against scipy's shortest paths from each bone's filament: the
    steps are the nearest filament's, the owner one of the bones that near (a tie takes either),
    and an island no filament reaches has no owner."""
    rng = np.random.default_rng(3)
    solid = rng.random((30, 14, 12)) < 0.7
    solid[:, 7, :] = False  # two halves, only the lower one seeded: the upper is an island
    seeds = np.where(solid & (rng.random(solid.shape) < 0.01), rng.integers(0, 5, solid.shape), -1)
    seeds[:, 8:, :] = -1
    index, adjacency = _voxel_graph(solid)
    owner, steps = diffuse.nearest_bone(diffuse.neighbour_table(index), index[seeds >= 0], seeds[seeds >= 0])
    by_bone = np.stack(
        [csgraph.dijkstra(adjacency, indices=index[seeds == bone], min_only=True, unweighted=True) for bone in range(5)]
    )
    assert np.array_equal(steps, by_bone.min(axis=0))
    reached = np.isfinite(steps)
    assert (~reached).sum() > 100 and np.all(owner[~reached] == -1)
    assert np.array_equal(by_bone[owner[reached], np.flatnonzero(reached)], steps[reached])


def _slow_block_system(solid, seeds, n_bones):
    """The heat system by scipy slicing of the solid's adjacency, one bone at a time, with each
    face out of a field's free voxels weighted 1 / (CUT_FALL * steps + 1), the steps by a
    shortest-path search of its own."""
    index, adjacency = _voxel_graph(solid)
    bone_of = np.full(adjacency.shape[0], -1, dtype=np.int64)
    seed_rows = index[seeds >= 0]
    bone_of[seed_rows] = seeds[seeds >= 0]
    owner, _ = diffuse.nearest_bone(diffuse.neighbour_table(index), seed_rows, bone_of[seed_rows])
    steps = csgraph.shortest_path(adjacency, indices=seed_rows, unweighted=True).min(axis=0)
    near = diffuse.neighbourhoods(diffuse.neighbour_table(index), owner, n_bones)
    coo = adjacency.tocoo()
    touching = np.eye(n_bones, dtype=bool)
    a, b = owner[coo.row], owner[coo.col]
    touching[a[(a >= 0) & (b >= 0)], b[(a >= 0) & (b >= 0)]] = True
    assert np.array_equal(near, touching)
    blocks, rhs, voxels, bones = [], [], [], []
    for bone in np.unique(bone_of[seed_rows]):
        in_field = np.isin(owner, np.flatnonzero(near[bone])) & (bone_of < 0)
        free = np.flatnonzero(in_field)
        rows = adjacency[free]
        degree = rows @ np.where(in_field, 1, 1 / (1 + diffuse.CUT_FALL * steps))
        blocks.append(sp.diags(degree) - rows[:, free])
        rhs.append(rows @ (bone_of == bone).astype(float))
        voxels.append(free)
        bones.append(np.full(len(free), bone))
    return sp.block_diag(blocks, format="csr"), np.concatenate(rhs), np.concatenate(voxels), np.concatenate(bones)


def test_block_system_matches_a_slow_reference():
    rng = np.random.default_rng(7)
    solid = rng.random((40, 12, 10)) < 0.85
    # Ten bones in a row along x, so that each cell touches only the next ones and fields are cut.
    bone_along_x = np.broadcast_to(np.arange(40)[:, None, None] // 4, solid.shape)
    seeds = np.where(solid & (rng.random(solid.shape) < 0.01), bone_along_x, -1)
    index = np.full(solid.shape, -1, dtype=np.int32)
    index[solid] = np.arange(solid.sum())
    table = diffuse.neighbour_table(index)
    bone_of = np.full(len(table), -1, dtype=np.int64)
    bone_of[index[seeds >= 0]] = seeds[seeds >= 0]
    owner, steps = diffuse.nearest_bone(table, index[seeds >= 0], seeds[seeds >= 0])
    near = diffuse.neighbourhoods(table, owner, 10)
    operator, rhs, voxel = diffuse.block_system(table, np.argwhere(solid).astype(np.int32), bone_of, owner, steps, near)
    matrix, expected_rhs, expected_voxel, expected_bone = _slow_block_system(solid, seeds, 10)
    assert len(np.unique(expected_bone)) > 3, "several fields"
    order = np.lexsort((voxel, operator.cells[:, 0]))  # the reference runs bone by bone
    assert np.array_equal(voxel[order], expected_voxel) and np.array_equal(operator.cells[order, 0], expected_bone)
    assert np.array_equal(operator.cells[:, 1:], np.argwhere(solid)[voxel])
    assert abs(operator.to_csr()[order][:, order] - matrix).max() < 1e-6  # single precision
    assert np.array_equal(rhs[order], expected_rhs)
    assert np.any((matrix.diagonal() % 1) > 0), "some faces cross the cut"


def test_fields_of_one_voxel_each_are_solved_directly():
    """Coarsening stalls at once when no 2x2x2 block holds two unknowns of one field."""
    n = 20_005
    rng = np.random.default_rng(9)
    operator = diffuse.GridOperator(
        neighbours=np.full((n, 6), -1, dtype=np.int32),
        couplings=np.zeros((n, 6)),
        diagonal=rng.random(n) + 1,
        cells=np.column_stack([np.arange(n), rng.integers(0, 64, (n, 3))]).astype(np.int32),
    )
    rhs = rng.random(n)
    assert np.allclose(diffuse.solve(operator, rhs, 1e-3), rhs / operator.diagonal)


def _cells(
    solid: np.ndarray, seeds: np.ndarray, n_bones: int
) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What `diffuse.heat` builds before the block system: adjacency, neighbour table, the bone of
    each filament row, the Voronoi owners and steps, and the neighbourhoods."""
    index, adjacency = _voxel_graph(solid)
    table = diffuse.neighbour_table(index)
    bone_of = np.full(len(table), -1, dtype=np.int64)
    seed_rows = index[seeds >= 0]
    bone_of[seed_rows] = seeds[seeds >= 0]
    owner, steps = diffuse.nearest_bone(table, seed_rows, bone_of[seed_rows])
    return adjacency, table, bone_of, owner, steps, diffuse.neighbourhoods(table, owner, n_bones)


def test_a_field_cut_at_its_neighbourhood_stays_near_the_exact_field():
    """Eight bones in a row along a bar: each field is solved on its own cell and the two beside
    it. Letting it fall linearly to 0 beyond the cut must beat holding it at 0 there."""
    n_bones = 8
    solid = np.zeros((50, 12, 12), dtype=bool)
    solid[1:-1, 1:-1, 1:-1] = True
    seeds = np.full(solid.shape, -1)
    for bone in range(n_bones):
        seeds[6 * bone + 3 : 6 * bone + 6, 6, 6] = bone
    adjacency, table, bone_of, owner, steps, near = _cells(solid, seeds, n_bones)
    assert near.sum(axis=1).max() == 3, "each field is cut beyond the cells beside its own"

    laplacian = (sp.diags(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency).tocsr()
    free = np.flatnonzero(bone_of < 0)
    exact = (bone_of[:, None] == np.arange(n_bones)).astype(float)
    factor = spla.splu(laplacian[free][:, free].tocsc())
    exact[free] = factor.solve(-(laplacian[free] @ exact))

    def error(steps_across: np.ndarray) -> float:
        operator, rhs, voxel = diffuse.block_system(
            table, np.argwhere(solid).astype(np.int32), bone_of, owner, steps_across, near
        )
        return float(np.abs(diffuse.solve(operator, rhs, 1e-8) - exact[voxel, operator.cells[:, 0]]).mean())

    # Steps of 0 everywhere make every face out of the field absorb, as the cut once did.
    leaky, absorbing = error(steps), error(np.zeros_like(steps))
    assert leaky < absorbing / 2, (leaky, absorbing)


def test_a_small_cell_beside_a_big_one_reaches_only_near_its_own():
    """A track link beside a tank's hull: the link's field is solved only within
    REACH_PER_CELL_SIZE * cbrt(its cell) steps of its cell, not over the whole hull, and stays
    near the field solved over all of it."""
    solid = np.zeros((122, 26, 22), dtype=bool)
    solid[1:-1, 1:21, 1:-1] = True
    solid[59:63, 21:25, 9:13] = True  # a link on the hull's side
    seeds = np.full(solid.shape, -1)
    seeds[4:118, 15, 11] = 0  # the hull's long filament
    seeds[60:62, 23, 10:12] = 1
    adjacency, table, bone_of, owner, steps, near = _cells(solid, seeds, 2)
    own = np.flatnonzero(owner == 1)
    assert len(table) > diffuse.FAR_NEIGHBOURHOOD_RATIO * len(own), "the link's neighbourhood is the whole box"
    operator, rhs, voxel = diffuse.block_system(table, np.argwhere(solid).astype(np.int32), bone_of, owner, steps, near)

    reach = diffuse.REACH_PER_CELL_SIZE * len(own) ** (1 / 3)
    from_cell = csgraph.dijkstra(adjacency, indices=own, min_only=True, unweighted=True)
    link = operator.cells[:, 0] == 1
    expected = np.flatnonzero((from_cell <= reach) & (bone_of < 0))
    assert np.array_equal(np.sort(voxel[link]), expected)
    assert link.sum() < 0.3 * len(table), (link.sum(), len(table), len(own), reach)
    assert np.array_equal(np.sort(voxel[~link]), np.flatnonzero(bone_of < 0)), "the hull's field is whole"

    laplacian = (sp.diags(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency).tocsr()
    free = np.flatnonzero(bone_of < 0)
    exact, info = spla.cg(laplacian[free][:, free], -(laplacian[free] @ (bone_of == 1).astype(float)), rtol=1e-10)
    assert info == 0
    exact_at = np.zeros(len(table))
    exact_at[free] = exact
    cut = diffuse.solve(operator, rhs, 1e-8)[link]
    assert np.abs(cut - exact_at[voxel[link]]).max() < 0.05
    assert exact_at[from_cell > reach].max() < 0.05, "the heat left out is small"
