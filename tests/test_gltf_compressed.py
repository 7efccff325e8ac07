"""Compressed, quantized, interleaved and sparse glTF: each variant of a shared model, made by the
encoder exporters use, reads as the plain model does, skins to the same weights, and writes a file
the Khronos validator passes; hostile variants are refused with their reason."""

import json
from collections.abc import Callable

import DracoPy
import numpy as np
import pytest

from bench.models import MODELS_DIR
from tests import gltf_variants
from worker import formats
from worker.errors import InvalidAsset, LimitExceeded
from worker.formats import gltf, gltf_compressed
from worker.limits import Limits
from worker.local import skin_files
from worker.params import SkinParams

FAST = SkinParams(resolution=32, min_weight=0)
"""No pruning: a weight at `min_weight` in the plain file that a lossy variant's moved vertices
take just under it is dropped, and moves the rest of its vertex by as much (CesiumMan under
Draco: 0.01 at two vertices of 3,273, where every other weight moved by under 0.001)."""
LOSSLESS_WEIGHT_TOLERANCE = 1e-6
DRACO_WEIGHT_TOLERANCE = 5e-3
"""Weights move this little when Draco's 16-bit quantization moves the vertices."""
QUANTIZED_WEIGHT_TOLERANCE = 5e-2
"""int16 positions in a rescaled model space shift the voxel grid by a fraction of a voxel."""
VARIANTS: dict[str, tuple[Callable[[bytes], bytes], float]] = {
    "meshopt": (gltf_variants.meshopt_compressed, LOSSLESS_WEIGHT_TOLERANCE),
    "draco": (gltf_variants.draco_compressed, DRACO_WEIGHT_TOLERANCE),
    "quantized": (gltf_variants.quantized, QUANTIZED_WEIGHT_TOLERANCE),
    "interleaved": (gltf_variants.interleaved, LOSSLESS_WEIGHT_TOLERANCE),
    "sparse": (lambda data: gltf_variants.sparse_positions(data, 20)[0], LOSSLESS_WEIGHT_TOLERANCE),
}


def dense_weights(data: bytes) -> list[np.ndarray]:
    """Per primitive, (V, nodes) weight of each node on each vertex, read from a written GLB."""
    document = gltf.load_document(data)
    gltf_compressed.decompress(document.json, document.blob, Limits())
    doc, out = document.json, []
    for node in doc["nodes"]:
        if "mesh" not in node:
            continue
        joints = doc["skins"][node["skin"]]["joints"]
        for primitive in doc["meshes"][node["mesh"]]["primitives"]:
            attributes = primitive["attributes"]
            table = np.zeros((doc["accessors"][attributes["POSITION"]]["count"], len(doc["nodes"])))
            for n in range(4):
                if f"JOINTS_{n}" in attributes:
                    slots = gltf.read_accessor(document, attributes[f"JOINTS_{n}"]).astype(int)
                    weights = gltf.read_accessor(document, attributes[f"WEIGHTS_{n}"])
                    for k in range(4):
                        np.add.at(table, (np.arange(len(table)), np.asarray(joints)[slots[:, k]]), weights[:, k])
            out.append(table)
    return out


@pytest.fixture(scope="module")
def cesium_man() -> bytes:
    return (MODELS_DIR / "CesiumMan.glb").read_bytes()


@pytest.fixture(scope="module")
def plain_weights(cesium_man) -> list[np.ndarray]:
    return dense_weights(skin_files(("CesiumMan.glb", cesium_man), FAST).data)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_variant_reads_skins_and_validates_like_the_plain_file(variant, cesium_man, plain_weights, validator):
    make, tolerance = VARIANTS[variant]
    data = make(cesium_man)
    validator(data)  # the test file itself is what the spec allows
    outcome = skin_files((f"CesiumMan.{variant}.glb", data), FAST)
    report = validator(outcome.data)
    doc = gltf.load_document(outcome.data).json
    kept = {"draco": {gltf_variants.DRACO}, "meshopt": {gltf_variants.MESHOPT}}.get(variant, set())
    assert {gltf_variants.MESHOPT, gltf_variants.DRACO} & set(doc.get("extensionsRequired", [])) == kept
    assert report["errors"] == 0
    weights = dense_weights(outcome.data)
    assert [w.shape for w in weights] == [w.shape for w in plain_weights]
    for mine, plain in zip(weights, plain_weights, strict=True):
        assert np.allclose(mine.sum(axis=1), 1.0, atol=1e-4)  # every vertex weighted
        assert np.abs(mine - plain).max() <= tolerance


