"""The engine on synthetic hard cases."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from bench import checks
from bench.models import artist_weights, densify, model_paths
from tests import synthetic
from tests.conftest import shared_model
from worker import formats, pipeline, weights
from worker.asset import Skeleton
from worker.errors import InvalidAsset, LimitExceeded
from worker.limits import Limits
from worker.params import SkinParams

PARAMS = SkinParams(resolution=64)


def _dense(asset, result) -> list[np.ndarray]:
    return [densify(w, len(asset.skeleton)) for w in result.weights]


def _check_clean(result, asset, max_influences):
    for part, w in zip(asset.parts, result.weights, strict=True):
        assert w.weights.shape[0] == len(part.vertices)
        assert np.isfinite(w.weights).all() and (w.weights >= 0).all()
        assert np.allclose(w.weights.sum(axis=1), 1)
        assert ((w.weights > 0).sum(axis=1) <= max_influences).all()


def test_feet_that_nearly_touch_stay_apart():
    meshes, skel = synthetic.two_legged_figure(gap=0.1)
    asset = synthetic.as_asset(meshes, skel)
    result = pipeline.skin(asset, SkinParams(resolution=96))
    _check_clean(result, asset, 4)
    left = _dense(asset, result)[2]
    right_bones = [skel.names.index(n) for n in ("upleg.R", "leg.R", "foot.R")]
    foot = meshes[2].vertices[:, 2] < 0.5
    assert left[foot][:, right_bones].max() == 0
    assert np.isin(left[foot].argmax(axis=1), [skel.names.index(n) for n in ("leg.L", "foot.L")]).all()


def test_head_bone_owns_the_head_despite_a_long_spine():
    meshes, skel = synthetic.two_legged_figure()
    asset = synthetic.as_asset(meshes, skel)
    head = _dense(asset, pipeline.skin(asset, PARAMS))[1]
    assert (head.argmax(axis=1) == skel.names.index("head")).mean() > 0.8


def test_end_site_takes_no_weight():
    meshes, skel = synthetic.two_legged_figure()
    asset = synthetic.as_asset(meshes, skel)
    dense = np.concatenate(_dense(asset, pipeline.skin(asset, PARAMS)))
    assert dense[:, skel.names.index("head_end")].max() == 0


def test_floating_island_gets_weights_and_is_counted():
    meshes, skel = synthetic.two_legged_figure()
    eyeball = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    eyeball.apply_translation((0.0, 0.6, 1.9))
    asset = synthetic.as_asset([*meshes, eyeball], skel)
    result = pipeline.skin(asset, PARAMS)
    _check_clean(result, asset, 4)
    assert result.report["island_vertices"] == len(eyeball.vertices)
    assert (_dense(asset, result)[-1].argmax(axis=1) == skel.names.index("head")).all()


def test_loose_eyeball_inside_the_head_binds_to_the_head():
    meshes, skel = synthetic.two_legged_figure()
    eyeball = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    eyeball.apply_translation((0.0, 0.08, 1.9))
    asset = synthetic.as_asset([*meshes, eyeball], skel)
    result = pipeline.skin(asset, PARAMS)
    assert result.report["island_vertices"] == 0
    assert (_dense(asset, result)[-1].argmax(axis=1) == skel.names.index("head")).all()


def test_mesh_with_a_hole_and_a_duplicate_inner_shell():
    meshes, skel = synthetic.two_legged_figure()
    torso = meshes[0]
    kept_faces = torso.faces[torso.triangles_center[:, 1] < 0.2]
    holed = trimesh.Trimesh(torso.vertices, kept_faces, process=False)
    holed.remove_unreferenced_vertices()
    inner = torso.copy()
    inner.apply_scale(0.9)
    inner.apply_translation(torso.centroid * 0.1)
    asset = synthetic.as_asset([holed, inner, *meshes[1:]], skel)
    result = pipeline.skin(asset, PARAMS)
    _check_clean(result, asset, 4)
    assert result.report["island_vertices"] == 0
    # The torso still fills as a solid: its weights are those of the whole, closed figure.
    holed_torso = _dense(asset, result)[0]
    whole = synthetic.as_asset(meshes, skel)
    whole_torso = _dense(whole, pipeline.skin(whole, PARAMS))[0][np.unique(kept_faces)]
    assert (holed_torso.argmax(axis=1) == whole_torso.argmax(axis=1)).mean() > 0.95
    assert np.abs(holed_torso - whole_torso).sum(axis=1).mean() < 0.05


def test_mirrored_sides_get_mirrored_weights():
    meshes, skel = synthetic.two_legged_figure(gap=0.1)
    mirror = np.array([-1.0, 1.0, 1.0])
    meshes[3] = trimesh.Trimesh(meshes[2].vertices * mirror, meshes[2].faces[:, ::-1], process=False)
    asset = synthetic.as_asset(meshes, skel)
    left, right = _dense(asset, pipeline.skin(asset, PARAMS))[2:4]
    match = cKDTree(meshes[3].vertices).query(meshes[2].vertices * mirror)
    assert match[0].max() < 1e-9
    swap = [skel.names.index(n.replace(".L", ".#").replace(".R", ".L").replace(".#", ".R")) for n in skel.names]
    assert np.abs(left - right[match[1]][:, swap]).max() < 0.02


@pytest.mark.parametrize("scale", [0.001, 1000.0])
def test_same_weights_at_any_scale(scale):
    meshes, skel = synthetic.two_legged_figure()
    base = _dense(synthetic.as_asset(meshes, skel), pipeline.skin(synthetic.as_asset(meshes, skel), PARAMS))
    scaled_meshes, scaled_skel = synthetic.two_legged_figure(scale=scale)
    asset = synthetic.as_asset(scaled_meshes, scaled_skel)
    scaled = _dense(asset, pipeline.skin(asset, PARAMS))
    for a, b in zip(base, scaled, strict=True):
        assert np.abs(a - b).max() < 1e-3


def test_bone_sticking_out_of_the_mesh_is_clipped_and_a_leaf_in_the_air_takes_no_weight():
    meshes, skel = synthetic.two_legged_figure()
    joints = [(n, int(p), tuple(h)) for n, p, h in zip(skel.names, skel.parents, skel.heads, strict=True)]
    joints[3] = ("head_end", 2, (0.0, 0.0, 2.6))  # the head bone now pokes out of the skull
    joints.append(("prop", 0, (0.0, 1.5, 1.0)))
    deform = [*list(skel.deform), True]
    skel2 = synthetic.skeleton(joints, deform)
    asset = synthetic.as_asset(meshes, skel2)
    result = pipeline.skin(asset, PARAMS)
    _check_clean(result, asset, 4)
    assert any("prop" in w and "in the air" in w for w in result.report["warnings"])
    assert max(part[:, skel2.names.index("prop")].max() for part in _dense(asset, result)) == 0
    head = _dense(asset, result)[1]
    assert (head.argmax(axis=1) == skel2.names.index("head")).mean() > 0.8


def _with_ground_root_and_ik_target(skel):
    """The figure's skeleton under a root on the floor between the feet, with an IK target in front of a foot."""
    joints = [("root", -1, (0.0, 0.0, -0.05))]
    joints += [(n, int(p) + 1, tuple(h)) for n, p, h in zip(skel.names, skel.parents, skel.heads, strict=True)]
    joints[1] = (joints[1][0], 0, joints[1][2])
    joints.append(("ik_foot.L", 0, (0.16, 0.4, 0.0)))
    return synthetic.skeleton(joints, [True, *skel.deform, True])


