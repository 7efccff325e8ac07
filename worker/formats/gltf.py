"""glTF 2.0 (.glb, or .gltf with .bin files / data URIs): read a skinned or unskinned
document, write it back with new JOINTS_0/WEIGHTS_0 and everything else untouched.

The JSON is handled as a plain dict rather than through pygltflib's dataclasses: their round
trip drops names on buffers and samplers and writes defaults the author left out, and the
promise here is that only the weights change.
"""

import base64
import json
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from worker.asset import Asset, MeshPart, PartWeights, Skeleton
from worker.errors import InvalidAsset, UnsupportedFormat
from worker.formats import buffers, gltf_compressed, gltf_schema
from worker.formats.ceilings import check_invertible
from worker.limits import Limits

GLB_MAGIC = b"glTF"
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_COMPONENT = gltf_schema.COMPONENT_DTYPES
_WIDTH = gltf_schema.ELEMENT_WIDTHS
_TRIANGLES, _TRIANGLE_STRIP, _TRIANGLE_FAN = 4, 5, 6
_ARRAY_BUFFER = 34962
VRM_EXTENSIONS = ("VRM", "VRMC_vrm", "VRMC_springBone", "VRMC_node_constraint", "VRMC_materials_mtoon")
"""VRM 0.x and 1.0: humanoid bone names, look-at, spring bones and toon materials, all read by the
avatar's runtime, none by the reader; the writer keeps them as they are."""
KNOWN_REQUIRED_EXTENSIONS = (
    "KHR_materials_unlit",
    "KHR_texture_transform",
    "KHR_materials_emissive_strength",
    "KHR_mesh_quantization",
    gltf_compressed.MESHOPT,
    gltf_compressed.DRACO,
    *VRM_EXTENSIONS,
)
"""Required extensions the reader knows: materials and textures pass through, quantized attributes
are normalized or plain integers that `read_accessor` widens, compressed data is decoded
(`gltf_compressed`) before anything is read, and VRM's blocks pass through."""
_KEPT_WEIGHT_SET = re.compile(r"JOINTS_([0-3])")
"""Old weight sets a re-skin keeps in place (zeroed when unused): the first four, never more."""
SYNTHESIZED_FLOOR_BYTES = 2**20
"""An accessor with no data of its own may always expand to this many bytes."""


@dataclass
class Document:
    """A glTF document with all its buffers merged into one binary blob (buffer 0)."""

    json: dict[str, Any]
    blob: bytearray
    warnings: list[str] = field(default_factory=list)
    decoded: gltf_compressed.Decoded = field(default_factory=gltf_compressed.Decoded)
    """What was decompressed on reading, which the writer compresses again."""


@dataclass(frozen=True)
class Binding:
    """Where the skeleton lives in the document, for the writer.

    ``joint_nodes[j]`` is the node of skeleton joint j, or -1 when the writer must create it
    (an external skeleton). ``created`` is True when the input had no skin.
    """

    joint_nodes: tuple[int, ...]
    created: bool


class Source(NamedTuple):
    """What the writer needs of the input besides the asset: `Asset.document` of a glTF."""

    document: Document
    binding: Binding


class PrimitiveRef(NamedTuple):
    """Where a mesh part came from: `MeshPart.source` of a glTF part."""

    node: int
    """The node that instances the mesh (its skin is the part's)."""
    mesh: int
    primitive: int


# --- container --------------------------------------------------------------------------


def _decode_uri(uri: str, resources: Mapping[str, bytes]) -> bytes:
    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except (IndexError, ValueError) as exc:
            raise InvalidAsset(f"glTF buffer has a malformed data URI: {exc}") from exc
    if uri not in resources:
        raise InvalidAsset(f"glTF refers to an external file {uri!r} that was not provided")
    return resources[uri]


def external_uris(data: bytes) -> list[str]:
    """The URIs of the files a .gltf or .glb refers to (buffers, then images; no data: URIs), each
    once, as the document writes them. Only the JSON is read, and only where it names those files:
    the upload's check (`check`) validates the whole document after the files are matched, so
    this skips what is not a string where a URI goes rather than validating the structure twice
    (half of a large upload's check)."""
    doc = _split_glb(data)[0] if data[:4] == GLB_MAGIC else buffers.load_json(data, "the glTF JSON")
    entries = [
        entry
        for kind in ("buffers", "images")
        for entry in (doc.get(kind) if isinstance(doc, dict) and isinstance(doc.get(kind), list) else [])
        if isinstance(entry, dict)
    ]
    uris = [entry.get("uri") for entry in entries]
    return list(dict.fromkeys(uri for uri in uris if isinstance(uri, str) and not uri.startswith("data:")))


