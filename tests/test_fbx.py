"""FBX in and out (issue 13): files made from a shared glTF model by Blender, skinned, and read back
by ufbx (tests/ufbx_skin.py) and by Blender's importer (tests/blender_fbx.py).

ASCII FBX 7.4 and 6.1 have no free writer to make them with: two small boxes are kept as text in
tests/fbx_samples.py. Hostile files are the fuzz target "fbx" (tests/fuzzing.py) plus the cases below.
"""

import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tests.conftest import ROOT, serving, shared_model
from tests.fbx_samples import BLENDER_PYTHON, BOX_61, BOX_74, BOX_VERTICES, blender_fbx, box_points, deflate_bomb
from worker import formats
from worker.errors import InvalidAsset, LimitExceeded, UnsupportedFormat
from worker.formats import fbx
from worker.limits import Limits
from worker.local import skin_files
from worker.params import SkinParams

PARAMS = SkinParams(resolution=64)
MODEL = "CesiumMan"
WEIGHT_TOLERANCE = 1e-3
"""Largest difference allowed between two copies of one weight (FBX, glb, JSON)."""
POSITION_TOLERANCE_M = 1e-5
"""Largest move of a vertex through a read and a write, in meters (FBX stores float32 or float64)."""


def _z_up(text: str) -> str:
    """The 7.4 box turned to Z up: vertices and bone offsets rotated, the axis settings to match."""
    rotated = ",".join(",".join(str(c) for c in (x, -z, y)) for x, y, z in box_points().astype(int).tolist())
    text = text.replace(BOX_VERTICES, rotated).replace('"A",0,20,0', '"A",0,0,20').replace('"A",0,50,0', '"A",0,0,50')
    text = text.replace('"UpAxis", "int", "Integer", "",1', '"UpAxis", "int", "Integer", "",2')
    text = text.replace('"FrontAxis", "int", "Integer", "",2', '"FrontAxis", "int", "Integer", "",1')
    return text.replace('"FrontAxisSign", "int", "Integer", "",1', '"FrontAxisSign", "int", "Integer", "",-1')


# --- without Blender -----------------------------------------------------------------------


@pytest.mark.parametrize("text", [BOX_74, BOX_61], ids=["7.4", "6.1"])
def test_ascii_fbx_reads_mesh_bones_units_and_hierarchy(text):
    asset = formats.read_asset("box.fbx", text.encode())
    assert asset.kind == "fbx" and formats.detect("box.bin", text.encode()) == "fbx"
    (part,) = asset.parts
    assert part.vertices.shape == (8, 3) and part.faces.shape == (12, 3) and part.object_name == "Body"
    # centimeters to meters, control points in file order
    expected = box_points() / 100
    assert np.allclose(part.vertices, expected)
    assert asset.skeleton.names == ("Hip", "Chest") and asset.skeleton.parents.tolist() == [-1, 0]
    assert np.allclose(asset.skeleton.heads, [[0, 0.2, 0], [0, 0.7, 0]])


def test_a_z_up_fbx_is_read_y_up():
    upright = formats.read_asset("box.fbx", BOX_74.encode())
    turned = formats.read_asset("box.fbx", _z_up(BOX_74).encode())
    assert np.allclose(turned.parts[0].vertices, upright.parts[0].vertices, atol=1e-9)
    assert np.allclose(turned.skeleton.heads, upright.skeleton.heads, atol=1e-9)


def test_ascii_fbx_skins_to_glb_without_blender(validator):
    outcome = skin_files(("box.fbx", BOX_74.encode()), SkinParams(resolution=32), "glb")
    validator(outcome.data)
    glb = formats.read_asset("box.glb", outcome.data)
    assert glb.skeleton.names == ("Hip", "Chest") and len(glb.parts[0].vertices) == 8


