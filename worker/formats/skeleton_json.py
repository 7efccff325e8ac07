"""The JSON skeleton format: `{"joints": [{"name", "parent", "head", "tail"?, "deform"?}]}`.

Coordinates are in the mesh's own units and axes. A joint's `tail`, when given, ends its bone
(as a Blender bone's tail does); otherwise its bone runs to its children. The JSON Schema is
published as `skeleton.schema.json` beside this module (`heatskin schema skeleton`).
"""

from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from worker.asset import Skeleton
from worker.errors import InvalidAsset, first_error
from worker.formats.buffers import load_json
from worker.formats.ceilings import MAX_JOINTS, check_coordinates, check_count

SCHEMA_PATH = Path(__file__).with_name("skeleton.schema.json")

Point = Annotated[list[float], Field(min_length=3, max_length=3)]


class JointSpec(BaseModel):
    """One joint of a JSON skeleton."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, description="Unique joint name.")
    parent: str | None = Field(None, description="Name of the parent joint; null for a root.")
    head: Point = Field(description="Joint position [x, y, z] in mesh coordinates.")
    tail: Point | None = Field(None, description="End of the bone; default: towards its children.")
    deform: bool = Field(True, description="Whether the joint receives weight.")


class SkeletonSpec(BaseModel):
    """A skeleton as a flat list of joints; parents may be listed after their children."""

    model_config = ConfigDict(extra="forbid", title="Heatskin skeleton")
    joints: list[JointSpec] = Field(min_length=1)


def schema() -> dict:
    """The JSON Schema of the format."""
    return SkeletonSpec.model_json_schema()


def _parse(data: bytes) -> SkeletonSpec:
    """The validated spec; the joint count is checked before pydantic builds a model per joint."""
    document = load_json(data, "skeleton JSON")
    if isinstance(document, dict) and isinstance(document.get("joints"), list):
        check_count(len(document["joints"]), MAX_JOINTS, "skeleton JSON joints")
    try:
        return SkeletonSpec.model_validate(document)
    except ValidationError as exc:
        raise InvalidAsset(f"skeleton JSON is invalid at {first_error(exc)}") from exc


def _parents_first(joints: list[JointSpec]) -> list[JointSpec]:
    """The joints with every parent before its children, in linear time.

    Input order is kept when parents come first; a child listed before its parent is placed
    right after it (its own waiting children after it, and so on).
    """
    waiting: dict[str, list[JointSpec]] = {}
    placed: set[str] = set()
    order: list[JointSpec] = []
    for joint in joints:
        if joint.parent is not None and joint.parent not in placed:
            waiting.setdefault(joint.parent, []).append(joint)
            continue
        ready = [joint]
        while ready:
            joint_now = ready.pop()
            order.append(joint_now)
            placed.add(joint_now.name)
            ready.extend(reversed(waiting.pop(joint_now.name, [])))
    if waiting:
        names = {j.name for j in joints}
        orphans = [j for parent, children in waiting.items() if parent not in names for j in children]
        if orphans:
            raise InvalidAsset(f"skeleton JSON joint {orphans[0].name!r} has unknown parent {orphans[0].parent!r}")
        raise InvalidAsset("skeleton JSON parents form a cycle")
    return order


def read(data: bytes) -> Skeleton:
    """Parse and check a JSON skeleton; tails become end-site joints.

    Coordinates must be finite and within ``ceilings.MAX_COORDINATE``; nesting deeper than
    ``buffers.MAX_JSON_DEPTH`` is refused before the JSON is parsed.
    """
    spec = _parse(data)
    if len({j.name for j in spec.joints}) != len(spec.joints):
        raise InvalidAsset("skeleton JSON has two joints with the same name")
    order = _parents_first(spec.joints)
    index = {joint.name: k for k, joint in enumerate(order)}
    names = [joint.name for joint in order]
    parents = [index[joint.parent] if joint.parent is not None else -1 for joint in order]
    heads = [joint.head for joint in order]
    deform = [joint.deform for joint in order]
    for k, joint in enumerate(order):
        if joint.tail is not None:
            names.append(f"{joint.name}.tail")
            parents.append(k)
            heads.append(joint.tail)
            deform.append(False)
    positions = np.asarray(heads, dtype=np.float64)
    check_coordinates(positions, "skeleton JSON joint positions")
    bind = np.tile(np.eye(4), (len(names), 1, 1))
    bind[:, :3, 3] = positions
    tails = np.arange(len(names)) >= len(order)
    return Skeleton(tuple(names), np.array(parents, dtype=np.int64), bind, np.array(deform), tails)
