"""Mesh -> solid voxel grid: a conservative surface shell plus everything inside it.

The shell holds every voxel a triangle touches, so thin parts stay connected. "Inside" is the
union of two tests that fail in different ways: voxels the outside cannot reach through the
shell (exact for closed surfaces, whatever their orientation), and a vote of signed ray
crossings along the three axes (a winding number, which survives holes such as an open neck:
a ray through the hole says "outside", the two others still say "inside").
"""

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from worker.errors import InvalidAsset, LimitExceeded
from worker.geometry import expand_runs

PADDING_VOXELS = 2
"""Empty voxels kept around the model so the outside is connected."""
_RAY_JITTER = np.array([1.3e-4, 2.9e-4])
"""Voxel units; moves rays off vertices and edges of axis-aligned models."""
_EPS = 1e-6
"""Voxel units; a triangle this close to a voxel face also marks the voxel beyond it."""
_AXIS_PAIRS = ((1, 2), (2, 0), (0, 1))
"""Cyclic (u, v) for rays along x, y, z, so that the 2D signed area is the normal's component."""
CHUNK_CELLS = 2**21
"""Triangle-rectangle cells expanded at a time, give or take one chunk (200 to 400 MiB of temporaries)."""
MAX_COVERAGE = 4.0
"""Times the triangles' bounding rectangles may cover the grid, summed over the three axes, beyond
MIN_COVERAGE_CELLS. The shared and zoo models cover it at most 0.8 times (a thin tube a few times,
within the floor); a file of huge overlapping triangles would take hours."""
MIN_COVERAGE_CELLS = 2**26
"""Rectangle cells any mesh may cover (about 15 s of voxelizing)."""
BYTES_PER_CELL = 28
"""Peak memory of voxelizing per grid cell: 18 to 26 bytes measured (Soldier, Fox, 128 to 384)."""


@dataclass(frozen=True)
class Grid:
    """Placement of the voxel grid in model space.

    Attributes
    ----------
    origin : (3,) float64
        Model-space corner of voxel (0, 0, 0) (model units).
    voxel_size : float
        Edge of one voxel (model units).
    shape : (3,) tuple of int
    """

    origin: np.ndarray
    voxel_size: float
    shape: tuple[int, int, int]

    def to_voxel(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) model units -> (N, 3) voxel units, voxel i spanning [i, i + 1)."""
        return (points - self.origin) / self.voxel_size


def fit_grid(vertices: np.ndarray, resolution: int) -> Grid:
    """Grid with `resolution` voxels along the longest side of the vertices' bounding box.

    Parameters
    ----------
    vertices : (V, 3) float64
    resolution : int
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    extent = float((hi - lo).max())
    if not np.isfinite(extent) or extent <= 0:
        raise InvalidAsset("the mesh has no extent: all vertices are at one point")
    voxel_size = extent / resolution
    cells = np.ceil((hi - lo) / voxel_size).astype(int) + 1 + 2 * PADDING_VOXELS
    # An odd count centred on the bounding box puts a mirror-symmetric model's midline in the
    # middle of a voxel and its left and right sides in mirrored voxels, so they get the same weights.
    cells += 1 - cells % 2
    origin = (lo + hi) / 2 - cells * voxel_size / 2
    return Grid(origin=origin, voxel_size=voxel_size, shape=tuple(int(c) for c in cells))


