"""glTF files re-encoded the ways exporters write them: every accessor on its own view, interleaved
vertex attributes, quantized positions, sparse accessors, meshopt-compressed views and Draco
primitives. Made from the shared models by the encoders the decoders are meant to read (meshopt's,
DracoPy's), for the tests and the fuzz seeds."""

import copy
import json
import struct
from typing import Any

import DracoPy
import meshopt
import numpy as np

from worker.formats import buffers, gltf
from worker.formats.gltf_compressed import DRACO, MESHOPT

_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_INT16_MAX = 32767
DRACO_POSITION_BITS = 16
"""Quantization of Draco positions in the test files: finer than exporters' default 14 bits."""


def split(data: bytes) -> tuple[dict[str, Any], bytes]:
    """The JSON and the merged binary data of a GLB, every bufferView in buffer 0."""
    document = gltf.load_document(data)
    return document.json, bytes(document.blob)


def split_raw(data: bytes) -> tuple[dict[str, Any], bytes]:
    """The JSON (unchecked, buffers as they are) and the BIN chunk of a GLB."""
    json_length = struct.unpack_from("<I", data, 12)[0]
    rest = data[20 + json_length :]
    return json.loads(data[20 : 20 + json_length]), rest[8 : 8 + struct.unpack_from("<I", rest)[0]] if rest else b""


def join(doc: dict[str, Any], blob: bytes) -> bytes:
    doc = copy.deepcopy(doc)
    doc["buffers"] = [{"byteLength": len(blob)}, *doc.get("buffers", [])[1:]]
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def _elements(doc: dict[str, Any], blob: bytes, index: int) -> bytes:
    """Accessor `index`'s elements as tightly packed bytes."""
    return np.ascontiguousarray(gltf._accessor_window(buffers.byte_array(blob), doc, index)).tobytes()


def _roles(doc: dict[str, Any]) -> dict[int, int]:
    """Accessor -> bufferView target: mesh attributes and indices, others 0."""
    roles: dict[int, int] = {}
    for mesh in doc.get("meshes", []):
        for primitive in mesh["primitives"]:
            roles |= dict.fromkeys(primitive["attributes"].values(), _ARRAY_BUFFER)
            if "indices" in primitive:
                roles[primitive["indices"]] = _ELEMENT_ARRAY_BUFFER
    return roles


def unpacked(data: bytes) -> tuple[dict[str, Any], bytearray]:
    """The document with every accessor on a view of its own, tightly packed, 4-byte aligned."""
    doc, blob = split(data)
    out, views = bytearray(), []
    roles = _roles(doc)
    for i, accessor in enumerate(doc.get("accessors", [])):
        if "bufferView" not in accessor:
            continue
        payload = _elements(doc, blob, i)
        out += b"\0" * (-len(out) % 4)
        view = {"buffer": 0, "byteOffset": len(out), "byteLength": len(payload)}
        if roles.get(i):
            view["target"] = roles[i]
        if roles.get(i) == _ARRAY_BUFFER and len(payload) // max(accessor["count"], 1) % 4 == 0:
            view["byteStride"] = len(payload) // accessor["count"]
        views.append(view)
        out += payload
        accessor["bufferView"] = len(views) - 1
        accessor.pop("byteOffset", None)
    for image in doc.get("images", []):
        if "bufferView" in image:
            old = doc["bufferViews"][image["bufferView"]]
            out += b"\0" * (-len(out) % 4)
            views.append({"buffer": 0, "byteOffset": len(out), "byteLength": old["byteLength"]})
            out += blob[old["byteOffset"] : old["byteOffset"] + old["byteLength"]]
            image["bufferView"] = len(views) - 1
    doc["bufferViews"] = views
    return doc, out


def meshopt_compressed(data: bytes) -> bytes:
    """Every vertex attribute, index and animation view compressed with EXT_meshopt_compression,
    the uncompressed data gone (a fallback buffer without data, the extension required)."""
    doc, blob = unpacked(data)
    compressed = bytearray()
    for accessor in doc["accessors"]:
        view = doc["bufferViews"][accessor["bufferView"]]
        element = view["byteLength"] // accessor["count"]
        rows = np.frombuffer(blob, np.uint8, view["byteLength"], view["byteOffset"]).reshape(accessor["count"], element)
        if view.get("target") == _ELEMENT_ARRAY_BUFFER and element in (2, 4):
            mode = "INDICES"
            encoded = meshopt.encode_gltf_buffer(rows.view(np.uint16 if element == 2 else np.uint32).ravel(), mode)
        elif element % 4 == 0:
            mode, encoded = "ATTRIBUTES", meshopt.encode_gltf_buffer(rows, "ATTRIBUTES")
        else:
            continue
        compressed += b"\0" * (-len(compressed) % 4)
        view["extensions"] = {
            MESHOPT: {
                "buffer": 0,
                "byteOffset": len(compressed),
                "byteLength": len(encoded),
                "byteStride": element,
                "count": accessor["count"],
                "mode": mode,
            }
        }
        view["buffer"] = 1
        del doc["bufferViews"][accessor["bufferView"]]["byteOffset"]
        compressed += encoded
    # Views left uncompressed (images, odd sizes) move into buffer 0 after the compressed data.
    for view in doc["bufferViews"]:
        if view["buffer"] == 0:
            compressed += b"\0" * (-len(compressed) % 4)
            chunk = blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
            view["byteOffset"] = len(compressed)
            compressed += chunk
    fallback_offset = 0
    for view in doc["bufferViews"]:
        if view["buffer"] == 1:
            view["byteOffset"] = fallback_offset
            fallback_offset += view["byteLength"] + (-view["byteLength"] % 4)
    doc["buffers"] = [
        {"byteLength": len(compressed)},
        {"byteLength": fallback_offset, "extensions": {MESHOPT: {"fallback": True}}},
    ]
    _require(doc, MESHOPT)
    return join(doc, bytes(compressed))


