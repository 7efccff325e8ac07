"""Valve SMD: read a reference SMD (nodes, skeleton frame 0, triangles) and write one.

Source's studiomdl takes at most 3 bone links per vertex and 128 bones.
"""

from dataclasses import dataclass

import numpy as np

from worker.asset import Asset, MeshPart, PartWeights, Skeleton
from worker.errors import InvalidAsset, UnsupportedFormat

MAX_LINKS = 3
"""Bone links per vertex that studiomdl accepts."""
MAX_BONES = 128
"""Bones per model that studiomdl accepts."""


@dataclass(frozen=True)
class Corner:
    """One triangle corner as written in the file."""

    material: str
    parent: int


def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """SMD rotation (x, y, z radians, applied X then Y then Z) -> (3, 3)."""
    cx, cy, cz = np.cos(angles)
    sx, sy, sz = np.sin(angles)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_euler(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> SMD (x, y, z) radians."""
    sy = -rotation[2, 0]
    y = np.arcsin(np.clip(sy, -1, 1))
    if abs(sy) < 1 - 1e-9:
        return np.array([np.arctan2(rotation[2, 1], rotation[2, 2]), y, np.arctan2(rotation[1, 0], rotation[0, 0])])
    return np.array([np.arctan2(-rotation[1, 2], rotation[1, 1]), y, 0.0])


def _blocks(text: str) -> dict[str, list[str]]:
    blocks: dict[str, list[str]] = {}
    current: list[str] | None = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("//"):
            continue
        if current is None:
            word = line.split()[0].lower()
            if word == "version":
                continue
            current = blocks.setdefault(word, [])
        elif line == "end":
            current = None
        else:
            current.append(line)
    return blocks


def _skeleton(blocks: dict[str, list[str]]) -> Skeleton:
    try:
        nodes = []
        for line in blocks.get("nodes", []):
            first, rest = line.split(None, 1)
            name, parent = rest.rsplit(None, 1)
            nodes.append((int(first), name.strip('"'), int(parent)))
        rest_pose: dict[int, np.ndarray] = {}
        frames_seen = 0
        for line in blocks.get("skeleton", []):
            if line.startswith("time"):
                frames_seen += 1
            elif frames_seen == 1:
                values = line.split()
                rest_pose[int(values[0])] = np.array([float(v) for v in values[1:7]])
    except ValueError as exc:
        raise InvalidAsset(f"SMD nodes or skeleton block is malformed: {exc}") from exc
    if not nodes:
        raise InvalidAsset("SMD has no nodes block: no skeleton found")
    ids = {node_id: k for k, (node_id, _, _) in enumerate(nodes)}
    parents = np.array([ids.get(p, -1) for _, _, p in nodes], dtype=np.int64)
    bind = np.tile(np.eye(4), (len(nodes), 1, 1))
    for k, (node_id, _, _) in enumerate(nodes):
        local = np.eye(4)
        pose = rest_pose.get(node_id, np.zeros(6))
        local[:3, :3] = euler_to_matrix(pose[3:])
        local[:3, 3] = pose[:3]
        if parents[k] >= k:
            raise InvalidAsset("SMD nodes must list parents before children")
        bind[k] = local if parents[k] < 0 else bind[parents[k]] @ local
    return Skeleton(tuple(n for _, n, _ in nodes), parents, bind, np.ones(len(nodes), dtype=bool))


def _parse(data: bytes) -> dict[str, list[str]]:
    text = data.decode("utf-8", errors="replace")
    if not text.lstrip().lower().startswith("version"):
        raise InvalidAsset("not an SMD file: it must start with 'version 1'")
    return _blocks(text)


def read_skeleton(data: bytes) -> Skeleton:
    """The skeleton (nodes and frame 0) of any SMD, reference or animation."""
    return _skeleton(_parse(data))


def read(data: bytes) -> Asset:
    """Parse a reference SMD with triangles into an Asset (kind "smd")."""
    blocks = _parse(data)
    skeleton = _skeleton(blocks)

    lines = blocks.get("triangles", [])
    corners, values = [], []
    try:
        for t in range(0, len(lines) - len(lines) % 4, 4):
            material = lines[t]
            for corner in lines[t + 1 : t + 4]:
                fields = corner.split()
                corners.append(Corner(material, int(fields[0])))
                values.append([float(v) for v in fields[1:9]])
    except (ValueError, IndexError) as exc:
        raise InvalidAsset(f"SMD triangles block is malformed: {exc}") from exc
    if not corners:
        raise InvalidAsset("SMD has no triangles: only reference SMDs can be skinned")
    array = np.array(values)
    part = MeshPart(
        vertices=array[:, 0:3],
        faces=np.arange(len(corners)).reshape(-1, 3),
        normals=array[:, 3:6],
        uvs=np.stack([array[:, 6], 1.0 - array[:, 7]], axis=1),
        source=tuple(corners),
        name="triangles",
    )
    return Asset((part,), skeleton, "smd", None)


def write(asset: Asset, weights: list[PartWeights]) -> bytes:
    """A reference SMD with the new weights as links (at most MAX_LINKS per vertex).

    UVs are kept in glTF's convention in memory (v down) and flipped back here.
    """
    skeleton = asset.skeleton
    if len(skeleton) > MAX_BONES:
        raise UnsupportedFormat(f"SMD holds at most {MAX_BONES} bones, this skeleton has {len(skeleton)}")
    if any(w.weights.shape[1] > MAX_LINKS and (w.weights[:, MAX_LINKS:] > 0).any() for w in weights):
        raise UnsupportedFormat(f"SMD holds at most {MAX_LINKS} links per vertex; skin with max_influences <= 3")
    out = ["version 1", "nodes"]
    out += [f'{j} "{name}" {int(skeleton.parents[j])}' for j, name in enumerate(skeleton.names)]
    out += ["end", "skeleton", "time 0"]
    for j in range(len(skeleton)):
        parent = skeleton.parents[j]
        local = skeleton.bind[j] if parent < 0 else np.linalg.inv(skeleton.bind[parent]) @ skeleton.bind[j]
        x, y, z = local[:3, 3]
        rx, ry, rz = matrix_to_euler(local[:3, :3])
        out.append(f"{j} {x:.6f} {y:.6f} {z:.6f} {rx:.6f} {ry:.6f} {rz:.6f}")
    out += ["end", "triangles"]
    for part, part_weights in zip(asset.parts, weights, strict=True):
        normals = part.normals if part.normals is not None else np.zeros_like(part.vertices)
        uvs = part.uvs if part.uvs is not None else np.zeros((len(part.vertices), 2))
        corners = part.source if asset.kind == "smd" else None
        for face in part.faces:
            out.append(corners[face[0]].material if corners else (part.name.replace(" ", "_") or "default"))
            for v in face:
                links = [
                    (int(j), float(x))
                    for j, x in zip(part_weights.joints[v], part_weights.weights[v], strict=True)
                    if x > 0
                ]
                px, py, pz = part.vertices[v]
                nx, ny, nz = normals[v]
                u, t = uvs[v][0], 1.0 - uvs[v][1]
                link_text = " ".join(f"{j} {x:.6f}" for j, x in links)
                out.append(
                    f"{links[0][0]} {px:.6f} {py:.6f} {pz:.6f} {nx:.6f} {ny:.6f} {nz:.6f} {u:.6f} {t:.6f} "
                    f"{len(links)} {link_text}"
                )
    out.append("end")
    return ("\n".join(out) + "\n").encode()
