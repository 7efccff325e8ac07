"""An FBX's skin as ufbx reads it, for tests/test_fbx.py: run as a script, it prints one JSON line.

    python ufbx_skin.py FILE.fbx    {"meshes": {name: {"count", "weights": [{bone: w}]}}, "bones": {name: parent}}

A reader independent of Blender, which writes the files under test. It runs in a process of its
own because ufbx's Python binding can crash on wrappers freed too early (see
worker/formats/fbx_scene.py, whose precautions it takes).
"""

import gc
import json
import os
import sys
from pathlib import Path

import ufbx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from worker.formats.fbx_scene import items


def skin(path: str) -> dict:
    keep: list = []
    scene = ufbx.load_file(path)
    keep.append(scene)
    meshes = {}
    for mesh in items(scene.meshes, keep):
        weights: list[dict[str, float]] = [{} for _ in range(mesh.num_vertices)]
        for deformer in items(mesh.skin_deformers, keep):
            for cluster in items(deformer.clusters, keep):
                keep.append(cluster.bone_node)
                for v, w in zip(cluster.vertices, cluster.weights, strict=True):
                    if w > 0:
                        weights[v][cluster.bone_node.name] = w
        owner = items(mesh.instances, keep)[0]
        meshes[owner.name] = {"count": mesh.num_vertices, "weights": weights}
    bones = {}
    for node in items(scene.nodes, keep):
        if node.bone is not None:
            parent = node.parent
            keep.append(parent)
            bones[node.name] = parent.name if parent is not None and parent.bone is not None else None
    return {"meshes": meshes, "bones": bones}


if __name__ == "__main__":
    gc.disable()
    print(json.dumps(skin(sys.argv[1])))
    sys.stdout.flush()
    os._exit(0)
