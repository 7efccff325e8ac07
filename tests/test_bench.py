"""The quality benchmark's metrics."""

import numpy as np

from bench.quality import strongest_bone_agrees


def test_strongest_bone_counts_either_side_of_an_exact_tie():
    truth = np.array([[0.5, 0.5, 0.0], [0.7, 0.3, 0.0], [0.2, 0.2, 0.6]])
    ours = np.array([[0.1, 0.9, 0.0], [0.4, 0.6, 0.0], [0.0, 0.6, 0.4]])
    assert strongest_bone_agrees(ours, truth).tolist() == [True, False, False]
