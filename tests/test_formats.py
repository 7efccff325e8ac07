"""Readers and writers: round trips of the shared models and the other input kinds."""

import json

import numpy as np
import pytest
import trimesh

from bench.models import model_paths
from tests import synthetic
from tests.conftest import shared_model, validate_gltf
from worker import formats
from worker.errors import InvalidAsset, UnsupportedFormat
from worker.formats import gltf, smd
from worker.local import pack_weights, skin_files, unpack_weights, write_later
from worker.params import SkinParams

FAST = SkinParams(resolution=48)
ZOO_ROUND_TRIPS = 4
"""The smallest zoo files (props with two or three bones, a skull) join the shared models' round
trip: other exporters' layouts at a fraction of a second each."""
ROUND_TRIP_MODELS = model_paths() + sorted(model_paths("zoo"), key=lambda p: p.stat().st_size)[:ZOO_ROUND_TRIPS]


def _doc(data: bytes) -> gltf.Document:
    return gltf.load_document(data)


def _accessor_bytes(document: gltf.Document, index: int) -> bytes:
    return gltf.read_accessor(document, index).tobytes()


def _errors(report: dict) -> set[tuple[str, str]]:
    return {(m["code"], m.get("pointer", "")) for m in report["messages"] if m["severity"] == 0}


@pytest.mark.parametrize("path", ROUND_TRIP_MODELS, ids=lambda p: p.stem)
def test_model_round_trip_keeps_everything_but_the_weights(path, tmp_path):
    original = path.read_bytes()
    out = skin_files((path.name, original), FAST)
    report = validate_gltf(out.data, tmp_path)
    # No error of our own: a zoo file may bring one (the Skull's skin names a skeleton node that
    # is not its joints' common root), and it stays as it was.
    assert _errors(report) <= _errors(validate_gltf(original, tmp_path))
    before, after = _doc(original), _doc(out.data)
    # The new weights take the old ones' place: nothing stale is left behind, nothing grows.
    assert len(after.json["accessors"]) == len(before.json["accessors"])
    assert len(after.json["bufferViews"]) == len(before.json["bufferViews"])
    assert len(after.blob) <= len(before.blob)
    assert not [m for m in report["messages"] if m["code"] == "UNUSED_OBJECT" and "/accessors/" in m["pointer"]]
    for key in ("nodes", "materials", "animations", "images", "textures", "skins", "scenes", "asset"):
        if key == "skins":
            for a, b in zip(before.json.get(key, []), after.json.get(key, []), strict=True):
                assert a["joints"] == b["joints"]
            continue
        assert before.json.get(key) == after.json.get(key), key
    for mesh_before, mesh_after in zip(before.json["meshes"], after.json["meshes"], strict=True):
        for prim_before, prim_after in zip(mesh_before["primitives"], mesh_after["primitives"], strict=True):
            for name, index in prim_before["attributes"].items():
                if name.startswith(("JOINTS_", "WEIGHTS_")):
                    continue
                assert prim_after["attributes"][name] == index
                assert _accessor_bytes(before, index) == _accessor_bytes(after, index)
            assert prim_after.get("indices") == prim_before.get("indices")
            count = after.json["accessors"][prim_after["attributes"]["POSITION"]]["count"]
            weights = gltf.read_accessor(after, prim_after["attributes"]["WEIGHTS_0"])
            joints = gltf.read_accessor(after, prim_after["attributes"]["JOINTS_0"])
            assert len(weights) == count
            assert np.allclose(weights.sum(axis=1), 1, atol=1e-6)
            for row_j, row_w in zip(joints, weights, strict=True):
                used = row_j[row_w > 0]
                assert len(set(used.tolist())) == len(used)


