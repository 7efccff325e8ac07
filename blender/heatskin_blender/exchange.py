"""Blender data <-> Heatskin files: meshes as one PLY in Blender's own vertex order, the
armature in Heatskin's JSON skeleton format, and the returned weights as vertex groups."""

import json

import bpy


def meshes_as_ply(objects: list[bpy.types.Object]) -> tuple[bytes, list[int]]:
    """All meshes in world space as one ASCII PLY; returns it and each object's vertex offset.

    Every vertex is written in Blender's order (loose ones too), so the i-th weight row that
    comes back belongs to the i-th vertex.
    """
    vertices, faces, offsets = [], [], []
    for obj in objects:
        mesh = obj.data
        mesh.calc_loop_triangles()
        offsets.append(len(vertices))
        matrix = obj.matrix_world
        vertices += [tuple(matrix @ v.co) for v in mesh.vertices]
        faces += [tuple(offsets[-1] + i for i in tri.vertices) for tri in mesh.loop_triangles]
    header = (
        f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = "".join(f"{x:.7g} {y:.7g} {z:.7g}\n" for x, y, z in vertices)
    body += "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
    return (header + body).encode(), offsets


def armature_as_skeleton(armature: bpy.types.Object) -> bytes:
    """The armature's bones (world-space heads and tails, deform flags) as skeleton JSON."""
    matrix = armature.matrix_world
    joints = [
        {
            "name": bone.name,
            "parent": bone.parent.name if bone.parent else None,
            "head": list(matrix @ bone.head_local),
            "tail": list(matrix @ bone.tail_local),
            "deform": bone.use_deform,
        }
        for bone in armature.data.bones
    ]
    return json.dumps({"joints": joints}).encode()


def apply_weights(objects: list[bpy.types.Object], offsets: list[int], armature: bpy.types.Object, result: dict) -> int:
    """Write the weights as vertex groups (one per deforming bone, REPLACE) and make sure each
    mesh has an Armature modifier on `armature`. Returns the number of vertices weighted."""
    part = result["parts"][0]
    bone_names = {b.name for b in armature.data.bones if b.use_deform}
    weighted = 0
    for obj, start in zip(objects, offsets, strict=True):
        count = len(obj.data.vertices)
        everyone = list(range(count))
        groups = {}
        for name in bone_names:
            group = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
            group.remove(everyone)
            groups[name] = group
        for index in range(count):
            names, weights = part["joints"][start + index], part["weights"][start + index]
            for name, weight in zip(names, weights, strict=True):
                if name in groups:
                    groups[name].add([index], weight, "REPLACE")
            weighted += bool(names)
        modifier = next((m for m in obj.modifiers if m.type == "ARMATURE" and m.object == armature), None)
        if modifier is None:
            modifier = obj.modifiers.new(name="Armature", type="ARMATURE")
            modifier.object = armature
    return weighted
