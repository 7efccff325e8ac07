import numpy as np
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from worker import weights


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 30), st.integers(1, 12)), elements=st.floats(0, 1)),
    st.integers(1, 8),
    st.floats(0, 0.49),
)
def test_selected_weights_are_a_clean_partition(scores, max_influences, min_weight):
    scores[:, 0] += 1e-3
    chosen = weights.select(scores, max_influences, min_weight)
    w = chosen.weights
    assert np.isfinite(w).all() and (w >= 0).all()
    assert np.allclose(w.sum(axis=1), 1)
    assert ((w > 0).sum(axis=1) <= max_influences).all()
    for joints, row in zip(chosen.joints, w, strict=True):
        used = joints[row > 0]
        assert len(set(used.tolist())) == len(used)
    assert (w[:, 1:] <= w[:, :-1] + 1e-12).all()
    assert np.array_equal(chosen.joints[:, 0], scores.argmax(axis=1))


def test_sharpness_hardens_the_blend():
    heat = sp.csr_matrix(np.array([[0.6, 0.4]]))
    soft = weights.select(weights.sharpen(heat, np.array([1.0, 1.0])), 2, 0).weights
    hard = weights.select(weights.sharpen(heat, np.array([4.0, 4.0])), 2, 0).weights
    assert hard[0, 0] > soft[0, 0] > 0.5


def test_min_weight_drops_small_influences():
    chosen = weights.select(np.array([[0.9, 0.095, 0.005]]), 3, 0.01)
    assert (chosen.weights[0] > 0).sum() == 2


def test_vertex_weights_mask_bones_and_fall_back_to_the_nearest_segment():
    heat = sp.csr_matrix(np.array([[0.2, 0.8, 0.0], [0.0, 0.0, 0.9], [0.0, 0.0, 0.0]]))
    segments = np.array([[[0, 0, 0], [0, 0, 1]], [[0, 0, 1], [0, 0, 2]], [[5, 0, 0], [6, 0, 0]]], dtype=float)
    owner = np.array([0, 1, 2])
    vertices = np.array([[0, 0, 0.5], [0, 0, 1.5], [0.1, 0, 0.2]])
    allowed = np.array([True, True, False])
    scores = weights.part_scores(heat, np.ones(3), allowed)
    chosen, cold = weights.vertex_weights(scores, allowed, vertices, segments, owner, 4, 0.0)
    assert cold == 2  # the second vertex heard only a bone it may not use, the third heard none
    assert chosen.joints[:, 0].tolist() == [1, 1, 0]
    assert np.allclose(chosen.weights[0, :2], [0.8, 0.2]) and np.allclose(chosen.weights.sum(axis=1), 1)


def test_a_piece_no_heat_reaches_is_never_rigid():
    rigid = weights.rigid_bones(np.array([3, 3, 3, -1, -1, -1]), np.array([0, 0, 0, 1, 1, 1]), 0.0)
    assert rigid.tolist() == [3, 3, 3, -1, -1, -1]