def test_old_weights_read_by_anything_else_are_left_alone(shared_models, validator):
    document = _doc(shared_model(shared_models, "CesiumMan").read_bytes())
    primitive = document.json["meshes"][0]["primitives"][0]
    old_weights = primitive["attributes"]["WEIGHTS_0"]
    document.json["accessors"].append(dict(document.json["accessors"][old_weights]))  # same bytes, twice
    primitive["attributes"]["_WEIGHTS_COPY"] = len(document.json["accessors"]) - 1
    before = gltf.read_accessor(document, old_weights).copy()
    out = _doc(skin_files(("aliased.glb", gltf.pack_glb(document)), FAST).data)
    validator(gltf.pack_glb(out))
    attributes = out.json["meshes"][0]["primitives"][0]["attributes"]
    assert attributes["WEIGHTS_0"] != old_weights
    assert np.array_equal(gltf.read_accessor(out, attributes["_WEIGHTS_COPY"]), before)


def test_smd_round_trip_caps_links_at_three(shared_models):
    cesium = shared_model(shared_models, "CesiumMan")
    first = skin_files((cesium.name, cesium.read_bytes()), FAST, "smd")
    assert any("capped at 3" in w for w in first.report["warnings"])
    asset = smd.read(first.data)
    assert len(asset.skeleton) == 19
    again = skin_files(("cesium.smd", first.data), FAST)
    assert again.fmt == "smd"
    lines = again.data.decode().split("triangles\n")[1].splitlines()
    corners = [line.split() for line in lines if len(line.split()) > 9]
    assert len(corners) == len(asset.parts[0].vertices)
    for corner in corners:
        links = int(corner[9])
        assert 1 <= links <= 3
        assert abs(sum(float(w) for w in corner[11::2]) - 1) < 1e-4


def test_gltf_node_rotations_match_scipys_of_any_quaternion():
    from scipy.spatial.transform import Rotation

    quaternions = np.random.default_rng(5).normal(size=(200, 4)) * np.array([[1], [1e-3], [1e3], [1]] * 50)
    quaternions[:4] = [[0, 0, 0, 1], [1, 0, 0, 0], [0, 0, 0, -2], [0, 1e-3, 0, 0]]
    expected = Rotation.from_quat(quaternions).as_matrix()
    assert np.allclose(gltf.quaternion_matrices(quaternions), expected, atol=1e-12)


def test_smd_angles_are_the_rotation_of_any_bind_matrix():
    for angles in np.random.default_rng(3).uniform(-1.5, 1.5, (50, 3)):
        rotation = smd.euler_to_matrix(angles)
        assert np.allclose(smd.euler_to_matrix(smd.matrix_to_euler(rotation)), rotation)
        assert np.allclose(smd.euler_to_matrix(smd.matrix_to_euler(0.01 * rotation)), rotation)  # scale dropped
        assert np.allclose(smd.euler_to_matrix(smd.matrix_to_euler(-rotation)), rotation)  # a mirror's image
    locked = smd.euler_to_matrix(np.array([0.3, np.pi / 2, 0.2]))
    assert np.allclose(smd.euler_to_matrix(smd.matrix_to_euler(locked)), locked)
    assert smd.matrix_to_euler(np.zeros((3, 3))).tolist() == [0, 0, 0]


def test_obj_with_json_skeleton_becomes_a_skinned_glb(tmp_path, validator):
    meshes, skel = synthetic.two_legged_figure()
    obj = trimesh.util.concatenate(meshes).export(file_type="obj").encode()
    skeleton = json.dumps(synthetic.skeleton_json(skel)).encode()
    out = skin_files(("figure.obj", obj), FAST, skeleton=("figure.json", skeleton))
    validator(out.data)
    doc = _doc(out.data).json
    assert len(doc["skins"]) == 1
    assert [doc["nodes"][n]["name"] for n in doc["skins"][0]["joints"]] == [
        n for n, d in zip(skel.names, skel.deform, strict=True) if d
    ]


