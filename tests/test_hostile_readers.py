"""The small readers (BVH, SMD, JSON skeleton, OBJ/PLY/STL/OFF) on hostile files: each fails
with InvalidAsset or LimitExceeded naming what is wrong, before allocating what a file claims."""

import json
import struct

import numpy as np
import pytest

from tests import synthetic
from worker import formats
from worker.errors import InvalidAsset, LimitExceeded
from worker.formats import buffers, bvh, mesh, skeleton_json, smd
from worker.formats.ceilings import MAX_JOINTS

BVH_HEAD = (
    b"HIERARCHY\nROOT hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
)
SMD_HEAD = b'version 1\nnodes\n0 "root" -1\n1 "spine" 0\nend\nskeleton\ntime 0\n0 0 0 0 0 0 0\n1 0 1 0 0 0 0\nend\n'
SMD_TRIANGLE = b"triangles\nskin\n0 0 0 0 0 0 1 0 0 1\n0 1 0 0 0 0 1 1 0 1\n1 0 1 0 0 0 1 0 1 1\nend\n"


def joint_json(**head_or_tail) -> bytes:
    return json.dumps({"joints": [{"name": "root", "parent": None, "head": [0, 0, 0], **head_or_tail}]}).encode()


@pytest.mark.parametrize(
    ("data", "error", "message"),
    [
        (b"[" * 100_000 + b"]" * 100_000, InvalidAsset, "nests arrays and objects 100000 deep"),
        (b'{"joints": [{"name": "a", "head": [0, NaN, 0]}]}', InvalidAsset, "not a finite number"),
        (b'{"joints": [{"name": "a", "head": [0, 1e400, 0]}]}', InvalidAsset, "not a finite number"),
        (joint_json(tail=[0, 1e12, 0]), InvalidAsset, "coordinate of 1e\\+12"),
        (b'{"joints": [{"name": "a", "head": "up"}]}', InvalidAsset, "joints.0.head"),
        (b'{"joints": 5}', InvalidAsset, "joints"),
        (b"[1, 2]", InvalidAsset, "invalid"),
        (b'{"joints": [{"name": "a", "parent": "b", "head": [0, 0, 0]}]}', InvalidAsset, "unknown parent 'b'"),
        (
            json.dumps({"joints": [{"name": "j", "head": [0, 0, 0]} for _ in range(MAX_JOINTS + 1)]}).encode(),
            LimitExceeded,
            "skeleton JSON joints: 65,537",
        ),
    ],
)
def test_hostile_skeleton_json(data, error, message):
    with pytest.raises(error, match=message):
        skeleton_json.read(data)


@pytest.mark.parametrize(
    ("text", "depth"),
    [
        (b'{"a": "[[[{{{"}', 1),
        (b'{"a": "\\"[[[", "b": [[1]]}', 3),
        (b'{"a": "\\\\", "b": "[\\\\\\"]"}', 1),
        (b'["\\u005b", ["]]]]"]]', 2),
        (b'"[', 1),
    ],
)
def test_json_depth_counts_brackets_outside_strings_only(text, depth):
    """Brackets inside strings, escaped quotes (a backslash before a quote, two before a closing one);
    an unterminated string's brackets count, which errs on the safe side (the parser refuses it)."""
    assert buffers.json_depth(text) == depth


def test_skeleton_json_chain_listed_children_first_reads_in_linear_order():
    """A 10,000-joint chain listed leaf first: parents come first in the result."""
    chain = [{"name": f"j{k}", "parent": f"j{k - 1}" if k else None, "head": [0, k, 0]} for k in range(10_000)]
    skeleton = skeleton_json.read(json.dumps({"joints": chain[::-1]}).encode())
    assert skeleton.names == tuple(f"j{k}" for k in range(10_000))
    assert list(skeleton.parents) == list(range(-1, 9_999))


