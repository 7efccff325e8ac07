"""Autodesk FBX (binary and ASCII, 6.1 and 7.x): read with ufbx, written by Blender's exporter.

Reading runs ufbx (`worker.formats.fbx_scene`) in a child process capped in address space and
time, so a hostile file costs a bounded amount and a crash in the native parser fails the read
with a reason instead of killing the worker. Writing hands the original file and the new weights
to Blender's FBX importer and exporter (`worker.formats.fbx_blender`, run by the bpy Python in
``.venv-blender`` or ``$HEATSKIN_BLENDER_PYTHON``): the one free FBX writer that Blender, Unity
and Unreal all read skinned. Blender imports binary FBX 7.1 and later only; an ASCII or 6.x file
is written from its arrays instead (a glb of its parts on its skeleton, skinned by the glTF
writer, which Blender converts when FBX is asked for), without its materials.
The Asset's model space is right-handed, Y up, in meters.
"""

import io
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from worker.asset import Asset, MeshPart, PartWeights, Skeleton
from worker.errors import InvalidAsset, LimitExceeded, UnsupportedFormat
from worker.formats import fbx_scene, gltf
from worker.formats.ceilings import (
    MAX_DEPTH,
    MAX_FACES,
    MAX_JOINTS,
    MAX_VERTICES,
    check_coordinates,
    check_invertible,
)
from worker.limits import Limits

BINARY_MAGIC = b"Kaydara FBX Binary  \x00"
ASCII_COMMENT = b"; FBX "
"""How exporters begin an ASCII FBX ("; FBX 7.4.0 project file")."""
ASCII_HEADER = b"FBXHeaderExtension"
"""The block an ASCII FBX opens with, after any comment lines."""
READ_TIMEOUT_S = 60
"""Wall time the ufbx child may take, in seconds (it reads the Adventurer, 0.9 MB, in 0.45 s)."""
READ_MEMORY_FACTOR = 40
"""Address space the ufbx child may take for each byte of the file, in bytes: room for the scene
ufbx builds and the arrays copied out of it."""
READ_MEMORY_BASE_MB = 1024
"""Address space of the ufbx child before the file's share, in MiB (the interpreter, numpy and
ufbx map about 32 MiB; the child peaks at 52 MiB on the Adventurer)."""
WRITE_TIMEOUT_S = 300
"""Wall time Blender may take to import, re-weight and export one file."""
BLENDER_PYTHON_ENV = "HEATSKIN_BLENDER_PYTHON"
"""Environment variable naming the Python that has bpy (default: the checkout's .venv-blender)."""
DEFAULT_BLENDER_PYTHON = Path(__file__).resolve().parents[2] / ".venv-blender" / "bin" / "python"
WRITER_SCRIPT = Path(__file__).with_name("fbx_blender.py")
BLENDER_MIN_VERSION = 7100
"""Oldest FBX version Blender's importer reads (and only binary files)."""


@dataclass(frozen=True)
class Source:
    """What the writer needs besides the weights: the file itself, and the node name of each part."""

    data: bytes
    parts: tuple[str, ...]
    blender_reads: bool


def is_fbx(head: bytes) -> bool:
    """Whether the first bytes of a file are those of a binary or ASCII FBX."""
    if head.startswith(BINARY_MAGIC):
        return True
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    return text.startswith((ASCII_COMMENT, ASCII_HEADER)) or (text.startswith(b";") and ASCII_HEADER in head)