def _expand_rectangles(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every integer cell of each inclusive 2D rectangle.

    Parameters
    ----------
    lo, hi : (N, 2) int64

    Returns
    -------
    owner : (M,) int64, the rectangle each cell comes from
    cells : (M, 2) int64
    """
    owner, local = expand_runs(_rectangle_cells(lo, hi))
    columns = _rectangle_sides(lo, hi)[owner, 1]
    cells = lo[owner] + np.stack([local // columns, local % columns], axis=1)
    return owner, cells


def shell(triangles: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Every voxel a triangle passes through, found column by column.

    Each triangle is scanned along its dominant normal axis: for every column whose square
    overlaps the triangle's projection, the cells its plane crosses there (one to three) are
    marked. This never misses a touched voxel; it may add one a fraction of a voxel beyond a
    sharp corner.

    Parameters
    ----------
    triangles : (T, 3, 3) float64, voxel units
    shape : (3,) grid shape

    Returns
    -------
    (X, Y, Z) bool
    """
    grid = np.zeros(shape, dtype=bool)
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    dominant = np.abs(normals).argmax(axis=1)
    for axis, (u, v) in enumerate(_AXIS_PAIRS):
        mine = np.flatnonzero((dominant == axis) & (np.abs(normals[:, axis]) > 0))
        across = triangles[mine][:, :, [u, v]]
        lo = np.floor(across.min(axis=1) - _EPS).astype(np.int64)
        hi = np.floor(across.max(axis=1) + _EPS).astype(np.int64)
        for chunk in _chunks(_rectangle_cells(lo, hi)):
            _mark_shell(grid, triangles[mine[chunk]], normals[mine[chunk]], lo[chunk], hi[chunk], axis)
    return grid


def _mark_shell(grid: np.ndarray, tri: np.ndarray, n: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int) -> None:
    """Mark in `grid` the cells that triangles `tri` (normals `n`, dominant along `axis`) cross,
    within their (T, 2) inclusive bounding rectangles `lo`..`hi` across that axis."""
    shape = grid.shape
    u, v = _AXIS_PAIRS[axis]
    flat = tri[:, :, [u, v]]
    owner, cells = _expand_rectangles(lo, hi)
    centre = cells + 0.5
    overlaps = np.ones(len(owner), dtype=bool)
    orientation = np.sign(n[owner, axis])
    for i in range(3):
        start, edge = flat[owner, i], flat[owner, (i + 1) % 3] - flat[owner, i]
        rel = centre - start
        side = orientation * (edge[:, 0] * rel[:, 1] - edge[:, 1] * rel[:, 0])
        overlaps &= side + 0.5 * np.abs(edge).sum(axis=1) >= -_EPS
    owner, cells, centre = owner[overlaps], cells[overlaps], centre[overlaps]
    nu, nv, na = n[owner, u], n[owner, v], n[owner, axis]
    depth = (np.einsum("ti,ti->t", n[owner], tri[owner, 0]) - nu * centre[:, 0] - nv * centre[:, 1]) / na
    spread = 0.5 * (np.abs(nu) + np.abs(nv)) / np.abs(na)
    low = np.floor(np.maximum(depth - spread, tri[owner, :, axis].min(axis=1)) - _EPS).astype(np.int64)
    high = np.floor(np.minimum(depth + spread, tri[owner, :, axis].max(axis=1)) + _EPS).astype(np.int64)
    for step in range(4):
        layer = low + step
        ok = (layer <= high) & (layer >= 0) & (layer < shape[axis])
        ok &= (cells[:, 0] >= 0) & (cells[:, 0] < shape[u]) & (cells[:, 1] >= 0) & (cells[:, 1] < shape[v])
        index = [None, None, None]
        index[u], index[v], index[axis] = cells[ok, 0], cells[ok, 1], layer[ok]
        grid[tuple(index)] = True


def winding_votes(triangles: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """How many of the three axis-parallel rays through each voxel centre find it inside.

    A ray's verdict is its signed crossing count (the winding number along that ray), so
    overlapping and nested shells stay inside.

    Parameters
    ----------
    triangles : (T, 3, 3) float64, voxel units
    shape : (3,) grid shape

    Returns
    -------
    (X, Y, Z) uint8 in 0..3
    """
    votes = np.zeros(shape, dtype=np.uint8)
    for axis, (u, v) in enumerate(_AXIS_PAIRS):
        p0, p1, p2 = triangles[:, 0], triangles[:, 1], triangles[:, 2]
        area = (p1[:, u] - p0[:, u]) * (p2[:, v] - p0[:, v]) - (p2[:, u] - p0[:, u]) * (p1[:, v] - p0[:, v])
        keep = np.abs(area) > 1e-12
        tri, area = triangles[keep], area[keep]
        tri_uv = tri[:, :, [u, v]] - 0.5 - _RAY_JITTER
        lo = np.clip(np.ceil(tri_uv.min(axis=1)).astype(np.int64), 0, None)
        hi = np.minimum(np.floor(tri_uv.max(axis=1)).astype(np.int64), [shape[u] - 1, shape[v] - 1])
        crossing = np.zeros((shape[u], shape[v], shape[axis] + 1), dtype=np.int16)
        for chunk in _chunks(_rectangle_cells(lo, hi)):
            _add_crossings(crossing, tri[chunk], area[chunk], lo[chunk], hi[chunk], axis)
        inside = np.cumsum(crossing, axis=2, dtype=np.int16)[:, :, :-1] != 0
        votes += np.moveaxis(inside, (0, 1, 2), (u, v, axis))
    return votes


def _add_crossings(
    crossing: np.ndarray, tri: np.ndarray, area: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int
) -> None:
    """Add to `crossing[u, v, k]` the signed crossings of triangles `tri` (signed 2D `area`) with the
    rays along `axis` through the cells of their (T, 2) inclusive rectangles `lo`..`hi`; k is the
    first cell above the crossing."""
    u, v = _AXIS_PAIRS[axis]
    owner, cells = _expand_rectangles(lo, hi)
    if not len(owner):
        return
    cu, cv = cells[:, 0], cells[:, 1]
    pu, pv = cu + 0.5 + _RAY_JITTER[0], cv + 0.5 + _RAY_JITTER[1]
    a, b, c = tri[owner, 0], tri[owner, 1], tri[owner, 2]
    w1 = ((pu - a[:, u]) * (c[:, v] - a[:, v]) - (c[:, u] - a[:, u]) * (pv - a[:, v])) / area[owner]
    w2 = ((b[:, u] - a[:, u]) * (pv - a[:, v]) - (pu - a[:, u]) * (b[:, v] - a[:, v])) / area[owner]
    w0 = 1 - w1 - w2
    hit = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    depth = w0 * a[:, axis] + w1 * b[:, axis] + w2 * c[:, axis]
    first_above = np.clip(np.ceil(depth - 0.5), 0, crossing.shape[2] - 1).astype(np.int64)
    np.add.at(crossing, (cu[hit], cv[hit], first_above[hit]), -np.sign(area[owner][hit]).astype(np.int16))


def _rectangle_sides(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N, 2) int64: integer cells along each side of each inclusive (N, 2) rectangle (0 where hi < lo)."""
    return np.clip(hi - lo + 1, 0, None)


def _rectangle_cells(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) int64: integer cells in each inclusive (N, 2) rectangle."""
    sides = _rectangle_sides(lo, hi)
    return sides[:, 0] * sides[:, 1]


def _chunks(cells: np.ndarray) -> list[np.ndarray]:
    """Consecutive runs of rectangles holding at most about 2 * CHUNK_CELLS cells each (a bigger one
    alone), so that expanding them never needs more than a bounded amount of memory."""
    if not len(cells):
        return []
    run = np.cumsum(cells) // CHUNK_CELLS
    return np.split(np.arange(len(cells)), np.flatnonzero(np.diff(run)) + 1)


def coverage(triangles: np.ndarray) -> float:
    """Cells of the triangles' bounding rectangles across all three axes: the work of voxelizing.

    Parameters
    ----------
    triangles : (T, 3, 3) float64, voxel units
    """
    extent = np.floor(triangles.max(axis=1)) - np.floor(triangles.min(axis=1)) + 1
    return float((extent[:, 1] * extent[:, 2] + extent[:, 2] * extent[:, 0] + extent[:, 0] * extent[:, 1]).sum())


def enclosed(surface: np.ndarray) -> np.ndarray:
    """Voxels the outside of the grid cannot reach without crossing `surface` (6-connected).

    Parameters
    ----------
    surface : (X, Y, Z) bool

    Returns
    -------
    (X, Y, Z) bool, including `surface` itself
    """
    labels, n_labels = ndimage.label(~surface)
    outside = np.zeros(n_labels + 1, dtype=bool)  # by label; label 0 is the surface itself
    outside[labels[[0, -1]]] = outside[labels[:, [0, -1]]] = outside[labels[:, :, [0, -1]]] = True
    outside[0] = False
    return ~outside[labels]  # a lookup per voxel: a seventh of what np.isin took at 256^3


def voxelize(vertices: np.ndarray, faces: np.ndarray, resolution: int) -> tuple[Grid, np.ndarray]:
    """Solid voxel model of all triangles together.

    Parameters
    ----------
    vertices : (V, 3) float64, model units
    faces : (F, 3) int64
    resolution : int
        Voxels along the longest side.

    Returns
    -------
    grid : Grid
    solid : (X, Y, Z) bool
    """
    grid = fit_grid(vertices, resolution)
    triangles = grid.to_voxel(vertices)[faces]
    cells = float(np.prod(grid.shape))
    work = coverage(triangles)
    if work > max(MAX_COVERAGE * cells, MIN_COVERAGE_CELLS):
        raise LimitExceeded(
            f"the mesh's triangles cover the voxel grid {work / cells:.0f} times over (at most {MAX_COVERAGE:.0f}): "
            "it is made of huge overlapping triangles, which would take hours to voxelize"
        )
    surface = shell(triangles, grid.shape)
    solid = enclosed(surface) | (winding_votes(triangles, grid.shape) >= 2)
    return grid, solid
