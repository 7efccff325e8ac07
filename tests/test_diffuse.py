import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from worker import diffuse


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


def _grid_laplacian(solid: np.ndarray, shift: float) -> sp.csr_matrix:
    _, adjacency = diffuse.voxel_graph(solid)
    return (sp.diags(np.asarray(adjacency.sum(axis=1)).ravel() + shift) - adjacency).tocsr()


def test_multigrid_matches_a_direct_solve():
    """Two fields on overlapping voxels, as the heat solve stacks them: the grid hierarchy must
    keep their unknowns apart."""
    rng = np.random.default_rng(3)
    solids = [rng.random((30, 30, 30)) < 0.9, rng.random((30, 30, 30)) < 0.8]
    laplacian = sp.block_diag([_grid_laplacian(s, 1e-2) for s in solids], format="csr")
    cells = np.concatenate([np.column_stack([np.full(s.sum(), f), np.argwhere(s)]) for f, s in enumerate(solids)])
    rhs = rng.random(laplacian.shape[0])
    assert laplacian.shape[0] > diffuse.DIRECT_SOLVE_MAX_UNKNOWNS, "must exercise the multigrid path"
    expected = spla.spsolve(laplacian.tocsc(), rhs)
    got = diffuse.solve(laplacian, rhs, cells, 1e-8)
    assert np.allclose(got, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())


def test_grid_aggregates_merge_2x2x2_blocks_of_one_field():
    rng = np.random.default_rng(5)
    cells = np.unique(np.column_stack([rng.integers(0, 3, 4000), rng.integers(0, 20, (4000, 3))]), axis=0)
    aggregates = diffuse.grid_aggregates(cells, 50)
    assert len(aggregates) >= 2 and aggregates[-1].shape[1] <= 50
    scale = 1
    for aggregate in aggregates:
        assert np.all(aggregate.sum(axis=1) == 1), "every unknown in exactly one aggregate"
        scale *= 2
        parent = aggregate.indices
        coarse = np.column_stack([cells[:, 0], cells[:, 1:] // scale])
        for column in range(4):  # one field and one coarse block per aggregate
            lo, hi = np.full(aggregate.shape[1], np.inf), np.full(aggregate.shape[1], -np.inf)
            np.minimum.at(lo, parent, coarse[:, column])
            np.maximum.at(hi, parent, coarse[:, column])
            assert np.all(lo == hi)
        cells = cells[np.unique(parent, return_index=True)[1]]  # one fine voxel stands for its aggregate


def _slow_block_system(solid, seeds, n_bones):
    """The heat system as the first version built it: scipy slicing of one Laplacian per bone."""
    index, adjacency = diffuse.voxel_graph(solid)
    bone_of = np.full(adjacency.shape[0], -1, dtype=np.int64)
    seed_rows = index[seeds >= 0]
    bone_of[seed_rows] = seeds[seeds >= 0]
    owner = diffuse.nearest_bone(adjacency, seed_rows, bone_of[seed_rows])
    near = diffuse.neighbourhoods(diffuse.neighbour_table(index), owner, n_bones)
    coo = adjacency.tocoo()
    touching = np.eye(n_bones, dtype=bool)
    a, b = owner[coo.row], owner[coo.col]
    touching[a[(a >= 0) & (b >= 0)], b[(a >= 0) & (b >= 0)]] = True
    assert np.array_equal(near, touching)
    laplacian = (sp.diags(np.diff(adjacency.indptr).astype(float)) - adjacency).tocsr()
    blocks, rhs, voxels, bones = [], [], [], []
    for bone in np.unique(bone_of[seed_rows]):
        free = np.flatnonzero(np.isin(owner, np.flatnonzero(near[bone])) & (bone_of < 0))
        rows = laplacian[free]
        blocks.append(rows[:, free])
        rhs.append(-(rows @ (bone_of == bone).astype(float)))
        voxels.append(free)
        bones.append(np.full(len(free), bone))
    return sp.block_diag(blocks, format="csr"), np.concatenate(rhs), np.concatenate(voxels), np.concatenate(bones)


def test_block_system_matches_a_slow_reference():
    rng = np.random.default_rng(7)
    solid = rng.random((20, 14, 12)) < 0.85
    seeds = np.where(solid & (rng.random(solid.shape) < 0.01), rng.integers(0, 6, solid.shape), -1)
    index = np.full(solid.shape, -1, dtype=np.int32)
    index[solid] = np.arange(solid.sum())
    table = diffuse.neighbour_table(index)
    bone_of = np.full(len(table), -1, dtype=np.int64)
    bone_of[index[seeds >= 0]] = seeds[seeds >= 0]
    _, adjacency = diffuse.voxel_graph(solid)
    owner = diffuse.nearest_bone(adjacency, index[seeds >= 0], seeds[seeds >= 0])
    matrix, rhs, voxel, bone = diffuse.block_system(table, bone_of, owner, diffuse.neighbourhoods(table, owner, 6))
    expected = _slow_block_system(solid, seeds, 6)
    assert len(np.unique(bone)) > 3, "several fields"
    assert np.array_equal(voxel, expected[2]) and np.array_equal(bone, expected[3])
    assert abs(matrix - expected[0]).max() == 0 and matrix.has_sorted_indices
    assert np.array_equal(rhs, expected[1])