def _scene(data: bytes, limits: Limits) -> dict[str, np.ndarray]:
    """Run ufbx on `data` in a capped child; its arrays, or the reason it refused."""
    caps = {
        "max_joints": limits.max_joints,
        "max_vertices": limits.max_vertices,
        "max_triangles": limits.max_triangles,
        "max_depth": MAX_DEPTH,
        # the child caps itself: a preexec_fn is unsafe in the threads the API writes results in
        "memory_bytes": READ_MEMORY_BASE_MB * 2**20 + READ_MEMORY_FACTOR * len(data),
    }
    try:
        child = subprocess.run(
            [sys.executable, "-I", fbx_scene.__file__, json.dumps(caps)],
            input=data,
            capture_output=True,
            timeout=READ_TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        raise LimitExceeded(f"the FBX took longer than {READ_TIMEOUT_S} s to read") from exc
    reason = child.stderr.decode("utf-8", errors="replace").strip().splitlines() or ["no reason given"]
    if child.returncode == fbx_scene.EXIT_LIMIT:
        raise LimitExceeded(reason[-1])
    if child.returncode == fbx_scene.EXIT_INVALID:
        raise InvalidAsset(reason[-1])
    if child.returncode != 0:
        why = "ran out of memory" if any("MemoryError" in line for line in reason) else "crashed"
        raise InvalidAsset(f"the FBX reader {why} on this file (status {child.returncode}): it is not a readable FBX")
    with np.load(io.BytesIO(child.stdout), allow_pickle=False) as archive:
        return {key: archive[key] for key in archive.files}


def read(data: bytes, skeleton: Skeleton | None = None, limits: Limits | None = None) -> Asset:
    """Read an FBX into an Asset (kind "fbx").

    With bones, the skeleton is the file's: bind matrices from the skin clusters when it is
    skinned, else the rest pose. Without bones, `skeleton` (a separate file, in meters, Y up)
    is used.
    """
    arrays = _scene(data, limits or Limits())
    meta = json.loads(str(arrays["meta"]))
    names = tuple(meta["joint_names"])
    if names and skeleton is not None:
        raise InvalidAsset("this FBX has its own bones; a separate skeleton file is only for a mesh without one")
    if not names and skeleton is None:
        raise InvalidAsset("this FBX has no bones: send a .bvh, .smd or .json skeleton with it")
    if skeleton is None:
        check_coordinates(arrays["joint_bind"], "FBX bind pose")
        check_invertible(arrays["joint_bind"], "the FBX bind pose")
        skeleton = Skeleton(names, arrays["joint_parents"], arrays["joint_bind"], arrays["joint_deform"])
    parts = []
    for i, name in enumerate(meta["parts"]):
        vertices, faces, mask = arrays[f"part{i}_vertices"], arrays[f"part{i}_faces"], arrays[f"part{i}_mask"]
        check_coordinates(vertices, f"FBX mesh {name!r}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise InvalidAsset(f"FBX mesh {name!r} has a polygon corner past its {len(vertices)} control points")
        parts.append(
            MeshPart(
                vertices=vertices,
                faces=faces,
                joint_mask=mask if mask.any() else None,
                source=i,
                name=name,
                object_name=name,
            )
        )
    blender_reads = not meta["ascii"] and meta["version"] >= BLENDER_MIN_VERSION
    document = Source(data, tuple(meta["parts"]), blender_reads)
    return Asset(tuple(parts), skeleton, "fbx", document, tuple(meta["warnings"]))


def blender_python() -> Path:
    """The Python that has bpy, from $HEATSKIN_BLENDER_PYTHON or the checkout's .venv-blender."""
    return Path(os.environ.get(BLENDER_PYTHON_ENV) or DEFAULT_BLENDER_PYTHON)


@cache
def can_write() -> bool:
    """Whether Blender's bpy is installed beside the Python that would run it (looked up once per
    process, on disk: importing bpy to find out takes a second, and every job asks)."""
    python = blender_python()
    return python.exists() and any(python.parent.parent.glob("lib/python3*/site-packages/bpy/__init__*"))


def _blender(source: bytes, suffix: str, weights: dict[str, np.ndarray] | None, fmt: str) -> bytes:
    """Run the Blender writer on `source` (an .fbx with the `weights` arrays to put on it, or a skinned
    .glb to convert) and return the file it wrote as `fmt`."""
    if not can_write():
        raise UnsupportedFormat(
            f"writing {fmt} here needs Blender's bpy ({blender_python()} with bpy, or set {BLENDER_PYTHON_ENV})"
        )
    with tempfile.TemporaryDirectory(prefix="heatskin-fbx-") as work:
        folder = Path(work)
        (folder / f"in.{suffix}").write_bytes(source)
        weights_arg = "-"
        if weights is not None:
            weights_arg = str(folder / "weights.npz")
            np.savez(weights_arg, **weights)
        command = [str(blender_python()), "-I", str(WRITER_SCRIPT), str(folder / f"in.{suffix}"), weights_arg]
        try:
            done = subprocess.run(
                [*command, str(folder / "out"), fmt],
                capture_output=True,
                timeout=WRITE_TIMEOUT_S,
                cwd=work,
                check=False,
            )
        except subprocess.TimeoutExpired as exc:
            raise LimitExceeded(f"Blender took longer than {WRITE_TIMEOUT_S} s to write the {fmt}") from exc
        out = folder / f"out.{fmt}"
        if done.returncode != 0 or not out.exists():
            lines = done.stderr.decode("utf-8", errors="replace").strip().splitlines() or ["no reason given"]
            raise InvalidAsset(f"Blender could not write this asset as {fmt}: {lines[-1]}")
        return out.read_bytes()


def plain_glb(asset: Asset, weights: list[PartWeights]) -> bytes:
    """The parts, vertex order kept, on the asset's skeleton as a skinned glb with nothing else."""
    import trimesh  # a third of a second to import, and only FBX files Blender cannot read need it

    # zero-padded names keep the parts in order through trimesh's scene
    meshes = {f"part{i:06d}": trimesh.Trimesh(p.vertices, p.faces, process=False) for i, p in enumerate(asset.parts)}
    # the asset passed the job's limits when it was read; this document only holds it again
    ceilings = Limits(max_vertices=MAX_VERTICES, max_triangles=MAX_FACES, max_joints=MAX_JOINTS)
    plain = gltf.read(trimesh.Scene(meshes).export(file_type="glb"), skeleton=asset.skeleton, limits=ceilings)
    return gltf.write(plain, weights)


def write(asset: Asset, weights: list[PartWeights], fmt: str = "fbx") -> bytes:
    """The FBX asset re-skinned as `fmt` ("fbx" or "glb"): Blender re-weights the file itself when it
    reads it, else the plain glb stands in (converted by Blender for "fbx")."""
    source: Source = asset.document
    if not (source.blender_reads and can_write()):
        glb = plain_glb(asset, weights)
        return glb if fmt == "glb" else from_glb(glb)
    skeleton = asset.skeleton
    meta = {"joint_names": list(skeleton.names), "parts": list(source.parts)}
    arrays = {"meta": np.array(json.dumps(meta)), "joint_parents": skeleton.parents, "joint_heads": skeleton.heads}
    for part, part_weights in zip(asset.parts, weights, strict=True):
        arrays[f"part{part.source}_vertices"] = part.vertices
        arrays[f"part{part.source}_joints"] = part_weights.joints
        arrays[f"part{part.source}_weights"] = part_weights.weights
    return _blender(source.data, "fbx", arrays, fmt)


def from_glb(glb: bytes) -> bytes:
    """A skinned glb converted to FBX by Blender (output format "fbx" for a glTF input)."""
    return _blender(glb, "glb", None, "fbx")
