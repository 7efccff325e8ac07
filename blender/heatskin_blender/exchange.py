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


def deform_bones(armature: bpy.types.Object, selected_only: bool) -> list[str]:
    """The bones that take weight: every Deform bone, or only the selected ones among them."""
    return [b.name for b in armature.data.bones if b.use_deform and (b.select or not selected_only)]


def apply_weights(
    objects: list[bpy.types.Object],
    offsets: list[int],
    armature: bpy.types.Object,
    result: dict,
    bones: list[str],
    protect_selected: bool,
) -> tuple[int, set[str]]:
    """Write the weights as vertex groups and make sure each mesh has an Armature modifier on `armature`.

    The groups of `bones` are replaced (emptied, then filled from `result`); the groups of the
    armature's non-deforming bones are removed, so a bone made non-deform since the last run
    leaves no weights behind; other groups are left alone. With `protect_selected`, the
    vertices selected in the mesh keep the weights they had.

    Returns
    -------
    weighted, bound_bones : int, set of str
        Vertices that got weights, and the bones that some vertex got.
    """
    part = result["parts"][0]
    stale = {b.name for b in armature.data.bones if not b.use_deform}
    weighted, bound_bones = 0, set()
    for obj, start in zip(objects, offsets, strict=True):
        for group in [g for g in obj.vertex_groups if g.name in stale]:
            obj.vertex_groups.remove(group)
        free = [v.index for v in obj.data.vertices if not (protect_selected and v.select)]
        groups = {}
        for name in bones:
            group = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
            group.remove(free)
            groups[name] = group
        for index in free:
            names, weights = part["joints"][start + index], part["weights"][start + index]
            for name, weight in zip(names, weights, strict=True):
                if name in groups:
                    groups[name].add([index], weight, "REPLACE")
                    bound_bones.add(name)
            weighted += bool(names)
        modifier = next((m for m in obj.modifiers if m.type == "ARMATURE" and m.object == armature), None)
        if modifier is None:
            modifier = obj.modifiers.new(name="Armature", type="ARMATURE")
            modifier.object = armature
    return weighted, bound_bones
