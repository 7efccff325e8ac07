"""Readers and writers, one module per format; they work on bytes and arrays only.

This module recognises inputs by their content, builds the Asset from a mesh file and an
optional skeleton file, and writes results in the formats an asset can hold.
"""

import json
from collections.abc import Mapping
from dataclasses import replace
from pathlib import PurePath

from worker import registry
from worker.asset import Asset, PartWeights, Skeleton
from worker.errors import InvalidAsset, UnsupportedFormat
from worker.formats import bvh, fbx, gltf, mesh, skeleton_json, smd
from worker.limits import Limits

OUTPUT_FORMATS = registry.OUTPUT_NAMES


def detect(filename: str, data: bytes) -> str:
    """Name the format of a file from its content (the extension only breaks ties).

    Returns one of "gltf", "fbx", "smd", "bvh", "skeleton_json", "obj", "ply", "stl", "off".
    """
    if not data:
        raise InvalidAsset(f"{filename or 'the file'} is empty")
    suffix = PurePath(filename).suffix.lower().lstrip(".")
    head = data[:4096]
    text = head.decode("utf-8", errors="ignore").lstrip().lower()
    if head[:4] == gltf.GLB_MAGIC:
        return "gltf"
    if fbx.is_fbx(head):
        return "fbx"
    if text.startswith("{"):
        return "gltf" if '"asset"' in text or suffix == "gltf" else "skeleton_json"
    if text.startswith("hierarchy"):
        return "bvh"
    if text.startswith("version") and "nodes" in text:
        return "smd"
    if text.startswith("ply"):
        return "ply"
    if text.startswith(("off", "coff", "noff")) and suffix in ("off", ""):
        return "off"
    if suffix == "stl" and (text.startswith("solid") or len(data) >= 84):
        return "stl"
    if suffix == "obj" or any(line.startswith(("v ", "f ")) for line in text.splitlines()[:200]):
        return "obj"
    raise UnsupportedFormat(f"{filename or 'the file'} is not a format Heatskin reads ({registry.summary()})")


def check_upload(
    filename: str, data: bytes, role: str, limits: Limits | None = None, resources: Mapping[str, bytes] | None = None
) -> str:
    """Cheap checks an upload must pass before it is queued: a known format for its role, and
    for glTF a well-formed document within `limits` whose accessors all stay inside their data
    (nothing is decoded), its external files among `resources` (URI -> bytes). Returns the kind.
    """
    kind = detect(filename, data)
    if kind not in registry.kinds_for(role):
        raise UnsupportedFormat(f"{filename} looks like a {kind} file, which is not a {role} Heatskin reads")
    if kind == "gltf":
        gltf.check(data, resources, limits=limits)
    return kind


VRM_SUFFIX = "vrm"
"""A VRM avatar is a GLB; its result keeps the suffix avatar tools look for."""


def result_suffix(mesh_name: str, fmt: str) -> str:
    """The file suffix of a result in `fmt` for the upload `mesh_name` (a .vrm's GLB stays .vrm)."""
    if fmt == "glb" and PurePath(mesh_name).suffix.lower() == f".{VRM_SUFFIX}":
        return VRM_SUFFIX
    return fmt


def read_skeleton(filename: str, data: bytes, limits: Limits | None = None) -> Skeleton:
    """A skeleton file (BVH, SMD nodes + frame 0, or the JSON skeleton format), within `limits`."""
    kind = detect(filename, data)
    if kind == "bvh":
        skeleton = bvh.read(data)
    elif kind == "skeleton_json":
        skeleton = skeleton_json.read(data)
    elif kind == "smd":
        skeleton = smd.read_skeleton(data)
    else:
        raise UnsupportedFormat(f"{filename} is a {kind} file, not a skeleton (.bvh, .smd or .json)")
    (limits or Limits()).check("joints", len(skeleton), "max_joints")
    return skeleton