@pytest.mark.parametrize(
    "data",
    [
        fbx.BINARY_MAGIC + b"\x1a\x00" + bytes(range(256)) * 8,
        fbx.BINARY_MAGIC + b"\x1a\x00\xe8\x1c\x00\x00" + b"\xff" * 4000,
        b'; FBX 7.4.0 project file\nObjects:  {\n\tGeometry: 1, "G", "Mesh" {\n\t\tVertices: *99999999999 {\n',
        BOX_74.replace("a: 0,1,2,-4", "a: 0,1,99,-4").encode(),
        BOX_74[: len(BOX_74) // 2].encode(),
        BOX_74.replace('C: "OO",3001,0', 'C: "OO",3001,4001').encode(),
        BOX_74.replace("a: -10,0,-10", "a: nan,0,-10").encode(),
        BOX_74.replace(
            '"A",0,20,0\n', '"A",0,20,0\n\t\t\tP: "Lcl Scaling", "Lcl Scaling", "", "A",0,0,0\n', 1
        ).encode(),
    ],
    ids=[
        "binary-noise",
        "binary-huge-offsets",
        "ascii-huge-array",
        "index-past-end",
        "truncated",
        "cycle",
        "nan",
        "zero-scale",
    ],
)
def test_garbage_fbx_is_a_clear_invalid_asset_in_bounded_time(data):
    start = time.perf_counter()
    with pytest.raises((InvalidAsset, LimitExceeded)) as caught:
        formats.read_asset("bad.fbx", data)
    assert "FBX" in caught.value.message
    assert time.perf_counter() - start < fbx.READ_TIMEOUT_S


def test_fbx_over_the_vertex_cap_is_refused_before_its_arrays_are_copied():
    with pytest.raises(LimitExceeded, match="8 vertices"):
        formats.read_asset("box.fbx", BOX_74.encode(), limits=Limits(max_vertices=7))


def test_a_boneless_fbx_asks_for_a_skeleton():
    boneless = (
        BOX_74.split("\tNodeAttribute: 3000")[0] + '}\nConnections:  {\n\tC: "OO",2000,0\n\tC: "OO",1000,2000\n}\n'
    )
    with pytest.raises(InvalidAsset, match="no bones"):
        formats.read_asset("box.fbx", boneless.encode())


# --- made and read back by Blender -----------------------------------------------------------


def _blender(*args: str) -> list[dict]:
    if not BLENDER_PYTHON.exists():
        pytest.skip("bpy is not installed in .venv-blender (scripts/bootstrap installs it)")
    run = blender_fbx(*args)
    assert run.returncode == 0, run.stderr[-2000:]
    return [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]


def _ufbx(path: Path) -> dict:
    run = subprocess.run([sys.executable, str(ROOT / "tests" / "ufbx_skin.py"), str(path)], capture_output=True)
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout)


@pytest.fixture(scope="module")
def made(tmp_path_factory, shared_models) -> Path:
    """skinned.fbx, bare.fbx, mesh.fbx (see tests/blender_fbx.py) and skeleton.json (the bare file's
    skeleton, for the mesh without bones), made once per session."""
    folder = tmp_path_factory.mktemp("fbx-made")
    _blender("make", str(shared_model(shared_models, MODEL)), str(folder))
    bare = formats.read_asset("bare.fbx", (folder / "bare.fbx").read_bytes())
    skeleton = bare.skeleton
    joints = [
        {"name": name, "parent": skeleton.names[p] if p >= 0 else None, "head": head.tolist()}
        for name, p, head in zip(skeleton.names, skeleton.parents, skeleton.heads, strict=True)
    ]
    (folder / "skeleton.json").write_text(json.dumps({"joints": joints}))
    return folder


CASES = {"skinned": ("fbx", "glb", "json"), "bare": ("fbx", "json"), "mesh": ("fbx", "json")}
"""Each input made from the model, and the formats its job writes."""


@pytest.fixture(scope="module")
def skinned(made) -> dict[str, dict]:
    """Each case skinned once: its outputs on disk, and Blender's import of input and outputs."""
    results: dict[str, dict] = {}
    for case, wanted in CASES.items():
        skeleton = ("skeleton.json", (made / "skeleton.json").read_bytes()) if case == "mesh" else None
        outcome = skin_files((f"{case}.fbx", (made / f"{case}.fbx").read_bytes()), PARAMS, wanted, skeleton)
        for fmt, data in outcome.files.items():
            (made / f"{case}.out.{fmt}").write_bytes(data)
        results[case] = {"files": outcome.files, "report": outcome.report}
    paths = [str(made / f"{case}.fbx") for case in CASES] + [str(made / f"{case}.out.fbx") for case in CASES]
    paths.append(str(made / "skinned.out.glb"))
    imported = _blender("inspect", *paths)
    for k, case in enumerate(CASES):
        results[case]["blender_in"], results[case]["blender_out"] = imported[k], imported[len(CASES) + k]
    results["skinned"]["blender_glb"] = imported[-1]
    return results


