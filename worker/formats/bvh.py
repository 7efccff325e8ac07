"""BVH motion-capture skeleton: hierarchy and offsets give the rest pose; motion is ignored."""

import numpy as np

from worker.asset import Skeleton
from worker.errors import InvalidAsset


def read(data: bytes) -> Skeleton:
    """Parse the HIERARCHY block into a Skeleton; `End Site` entries become end-site joints."""
    try:
        tokens = data.decode("utf-8", errors="replace").split()
    except AttributeError as exc:
        raise InvalidAsset("BVH data must be bytes") from exc
    if not tokens or tokens[0].upper() != "HIERARCHY":
        raise InvalidAsset("not a BVH file: it must start with HIERARCHY")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    deform: list[bool] = []
    stack: list[int] = []
    pending: tuple[str, bool] | None = None
    i = 1
    try:
        while i < len(tokens) and tokens[i].upper() != "MOTION":
            word = tokens[i].upper()
            if word in ("ROOT", "JOINT"):
                pending = (tokens[i + 1], True)
                i += 2
            elif word == "END":
                pending = (f"{names[stack[-1]]}_end", False)
                i += 2
            elif word == "{":
                if pending is None:
                    raise InvalidAsset("BVH has a '{' with no joint before it")
                names.append(pending[0])
                deform.append(pending[1])
                parents.append(stack[-1] if stack else -1)
                offsets.append(np.zeros(3))
                stack.append(len(names) - 1)
                pending = None
                i += 1
            elif word == "}":
                stack.pop()
                i += 1
            elif word == "OFFSET":
                offsets[stack[-1]] = np.array([float(t) for t in tokens[i + 1 : i + 4]])
                i += 4
            elif word == "CHANNELS":
                i += 2 + int(tokens[i + 1])
            else:
                raise InvalidAsset(f"BVH has an unexpected word {tokens[i]!r} in its hierarchy")
    except (IndexError, ValueError) as exc:
        raise InvalidAsset(f"BVH hierarchy is malformed near word {i}: {exc}") from exc
    if not names or stack:
        raise InvalidAsset("BVH hierarchy is empty or its braces do not balance")
    bind = np.tile(np.eye(4), (len(names), 1, 1))
    for j, parent in enumerate(parents):
        bind[j, :3, 3] = offsets[j] + (bind[parent, :3, 3] if parent >= 0 else 0)
    return Skeleton(tuple(names), np.array(parents, dtype=np.int64), bind, np.array(deform))