def test_ground_root_and_ik_target_take_no_weight():
    meshes, skel = synthetic.two_legged_figure()
    rig = _with_ground_root_and_ik_target(skel)
    asset = synthetic.as_asset(meshes, rig)
    result = pipeline.skin(asset, PARAMS)
    _check_clean(result, asset, 4)
    dense = np.concatenate(_dense(asset, result))
    assert dense[:, [rig.names.index("root"), rig.names.index("ik_foot.L")]].max() == 0
    assert any("root, ik_foot.L" in w for w in result.report["warnings"])
    assert (dense.argmax(axis=1) == rig.names.index("hips")).any()


def test_an_ik_foot_under_the_root_that_runs_along_the_foot_keeps_its_weight():
    """An animal's IK feet hang from the root on the floor and carry the feet in the artists' weights."""
    meshes, skel = synthetic.two_legged_figure()
    x = meshes[2].vertices[:, 0].mean()
    foot = trimesh.creation.box(extents=(0.2, 0.4, 0.1)).subdivide_to_size(0.04)
    foot.apply_translation((x, -0.15, 0.05))
    rig = _with_ground_root_and_ik_target(skel)
    joints = [(n, int(p), tuple(h)) for n, p, h in zip(rig.names, rig.parents, rig.heads, strict=True)]
    joints += [("foot_ik.L", 0, (x, 0.2, 0.02)), ("foot_ik.L_end", len(joints), (x, -0.3, 0.03))]
    rig = synthetic.skeleton(joints, [*rig.deform, True, False])
    asset = synthetic.as_asset([*meshes, foot], rig)
    result = pipeline.skin(asset, PARAMS)
    foot_weights = _dense(asset, result)[-1]
    toes = foot.vertices[:, 1] < -0.2
    assert (foot_weights[toes].argmax(axis=1) == rig.names.index("foot_ik.L")).mean() > 0.8
    assert any("root, ik_foot.L" in w for w in result.report["warnings"])