def draco_compressed(data: bytes, edgebreaker: bool = False) -> bytes:
    """Every triangle primitive compressed with KHR_draco_mesh_compression (required), its
    accessors left without data as the extension asks; joints and weights as generic attributes.

    By default the sequential encoding keeps the vertices in order; `edgebreaker` is what
    exporters write: vertices reordered and merged, so the accessors take the decoded counts.
    """
    doc, blob = unpacked(data)
    document = gltf.Document(doc, bytearray(blob))
    out = bytearray(blob)
    for mesh in doc["meshes"]:
        for primitive in mesh["primitives"]:
            attributes = primitive["attributes"]
            raw = {name: _raw(document, index) for name, index in attributes.items()}
            faces = gltf.read_accessor(document, primitive["indices"]).reshape(-1, 3).astype(np.uint32)
            others = [name for name in raw if name != "POSITION"]
            encoded = DracoPy.encode(
                raw["POSITION"],
                faces,
                generic_attributes={k: raw[name] for k, name in enumerate(others)},
                preserve_order=not edgebreaker,
                quantization_bits=DRACO_POSITION_BITS,
            )
            decoded = DracoPy.decode(encoded)
            position = next(a for a in decoded.attributes if a["attribute_type"] != 4)
            ids = {"POSITION": position["unique_id"]} | {name: k for k, name in enumerate(others)}
            for index in attributes.values():
                doc["accessors"][index]["count"] = len(decoded.points)
            doc["accessors"][primitive["indices"]]["count"] = decoded.faces.size
            doc["accessors"][attributes["POSITION"]] |= {
                "min": decoded.points.min(axis=0).tolist(),
                "max": decoded.points.max(axis=0).tolist(),
            }
            out += b"\0" * (-len(out) % 4)
            doc["bufferViews"].append({"buffer": 0, "byteOffset": len(out), "byteLength": len(encoded)})
            out += encoded
            primitive["extensions"] = {DRACO: {"bufferView": len(doc["bufferViews"]) - 1, "attributes": ids}}
            for index in [*attributes.values(), primitive["indices"]]:
                doc["accessors"][index].pop("bufferView", None)
    _require(doc, DRACO)
    return join(doc, bytes(out))


def _raw(document: gltf.Document, index: int) -> np.ndarray:
    """Accessor values in their stored component type."""
    accessor = document.json["accessors"][index]
    dtype = gltf._COMPONENT[accessor["componentType"]]
    packed = _elements(document.json, bytes(document.blob), index)
    return np.frombuffer(packed, dtype).reshape(accessor["count"], -1).copy()


