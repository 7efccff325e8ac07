import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from tests import synthetic
from worker import filaments, pipeline
from worker.params import SkinParams


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def test_a_leaf_continues_its_parent_and_an_end_site_only_shapes_it():
    skel = synthetic.skeleton(
        [
            ("hip", -1, (0, 0, 2)),
            ("knee", 0, (0, 0, 1)),
            ("toe", 1, (0, 0.5, 0)),
            ("head", 0, (0, 0, 3)),
            ("top", 3, (0, 0, 4)),
        ],
        deform=[True, True, True, True, False],
    )
    segments, owner = filaments.bone_segments(skel, skel.deform)
    assert sorted(owner.tolist()) == [0, 0, 1, 2, 3]
    toe = segments[owner == 2][0]
    assert np.allclose(toe, [(0, 0.5, 0), (0, 1.0, -1)])
    assert np.allclose(segments[owner == 3][0], [(0, 0, 3), (0, 0, 4)])


def test_a_leaf_along_a_straight_limb_keeps_its_direction_and_spans_the_rest_of_it():
    solid = np.zeros((40, 12, 12), dtype=bool)
    solid[1:39, 2:10, 2:10] = True
    segments = np.array([[(2.0, 6, 6), (20.0, 6, 6)], [(20.0, 6, 6), (30.0, 6, 6)]])
    aimed = filaments.aim_leaves(segments, np.array([False, True]), solid)
    assert np.allclose(aimed[0], segments[0])
    assert np.allclose(aimed[1, 0], segments[1, 0])
    assert _unit(aimed[1, 1] - aimed[1, 0]) @ np.array([1.0, 0, 0]) > np.cos(np.radians(3))
    assert 36 <= aimed[1, 1, 0] <= 40


def test_a_toe_that_would_point_into_the_floor_turns_along_the_foot():
    solid = np.zeros((40, 12, 32), dtype=bool)
    solid[2:9, 2:10, 1:30] = True  # the leg, standing on z = 1
    solid[2:36, 2:10, 1:7] = True  # the foot, running forward along +x
    ankle, ball = np.array([5.0, 6, 20]), np.array([8.0, 6, 4])
    segments = np.array([[ankle, ball], [ball, ball + (ball - ankle)]])  # the toe continues down into the floor
    aimed = filaments.aim_leaves(segments, np.array([False, True]), solid)
    toe = _unit(aimed[1, 1] - aimed[1, 0])
    assert toe[0] > 0.9 and abs(toe[2]) < 0.4
    seeds, _ = filaments.seed_voxels(aimed, np.array([0, 1]), solid)
    assert (seeds == 1).sum() >= 10 and np.argwhere(seeds == 1)[:, 0].max() > 20


def test_a_leaf_outside_the_body_keeps_its_direction():
    solid = np.zeros((20, 20, 20), dtype=bool)
    solid[2:6, 2:6, 2:6] = True
    segments = np.array([[(8.0, 4, 4), (10.0, 4, 4)]])  # the body lies within reach, behind it
    assert np.array_equal(filaments.aim_leaves(segments, np.array([True]), solid), segments)


def test_ground_and_control_bones_are_those_with_nothing_inside_above_them():
    solid = np.zeros((20, 20, 20), dtype=bool)
    solid[5:15, 5:15, 5:15] = True
    heads = np.array([(10.0, 10, 1), (10.0, 10, 10), (10.0, 10, 18), (10.0, 1, 3), (10.0, 2, 2)])
    parents = np.array([-1, 0, 1, 0, 3])  # root on the floor, hips, a prop above the head, an IK target and its end
    assert filaments.ground_controls(heads, parents, solid).tolist() == [True, False, False, True, True]


def test_a_head_just_off_the_solid_is_on_the_body():
    """A spider's IK foot sits at a claw tip thinner than a voxel, which the grid misses: a head
    with a solid voxel's centre within ON_BODY_VOXELS is not a ground or control bone."""
    solid = np.zeros((20, 20, 20), dtype=bool)
    solid[5:15, 5:15, 5:15] = True
    heads = np.array([(10.0, 10, 1), (10.5, 10.5, 4.4), (10.5, 10.5, 3.8)])  # floor root, claw tip, 1.7 off
    parents = np.array([-1, 0, 0])
    assert filaments.ground_controls(heads, parents, solid).tolist() == [True, False, True]