def _engine_weights(json_output: bytes) -> list[dict[str, float]]:
    (part,) = json.loads(json_output)["parts"]
    return [dict(zip(j, w, strict=True)) for j, w in zip(part["joints"], part["weights"], strict=True)]


def _largest_difference(a: list[dict[str, float]], b: list[dict[str, float]]) -> float:
    assert len(a) == len(b)
    return max(abs(x.get(k, 0.0) - y.get(k, 0.0)) for x, y in zip(a, b, strict=True) for k in x.keys() | y.keys())


@pytest.mark.blender
@pytest.mark.parametrize("case", list(CASES))
def test_skinned_fbx_imports_skinned_in_blender_with_every_vertex_weighted(skinned, made, case):
    result = skinned[case]
    before, after = result["blender_in"]["meshes"]["Cesium_Man"], result["blender_out"]["meshes"]["Cesium_Man"]
    assert after["armatures"], "Blender sees no armature deforming the mesh"
    assert all(after["weights"]), "a vertex has no weight in Blender"
    # vertex count and order kept
    assert len(after["vertices"]) == len(before["vertices"])
    assert np.abs(np.array(after["vertices"]) - np.array(before["vertices"])).max() < POSITION_TOLERANCE_M
    assert _largest_difference(after["weights"], _engine_weights(result["files"]["json"])) < WEIGHT_TOLERANCE
    expected_bones = result["blender_in"]["bones"]
    if case == "mesh":
        joints = json.loads((made / "skeleton.json").read_text())["joints"]
        expected_bones = {j["name"]: j["parent"] for j in joints}
    assert result["blender_out"]["bones"] == expected_bones


@pytest.mark.blender
@pytest.mark.parametrize("case", list(CASES))
def test_skinned_fbx_reads_back_in_ufbx_with_the_engines_weights(skinned, made, case):
    source = _ufbx(made / f"{case}.fbx")
    written = _ufbx(made / f"{case}.out.fbx")
    mesh = written["meshes"]["Cesium_Man"]
    assert mesh["count"] == source["meshes"]["Cesium_Man"]["count"]
    assert all(mesh["weights"]), "a vertex has no weight in ufbx"
    assert _largest_difference(mesh["weights"], _engine_weights(skinned[case]["files"]["json"])) < WEIGHT_TOLERANCE
    if case != "mesh":
        assert written["bones"] == source["bones"]


@pytest.mark.blender
def test_the_glb_of_an_fbx_job_carries_the_same_weights(skinned, validator):
    """The glb and the FBX of one job, matched vertex to vertex by position (Blender's glTF
    exporter splits vertices at seams, so the glb has more)."""
    result = skinned["skinned"]
    validator(result["files"]["glb"])
    glb, fbx_mesh = result["blender_glb"]["meshes"]["Cesium_Man"], result["blender_out"]["meshes"]["Cesium_Man"]
    distance, nearest = cKDTree(np.array(fbx_mesh["vertices"])).query(np.array(glb["vertices"]))
    assert distance.max() < POSITION_TOLERANCE_M * 10
    assert _largest_difference(glb["weights"], [fbx_mesh["weights"][i] for i in nearest]) < WEIGHT_TOLERANCE


@pytest.mark.blender
def test_a_glb_skinned_to_fbx_on_request(shared_models, tmp_path):
    source = shared_model(shared_models, "SimpleSkin").read_bytes()
    outcome = skin_files(("SimpleSkin.glb", source), SkinParams(resolution=32), "fbx")
    (tmp_path / "out.fbx").write_bytes(outcome.data)
    (written,) = _blender("inspect", str(tmp_path / "out.fbx"))
    (mesh,) = written["meshes"].values()
    assert mesh["armatures"] and all(mesh["weights"]) and len(mesh["vertices"]) == 10