def test_a_root_just_below_the_body_that_carries_it_is_no_ground_bone():
    """A tank's root sits just below its hull: dropping it gave the whole hull to the turret."""
    hull = trimesh.creation.box(extents=(2.0, 1.0, 0.4)).subdivide_to_size(0.1)
    hull.apply_translation((0, 0, 0.4))
    turret = trimesh.creation.box(extents=(0.6, 0.6, 0.3)).subdivide_to_size(0.1)
    turret.apply_translation((0, 0, 0.75))
    wheels = [
        (f"wheel{i}", 0, (x, y, 0.3)) for i, (x, y) in enumerate([(-0.9, -0.4), (-0.9, 0.4), (0.9, -0.4), (0.9, 0.4)])
    ]
    rig = synthetic.skeleton(
        [("root", -1, (0.0, 0.0, 0.15)), ("turret", 0, (0.0, 0.0, 0.65)), ("turret_end", 1, (0.0, 0.0, 0.9)), *wheels],
        [True, True, False, True, True, True, True],
    )
    asset = synthetic.as_asset([hull, turret], rig)
    result = pipeline.skin(asset, PARAMS)
    assert not any("ground" in w for w in result.report["warnings"])
    hull_weights = _dense(asset, result)[0]
    middle = (np.abs(hull.vertices[:, 0]) < 0.5) & (hull.vertices[:, 2] < 0.5)
    assert (hull_weights[middle].argmax(axis=1) == 0).mean() > 0.8


def test_a_point_bone_under_a_lever_at_its_pivot_carries_the_base():
    """A prop's root at the very point where its lever starts heated a single voxel and got nothing."""
    base = trimesh.creation.box(extents=(0.6, 0.6, 0.1)).subdivide_to_size(0.05)
    base.apply_translation((0, 0, 0.05))
    handle = synthetic.capsule((0, 0, 0.1), (0.0, 0.2, 0.5), 0.04)
    rig = synthetic.skeleton(
        [("root", -1, (0.0, 0.0, 0.1)), ("lever", 0, (0.0, 0.0, 0.1)), ("lever_end", 1, (0.0, 0.2, 0.5))],
        [True, True, False],
    )
    asset = synthetic.as_asset([base, handle], rig)
    base_weights, handle_weights = _dense(asset, pipeline.skin(asset, PARAMS))
    assert (base_weights.argmax(axis=1) == 0).mean() > 0.8
    assert (handle_weights[handle.vertices[:, 2] > 0.2].argmax(axis=1) == 1).mean() > 0.9


