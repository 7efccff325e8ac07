"""BVH motion-capture skeleton: hierarchy and offsets give the rest pose; motion is ignored."""

import re
from collections.abc import Iterator

import numpy as np

from worker.asset import Skeleton
from worker.errors import InvalidAsset
from worker.formats.ceilings import MAX_DEPTH, MAX_JOINTS, check_coordinates, check_count, is_small_count

_TOKEN = re.compile(rb"\S+")
CHANNEL_NAMES = tuple(f"{axis}{kind}" for axis in "XYZ" for kind in ("position", "rotation"))
"""The channels a BVH joint may animate (in any letter case); a joint has at most these six."""
_CHANNEL_KEYS = frozenset(name.lower() for name in CHANNEL_NAMES)


def _words(data: bytes) -> Iterator[str]:
    """The whitespace-separated words of the hierarchy, lazily, so a huge file is never split at once."""
    for match in _TOKEN.finditer(data):
        yield match.group().decode("utf-8", errors="replace")


def _next(words: Iterator[str], after: str) -> str:
    word = next(words, None)
    if word is None:
        raise InvalidAsset(f"BVH hierarchy ends right after {after!r}")
    return word


def _number(word: str, what: str) -> float:
    try:
        return float(word)
    except ValueError as exc:
        raise InvalidAsset(f"BVH {what} is {word!r}, not a number") from exc


def _channels(words: Iterator[str]) -> None:
    """Consume `CHANNELS n name...`, checking n before skipping that many words."""
    count = _next(words, "CHANNELS")
    if not is_small_count(count) or int(count) > len(CHANNEL_NAMES):
        raise InvalidAsset(f"BVH CHANNELS count is {count!r}; a joint has 0 to {len(CHANNEL_NAMES)} channels")
    for _ in range(int(count)):
        name = _next(words, "CHANNELS")
        if name.lower() not in _CHANNEL_KEYS:
            raise InvalidAsset(f"BVH channel {name!r} is not one of {', '.join(CHANNEL_NAMES)}")


def read(data: bytes) -> Skeleton:
    """Parse the HIERARCHY block into a Skeleton; `End Site` entries become end-site joints.

    Nesting is followed with an explicit stack (never recursion), bounded by MAX_DEPTH.
    """
    if not isinstance(data, bytes | bytearray):
        raise InvalidAsset("BVH data must be bytes")
    words = _words(data)
    if next(words, "").upper() != "HIERARCHY":
        raise InvalidAsset("not a BVH file: it must start with HIERARCHY")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[tuple[float, float, float]] = []
    deform: list[bool] = []
    stack: list[int] = []
    pending: tuple[str, bool] | None = None
    for raw in words:
        word = raw.upper()
        if word == "MOTION":
            break
        if word in ("ROOT", "JOINT"):
            pending = (_next(words, raw), True)
        elif word == "END":
            if not stack:
                raise InvalidAsset("BVH has an End Site outside any joint")
            _next(words, raw)  # "Site"
            pending = (f"{names[stack[-1]]}_end", False)
        elif word == "{":
            if pending is None:
                raise InvalidAsset("BVH has a '{' with no joint before it")
            check_count(len(names) + 1, MAX_JOINTS, "BVH joints")
            check_count(len(stack) + 1, MAX_DEPTH, "BVH nesting depth")
            names.append(pending[0])
            deform.append(pending[1])
            parents.append(stack[-1] if stack else -1)
            offsets.append((0.0, 0.0, 0.0))
            stack.append(len(names) - 1)
            pending = None
        elif word == "}":
            if not stack:
                raise InvalidAsset("BVH has a '}' with no '{' open: its braces do not balance")
            stack.pop()
        elif word == "OFFSET":
            if not stack:
                raise InvalidAsset("BVH has an OFFSET outside any joint")
            x, y, z = (_number(_next(words, "OFFSET"), "OFFSET") for _ in range(3))
            offsets[stack[-1]] = (x, y, z)
        elif word == "CHANNELS":
            _channels(words)
        else:
            raise InvalidAsset(f"BVH has an unexpected word {raw[:40]!r} in its hierarchy")
    if not names:
        raise InvalidAsset("BVH hierarchy holds no joints")
    if stack:
        raise InvalidAsset(f"BVH hierarchy ends with {len(stack)} '{{' not closed: its braces do not balance")
    local = np.array(offsets, dtype=np.float64)
    check_coordinates(local, "BVH OFFSET")
    bind = np.tile(np.eye(4), (len(names), 1, 1))
    for j, parent in enumerate(parents):
        bind[j, :3, 3] = local[j] + (bind[parent, :3, 3] if parent >= 0 else 0)
    check_coordinates(bind[:, :3, 3], "BVH joint positions")
    return Skeleton(tuple(names), np.array(parents, dtype=np.int64), bind, np.array(deform))
