"""The one in-memory model every reader produces and every writer consumes."""

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # each reader's own back references, which only its writer opens
    from worker.formats import fbx, gltf, smd


@dataclass(frozen=True)
class Skeleton:
    """Joints at bind time, in model space.

    Attributes
    ----------
    names : (J,) tuple of str
    parents : (J,) int
        Index of each joint's parent, -1 for roots. Parents come before children.
    bind : (J, 4, 4) float64
        Joint-to-model matrices at bind time (model units).
    deform : (J,) bool
        Whether the joint receives weight. End sites (``HeadTop_End``, BVH ``End Site``) are
        joints with ``deform=False``: they shape their parent's bone but take no weight.
    tails : (J,) bool or None
        End sites that are a bone's tail as an editor holds it (a JSON skeleton's ``tail``), which
        an import may have made up; None when there are none. A file's own end nodes are not.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    bind: np.ndarray
    deform: np.ndarray
    tails: np.ndarray | None = None

    @property
    def heads(self) -> np.ndarray:
        """(J, 3) float64: joint positions in model space."""
        return self.bind[:, :3, 3]

    def __len__(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class MeshPart:
    """One triangle soup to skin, in the skeleton's model space.

    Attributes
    ----------
    vertices : (V, 3) float64
        Model-space positions (model units), in the source's vertex order.
    faces : (F, 3) int64
        Vertex indices of each triangle.
    joint_mask : (J,) bool or None
        Joints this part may be bound to (a glTF skin lists its own joints); None means all.
    normals : (V, 3) float64 or None
    uvs : (V, 2) float64 or None
    source : gltf.PrimitiveRef, tuple of smd.Corner, int or None
        Where the writer puts the weights back: a glTF primitive, an SMD's triangle corners, an
        FBX part's index.
    name : str
    object_name : str
        The name the artist gave the object this part belongs to (a glTF mesh node, an FBX mesh
        model); "" where the file names none. A hard-surface rig names a piece after its bone.
    """

    vertices: np.ndarray
    faces: np.ndarray
    joint_mask: np.ndarray | None = None
    normals: np.ndarray | None = None
    uvs: np.ndarray | None = None
    source: "gltf.PrimitiveRef | tuple[smd.Corner, ...] | int | None" = None
    name: str = ""
    object_name: str = ""


@dataclass(frozen=True)
class Asset:
    """Mesh parts bound to one skeleton, plus the source document the writer updates.

    ``kind`` is ``"gltf"`` or ``"smd"``: the format the input came in, which is the default
    output. ``document`` is that reader's own representation, opaque to the pipeline.
    """

    parts: tuple[MeshPart, ...]
    skeleton: Skeleton
    kind: str
    document: "gltf.Source | fbx.Source | None" = None
    warnings: tuple[str, ...] = field(default=())


@dataclass(frozen=True)
class PartWeights:
    """Skin weights of one mesh part.

    Attributes
    ----------
    joints : (V, K) int64
        Skeleton joint indices; unused slots hold 0 with weight 0.
    weights : (V, K) float64
        Non-negative, each row sums to 1, sorted by decreasing weight.
    """

    joints: np.ndarray
    weights: np.ndarray
