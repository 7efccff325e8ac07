"""Files in, skinned files out: read, check the limits, run the pipeline, write. The one
orchestration: `heatskin skin`, the RQ job (`worker.jobs`) and the benchmarks all call it, and
`write_later` writes another format from the same upload and the weights it kept."""

import io
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from worker import formats, pipeline
from worker.asset import Asset, PartWeights
from worker.errors import UnsupportedFormat
from worker.formats import volume
from worker.limits import Limits
from worker.params import SkinParams
from worker.pipeline import Progress
from worker.registry import VOLUME
from worker.report import Report

SMD_CAP_WARNING = "influences capped at 3 in the SMD: studiomdl takes at most 3 links per vertex"


@dataclass
class Outcome:
    """One skinning: the files written (format -> bytes, the first one asked for first), the
    report, the weights (to write other formats from later) and every format the asset can take
    (with "volume" last when the debug volume was written: it cannot be written later)."""

    files: dict[str, bytes]
    report: Report
    weights: list[PartWeights]
    formats: tuple[str, ...]

    @property
    def fmt(self) -> str:
        return next(iter(self.files))

    @property
    def data(self) -> bytes:
        return self.files[self.fmt]


def _read(
    mesh: tuple[str, bytes],
    params: SkinParams,
    skeleton: tuple[str, bytes] | None,
    resources: dict[str, bytes] | None,
    limits: Limits | None,
) -> Asset:
    return formats.read_asset(
        *mesh, skeleton_file=skeleton, resources=resources, skeleton_root=params.skeleton_root, limits=limits
    )


def skin_files(
    mesh: tuple[str, bytes],
    params: SkinParams,
    fmt: str | Sequence[str] | None = None,
    skeleton: tuple[str, bytes] | None = None,
    resources: dict[str, bytes] | None = None,
    progress: Progress | None = None,
    limits: Limits | None = None,
) -> Outcome:
    """The one path from uploaded files to skinned files, for `heatskin skin`, the RQ job and the
    benchmarks: read the mesh file (plus an optional skeleton file) within `limits`, skin it, and
    write it in `fmt` (a format, several, or by default the one it came in). Other formats are
    written on demand by `write_later`, from the same files and `Outcome.weights`.

    SMD caps max_influences at 3 (studiomdl's limit), noted in the report's `format_notes`
    (and among its warnings when SMD is the first format asked for).
    """
    start = time.perf_counter()
    asset = _read(mesh, params, skeleton, resources, limits)
    loaded = time.perf_counter()
    available = formats.output_formats(asset)
    wanted = (fmt,) if isinstance(fmt, str) else tuple(fmt or available[:1])
    for name in wanted:
        if name not in formats.OUTPUT_FORMATS:
            raise UnsupportedFormat(f"output format must be one of {', '.join(formats.OUTPUT_FORMATS)}, got {name!r}")
        formats.check_output(asset, name)
    result = pipeline.skin(asset, params, progress, limits, keep_volume=params.debug_volume)
    if progress is not None:
        progress("write", 1.0)  # the stage a client sees while the output is written
    written = time.perf_counter()
    files = {name: formats.write(asset, result.weights, name) for name in wanted}
    if result.volume is not None:  # written now: no later download can make it without skinning again
        v = result.volume
        files[VOLUME.name] = volume.encode(
            v.solid, v.seeds, v.index, v.fields, v.grid.origin, v.grid.voxel_size, list(asset.skeleton.names)
        )
        available = (*available, VOLUME.name)
    report = result.report
    if "smd" in available and params.max_influences > formats.smd.MAX_LINKS:
        # A note on that format, and a warning only when it is the one asked for: the cap means
        # nothing to someone who downloads the GLB.
        report["format_notes"] = {"smd": SMD_CAP_WARNING}
        if wanted[0] == "smd":
            report["warnings"].append(SMD_CAP_WARNING)
    report["stages"] = {"load": {"seconds": round(loaded - start, 4)}, **report["stages"]}
    report["stages"]["write"] = {"seconds": round(time.perf_counter() - written, 4)}
    report["engine_seconds"] = round(time.perf_counter() - start, 4)
    report["format"] = wanted[0]
    return Outcome(files, report, result.weights, available)


def write_later(
    mesh: tuple[str, bytes],
    params: SkinParams,
    weights: list[PartWeights],
    fmt: str,
    skeleton: tuple[str, bytes] | None = None,
    resources: dict[str, bytes] | None = None,
    limits: Limits | None = None,
) -> bytes:
    """The files `skin_files` skinned, written in `fmt` with the weights it returned: the same
    bytes it would have written, without skinning again."""
    return formats.write(_read(mesh, params, skeleton, resources, limits), weights, fmt)


def pack_weights(weights: list[PartWeights]) -> bytes:
    """Weights per mesh part as one .npz (no pickles): joints_i and weights_i for part i."""
    arrays = {f"{name}_{i}": getattr(w, name) for i, w in enumerate(weights) for name in ("joints", "weights")}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def unpack_weights(data: bytes) -> list[PartWeights]:
    with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
        return [PartWeights(arrays[f"joints_{i}"], arrays[f"weights_{i}"]) for i in range(len(arrays.files) // 2)]