def test_a_hub_bone_gives_its_torso_to_the_bone_that_runs_up_it_not_to_the_gun_on_top():
    meshes, skel = synthetic.robot()
    segments, owner = filaments.bone_segments(skel, skel.deform)
    body = segments[owner == skel.names.index("Body")]
    assert not np.isclose(body[:, 1], skel.heads[skel.names.index("Gun")]).all(axis=1).any()
    assert len(body) == 3  # to the head and the two legs
    asset = synthetic.as_asset(meshes, skel)
    torso = pipeline.skin(asset, SkinParams(resolution=64)).weights[0]
    strongest = torso.joints[np.arange(len(torso.joints)), torso.weights.argmax(axis=1)]
    upper = asset.parts[0].vertices[:, 2] > 0.8
    assert (strongest[upper] == skel.names.index("Head")).mean() > 0.95


def test_a_hub_gives_no_segment_to_a_child_whose_own_bones_run_back_along_it():
    """An animal rig's body bone sits low in the middle, its hips bone at the back, and the hips'
    torso bone runs forward again over the body: the body's segment to the hips would take the
    back from the torso and hips. Its segments to the legs and along a spine that goes on stay."""
    skel = synthetic.skeleton(
        [
            ("Body", -1, (0.0, 0, 0)),
            ("Hips", 0, (0.0, 1.3, 0.4)),
            ("Torso", 1, (0.0, 0.65, 0.35)),
            ("Torso_end", 2, (0.0, 0.0, 0.35)),
            ("Leg.L", 0, (0.3, 0.7, -0.2)),
            ("Leg.R", 0, (-0.3, 0.7, -0.2)),
            ("Foot.L", 4, (0.3, 0.7, -1.0)),
            ("Foot.R", 5, (-0.3, 0.7, -1.0)),
        ],
        [True] * 3 + [False] + [True] * 4,
    )
    segments, owner = filaments.bone_segments(skel, skel.deform)
    body_ends = segments[owner == 0][:, 1]
    assert not np.isclose(body_ends, skel.heads[1]).all(axis=1).any()
    assert len(body_ends) == 2  # the legs
    spine = synthetic.skeleton(
        [
            ("Hips", -1, (0.0, 0, 0)),
            ("Spine", 0, (0.0, 0, 1.0)),
            ("Chest", 1, (0.0, 0, 2.0)),
            ("Leg", 0, (0.3, 0, -0.2)),
        ],
    )
    segments, owner = filaments.bone_segments(spine, spine.deform)
    assert (owner == 0).sum() == 2


def test_a_hand_keeps_its_segments_to_fingers_side_by_side():
    fingers = [(f"finger{i}", 0, (1.0, 0.02 * i, 0.0)) for i in range(4)]
    skel = synthetic.skeleton([("hand", -1, (0.0, 0, 0)), *fingers, ("thumb", 0, (0.2, -0.05, 0))])
    _, owner = filaments.bone_segments(skel, skel.deform)
    assert (owner == 0).sum() == 5


def test_a_head_gives_no_segment_to_eyebrows_farther_off_than_the_bone_up_through_it():
    """A root head bone with a chain up through it and two eyebrows at its front, each ending in
    an end site: only the segment up stays. With a parent, the chain that goes on its way does."""
    joints = [
        ("Head", -1, (0.0, 0, 0)),
        ("Head2", 0, (0.0, 0, 1.0)),
        ("Head3", 1, (0.0, 0, 2.0)),
        ("Brow.L", 0, (0.6, -0.8, 0.6)),
        ("Brow.R", 0, (-0.6, -0.8, 0.6)),
        ("Brow.L_end", 3, (0.6, -0.8, 0.9)),
        ("Brow.R_end", 4, (-0.6, -0.8, 0.9)),
        ("Head3_end", 2, (0.0, 0, 3.0)),
    ]
    skel = synthetic.skeleton(joints, [True] * 5 + [False] * 3)
    segments, owner = filaments.bone_segments(skel, skel.deform)
    assert len(segments[owner == 0]) == 1 and np.allclose(segments[owner == 0][0, 1], skel.heads[1])
    neck = synthetic.skeleton(
        [("Neck", -1, (0.0, 0, -1.0)), *[(n, p + 1, h) for n, p, h in joints]], [True] * 6 + [False] * 3
    )
    segments, owner = filaments.bone_segments(neck, neck.deform)
    assert np.allclose(segments[owner == 1][:, 1], neck.heads[[2]])


