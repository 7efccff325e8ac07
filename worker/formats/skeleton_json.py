"""The JSON skeleton format: `{"joints": [{"name", "parent", "head", "tail"?, "deform"?}]}`.

Coordinates are in the mesh's own units and axes. A joint's `tail`, when given, ends its bone
(as a Blender bone's tail does); otherwise its bone runs to its children. The JSON Schema is
published as `skeleton.schema.json` beside this module (`heatskin schema skeleton`).
"""

import json
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from worker.asset import Skeleton
from worker.errors import InvalidAsset, first_error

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


def read(data: bytes) -> Skeleton:
    """Parse and check a JSON skeleton; tails become end-site joints."""
    try:
        spec = SkeletonSpec.model_validate(json.loads(data))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidAsset(f"skeleton JSON is not valid JSON: {exc}") from exc
    except ValidationError as exc:
        raise InvalidAsset(f"skeleton JSON is invalid at {first_error(exc)}") from exc
    by_name = {j.name: j for j in spec.joints}
    if len(by_name) != len(spec.joints):
        raise InvalidAsset("skeleton JSON has two joints with the same name")
    # Input order is kept when parents come first; a child listed early waits for its parent.
    order: list[str] = []
    placed: set[str] = set()
    remaining = list(spec.joints)
    while remaining:
        waiting = []
        for joint in remaining:
            if joint.parent is None or joint.parent in placed:
                order.append(joint.name)
                placed.add(joint.name)
            else:
                waiting.append(joint)
        if len(waiting) == len(remaining):
            orphans = [j for j in waiting if j.parent not in by_name]
            if orphans:
                raise InvalidAsset(f"skeleton JSON joint {orphans[0].name!r} has unknown parent {orphans[0].parent!r}")
            raise InvalidAsset("skeleton JSON parents form a cycle")
        remaining = waiting
    names, parents, heads, deform = [], [], [], []
    for name in order:
        joint = by_name[name]
        names.append(name)
        parents.append(names.index(joint.parent) if joint.parent else -1)
        heads.append(joint.head)
        deform.append(joint.deform)
    for j, name in enumerate(order):
        tail = by_name[name].tail
        if tail is not None:
            names.append(f"{name}.tail")
            parents.append(j)
            heads.append(tail)
            deform.append(False)
    bind = np.tile(np.eye(4), (len(names), 1, 1))
    bind[:, :3, 3] = np.asarray(heads, dtype=np.float64)
    if not np.isfinite(bind).all():
        raise InvalidAsset("skeleton JSON has non-finite coordinates")
    return Skeleton(tuple(names), np.array(parents, dtype=np.int64), bind, np.array(deform))
