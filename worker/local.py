"""Skin files on this machine: read, run the pipeline, write. Used by `heatskin skin` and the benchmarks."""

import time
from dataclasses import dataclass
from typing import Any

from worker import formats, pipeline
from worker.errors import UnsupportedFormat
from worker.limits import Limits
from worker.params import SkinParams
from worker.pipeline import Progress

SMD_CAP_WARNING = "influences capped at 3 in the SMD: studiomdl takes at most 3 links per vertex"


@dataclass
class Outcome:
    """The written file and the report of one skinning."""

    data: bytes
    fmt: str
    report: dict[str, Any]


def skin_files(
    mesh: tuple[str, bytes],
    params: SkinParams,
    fmt: str | None = None,
    skeleton: tuple[str, bytes] | None = None,
    resources: dict[str, bytes] | None = None,
    progress: Progress | None = None,
    limits: Limits | None = None,
) -> Outcome:
    """Skin one mesh file (plus optional skeleton file) and write it in `fmt` (default: its own kind).

    Writing SMD caps max_influences at 3 (studiomdl's limit), with a warning in the report.
    """
    start = time.perf_counter()
    asset = formats.read_asset(
        *mesh, skeleton_file=skeleton, resources=resources, skeleton_root=params.skeleton_root, limits=limits
    )
    loaded = time.perf_counter()
    fmt = fmt or formats.output_formats(asset)[0]
    if fmt not in formats.OUTPUT_FORMATS:
        raise UnsupportedFormat(f"output format must be one of {', '.join(formats.OUTPUT_FORMATS)}, got {fmt!r}")
    formats.check_output(asset, fmt)
    result = pipeline.skin(asset, params, progress, limits)
    written = time.perf_counter()
    data = formats.write(asset, result.weights, fmt)
    report = result.report
    if fmt == "smd" and params.max_influences > formats.smd.MAX_LINKS:
        report["warnings"].append(SMD_CAP_WARNING)
    report["stages"] = {"load": {"seconds": round(loaded - start, 4)}, **report["stages"]}
    report["stages"]["write"] = {"seconds": round(time.perf_counter() - written, 4)}
    report["engine_seconds"] = round(time.perf_counter() - start, 4)
    report["format"] = fmt
    return Outcome(data, fmt, report)