@pytest.mark.parametrize(
    ("data", "error", "message"),
    [
        (BVH_HEAD.replace(b"CHANNELS 6", b"CHANNELS -1"), InvalidAsset, "CHANNELS count is '-1'"),
        (BVH_HEAD.replace(b"CHANNELS 6", b"CHANNELS 2147483647"), InvalidAsset, "CHANNELS count is '2147483647'"),
        (BVH_HEAD.replace(b"Xposition", b"Wobble"), InvalidAsset, "channel 'Wobble'"),
        (BVH_HEAD, InvalidAsset, "1 '\\{' not closed"),
        (BVH_HEAD + b"}\n}\n", InvalidAsset, "'}' with no '\\{' open"),
        (BVH_HEAD.replace(b"OFFSET 0 0 0", b"OFFSET 0 nan 0") + b"}", InvalidAsset, "not a finite number"),
        (BVH_HEAD.replace(b"OFFSET 0 0 0", b"OFFSET 0 up 0") + b"}", InvalidAsset, "OFFSET is 'up'"),
        (BVH_HEAD.replace(b"OFFSET 0 0 0", b"OFFSET 0"), InvalidAsset, "OFFSET is 'CHANNELS'"),
        (b"HIERARCHY\nROOT", InvalidAsset, "ends right after 'ROOT'"),
        (b"HIERARCHY\n" + b"JOINT a {\n" * 100_000, LimitExceeded, "BVH nesting depth: 4,097"),
        (b"HIERARCHY\nEnd Site {\n}", InvalidAsset, "End Site outside any joint"),
    ],
)
def test_hostile_bvh(data, error, message):
    with pytest.raises(error, match=message):
        bvh.read(data)


@pytest.mark.parametrize(
    ("data", "error", "message"),
    [
        (SMD_HEAD.replace(b'1 "spine" 0', b'1 "spine" x'), InvalidAsset, 'is not `id "name" parent`'),
        (SMD_HEAD.replace(b'1 "spine" 0', b"1"), InvalidAsset, 'is not `id "name" parent`'),
        (SMD_HEAD.replace(b'1 "spine" 0', b'1 "spine" 7'), InvalidAsset, "has parent 7, which is not a node"),
        (SMD_HEAD.replace(b'1 "spine" 0', b'1 "spine" 1'), InvalidAsset, "has parent 1, which is not a node"),
        (SMD_HEAD.replace(b'1 "spine" 0', b'0 "spine" 0'), InvalidAsset, "node id 0 is listed twice"),
        (SMD_HEAD.replace(b"1 0 1 0 0 0 0", b"1 0 1 0"), InvalidAsset, "has 3 numbers after the id, not 6"),
        (SMD_HEAD.replace(b"1 0 1 0 0 0 0", b"1 0 inf 0 0 0 0"), InvalidAsset, "not a finite number"),
        (SMD_HEAD.replace(b"1 0 1 0 0 0 0", b"9 0 1 0 0 0 0"), InvalidAsset, "poses node 9"),
        (b"version 1\nnodes\n" + b'0 "a" -1\n' * 10**7, LimitExceeded, "SMD nodes block has more than 65,536 lines"),
    ],
)
def test_hostile_smd_skeleton(data, error, message):
    with pytest.raises(error, match=message):
        smd.read_skeleton(data)


@pytest.mark.parametrize(
    ("triangles", "message"),
    [
        (SMD_TRIANGLE.replace(b"1 0 1 0 0 0 1 0 1 1", b"1 0 1 0"), "has 4 fields; it needs 9"),
        (SMD_TRIANGLE.replace(b"1 0 1 0 0 0 1 0 1 1", b"1 0 x 0 0 0 1 0 1 1"), "not a number"),
        (SMD_TRIANGLE.replace(b"1 0 1 0 0 0 1 0 1 1", b"5 0 1 0 0 0 1 0 1 1"), "names bone 5"),
        (SMD_TRIANGLE.replace(b"1 0 1 0 0 0 1 0 1 1", b"1 0 1e300 0 0 0 1 0 1 1"), "coordinate of 1e\\+300"),
        (SMD_TRIANGLE.replace(b"1 0 1 0 0 0 1 0 1 1\n", b""), "3 lines; each triangle takes 4"),
    ],
)
def test_hostile_smd_triangles(triangles, message):
    with pytest.raises(InvalidAsset, match=message):
        smd.read(SMD_HEAD + triangles)


