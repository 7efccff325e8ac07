# ruff: noqa: I001
"""Drive the Blender add-on headless (run with a Python that has `bpy`): build a small armature
and two meshes, skin them through the add-on's operator against HEATSKIN_SERVER, check the
vertex groups. `blender_addon_check.py [skin|no-worker]`: "skin" skins from Edit Mode, then
again after bone changes; "no-worker" expects a server with no worker. Prints a JSON summary;
exits non-zero on any failed check."""

import json
import math
import os
import sys
import tempfile
import traceback
from pathlib import Path
from types import SimpleNamespace

import bpy  # bmesh, mathutils and addon_utils exist only once bpy is imported
import addon_utils
import bmesh
from mathutils import Matrix, Vector

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "blender"))


RIG_OFFSET = (0.0, 0.2, 0.1)
"""Where the rig object stands, in metres: any offset, so parenting must keep the meshes in place."""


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


def weights_of(obj: bpy.types.Object) -> list[dict[str, float]]:
    """Each vertex's {group name: weight}, weights above zero."""
    names = {g.index: g.name for g in obj.vertex_groups}
    return [{names[g.group]: g.weight for g in v.groups if g.weight > 0} for v in obj.data.vertices]


def dominant_bones(obj: bpy.types.Object) -> list[str | None]:
    return [max(w, key=w.get) if w else None for w in weights_of(obj)]


def world_points(obj: bpy.types.Object) -> list:
    return [obj.matrix_world @ v.co for v in obj.data.vertices]


def build_scene() -> tuple[list[bpy.types.Object], bpy.types.Object]:
    """A torso, two legs joined into one object, and a seven-bone rig whose root does not deform."""
    scene = bpy.context.scene
    torso = tube("Torso", 0, 1.0, 1.8, 0.25)
    legs = [tube("Leg.L", 0.15, 0.0, 1.05, 0.1), tube("Leg.R", -0.15, 0.0, 1.05, 0.1)]
    legs_obj = legs[0]
    select_only(legs, legs_obj)
    bpy.ops.object.join()
    legs_obj.name = "Legs"

    armature = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
    scene.collection.objects.link(armature)
    armature.location = RIG_OFFSET  # bones authored in the rig's own space: exports must be world space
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
        bone.head, bone.tail = Vector(head) - Vector(RIG_OFFSET), Vector(tail) - Vector(RIG_OFFSET)
        bone.use_deform = deform
        if parent:
            bone.parent = bones[parent]
        bones[name] = bone
    bpy.ops.object.mode_set(mode="OBJECT")
    return [torso, legs_obj], armature


def select_only(objects: list[bpy.types.Object], active: bpy.types.Object) -> None:
    bpy.ops.object.select_all(action="DESELECT")
    for obj in objects:
        obj.select_set(True)
    bpy.context.view_layer.objects.active = active


def last_run() -> list[tuple[str, str]]:
    return [tuple(line) for line in json.loads(bpy.context.scene.heatskin.last_run)]


def check_first_run_in_mesh_edit_mode(meshes: list, armature, server: str, checks: dict) -> None:
    """The server typed without a scheme; the torso in Edit Mode with 200 loose vertices just added."""
    torso, legs_obj = meshes
    preferences().server = server.removeprefix("http://")
    select_only([*meshes, armature], torso)
    bpy.ops.object.mode_set(mode="EDIT")
    edited = bmesh.from_edit_mesh(torso.data)
    for i in range(200):
        edited.verts.new((0.1 * math.cos(i), 0.1 * math.sin(i), 1.2 + i / 1000))
    bmesh.update_edit_mesh(torso.data)
    before = len(torso.data.vertices)  # the mesh data lags behind until Edit Mode ends
    outcome = bpy.ops.object.heatskin_skin()
    checks["finished"] = outcome == {"FINISHED"}
    checks["left edit mode"] = torso.mode == "OBJECT" and legs_obj.mode == "OBJECT"
    checks["new vertices skinned"] = len(torso.data.vertices) == before + 200
    checks["summary shown"] = last_run()[0][0] == "INFO" and "weighted" in last_run()[0][1]
    for obj in meshes:
        sums = [sum(w.values()) for w in weights_of(obj)]
        checks[f"{obj.name} sums to 1"] = all(abs(s - 1) < 1e-3 for s in sums)
        checks[f"{obj.name} has no root group"] = "root" not in obj.vertex_groups
        checks[f"{obj.name} armature modifier"] = any(
            m.type == "ARMATURE" and m.object == armature for m in obj.modifiers
        )
    # below the hips, where the torso's volume no longer overlaps the leg
    pairs = list(zip(world_points(legs_obj), dominant_bones(legs_obj), strict=True))
    left = [d for p, d in pairs if p.x > 0.05 and p.z < 0.9]
    checks["left leg follows the left bones"] = sum(d in ("thigh.L", "shin.L") for d in left) / len(left) > 0.9
    checks["feet follow the shins"] = all(d in ("shin.L", "shin.R") for p, d in pairs if p.z < 0.4)
    chest = [d for p, d in zip(world_points(torso), dominant_bones(torso), strict=True) if p.z > 1.5]
    checks["top of the torso follows the chest"] = all(d == "chest" for d in chest)


