"""Put new skin weights into an FBX with Blender: run by bpy's Python, never imported by the worker.

    python fbx_blender.py IN.fbx WEIGHTS.npz OUT FORMAT
    python fbx_blender.py IN.glb - OUT fbx

Blender imports IN.fbx (its importer keeps each mesh's control points, in order, as the mesh's
vertices), every skinned part's old vertex groups are replaced by the weights in WEIGHTS.npz,
the part is bound to the armature, and Blender's own exporter writes OUT.fbx or OUT.glb
(FORMAT "fbx" or "glb"). A file without bones gets an armature built from the skeleton in
WEIGHTS.npz, placed by the similarity that carries Heatskin's model space onto where Blender
put the mesh.

WEIGHTS.npz holds ``meta`` (JSON: joint_names, parts) and the arrays joint_parents, joint_heads,
and per part ``part{i}_vertices``, ``part{i}_joints``, ``part{i}_weights``. On failure the script
prints the reason to stderr and exits with EXIT_FAILED. The second form converts a glb that
Heatskin already skinned to FBX.
"""

import json
import sys

import bpy
import numpy as np
from mathutils import Matrix, Vector

EXIT_FAILED = 3
"""Exit status when the weights cannot be put on this file; stderr says why."""
MIN_BONE_LENGTH_M = 1e-3
"""Shortest bone kept pointing at its child, in Blender's units (meters); Blender drops zero-length bones."""
LEAF_BONE_LENGTH_M = 1e-2
"""Length given to a leaf bone of a built armature (or one too short), pointing up, in meters."""
SAMPLE_VERTICES = 2048
"""Vertices used to fit the model-to-Blender similarity."""


class Failed(Exception):
    """The weights do not fit the imported file; the message says how."""


def similarity(source: np.ndarray, target: np.ndarray) -> Matrix:
    """The rotation, uniform scale and translation that best carry `source` (N, 3) onto `target`
    (Umeyama's least squares), as a 4x4 Blender Matrix."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    a, b = source - mu_s, target - mu_t
    u, sigma, vt = np.linalg.svd(b.T @ a / len(a))
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = u @ sign @ vt
    spread = max(float((a**2).sum()) / len(a), np.finfo(float).tiny)  # all points at one place: no scale to find
    scale = float(np.trace(np.diag(sigma) @ sign)) / spread
    out = np.eye(4)
    out[:3, :3] = scale * rotation
    out[:3, 3] = mu_t - scale * rotation @ mu_s
    return Matrix(out.tolist())


def world_vertices(obj: bpy.types.Object) -> np.ndarray:
    """(V, 3) positions of a mesh object's vertices in Blender's world space."""
    local = np.zeros(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", local)
    world = np.array(obj.matrix_world)
    return local.reshape(-1, 3) @ world[:3, :3].T + world[:3, 3]


def build_armature(names: list[str], parents: np.ndarray, heads: np.ndarray, to_blender: Matrix) -> bpy.types.Object:
    """An armature whose bones start at `heads` (model space) and point at their first child."""
    armature = bpy.data.objects.new("Armature", bpy.data.armatures.new("Armature"))
    bpy.context.scene.collection.objects.link(armature)
    bpy.context.view_layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    placed = [to_blender @ Vector(h.tolist()) for h in heads]
    bones = []
    for j, name in enumerate(names):
        bone = armature.data.edit_bones.new(name)
        children = np.flatnonzero(parents == j)
        bone.head = placed[j]
        tail = placed[children[0]] if len(children) else None
        if tail is None or (tail - placed[j]).length < MIN_BONE_LENGTH_M:
            tail = placed[j] + Vector((0.0, 0.0, LEAF_BONE_LENGTH_M))
        bone.tail = tail
        if parents[j] >= 0:
            bone.parent = bones[parents[j]]
        bones.append(bone)
    bpy.ops.object.mode_set(mode="OBJECT")
    return armature


def bind(obj: bpy.types.Object, armature: bpy.types.Object, names: list[str], joints, weights) -> None:
    """Replace `obj`'s vertex groups by the new weights and deform it by `armature`."""
    obj.vertex_groups.clear()
    groups = [obj.vertex_groups.new(name=name) for name in names]
    for v in range(len(joints)):
        for j, w in zip(joints[v], weights[v], strict=True):
            if w > 0:
                groups[j].add([v], float(w), "REPLACE")
    for modifier in [m for m in obj.modifiers if m.type == "ARMATURE"]:
        obj.modifiers.remove(modifier)
    obj.modifiers.new("Armature", "ARMATURE").object = armature
    if obj.parent is not armature:
        world = obj.matrix_world.copy()
        obj.parent = armature
        obj.matrix_world = world


def import_gltf(path: str) -> None:
    """Import a glTF without the display shapes Blender's importer makes for bones (meshes the
    FBX exporter would write as the model's own)."""
    bpy.ops.import_scene.gltf(filepath=path)
    shapes = {b.custom_shape for o in bpy.data.objects if o.type == "ARMATURE" for b in o.pose.bones}
    for obj in shapes - {None}:
        bpy.data.objects.remove(obj)


def export(out: str, fmt: str) -> None:
    if fmt == "fbx":
        bpy.ops.export_scene.fbx(filepath=f"{out}.fbx", add_leaf_bones=False, use_armature_deform_only=False)
    elif fmt == "glb":
        bpy.ops.export_scene.gltf(filepath=f"{out}.glb", export_format="GLB")
    else:
        raise Failed(f"unknown output format {fmt!r}")


def main(source: str, weights_path: str, out: str, fmt: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if weights_path == "-":
        import_gltf(source)
        export(out, fmt)
        return
    bpy.ops.import_scene.fbx(filepath=source)
    data = np.load(weights_path, allow_pickle=False)
    meta = json.loads(str(data["meta"]))
    names = meta["joint_names"]
    meshes = {o.name: o for o in bpy.data.objects if o.type == "MESH"}
    parts = []
    for i, name in enumerate(meta["parts"]):
        obj = meshes.get(name)
        if obj is None:
            raise Failed(f"Blender's importer made no mesh object named {name!r}")
        if len(obj.data.vertices) != len(data[f"part{i}_joints"]):
            raise Failed(
                f"Blender imported mesh {name!r} with {len(obj.data.vertices)} vertices; "
                f"Heatskin read {len(data[f'part{i}_joints'])}"
            )
        parts.append(obj)
    armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    if armatures:
        armature = armatures[0]
        missing = sorted(set(names) - {b.name for a in armatures for b in a.data.bones})
        if missing:
            raise Failed(f"Blender's importer made no bone for {', '.join(missing[:5])}")
    else:
        sample = np.linspace(0, len(data["part0_vertices"]) - 1, SAMPLE_VERTICES).astype(int)
        to_blender = similarity(data["part0_vertices"][sample], world_vertices(parts[0])[sample])
        armature = build_armature(names, data["joint_parents"], data["joint_heads"], to_blender)
    for i, obj in enumerate(parts):
        bind(obj, armature, names, data[f"part{i}_joints"], data[f"part{i}_weights"])
    export(out, fmt)


if __name__ == "__main__":
    try:
        main(*sys.argv[-4:])
    except (Failed, RuntimeError) as exc:
        sys.stderr.write(f"{exc}\n")
        sys.exit(EXIT_FAILED)
