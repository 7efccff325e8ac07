"""Every file format Heatskin reads or writes, in one place.

The readers and writers live in their own modules; this table says what each kind of file is
for. `detect` names a kind, the upload checks and batch pairing ask which role it can play, the
CLI and the API build their help, choices and media types from it, and the page and the clients
read it from `GET /v1/formats`. A new format is a row here plus its reader or writer.
"""

from dataclasses import dataclass
from typing import Literal

Role = Literal["mesh", "skeleton"]


@dataclass(frozen=True)
class InputFormat:
    """A kind of file Heatskin reads: `kind` is what `formats.detect` returns for it."""

    kind: str
    label: str
    extensions: tuple[str, ...]
    roles: tuple[Role, ...]
    has_skeleton: bool
    """Whether a mesh of this kind may carry its own skeleton (else a skeleton file must come with it)."""
    written_as: str | None
    """The output format a mesh of this kind is returned in by default."""


@dataclass(frozen=True)
class OutputFormat:
    name: str
    label: str
    extension: str
    media_type: str


INPUTS = (
    InputFormat(
        "gltf", "glTF 2.0 (binary or JSON, also compressed; VRM)", (".glb", ".gltf", ".vrm"), ("mesh",), True, "glb"
    ),
    InputFormat("fbx", "Autodesk FBX (binary or ASCII, 6.1 and 7.x)", (".fbx",), ("mesh",), True, "fbx"),
    InputFormat("smd", "Valve SMD (reference)", (".smd",), ("mesh", "skeleton"), True, "smd"),
    InputFormat("obj", "Wavefront OBJ", (".obj",), ("mesh",), False, "glb"),
    InputFormat("ply", "Stanford PLY", (".ply",), ("mesh",), False, "glb"),
    InputFormat("stl", "STL", (".stl",), ("mesh",), False, "glb"),
    InputFormat("off", "OFF", (".off",), ("mesh",), False, "glb"),
    InputFormat("bvh", "BioVision BVH", (".bvh",), ("skeleton",), True, None),
    InputFormat("skeleton_json", "Heatskin skeleton JSON", (".json",), ("skeleton",), True, None),
)
OUTPUTS = (
    OutputFormat("glb", "glTF binary, skinned", ".glb", "model/gltf-binary"),
    OutputFormat("fbx", "Autodesk FBX, skinned (written by Blender)", ".fbx", "application/octet-stream"),
    OutputFormat("json", "weights as JSON (joint names and weights per vertex)", ".json", "application/json"),
    OutputFormat("smd", "Valve SMD reference, skinned", ".smd", "text/plain"),
)
OUTPUT_NAMES = tuple(f.name for f in OUTPUTS)
VOLUME = OutputFormat(
    "volume", "the voxel body, filaments and heat (with debug_volume)", ".volume", "application/octet-stream"
)
"""Not a skinned file: written beside them only when a job asks for debug_volume."""
DOWNLOAD_NAMES = (*OUTPUT_NAMES, VOLUME.name)


def kinds_for(role: Role) -> tuple[str, ...]:
    """The input kinds that can play `role`."""
    return tuple(f.kind for f in INPUTS if role in f.roles)


def plain_mesh_kinds() -> tuple[str, ...]:
    """Mesh kinds with no skeleton of their own: read as geometry and given a skeleton file."""
    return tuple(f.kind for f in INPUTS if "mesh" in f.roles and not f.has_skeleton)


def extensions_for(role: Role) -> tuple[str, ...]:
    return tuple(ext for f in INPUTS if role in f.roles for ext in f.extensions)


def input_format(kind: str) -> InputFormat:
    return next(f for f in INPUTS if f.kind == kind)


def output_format(name: str) -> OutputFormat:
    return next(f for f in (*OUTPUTS, VOLUME) if f.name == name)


def output_named_by(suffix: str) -> str | None:
    """The output format a file name's suffix ("glb", ".GLB") asks for, if any (.gltf: glb, which we write)."""
    wanted = "." + suffix.lower().lstrip(".")
    if wanted == ".gltf":
        return "glb"
    return next((f.name for f in OUTPUTS if f.extension == wanted), None)


def is_skeleton_only(kind: str) -> bool:
    """A kind that is never a mesh (a batch pairs such a file with the mesh of the same name)."""
    return "mesh" not in input_format(kind).roles


def summary() -> str:
    """One line for help texts and error messages: "meshes: .glb .gltf ...; skeletons: .bvh ..."."""
    return f"meshes: {' '.join(extensions_for('mesh'))}; skeletons: {' '.join(extensions_for('skeleton'))}"


def describe() -> dict:
    """The registry as `GET /v1/formats` answers it."""
    return {
        "inputs": [
            {
                "kind": f.kind,
                "label": f.label,
                "extensions": list(f.extensions),
                "roles": list(f.roles),
                "has_skeleton": f.has_skeleton,
                "written_as": f.written_as,
            }
            for f in INPUTS
        ],
        "outputs": [
            {"name": f.name, "label": f.label, "extension": f.extension, "media_type": f.media_type} for f in OUTPUTS
        ],
        "mesh_extensions": list(extensions_for("mesh")),
        "skeleton_extensions": list(extensions_for("skeleton")),
    }
