"""Compressed glTF: EXT_meshopt_compression bufferViews and KHR_draco_mesh_compression primitives
decoded into plain accessors, so the reader and the writer see an ordinary document, and
encoded again for the writer (`draco_encode`, `meshopt_encode`, `compact`).

Decoding is the only step whose output size is not the file's size: every decoded size is taken
from the JSON (meshopt's count and stride, the accessor counts Draco must reproduce) and checked
against the job's memory before anything is decoded, and what a decoder returns must have
exactly that size. The decoders are meshoptimizer's own (the `meshopt` binding) and Google's
Draco (`DracoPy`); both check their input's bounds themselves.
"""

import json
from dataclasses import dataclass
from typing import Any

import DracoPy
import meshopt
import numpy as np

from worker.errors import InvalidAsset, LimitExceeded
from worker.formats import buffers, gltf_schema
from worker.limits import Limits

MESHOPT = "EXT_meshopt_compression"
DRACO = "KHR_draco_mesh_compression"
DECODED_SHARE_OF_JOB_MEMORY = 0.25
"""Fraction of a job's memory (Limits.max_job_memory_mb) its decompressed arrays may take, all
decoders together: the pipeline needs the rest."""
_MESHOPT_FILTERS = ("NONE", "OCTAHEDRAL", "QUATERNION", "EXPONENTIAL", "COLOR")
_MESHOPT_ATTRIBUTE_STRIDE_BYTES = range(4, 257, 4)
_MESHOPT_INDEX_STRIDE_BYTES = (2, 4)
_DRACO_MAGIC = b"DRACO"
_DRACO_HEADER_BYTES = 11
"""Magic, version (2), encoder type, method and flags (2): what precedes the connectivity counts."""
_DRACO_TRIANGULAR_MESH, _DRACO_SEQUENTIAL, _DRACO_EDGEBREAKER, _DRACO_METADATA_FLAG = 1, 0, 1, 0x8000


def extension_block(item: dict[str, Any], name: str) -> Any:
    """`item`'s extension `name` (None when absent, or when "extensions" is not an object)."""
    extensions = item.get("extensions")
    return extensions.get(name) if isinstance(extensions, dict) else None


def is_meshopt_fallback(buffer: dict[str, Any]) -> bool:
    """A buffer that only stands in for meshopt-compressed views and may hold no data."""
    extension = extension_block(buffer, MESHOPT)
    return isinstance(extension, dict) and extension.get("fallback") is True


def meshopt_source(view: dict[str, Any], index: int) -> dict[str, Any] | None:
    """The EXT_meshopt_compression block of bufferView `index`, its fields checked; None when plain.

    Returns the block with defaults filled in: buffer, byteOffset, byteLength, byteStride, count,
    mode, filter. Raises InvalidAsset when a field is missing, of the wrong type or out of range.
    """
    block = extension_block(view, MESHOPT)
    if block is None:
        return None
    where = f"glTF bufferView {index}'s {MESHOPT}"
    if not isinstance(block, dict):
        raise InvalidAsset(f"{where} is not an object")
    fields = {"byteOffset": 0, "filter": "NONE"} | block
    for name in ("buffer", "byteOffset", "byteLength", "byteStride", "count"):
        if not buffers.is_count(fields.get(name)):
            raise InvalidAsset(f"{where} has an invalid {name}: {fields.get(name)!r}")
    strides = _MESHOPT_ATTRIBUTE_STRIDE_BYTES if fields.get("mode") == "ATTRIBUTES" else _MESHOPT_INDEX_STRIDE_BYTES
    if fields.get("mode") not in ("ATTRIBUTES", "TRIANGLES", "INDICES") or fields["filter"] not in _MESHOPT_FILTERS:
        raise InvalidAsset(f"{where} has an unknown mode {fields.get('mode')!r} or filter {fields['filter']!r}")
    if fields["byteStride"] not in strides or (fields["mode"] == "TRIANGLES" and fields["count"] % 3):
        raise InvalidAsset(
            f"{where} has a byteStride of {fields['byteStride']} or count {fields['count']} its mode forbids"
        )
    if fields["count"] * fields["byteStride"] != view.get("byteLength"):
        raise InvalidAsset(
            f"{where} decodes to {fields['count']} x {fields['byteStride']} bytes, "
            f"but the bufferView is {view.get('byteLength')!r} bytes long"
        )
    return fields


