"""Ceilings the plain-text and trimesh readers enforce while parsing a hostile file.

A reader checks every count a file declares (or the number of lines it is about to parse)
against these before it allocates anything proportional to it, so reading costs time and memory
bounded by the upload, never by what the file claims. They are fixed and sit far above any job's
caps (``worker.limits.Limits``, checked on the Asset by ``formats.read_asset``), so an asset over
those still gets that precise limit error; these only bound the reading itself.
"""

import numpy as np

from worker.errors import InvalidAsset, LimitExceeded

MAX_JOINTS = 65_536
"""Joints a skeleton file may declare; the engine skins at most 1024."""
MAX_VERTICES = 16_000_000
"""Vertices (or SMD triangle corners) a mesh file may declare; the service caps far lower."""
MAX_FACES = 32_000_000
"""Triangles (or polygons) a mesh file may declare."""
MAX_DEPTH = 4096
"""Nesting of joints in a hierarchy (BVH braces); real rigs stay under 100."""
MAX_COORDINATE = 1e9
"""Largest |coordinate| accepted, in model units. Scale is the engine's business (a model is
voxelized relative to its own bounds); this only keeps every product of bind matrices finite."""


def is_small_count(text: str) -> bool:
    """Whether `text` is a count Python reads at once: ASCII digits ("²" is a digit too), at most 12 of them
    (int() refuses 4300 or more)."""
    return text.isascii() and text.isdigit() and len(text) <= 12


def check_count(value: int, most: int, what: str) -> None:
    """Raise LimitExceeded if `value` (a count read from a file) is over `most`."""
    if value > most:
        raise LimitExceeded(f"{what}: {value:,}; at most {most:,} can be read")


def check_coordinates(values: np.ndarray, what: str) -> None:
    """Raise InvalidAsset unless every entry of `values` is finite and within MAX_COORDINATE."""
    finite = np.isfinite(values)
    if not finite.all():
        raise InvalidAsset(f"{what} holds a value that is not a finite number (NaN or infinity)")
    largest = float(np.abs(values).max(initial=0.0))
    if largest > MAX_COORDINATE:
        raise InvalidAsset(
            f"{what} holds a coordinate of {largest:.3g} model units; at most {MAX_COORDINATE:g} is read"
        )


MAX_CONDITION = 1e12
"""Condition number past which a matrix counts as singular (a zero scale, a degenerate transform)."""


def check_invertible(matrices: np.ndarray, what: str) -> None:
    """Raise InvalidAsset unless every one of the (..., n, n) `matrices` can be inverted: the
    writers invert bind matrices, so a singular one must be refused where it is read."""
    with np.errstate(all="ignore"):
        conditioned = np.linalg.cond(matrices) < MAX_CONDITION
    if not np.all(conditioned):
        raise InvalidAsset(f"{what} cannot be inverted: it collapses space (a zero scale or a degenerate matrix)")
