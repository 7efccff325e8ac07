"""Heatskin for Blender: "Skin with Heatskin" in the Object menu and a panel in the sidebar.

Select one or more meshes and an armature, then run it: the meshes and bones go to your
Heatskin server, a timer follows the job (the interface stays responsive, progress shows in
the status bar), and the weights come back as vertex groups with an Armature modifier, as one
undo step.
"""

import contextlib
import time

import bpy

from . import exchange, transport

POLL_INTERVAL_S = 0.5


class HeatskinSettings(bpy.types.PropertyGroup):
    server: bpy.props.StringProperty(name="Server", default="http://127.0.0.1:8000")
    api_key: bpy.props.StringProperty(name="API key", subtype="PASSWORD", default="")
    resolution: bpy.props.IntProperty(
        name="Resolution", default=128, min=32, max=512, description="Voxels along the longest axis of the model"
    )
    sharpness: bpy.props.FloatProperty(
        name="Sharpness", default=4.0, min=0.1, max=16, description="Higher gives harder joints"
    )
    max_influences: bpy.props.IntProperty(name="Max influences", default=4, min=1, max=8)
    min_weight: bpy.props.FloatProperty(name="Min weight", default=0.01, min=0, max=0.49)

    def params(self) -> dict:
        return {
            "resolution": self.resolution,
            "sharpness": self.sharpness,
            "max_influences": self.max_influences,
            "min_weight": self.min_weight,
        }


def _selection(context) -> tuple[list, object]:
    meshes = [o for o in context.selected_objects if o.type == "MESH"]
    armatures = [o for o in context.selected_objects if o.type == "ARMATURE"]
    active = context.view_layer.objects.active
    armature = active if active is not None and active.type == "ARMATURE" else (armatures[0] if armatures else None)
    return meshes, armature


class HEATSKIN_OT_skin(bpy.types.Operator):
    """Compute skin weights for the selected meshes from the selected armature with Heatskin"""

    bl_idname = "object.heatskin_skin"
    bl_label = "Skin with Heatskin"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012 (Blender reads it as a plain class attribute)

    _timer = None

    @classmethod
    def poll(cls, context):
        meshes, armature = _selection(context)
        return bool(meshes) and armature is not None

    def _start(self, context) -> bool:
        settings = context.scene.heatskin
        self.server, self.api_key = settings.server.rstrip("/"), settings.api_key
        if not bpy.app.online_access and not transport.is_local(self.server):
            self.report(
                {"ERROR"}, "Online access is off (Preferences > System): only a local Heatskin server can be used"
            )
            return False
        self.meshes, self.armature = _selection(context)
        ply, self.offsets = exchange.meshes_as_ply(self.meshes)
        skeleton = exchange.armature_as_skeleton(self.armature)
        files = {"mesh": ("blender.ply", ply), "skeleton": ("armature.json", skeleton)}
        try:
            self.job_id = transport.submit(self.server, self.api_key, files, settings.params())
        except transport.ServerError as exc:
            self.report({"ERROR"}, str(exc))
            return False
        return True

    def _step(self, context) -> str | None:
        """One poll: None while running, else the operator's final state."""
        try:
            job = transport.status(self.server, self.api_key, self.job_id)
            if job["status"] in ("queued", "running"):
                stage = job.get("stage") or job["status"]
                if context.workspace is not None:
                    context.workspace.status_text_set(f"Heatskin: {stage} {round(100 * job['progress'])}%")
                return None
            if job["status"] != "succeeded":
                reason = job["error"]["message"] if job.get("error") else job["status"]
                self.report({"ERROR"}, f"Heatskin: the job {job['status']}: {reason}")
                return "CANCELLED"
            result = transport.result_json(self.server, self.api_key, self.job_id)
        except transport.ServerError as exc:
            self.report({"ERROR"}, str(exc))
            return "CANCELLED"
        weighted = exchange.apply_weights(self.meshes, self.offsets, self.armature, result)
        self.report({"INFO"}, f"Heatskin weighted {weighted} vertices")
        return "FINISHED"

    def _finish(self, context) -> None:
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if context.workspace is not None:
            context.workspace.status_text_set(None)

    def execute(self, context):
        # Without a window (background mode, scripts) there is no event loop to poll from.
        if not self._start(context):
            return {"CANCELLED"}
        while (outcome := self._step(context)) is None:
            time.sleep(POLL_INTERVAL_S)
        return {outcome}

    def invoke(self, context, event):
        if context.window is None:
            return self.execute(context)
        if not self._start(context):
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(POLL_INTERVAL_S, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            with contextlib.suppress(transport.ServerError):
                transport.cancel(self.server, self.api_key, self.job_id)
            self._finish(context)
            self.report({"WARNING"}, "Heatskin: canceled")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        outcome = self._step(context)
        if outcome is None:
            return {"PASS_THROUGH"}
        self._finish(context)
        return {outcome}


class HEATSKIN_PT_panel(bpy.types.Panel):
    bl_label = "Heatskin"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Heatskin"

    def draw(self, context):
        settings = context.scene.heatskin
        layout = self.layout
        for name in ("server", "api_key", "resolution", "sharpness", "max_influences", "min_weight"):
            layout.prop(settings, name)
        layout.operator(HEATSKIN_OT_skin.bl_idname)


def _menu(self, context):
    self.layout.operator(HEATSKIN_OT_skin.bl_idname)


CLASSES = (HeatskinSettings, HEATSKIN_OT_skin, HEATSKIN_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.heatskin = bpy.props.PointerProperty(type=HeatskinSettings)
    bpy.types.VIEW3D_MT_object.append(_menu)


def unregister():
    bpy.types.VIEW3D_MT_object.remove(_menu)
    del bpy.types.Scene.heatskin
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