def load_document(data: bytes, resources: Mapping[str, bytes] | None = None) -> Document:
    """Parse .glb or .gltf bytes into a Document with a single merged buffer.

    The JSON's structure is checked first (`gltf_schema.check`), and every bufferView against
    the buffer it lies in, so later code may index without checking types again.

    Parameters
    ----------
    data : bytes
    resources : mapping of URI -> bytes for external .bin files and images of a .gltf.
    """
    resources = resources or {}
    if data[:4] == GLB_MAGIC:
        doc, chunks = _split_glb(data)
    else:
        doc, chunks = buffers.load_json(data, "the glTF JSON"), None
    structure = gltf_schema.check(doc)
    if not structure.asset.version.startswith("2"):
        raise InvalidAsset(f"not a glTF 2.0 document: asset.version is {structure.asset.version!r}")
    blobs, empty = [], set()
    for i, buffer in enumerate(structure.buffers):
        if buffer.uri is not None:
            blobs.append(_decode_uri(buffer.uri, resources))
        elif i == 0 and chunks is not None:
            blobs.append(chunks)
        elif gltf_compressed.is_meshopt_fallback(doc["buffers"][i]):
            blobs.append(b"")  # stands in for compressed views only, checked below
            empty.add(i)
            continue
        else:
            raise InvalidAsset(f"glTF buffer {i} has no data")
        if len(blobs[-1]) < buffer.byteLength:
            raise InvalidAsset(f"glTF buffer {i} claims {buffer.byteLength} bytes but holds {len(blobs[-1])}")
    sources = []
    for i, view in enumerate(structure.bufferViews):
        if view.byteOffset + view.byteLength > structure.buffers[view.buffer].byteLength:
            raise InvalidAsset(
                f"glTF bufferView {i} spans bytes {view.byteOffset} to {view.byteOffset + view.byteLength} "
                f"of buffer {view.buffer}, which has {structure.buffers[view.buffer].byteLength}"
            )
        sources.append(_compressed_source(doc["bufferViews"][i], i, structure, empty))
    merged, starts = bytearray(), []
    for blob in blobs:
        merged += b"\0" * (-len(merged) % 16)
        starts.append(len(merged))
        merged += blob
    for view, source in zip(doc.get("bufferViews", []), sources, strict=True):
        view["byteOffset"] = view.get("byteOffset", 0) + starts[view["buffer"]]
        view["buffer"] = 0
        if source is not None:
            source |= {"byteOffset": source["byteOffset"] + starts[source["buffer"]], "buffer": 0}
            view["extensions"][gltf_compressed.MESHOPT] = source
    if doc.get("buffers"):
        doc["buffers"] = [{k: v for k, v in doc["buffers"][0].items() if k != "uri"} | {"byteLength": len(merged)}]
    document = Document(doc, merged)
    for image in doc.get("images", []):
        uri = image.get("uri")
        if uri and not uri.startswith("data:") and uri in resources:
            image.pop("uri")
            image["bufferView"] = _append(document, resources[uri])
            image.setdefault("mimeType", "image/png" if uri.lower().endswith(".png") else "image/jpeg")
        elif uri and not uri.startswith("data:"):
            document.warnings.append(f"image {uri!r} was not provided; the output still refers to it")
    return document


def _compressed_source(
    view: dict[str, Any], index: int, structure: gltf_schema.Document, empty: set[int]
) -> dict[str, Any] | None:
    """The meshopt block of bufferView `index`, proven to lie in a buffer with data; None for a
    plain view, which may not lie in a meshopt fallback buffer that has none."""
    source = gltf_compressed.meshopt_source(view, index)
    if source is None:
        if view["buffer"] in empty:
            raise InvalidAsset(f"glTF bufferView {index} lies in buffer {view['buffer']}, which holds no data")
        return None
    if source["buffer"] >= len(structure.buffers) or source["buffer"] in empty:
        raise InvalidAsset(
            f"glTF bufferView {index}'s compressed data is in buffer {source['buffer']!r}, which has none"
        )
    end = source["byteOffset"] + source["byteLength"]
    if end > structure.buffers[source["buffer"]].byteLength:
        raise InvalidAsset(
            f"glTF bufferView {index}'s compressed data spans bytes {source['byteOffset']} to {end} of buffer "
            f"{source['buffer']}, which has {structure.buffers[source['buffer']].byteLength}"
        )
    return source


def _split_glb(data: bytes) -> tuple[dict[str, Any], bytes | None]:
    if len(data) < 20:
        raise InvalidAsset("GLB file is truncated: shorter than its header")
    _, version, length = struct.unpack_from("<4sII", data)
    if version != 2:
        raise InvalidAsset(f"GLB version {version} is not supported (expected 2)")
    if length > len(data):
        raise InvalidAsset(f"GLB file is truncated: header says {length} bytes, got {len(data)}")
    offset, doc, binary = 12, None, None
    while offset + 8 <= length:
        size, kind = struct.unpack_from("<II", data, offset)
        body = data[offset + 8 : offset + 8 + size]
        if len(body) < size:
            raise InvalidAsset("GLB file is truncated inside a chunk")
        if kind == _CHUNK_JSON and doc is None:
            doc = buffers.load_json(body, "the GLB JSON chunk")
        elif kind == _CHUNK_BIN and binary is None:
            binary = bytes(body)
        offset += 8 + size + (-size % 4)
    if doc is None:
        raise InvalidAsset("GLB file has no JSON chunk")
    return doc, binary


def pack_glb(document: Document) -> bytes:
    """Serialize a Document as GLB bytes."""
    text = json.dumps(document.json, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 4)
    blob = bytes(document.blob) + b"\0" * (-len(document.blob) % 4)
    chunks = struct.pack("<II", len(text), _CHUNK_JSON) + text
    if blob:
        chunks += struct.pack("<II", len(blob), _CHUNK_BIN) + blob
    return struct.pack("<4sII", GLB_MAGIC, 2, 12 + len(chunks)) + chunks


def _append(document: Document, payload: bytes, target: int | None = None) -> int:
    """Append bytes as a new bufferView (4-byte aligned); returns its index."""
    document.blob += b"\0" * (-len(document.blob) % 4)
    view = {"buffer": 0, "byteOffset": len(document.blob), "byteLength": len(payload)}
    if target is not None:
        view["target"] = target
    document.blob += payload
    buffers = document.json.setdefault("buffers", [{}])
    if not buffers:
        buffers.append({})
    buffers[0]["byteLength"] = len(document.blob)
    views = document.json.setdefault("bufferViews", [])
    views.append(view)
    return len(views) - 1


def _component_code(dtype: np.dtype) -> int:
    return next(code for code, known in _COMPONENT.items() if known == dtype)


def add_accessor(document: Document, array: np.ndarray, kind: str, target: int | None = None) -> int:
    """Store an array as a new accessor; returns its index."""
    accessor: dict[str, Any] = {
        "bufferView": _append(document, np.ascontiguousarray(array).tobytes(), target),
        "componentType": _component_code(array.dtype),
        "count": int(array.shape[0]),
        "type": kind,
    }
    accessors = document.json.setdefault("accessors", [])
    accessors.append(accessor)
    return len(accessors) - 1