def _chest() -> tuple[list[trimesh.Trimesh], Skeleton]:
    """A box and its lid, welded in the solid; the box bone ends at the hinge, the lid bone runs along the seam."""
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.45)).subdivide_to_size(0.05)
    box.apply_translation((0, 0, 0.225))
    lid = trimesh.creation.box(extents=(1.0, 0.8, 0.4)).subdivide_to_size(0.05)
    lid.apply_translation((0, 0, 0.652))  # apart in the mesh, fused in the solid
    rig = synthetic.skeleton(
        [
            ("Chest_Bottom", -1, (0.0, 0.0, 0.15)),
            ("Chest_Top", 0, (0.0, 0.38, 0.45)),
            ("Chest_Top_end", 1, (0.0, 0.05, 0.47)),
        ],
        [True, True, False],
    )
    return [box, lid], rig


def test_a_lid_named_after_its_bone_follows_it_where_the_box_bone_out_heats_it():
    """The zoo's chest: the box bone's longer filament out-heated the lid, whose bone lies on the
    seam; the artist named each object after the bone it follows."""
    meshes, rig = _chest()
    unnamed = synthetic.as_asset(meshes, rig)
    assert (_dense(unnamed, pipeline.skin(unnamed, PARAMS))[1].argmax(axis=1) == 0).mean() > 0.5
    named = synthetic.as_asset(meshes, rig, ("Chest_Bottom", "Chest_Top.001"))
    box_weights, lid_weights = _dense(named, pipeline.skin(named, PARAMS))
    assert np.allclose(lid_weights[:, 1], 1) and (box_weights.argmax(axis=1) == 0).all()
    off = _dense(named, pipeline.skin(named, PARAMS.model_copy(update={"rigid_parts": "off"})))[1]
    assert (off.argmax(axis=1) == 0).mean() > 0.5


def test_an_object_named_after_a_bone_keeps_the_heat_where_its_piece_holds_another_bones_filament():
    """A one-object prop named after its lever bone: the base holds the root's filament and stays the root's."""
    base = trimesh.creation.box(extents=(0.6, 0.6, 0.1)).subdivide_to_size(0.05)
    base.apply_translation((0, 0, 0.05))
    handle = synthetic.capsule((0, 0, 0.1), (0.0, 0.2, 0.5), 0.04)
    rig = synthetic.skeleton(
        [("root", -1, (-0.25, 0.0, 0.05)), ("lever", 0, (0.0, 0.0, 0.1)), ("lever_end", 1, (0.0, 0.2, 0.5))],
        [True, True, False],
    )
    asset = synthetic.as_asset([base, handle], rig, ("lever", "lever"))
    base_weights, handle_weights = _dense(asset, pipeline.skin(asset, PARAMS))
    assert (base_weights.argmax(axis=1) == 0).mean() > 0.8
    assert (handle_weights[handle.vertices[:, 2] > 0.2].argmax(axis=1) == 1).mean() > 0.9


def test_rigid_parts_bind_a_plate_to_one_bone_and_keep_a_sleeve_over_a_joint_blended():
    meshes, skel = synthetic.two_legged_figure()
    x = meshes[2].vertices[:, 0].mean()
    plate = trimesh.creation.box(extents=(0.1, 0.3, 0.15)).subdivide_to_size(0.04)
    plate.apply_translation((x, -0.12, 0.75))  # on the front of the left thigh, apart from it
    sleeve = synthetic.capsule((x, 0, 0.3), (x, 0, 0.7), 0.14)  # over the left knee
    asset = synthetic.as_asset([*meshes, plate, sleeve], skel)
    result = pipeline.skin(asset, PARAMS)
    plate_weights, sleeve_weights = _dense(asset, result)[4:]
    assert np.allclose(plate_weights.max(axis=1), 1) and len(set(plate_weights.argmax(axis=1))) == 1
    assert (sleeve_weights.max(axis=1) < 0.9).mean() > 0.1
    blended = _dense(asset, pipeline.skin(asset, PARAMS.model_copy(update={"rigid_parts": "off"})))[4]
    assert (blended.max(axis=1) < 0.99).any()


