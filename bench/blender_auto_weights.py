"""Blender's bone heat on one file, timed: run with a Python that has `bpy` (PyPI's Blender).

`python bench/blender_auto_weights.py IN.glb OUT.glb` imports the file, parents every mesh to
the armature with Automatic Weights (vertex groups replaced), exports a GLB and prints the
seconds of each step, and how many vertices Blender managed to weight, as JSON. Used by bench/vs_blender.py.
"""

import json
import sys
import time

import bpy


def main(source: str, target: str) -> None:
    start = time.perf_counter()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=source)
    imported = time.perf_counter()
    armature = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    for mesh in meshes:
        mesh.vertex_groups.clear()
        for modifier in list(mesh.modifiers):
            mesh.modifiers.remove(modifier)
        mesh.parent = None
    bpy.ops.object.select_all(action="DESELECT")
    for mesh in meshes:
        mesh.select_set(True)
    armature.select_set(True)
    bpy.context.view_layer.objects.active = armature
    bpy.ops.object.parent_set(type="ARMATURE_AUTO")
    weighted = time.perf_counter()
    vertices = sum(len(m.data.vertices) for m in meshes)
    bound = sum(1 for m in meshes for v in m.data.vertices if any(g.weight > 0 for g in v.groups))
    bpy.ops.export_scene.gltf(filepath=target, export_format="GLB")
    done = time.perf_counter()
    print(
        json.dumps(
            {
                "import_s": imported - start,
                "auto_weights_s": weighted - imported,
                "export_s": done - weighted,
                "total_s": done - start,
                "weighted_vertices": bound,
                "vertices": vertices,
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