def quantized(data: bytes) -> bytes:
    """POSITION as normalized int16 (KHR_mesh_quantization), the dequantization folded into the
    skin's inverse bind matrices as gltfpack does, normals as normalized int8 padded to 4 bytes."""
    doc, blob = unpacked(data)
    document = gltf.Document(doc, bytearray(blob))
    out = bytearray(blob)
    for mesh in doc["meshes"]:
        for primitive in mesh["primitives"]:
            attributes = primitive["attributes"]
            positions = gltf.read_accessor(document, attributes["POSITION"])
            scale = float(np.abs(positions).max())
            ints = np.round(positions / scale * _INT16_MAX).astype(np.int16)
            padded = np.concatenate([ints, np.zeros((len(ints), 1), np.int16)], axis=1)
            attributes["POSITION"] = _append_vertex_accessor(doc, out, padded, 5122, "VEC3")
            if "NORMAL" in attributes:
                normals = gltf.read_accessor(document, attributes["NORMAL"])
                octets = np.round(np.clip(normals, -1, 1) * 127).astype(np.int8)
                padded = np.concatenate([octets, np.zeros((len(octets), 1), np.int8)], axis=1)
                attributes["NORMAL"] = _append_vertex_accessor(doc, out, padded, 5120, "VEC3")
    dequantize = np.diag([scale, scale, scale, 1.0])
    for skin in doc["skins"]:
        ibm = gltf.read_accessor(document, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
        matrices = (ibm @ dequantize).transpose(0, 2, 1).reshape(-1, 16).astype(np.float32)
        out += b"\0" * (-len(out) % 4)
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(out), "byteLength": matrices.nbytes})
        out += matrices.tobytes()
        doc["accessors"].append(
            {"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126, "count": len(matrices), "type": "MAT4"}
        )
        skin["inverseBindMatrices"] = len(doc["accessors"]) - 1
    _require(doc, "KHR_mesh_quantization")
    return join(doc, bytes(out))


def _append_vertex_accessor(doc: dict[str, Any], out: bytearray, padded: np.ndarray, component: int, kind: str) -> int:
    """A normalized vertex accessor over the first columns of `padded` rows (the stride keeps them
    4-byte aligned, as the spec asks of vertex attributes)."""
    out += b"\0" * (-len(out) % 4)
    doc["bufferViews"].append(
        {
            "buffer": 0,
            "byteOffset": len(out),
            "byteLength": padded.nbytes,
            "byteStride": padded.itemsize * padded.shape[1],
            "target": _ARRAY_BUFFER,
        }
    )
    out += padded.tobytes()
    accessor: dict[str, Any] = {
        "bufferView": len(doc["bufferViews"]) - 1,
        "componentType": component,
        "normalized": True,
        "count": len(padded),
        "type": kind,
    }
    if kind == "VEC3" and component == 5122:
        accessor["min"] = padded[:, :3].min(axis=0).tolist()
        accessor["max"] = padded[:, :3].max(axis=0).tolist()
    doc["accessors"].append(accessor)
    return len(doc["accessors"]) - 1


def interleaved(data: bytes) -> bytes:
    """Each primitive's vertex attributes interleaved in one view (POSITION, NORMAL, ... per vertex)."""
    doc, blob = unpacked(data)
    out = bytearray(blob)
    for mesh in doc["meshes"]:
        for primitive in mesh["primitives"]:
            names = list(primitive["attributes"])
            columns = [_elements(doc, blob, primitive["attributes"][n]) for n in names]
            count = doc["accessors"][primitive["attributes"]["POSITION"]]["count"]
            widths = [len(c) // count for c in columns]
            if any(w % 4 for w in widths):
                continue
            rows = np.concatenate(
                [np.frombuffer(c, np.uint8).reshape(count, w) for c, w in zip(columns, widths, strict=True)], axis=1
            )
            out += b"\0" * (-len(out) % 4)
            doc["bufferViews"].append(
                {
                    "buffer": 0,
                    "byteOffset": len(out),
                    "byteLength": rows.nbytes,
                    "byteStride": rows.shape[1],
                    "target": _ARRAY_BUFFER,
                }
            )
            out += rows.tobytes()
            offset = 0
            for name, width in zip(names, widths, strict=True):
                accessor = doc["accessors"][primitive["attributes"][name]]
                accessor |= {"bufferView": len(doc["bufferViews"]) - 1, "byteOffset": offset}
                offset += width
    return join(doc, bytes(out))


def sparse_positions(data: bytes, moved: int) -> tuple[bytes, np.ndarray]:
    """The first primitive's POSITION as a sparse accessor: its view holds the `moved` first
    vertices displaced by one unit, and the sparse values put them back. Also returns the true
    positions (V, 3) float32."""
    doc, blob = unpacked(data)
    document = gltf.Document(doc, bytearray(blob))
    primitive = doc["meshes"][0]["primitives"][0]
    accessor = doc["accessors"][primitive["attributes"]["POSITION"]]
    positions = gltf.read_accessor(document, primitive["attributes"]["POSITION"]).astype(np.float32)
    displaced = positions.copy()
    displaced[:moved] += 1.0
    out = bytearray(blob)
    views = []
    for payload in (displaced.tobytes(), np.arange(moved, dtype=np.uint16).tobytes(), positions[:moved].tobytes()):
        out += b"\0" * (-len(out) % 4)
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(out), "byteLength": len(payload)})
        views.append(len(doc["bufferViews"]) - 1)
        out += payload
    doc["bufferViews"][views[0]]["target"] = _ARRAY_BUFFER
    accessor |= {"bufferView": views[0], "byteOffset": 0}
    accessor["sparse"] = {
        "count": moved,
        "indices": {"bufferView": views[1], "componentType": 5123},
        "values": {"bufferView": views[2]},
    }
    return join(doc, bytes(out)), positions


def _require(doc: dict[str, Any], name: str) -> None:
    for key in ("extensionsUsed", "extensionsRequired"):
        doc[key] = sorted({*doc.get(key, []), name})