def test_a_draco_file_is_written_draco_compressed_with_its_new_weights(cesium_man):
    plain = skin_files(("CesiumMan.glb", cesium_man), FAST).data
    written = skin_files(("CesiumMan.draco.glb", gltf_variants.draco_compressed(cesium_man)), FAST).data
    doc = gltf.load_document(written).json
    primitive = doc["meshes"][0]["primitives"][0]
    assert set(primitive["extensions"][gltf_variants.DRACO]["attributes"]) == set(primitive["attributes"])
    assert all("bufferView" not in doc["accessors"][i] for i in primitive["attributes"].values())
    assert len(written) < len(plain)  # the plain data it was decoded to is gone
    again = formats.read_asset("again.glb", written).parts[0].vertices
    first = formats.read_asset("first.glb", gltf_variants.draco_compressed(cesium_man)).parts[0].vertices
    assert np.abs(again - first).max() <= np.ptp(first, axis=0).max() / 2**gltf_compressed.DRACO_POSITION_BITS


def test_a_meshopt_file_is_written_meshopt_compressed_with_its_new_weights(cesium_man, plain_weights):
    plain = skin_files(("CesiumMan.glb", cesium_man), FAST).data
    written = skin_files(("CesiumMan.meshopt.glb", gltf_variants.meshopt_compressed(cesium_man)), FAST).data
    doc, _ = gltf_variants.split_raw(written)
    compressed = [v for v in doc["bufferViews"] if gltf_variants.MESHOPT in v.get("extensions", {})]
    assert compressed and all(v["buffer"] == 1 for v in compressed)
    assert doc["buffers"][1]["extensions"][gltf_variants.MESHOPT] == {"fallback": True}
    assert len(written) < len(plain)
    assert all(np.array_equal(a, b) for a, b in zip(dense_weights(written), plain_weights, strict=True))


def test_an_edgebreaker_draco_file_as_exporters_write_it_reads_skins_and_validates(cesium_man, validator):
    data = gltf_variants.draco_compressed(cesium_man, edgebreaker=True)
    assert gltf_compressed.draco_header_counts(_draco_stream(data))[0] is None  # edgebreaker
    validator(data)
    asset = formats.read_asset("edgebreaker.glb", data)
    outcome = skin_files(("edgebreaker.glb", data), FAST)
    validator(outcome.data)
    weights = dense_weights(outcome.data)[0]
    assert len(weights) == len(asset.parts[0].vertices) and np.allclose(weights.sum(axis=1), 1.0, atol=1e-4)


def _draco_stream(data: bytes) -> bytes:
    doc, blob = gltf_variants.split_raw(data)
    view = doc["bufferViews"][_draco_block(doc)["bufferView"]]
    return blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]


def test_compressed_vertices_match_the_plain_ones(cesium_man):
    plain = formats.read_asset("plain.glb", cesium_man).parts[0].vertices
    meshopt = formats.read_asset("m.glb", gltf_variants.meshopt_compressed(cesium_man)).parts[0].vertices
    draco = formats.read_asset("d.glb", gltf_variants.draco_compressed(cesium_man)).parts[0].vertices
    extent = np.ptp(plain, axis=0).max()
    assert np.array_equal(meshopt, plain)
    assert np.abs(draco - plain).max() <= extent / 2**gltf_variants.DRACO_POSITION_BITS * 2


