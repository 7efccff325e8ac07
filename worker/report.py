"""The report of one skinning: what the pipeline measured and decided, as the job, the CLI's
`--report` and the API (`GET /v1/jobs/{id}`, whose schema lists these fields) carry it.

`pipeline.skin` fills it stage by stage and `local.skin_files` adds the load and write stages
and the output's notes; every key is declared here, so no module invents one.
"""

# pydantic validates a TypedDict only from typing_extensions before Python 3.12
from typing_extensions import NotRequired, TypedDict  # noqa: UP035


class StageTiming(TypedDict):
    seconds: float
    peak_mib: NotRequired[float]
    """Peak resident memory during the stage, in MiB (the pipeline's own stages)."""


class Report(TypedDict):
    resolution: int
    stages: dict[str, StageTiming]
    """Stage name -> its time: load, voxelize, filaments, diffuse, weights, write, in order."""
    warnings: list[str]
    grid: NotRequired[list[int]]
    voxel_size: NotRequired[float]
    """Edge of one voxel, in model units."""
    solid_voxels: NotRequired[int]
    seed_voxels: NotRequired[int]
    ignored_end_sites: NotRequired[list[str]]
    """End sites (tails) that did not end their bone: outside the body or too short to mean anything."""
    rigid_vertices: NotRequired[int]
    """Vertices bound to one bone alone as part of a rigid piece (`rigid_parts`)."""
    island_vertices: NotRequired[int]
    """Vertices on parts no heat reaches, bound to the nearest bone in a straight line."""
    vertices: NotRequired[int]
    triangles: NotRequired[int]
    joints: NotRequired[int]
    format_notes: NotRequired[dict[str, str]]
    """Output format -> what writing the result in it changes (SMD's 3-link cap)."""
    engine_seconds: NotRequired[float]
    format: NotRequired[str]
    """The format the result was written in first."""