def read_asset(
    filename: str,
    data: bytes,
    skeleton_file: tuple[str, bytes] | None = None,
    resources: Mapping[str, bytes] | None = None,
    skeleton_root: str | None = None,
    limits: Limits | None = None,
) -> Asset:
    """The Asset of a mesh file plus an optional separate skeleton file, within `limits`.

    Every count is checked against `limits` as soon as it is known, before the arrays it
    sizes are decoded; the whole asset is checked once more when it is built.
    """
    limits = limits or Limits()
    kind = detect(filename, data)
    skeleton = read_skeleton(*skeleton_file, limits=limits) if skeleton_file else None
    if kind == "smd":
        if skeleton is not None:
            raise InvalidAsset("an SMD carries its own skeleton; do not send a separate one")
        asset = smd.read(data)
    elif kind in mesh.MESH_TYPES:
        if skeleton is None:
            raise InvalidAsset(f"a .{kind} mesh has no skeleton: send a .bvh, .smd or .json skeleton with it")
        asset = gltf.read(mesh.to_glb(data, kind), skeleton=skeleton, limits=limits)
        # trimesh merges an OBJ's objects into one named after the first: the name is no object's
        asset = replace(asset, parts=tuple(replace(p, object_name="") for p in asset.parts))
    elif kind == "fbx":
        asset = fbx.read(data, skeleton=skeleton, limits=limits)
    elif kind == "gltf":
        asset = gltf.read(data, resources, skeleton=skeleton, skeleton_root=skeleton_root, limits=limits)
    else:
        raise UnsupportedFormat(f"{filename} is a {kind} file, not a mesh")
    check_asset(asset, limits)
    return asset


def check_asset(asset: Asset, limits: Limits) -> None:
    """Refuse an asset over `limits`: vertices, triangles and joints."""
    limits.check("vertices", sum(len(p.vertices) for p in asset.parts), "max_vertices")
    limits.check("triangles", sum(len(p.faces) for p in asset.parts), "max_triangles")
    limits.check("joints", len(asset.skeleton), "max_joints")


def output_formats(asset: Asset) -> tuple[str, ...]:
    """Formats this asset can be written in, its own kind first; FBX only where Blender is here to
    write it."""
    own = registry.input_format(asset.kind).written_as or "glb"
    dropped = set() if fbx.can_write() else {"fbx"}
    if asset.kind == "smd":  # the glTF writer edits the document a glTF asset came in (and FBX is
        # converted from that glb); an SMD has none
        dropped |= {"glb", "fbx"}
    if len(asset.skeleton) > smd.MAX_BONES:
        dropped.add("smd")
    ordered = (own, *(name for name in OUTPUT_FORMATS if name != own))
    return tuple(name for name in ordered if name not in dropped)


def to_json(asset: Asset, weights: list[PartWeights]) -> bytes:
    """Per mesh part, per vertex: joint names and weights."""
    names = asset.skeleton.names
    parts = []
    for part, pw in zip(asset.parts, weights, strict=True):
        keep = pw.weights > 0
        parts.append(
            {
                "name": part.name,
                "joints": [[names[j] for j in row[m]] for row, m in zip(pw.joints, keep, strict=True)],
                "weights": [[round(float(x), 6) for x in row[m]] for row, m in zip(pw.weights, keep, strict=True)],
            }
        )
    return json.dumps({"joints": list(names), "parts": parts}).encode()


def cap_influences(weights: PartWeights, most: int) -> PartWeights:
    """Keep the `most` strongest influences of each vertex (columns are sorted) and renormalize."""
    if weights.weights.shape[1] <= most:
        return weights
    kept = weights.weights[:, :most]
    return PartWeights(weights.joints[:, :most], kept / kept.sum(axis=1, keepdims=True))


def check_output(asset: Asset, fmt: str) -> None:
    """Raise UnsupportedFormat unless `asset` can be written as `fmt`."""
    if fmt not in output_formats(asset):
        raise UnsupportedFormat(f"this asset cannot be written as {fmt}; it can be: {', '.join(output_formats(asset))}")


def write(asset: Asset, weights: list[PartWeights], fmt: str) -> bytes:
    """The skinned asset in `fmt` ("glb", "fbx", "smd" or "json")."""
    check_output(asset, fmt)
    if asset.kind == "fbx" and fmt in ("fbx", "glb"):
        return fbx.write(asset, weights, fmt)
    if fmt == "fbx":
        return fbx.from_glb(gltf.write(asset, weights))
    if fmt == "glb":
        return gltf.write(asset, weights)
    if fmt == "smd":
        return smd.write(asset, [cap_influences(w, smd.MAX_LINKS) for w in weights])
    return to_json(asset, weights)


__all__ = [
    "OUTPUT_FORMATS",
    "check_output",
    "detect",
    "output_formats",
    "read_asset",
    "read_skeleton",
    "result_suffix",
    "write",
]
