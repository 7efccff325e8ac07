"""Files in, skinned files out: read, check the limits, run the pipeline, write. The one
orchestration: `heatskin skin`, the RQ job (`worker.jobs`) and the benchmarks all call it."""

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from worker import formats, pipeline
from worker.asset import Asset
from worker.errors import UnsupportedFormat
from worker.formats import volume
from worker.limits import Limits
from worker.params import SkinParams
from worker.pipeline import Progress
from worker.registry import VOLUME

SMD_CAP_WARNING = "influences capped at 3 in the SMD: studiomdl takes at most 3 links per vertex"


@dataclass
class Outcome:
    """The written files (format -> bytes, the first one asked for first) and the report of one skinning."""

    files: dict[str, bytes]
    report: dict[str, Any]

    @property
    def fmt(self) -> str:
        return next(iter(self.files))

    @property
    def data(self) -> bytes:
        return self.files[self.fmt]


def own_format(asset: Asset) -> tuple[str, ...]:
    """The format an asset came in (glb for any glTF or plain mesh, smd for an SMD)."""
    return formats.output_formats(asset)[:1]


def skin_files(
    mesh: tuple[str, bytes],
    params: SkinParams,
    fmt: str | Callable[[Asset], Sequence[str]] | None = None,
    skeleton: tuple[str, bytes] | None = None,
    resources: dict[str, bytes] | None = None,
    progress: Progress | None = None,
    limits: Limits | None = None,
) -> Outcome:
    """The one path from uploaded files to skinned files, for `heatskin skin`, the RQ job and the
    benchmarks: read the mesh file (plus an optional skeleton file) within `limits`, skin it, and
    write it in `fmt` (default: the format it came in), or in each format that `fmt(asset)` names
    (the job asks for every format the asset can take: `formats.output_formats`).

    Writing SMD caps max_influences at 3 (studiomdl's limit), noted in the report's
    `format_notes` (and among its warnings when SMD is the first format asked for).
    """
    start = time.perf_counter()
    asset = formats.read_asset(
        *mesh, skeleton_file=skeleton, resources=resources, skeleton_root=params.skeleton_root, limits=limits
    )
    loaded = time.perf_counter()
    wanted = (fmt,) if isinstance(fmt, str) else tuple((fmt or own_format)(asset))
    for name in wanted:
        if name not in formats.OUTPUT_FORMATS:
            raise UnsupportedFormat(f"output format must be one of {', '.join(formats.OUTPUT_FORMATS)}, got {name!r}")
        formats.check_output(asset, name)
    result = pipeline.skin(asset, params, progress, limits, keep_volume=params.debug_volume)
    if progress is not None:
        progress("write", 1.0)  # the stage a client sees while large outputs are written
    written = time.perf_counter()
    files = {name: formats.write(asset, result.weights, name) for name in wanted}
    if result.volume is not None:
        v = result.volume
        files[VOLUME.name] = volume.encode(
            v.solid, v.seeds, v.index, v.fields, v.grid.origin, v.grid.voxel_size, list(asset.skeleton.names)
        )
    report = result.report
    if "smd" in files and params.max_influences > formats.smd.MAX_LINKS:
        # A note on that format, and a warning only when it is the one asked for: a job writes an
        # SMD beside every GLB, and its cap means nothing to someone who downloads the GLB.
        report["format_notes"] = {"smd": SMD_CAP_WARNING}
        if wanted[0] == "smd":
            report["warnings"].append(SMD_CAP_WARNING)
    report["stages"] = {"load": {"seconds": round(loaded - start, 4)}, **report["stages"]}
    report["stages"]["write"] = {"seconds": round(time.perf_counter() - written, 4)}
    report["engine_seconds"] = round(time.perf_counter() - start, 4)
    report["format"] = wanted[0]
    return Outcome(files, report)