def test_sparse_values_replace_the_dense_ones(cesium_man):
    data, positions = gltf_variants.sparse_positions(cesium_man, 20)
    document = gltf.load_document(data)
    accessor = document.json["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    assert np.array_equal(gltf.read_accessor(document, accessor), positions)


def test_quantized_positions_are_widened(cesium_man):
    data = gltf_variants.quantized(cesium_man)
    doc = gltf.load_document(data).json
    position = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    assert position["componentType"] == 5122 and position["normalized"]
    vertices = formats.read_asset("q.glb", data).parts[0].vertices
    assert np.abs(vertices).max() <= 1.0 and np.ptp(vertices) > 0.5


# --- hostile variants -------------------------------------------------------------------


def edited(data: bytes, edit: Callable[[dict, bytearray], None]) -> bytes:
    doc, blob = gltf_variants.split_raw(data)
    blob = bytearray(blob)
    edit(doc, blob)
    return gltf_variants.join(doc, bytes(blob))


def _draco_block(doc: dict) -> dict:
    return doc["meshes"][0]["primitives"][0]["extensions"][gltf_variants.DRACO]


def _meshopt_views(doc: dict) -> list[dict]:
    return [v["extensions"][gltf_variants.MESHOPT] for v in doc["bufferViews"] if "extensions" in v]


@pytest.fixture(scope="module")
def small_draco() -> bytes:
    return gltf_variants.draco_compressed((MODELS_DIR / "RiggedSimple.glb").read_bytes())


@pytest.fixture(scope="module")
def small_meshopt() -> bytes:
    return gltf_variants.meshopt_compressed((MODELS_DIR / "RiggedSimple.glb").read_bytes())


def test_bad_draco_bytes_are_refused(small_draco):
    def scramble(doc, blob):
        view = doc["bufferViews"][_draco_block(doc)["bufferView"]]
        start = view["byteOffset"] + 16  # past the header, into the connectivity
        blob[start : start + view["byteLength"] - 16] = np.random.default_rng(0).bytes(view["byteLength"] - 16)

    with pytest.raises(InvalidAsset, match="Draco data"):
        formats.read_asset("bad.glb", edited(small_draco, scramble))


def test_draco_without_its_header_is_refused(small_draco):
    def unheader(doc, blob):
        blob[doc["bufferViews"][_draco_block(doc)["bufferView"]]["byteOffset"]] = ord("X")

    with pytest.raises(InvalidAsset, match="Draco header"):
        formats.read_asset("bad.glb", edited(small_draco, unheader))


@pytest.mark.parametrize("what", ["POSITION", "indices"])
def test_draco_counts_that_lie_are_refused(small_draco, what):
    def lie(doc, blob):
        primitive = doc["meshes"][0]["primitives"][0]
        index = primitive["attributes"]["POSITION"] if what == "POSITION" else primitive["indices"]
        doc["accessors"][index]["count"] += 3

    with pytest.raises(InvalidAsset, match="expects"):
        formats.read_asset("bad.glb", edited(small_draco, lie))


@pytest.mark.parametrize(("offset", "match"), [(11, "declares 189 triangles"), (13, "declares 161 points")])
def test_a_draco_header_that_lies_is_refused_before_decoding(small_draco, offset, match, monkeypatch):
    """The rigged cylinder's sequential stream declares 188 triangles, then 160 points, as varints."""

    def lie(doc, blob):
        blob[doc["bufferViews"][_draco_block(doc)["bufferView"]]["byteOffset"] + offset] += 1

    def no_decoding(data):
        raise AssertionError("decoded")

    monkeypatch.setattr(gltf_compressed.DracoPy, "decode", no_decoding)
    with pytest.raises(InvalidAsset, match=match):
        formats.read_asset("bad.glb", edited(small_draco, lie))


def test_the_draco_header_counts_are_read_from_both_encodings():
    positions = np.random.default_rng(1).random((300, 3), dtype=np.float32)
    faces = np.arange(297, dtype=np.uint32).reshape(-1, 3)
    assert gltf_compressed.draco_header_counts(DracoPy.encode(positions, faces, preserve_order=True)) == (300, 99)
    assert gltf_compressed.draco_header_counts(DracoPy.encode(positions, faces)) == (None, 99)


def test_draco_attribute_ids_must_exist(small_draco):
    def missing(doc, blob):
        _draco_block(doc)["attributes"]["NORMAL"] = 99

    with pytest.raises(InvalidAsset, match="no attribute 99"):
        formats.read_asset("bad.glb", edited(small_draco, missing))


def test_draco_that_would_decode_past_the_memory_budget_is_refused_before_decoding(small_draco):
    def huge(doc, blob):  # within max_vertices, but 1.9 M x 48 bytes is more than a quarter of 256 MiB
        for index in doc["meshes"][0]["primitives"][0]["attributes"].values():
            doc["accessors"][index]["count"] = 1_900_000

    with pytest.raises(LimitExceeded, match="decompress"):
        formats.read_asset("bad.glb", edited(small_draco, huge), limits=Limits(max_job_memory_mb=256))


def test_draco_shares_the_decoding_budget_with_what_meshopt_decoded(small_draco):
    doc, blob = gltf_variants.split(small_draco)
    limits = Limits(max_job_memory_mb=256)
    assert gltf_compressed.decode_draco_primitives(json.loads(json.dumps(doc)), bytearray(blob), limits)
    with pytest.raises(LimitExceeded, match="decompress"):
        budget = gltf_compressed.decoded_budget_bytes(limits)
        gltf_compressed.decode_draco_primitives(doc, bytearray(blob), limits, decoded_before=budget)


def test_bad_meshopt_bytes_are_refused(small_meshopt):
    def scramble(doc, blob):
        source = _meshopt_views(doc)[0]
        blob[source["byteOffset"] : source["byteOffset"] + source["byteLength"]] = bytes(source["byteLength"])

    with pytest.raises(InvalidAsset, match="malformed meshopt data"):
        formats.read_asset("bad.glb", edited(small_meshopt, scramble))


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("count", 10**6, "decodes to"),
        ("byteStride", 6, "byteStride"),
        ("mode", "ZIGZAG", "unknown mode"),
        ("byteOffset", 10**7, "compressed data spans"),
        ("byteLength", -1, "byteLength"),
        ("buffer", 1, "has none"),
    ],
)
def test_meshopt_blocks_that_lie_are_refused_before_queueing(small_meshopt, field, value, match):
    def lie(doc, blob):
        _meshopt_views(doc)[0][field] = value

    with pytest.raises(InvalidAsset, match=match):
        formats.check_upload("bad.glb", edited(small_meshopt, lie), "mesh")