def test_a_foot_pad_follows_the_ik_foot_whose_head_it_holds_and_a_chained_foot_keeps_its_blend():
    """A game robot's IK foot hangs from the root, its head where the leg's last bone ends in the
    pad; the leg's longer filament out-heated it over half the pad, which the artist binds to the
    foot. A foot chained to the leg keeps the heat's blend with it (the Adventurer's shoes)."""
    leg = synthetic.capsule((0, 0, 0.1), (0, 0, 1.0), 0.1)
    pad = trimesh.creation.box(extents=(0.5, 0.5, 0.12)).subdivide_to_size(0.05)
    pad.apply_translation((0, 0, 0.06))
    for foot_parent, rigid in ((0, True), (1, False)):
        rig = synthetic.skeleton(
            [
                ("root", -1, (0.6, 0.0, 0.0)),
                ("leg", 0, (0.0, 0.0, 1.0)),
                ("leg_end", 1, (0.0, 0.0, 0.06)),
                ("foot", foot_parent, (0.0, 0.0, 0.06)),
                ("foot_end", 3, (0.2, 0.0, 0.06)),
            ],
            [True, True, False, True, False],
        )
        asset = synthetic.as_asset([leg, pad], rig)
        leg_weights, pad_weights = _dense(asset, pipeline.skin(asset, PARAMS))
        assert (leg_weights.argmax(axis=1) == 1).all()
        assert np.allclose(pad_weights[:, 3], 1) == rigid
        assert rigid or (pad_weights.max(axis=1) < 0.99).mean() > 0.5


def test_a_spike_traps_base_follows_its_root_a_point_bone_at_the_spikes_pivot():
    """The zoo's spike trap: its root starts where the spikes bone does, inside the base, and gets
    no seed voxel of its own; the base took the spikes' heat, where the artist binds it to the root."""
    path = next(p for p in model_paths("zoo") if p.stem == "platformer_game-Hazard_SpikeTrap")
    asset = formats.gltf.read(path.read_bytes())
    bound = np.concatenate(_dense(asset, pipeline.skin(asset, PARAMS))).argmax(axis=1)
    vertices = np.concatenate([p.vertices for p in asset.parts])
    offsets = np.cumsum([0] + [len(p.vertices) for p in asset.parts[:-1]])
    faces = np.concatenate([p.faces + o for p, o in zip(asset.parts, offsets, strict=True)])
    pieces = weights.loose_pieces(vertices, faces)
    base = pieces == np.bincount(pieces).argmax()
    names = asset.skeleton.names
    assert (bound[base] == names.index("Root")).all() and (bound[~base] == names.index("Spikes")).all()


def test_the_zoo_chests_lid_follows_the_bone_its_object_is_named_after():
    path = next(p for p in model_paths("zoo") if p.stem == "platformer_game-Chest")
    asset = formats.gltf.read(path.read_bytes())
    assert {p.object_name for p in asset.parts} == {"Chest_Bottom", "Chest_Top"}
    bound = np.concatenate(_dense(asset, pipeline.skin(asset, PARAMS))).argmax(axis=1)
    artist = np.concatenate(artist_weights(asset)).argmax(axis=1)
    assert (bound == artist).all()