def test_a_bone_in_the_empty_middle_of_a_hollow_base_binds_to_the_base_not_to_the_pad_above_it():
    x, y, z = np.meshgrid(np.arange(40), np.arange(40), np.arange(44), indexing="ij")
    radius = np.hypot(x + 0.5 - 20, y + 0.5 - 20)
    solid = (radius <= 16) & (z >= 34) & (z < 40)  # the top pad, above where its bone starts
    solid |= (radius >= 14) & (radius <= 16) & (z >= 2) & (z < 34)  # the base, a ring open at the bottom
    segments = np.array([[(20.0, 20, 1), (20.0, 20, 32)], [(20.0, 20, 32), (20.0, 20, 42)]])  # root, top
    seeds, attached = filaments.seed_voxels(segments, np.array([0, 1]), solid)
    assert attached.tolist() == [0]
    root = np.argwhere(seeds == 0)
    assert len(root) > 20 and root[:, 2].max() < 8, "at its head: the base's bottom, not all its height"
    assert (seeds[solid & (z >= 34)] != 0).all()


def test_a_bone_just_off_a_thin_limb_binds_along_its_length():
    solid = np.zeros((30, 12, 12), dtype=bool)
    solid[3:27, 5:7, 5:7] = True  # a tail two voxels thick
    segments = np.array([[(4.0, 9, 6), (26.0, 9, 6)]])  # drawn 2.5 voxels beside it
    seeds, attached = filaments.seed_voxels(segments, np.array([0]), solid)
    assert attached.tolist() == [0]
    tail = np.argwhere(seeds == 0)
    assert tail[:, 0].min() <= 5 and tail[:, 0].max() >= 25


def test_a_leaf_that_ends_in_the_air_away_from_the_body_is_a_control():
    solid = np.zeros((30, 30, 30), dtype=bool)
    solid[5:25, 12:18, 12:18] = True  # a snake's body along x
    segments = np.array(
        [
            [(6.0, 15, 15), (24.0, 15, 15)],  # the root, inside
            [(10.0, 2, 15), (10.0, 2, 25)],  # its pole target, 10 voxels off the body
            [(20.0, 10, 15), (20.0, 10, 25)],  # a wing, 2 voxels off the body
        ]
    )
    leaves = np.array([False, True, True])
    assert filaments.stray_leaves(segments, np.arange(3), leaves, solid).tolist() == [False, True, False]


def test_only_a_tail_is_held_to_the_body_a_files_own_end_site_is_not():
    """A bar along x with a limb from x=4 to x=20 whose end site turns back to x=12: as a JSON
    skeleton's tail it is an importer's guess and ignored; as a file's end node (the zoo rat's back
    feet turn back on their legs) the artist drew it so, and it stays."""
    solid = np.zeros((24, 8, 8), dtype=bool)
    solid[1:23, 2:6, 2:6] = True
    heads = np.array([[4.0, 4, 4], [20, 4, 4], [12, 4, 4]])
    parents, deform = np.array([-1, 0, 1]), np.array([True, True, False])
    assert filaments.misleading_end_sites(heads, parents, deform, solid, np.array([False, False, True])).tolist() == [
        False,
        False,
        True,
    ]
    assert not filaments.misleading_end_sites(heads, parents, deform, solid).any()
    along = np.array([[4.0, 4, 4], [12, 4, 4], [20, 4, 4]])  # a tail that continues the limb stays
    assert not filaments.misleading_end_sites(along, parents, deform, solid, np.array([False, False, True])).any()