def decoded_budget_bytes(limits: Limits) -> int:
    """Bytes of decompressed data one job may hold."""
    return int(limits.max_job_memory_mb * 2**20 * DECODED_SHARE_OF_JOB_MEMORY)


def _check_budget(expected: int, limits: Limits, what: str) -> None:
    if expected > decoded_budget_bytes(limits):
        raise LimitExceeded(
            f"the glTF's {what} would decompress to {expected:,} bytes; "
            f"this service decompresses at most {decoded_budget_bytes(limits):,}"
        )


@dataclass(frozen=True)
class MeshoptView:
    """A bufferView that was meshopt-compressed: how to compress it again."""

    view: int
    mode: str
    stride: int


def decode_meshopt_views(doc: dict[str, Any], blob: bytearray, limits: Limits) -> list[MeshoptView]:
    """Replace every meshopt-compressed bufferView of `doc` by its decoded bytes, appended to `blob`;
    returns those views.

    Expects the merged single-buffer form of `worker.formats.gltf.load_document`, where each
    block's byteOffset already counts from the start of `blob`.
    """
    views = doc.get("bufferViews", [])
    sources = [(i, meshopt_source(view, i)) for i, view in enumerate(views)]
    sources = [(i, source) for i, source in sources if source is not None]
    _check_budget(sum(s["count"] * s["byteStride"] for _, s in sources), limits, "meshopt bufferViews")
    for i, source in sources:
        compressed = _bytes_at(blob, source["byteOffset"], source["byteLength"], f"glTF bufferView {i}'s meshopt data")
        try:
            decoded = meshopt.decode_gltf_buffer(
                compressed, source["count"], source["byteStride"], source["mode"], source["filter"]
            )
        except ValueError as exc:
            raise InvalidAsset(f"glTF bufferView {i} holds malformed meshopt data: {exc}") from exc
        payload = np.ascontiguousarray(decoded).tobytes()
        if len(payload) != source["count"] * source["byteStride"]:
            raise InvalidAsset(f"glTF bufferView {i}'s meshopt data decoded to {len(payload)} bytes")
        blob += b"\0" * (-len(blob) % 4)
        others = {k: v for k, v in views[i]["extensions"].items() if k != MESHOPT}
        views[i] = {k: v for k, v in views[i].items() if k != "extensions"} | {
            "buffer": 0,
            "byteOffset": len(blob),
            "byteLength": len(payload),
        }
        if others:
            views[i]["extensions"] = others
        blob += payload
    _drop_extension_name(doc, MESHOPT)
    return [MeshoptView(i, source["mode"], source["byteStride"]) for i, source in sources]


def _bytes_at(blob: bytearray, start: int, length: int, what: str) -> bytes:
    """A copy of `length` bytes of `blob` from `start`, proven inside it (a copy, so that `blob`
    may grow afterwards: a bytearray with a live numpy view cannot be resized)."""
    return buffers.strided_window(buffers.byte_array(blob), start, 1, length, length, what).tobytes()


def draco_primitives(doc: dict[str, Any]) -> list[tuple[int, int, dict[str, Any]]]:
    """(mesh, primitive, extension block) of every Draco-compressed primitive, the blocks checked.

    Raises InvalidAsset when a block names a bufferView or an attribute that does not exist, or a
    compressed primitive has no indices accessor.
    """
    found = []
    views = doc.get("bufferViews", [])
    for m, mesh in enumerate(doc.get("meshes", [])):
        for p, primitive in enumerate(mesh.get("primitives", [])):
            block = extension_block(primitive, DRACO)
            if block is None:
                continue
            where = f"glTF mesh {m} primitive {p}'s {DRACO}"
            if not isinstance(block, dict) or not isinstance(block.get("attributes"), dict):
                raise InvalidAsset(f"{where} has no attributes object")
            if not buffers.is_count(block.get("bufferView")) or block["bufferView"] >= len(views):
                raise InvalidAsset(f"{where} refers to bufferView {block.get('bufferView')!r}, which does not exist")
            for name, unique_id in block["attributes"].items():
                if name not in primitive["attributes"] or not buffers.is_count(unique_id):
                    raise InvalidAsset(f"{where} maps {name!r} to {unique_id!r}: not an attribute of the primitive")
            if "indices" not in primitive or primitive.get("mode", 4) != 4:
                raise InvalidAsset(f"{where} must have indices and triangles, as the extension requires")
            found.append((m, p, block))
    return found