def test_well_formed_smd_still_reads():
    asset = smd.read(SMD_HEAD + SMD_TRIANGLE)
    assert asset.skeleton.names == ("root", "spine")
    np.testing.assert_allclose(asset.skeleton.heads[1], [0, 1, 0])
    assert asset.parts[0].vertices.shape == (3, 3)


def ply_header(vertices: int, faces: int, fmt: str = "binary_little_endian") -> bytes:
    return (
        f"ply\nformat {fmt} 1.0\nelement vertex {vertices}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {faces}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()


@pytest.mark.parametrize(
    ("file_type", "data", "error", "message"),
    [
        ("ply", ply_header(2**31, 1) + bytes(64), LimitExceeded, "PLY vertex count: 2,147,483,648"),
        ("ply", ply_header(1_000_000, 1) + bytes(64), InvalidAsset, "needing at least 12,000,001 bytes"),
        ("ply", ply_header(100_000, 0, "ascii") + b"0 0 0\n" * 10, InvalidAsset, "needing at least 600,000 bytes"),
        ("ply", b"ply\nformat ascii 1.0\nelement vertex 3\n", InvalidAsset, "no end_header"),
        ("ply", b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n", InvalidAsset, "`element NAME COUNT`"),
        ("off", b"OFF\n4000000000 1 0\n0 0 0\n", LimitExceeded, "OFF vertex count: 4,000,000,000"),
        ("off", b"OFF\n100000 1 0\n0 0 0\n", InvalidAsset, "more than its 21 bytes hold"),
        ("off", b"OFF\n-3 1 0\n0 0 0\n", InvalidAsset, "non-negative integers"),
        ("stl", bytes(80) + struct.pack("<I", 2**31) + bytes(50), LimitExceeded, "STL triangle count"),
        ("stl", bytes(80) + struct.pack("<I", 1000) + bytes(50), InvalidAsset, "declares 1,000 triangles"),
        ("obj", b"v 0 0 0\nv 1 0 0\nv 0 nan 0\nf 1 2 3\n", InvalidAsset, "not a finite number"),
        ("obj", b"v 0 0 0\nv 1 0 0\nv 0 1e30 0\nf 1 2 3\n", InvalidAsset, "coordinate of 1e\\+30"),
        ("obj", b"v 0 0 0\nv 1 0 0\n", InvalidAsset, "no triangles"),
    ],
)
def test_hostile_plain_meshes(file_type, data, error, message):
    with pytest.raises(error, match=message):
        mesh.to_glb(data, file_type)


@pytest.mark.parametrize("file_type", mesh.MESH_TYPES)
def test_well_formed_plain_meshes_still_convert(file_type):
    meshes, skel = synthetic.two_legged_figure()
    data = meshes[0].export(file_type=file_type)
    data = data.encode() if isinstance(data, str) else data
    skeleton = ("s.json", json.dumps(synthetic.skeleton_json(skel)).encode())
    asset = formats.read_asset(f"body.{file_type}", data, skeleton)
    assert sum(len(p.faces) for p in asset.parts) == len(meshes[0].faces)


def test_bvh_channel_names_in_any_case_still_read():
    skeleton = bvh.read(BVH_HEAD.replace(b"Xposition", b"XPOSITION").replace(b"Yrotation", b"yrotation") + b"}")
    assert skeleton.names == ("hips",)


def test_off_header_comments_do_not_hide_the_counts():
    box = synthetic.capsule((0, 0, 0), (0, 0, 1), 0.3).export(file_type="off").encode()
    mesh.to_glb(box.replace(b"OFF\n", b"OFF\n# counts follow\n", 1), "off")