def _accessor_window(flat: np.ndarray, doc: dict[str, Any], index: int) -> np.ndarray:
    """(count, element size) strided window of `flat` over accessor `index`'s bytes.

    `flat` has one entry per byte of the blob: the blob itself, or a counter per byte. The
    window is proven to lie inside the accessor's bufferView, which lies inside the blob.
    Raises InvalidAsset when the accessor reaches past its data.
    """
    accessor = doc["accessors"][index]
    view = doc["bufferViews"][accessor["bufferView"]]
    element = gltf_schema.element_bytes(accessor)
    view_start = view.get("byteOffset", 0)
    view_bytes = flat[view_start : view_start + view.get("byteLength", 0)]
    return buffers.strided_window(
        view_bytes,
        accessor.get("byteOffset", 0),
        accessor["count"],
        element,
        view.get("byteStride") or element,
        f"glTF accessor {index}",
    )


def read_accessor(document: Document, index: int) -> np.ndarray:
    """Decode accessor `index` to an (count, width) array (float64 for normalized ints).

    An accessor without a bufferView of its own (zeros, or sparse values over zeros) may not
    expand to more bytes than the file's binary data holds, so that a 1 KB file cannot ask for
    gigabytes. Raises InvalidAsset when the accessor reaches past its data.
    """
    accessors = document.json.get("accessors", [])
    if not buffers.is_count(index) or index >= len(accessors):
        raise InvalidAsset(f"glTF refers to accessor {index!r}, which does not exist")
    acc = accessors[index]
    dtype = np.dtype(_COMPONENT[acc["componentType"]])
    width, count = _WIDTH[acc["type"]], acc["count"]
    if "bufferView" in acc:
        out = _stored_values(document, index)
    else:
        expanded = count * gltf_schema.element_bytes(acc)
        if expanded > max(len(document.blob), SYNTHESIZED_FLOOR_BYTES):
            raise InvalidAsset(
                f"glTF accessor {index} has no data of its own but would expand to {expanded:,} bytes, "
                f"more than the file's {len(document.blob):,} bytes of binary data"
            )
        out = np.zeros((count, width), dtype=dtype)
    if "sparse" in acc:
        out = _apply_sparse(document, index, out)
    if acc.get("normalized") and dtype.kind in "iu":
        return np.maximum(out / np.iinfo(dtype).max, -1.0)
    return out


def _stored_values(document: Document, index: int) -> np.ndarray:
    """(count, width) values of accessor `index`'s bufferView, in its stored component type: a copy,
    so that the blob may grow while they are held."""
    accessor = document.json["accessors"][index]
    rows = _accessor_window(buffers.byte_array(document.blob), document.json, index)
    dtype = np.dtype(_COMPONENT[accessor["componentType"]])
    return np.array(rows).view(dtype).reshape(accessor["count"], _WIDTH[accessor["type"]])


def _apply_sparse(document: Document, index: int, dense: np.ndarray) -> np.ndarray:
    """`dense` with accessor `index`'s sparse values put at its sparse indices."""
    acc = document.json["accessors"][index]
    sparse = acc["sparse"]
    if sparse["count"] > acc["count"]:
        raise InvalidAsset(f"glTF accessor {index} has {sparse['count']} sparse values for {acc['count']} elements")
    idx_doc = {
        "bufferView": sparse["indices"]["bufferView"],
        "byteOffset": sparse["indices"].get("byteOffset", 0),
        "componentType": sparse["indices"]["componentType"],
        "count": sparse["count"],
        "type": "SCALAR",
    }
    val_doc = {
        "bufferView": sparse["values"]["bufferView"],
        "byteOffset": sparse["values"].get("byteOffset", 0),
        "componentType": acc["componentType"],
        "count": sparse["count"],
        "type": acc["type"],
    }
    scratch = Document({**document.json, "accessors": [idx_doc, val_doc]}, document.blob)
    where = read_accessor(scratch, 0).ravel().astype(np.int64)
    if where.size and where.max() >= acc["count"]:
        raise InvalidAsset(f"glTF accessor {index} has sparse indices out of range")
    out = dense.copy()
    out[where] = read_accessor(scratch, 1)
    return out


# --- scene graph ------------------------------------------------------------------------