def decode_draco_primitives(
    doc: dict[str, Any], blob: bytearray, limits: Limits, decoded_before: int = 0
) -> list[tuple[int, int]]:
    """Decode every Draco-compressed primitive of `doc` into plain accessors appended to `blob`,
    within the decoding budget less the `decoded_before` bytes other decoders took.

    The accessors the primitive names keep their count, type and componentType: the decoded
    mesh must have exactly as many points and triangle corners, else the file is refused.
    Accessors that already have data (an uncompressed fallback) are left as they are. Returns
    the (mesh, primitive) of each primitive decoded.
    """
    accessors = doc.get("accessors", [])
    found = draco_primitives(doc)
    expected = 0
    for m, p, block in found:
        primitive = doc["meshes"][m]["primitives"][p]
        named = [primitive["attributes"][name] for name in block["attributes"]] + [primitive["indices"]]
        expected += sum(
            accessors[i]["count"] * gltf_schema.element_bytes(accessors[i])
            for i in set(named)
            if "bufferView" not in accessors[i]
        )
    _check_budget(expected + decoded_before, limits, "Draco meshes")
    for m, p, block in found:
        primitive = doc["meshes"][m]["primitives"][p]
        where = f"glTF mesh {m} primitive {p}"
        view = doc["bufferViews"][block["bufferView"]]
        data = _bytes_at(blob, view.get("byteOffset", 0), view["byteLength"], f"{where}'s Draco data")
        if not data.startswith(_DRACO_MAGIC):
            raise InvalidAsset(f"{where}'s Draco data does not start with the Draco header")
        points = accessors[primitive["attributes"]["POSITION"]]["count"] if "POSITION" in block["attributes"] else None
        _check_declared_counts(data, points, accessors[primitive["indices"]]["count"] // 3, where)
        decoded = _draco_decode(data, where)
        corners = np.asarray(decoded.faces).reshape(-1)
        _store(doc, blob, primitive["indices"], corners, where, "indices")
        for name, unique_id in block["attributes"].items():
            attribute = decoded.get_attribute_by_unique_id(unique_id)
            if attribute is None:
                raise InvalidAsset(f"{where}'s Draco data has no attribute {unique_id} for {name}")
            _store(doc, blob, primitive["attributes"][name], np.asarray(attribute["data"]), where, name)
        rest = {k: v for k, v in primitive["extensions"].items() if k != DRACO}
        primitive.pop("extensions")
        if rest:
            primitive["extensions"] = rest
    _drop_extension_name(doc, DRACO)
    return [(m, p) for m, p, _ in found]


def draco_header_counts(data: bytes) -> tuple[int | None, int] | None:
    """(points, triangles) a Draco mesh stream declares ahead of its data, read without decoding;
    points is None for edgebreaker streams, whose seams may add points. None when the header is
    not one this reads (metadata first, a point cloud, a version before 2.2): the decoded sizes
    are still checked after decoding."""
    if len(data) < _DRACO_HEADER_BYTES or not data.startswith(_DRACO_MAGIC):
        return None
    major, minor, encoder_type, method = data[5:9]
    flags = int.from_bytes(data[9:11], "little")
    if encoder_type != _DRACO_TRIANGULAR_MESH or flags & _DRACO_METADATA_FLAG or (major, minor) < (2, 2):
        return None
    if method == _DRACO_SEQUENTIAL:
        triangles, at = _varint(data, _DRACO_HEADER_BYTES)
        points, _ = _varint(data, at)
        return points, triangles
    if method == _DRACO_EDGEBREAKER:
        _, at = _varint(data, _DRACO_HEADER_BYTES + 1)  # after the traversal type: encoded vertices
        triangles, _ = _varint(data, at)
        return None, triangles
    return None


def _varint(data: bytes, at: int) -> tuple[int, int]:
    """An unsigned LEB128 number of at most five bytes at `at`, and the offset after it."""
    value = 0
    for shift in range(0, 35, 7):
        if at >= len(data):
            raise InvalidAsset("the Draco header is truncated")
        value |= (data[at] & 0x7F) << shift
        at += 1
        if not data[at - 1] & 0x80:
            return value, at
    raise InvalidAsset("the Draco header has a count longer than five bytes")


def _check_declared_counts(data: bytes, points: int | None, triangles: int, where: str) -> None:
    """Refuse a Draco stream whose header promises other counts than the glTF accessors."""
    declared = draco_header_counts(data)
    if declared is None:
        return
    if declared[1] != triangles:
        raise InvalidAsset(
            f"{where}'s Draco data declares {declared[1]} triangles; its indices accessor expects {triangles}"
        )
    if None not in (declared[0], points) and declared[0] != points:
        raise InvalidAsset(
            f"{where}'s Draco data declares {declared[0]} points; its POSITION accessor expects {points}"
        )


def _draco_decode(data: bytes, where: str) -> Any:
    try:
        return DracoPy.decode(data)
    except (DracoPy.FileTypeException, ValueError, RuntimeError) as exc:
        raise InvalidAsset(f"{where}'s Draco data cannot be decoded: {exc}") from exc


def _store(doc: dict[str, Any], blob: bytearray, index: int, values: np.ndarray, where: str, what: str) -> None:
    """Give accessor `index` a new bufferView holding `values`, which must match its count and width."""
    accessor = doc["accessors"][index]
    if "bufferView" in accessor:
        return
    width = gltf_schema.ELEMENT_WIDTHS[accessor["type"]]
    rows = values.reshape(len(values), -1) if values.ndim > 1 else values.reshape(-1, 1)
    if rows.shape != (accessor["count"], width):
        raise InvalidAsset(
            f"{where}'s Draco data decodes {what} as {rows.shape[0]} x {rows.shape[1]} values; "
            f"its accessor {index} expects {accessor['count']} x {width}"
        )
    stored = np.ascontiguousarray(rows.astype(gltf_schema.COMPONENT_DTYPES[accessor["componentType"]]))
    payload = stored.tobytes()
    # The bounds a writer gives are those of its data before quantization; plain data must lie
    # within its accessor's bounds, so they become those of the decoded values.
    for bound, reduce in (("min", np.min), ("max", np.max)):
        if bound in accessor and len(stored):
            accessor[bound] = reduce(stored, axis=0).tolist()
    blob += b"\0" * (-len(blob) % 4)
    views = doc.setdefault("bufferViews", [])
    views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(payload)})
    blob += payload
    accessor.pop("byteOffset", None)
    accessor["bufferView"] = len(views) - 1


