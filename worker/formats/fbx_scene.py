"""The FBX scene as plain arrays, read by ufbx in a child process: `python -I fbx_scene.py CAPS`.

The parent (`worker.formats.fbx`) sends the file on stdin and the caps as arguments, and reads an
``.npz`` archive (no pickles) from stdout. ufbx's Python binding frees an element's wrapper too
early when the wrapper is dropped or collected and the element is reached again, which crashes
the process; here every wrapper is kept alive for the life of the scene, the cycle collector is
off (the process lives for one file) and the process leaves without tearing the scene down, and
the process boundary turns any crash left into a failed read rather than a dead worker.

Model space is right-handed, Y up, in meters (glTF's convention): ufbx converts the file's axes
and unit. Each FBX mesh instance is one part, its control points in file order (so a writer can
put weights back on the same vertices), its polygons fanned into triangles.
"""

import gc
import io
import json
import os
import resource
import sys
from typing import Any

import numpy as np

EXIT_INVALID = 3
"""Exit status of a file ufbx refuses or that holds nothing to skin; stderr says why."""
EXIT_LIMIT = 4
"""Exit status of a file over one of the caps; stderr says which."""


class Refused(Exception):
    """A file this reader does not turn into arrays, with the exit status that says why."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def matrix(value: Any) -> np.ndarray:
    """ufbx Matrix (four column Vec3s) -> (4, 4) float64 affine."""
    out = np.eye(4)
    out[:3, :] = np.asarray(value, dtype=np.float64).T
    return out


def items(elements: Any, keep: list[Any]) -> list[Any]:
    """The members of a ufbx list, with the list and each member kept alive in `keep`."""
    members = list(elements)
    keep.append(elements)
    keep.extend(members)
    return members


def check_cap(what: str, value: int, cap: int) -> None:
    """Refuse a count over its cap before the arrays it sizes are copied."""
    if value > cap:
        raise Refused(EXIT_LIMIT, f"the FBX has {value:,} {what}; this service accepts at most {cap:,}")


def fan_triangles(faces: np.ndarray, vertex_indices: np.ndarray) -> np.ndarray:
    """Polygons -> triangles over control points, each polygon fanned from its first corner.

    Parameters
    ----------
    faces : (P, 2) uint32
        First index and corner count of each polygon (points and lines have under 3 corners).
    vertex_indices : (I,) int64
        Control point of each polygon corner.

    Returns
    -------
    (F, 3) int64
    """
    begin, count = faces[:, 0].astype(np.int64), faces[:, 1].astype(np.int64)
    fans = np.maximum(count - 2, 0)
    first = np.repeat(begin, fans)
    step = np.arange(int(fans.sum())) - np.repeat(np.cumsum(fans) - fans, fans) + 1
    corners = np.stack([first, first + step, first + step + 1], axis=1)
    return vertex_indices[corners]


def joint_nodes(scene: Any, keep: list[Any]) -> list[Any]:
    """Bones (FBX LimbNodes) and the nodes skin clusters bind to, parents before children."""
    chosen: dict[int, Any] = {}
    for node in items(scene.nodes, keep):
        if node.bone is not None:
            chosen[node.element_id] = node
    for cluster in items(scene.skin_clusters, keep):
        bone = cluster.bone_node
        if bone is not None:
            keep.append(bone)
            chosen.setdefault(bone.element_id, bone)
    return sorted(chosen.values(), key=lambda n: (n.node_depth, n.typed_id))


def bind_poses(scene: Any, keep: list[Any]) -> dict[int, np.ndarray]:
    """Node element id -> bone-to-world matrix, from the file's bind poses (FBX Pose nodes)."""
    poses: dict[int, np.ndarray] = {}
    for pose in items(scene.poses, keep):
        if pose.is_bind_pose:
            for bone_pose in items(pose.bone_poses, keep):
                keep.append(bone_pose.bone_node)
                poses.setdefault(bone_pose.bone_node.element_id, matrix(bone_pose.bone_to_world))
    return poses


def skeleton_arrays(scene: Any, nodes: list[Any], keep: list[Any]) -> dict[str, np.ndarray]:
    """Parents, bind matrices and deform flags of the joints.

    A joint takes the bind pose of the skin cluster that binds it, else the file's bind pose
    (a Pose node), else its rest pose relative to its parent joint (or to the world, for a root).
    """
    index = {n.element_id: k for k, n in enumerate(nodes)}
    bound: dict[int, np.ndarray] = {}
    for cluster in items(scene.skin_clusters, keep):
        if cluster.bone_node is not None:
            bound.setdefault(cluster.bone_node.element_id, matrix(cluster.bind_to_world))
    posed = bind_poses(scene, keep)
    parents = np.full(len(nodes), -1, dtype=np.int64)
    bind = np.zeros((len(nodes), 4, 4))
    for k, node in enumerate(nodes):
        parent = node.parent
        while parent is not None and parent.element_id not in index:
            keep.append(parent)
            parent = parent.parent
        if parent is not None:
            parents[k] = index[parent.element_id]
        if node.element_id in bound or node.element_id in posed:
            bind[k] = bound.get(node.element_id, posed.get(node.element_id))
        elif parents[k] >= 0:
            bind[k] = bind[parents[k]] @ matrix(node.node_to_parent)
        else:
            bind[k] = matrix(node.node_to_world)
    deform = np.array([n.element_id in bound for n in nodes]) if bound else np.ones(len(nodes), dtype=bool)
    return {"joint_parents": parents, "joint_bind": bind, "joint_deform": deform}


