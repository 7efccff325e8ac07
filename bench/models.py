"""The shared rigged models and their artists' weights, read for the benchmarks and tests."""

from pathlib import Path

import numpy as np

from worker.asset import Asset, PartWeights
from worker.formats import gltf

MODELS_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "models"
"""`../shared/models` beside the repository: the seven artist-rigged characters."""
ZOO_DIR = MODELS_DIR / "zoo"
"""`../shared/models/zoo`: 28 game rigs of other kinds (robots, tanks, props, animals)."""
MODEL_SETS = {"shared": (MODELS_DIR,), "zoo": (ZOO_DIR,), "all": (MODELS_DIR, ZOO_DIR)}
WEIGHT_SUM_TOLERANCE = 0.01
"""An artist's vertex counts as a reference when its weights sum to 1 within this."""


def model_paths(model_set: str = "shared") -> list[Path]:
    """Every .glb of a model set ("shared", "zoo" or "all"), smallest first within each folder."""
    return [
        path
        for folder in MODEL_SETS[model_set]
        for path in sorted(folder.glob("*.glb"), key=lambda p: p.stat().st_size)
    ]


def scored_vertices(truth: np.ndarray) -> np.ndarray:
    """(V,) bool: vertices whose (V, J) artist weights are finite and sum to 1 (some files carry
    NaN or empty rows, which are no reference)."""
    finite = np.isfinite(truth).all(axis=1)
    return finite & (np.abs(np.where(finite[:, None], truth, 0).sum(axis=1) - 1) <= WEIGHT_SUM_TOLERANCE)


def artist_weights(asset: Asset) -> list[np.ndarray]:
    """The file's own weights as dense (V, J) arrays over skeleton joints, one per part."""
    document, binding = asset.document
    doc = document.json
    out = []
    for part in asset.parts:
        mesh_node, mesh, p = part.source
        skin_joints = doc["skins"][doc["nodes"][mesh_node]["skin"]]["joints"]
        to_skeleton = np.array([binding.joint_nodes.index(n) for n in skin_joints])
        attributes = doc["meshes"][mesh]["primitives"][p]["attributes"]
        dense = np.zeros((len(part.vertices), len(asset.skeleton)))
        n = 0
        while f"JOINTS_{n}" in attributes:
            joints = gltf.read_accessor(document, attributes[f"JOINTS_{n}"]).astype(np.int64)
            weights = gltf.read_accessor(document, attributes[f"WEIGHTS_{n}"]).astype(np.float64)
            rows = np.repeat(np.arange(len(joints)), joints.shape[1])
            np.add.at(dense, (rows, to_skeleton[joints.ravel()]), weights.ravel())
            n += 1
        total = dense.sum(axis=1, keepdims=True)
        out.append(dense / np.where(total > 0, total, 1))
    return out


def densify(weights: PartWeights, n_joints: int) -> np.ndarray:
    """(V, K) joints/weights -> (V, J) dense."""
    dense = np.zeros((len(weights.joints), n_joints))
    rows = np.repeat(np.arange(len(weights.joints)), weights.joints.shape[1])
    np.add.at(dense, (rows, weights.joints.ravel()), weights.weights.ravel())
    return dense
