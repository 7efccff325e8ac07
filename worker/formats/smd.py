"""Valve SMD: read a reference SMD (nodes, skeleton frame 0, triangles) and write one.

Source's studiomdl takes at most 3 bone links per vertex and 128 bones.
"""

import io
import warnings
from array import array
from dataclasses import dataclass

import numpy as np

from worker.asset import Asset, MeshPart, PartWeights, Skeleton
from worker.errors import InvalidAsset, LimitExceeded, UnsupportedFormat
from worker.formats.ceilings import MAX_JOINTS, MAX_VERTICES, check_coordinates

MAX_LINKS = 3
"""Bone links per vertex that studiomdl accepts."""
MAX_BONES = 128
"""Bones per model that studiomdl accepts."""
SMD_EULER_AXES = "xyz"
"""SMD's angles in scipy's notation: lower case for rotations about the fixed (extrinsic) axes."""


@dataclass(frozen=True)
class Corner:
    """One triangle corner as written in the file."""

    material: str
    parent: int


def euler_to_matrix(angles: np.ndarray) -> np.ndarray:
    """SMD rotation (x, y, z radians, applied X then Y then Z about the fixed axes) -> (3, 3)."""
    from scipy.spatial.transform import Rotation  # here: its import costs every other format's run 0.05-0.09 s

    return Rotation.from_euler(SMD_EULER_AXES, angles).as_matrix()


