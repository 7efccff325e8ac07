"""Files made to break the readers: each case found by an attacker's run, now a 4xx or a failed job
with its own reason, never a crash, a read outside the file or an allocation out of proportion."""

import json
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from bench.models import MODELS_DIR
from tests import synthetic
from worker import formats, pipeline
from worker.asset import Asset, MeshPart, Skeleton
from worker.errors import HeatskinError, InvalidAsset, LimitExceeded, UnsupportedFormat
from worker.formats import buffers
from worker.limits import Limits
from worker.local import skin_files
from worker.params import SkinParams

FAST = SkinParams(resolution=32)


def split_glb(data: bytes) -> tuple[dict, bytes]:
    """The JSON (parsed, unchecked) and BIN chunk of a GLB."""
    json_length = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + json_length])
    rest = data[20 + json_length :]
    return doc, rest[8 : 8 + struct.unpack_from("<I", rest)[0]] if rest else b""


def join_glb(doc: dict | bytes, binary: bytes) -> bytes:
    """A GLB of a JSON document (or JSON text as it is) and a BIN chunk."""
    text = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def mutated(stem: str, edit: Callable[[dict], None]) -> bytes:
    doc, binary = split_glb((MODELS_DIR / f"{stem}.glb").read_bytes())
    edit(doc)
    return join_glb(doc, binary)


def assert_refused(data: bytes, match: str, error: type[HeatskinError] = HeatskinError) -> None:
    """Refused before queueing and again by the worker's reader, with the same reason."""
    with pytest.raises(error, match=match):
        formats.check_upload("hostile.glb", data, "mesh")
    with pytest.raises(error, match=match):
        formats.read_asset("hostile.glb", data)


def _set(path: str, value) -> Callable[[dict], None]:
    """An edit that sets doc[a][b]... (path "accessors.0.count") to `value`."""
    *parents, last = [int(p) if p.isdigit() else p for p in path.split(".")]

    def edit(doc: dict) -> None:
        target = doc
        for key in parents:
            target = target[key]
        target[last] = value

    return edit


@pytest.mark.parametrize("stride", [-4, -1000, -1_000_000, -(2**31), 2**40])
def test_negative_or_huge_strides_never_read_outside_the_file(stride):
    def edit(doc):
        for view in doc["bufferViews"]:
            view["byteStride"] = stride

    assert_refused(mutated("CesiumMan", edit), "byteStride")


@pytest.mark.parametrize("where", ["bufferViews.0.byteOffset", "accessors.0.byteOffset", "accessors.1.byteOffset"])
@pytest.mark.parametrize("offset", [-4, -12, -100_000])
def test_negative_offsets_are_refused(where, offset):
    assert_refused(mutated("CesiumMan", _set(where, offset)), "byteOffset")


def test_negative_view_offset_cannot_reach_the_weight_writer():
    """The Knight's bufferViews[29] held weights; -12 there made the writer corrupt the heap."""
    assert_refused(mutated("KnightCharacter", _set("bufferViews.29.byteOffset", -12)), "byteOffset")


def test_the_strided_window_is_proven_inside_its_buffer_for_writing_too():
    blob = buffers.byte_array(bytearray(64))
    window = buffers.strided_window(blob, 16, 3, 8, 16, "test")
    window[:] = 1
    assert blob.sum() == 24 and blob[:16].sum() == 0
    for start, count, element, stride in ((16, 4, 8, 16), (-1, 1, 4, 4), (0, 2, 8, 4), (60, 1, 8, 8)):
        with pytest.raises(InvalidAsset):
            buffers.strided_window(blob, start, count, element, stride, "test")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (_set("accessors.0.count", None), "count"),
        (_set("accessors.0.count", -1), "count"),
        (_set("accessors.0.count", 1e400), "count"),
        (_set("accessors.0.count", float("nan")), "count"),
        (_set("accessors.0.count", 2**31), "past the end|vertices|triangles"),
        (_set("accessors.0.count", True), "count"),
        (_set("accessors.0.bufferView", "1"), "bufferView"),
        (_set("accessors.0.componentType", [5126]), "componentType"),
        (_set("accessors.0.type", "VEC7"), "type"),
        (_set("asset", 1), "asset"),
        (_set("buffers", [5]), "buffers"),
        (_set("images", [{"uri": 5}]), "uri"),
        (_set("nodes.0.children", [10**9]), "children"),
        (_set("nodes.0.children", "abc"), "children"),
        (_set("nodes.0.rotation", [0, 0, 1]), "rotation"),
        (_set("nodes.3.rotation", [0, 0, 0, 0]), "rotation"),
        (_set("nodes.0.matrix", [1] * 15), "matrix"),
        (_set("nodes.0.scale", [1, "x", 1]), "scale"),
        (_set("skins.0.joints", [0, -1]), "joints"),
        (_set("meshes.0.primitives.0.attributes.POSITION", 999), "POSITION"),
        (_set("animations.0.channels.0.sampler", 999), "sampler"),
        (_set("animations.0.samplers.0.input", -3), "input"),
    ],
)
def test_type_confusion_in_the_json_names_the_field(edit, match):
    assert_refused(mutated("CesiumMan", edit), match)