def test_an_objs_object_names_name_no_bone():
    """trimesh merges an OBJ's objects into one named after the first, which would bind every
    piece that holds no filament to that bone."""
    meshes, skel = synthetic.two_legged_figure()
    first = skel.names[1]
    obj = f"o {first}\n".encode() + trimesh.util.concatenate(meshes).export(file_type="obj").encode()
    skeleton = json.dumps(synthetic.skeleton_json(skel)).encode()
    asset = formats.read_asset("figure.obj", obj, ("figure.json", skeleton))
    assert gltf.read(formats.mesh.to_glb(obj, "obj"), skeleton=asset.skeleton).parts[0].object_name == first
    assert {p.object_name for p in asset.parts} == {""}


BVH = b"""HIERARCHY
ROOT hips
{
  OFFSET 0 1.0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT spine
  {
    OFFSET 0 0.4 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 0.5 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.033
0 0 0 0 0 0 0 0 0
"""


def test_bvh_skeleton_with_ply_mesh(validator):
    body = synthetic.capsule((0, 1.0, 0), (0, 1.8, 0), 0.2)
    ply = body.export(file_type="ply")
    skeleton = formats.read_skeleton("rig.bvh", BVH)
    assert skeleton.names == ("hips", "spine", "spine_end")
    assert list(skeleton.deform) == [True, True, False]
    assert np.allclose(skeleton.heads[2], [0, 1.9, 0])
    out = skin_files(("body.ply", ply), FAST, skeleton=("rig.bvh", BVH))
    validator(out.data)


def test_gltf_without_skin_uses_the_largest_mesh_free_tree(shared_models, validator):
    rigged = shared_model(shared_models, "RiggedSimple")
    document = _doc(rigged.read_bytes())
    for node in document.json["nodes"]:
        node.pop("skin", None)
    document.json.pop("skins")
    out = skin_files(("plain.glb", gltf.pack_glb(document)), FAST)
    validator(out.data)
    doc = _doc(out.data).json
    assert [doc["nodes"][n]["name"] for n in doc["skins"][0]["joints"]] == ["Bone", "Bone.001"]
    with pytest.raises(InvalidAsset, match="skeleton_root"):
        skin_files(("plain.glb", gltf.pack_glb(document)), FAST.model_copy(update={"skeleton_root": "nope"}))


def test_gltf_with_external_bin(shared_models, validator):
    fox = shared_model(shared_models, "Fox")
    document = _doc(fox.read_bytes())
    document.json["buffers"][0]["uri"] = "fox.bin"
    text = json.dumps(document.json).encode()
    out = skin_files(("fox.gltf", text), FAST, resources={"fox.bin": bytes(document.blob)})
    validator(out.data)
    with pytest.raises(InvalidAsset, match=r"fox\.bin"):
        skin_files(("fox.gltf", text), FAST)


def test_skeleton_schema_file_is_current():
    assert json.loads(formats.skeleton_json.SCHEMA_PATH.read_text()) == formats.skeleton_json.schema()