def check_rerun_in_armature_edit_mode(meshes: list, armature, checks: dict) -> None:
    """chest made non-deform and a neck bone added in the armature's Edit Mode; an unknown name
    in exclude_bones, which the job warns about."""
    select_only([*meshes, armature], armature)
    settings = bpy.context.scene.heatskin
    settings.bone_sharpness = "head"
    try:
        bpy.ops.object.heatskin_skin()
        checks["a bad bone sharpness is refused"] = False
    except RuntimeError as exc:
        checks["a bad bone sharpness is refused"] = "is not NAME=NUMBER" in str(exc)
    bpy.ops.object.mode_set(mode="EDIT")
    armature.data.edit_bones["chest"].use_deform = False
    neck = armature.data.edit_bones.new("neck")
    neck.head, neck.tail = Vector((0, 0, 1.55)) - Vector(RIG_OFFSET), Vector((0, 0, 1.75)) - Vector(RIG_OFFSET)
    neck.parent = armature.data.edit_bones["chest"]
    settings.exclude_bones, settings.bone_sharpness = "nosuch*", "thigh.*=6"
    outcome = bpy.ops.object.heatskin_skin()
    checks["rerun finished"] = outcome == {"FINISHED"} and armature.mode == "OBJECT"
    for obj in meshes:
        checks[f"{obj.name} lost the non-deform group"] = "chest" not in obj.vertex_groups
        checks[f"{obj.name} still sums to 1"] = all(abs(sum(w.values()) - 1) < 1e-3 for w in weights_of(obj))
    checks["the new bone got weight"] = "neck" in dominant_bones(meshes[0])
    checks["the job's warning shown"] = any(level == "WARNING" and "nosuch*" in text for level, text in last_run())
    settings.exclude_bones = settings.bone_sharpness = ""


class RecordingLayout:
    """Stands in for the sidebar's UILayout, which only a window has: records what the panel draws."""

    def __init__(self) -> None:
        self.props: list[str] = []
        self.labels: list[tuple[str, str]] = []
        self.operators: list[str] = []

    def prop(self, owner, name: str) -> None:
        self.props.append(name)

    def label(self, text: str, icon: str = "NONE") -> None:
        self.labels.append((text, icon))

    def operator(self, idname: str, text: str = "") -> SimpleNamespace:
        self.operators.append(text or idname)
        return SimpleNamespace()

    def column(self, align: bool = False) -> "RecordingLayout":
        return self


def check_panel_shows_the_last_run(checks: dict) -> None:
    """After the rerun: its summary and the job's warning in the sidebar, with icons Blender knows."""
    layout = RecordingLayout()
    bpy.types.HEATSKIN_PT_panel.draw(SimpleNamespace(layout=layout), bpy.context)
    icons = {item.identifier for item in bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items}
    shown = " ".join(text for text, _ in layout.labels)
    checks["panel shows the warning"] = "unknown bone names ignored: nosuch*" in shown
    checks["panel shows the summary"] = "Heatskin weighted" in shown
    checks["panel icons exist"] = all(icon in icons for _, icon in layout.labels)
    checks["panel offers the bone fields"] = {"exclude_bones", "bone_sharpness", "selected_bones_only"} <= set(
        layout.props
    )
    checks["panel offers skin and parent"] = "Skin and Parent" in layout.operators