def test_the_zoo_tanks_track_links_follow_the_bones_whose_ends_they_hold():
    """Each link of a tank's track is a piece that holds the end node of its track bone, which
    starts in the air inside the track's loop or in a wheel: the heat split the links between
    neighbouring bones and the hull's root (0.46 of their vertices on the artist's bone at 64)."""
    path = next(p for p in model_paths("zoo") if p.stem == "tank-Tank")
    asset = formats.gltf.read(path.read_bytes())
    links = np.concatenate([np.full(len(p.vertices), p.object_name.startswith("TrackMesh")) for p in asset.parts])
    bound = np.concatenate(_dense(asset, pipeline.skin(asset, PARAMS))).argmax(axis=1)
    artist = np.concatenate(artist_weights(asset)).argmax(axis=1)
    assert (bound[links] == artist[links]).mean() > 0.85


def test_a_wasps_head_and_thorax_keep_their_bones_when_its_neck_reaches_for_wings_and_abdomen():
    """The zoo's wasp hangs its wings and abdomen from the neck: the neck's segments to them ran
    through the head and back through the thorax, and took them from their own bones."""
    path = next(p for p in model_paths("zoo") if p.stem == "easy_enemies-Wasp")
    asset = formats.gltf.read(path.read_bytes())
    bound = np.concatenate(_dense(asset, pipeline.skin(asset, PARAMS))).argmax(axis=1)
    artist = np.concatenate(artist_weights(asset)).argmax(axis=1)
    for bone, share in (("Head", 0.85), ("Thorax", 0.9)):
        mine = artist == asset.skeleton.names.index(bone)
        assert (bound[mine] == asset.skeleton.names.index(bone)).mean() > share, bone


def test_a_skeleton_wholly_off_the_mesh_still_binds_it():
    meshes, skel = synthetic.two_legged_figure()
    away = synthetic.skeleton(
        [
            (n, int(p), tuple(h + np.array([3.0, 0, 0])))
            for n, p, h in zip(skel.names, skel.parents, skel.heads, strict=True)
        ],
        list(skel.deform),
    )
    asset = synthetic.as_asset(meshes, away)
    result = pipeline.skin(asset, PARAMS)
    _check_clean(result, asset, 4)
    assert any("bound to its nearest surface" in w for w in result.report["warnings"])


def test_two_hundred_joints():
    tube = synthetic.capsule((0, 0, 0), (0, 0, 20), 0.5)
    joints = [(f"j{i}", i - 1, (0.0, 0.0, 0.1 * i)) for i in range(201)]
    asset = synthetic.as_asset([tube], synthetic.skeleton(joints))
    result = pipeline.skin(asset, SkinParams(resolution=256, max_influences=8))
    _check_clean(result, asset, 8)
    dense = _dense(asset, result)[0]
    height = tube.vertices[:, 2]
    middle = (height > 1) & (height < 19)
    expected = np.clip(np.floor(height[middle] / 0.1), 0, 200)
    assert np.abs(dense[middle].argmax(axis=1) - expected).mean() < 2


def test_exclude_bones_and_per_bone_sharpness():
    meshes, skel = synthetic.two_legged_figure()
    asset = synthetic.as_asset(meshes, skel)
    params = SkinParams(resolution=64, exclude_bones=["spine"], bone_sharpness={"head": 6.0, "nope": 2.0})
    result = pipeline.skin(asset, params)
    assert np.concatenate(_dense(asset, result))[:, skel.names.index("spine")].max() == 0
    assert any("nope" in w for w in result.report["warnings"])


def test_bone_patterns_exclude_and_sharpen_by_shell_pattern():
    meshes, skel = synthetic.two_legged_figure()
    asset = synthetic.as_asset(meshes, skel)
    params = SkinParams(resolution=64, exclude_bones=["*.R", "x*"], bone_sharpness={"*leg*": 1.0, "upleg.L": 16.0})
    result = pipeline.skin(asset, params)
    dense = np.concatenate(_dense(asset, result))
    right = [skel.names.index(n) for n in ("upleg.R", "leg.R", "foot.R")]
    assert dense[:, right].max() == 0
    assert pipeline._sharpness_of("leg.L", params) == 1.0 and pipeline._sharpness_of("upleg.L", params) == 16.0
    assert pipeline._sharpness_of("head", params) == params.sharpness
    warnings = result.report["warnings"]
    assert any("x*" in w for w in warnings) and not any("*.R" in w for w in warnings)


