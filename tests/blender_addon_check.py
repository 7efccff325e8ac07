# ruff: noqa: I001
"""Drive the Blender add-on headless (run with a Python that has `bpy`): build a small armature
and two meshes, skin them through the add-on's operator against HEATSKIN_SERVER, check the
vertex groups. Prints a JSON summary; exits non-zero on any failed check."""

import json
import os
import sys
import traceback
from pathlib import Path

import bpy  # bmesh and mathutils exist only once bpy is imported
import bmesh
from mathutils import Matrix

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "blender"))
import heatskin_blender


def tube(name: str, x: float, z0: float, z1: float, radius: float) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    matrix = Matrix.Translation((x, 0, (z0 + z1) / 2))
    bmesh.ops.create_cone(bm, cap_ends=True, segments=16, radius1=radius, radius2=radius, depth=z1 - z0, matrix=matrix)
    bmesh.ops.subdivide_edges(bm, edges=[e for e in bm.edges if abs(e.verts[0].co.z - e.verts[1].co.z) > 0.01], cuts=8)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def main() -> int:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    heatskin_blender.register()
    scene = bpy.context.scene
    torso = tube("Torso", 0, 1.0, 1.8, 0.25)
    legs = [tube("Leg.L", 0.15, 0.0, 1.05, 0.1), tube("Leg.R", -0.15, 0.0, 1.05, 0.1)]
    legs_obj = legs[0]
    bpy.ops.object.select_all(action="DESELECT")
    for leg in legs:
        leg.select_set(True)
    bpy.context.view_layer.objects.active = legs_obj
    bpy.ops.object.join()
    legs_obj.name = "Legs"

    armature = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
    scene.collection.objects.link(armature)
    bpy.context.view_layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    bones = {}
    for name, parent, head, tail, deform in [
        ("root", None, (0, 0, 0), (0, 0.3, 0), False),
        ("hips", "root", (0, 0, 1.0), (0, 0, 1.3), True),
        ("chest", "hips", (0, 0, 1.3), (0, 0, 1.75), True),
        ("thigh.L", "hips", (0.15, 0, 1.0), (0.15, 0, 0.55), True),
        ("shin.L", "thigh.L", (0.15, 0, 0.55), (0.15, 0, 0.05), True),
        ("thigh.R", "hips", (-0.15, 0, 1.0), (-0.15, 0, 0.55), True),
        ("shin.R", "thigh.R", (-0.15, 0, 0.55), (-0.15, 0, 0.05), True),
    ]:
        bone = armature.data.edit_bones.new(name)
        bone.head, bone.tail, bone.use_deform = head, tail, deform
        if parent:
            bone.parent = bones[parent]
        bones[name] = bone
    bpy.ops.object.mode_set(mode="OBJECT")

    bpy.ops.object.select_all(action="DESELECT")
    for obj in (torso, legs_obj, armature):
        obj.select_set(True)
    bpy.context.view_layer.objects.active = armature
    scene.heatskin.server = os.environ["HEATSKIN_SERVER"]
    scene.heatskin.resolution = 64
    outcome = bpy.ops.object.heatskin_skin()

    checks, summary = [], {"outcome": sorted(outcome)}
    checks.append(outcome == {"FINISHED"})
    for obj in (torso, legs_obj):
        groups = {g.index: g.name for g in obj.vertex_groups}
        sums, dominant = [], []
        for v in obj.data.vertices:
            weights = {groups[g.group]: g.weight for g in v.groups if g.weight > 0}
            sums.append(sum(weights.values()))
            dominant.append(max(weights, key=weights.get) if weights else None)
        summary[obj.name] = {"vertices": len(sums), "min_sum": min(sums), "max_sum": max(sums)}
        checks.append(all(abs(s - 1) < 1e-3 for s in sums))
        checks.append("root" not in groups.values())
        checks.append(any(m.type == "ARMATURE" and m.object == armature for m in obj.modifiers))
        if obj is legs_obj:
            # below the hips, where the torso's volume no longer overlaps the leg
            left = [
                d
                for v, d in zip(obj.data.vertices, dominant, strict=True)
                if (obj.matrix_world @ v.co).x > 0.05 and (obj.matrix_world @ v.co).z < 0.9
            ]
            share = sum(d in ("thigh.L", "shin.L") for d in left) / len(left)
            low = [d for v, d in zip(obj.data.vertices, dominant, strict=True) if (obj.matrix_world @ v.co).z < 0.4]
            summary["left_leg_share"] = share
            checks.append(share > 0.9)
            checks.append(all(d in ("shin.L", "shin.R") for d in low))
        else:
            chest = [d for v, d in zip(obj.data.vertices, dominant, strict=True) if (obj.matrix_world @ v.co).z > 1.5]
            checks.append(all(d == "chest" for d in chest))
    summary["checks"] = checks
    print(json.dumps(summary))
    return 0 if all(checks) else 1


if __name__ == "__main__":
    try:
        code = main()
    except Exception:
        traceback.print_exc()
        code = 2
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # bpy as a module can hang in its exit handlers
