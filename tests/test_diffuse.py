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


def test_multigrid_matches_a_direct_solve():
    rng = np.random.default_rng(3)
    solid = rng.random((30, 30, 30)) < 0.9
    _, adjacency = diffuse.voxel_graph(solid)
    laplacian = sp.diags(np.asarray(adjacency.sum(axis=1)).ravel() + 1e-2) - adjacency
    rhs = rng.random(adjacency.shape[0])
    assert adjacency.shape[0] > diffuse.DIRECT_SOLVE_MAX_UNKNOWNS, "must exercise the multigrid path"
    expected = spla.spsolve(laplacian.tocsc(), rhs)
    got = diffuse.solve(laplacian.tocsr(), rhs, 1e-8)
    assert np.allclose(got, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())


def test_block_diagonal_matches_scipy():
    rng = np.random.default_rng(1)
    blocks = [sp.random(n, n, density=0.3, random_state=rng, format="csr") for n in (3, 1, 5)]
    assert (diffuse.block_diagonal(blocks) != sp.block_diag(blocks, format="csr")).nnz == 0