def test_everything_excluded_is_a_clear_error():
    meshes, skel = synthetic.two_legged_figure()
    with pytest.raises(InvalidAsset, match="no deforming bone"):
        pipeline.skin(synthetic.as_asset(meshes, skel), SkinParams(exclude_bones=list(skel.names)))


def test_a_mesh_of_degenerate_triangles_is_a_clear_error():
    """The fuzzer's RiggedSimple with every triangle's corners on one line filled no voxel, and
    binding its bones to the nearest surface found none."""
    meshes, skel = synthetic.two_legged_figure()
    flat = meshes[0].copy()
    flat.faces[:, 2] = flat.faces[:, 1]
    asset = synthetic.as_asset([flat], skel)
    with pytest.raises(InvalidAsset, match="degenerate"):
        pipeline.skin(asset, PARAMS)


def test_report_has_times_memory_and_counts():
    meshes, skel = synthetic.two_legged_figure()
    progress = []
    result = pipeline.skin(synthetic.as_asset(meshes, skel), PARAMS, lambda s, f: progress.append((s, f)))
    report = result.report
    assert set(report["stages"]) == set(pipeline.STAGES)
    assert all(s["seconds"] >= 0 and s["peak_mib"] > 0 for s in report["stages"].values())
    assert report["solid_voxels"] > 0 and report["resolution"] == 64
    assert progress[-1] == ("weights", 1.0)
    assert [f for _, f in progress] == sorted(f for _, f in progress)


def test_the_heat_solve_reports_progress_as_it_converges():
    meshes, skel = synthetic.two_legged_figure()
    progress = []
    pipeline.skin(synthetic.as_asset(meshes, skel), SkinParams(resolution=96), lambda s, f: progress.append((s, f)))
    start, end = (sum(pipeline._STAGE_SHARE[s] for s in pipeline.STAGES[:i]) for i in (2, 3))
    inside = [f for s, f in progress if s == "diffuse" and start < f < end]
    assert len(inside) >= 3 and inside == sorted(inside)


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="peak memory resets only on Linux")
def test_each_stage_reports_its_own_peak_memory():
    stages = pipeline._Stages(lambda s, f: None, {"stages": {}})
    with stages.run("voxelize"):
        big = np.ones(2**26)  # 512 MiB, touched
        del big
    with stages.run("filaments"):
        pass
    peaks = {name: s["peak_mib"] for name, s in stages.report["stages"].items()}
    assert peaks["voxelize"] >= 512
    assert peaks["filaments"] < peaks["voxelize"] - 400


def test_joint_count_over_the_limit_is_refused_before_any_work():
    joints = [(f"j{i}", i - 1, (0.0, 0.0, 0.01 * i)) for i in range(Limits().max_joints + 1)]
    meshes, _ = synthetic.two_legged_figure()
    with pytest.raises(LimitExceeded, match="joints"):
        pipeline.skin(synthetic.as_asset(meshes, synthetic.skeleton(joints)), PARAMS)


def test_memory_refusal_names_a_resolution_or_says_none_fits():
    with pytest.raises(
        LimitExceeded, match=r"would need about 1,526 MiB of memory; at most 512 MiB is allowed: ask for resolution 165"
    ):
        pipeline.check_memory(1526, "the solve", 256, 2.5, 512)
    with pytest.raises(LimitExceeded, match="split the model"):
        pipeline.check_memory(762_939, "the solve", 512, 2.5, 512)
    pipeline.check_memory(1, "the solve", 64, 2.5, 512)