def quaternion_matrices(quaternions: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions, normalized first (as scipy's `Rotation.from_quat`, whose
    module took 0.05-0.09 s of every `heatskin skin` run to import for this alone).

    Parameters
    ----------
    quaternions : (N, 4) float64, x, y, z, w, none of them 0 and none near overflow

    Returns
    -------
    (N, 3, 3) float64
    """
    x, y, z, w = (quaternions / np.linalg.norm(quaternions, axis=1, keepdims=True)).T
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def _local_matrices(nodes: list[dict[str, Any]]) -> np.ndarray:
    """(N, 4, 4) node-to-parent matrices of `nodes`, their rotations converted in one call (one at
    a time, scipy took 15 microseconds a call: 1.5 s for a scene of 100,000 nodes)."""
    matrices = np.zeros((len(nodes), 4, 4))
    if not nodes:
        return matrices
    quaternions = np.array([n.get("rotation", [0, 0, 0, 1]) for n in nodes], dtype=np.float64)  # x, y, z, w
    # Scaled to their largest component (never 0, gltf_schema) so that the normalization neither
    # overflows nor underflows on a hostile 1e308 or 1e-320.
    quaternions /= np.abs(quaternions).max(axis=1, keepdims=True)
    scales = np.array([n.get("scale", [1, 1, 1]) for n in nodes], dtype=np.float64)
    matrices[:, :3, :3] = quaternion_matrices(quaternions) * scales[:, None, :]
    matrices[:, :3, 3] = [n.get("translation", [0, 0, 0]) for n in nodes]
    matrices[:, 3, 3] = 1
    for i, node in enumerate(nodes):
        if "matrix" in node:
            matrices[i] = np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    return matrices


@dataclass(frozen=True)
class Hierarchy:
    """The node tree of a document.

    Attributes
    ----------
    parent : (N,) int64, -1 for roots
    depth : (N,) int64, 0 for roots
    order : (N,) int64, every node after its parent (breadth first)
    world : (N, 4, 4) float64, node-to-scene matrices
    local : (N, 4, 4) float64, node-to-parent matrices
    """

    parent: np.ndarray
    depth: np.ndarray
    order: np.ndarray
    world: np.ndarray
    local: np.ndarray


def _hierarchy(doc: dict[str, Any]) -> Hierarchy:
    """Parents, depths and world matrices of every node, walked without recursion (a 10,000-node
    chain is as cheap as 10,000 siblings)."""
    nodes = doc.get("nodes", [])
    parent = np.full(len(nodes), -1, dtype=np.int64)
    for i, node in enumerate(nodes):
        for child in node.get("children", []):
            if parent[child] >= 0 or child == i:
                raise InvalidAsset(f"glTF node {child} has two parents or is its own child")
            parent[child] = i
    order = list(np.flatnonzero(parent < 0))
    for i in order:  # grows while it is walked: breadth first from the roots
        order.extend(nodes[i].get("children", []))
    if len(order) < len(nodes):
        raise InvalidAsset("glTF node hierarchy has a cycle")
    depth = np.zeros(len(nodes), dtype=np.int64)
    world = np.zeros((len(nodes), 4, 4))
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is refused below, once
        local = _local_matrices(nodes)
        for i in order:
            if parent[i] >= 0:
                depth[i] = depth[parent[i]] + 1
                world[i] = world[parent[i]] @ local[i]
            else:
                world[i] = local[i]
    if not np.isfinite(world).all():
        raise InvalidAsset("glTF node transforms overflow: a translation, rotation or scale is too large")
    return Hierarchy(parent, depth, np.asarray(order, dtype=np.int64), world, local)


def _transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _triangles(doc: Document, primitive: dict[str, Any], n_vertices: int) -> np.ndarray:
    mode = primitive.get("mode", _TRIANGLES)
    if "indices" in primitive:
        indices = read_accessor(doc, primitive["indices"]).ravel().astype(np.int64)
    else:
        indices = np.arange(n_vertices)
    if indices.size and (indices.min() < 0 or indices.max() >= n_vertices):
        raise InvalidAsset("glTF primitive indices point past its vertices")
    if mode == _TRIANGLES:
        return indices[: len(indices) // 3 * 3].reshape(-1, 3)
    if mode == _TRIANGLE_STRIP and len(indices) >= 3:
        k = np.arange(len(indices) - 2)
        tri = np.stack([indices[k], indices[k + 1], indices[k + 2]], axis=1)
        tri[1::2, [0, 1]] = tri[1::2, [1, 0]]
        return tri
    if mode == _TRIANGLE_FAN and len(indices) >= 3:
        k = np.arange(1, len(indices) - 1)
        return np.stack([np.full(len(k), indices[0]), indices[k], indices[k + 1]], axis=1)
    return np.zeros((0, 3), dtype=np.int64)


# --- reading ----------------------------------------------------------------------------


def _mesh_parts(
    document: Document, mesh_node: int, to_model: np.ndarray, joint_mask: np.ndarray | None
) -> list[MeshPart]:
    node = document.json["nodes"][mesh_node]
    mesh = document.json["meshes"][node["mesh"]]
    normal_matrix = _inverse(to_model[:3, :3], f"the transform of glTF node {mesh_node}").T
    parts = []
    for p, primitive in enumerate(mesh.get("primitives", [])):
        attributes = primitive.get("attributes", {})
        if "POSITION" not in attributes:
            continue
        where = f"glTF mesh {node['mesh']} primitive {p}"
        positions = _vertex_attribute(document, attributes, "POSITION", 3, None, where)
        vertices = _transform(positions, to_model)
        if not np.isfinite(vertices).all():
            raise InvalidAsset(f"{where} has vertices too far out to place: its coordinates overflow")
        normals = _vertex_attribute(document, attributes, "NORMAL", 3, len(positions), where)
        parts.append(
            MeshPart(
                vertices=vertices,
                faces=_triangles(document, primitive, len(positions)),
                joint_mask=joint_mask,
                normals=None if normals is None else normals @ normal_matrix,
                uvs=_vertex_attribute(document, attributes, "TEXCOORD_0", 2, len(positions), where),
                source=PrimitiveRef(mesh_node, node["mesh"], p),
                name=f"{mesh.get('name', node['mesh'])}/{p}",
                object_name=str(node.get("name", "")),
            )
        )
    return parts


def _vertex_attribute(
    document: Document, attributes: dict[str, int], name: str, width: int, count: int | None, where: str
) -> np.ndarray | None:
    """(V, width) float64 values of a primitive's attribute (None when absent), finite and as many
    as the primitive's positions."""
    if name not in attributes:
        return None
    values = read_accessor(document, attributes[name]).astype(np.float64)
    if values.shape[1] != width or (count is not None and len(values) != count):
        raise InvalidAsset(
            f"{where} has {len(values)} {name} values of width {values.shape[1]}; "
            f"expected {count if count is not None else 'one per vertex'} of width {width}"
        )
    if not np.isfinite(values).all():
        raise InvalidAsset(f"{where} has non-finite {name} values")
    return values


def _inverse(matrices: np.ndarray, what: str) -> np.ndarray:
    """Inverse of one or more square matrices; InvalidAsset names `what` when one is singular."""
    check_invertible(matrices, what)
    return np.linalg.inv(matrices)


def _skeleton_nodes(doc: dict[str, Any], tree: Hierarchy, joints: list[int]) -> list[int]:
    """Joints plus their mesh-free child nodes (end sites), parents before children."""
    nodes = doc["nodes"]
    chosen = set(joints)
    for j in joints:
        for child in nodes[j].get("children", []):
            if child not in chosen and "mesh" not in nodes[child]:
                chosen.add(child)
    return sorted(chosen, key=lambda i: (tree.depth[i], i))


def _skinned(document: Document, tree: Hierarchy) -> Asset:
    doc = document.json
    nodes, skins, world = doc["nodes"], doc.get("skins", []), tree.world
    mesh_nodes = [i for i, n in enumerate(nodes) if "mesh" in n and "skin" in n]
    used = sorted({nodes[i]["skin"] for i in mesh_nodes})
    inverse_bind: dict[int, np.ndarray] = {}
    for s in used:
        joints = skins[s]["joints"]
        if "inverseBindMatrices" in skins[s]:
            ibm = read_accessor(document, skins[s]["inverseBindMatrices"])
            if ibm.shape != (len(joints), 16):
                raise InvalidAsset(f"glTF skin {s} has {len(ibm)} inverse bind matrices for {len(joints)} joints")
            inverse_bind[s] = ibm.astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
            if not np.isfinite(inverse_bind[s]).all():
                raise InvalidAsset(f"glTF skin {s} has non-finite inverse bind matrices")
        else:
            mesh_world = world[next(i for i in mesh_nodes if nodes[i]["skin"] == s)]
            inverse_bind[s] = _inverse(world[joints], f"a joint transform of glTF skin {s}") @ mesh_world

    # Model space is the first skin's mesh space; a skin sharing a joint with a placed one
    # is brought into it through that joint's bind pose.
    bind_of: dict[int, np.ndarray] = {}
    to_model: dict[int, np.ndarray] = {}
    pending = list(used)
    while pending:
        s = next((s for s in pending if any(j in bind_of for j in skins[s]["joints"])), pending[0])
        pending.remove(s)
        joints = skins[s]["joints"]
        shared = next((k for k, j in enumerate(joints) if j in bind_of), None)
        to_model[s] = np.eye(4) if shared is None else bind_of[joints[shared]] @ inverse_bind[s][shared]
        bind_pose = to_model[s] @ _inverse(inverse_bind[s], f"an inverse bind matrix of glTF skin {s}")
        for k, j in enumerate(joints):
            bind_of.setdefault(j, bind_pose[k])

    order = _skeleton_nodes(doc, tree, list(bind_of))
    position = {node: k for k, node in enumerate(order)}
    bind = np.zeros((len(order), 4, 4))
    for k, node in enumerate(order):
        if node in bind_of:
            bind[k] = bind_of[node]
        else:
            bind[k] = bind[position[int(tree.parent[node])]] @ tree.local[node]
    if not np.isfinite(bind).all():
        raise InvalidAsset("the glTF's bind pose overflows: a joint lies too far out to place")
    skeleton = Skeleton(
        names=tuple(nodes[n].get("name", f"node{n}") for n in order),
        parents=np.array([position.get(int(tree.parent[n]), -1) for n in order], dtype=np.int64),
        bind=bind,
        deform=np.array([n in bind_of for n in order]),
    )
    parts = []
    for i in mesh_nodes:
        s = nodes[i]["skin"]
        mask = np.zeros(len(order), dtype=bool)
        mask[[position[j] for j in skins[s]["joints"]]] = True
        parts += _mesh_parts(document, i, to_model[s], mask)
    return Asset(
        tuple(parts), skeleton, "gltf", Source(document, Binding(tuple(order), created=False)), tuple(document.warnings)
    )


def _largest_free_tree(doc: dict[str, Any], tree: Hierarchy) -> int:
    nodes = doc["nodes"]
    size = np.ones(len(nodes), dtype=np.int64)
    tainted = np.array(["mesh" in n for n in nodes], dtype=bool)
    for i in tree.order[::-1]:  # children before parents
        if tree.parent[i] >= 0:
            size[tree.parent[i]] += size[i]
            tainted[tree.parent[i]] |= tainted[i]
    parent = tree.parent
    candidates = [i for i in range(len(nodes)) if not tainted[i] and (parent[i] < 0 or tainted[parent[i]])]
    if not candidates:
        raise InvalidAsset("no skeleton found: the glTF has no skin and no node tree without meshes")
    return max(candidates, key=lambda i: (size[i], -i))


def _subtree(tree: Hierarchy, root: int) -> np.ndarray:
    """(N,) bool: `root` and every node below it."""
    inside = np.zeros(len(tree.parent), dtype=bool)
    inside[root] = True
    for i in tree.order:
        if tree.parent[i] >= 0 and inside[tree.parent[i]]:
            inside[i] = True
    return inside


def _unskinned(
    document: Document, tree: Hierarchy, skeleton: Skeleton | None, root_name: str | None, limits: Limits
) -> Asset:
    doc = document.json
    nodes = doc.get("nodes", [])
    if skeleton is None:
        if root_name is not None:
            matches = [i for i, n in enumerate(nodes) if n.get("name") == root_name]
            if not matches:
                raise InvalidAsset(f"skeleton_root {root_name!r} is not a node of this glTF")
            root = matches[0]
        else:
            root = _largest_free_tree(doc, tree)
        members = [i for i in np.flatnonzero(_subtree(tree, root)) if i == root or "mesh" not in nodes[i]]
        limits.check("joints", len(members), "max_joints")
        order = sorted(members, key=lambda i: (tree.depth[i], i))
        position = {n: k for k, n in enumerate(order)}
        bind = tree.world[order]
        _inverse(bind, "a joint transform of the skeleton")  # the writer inverts them for the new skin
        skeleton = Skeleton(
            names=tuple(nodes[n].get("name", f"node{n}") for n in order),
            parents=np.array(
                [position.get(int(tree.parent[n]), -1) if n != root else -1 for n in order], dtype=np.int64
            ),
            bind=bind,
            deform=np.ones(len(order), dtype=bool),
        )
        joint_nodes = tuple(int(n) for n in order)
    else:
        joint_nodes = tuple([-1] * len(skeleton))
    chosen = set(joint_nodes)
    seen_meshes: set[int] = set()
    parts = []
    for i, node in enumerate(nodes):
        if "mesh" in node and i not in chosen:
            if node["mesh"] in seen_meshes:
                document.warnings.append(
                    f"mesh {node['mesh']} is used by several nodes; only node {i}'s first use is skinned"
                )
                continue
            seen_meshes.add(node["mesh"])
            parts += _mesh_parts(document, i, tree.world[i], None)
    return Asset(
        tuple(parts), skeleton, "gltf", Source(document, Binding(joint_nodes, created=True)), tuple(document.warnings)
    )


def check_size(document: Document, limits: Limits) -> None:
    """Refuse a document over `limits` from its JSON alone, before any array is decoded.

    Counts every node that places a mesh: a mesh placed by many nodes is skinned many times.
    """
    doc = document.json
    nodes, accessors = doc.get("nodes", []), doc.get("accessors", [])
    limits.check("nodes", len(nodes), "max_nodes")
    for skin in doc.get("skins", []):
        limits.check("joints in one skin", len(skin["joints"]), "max_joints")
    vertices = triangles = 0
    for node in nodes:
        for primitive in doc["meshes"][node["mesh"]].get("primitives", []) if "mesh" in node else []:
            if "POSITION" not in primitive["attributes"]:
                continue
            count = accessors[primitive["attributes"]["POSITION"]]["count"]
            corners = accessors[primitive["indices"]]["count"] if "indices" in primitive else count
            vertices += count
            triangles += corners // 3 if primitive.get("mode", _TRIANGLES) == _TRIANGLES else max(corners - 2, 0)
    limits.check("vertices", vertices, "max_vertices")
    limits.check("triangles", triangles, "max_triangles")


def unsupported_extensions(doc: dict[str, Any]) -> list[str]:
    """Extensions the file says a reader must know, which this one does not."""
    return [name for name in doc.get("extensionsRequired", []) if name not in KNOWN_REQUIRED_EXTENSIONS]


def check(data: bytes, resources: Mapping[str, bytes] | None = None, limits: Limits | None = None) -> Document:
    """The checks a glTF upload passes before it is queued, without decoding any array.

    Its JSON is well formed, it asks for no extension this reader lacks, it is within
    `limits`, and every accessor's elements lie inside its bufferView.
    """
    document = load_document(data, resources)
    missing = unsupported_extensions(document.json)
    if missing:
        raise UnsupportedFormat(
            f"the glTF requires the extension {', '.join(missing)}, which Heatskin cannot read; "
            "export it without that compression or extension"
        )
    check_size(document, limits or Limits())
    gltf_compressed.draco_primitives(document.json)
    blob = buffers.byte_array(document.blob)
    views = document.json.get("bufferViews", [])
    for index, accessor in enumerate(document.json.get("accessors", [])):
        # A compressed view's bytes exist once decoded: its size was checked against its block.
        if (
            "bufferView" in accessor
            and gltf_compressed.extension_block(views[accessor["bufferView"]], gltf_compressed.MESHOPT) is None
        ):
            _accessor_window(blob, document.json, index)
    return document


def read(
    data: bytes,
    resources: Mapping[str, bytes] | None = None,
    skeleton: Skeleton | None = None,
    skeleton_root: str | None = None,
    limits: Limits | None = None,
) -> Asset:
    """Read a glTF into an Asset.

    With a skin, the skin's joints are the skeleton and the bind pose comes from the inverse
    bind matrices. Without one, the skeleton is `skeleton` (from a separate file), or the node
    tree under `skeleton_root`, or the largest node tree that holds no mesh.
    """
    limits = limits or Limits()
    document = check(data, resources, limits)
    document.decoded = gltf_compressed.decompress(document.json, document.blob, limits)
    tree = _hierarchy(document.json)
    has_skin = any("mesh" in n and "skin" in n for n in document.json.get("nodes", []))
    if has_skin and skeleton is not None:
        raise InvalidAsset("this glTF already has a skin; a separate skeleton file is only for unskinned meshes")
    asset = _skinned(document, tree) if has_skin else _unskinned(document, tree, skeleton, skeleton_root, limits)
    if not asset.parts:
        raise InvalidAsset("the glTF has no mesh with triangles to skin")
    return asset


# --- writing ----------------------------------------------------------------------------


def _weight_accessors(
    document: Document, weights: PartWeights, slot_of: np.ndarray, reuse: dict[str, int]
) -> dict[str, int]:
    """JOINTS_n/WEIGHTS_n accessors for one primitive, joints renumbered into the skin.

    `reuse` maps attribute names to old weight accessors whose bytes may be overwritten;
    a column goes there when it has the old element size, else it is appended.
    """
    joints = slot_of[weights.joints]
    w = weights.weights
    # As many sets as the old weights had, where their places can be reused: a file re-skinned
    # with fewer influences keeps its JOINTS_1/WEIGHTS_1, zeroed, rather than orphaning them.
    old_sets = max((int(m[1]) + 1 for name in reuse if (m := _KEPT_WEIGHT_SET.fullmatch(name))), default=0)
    width = 4 * max(int(np.ceil(w.shape[1] / 4)), old_sets)
    joints = np.pad(np.where(w > 0, joints, 0), ((0, 0), (0, width - w.shape[1])))
    w = np.pad(w, ((0, 0), (0, width - w.shape[1]))).astype(np.float32)
    w[:, 0] += (1.0 - w.astype(np.float64).sum(axis=1)).astype(np.float32)
    smallest = np.uint8 if joints.max(initial=0) < 256 else np.uint16
    columns = {}
    for n in range(width // 4):
        # Joints keep the old unsigned type where it holds them all, so they fit the old bytes.
        old_type = (
            np.dtype(_COMPONENT[document.json["accessors"][reuse[f"JOINTS_{n}"]]["componentType"]])
            if f"JOINTS_{n}" in reuse
            else None
        )
        holds = old_type in (np.uint8, np.uint16) and old_type.itemsize >= np.dtype(smallest).itemsize
        dtype = old_type if holds else smallest
        columns[f"JOINTS_{n}"] = joints[:, 4 * n : 4 * n + 4].astype(dtype)
        columns[f"WEIGHTS_{n}"] = np.ascontiguousarray(w[:, 4 * n : 4 * n + 4])
    out = {}
    for name, array in columns.items():
        old = document.json["accessors"][reuse[name]] if name in reuse else None
        if old is not None and old["count"] == len(array) and gltf_schema.element_bytes(old) == array.itemsize * 4:
            out[name] = _overwrite_accessor(document, reuse[name], array)
        else:
            out[name] = add_accessor(document, array, "VEC4", _ARRAY_BUFFER)
    return out


def _overwrite_accessor(document: Document, index: int, array: np.ndarray) -> int:
    """Write a (V, 4) array over an old accessor's own bytes, so re-skinning leaves nothing stale."""
    old = document.json["accessors"][index]
    window = _accessor_window(buffers.byte_array(document.blob), document.json, index)
    window[:] = np.ascontiguousarray(array).view(np.uint8).reshape(len(array), -1)
    kept = {k: old[k] for k in ("name", "byteOffset") if k in old}
    document.json["accessors"][index] = kept | {
        "bufferView": old["bufferView"],
        "componentType": _component_code(array.dtype),
        "count": len(array),
        "type": "VEC4",
    }
    return index


def _ints_in(value: Any) -> set[int]:
    if isinstance(value, bool):
        return set()
    if isinstance(value, int):
        return {value}
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list) else []
    return set().union(*(_ints_in(v) for v in items))


def _extension_values(value: Any) -> list[Any]:
    """Every value stored under an "extensions" key, anywhere in a JSON tree."""
    if isinstance(value, dict):
        return [v for k, v in value.items() if k == "extensions"] + [
            x for k, v in value.items() if k != "extensions" for x in _extension_values(v)
        ]
    return [x for v in value for x in _extension_values(v)] if isinstance(value, list) else []


def _overwritable_weights(document: Document, rewritten: set[tuple[int, int]]) -> set[int]:
    """Old JOINTS_n/WEIGHTS_n accessors that only the re-skinned primitives read, on bytes of their own.

    Any number inside an extension counts as a possible reference, to stay safe with extensions
    this writer does not know.
    """
    doc = document.json
    accessors = doc.get("accessors", [])
    uses: dict[int, int] = {}
    weight_uses: dict[int, int] = {}
    for m, mesh in enumerate(doc.get("meshes", [])):
        for p, primitive in enumerate(mesh.get("primitives", [])):
            named = list(primitive.get("attributes", {}).items())
            named += [(name, i) for target in primitive.get("targets", []) for name, i in target.items()]
            named += [("indices", primitive["indices"])] if "indices" in primitive else []
            for name, index in named:
                uses[index] = uses.get(index, 0) + 1
                if (m, p) in rewritten and name.startswith(("JOINTS_", "WEIGHTS_")):
                    weight_uses[index] = weight_uses.get(index, 0) + 1
    in_extensions = _ints_in(_extension_values(doc))
    other_accessors = {skin.get("inverseBindMatrices") for skin in doc.get("skins", [])} | in_extensions
    other_accessors |= {
        i for a in doc.get("animations", []) for s in a.get("samplers", []) for i in (s["input"], s["output"])
    }
    shared_views = {image["bufferView"] for image in doc.get("images", []) if "bufferView" in image} | in_extensions
    shared_views |= {
        a["sparse"][part]["bufferView"] for a in accessors if "sparse" in a for part in ("indices", "values")
    }
    candidates = [
        i
        for i, count in weight_uses.items()
        if count == uses[i]
        and i not in other_accessors
        and "sparse" not in accessors[i]
        and accessors[i].get("bufferView") not in shared_views | {None}
    ]
    # How many accessors read each blob byte (0, 1, or 2 for "more"): a candidate's bytes must
    # be read by it alone (interleaved attributes share a view, not bytes).
    readers = np.zeros(len(document.blob), dtype=np.uint8)
    try:
        for index, accessor in enumerate(accessors):
            if "bufferView" in accessor:
                window = _accessor_window(readers, doc, index)
                window[:] = np.minimum(window, 1) + 1
    except InvalidAsset:
        return set()  # an accessor past its data: leave everything where it is
    own = set()
    for i in candidates:
        view = doc["bufferViews"][accessors[i]["bufferView"]]
        aligned = (view.get("byteOffset", 0) + accessors[i].get("byteOffset", 0)) % 4 == 0
        apart = (view.get("byteStride") or gltf_schema.element_bytes(accessors[i])) >= gltf_schema.element_bytes(
            accessors[i]
        )
        if aligned and apart and (_accessor_window(readers, doc, i) == 1).all():
            own.add(i)
    return own


def _create_joint_nodes(document: Document, skeleton: Skeleton) -> list[int]:
    """Add an external skeleton as nodes under a new scene root; returns the joint nodes."""
    nodes = document.json.setdefault("nodes", [])
    first = len(nodes)
    for j, name in enumerate(skeleton.names):
        parent = skeleton.parents[j]
        local = skeleton.bind[j] if parent < 0 else np.linalg.inv(skeleton.bind[parent]) @ skeleton.bind[j]
        nodes.append({"name": name, "matrix": [float(x) for x in local.T.ravel()]})
    for j, parent in enumerate(skeleton.parents.tolist()):
        if parent >= 0:
            nodes[first + parent].setdefault("children", []).append(first + j)
    scenes = document.json.setdefault("scenes", [])
    if not scenes:
        scenes.append({"nodes": []})
    scene = scenes[document.json.get("scene", 0)]
    scene.setdefault("nodes", []).extend(first + int(j) for j in np.flatnonzero(skeleton.parents < 0))
    document.json.setdefault("scene", 0)
    return list(range(first, first + len(skeleton)))


def _repack_strided_non_vertex_data(document: Document) -> None:
    """Give inverse bind matrices and animation data tightly packed views.

    The spec allows byteStride only on vertex attribute views; some exporters (blendergltf)
    set it elsewhere, which the validator reports as an error. The values stay the same.
    """
    doc = document.json
    used = [skin["inverseBindMatrices"] for skin in doc.get("skins", []) if "inverseBindMatrices" in skin]
    for animation in doc.get("animations", []):
        for sampler in animation.get("samplers", []):
            used += [sampler["input"], sampler["output"]]
    views = doc.get("bufferViews", [])
    element_sizes: dict[int, set[int]] = {}
    for accessor in doc.get("accessors", []):
        if "bufferView" in accessor:
            element_sizes.setdefault(accessor["bufferView"], set()).add(gltf_schema.element_bytes(accessor))
    for index in sorted(set(used)):
        accessor = doc["accessors"][index]
        view = views[accessor["bufferView"]] if "bufferView" in accessor else {}
        if view.get("byteStride") and element_sizes[accessor["bufferView"]] == {view["byteStride"]}:
            del view["byteStride"]  # the data is packed already: the stride only restated it
        elif view.get("byteStride"):
            values = read_accessor(document, index)
            packed = values.astype(_COMPONENT[accessor["componentType"]])
            accessor["bufferView"] = _append(document, packed.tobytes())
            accessor.pop("byteOffset", None)


def write(asset: Asset, weights: list[PartWeights]) -> bytes:
    """The input document as GLB, with new skin weights and, if it had none, a new skin."""
    original, binding = asset.document
    document = Document(json.loads(json.dumps(original.json)), bytearray(original.blob), decoded=original.decoded)
    _repack_strided_non_vertex_data(document)
    doc = document.json
    nodes = doc["nodes"]
    joint_nodes = list(binding.joint_nodes)
    if binding.created and -1 in joint_nodes:
        joint_nodes = _create_joint_nodes(document, asset.skeleton)
    world = _hierarchy(doc).world
    if binding.created:
        deforming = [j for j in range(len(asset.skeleton)) if asset.skeleton.deform[j]]
        for mesh_node in sorted({part.source.node for part in asset.parts}):
            ibm = np.linalg.inv(asset.skeleton.bind[deforming]) @ world[mesh_node]
            matrices = ibm.transpose(0, 2, 1).reshape(-1, 16).astype(np.float32)
            doc.setdefault("skins", []).append(
                {
                    "joints": [joint_nodes[j] for j in deforming],
                    "inverseBindMatrices": add_accessor(document, matrices, "MAT4"),
                }
            )
            nodes[mesh_node]["skin"] = len(doc["skins"]) - 1
    written: dict[tuple[int, int, int], dict[str, int]] = {}
    overwritable = _overwritable_weights(document, {(part.source.mesh, part.source.primitive) for part in asset.parts})
    for part, part_weights in zip(asset.parts, weights, strict=True):
        mesh_node, mesh, p = part.source
        skin = doc["skins"][nodes[mesh_node]["skin"]]
        slot_of = np.zeros(len(asset.skeleton), dtype=np.int64)
        for slot, node in enumerate(skin["joints"]):
            if node in joint_nodes:
                slot_of[joint_nodes.index(node)] = slot
        primitive = doc["meshes"][mesh]["primitives"][p]
        attributes = primitive["attributes"]
        key = (nodes[mesh_node]["skin"], attributes["POSITION"], part_weights.weights.shape[1])
        if key not in written:
            reuse = {name: i for name, i in attributes.items() if i in overwritable}
            overwritable -= set(reuse.values())
            written[key] = _weight_accessors(document, part_weights, slot_of, reuse)
        for name in [a for a in attributes if a.startswith(("JOINTS_", "WEIGHTS_"))]:
            del attributes[name]
        attributes.update(written[key])
    if _draco_again(document) | _meshopt_again(document):
        compacted = gltf_compressed.compact(doc, document.blob)
        if compacted is not None:
            document.blob = compacted
    return pack_glb(document)


def _view_rows(document: Document, index: int, stride: int) -> np.ndarray:
    """(rows, stride) uint8 copy of bufferView `index`'s bytes (a copy, so that the blob may grow)."""
    view = document.json["bufferViews"][index]
    count = view["byteLength"] // stride
    where = f"glTF bufferView {index}"
    blob = buffers.byte_array(document.blob)
    return np.array(buffers.strided_window(blob, view.get("byteOffset", 0), count, stride, stride, where))


def _meshopt_again(document: Document) -> bool:
    """Compress the views that came meshopt-compressed again (their bytes as written now, new
    weights included), behind a fallback buffer with no data; True when any was."""
    views = document.decoded.meshopt
    if not views:
        return False
    doc = document.json
    fallback_bytes = 0
    for item in views:
        view = doc["bufferViews"][item.view]
        stream = gltf_compressed.meshopt_encode(_view_rows(document, item.view, item.stride), item.mode)
        document.blob += b"\0" * (-len(document.blob) % 4)
        block = {
            "buffer": 0,
            "byteOffset": len(document.blob),
            "byteLength": len(stream),
            "byteStride": item.stride,
            "count": view["byteLength"] // item.stride,
            "mode": item.mode,
        }
        document.blob += stream
        view.setdefault("extensions", {})[gltf_compressed.MESHOPT] = block
        view |= {"buffer": 1, "byteOffset": fallback_bytes}
        fallback_bytes += view["byteLength"] + (-view["byteLength"] % 4)
    doc["buffers"][0]["byteLength"] = len(document.blob)
    doc["buffers"][1:] = [{"byteLength": fallback_bytes, "extensions": {gltf_compressed.MESHOPT: {"fallback": True}}}]
    for key in ("extensionsUsed", "extensionsRequired"):
        doc[key] = sorted({*doc.get(key, []), gltf_compressed.MESHOPT})
    return True


def _draco_again(document: Document) -> bool:
    """Compress the primitives that came Draco-compressed again, new weights included; True when
    they were. Where that is not safe (an accessor another part reads, integer positions, an
    encoding that does not decode to the same mesh) all stay plain."""
    doc = document.json
    primitives = document.decoded.draco
    if not primitives:
        return False
    shared = gltf_compressed.accessors_used_outside(doc, set(primitives))
    planned = []
    for m, p in primitives:
        primitive = doc["meshes"][m]["primitives"][p]
        attributes = primitive["attributes"]
        used = [*attributes.values(), primitive["indices"]]
        dense = all("bufferView" in doc["accessors"][i] and "sparse" not in doc["accessors"][i] for i in used)
        if shared & set(used) or not dense:
            return False
        positions = _stored_values(document, attributes["POSITION"])
        if positions.dtype != np.float32:
            return False
        others = [name for name in attributes if name != "POSITION"]
        faces = read_accessor(document, primitive["indices"]).reshape(-1, 3).astype(np.uint32)
        encoded = gltf_compressed.draco_encode(
            positions, faces, [_stored_values(document, attributes[n]) for n in others]
        )
        if encoded is None:
            return False
        planned.append((primitive, encoded[0], dict(zip(["POSITION", *others], encoded[1], strict=True)), used))
    for primitive, stream, ids, used in planned:
        block = {"bufferView": _append(document, stream), "attributes": ids}
        primitive.setdefault("extensions", {})[gltf_compressed.DRACO] = block
        for index in used:
            doc["accessors"][index].pop("bufferView", None)
            doc["accessors"][index].pop("byteOffset", None)
    for key in ("extensionsUsed", "extensionsRequired"):
        doc[key] = sorted({*doc.get(key, []), gltf_compressed.DRACO})
    return True
