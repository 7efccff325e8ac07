"""The quality benchmark's metrics."""

import sys
from pathlib import Path

import numpy as np
import pytest

from bench import models, quality
from bench.quality import artist_references, strongest_bone_agrees


def test_strongest_bone_counts_either_side_of_an_exact_tie():
    truth = np.array([[0.5, 0.5, 0.0], [0.7, 0.3, 0.0], [0.2, 0.2, 0.6]])
    ours = np.array([[0.1, 0.9, 0.0], [0.4, 0.6, 0.0], [0.0, 0.6, 0.4]])
    assert strongest_bone_agrees(ours, truth).tolist() == [True, False, False]


def test_artist_references_keep_the_strongest_bone_and_sharpen_the_blend():
    truth = [np.array([[0.6, 0.4, 0.0], [0.0, 0.25, 0.75]])]
    references = artist_references(truth)
    assert references["artist_strongest_only"][0].tolist() == [[1, 0, 0], [0, 0, 1]]
    squared = references["artist_squared"][0]
    assert np.allclose(squared.sum(axis=1), 1)
    assert np.allclose(squared[0, :2], [0.36 / 0.52, 0.16 / 0.52]) and squared[1, 2] == 0.9


@pytest.mark.parametrize(
    ("folder", "argv", "message"),
    [
        (None, ["--set", "zoo", "NoSuchModel"], "not in the zoo set: NoSuchModel"),
        (Path("/nonexistent/models"), [], "no .glb models in /nonexistent/models"),
    ],
    ids=["unknown stem", "no models beside the repository"],
)
def test_a_run_that_would_score_nothing_says_why(monkeypatch, capsys, folder, argv, message):
    """A mistyped stem or a checkout without ../shared/models once printed nothing and exited 0."""
    if folder is not None:
        monkeypatch.setitem(models.MODEL_SETS, "shared", (folder,))
    monkeypatch.setattr(sys, "argv", ["bench.quality", *argv])
    with pytest.raises(SystemExit) as stopped:
        quality.main()
    assert stopped.value.code == 2 and message in capsys.readouterr().err
