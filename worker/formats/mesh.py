"""Plain meshes (.obj, .ply, .stl, .off) converted to an unskinned glTF document by trimesh.

trimesh trusts the counts a file declares and raises many unrelated exception types for bad
files, so every count in a PLY, OFF or binary STL header is checked against the bytes that
follow it (and the reader limits) before trimesh sees the file, and what trimesh returns is
checked again: finite, bounded coordinates and faces that index existing vertices.
"""

import io
import re
import struct

import numpy as np

from worker import registry
from worker.errors import InvalidAsset
from worker.formats.ceilings import MAX_FACES, MAX_VERTICES, check_coordinates, check_count, is_small_count

MESH_TYPES = registry.plain_mesh_kinds()
PLY_MAX_HEADER = 65_536
"""Bytes a PLY header may take before `end_header`."""
PLY_TYPE_BYTES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16", "float16"), 2),
    **dict.fromkeys(("int", "uint", "float", "int32", "uint32", "float32"), 4),
    **dict.fromkeys(("double", "float64", "int64", "uint64"), 8),
}
"""Bytes of each PLY property type trimesh reads."""
ASCII_VALUE_BYTES = 2
"""Fewest bytes one number takes in a text mesh: a digit and a separator."""
STL_HEADER_BYTES = 84
STL_TRIANGLE_BYTES = 50
_PLY_END = re.compile(rb"end_header\r?\n")
_OFF_COMMENT = re.compile(rb"#[^\n]*")


def _ply_element_bytes(properties: list[list[str]], binary: bool) -> int:
    """Fewest bytes one row of an element takes: a list property takes at least its count."""
    if not binary:
        return ASCII_VALUE_BYTES * max(len(properties), 1)
    total = 0
    for words in properties:
        kind = words[2] if words[1] == "list" and len(words) > 2 else words[1] if len(words) > 1 else ""
        if kind not in PLY_TYPE_BYTES:
            raise InvalidAsset(f"PLY property {' '.join(words)[:60]!r} has an unknown type {kind!r}")
        total += PLY_TYPE_BYTES[kind]
    return max(total, 1)


def check_ply_header(data: bytes) -> None:
    """Refuse a PLY whose declared element counts cannot fit in the bytes after its header."""
    end = _PLY_END.search(data, 0, PLY_MAX_HEADER)
    if end is None:
        raise InvalidAsset(f"the PLY header has no end_header line in its first {PLY_MAX_HEADER} bytes")
    lines = [line.split() for line in data[: end.start()].decode("ascii", errors="replace").splitlines()]
    binary = any(words[:1] == ["format"] and words[1:2] != ["ascii"] for words in lines)
    elements: list[tuple[str, int, list[list[str]]]] = []
    for words in lines:
        if words[:1] == ["element"]:
            if len(words) != 3 or not is_small_count(words[2]):
                raise InvalidAsset(f"PLY line {' '.join(words)[:60]!r} is not `element NAME COUNT`")
            elements.append((words[1], int(words[2]), []))
        elif words[:1] == ["property"] and elements:
            elements[-1][2].append(words)
    body = len(data) - end.end()
    needed = 0
    for name, count, properties in elements:
        check_count(count, MAX_VERTICES if name == "vertex" else MAX_FACES, f"PLY {name} count")
        needed += count * _ply_element_bytes(properties, binary)
    if needed > body:
        raise InvalidAsset(f"the PLY header declares elements needing at least {needed:,} bytes; the file has {body:,}")


def check_off_header(data: bytes) -> None:
    """Refuse an OFF whose vertex and face counts cannot fit in the text that follows them."""
    words = _OFF_COMMENT.sub(b"", data[:4096]).split(maxsplit=4)
    counts = words[1:4] if len(words) >= 4 else []
    if len(counts) < 3 or not all(is_small_count(c) for c in counts):
        raise InvalidAsset("an OFF file needs `OFF` then its vertex, face and edge counts as non-negative integers")
    vertices, faces = int(counts[0]), int(counts[1])
    check_count(vertices, MAX_VERTICES, "OFF vertex count")
    check_count(faces, MAX_FACES, "OFF face count")
    needed = ASCII_VALUE_BYTES * (3 * vertices + 4 * faces)
    if needed > len(data):
        raise InvalidAsset(
            f"the OFF header declares {vertices:,} vertices and {faces:,} faces, more than its {len(data):,} bytes hold"
        )


def check_stl_size(data: bytes) -> None:
    """A binary STL must be exactly as long as its triangle count says."""
    if data.lstrip()[:5].lower() == b"solid" and b"facet" in data[:4096]:
        return  # ASCII STL: no declared counts
    if len(data) < STL_HEADER_BYTES:
        raise InvalidAsset(f"a binary STL has an {STL_HEADER_BYTES}-byte header; this file has {len(data)} bytes")
    (triangles,) = struct.unpack_from("<I", data, 80)
    check_count(triangles, MAX_FACES, "STL triangle count")
    expected = STL_HEADER_BYTES + STL_TRIANGLE_BYTES * triangles
    if len(data) != expected:
        raise InvalidAsset(
            f"the binary STL declares {triangles:,} triangles ({expected:,} bytes) but the file has {len(data):,} bytes"
        )


HEADER_CHECKS = {"ply": check_ply_header, "off": check_off_header, "stl": check_stl_size}


def check_geometry(vertices: np.ndarray, faces: np.ndarray, file_type: str) -> None:
    """What trimesh read: bounded counts, finite bounded coordinates, faces on existing vertices."""
    what = f"the {file_type.upper()} mesh"
    check_count(len(vertices), MAX_VERTICES, f"{what} vertices")
    check_count(len(faces), MAX_FACES, f"{what} faces")
    check_coordinates(np.asarray(vertices, dtype=np.float64), f"{what} vertices")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InvalidAsset(f"{what} has a face on vertex {int(faces.max())}; it has {len(vertices)} vertices")


def to_glb(data: bytes, file_type: str) -> bytes:
    """Load a mesh file, keeping vertex order, UVs and materials, and export it as GLB bytes."""
    import trimesh  # a third of a second to import, and only plain meshes need it

    if file_type in HEADER_CHECKS:
        HEADER_CHECKS[file_type](data)
    try:
        scene = trimesh.load(io.BytesIO(data), file_type=file_type, process=False, force="scene")
    except Exception as exc:  # trimesh raises many unrelated types for bad files
        raise InvalidAsset(f"could not read the {file_type.upper()} mesh: {exc}") from exc
    meshes = [g for g in scene.geometry.values() if len(getattr(g, "faces", [])) > 0]
    if not meshes:
        raise InvalidAsset(f"the {file_type.upper()} file has no triangles")
    for geometry in meshes:
        check_geometry(np.asarray(geometry.vertices), np.asarray(geometry.faces), file_type)
    try:
        return scene.export(file_type="glb")
    except Exception as exc:  # the exporter meets the same odd values through other code paths
        raise InvalidAsset(f"the {file_type.upper()} mesh cannot be converted: {exc}") from exc