def check_selected_bones_protected_vertices_and_parenting(meshes: list, armature, checks: dict) -> None:
    """The Object > Parent entry: only the left leg's bones, every torso vertex selected (so protected)."""
    torso, legs_obj = meshes
    for bone in armature.data.bones:
        bone.select = bone.name in ("thigh.L", "shin.L")
    for vertex in torso.data.vertices:
        vertex.select = True
    for vertex in legs_obj.data.vertices:
        vertex.select = False
    torso_before, legs_before = weights_of(torso), weights_of(legs_obj)
    places = [obj.matrix_world.copy() for obj in meshes]
    settings = bpy.context.scene.heatskin
    settings.selected_bones_only, settings.protect_selected = True, True
    select_only([*meshes, armature], armature)
    outcome = bpy.ops.object.heatskin_skin(parent=True)
    settings.selected_bones_only, settings.protect_selected = False, False
    checks["selected-bones run finished"] = outcome == {"FINISHED"}
    bpy.context.view_layer.update()  # matrix_world follows a new parent only once evaluated
    checks["protected vertices kept their weights"] = weights_of(torso) == torso_before
    legs_after = weights_of(legs_obj)
    checks["unselected bones' groups untouched"] = all(
        {k: v for k, v in after.items() if k not in ("thigh.L", "shin.L")}
        == {k: v for k, v in before.items() if k not in ("thigh.L", "shin.L")}
        for before, after in zip(legs_before, legs_after, strict=True)
    )
    checks["selected bones took the left leg"] = all(
        {"thigh.L", "shin.L"} & set(w) for p, w in zip(world_points(legs_obj), legs_after, strict=True) if p.x > 0.05
    )
    checks["parented where they stood"] = all(
        obj.parent == armature and same_matrix(obj.matrix_world, place)
        for obj, place in zip(meshes, places, strict=True)
    )


def same_matrix(a: Matrix, b: Matrix) -> bool:
    return all(abs(x - y) < 1e-6 for row_a, row_b in zip(a, b, strict=True) for x, y in zip(row_a, row_b, strict=True))


def check_key_stays_out_of_the_blend(checks: dict) -> None:
    """The key set in the preferences is not in a saved file, and one that add-on 0.1 saved in
    the scene is gone once the file is opened and saved again. Opens a file: run it last."""
    preferences().api_key = "hs-test-key-that-must-not-travel"
    folder = Path(tempfile.mkdtemp())
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "shared.blend"))
    saved = (folder / "shared.blend").read_bytes()
    checks["key not saved in the .blend"] = b"hs-test-key-that-must-not-travel" not in saved
    checks["server not saved in the .blend"] = preferences().server.encode() not in saved
    preferences().api_key = ""
    bpy.context.scene.heatskin["api_key"] = "hs-legacy-key-saved-by-0.1"
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "legacy.blend"))
    checks["a legacy key is in the old file"] = b"hs-legacy-key-saved-by-0.1" in (folder / "legacy.blend").read_bytes()
    bpy.ops.wm.open_mainfile(filepath=str(folder / "legacy.blend"))
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "resaved.blend"))
    checks["the legacy key leaves it"] = b"hs-legacy-key-saved-by-0.1" not in (folder / "resaved.blend").read_bytes()


def check_no_worker(meshes: list, armature, server: str, checks: dict) -> None:
    """Against a server with no worker the job must not wait forever; with online access off
    (as in a script) a server off this machine is refused before anything is sent."""
    select_only([*meshes, armature], armature)
    preferences().server = "skin.example.com:8000"
    try:
        bpy.ops.object.heatskin_skin()
        checks["remote server refused offline"] = False
    except RuntimeError as exc:
        checks["remote server refused offline"] = "Online access is off" in str(exc)
    preferences().server = server
    try:
        bpy.ops.object.heatskin_skin()
        checks["canceled"] = False
    except RuntimeError as exc:  # an operator that reports an error raises it in a script
        checks["canceled"] = "no worker is running" in str(exc)
    checks["says no worker"] = any(level == "ERROR" and "no worker is running" in text for level, text in last_run())
    checks["meshes untouched"] = all(not obj.vertex_groups for obj in meshes)


def preferences():
    return bpy.context.preferences.addons["heatskin_blender"].preferences


def main(scenario: str) -> int:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("heatskin_blender", default_set=True, handle_error=None)
    meshes, armature = build_scene()
    bpy.context.scene.heatskin.resolution = 64
    server, checks = os.environ["HEATSKIN_SERVER"], {}
    if scenario == "no-worker":
        check_no_worker(meshes, armature, server, checks)
    else:
        check_first_run_in_mesh_edit_mode(meshes, armature, server, checks)
        check_rerun_in_armature_edit_mode(meshes, armature, checks)
        check_panel_shows_the_last_run(checks)
        check_selected_bones_protected_vertices_and_parenting(meshes, armature, checks)
        check_key_stays_out_of_the_blend(checks)
    print(json.dumps({"checks": checks, "last_run": last_run()}))
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    try:
        code = main(sys.argv[1] if len(sys.argv) > 1 else "skin")
    except Exception:
        traceback.print_exc()
        code = 2
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # bpy as a module can hang in its exit handlers