def test_deeply_nested_json_is_refused_before_parsing():
    doc, binary = split_glb((MODELS_DIR / "SimpleSkin.glb").read_bytes())
    text = json.dumps(doc)[:-1] + ', "extras": ' + "[" * 100_000 + "]" * 100_000 + "}"
    assert_refused(join_glb(text.encode(), binary), "nests arrays and objects 100001 deep")


def test_a_huge_accessor_without_data_cannot_ask_for_gigabytes():
    def edit(doc):
        doc["accessors"].append({"componentType": 5126, "count": 30_000_000, "type": "VEC3"})
        doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = len(doc["accessors"]) - 1

    with pytest.raises(InvalidAsset, match="no data of its own"):
        formats.read_asset("zeros.glb", mutated("CesiumMan", edit), limits=Limits(max_vertices=10**8))
    with pytest.raises(LimitExceeded, match="vertices"):
        formats.check_upload("zeros.glb", mutated("CesiumMan", edit), "mesh")


def test_singular_inverse_bind_matrices_fail_with_a_reason():
    doc, binary = split_glb((MODELS_DIR / "CesiumMan.glb").read_bytes())
    accessor = doc["accessors"][doc["skins"][0]["inverseBindMatrices"]]
    view = doc["bufferViews"][accessor["bufferView"]]
    start = view.get("byteOffset", 0) + accessor.get("byteOffset", 0)
    binary = binary[:start] + bytes(64) + binary[start + 64 :]  # the first matrix all zeros
    with pytest.raises(InvalidAsset, match=r"inverse bind matrix .* cannot be inverted"):
        formats.read_asset("singular.glb", join_glb(doc, binary))


def test_a_zero_scale_on_the_mesh_node_fails_with_a_reason():
    def edit(doc):
        mesh_node = next(n for n in doc["nodes"] if "mesh" in n)
        mesh_node.pop("skin")  # a skinned mesh ignores its node's transform
        mesh_node.pop("matrix", None)
        mesh_node["scale"] = [0, 0, 0]

    with pytest.raises(InvalidAsset, match="cannot be inverted"):
        formats.read_asset("flat.glb", mutated("SimpleSkin", edit))


def test_overflowing_transforms_fail_with_a_reason():
    def edit(doc):
        for node in doc["nodes"]:
            node.pop("matrix", None)
            node["scale"] = [1e300, 1e300, 1e300]

    with pytest.raises(InvalidAsset, match=r"overflow|cannot be inverted"):
        formats.read_asset("huge.glb", mutated("CesiumMan", edit))


def test_an_unknown_required_extension_is_named_before_any_geometry():
    assert_refused(
        mutated("CesiumMan", _set("extensionsRequired", ["EXT_texture_webp", "KHR_draco_mesh_compression"])),
        "extension EXT_texture_webp, which",
        UnsupportedFormat,
    )


def test_extensions_used_that_are_not_names_fail_with_a_reason():
    """The writer sorts its own extension names into the list: a number there stopped the job."""
    assert_refused(mutated("CesiumMan", _set("extensionsUsed", [1, "KHR_draco_mesh_compression"])), "extensionsUsed")


def _joint_chain(count: int, extra_nodes: int = 0) -> bytes:
    """A glTF with a triangle skinned to a chain of `count` joints (and `extra_nodes` loose nodes)."""
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float32).tobytes()
    nodes = [{"name": f"j{i}", "translation": [0, 0.001, 0], "children": [i + 1]} for i in range(count)]
    nodes[-1].pop("children")
    nodes += [{"name": f"loose{i}"} for i in range(extra_nodes)]
    nodes.append({"mesh": 0, "skin": 0})
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(positions)}],
        "bufferViews": [{"buffer": 0, "byteLength": len(positions)}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "nodes": nodes,
        "skins": [{"joints": list(range(count))}],
        "scenes": [{"nodes": [0, len(nodes) - 1]}],
    }
    return join_glb(doc, positions)