def matrix_to_euler(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) matrix -> SMD (x, y, z) radians.

    SMD holds neither scale nor mirroring: a scaled matrix gives its nearest rotation, a mirrored
    one that of its mirror image through the origin, and a flat one (a zero scale) none. At gimbal
    lock z is 0, as Source's own tools write it.
    """
    from scipy.spatial.transform import Rotation  # as in euler_to_matrix

    determinant = np.linalg.det(rotation)
    if not (np.isfinite(determinant) and determinant != 0):
        return np.zeros(3)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Gimbal lock detected", UserWarning)
        return Rotation.from_matrix(np.sign(determinant) * rotation).as_euler(SMD_EULER_AXES)


BLOCK_LINES = {"nodes": MAX_JOINTS, "skeleton": MAX_JOINTS + 1, "triangles": MAX_VERTICES // 3 * 4}
"""Lines each block may hold (a triangle takes 4, frame 0 of the skeleton a time line and a pose
per node); any other block is skipped, not stored."""


def _blocks(text: str) -> dict[str, list[str]]:
    """The lines of the nodes, skeleton and triangles blocks, refusing a block over BLOCK_LINES."""
    blocks: dict[str, list[str]] = {}
    current: list[str] | None = None
    name = ""
    in_block = False
    for raw in io.StringIO(text):
        line = raw.strip()
        if not line or line.startswith("//"):
            continue
        if not in_block:
            name = line.split()[0].lower()
            if name == "version":
                continue
            in_block = True
            current = blocks.setdefault(name, []) if name in BLOCK_LINES else None
        elif line == "end":
            in_block = False
        elif current is not None:
            if name == "skeleton" and line.startswith("time") and current:
                current = None  # frame 0 is the rest pose; the frames after it are animation
                continue
            if len(current) == BLOCK_LINES[name]:
                raise LimitExceeded(f"SMD {name} block has more than {BLOCK_LINES[name]:,} lines")
            current.append(line)
    return blocks


def _node(line: str) -> tuple[int, str, int]:
    """`id "name" parent` -> (id, name, parent id)."""
    try:
        first, rest = line.split(None, 1)
        name, parent = rest.rsplit(None, 1)
        return int(first), name.strip('"'), int(parent)
    except ValueError as exc:
        raise InvalidAsset(f'SMD nodes line {line[:60]!r} is not `id "name" parent`') from exc


def _nodes(lines: list[str]) -> list[tuple[int, str, int]]:
    """The nodes block, with unique ids and every parent -1 or a node listed before its child."""
    nodes = [_node(line) for line in lines]
    if not nodes:
        raise InvalidAsset("SMD has no nodes block: no skeleton found")
    seen: set[int] = set()
    for node_id, name, parent in nodes:
        if node_id in seen:
            raise InvalidAsset(f"SMD node id {node_id} is listed twice")
        if parent != -1 and parent not in seen:
            raise InvalidAsset(
                f"SMD node {node_id} ({name!r}) has parent {parent}, which is not a node listed before it"
            )
        seen.add(node_id)
    return nodes


def _rest_pose(lines: list[str], node_ids: set[int]) -> dict[int, np.ndarray]:
    """Frame 0 (all `_blocks` keeps of the skeleton block): node id -> (x, y, z, rx, ry, rz)."""
    pose: dict[int, np.ndarray] = {}
    for line in lines:
        if line.startswith("time"):
            continue
        values = line.split()
        try:
            node_id, numbers = int(values[0]), np.array([float(v) for v in values[1:]])
        except ValueError as exc:
            raise InvalidAsset(f"SMD skeleton line {line[:60]!r} is not `id x y z rx ry rz`") from exc
        if len(numbers) != 6:
            raise InvalidAsset(f"SMD skeleton line {line[:60]!r} has {len(numbers)} numbers after the id, not 6")
        if node_id not in node_ids:
            raise InvalidAsset(f"SMD skeleton frame 0 poses node {node_id}, which the nodes block does not list")
        check_coordinates(numbers, f"SMD skeleton pose of node {node_id}")
        pose[node_id] = numbers
    return pose


def _skeleton(nodes: list[tuple[int, str, int]], blocks: dict[str, list[str]]) -> Skeleton:
    """Bind matrices from frame 0 of the skeleton block (a node it does not pose sits at its parent)."""
    index = {node_id: k for k, (node_id, _, _) in enumerate(nodes)}
    rest_pose = _rest_pose(blocks.get("skeleton", []), set(index))
    parents = np.array([index.get(p, -1) for _, _, p in nodes], dtype=np.int64)
    bind = np.tile(np.eye(4), (len(nodes), 1, 1))
    for k, (node_id, _, _) in enumerate(nodes):
        local = np.eye(4)
        pose = rest_pose.get(node_id, np.zeros(6))
        local[:3, :3] = euler_to_matrix(pose[3:])
        local[:3, 3] = pose[:3]
        bind[k] = local if parents[k] < 0 else bind[parents[k]] @ local
    check_coordinates(bind, "SMD bind pose")
    return Skeleton(tuple(n for _, n, _ in nodes), parents, bind, np.ones(len(nodes), dtype=bool))


def _parse(data: bytes) -> dict[str, list[str]]:
    text = data.decode("utf-8", errors="replace")
    if not text.lstrip().lower().startswith("version"):
        raise InvalidAsset("not an SMD file: it must start with 'version 1'")
    return _blocks(text)


def read_skeleton(data: bytes) -> Skeleton:
    """The skeleton (nodes and frame 0) of any SMD, reference or animation."""
    blocks = _parse(data)
    return _skeleton(_nodes(blocks.get("nodes", [])), blocks)


CORNER_FIELDS = 9
"""parent x y z nx ny nz u v; any links that follow are the old weights, which are not read."""


def _triangles(lines: list[str], node_ids: set[int]) -> tuple[list[Corner], np.ndarray]:
    """The triangles block -> its corners and their (3 * T, 8) position, normal and UV values."""
    if len(lines) % 4:
        raise InvalidAsset(f"SMD triangles block has {len(lines)} lines; each triangle takes 4 (material, 3 corners)")
    corners: list[Corner] = []
    values = array("d")
    for t in range(0, len(lines), 4):
        material = lines[t]
        for corner in lines[t + 1 : t + 4]:
            fields = corner.split()
            if len(fields) < CORNER_FIELDS:
                raise InvalidAsset(
                    f"SMD triangle corner {corner[:60]!r} has {len(fields)} fields; it needs "
                    f"{CORNER_FIELDS} (parent x y z nx ny nz u v)"
                )
            try:
                parent = int(fields[0])
                values.extend(float(v) for v in fields[1:CORNER_FIELDS])
            except ValueError as exc:
                raise InvalidAsset(f"SMD triangle corner {corner[:60]!r} holds something that is not a number") from exc
            if parent not in node_ids:
                raise InvalidAsset(f"SMD triangle corner {corner[:60]!r} names bone {parent}, which is not a node")
            corners.append(Corner(material, parent))
    table = np.array(values, dtype=np.float64).reshape(-1, CORNER_FIELDS - 1)
    check_coordinates(table, "SMD triangle corners")
    return corners, table


def read(data: bytes) -> Asset:
    """Parse a reference SMD with triangles into an Asset (kind "smd")."""
    blocks = _parse(data)
    nodes = _nodes(blocks.get("nodes", []))
    skeleton = _skeleton(nodes, blocks)
    corners, table = _triangles(blocks.get("triangles", []), {node_id for node_id, _, _ in nodes})
    if not corners:
        raise InvalidAsset("SMD has no triangles: only reference SMDs can be skinned")
    part = MeshPart(
        vertices=table[:, 0:3].copy(),
        faces=np.arange(len(corners)).reshape(-1, 3),
        normals=table[:, 3:6].copy(),
        uvs=np.stack([table[:, 6], 1.0 - table[:, 7]], axis=1),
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