@pytest.mark.parametrize(
    ("name", "data", "message"),
    [
        ("empty.glb", b"", "empty"),
        ("notes.txt", b"hello there", "not a format"),
        ("cut.glb", b"glTF\x02\x00\x00\x00\xff\xff\x00\x00", "truncated"),
        ("bad.gltf", b'{"asset": {"version": "1.0"}}', "2.0"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\n", "no triangles"),
    ],
)
def test_bad_inputs_are_clear_errors(name, data, message):
    skeleton = ("s.json", json.dumps(synthetic.skeleton_json(synthetic.two_legged_figure()[1])).encode())
    with pytest.raises((InvalidAsset, UnsupportedFormat), match=message):
        skin_files((name, data), FAST, skeleton=skeleton if name.endswith(".obj") else None)


def test_accessor_past_its_data_is_rejected(shared_models):
    glb = synthetic.glb_with_overlong_accessor(shared_model(shared_models, "SimpleSkin").read_bytes())
    with pytest.raises(InvalidAsset, match="past the end"):
        skin_files(("big.glb", glb), FAST)


def test_smd_cannot_hold_more_than_128_bones():
    tube = synthetic.capsule((0, 0, 0), (0, 0, 20), 0.5)
    joints = [(f"j{i}", i - 1, (0.0, 0.0, 0.1 * i)) for i in range(150)]
    skeleton = json.dumps(synthetic.skeleton_json(synthetic.skeleton(joints))).encode()
    with pytest.raises(UnsupportedFormat, match="smd"):
        skin_files(("tube.obj", tube.export(file_type="obj").encode()), FAST, "smd", skeleton=("s.json", skeleton))


def test_gltf_with_no_skin_and_no_free_node_tree_says_no_skeleton(shared_models):
    document = _doc(shared_model(shared_models, "SimpleSkin").read_bytes())
    document.json["nodes"] = [{"mesh": 0}]
    document.json["scenes"] = [{"nodes": [0]}]
    document.json.pop("skins")
    document.json.pop("animations", None)
    with pytest.raises(InvalidAsset, match="no skeleton found"):
        skin_files(("bare.glb", gltf.pack_glb(document)), FAST)


def test_more_than_four_influences_write_joints_1_and_stay_valid(shared_models, validator):
    cesium = shared_model(shared_models, "CesiumMan")
    out = skin_files(
        (cesium.name, cesium.read_bytes()), FAST.model_copy(update={"max_influences": 8, "sharpness": 1.0})
    )
    validator(out.data)
    document = _doc(out.data)
    attributes = document.json["meshes"][0]["primitives"][0]["attributes"]
    assert {"JOINTS_0", "WEIGHTS_0", "JOINTS_1", "WEIGHTS_1"} <= set(attributes)
    weights = np.hstack([gltf.read_accessor(document, attributes[f"WEIGHTS_{n}"]) for n in (0, 1)])
    assert np.allclose(weights.sum(axis=1), 1, atol=1e-6) and ((weights > 0).sum(axis=1) > 4).any()
    # Re-skinned with 4 influences, the second set stays in place, all zero, and nothing is orphaned.
    again = skin_files(("eight.glb", out.data), FAST)
    report = validator(again.data)
    redone = _doc(again.data)
    assert len(redone.json["accessors"]) == len(document.json["accessors"])
    assert not [m for m in report["messages"] if m["code"] == "UNUSED_OBJECT" and "/accessors/" in m["pointer"]]
    second = redone.json["meshes"][0]["primitives"][0]["attributes"]
    assert not gltf.read_accessor(redone, second["WEIGHTS_1"]).any()
    assert np.allclose(gltf.read_accessor(redone, second["WEIGHTS_0"]).sum(axis=1), 1, atol=1e-6)


def test_the_smd_cap_is_a_warning_only_when_smd_is_asked_for(shared_models):
    cesium = shared_model(shared_models, "CesiumMan")
    own = skin_files((cesium.name, cesium.read_bytes()), FAST)
    fbx_too = ("fbx",) if formats.fbx.can_write() else ()  # on demand, by Blender
    assert set(own.files) == {"glb"} and own.formats == ("glb", *fbx_too, "json", "smd")
    assert "smd" in own.report["format_notes"] and not any("SMD" in w for w in own.report["warnings"])
    smd_only = skin_files((cesium.name, cesium.read_bytes()), FAST, "smd")
    assert any("capped at 3 in the SMD" in w for w in smd_only.report["warnings"])


def test_only_the_asked_format_is_written_and_others_later_give_the_same_bytes(shared_models):
    cesium = shared_model(shared_models, "CesiumMan")
    files = (cesium.name, cesium.read_bytes())
    every = skin_files(files, FAST, ("glb", "json", "smd"))
    assert list(every.files) == ["glb", "json", "smd"]
    kept = unpack_weights(pack_weights(every.weights))
    for fmt in every.files:
        assert write_later(files, FAST, kept, fmt) == every.files[fmt]