def _drop_extension_name(doc: dict[str, Any], name: str) -> None:
    """Take a decoded extension out of extensionsUsed/Required and off the buffers."""
    for key in ("extensionsUsed", "extensionsRequired"):
        if key in doc:
            doc[key] = [n for n in doc[key] if n != name]
            if not doc[key]:
                del doc[key]
    for buffer in doc.get("buffers", []):
        extensions = buffer.get("extensions")
        if isinstance(extensions, dict) and name in extensions:
            del extensions[name]
            if not extensions:
                del buffer["extensions"]


@dataclass(frozen=True)
class Decoded:
    """What `decompress` decoded, for the writer to compress again."""

    draco: tuple[tuple[int, int], ...] = ()
    """(mesh, primitive) of each primitive that was Draco-compressed."""
    meshopt: tuple[MeshoptView, ...] = ()


def decompress(doc: dict[str, Any], blob: bytearray, limits: Limits) -> Decoded:
    """Decode every compressed part of a merged document in place (meshopt views, then Draco)."""
    compressed_size = len(blob)
    meshopt_views = decode_meshopt_views(doc, blob, limits)
    draco = decode_draco_primitives(doc, blob, limits, decoded_before=len(blob) - compressed_size)
    if doc.get("buffers"):
        doc["buffers"][0]["byteLength"] = len(blob)
    return Decoded(tuple(draco), tuple(meshopt_views))


def meshopt_encode(rows: np.ndarray, mode: str) -> bytes:
    """(count, stride) uint8 rows as an EXT_meshopt_compression stream of `mode` (no filter: the
    decoded bytes come back exactly)."""
    if mode == "ATTRIBUTES":
        return meshopt.encode_gltf_buffer(rows, mode)
    return meshopt.encode_gltf_buffer(rows.view(np.uint16 if rows.shape[1] == 2 else np.uint32).ravel(), mode)


# --- writing ----------------------------------------------------------------------------

DRACO_POSITION_BITS = 16
"""Quantization of re-encoded Draco positions, in bits per coordinate: a vertex moves by at most
1/65536 of the model's extent, finer than the 11 to 14 bits exporters use."""
_DRACO_GENERIC = 4
"""Draco's attribute type for data it stores as it is (no quantization): everything but positions."""
_VIEW_ALIGNMENT_BYTES = 16
"""Start of each bufferView in a compacted blob: a multiple of every component and matrix size."""


