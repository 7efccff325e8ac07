"""What the Blender add-on sends for a .glb (run with a Python that has `bpy`):
`blender_payload.py OUT_DIR MODEL.glb...` imports each model with Blender's default glTF
importer, builds the add-on's own PLY and skeleton JSON from its meshes and armature (the ones a
user would select: the meshes the armature deforms), and writes them with the artist's weights as
the importer left them in vertex groups, per vertex in the PLY's order. Writes OUT_DIR/STEM.ply,
STEM.json and STEM.npz (`artist`: (V, J) float32, rows of vertices in no group are NaN; `bones`:
the J bone names). Prints a JSON summary; exits non-zero on any failure."""

import json
import os
import sys
import traceback
from pathlib import Path

import bpy
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "blender"))
from heatskin_blender import exchange


def deformed_meshes(armature: bpy.types.Object) -> list[bpy.types.Object]:
    """The meshes whose Armature modifier uses `armature`, in the scene's order."""
    return [
        o
        for o in bpy.context.scene.objects
        if o.type == "MESH" and any(m.type == "ARMATURE" and m.object == armature for m in o.modifiers)
    ]


def artist_weights(meshes: list[bpy.types.Object], bones: list[str]) -> np.ndarray:
    """(V, J) weights from the meshes' vertex groups named after `bones`, in the PLY's vertex order."""
    column = {name: j for j, name in enumerate(bones)}
    rows = []
    for obj in meshes:
        groups = {g.index: column.get(g.name) for g in obj.vertex_groups}
        dense = np.zeros((len(obj.data.vertices), len(bones)), dtype=np.float32)
        for vertex in obj.data.vertices:
            for g in vertex.groups:
                if groups[g.group] is not None:
                    dense[vertex.index, groups[g.group]] += g.weight
        rows.append(dense)
    weights = np.concatenate(rows)
    weights[weights.sum(axis=1) == 0] = np.nan  # no artist weight: left out of the scores
    return weights


def export(model: Path, out_dir: Path) -> dict:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(model))
    bpy.context.view_layer.update()  # matrix_world is evaluated by now in a Blender a user works in
    armatures = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    armature = max(armatures, key=lambda a: len(deformed_meshes(a)))
    meshes = deformed_meshes(armature)
    ply, _ = exchange.meshes_as_ply(meshes)
    bones = [b.name for b in armature.data.bones]
    (out_dir / f"{model.stem}.ply").write_bytes(ply)
    (out_dir / f"{model.stem}.json").write_bytes(exchange.armature_as_skeleton(armature))
    np.savez(out_dir / f"{model.stem}.npz", artist=artist_weights(meshes, bones), bones=np.array(bones))
    return {"model": model.stem, "meshes": len(meshes), "bones": len(bones), "armatures": len(armatures)}


def main(out_dir: Path, models: list[Path]) -> int:
    print(json.dumps([export(model, out_dir) for model in models]))
    return 0


if __name__ == "__main__":
    try:
        code = main(Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]])
    except Exception:
        traceback.print_exc()
        code = 2
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # bpy as a module can hang in its exit handlers