def test_a_grid_too_big_for_the_memory_limit_is_refused_before_voxelizing():
    ball = synthetic.capsule((0, 0, 0), (0, 0, 0.1), 1.0)  # a 517^3 grid: 3.7 GB of temporaries
    asset = synthetic.as_asset([ball], synthetic.skeleton([("root", -1, (0.0, 0.0, 0.0))]))
    with pytest.raises(LimitExceeded, match=r"the voxel grid would need about .* ask for resolution"):
        pipeline.skin(asset, SkinParams(resolution=512), limits=Limits(max_job_memory_mb=256))


def _figure_with_tails(tail_of) -> tuple[bytes, bytes]:
    """The figure as an OBJ plus a JSON skeleton whose deforming joints carry `tail_of(name, head)`."""
    meshes, skel = synthetic.two_legged_figure()
    spec = synthetic.skeleton_json(skel)
    for joint in spec["joints"]:
        tail = tail_of(joint["name"], np.asarray(joint["head"])) if joint["deform"] else None
        if tail is not None:
            joint["tail"] = [float(v) for v in tail]
    mesh = trimesh.util.concatenate(meshes).export(file_type="obj").encode()
    return mesh, json.dumps(spec).encode()


def _dominant(mesh: bytes, skeleton: bytes) -> tuple[np.ndarray, dict]:
    asset = formats.read_asset("figure.obj", mesh, ("figure.json", skeleton))
    result = pipeline.skin(asset, PARAMS)
    names = np.array(asset.skeleton.names)
    return names[np.concatenate(_dense(asset, result)).argmax(axis=1)], result.report


def test_arbitrary_blender_tails_do_not_change_the_weights_and_meaningful_ones_are_kept():
    """After Blender's default import, tails are 1 cm stubs pointing up, or 5 m long on the hips."""
    plain, _ = _dominant(*_figure_with_tails(lambda name, head: None))
    stubs, report = _dominant(
        *_figure_with_tails(lambda name, head: head + np.array([0, 0, 5.0] if name == "hips" else [0, 0.01, 0.01]))
    )
    assert (stubs == plain).mean() > 0.98
    assert "hips.tail" in report["ignored_end_sites"] and "foot.L.tail" in report["ignored_end_sites"]
    up_the_skull = np.array([0, 0, 0.3])
    kept, report = _dominant(*_figure_with_tails(lambda name, head: head + up_the_skull if name == "head" else None))
    assert "head.tail" not in report.get("ignored_end_sites", []) and (kept == plain).mean() > 0.98


def test_a_tail_that_turns_back_up_its_limb_is_ignored():
    """Blender's glTF importer points a leaf's tail along the joint's local Y, often back up the limb
    (the Fox's hands and feet): inside the body and long, yet it would lay the foot along the shin."""
    plain, _ = _dominant(*_figure_with_tails(lambda name, head: None))
    back_up = np.array([0, 0, 0.3])
    turned, report = _dominant(*_figure_with_tails(lambda name, head: head + back_up if name == "foot.L" else None))
    assert "foot.L.tail" in report["ignored_end_sites"]
    assert (turned == plain).mean() > 0.98


def test_seams_hold_and_no_heat_crosses_a_gap(shared_models):
    """Checks that need no artist: split vertices get one weight, and no bone reaches across air."""
    asset = formats.read_asset("c.glb", shared_model(shared_models, "CesiumMan").read_bytes())
    meshes, skel = synthetic.two_legged_figure()
    apart = synthetic.capsule((1.5, 0, 0.5), (1.5, 0, 1.0), 0.1)  # a piece no filament reaches
    for case in (asset, synthetic.as_asset([*meshes, apart], skel)):
        result = pipeline.skin(case, PARAMS, keep_volume=True)
        vertices = np.concatenate([p.vertices for p in case.parts])
        weights = np.concatenate(_dense(case, result))
        assert checks.torn_seam_vertices(vertices, weights) == 0
        assert checks.bled_vertices(result.volume, vertices, weights) == 0
        assert checks.strongest_is_nearest_through_solid(result.volume, vertices, weights) > 0.8