def draco_encode(positions: np.ndarray, faces: np.ndarray, others: list[np.ndarray]) -> tuple[bytes, list[int]] | None:
    """One primitive as a KHR_draco_mesh_compression stream.

    Parameters
    ----------
    positions : (V, 3) float32, model units
    faces : (F, 3) uint32
    others : list of (V, k) arrays, each attribute in its stored component type (normals, UVs,
        joints, weights), stored losslessly; positions are quantized to DRACO_POSITION_BITS.

    Returns
    -------
    The stream and the Draco unique id of the positions, then of each of `others`; None when
    decoding the stream does not give back the same vertex count and triangles.
    """
    encoded = DracoPy.encode(
        positions,
        faces,
        generic_attributes=dict(enumerate(others)),
        preserve_order=True,
        quantization_bits=DRACO_POSITION_BITS,
    )
    decoded = DracoPy.decode(encoded)
    if len(decoded.points) != len(positions) or not np.array_equal(decoded.faces, faces):
        return None
    position_id = next(a["unique_id"] for a in decoded.attributes if a["attribute_type"] != _DRACO_GENERIC)
    return encoded, [position_id, *range(len(others))]


def accessors_used_outside(doc: dict[str, Any], primitives: set[tuple[int, int]]) -> set[int]:
    """Accessors read by a primitive not in `primitives`, a morph target, a skin or an animation."""
    used: set[int] = set()
    for m, mesh in enumerate(doc.get("meshes", [])):
        for p, primitive in enumerate(mesh.get("primitives", [])):
            if (m, p) not in primitives:
                used |= set(primitive.get("attributes", {}).values()) | {primitive.get("indices")}
            used |= {i for target in primitive.get("targets", []) for i in target.values()}
    used |= {skin.get("inverseBindMatrices") for skin in doc.get("skins", [])}
    used |= {i for a in doc.get("animations", []) for s in a.get("samplers", []) for i in (s["input"], s["output"])}
    return used


def compact(doc: dict[str, Any], blob: bytearray) -> bytearray | None:
    """A blob holding only the bufferViews something refers to, the views renumbered in `doc`;
    None (nothing changed) when an extension this module does not know may refer to a view."""
    known = {DRACO, MESHOPT}
    unknown_refs = [
        name
        for item in _objects(doc)
        for name, block in (item.get("extensions") or {}).items()
        if name not in known and "bufferView" in json.dumps(block)
    ]
    if unknown_refs:
        return None
    refs: list[tuple[dict[str, Any], str]] = [(a, "bufferView") for a in doc.get("accessors", []) if "bufferView" in a]
    for accessor in doc.get("accessors", []):
        if "sparse" in accessor:
            refs += [(accessor["sparse"]["indices"], "bufferView"), (accessor["sparse"]["values"], "bufferView")]
    refs += [(image, "bufferView") for image in doc.get("images", []) if "bufferView" in image]
    for mesh in doc.get("meshes", []):
        for primitive in mesh.get("primitives", []):
            if isinstance(extension_block(primitive, DRACO), dict):
                refs.append((primitive["extensions"][DRACO], "bufferView"))
    views = doc.get("bufferViews", [])
    kept = sorted({holder[key] for holder, key in refs})
    new_index = {old: new for new, old in enumerate(kept)}
    out = bytearray()
    for old in kept:
        view = views[old]
        # A compressed view's bytes are its stream's, in buffer 0; its own range is in the fallback.
        place = view["extensions"][MESHOPT] if isinstance(extension_block(view, MESHOPT), dict) else view
        out += b"\0" * (-len(out) % _VIEW_ALIGNMENT_BYTES)
        payload = _bytes_at(blob, place.get("byteOffset", 0), place["byteLength"], f"glTF bufferView {old}")
        place["byteOffset"] = len(out)
        out += payload
    for holder, key in refs:
        holder[key] = new_index[holder[key]]
    doc["bufferViews"] = [views[old] for old in kept]
    if not doc["bufferViews"]:
        del doc["bufferViews"]
    if doc.get("buffers"):
        doc["buffers"][0]["byteLength"] = len(out)
    return out


def _objects(value: Any) -> list[dict[str, Any]]:
    """Every JSON object in a tree."""
    if isinstance(value, dict):
        return [value] + [o for v in value.values() for o in _objects(v)]
    return [o for v in value for o in _objects(v)] if isinstance(value, list) else []
