"""SkinParams: the one definition of the skinning parameters.

The CLI flags, the HTTP API schema, the upload page and the worker all read this model; the
defaults live here and nowhere else.
"""

from fnmatch import fnmatchcase
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

MIN_RESOLUTION = 32
"""Voxels along the longest axis, lower bound."""
MAX_RESOLUTION = 512
"""Voxels along the longest axis, upper bound."""


class SkinParams(BaseModel):
    """How to voxelize, diffuse and turn heat into weights."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    resolution: int = Field(
        128,
        ge=MIN_RESOLUTION,
        le=MAX_RESOLUTION,
        description="Voxels along the longest axis of the model. Higher resolves thin parts "
        "and near-touching limbs better, at about 8x the time per doubling.",
    )
    sharpness: float = Field(
        4.0,
        gt=0,
        le=16,
        description="Power applied to each bone's heat before normalizing: 1 keeps the "
        "diffusion's soft blend, higher values give harder joints.",
    )
    bone_sharpness: dict[str, Annotated[float, Field(gt=0, le=16)]] = Field(
        default_factory=dict,
        description="Per-bone overrides of sharpness, by joint name or shell pattern "
        '(e.g. {"*Finger*": 8} for harder fingers); an exact name wins over a pattern.',
    )
    max_influences: int = Field(4, ge=1, le=8, description="Most bones that may move one vertex.")
    min_weight: float = Field(
        0.01,
        ge=0,
        lt=0.5,
        description="Weights below this are dropped before renormalizing.",
    )
    exclude_bones: list[str] = Field(
        default_factory=list,
        description="Joints that receive no weight (IK targets, helpers, roots), by name or "
        'shell pattern such as "MCH-*" or "*Pole*".',
    )
    skeleton_root: str | None = Field(
        None,
        description="For a glTF with no skin: the node whose subtree is the skeleton. "
        "Default: the largest node tree that holds no mesh.",
    )
    rigid_parts: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Bind each loose piece of the mesh to one bone: 'on' for every piece, 'auto' for pieces "
        "that lie within one bone's heat (a robot's plates, separate joint caps) or hold a bone of their own "
        "(an IK foot's pad, a joint ball around a limb bone's head) while clothing and hair that span a joint "
        "keep blended weights, 'off' to blend everything.",
    )
    tolerance: float = Field(
        3e-3,
        gt=0,
        le=1e-1,
        description="Relative residual at which the heat solve stops.",
    )
    debug_volume: bool = Field(
        False,
        description="Also keep the voxel body, the bone filaments and every bone's heat as the job's 'volume' "
        "output (a compact binary the page draws), to see why a vertex got its weight.",
    )


def joint_matches(pattern: str, name: str) -> bool:
    """A joint name matches itself, or a shell-style pattern ("MCH-*", "*Finger?")."""
    return name == pattern or fnmatchcase(name, pattern)