def test_a_million_nodes_are_refused_from_the_json_alone():
    with pytest.raises(LimitExceeded, match="nodes"):
        formats.check_upload("many.glb", _joint_chain(2, extra_nodes=1_000_000), "mesh")


def test_more_joints_than_allowed_are_refused_before_the_hierarchy_is_walked():
    with pytest.raises(LimitExceeded, match="joints"):
        formats.check_upload("chain.glb", _joint_chain(5000), "mesh")


@pytest.mark.timeout(60)  # the recursive walk took 166 s: a hang guard, not a speed target
def test_a_ten_thousand_joint_chain_reads_in_linear_time():
    asset = formats.read_asset("chain.glb", _joint_chain(10_000), limits=Limits(max_joints=20_000))
    assert len(asset.skeleton) == 10_000
    assert asset.skeleton.parents[-1] == 9_998


def test_a_joint_far_off_the_mesh_costs_no_memory_to_rasterize():
    """A 250-byte skeleton with a joint at 1e7 made the filament stage allocate 3.4 GB."""
    meshes, skel = synthetic.two_legged_figure()
    bind = np.concatenate([skel.bind, skel.bind[-2:]])
    bind[-2:, :3, 3] = [[0, 1e7, 0], [1e7, 0, 0]]
    far = Skeleton(  # a bone out there, and an end site (a tail) out there
        names=(*skel.names, "far", "foot.L.tail"),
        parents=np.append(skel.parents, [0, skel.names.index("foot.L")]),
        bind=bind,
        deform=np.append(skel.deform, [True, False]),
    )
    result = pipeline.skin(synthetic.as_asset(meshes, far), SkinParams(resolution=48))
    assert result.report["stages"]["filaments"]["peak_mib"] < 1000
    assert any("far" in w for w in result.report["warnings"])


def test_huge_triangles_are_refused_before_voxelizing():
    corners = np.array([[-1, -1, -1], [1, -1, 1], [-1, 1, 1], [1, 1, -1]], dtype=float)
    vertices = np.concatenate([corners + 1e-3 * i for i in range(4000)])
    faces = np.concatenate([np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]) + 4 * i for i in range(4000)])
    asset = Asset(
        parts=(MeshPart(vertices=vertices, faces=faces),),
        skeleton=synthetic.skeleton([("root", -1, (0.0, 0.0, 0.0))]),
        kind="gltf",
    )
    with pytest.raises(LimitExceeded, match="huge overlapping triangles"):
        pipeline.skin(asset, SkinParams(resolution=256))


def test_hostile_files_fail_the_cli_path_with_its_reason(tmp_path: Path):
    data = mutated("CesiumMan", _set("nodes.0.rotation", [float("nan"), 0, 0, 1]))
    with pytest.raises(InvalidAsset, match="rotation"):
        skin_files(("nan.glb", data), FAST)


@pytest.mark.parametrize(
    ("name", "data"),
    [
        ("huge.gltf", b'{"asset": {"version": "2.0"}, "nodes": [{"translation": [1, 2, ' + b"9" * 5000 + b"]}]}"),
        ("huge.json", b'{"joints": [{"name": "a", "head": [1, 2, ' + b"9" * 5000 + b"]}]}"),
        ("sup.bvh", "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS \u00b2 Xposition\n}\n".encode()),
        ("huge.ply", b"ply\nformat ascii 1.0\nelement vertex " + b"9" * 5000 + b"\nproperty float x\nend_header\n"),
    ],
)
def test_numbers_python_will_not_convert_are_refused_with_a_reason(name, data):
    """int() refuses 4300 digits or more, and "²" passes str.isdigit(): both escaped as ValueError."""
    role = "skeleton" if name.endswith((".json", ".bvh")) else "mesh"
    with pytest.raises(HeatskinError):
        formats.check_upload(name, data, role)
        if role == "skeleton":
            formats.read_skeleton(name, data)
        else:
            formats.read_asset(name, data, ("s.json", b'{"joints": [{"name": "a", "head": [0, 0, 0]}]}'))