def test_meshopt_past_the_memory_budget_is_refused_before_decoding(small_meshopt):
    def huge(doc, blob):
        for view in doc["bufferViews"]:
            if "extensions" in view:
                source = view["extensions"][gltf_variants.MESHOPT]
                source["count"] *= 100_000
                view["byteLength"] = source["count"] * source["byteStride"]
        doc["buffers"][1]["byteLength"] = sum(v["byteLength"] for v in doc["bufferViews"]) * 2

    with pytest.raises(LimitExceeded, match="decompress"):
        formats.read_asset("bad.glb", edited(small_meshopt, huge), limits=Limits(max_job_memory_mb=256))


def test_a_plain_view_in_the_fallback_buffer_is_refused(small_meshopt):
    def plain(doc, blob):
        for view in doc["bufferViews"]:
            view.pop("extensions", None)

    with pytest.raises(InvalidAsset, match="holds no data"):
        formats.check_upload("bad.glb", edited(small_meshopt, plain), "mesh")


def test_an_unknown_required_extension_is_still_named(small_meshopt):
    def require(doc, blob):
        doc["extensionsRequired"].append("EXT_made_up_compression")

    with pytest.raises(Exception, match="EXT_made_up_compression"):
        formats.check_upload("bad.glb", edited(small_meshopt, require), "mesh")


def test_the_writer_keeps_other_extensions_of_a_decoded_view(small_meshopt):
    def extra(doc, blob):
        next(v for v in doc["bufferViews"] if "extensions" in v)["extensions"]["EXT_other"] = {"kept": 1}

    asset = formats.read_asset("x.glb", edited(small_meshopt, extra))
    views = asset.document[0].json["bufferViews"]
    assert [v["extensions"] for v in views if "extensions" in v] == [{"EXT_other": {"kept": 1}}]
    assert json.dumps(asset.document[0].json).count(gltf_variants.MESHOPT) == 0