def test_a_files_own_end_site_that_starts_in_the_air_and_ends_in_the_body_stays():
    """A tank's track bone starts in the air inside the track's loop and ends in its link (the
    zoo's tanks): a file's end node stays when 2 voxels of its bone lie in the solid, wherever it
    starts; a tail that runs mostly through the air is an importer's guess, and one that barely
    enters the body tells nothing either way."""
    solid = np.zeros((24, 8, 16), dtype=bool)
    solid[1:23, 1:7, 1:6] = True  # the hull
    solid[10:14, 1:7, 10:13] = True  # a link above it, apart
    parents, deform = np.array([-1, 0, 1]), np.array([True, True, False])
    for end, ignored in ((12.5, False), (10.5, True)):  # 2.5 and 0.5 voxels into the link
        heads = np.array([[4.0, 4, 3], [12, 4, 7], [12, 4, end]])
        assert filaments.misleading_end_sites(heads, parents, deform, solid)[2] == ignored, end
        assert filaments.misleading_end_sites(heads, parents, deform, solid, np.array([False, False, True]))[2]


def test_a_leafs_tail_as_long_as_its_parents_bone_is_an_importers_and_ignored():
    """A neck up a block of body and a head whose tail points 40 degrees off up, into the body:
    exactly as long as the neck's tail it is the length Blender's importer gives every leaf, and
    ignored; any other length it is the rig's own, and stays."""
    solid = np.zeros((40, 40, 40), dtype=bool)
    solid[2:38, 2:38, 2:38] = True
    off = 10 * np.array([np.sin(np.radians(40)), 0, np.cos(np.radians(40))])
    parents, deform = np.array([-1, 0, 0, 1]), np.array([True, True, False, False])
    tails = np.array([False, False, True, True])
    for length, ignored in ((10.0, True), (8.0, False)):
        heads = np.array([[20.0, 20, 5], [20, 20, 15], [20, 20, 15], [20, 20, 15] + off * length / 10])
        assert filaments.misleading_end_sites(heads, parents, deform, solid, tails)[3] == ignored, length
    assert not filaments.misleading_end_sites(heads, parents, deform, solid, np.zeros(4, dtype=bool))[3]


def test_a_leaf_ends_at_the_head_of_a_bone_off_its_chain_that_starts_where_it_ends():
    """A leg whose foot hangs from the root (IK feet): the shin, a leaf continuing the thigh past
    the ankle, ends at the foot's head and is not aimed; the foot, a leaf with nothing ahead of it,
    still is."""
    solid = np.zeros((20, 30, 40), dtype=bool)
    solid[8:12, 8:12, 2:30] = True  # the leg, up z
    solid[8:12, 8:20, 2:6] = True  # the foot, forward along y
    heads = np.array([[10.0, 10, 1], [10, 10, 28], [10, 10, 16], [10, 10, 4]])  # root, hip, knee, ankle
    parents = np.array([-1, 0, 1, 0])
    sources = np.array([False, True, True, True])
    segments = np.array([[heads[1], heads[2]], [heads[2], [10, 11, 2]], [heads[3], [10, 10, 7]]])
    owner = np.array([1, 2, 3])
    aim = np.array([False, True, True])
    moved, aimed = filaments.leaves_to_heads(segments, owner, aim, heads, parents, sources, solid)
    assert np.allclose(moved[1], [heads[2], heads[3]])
    assert aimed.tolist() == [False, False, True]
    assert np.array_equal(moved[[0, 2]], segments[[0, 2]])
    away = heads.copy()
    away[3] += (0, 8, 6)  # a foot 49 degrees off the shin's way
    assert filaments.leaves_to_heads(segments, owner, aim, away, parents, sources, solid)[1].tolist() == [
        False,
        True,
        True,
    ]


def test_the_surface_voxels_answer_the_distance_to_the_solid_as_a_distance_transform_does():
    rng = np.random.default_rng(3)
    solid = ndimage.binary_dilation(rng.random((30, 20, 25)) > 0.97, iterations=2)  # blobs, hollows, edges
    surface = filaments._surface(solid)
    assert surface.sum() < solid.sum()
    cells = np.argwhere(np.ones(solid.shape, dtype=bool))
    distance = np.where(solid.ravel(), 0.0, cKDTree(np.argwhere(surface)).query(cells)[0])
    assert np.array_equal(distance, ndimage.distance_transform_edt(~solid).ravel())