def part_arrays(mesh: Any, node: Any, index: dict[int, int], keep: list[Any]) -> tuple[dict[str, np.ndarray], int]:
    """One mesh instance: vertices where its node places them, triangles and its skin's joints
    (the mask is empty when unskinned). Returns the arrays and the number of skin deformers.

    The node's placement, not the skin clusters' mesh bind matrix: Blender's importer (the writer)
    places the mesh so. The two can differ: in CesiumMan made into FBX by Blender by 3.5 cm, and
    the node's placement is the one that matches the glb's bind pose.
    """
    deformers = items(mesh.skin_deformers, keep)
    to_world = matrix(node.geometry_to_world)
    mask = np.zeros(len(index), dtype=bool)
    if deformers:
        for cluster in items(deformers[0].clusters, keep):
            if cluster.bone_node is not None:
                mask[index[cluster.bone_node.element_id]] = True
    points = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    vertices = points @ to_world[:3, :3].T + to_world[:3, 3]
    faces = fan_triangles(np.asarray(mesh.faces).reshape(-1, 2), np.asarray(mesh.vertex_indices, dtype=np.int64))
    return {"vertices": vertices, "faces": faces, "mask": mask}, len(deformers)


def read_scene(data: bytes, caps: dict[str, int]) -> bytes:
    """The FBX `data` as an ``.npz`` archive: ``meta`` (JSON text), the joint arrays, and per part
    ``part{i}_vertices``, ``part{i}_faces``, ``part{i}_mask``."""
    import ufbx  # here, in the child: the reader imports this module for its path and exit codes only

    try:
        scene = ufbx.load_memory(
            data,
            target_axes=ufbx.axes_right_handed_y_up,
            target_unit_meters=1.0,
            space_conversion=ufbx.SpaceConversion.MODIFY_GEOMETRY,
            ignore_animation=True,
            ignore_embedded=True,
            load_external_files=False,
            node_depth_limit=caps["max_depth"],
        )
    except ufbx.UfbxError as exc:
        kind = type(exc).__name__.removesuffix("Error")
        raise Refused(EXIT_INVALID, f"the FBX could not be read ({kind}: {exc})") from exc
    keep: list[Any] = [scene]
    nodes = joint_nodes(scene, keep)
    check_cap("joints", len(nodes), caps["max_joints"])
    arrays = skeleton_arrays(scene, nodes, keep)
    index = {n.element_id: k for k, n in enumerate(nodes)}
    instances = []
    for mesh in items(scene.meshes, keep):
        owners = items(mesh.instances, keep)
        if owners and owners[0].element_id not in index and mesh.num_triangles:
            instances.append((mesh, owners[0], len(owners)))
    check_cap("vertices", sum(m.num_vertices for m, _, _ in instances), caps["max_vertices"])
    check_cap("triangles", sum(m.num_triangles for m, _, _ in instances), caps["max_triangles"])
    parts, warnings = [], []
    for mesh, node, uses in instances:
        part, skins = part_arrays(mesh, node, index, keep)
        if uses > 1:
            warnings.append(f"FBX mesh {mesh.name!r} is used by {uses} nodes; only {node.name!r} is skinned")
        parts.append((node.name, part, skins))
    if any(skins for _, _, skins in parts):
        skipped = [name for name, _, skins in parts if not skins]
        if skipped:
            warnings.append(f"unskinned meshes in a skinned FBX are left as they are: {', '.join(skipped)}")
        parts = [p for p in parts if p[2]]
    if not parts:
        raise Refused(EXIT_INVALID, "the FBX has no mesh with triangles to skin")
    metadata = scene.metadata
    keep.append(metadata)
    meta = {
        "joint_names": [n.name for n in nodes],
        "parts": [name for name, _, _ in parts],
        "version": metadata.version,
        "ascii": metadata.ascii,
        "warnings": warnings,
    }
    for i, (_, part, _) in enumerate(parts):
        arrays.update({f"part{i}_{key}": value for key, value in part.items()})
    out = io.BytesIO()
    np.savez(out, meta=np.array(json.dumps(meta)), **arrays)
    return out.getvalue()


def cap_memory(memory_bytes: int) -> None:
    """Cap this process's address space (never above a cap it already runs under), so that a file
    whose arrays would not fit fails here with a MemoryError."""
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = memory_bytes if hard == resource.RLIM_INFINITY else min(memory_bytes, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))


def main() -> int:
    gc.disable()
    caps = json.loads(sys.argv[1])
    cap_memory(caps["memory_bytes"])
    try:
        sys.stdout.buffer.write(read_scene(sys.stdin.buffer.read(), caps))
    except Refused as exc:
        sys.stderr.write(str(exc))
        return exc.status
    return 0


if __name__ == "__main__":
    status = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
