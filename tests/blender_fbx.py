"""FBX files for tests/test_fbx.py, made and read back by Blender: run by bpy's Python.

    python blender_fbx.py make MODEL.glb FOLDER    FOLDER/skinned.fbx, bare.fbx (bones, no weights,
                                                   rest pose, no animation), mesh.fbx (no bones)
    python blender_fbx.py inspect FILE...          a JSON line per FILE (.fbx or .glb): Blender's import

The glTF importer's display shapes for bones are left out (`fbx_blender.import_gltf`), so the FBX
holds the model's own meshes only.
"""

import importlib.util
import json
import sys
from pathlib import Path

import bpy

# the writer's own helpers, loaded by path: the worker package needs more than bpy's Python has
_spec = importlib.util.spec_from_file_location(
    "fbx_blender", Path(__file__).resolve().parents[1] / "worker" / "formats" / "fbx_blender.py"
)
fbx_blender = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fbx_blender)


def _export(path: str) -> None:
    bpy.ops.export_scene.fbx(filepath=path, add_leaf_bones=False, bake_anim=False)


def make(model: str, folder: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    fbx_blender.import_gltf(model)
    _export(f"{folder}/skinned.fbx")
    for obj in bpy.data.objects:
        obj.animation_data_clear()
        if obj.type == "ARMATURE":
            for bone in obj.pose.bones:
                bone.matrix_basis.identity()
        if obj.type == "MESH":
            obj.vertex_groups.clear()
            for modifier in [m for m in obj.modifiers if m.type == "ARMATURE"]:
                obj.modifiers.remove(modifier)
    _export(f"{folder}/bare.fbx")
    for obj in [o for o in bpy.data.objects if o.type == "MESH"]:
        placed = obj.matrix_world.copy()
        obj.parent = None
        obj.matrix_world = placed
    for obj in [o for o in bpy.data.objects if o.type == "ARMATURE"]:
        bpy.data.objects.remove(obj)
    _export(f"{folder}/mesh.fbx")


def inspect(*paths: str) -> None:
    for path in paths:
        _inspect(path)


def _inspect(path: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if path.endswith(".glb"):
        fbx_blender.import_gltf(path)
    else:
        bpy.ops.import_scene.fbx(filepath=path)
    meshes = {}
    for obj in [o for o in bpy.data.objects if o.type == "MESH"]:
        names = [g.name for g in obj.vertex_groups]
        weights = [{names[g.group]: g.weight for g in v.groups if g.weight > 0} for v in obj.data.vertices]
        deformed = [m.object.name for m in obj.modifiers if m.type == "ARMATURE" and m.object is not None]
        vertices = fbx_blender.world_vertices(obj).tolist()
        meshes[obj.name] = {"vertices": vertices, "weights": weights, "armatures": deformed}
    bones = {
        b.name: b.parent.name if b.parent else None
        for a in bpy.data.objects
        if a.type == "ARMATURE"
        for b in a.data.bones
    }
    print(json.dumps({"meshes": meshes, "bones": bones}))


if __name__ == "__main__":
    {"make": make, "inspect": inspect}[sys.argv[1]](*sys.argv[2:])