@pytest.mark.blender
def test_truncated_and_bit_flipped_fbx_fail_cleanly(made):
    data = (made / "skinned.fbx").read_bytes()
    rng = np.random.default_rng(13)
    mutants = [data[:n] for n in (27, 1000, len(data) // 2)]
    for _ in range(4):
        flipped = bytearray(data)
        for offset in rng.integers(27, len(data), 40):
            flipped[offset] ^= 0xFF
        mutants.append(bytes(flipped))
    for mutant in mutants:
        with contextlib.suppress(InvalidAsset, LimitExceeded):
            formats.read_asset("bad.fbx", mutant)


@pytest.mark.blender
def test_fbx_job_through_the_api(made, tmp_path):
    import httpx

    with serving(tmp_path / "data", 19301) as base:
        upload = {"mesh": ("skinned.fbx", (made / "skinned.fbx").read_bytes())}
        created = httpx.post(f"{base}/v1/jobs", files=upload, data={"params": json.dumps({"resolution": 48})})
        assert created.status_code == 202, created.text
        location = f"{base}{created.headers['location']}"
        for _ in range(240):
            view = httpx.get(location).json()
            if view["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.5)
        assert view["status"] == "succeeded", view
        assert view["formats"][:2] == ["fbx", "glb"]
        result = httpx.get(f"{location}/result", params={"format": "fbx"})
        assert result.status_code == 200 and result.content.startswith(fbx.BINARY_MAGIC)
        assert 'skinned.skinned.fbx"' in result.headers["content-disposition"]


def test_a_folder_batch_sends_fbx_files(tmp_path):
    """The suffixes `heatskin submit` asks the server for (GET /v1/formats) take .fbx as a mesh."""
    from heatskin.client import folder_inputs
    from worker import registry

    served = registry.describe()
    assert ".fbx" in served["mesh_extensions"] and "fbx" in [o["name"] for o in served["outputs"]]
    (tmp_path / "box.FBX").write_text(BOX_74)
    (tmp_path / "notes.txt").write_text("not a model")
    sent, skipped = folder_inputs(tmp_path, {*served["mesh_extensions"], *served["skeleton_extensions"]})
    assert [p.name for p in sent] == ["box.FBX"] and [p.name for p in skipped] == ["notes.txt"]


@pytest.mark.blender
def test_heatskin_skin_writes_fbx_for_an_fbx(made, tmp_path):
    source = tmp_path / "hero.fbx"
    source.write_bytes((made / "skinned.fbx").read_bytes())
    run = subprocess.run(
        [sys.executable, "-m", "service.cli", "skin", str(source), "--resolution", "48", "-q"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "hero.skinned.fbx").read_bytes().startswith(fbx.BINARY_MAGIC)


def test_the_reader_child_is_capped_in_memory(monkeypatch):
    """With no room past the file's share, the ufbx child cannot load: a failed read, not a dead worker."""
    monkeypatch.setattr(fbx, "READ_MEMORY_BASE_MB", 0)
    with pytest.raises(InvalidAsset, match=r"(?i)out of memory|crashed"):
        formats.read_asset("box.fbx", BOX_74.encode())


@pytest.fixture
def no_blender(monkeypatch):
    """This process as on a machine without bpy."""
    monkeypatch.setenv(fbx.BLENDER_PYTHON_ENV, "/nonexistent/bin/python")
    fbx.can_write.cache_clear()
    yield
    fbx.can_write.cache_clear()


def test_without_blender_an_fbx_is_offered_as_glb_json_and_smd(no_blender):
    asset = formats.read_asset("box.fbx", BOX_74.encode())
    assert formats.output_formats(asset) == ("glb", "json", "smd")
    with pytest.raises(UnsupportedFormat, match="cannot be written as fbx"):
        formats.check_output(asset, "fbx")


@pytest.mark.blender
def test_an_fbx_gets_the_same_weights_as_the_glb_it_was_made_from(shared_models, tmp_path):
    """The Fox is Y up in meters like Heatskin's FBX model space, so the engine sees the same
    body and bones either way: the weights match vertex for vertex (Blender keeps the order)."""
    source = shared_model(shared_models, "Fox")
    _blender("make", str(source), str(tmp_path))
    from_glb = skin_files((source.name, source.read_bytes()), PARAMS, "json")
    from_fbx = skin_files(("fox.fbx", (tmp_path / "skinned.fbx").read_bytes()), PARAMS, "json")
    assert _largest_difference(_engine_weights(from_fbx.data), _engine_weights(from_glb.data)) < WEIGHT_TOLERANCE


def test_a_deflate_bomb_is_refused_within_the_readers_memory_cap():
    """A gibibyte of vertex coordinates deflated into about a megabyte: inflating it needs more
    than the child may take (1 GiB plus 40 times the file)."""
    bomb = deflate_bomb(2**27)
    assert len(bomb) < 2 * 2**20
    start = time.perf_counter()
    with pytest.raises(InvalidAsset, match=r"(?i)out of memory"):
        formats.read_asset("bomb.fbx", bomb)
    assert time.perf_counter() - start < fbx.READ_TIMEOUT_S
