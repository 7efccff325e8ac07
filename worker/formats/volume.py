"""The debug volume: the voxel body a job worked in, its bone filaments and the heat of every bone,
in a compact binary the upload page draws (the method's picture: why a vertex got its weight).

Layout, little-endian, every section starting on a 4-byte boundary::

    magic      8 bytes  b"HSVOL\\x00\\x01\\x00"
    length     uint32   bytes of the header
    header     JSON     {"shape", "origin", "voxel_size", "bones", "solid", "entries"}
    solid      bits     numpy.packbits of the (X, Y, Z) solid mask in C order
    seeds      int16    (solid,)  bone of each solid voxel's filament, -1 for none
    indptr     uint32   (solid + 1,)  heat entries of solid voxel i: indptr[i]..indptr[i + 1]
    bone       uint16   (entries,)
    heat       uint8    (entries,)  heat * 255, rounded; entries that round to 0 are left out
"""

import json

import numpy as np
import scipy.sparse as sp

MAGIC = b"HSVOL\x00\x01\x00"
HEAT_LEVELS = 255
"""Heat in [0, 1] is stored as round(heat * HEAT_LEVELS) in one byte."""


def _padded(data: bytes, fill: bytes = b"\x00") -> bytes:
    return data + fill * (-len(data) % 4)


def encode(
    solid: np.ndarray,
    seeds: np.ndarray,
    index: np.ndarray,
    fields: sp.csr_matrix,
    origin: np.ndarray,
    voxel_size: float,
    bones: list[str],
) -> bytes:
    """The volume as bytes.

    Parameters
    ----------
    solid : (X, Y, Z) bool
    seeds : (X, Y, Z) int32, the bone of each filament voxel, -1 elsewhere
    index : (X, Y, Z) int32, row of each solid voxel in `fields`, -1 outside
    fields : (N, J) csr float64, heat in [0, 1]
    origin : (3,) float64, model-space corner of voxel (0, 0, 0) (model units)
    voxel_size : float, edge of one voxel (model units)
    bones : (J,) joint names
    """
    rows = index[solid]  # C order, as the page walks the mask
    heat = fields[rows].tocsr()
    levels = np.rint(np.clip(heat.data, 0.0, 1.0) * HEAT_LEVELS).astype(np.uint8)
    kept = sp.csr_matrix((levels, heat.indices, heat.indptr), shape=heat.shape)
    kept.eliminate_zeros()
    header = {
        "shape": [int(n) for n in solid.shape],
        "origin": [float(x) for x in origin],
        "voxel_size": float(voxel_size),
        "bones": list(bones),
        "solid": len(rows),
        "entries": int(kept.nnz),
    }
    text = _padded(json.dumps(header).encode(), b" ")  # JSON may end in spaces
    sections = [
        MAGIC,
        np.uint32(len(text)).tobytes(),
        text,
        _padded(np.packbits(solid.ravel()).tobytes()),
        _padded(seeds[solid].astype("<i2").tobytes()),
        kept.indptr.astype("<u4").tobytes(),
        _padded(kept.indices.astype("<u2").tobytes()),
        _padded(kept.data.astype(np.uint8).tobytes()),
    ]
    return b"".join(sections)
