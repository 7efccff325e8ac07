import numpy as np
import trimesh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from worker import voxelize


def test_sphere_is_filled_and_outside_is_empty():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    grid, solid = voxelize.voxelize(sphere.vertices, sphere.faces, 48)
    centres = grid.origin + (np.argwhere(solid) + 0.5) * grid.voxel_size
    assert np.linalg.norm(centres, axis=1).max() < 1.0 + 1.8 * grid.voxel_size
    expected = 4 / 3 * np.pi / grid.voxel_size**3
    assert 0.95 * expected < solid.sum() < 1.3 * expected
    inner = np.argwhere(~solid)
    assert (np.linalg.norm(grid.origin + (inner + 0.5) * grid.voxel_size, axis=1) > 1 - 1.8 * grid.voxel_size).all()


def test_sphere_with_a_hole_is_still_filled():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    holed = sphere.faces[sphere.triangles_center[:, 2] < 0.7]
    grid, full = voxelize.voxelize(sphere.vertices, sphere.faces, 48)
    _, open_ = voxelize.voxelize(sphere.vertices, holed, 48)
    below_hole = grid.origin[2] + (np.arange(full.shape[2]) + 0.5) * grid.voxel_size < 0.6
    assert np.array_equal(open_[:, :, below_hole], full[:, :, below_hole])


def test_open_tube_is_filled():
    tube = trimesh.creation.cylinder(radius=0.3, height=2.0, sections=24)
    walls = tube.faces[np.abs(tube.face_normals[:, 2]) < 0.5]
    grid, solid = voxelize.voxelize(tube.vertices, walls, 64)
    middle = grid.to_voxel(np.array([[0.0, 0.0, 0.0]])).astype(int)[0]
    assert solid[tuple(middle)]


def test_overlapping_and_nested_shells_are_inside():
    outer = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    inner = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    both = trimesh.util.concatenate([outer, inner])
    _, solid_one = voxelize.voxelize(outer.vertices, outer.faces, 40)
    _, solid_two = voxelize.voxelize(both.vertices, both.faces, 40)
    assert solid_two.sum() == solid_one.sum()


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3, 3, allow_nan=False), min_size=9, max_size=9))
def test_shell_holds_every_point_of_a_triangle(coords):
    triangle = np.array(coords).reshape(1, 3, 3) + 5.0
    assume(np.linalg.norm(np.cross(triangle[0, 1] - triangle[0, 0], triangle[0, 2] - triangle[0, 0])) > 1e-6)
    shape = (12, 12, 12)
    shell = voxelize.shell(triangle, shape)
    weights = np.random.default_rng(0).dirichlet([1, 1, 1], size=500)
    points = weights @ triangle[0]
    cells = np.floor(points).astype(int)
    assert shell[cells[:, 0], cells[:, 1], cells[:, 2]].all()


def test_grid_has_resolution_voxels_along_longest_axis():
    box = trimesh.creation.box(extents=(4.0, 1.0, 2.0))
    grid = voxelize.fit_grid(box.vertices, 64)
    assert grid.shape[0] == 64 + 1 + 2 * voxelize.PADDING_VOXELS
    assert np.isclose(grid.voxel_size, 4.0 / 64)
