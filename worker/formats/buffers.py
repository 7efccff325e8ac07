"""Untrusted bytes: strided windows proven inside their buffer, and JSON of bounded depth.

Every numpy view of uploaded bytes goes through `strided_window`, which checks the first and
the last byte the view can touch before it builds the view: a window built from unchecked
offsets and strides reads (or, for the weight writer, writes) memory outside the file.
"""

import json
import re
from typing import Any

import numpy as np

from worker.errors import InvalidAsset

MAX_JSON_DEPTH = 64
"""Nesting of arrays and objects a JSON document may have; glTF and skeleton files need under 20."""
JSON_DEPTH_CHUNK_BYTES = 2**22
"""Bytes of JSON text whose nesting is counted at once."""
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
"""A JSON string, its plain runs taken whole (2.4x faster than a character at a time: 4 ms for the
Soldier's 350 KB of JSON, which every upload's check and every job parse)."""


def is_count(value: Any) -> bool:
    """A JSON number usable as a count, index, offset or stride: a non-negative int, not a bool."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def strided_window(buffer: np.ndarray, start: int, count: int, element: int, stride: int, what: str) -> np.ndarray:
    """The (count, element) window of `buffer` whose rows begin every `stride` entries from `start`.

    Parameters
    ----------
    buffer : (N,) contiguous array, one entry per byte (the blob itself, or a counter per byte)
    start, count, element, stride : int
        In entries of `buffer`; rows may not overlap (stride >= element).
    what : str
        Names the data in the error ("glTF accessor 3").

    Returns
    -------
    (count, element) writeable view of `buffer`

    Raises InvalidAsset unless every entry the window touches lies inside `buffer`.
    """
    for name, value in (("offset", start), ("count", count), ("element size", element), ("stride", stride)):
        if not is_count(value):
            raise InvalidAsset(f"{what} has an invalid {name}: {value!r}")
    if element == 0 or stride < element:
        raise InvalidAsset(f"{what} has a stride of {stride} bytes, shorter than its {element}-byte elements")
    if buffer.ndim != 1 or not buffer.flags.c_contiguous:
        raise ValueError("strided_window needs a flat contiguous buffer")
    last = start + stride * (count - 1) + element if count else start
    if last > len(buffer):
        raise InvalidAsset(
            f"{what} needs bytes {start} to {last} but its data holds {len(buffer)}: it reaches past the end"
        )
    step = buffer.itemsize
    return np.lib.stride_tricks.as_strided(
        buffer[start:], shape=(count, element), strides=(stride * step, step), writeable=True
    )


def json_depth(data: bytes) -> int:
    """How deeply arrays and objects nest in JSON text, counted without parsing it, a chunk at a time
    so that it needs a few bytes per input byte however large the text."""
    bare = np.frombuffer(_JSON_STRING.sub(b'""', data), dtype=np.uint8)
    step = np.zeros(256, dtype=np.int32)
    step[[ord("["), ord("{")]] = 1
    step[[ord("]"), ord("}")]] = -1
    depth = deepest = 0
    for start in range(0, len(bare), JSON_DEPTH_CHUNK_BYTES):
        levels = depth + np.cumsum(step[bare[start : start + JSON_DEPTH_CHUNK_BYTES]], dtype=np.int64)
        deepest, depth = max(deepest, int(levels.max())), int(levels[-1])
    return deepest


def load_json(data: bytes, what: str) -> Any:
    """Parse JSON text, refusing documents nested deeper than MAX_JSON_DEPTH before parsing them."""
    depth = json_depth(data)
    if depth > MAX_JSON_DEPTH:
        raise InvalidAsset(f"{what} nests arrays and objects {depth} deep; at most {MAX_JSON_DEPTH} is accepted")
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors, and so is
        # an integer of more than 4300 digits
        raise InvalidAsset(f"{what} is not valid JSON: {exc}") from exc


def byte_array(blob: bytes | bytearray) -> np.ndarray:
    """(N,) uint8 view of a whole blob, writeable when the blob is a bytearray."""
    return np.frombuffer(blob, dtype=np.uint8)
