"""skin(asset, params, progress) -> weights: the algorithm, top to bottom.

voxelize all parts into one solid -> rasterize bone filaments -> solve the heat of every bone
-> sample it at the vertices -> sharpen, cap and normalize.
"""

import re
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from worker import diffuse, filaments, voxelize, weights
from worker.asset import Asset, PartWeights, Skeleton
from worker.errors import InvalidAsset, LimitExceeded
from worker.limits import Limits
from worker.params import MIN_RESOLUTION, SkinParams, joint_matches
from worker.report import Report

Progress = Callable[[str, float], None]
"""Called with (stage name, fraction of the whole job done in 0..1)."""

SOLVE_BYTES_PER_SOLID_VOXEL = 1600
"""Peak memory of the heat solve per solid voxel, measured at resolutions 256 and 512: 1260
(Soldier) to 1520 (Fox, whose cells have more neighbours), plus some margin."""
RIGID_AGREEMENT = 0.9
"""With rigid_parts "auto", a loose piece follows one bone when that bone is strongest at this share
of its vertices."""
BLENDER_DUPLICATE = re.compile(r"\.\d{3}$")
"""The suffix Blender gives a copied object (`Arm.L.001`), which keeps the name it was copied from."""
STAGES = ("voxelize", "filaments", "diffuse", "weights")
_STAGE_SHARE = {"voxelize": 0.1, "filaments": 0.05, "diffuse": 0.75, "weights": 0.1}


@dataclass(frozen=True)
class Volume:
    """The voxel body a skinning worked in, kept when asked, for checks and pictures.

    Attributes
    ----------
    grid : voxelize.Grid
    solid : (X, Y, Z) bool
    seeds : (X, Y, Z) int32, the bone of each filament voxel, -1 elsewhere
    index : (X, Y, Z) int32, the row of each solid voxel in `fields`, -1 outside
    fields : (N, J) csr float64, every bone's heat at every solid voxel
    """

    grid: voxelize.Grid
    solid: np.ndarray
    seeds: np.ndarray
    index: np.ndarray
    fields: sp.csr_matrix


@dataclass
class SkinResult:
    """Weights per mesh part, in the asset's part order, plus the report (and the volume, when kept)."""

    weights: list[PartWeights]
    report: Report
    volume: Volume | None = None


def _no_progress(stage: str, fraction: float) -> None:
    pass


def _reset_peak_memory() -> None:
    """Start a new peak-memory window: Linux resets the peak RSS when 5 is written to clear_refs."""
    with suppress(OSError):
        Path("/proc/self/clear_refs").write_text("5")


def _peak_memory_mib() -> float:
    """Peak resident memory of the process since the last reset (elsewhere: since it started).

    Read from the kernel rather than tracemalloc, which slowed the engine by 10-20% and could not
    see what SuperLU allocates in C++.
    """
    with suppress(OSError):
        found = re.search(r"VmHWM:\s+(\d+) kB", Path("/proc/self/status").read_text())
        if found:
            return int(found.group(1)) / 1024
    try:
        import resource
    except ImportError:  # Windows
        return 0.0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KiB elsewhere


@dataclass
class _Stages:
    progress: Progress
    report: Report
    done: float = 0.0

    @contextmanager
    def run(self, name: str) -> Iterator[None]:
        self.progress(name, self.done)
        _reset_peak_memory()
        start = time.perf_counter()
        yield
        self.report["stages"][name] = {
            "seconds": round(time.perf_counter() - start, 4),
            "peak_mib": round(_peak_memory_mib(), 1),
        }
        self.done += _STAGE_SHARE[name]
        self.progress(name, min(self.done, 1.0))

    def within(self, name: str) -> Callable[[float], None]:
        """A callback for progress inside stage `name`, as a fraction of that stage."""
        return lambda fraction: self.progress(name, min(self.done + _STAGE_SHARE[name] * fraction, 1.0))


def _sharpness_of(joint: str, params: SkinParams) -> float:
    """The joint's own override, else the first pattern that matches it, else the global sharpness."""
    if joint in params.bone_sharpness:
        return params.bone_sharpness[joint]
    return next((v for p, v in params.bone_sharpness.items() if joint_matches(p, joint)), params.sharpness)


def _named_bone(object_name: str, weighted: dict[str, int]) -> int:
    """The bone of `weighted` (name -> joint) an object is named after, or -1."""
    return weighted.get(object_name, weighted.get(BLENDER_DUPLICATE.sub("", object_name), -1))


def _bone_segments(
    skeleton: Skeleton, sources: np.ndarray, ignored: np.ndarray, grid: voxelize.Grid
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`filaments.bone_segments`, in model units and in voxel units: (S, 2, 3), (S,), (S, 2, 3)."""
    segments, owner = filaments.bone_segments(skeleton, sources, ignored)
    return segments, owner, grid.to_voxel(segments.reshape(-1, 3)).reshape(-1, 2, 3)


def check_memory(needed_mib: float, what: str, resolution: int, exponent: float, memory_limit_mib: float) -> None:
    """Refuse a job whose stage `what` would need more than `memory_limit_mib`, before it runs.

    `exponent` is how that stage's memory grows with the resolution, for the advice.
    """
    if needed_mib > memory_limit_mib:
        fitting = int(resolution * (memory_limit_mib / needed_mib) ** (1 / exponent))
        advice = f"ask for resolution {fitting} or lower" if fitting >= MIN_RESOLUTION else "split the model"
        raise LimitExceeded(
            f"at resolution {resolution} {what} would need about {needed_mib:,.0f} MiB of memory; "
            f"at most {memory_limit_mib:,.0f} MiB is allowed: {advice}"
        )


def skin(
    asset: Asset,
    params: SkinParams,
    progress: Progress | None = None,
    limits: Limits | None = None,
    keep_volume: bool = False,
) -> SkinResult:
    """Compute skin weights for every part of `asset`, within `limits`.

    A job whose voxel grid or heat solve is estimated to need more than the memory limit fails
    before that stage allocates it, with the resolution that would fit.

    Returns
    -------
    SkinResult whose weights[i] belongs to asset.parts[i]
    """
    limits = limits or Limits()
    skeleton = asset.skeleton
    limits.check("joints", len(skeleton), "max_joints")
    limits.check_resolution(params.resolution)
    names = set(skeleton.names)
    unknown = sorted(
        p for p in {*params.exclude_bones, *params.bone_sharpness} if not any(joint_matches(p, n) for n in names)
    )
    report: Report = {"resolution": params.resolution, "stages": {}, "warnings": list(asset.warnings)}
    if unknown:
        report["warnings"].append(f"unknown bone names ignored: {', '.join(unknown)}")
    excluded = np.array([any(joint_matches(p, n) for p in params.exclude_bones) for n in skeleton.names])
    sources = skeleton.deform & ~excluded
    if not sources.any():
        raise InvalidAsset("no deforming bone left: every joint is excluded or an end site")
    stages = _Stages(progress or _no_progress, report)

    vertices = np.concatenate([p.vertices for p in asset.parts])
    offsets = np.cumsum([0] + [len(p.vertices) for p in asset.parts[:-1]])
    faces = np.concatenate([p.faces + o for p, o in zip(asset.parts, offsets, strict=True)])
    if not len(faces):
        raise InvalidAsset("the mesh has no triangles")

    # The grid's temporaries, and the filaments' distance transform after them, grow with the cells.
    grid_mib = np.prod(voxelize.fit_grid(vertices, params.resolution).shape) * voxelize.BYTES_PER_CELL / 2**20
    check_memory(grid_mib, "the voxel grid", params.resolution, 3, limits.max_job_memory_mb)
    with stages.run("voxelize"):
        grid, solid = voxelize.voxelize(vertices, faces, params.resolution)
    if not solid.any():  # any triangle with an area marks the voxels it passes through
        raise InvalidAsset("every triangle of the mesh is degenerate (its corners on one line): it has no surface")
    report["grid"] = list(grid.shape)
    report["voxel_size"] = grid.voxel_size
    report["solid_voxels"] = int(solid.sum())
    # Solid voxels grow as resolution^2.8 on the shared models (the shell is a surface); 2.5 keeps
    # the advice on the safe side.
    check_memory(
        report["solid_voxels"] * SOLVE_BYTES_PER_SOLID_VOXEL / 2**20,
        f"the heat solve over {report['solid_voxels']:,} solid voxels",
        params.resolution,
        2.5,
        limits.max_job_memory_mb,
    )

    with stages.run("filaments"):
        heads = grid.to_voxel(skeleton.heads)
        misleading = filaments.misleading_end_sites(heads, skeleton.parents, skeleton.deform, solid, skeleton.tails)
        parents = np.where(misleading, -1, skeleton.parents)  # the tree as the segments see it
        _, owner, in_voxels = _bone_segments(skeleton, sources, misleading, grid)
        leaves = ~np.isin(np.arange(len(skeleton)), parents[skeleton.deform])
        ground = filaments.ground_controls(heads, skeleton.parents, solid) & sources
        ground |= filaments.stray_leaves(in_voxels, owner, leaves & sources, solid)
        if ground.any():
            ground &= ~filaments.needed_controls(in_voxels, owner, ground, leaves, solid)
        if ground.any() and (sources & ~ground).any():  # a skeleton wholly off the mesh keeps every bone
            sources = sources & ~ground
            report["warnings"].append(
                "ground and control bones take no weight, since they and every bone above them lie outside the mesh "
                "or they end in the air away from it: " + ", ".join(skeleton.names[j] for j in np.flatnonzero(ground))
            )
        segments, owner, in_voxels = _bone_segments(skeleton, sources, misleading, grid)
        aim, reach_lengths = filaments.segments_to_aim(in_voxels, owner, parents)
        in_voxels, aim = filaments.leaves_to_heads(in_voxels, owner, aim, heads, parents, sources, solid)
        in_voxels = filaments.aim_leaves(in_voxels, aim, solid, reach_lengths)
        seeds, attached = filaments.seed_voxels(in_voxels, owner, solid)
    report["seed_voxels"] = int((seeds >= 0).sum())
    if misleading.any():
        report["ignored_end_sites"] = [skeleton.names[j] for j in np.flatnonzero(misleading)]
    if len(attached):
        report["warnings"].append(
            "bones outside the mesh, bound to its nearest surface: "
            + ", ".join(skeleton.names[j] for j in attached)
            + " (if they are IK targets or other controls, name them in exclude_bones)"
        )

    with stages.run("diffuse"):
        index, fields = diffuse.heat(solid, seeds, len(skeleton), params.tolerance, stages.within("diffuse"))

    with stages.run("weights"):
        power = np.array([_sharpness_of(n, params) for n in skeleton.names])
        heat_at_vertices = weights.sampling_matrix(grid, index, vertices) @ fields  # one pass: parts can be many
        allowed_of = [sources if p.joint_mask is None else sources & p.joint_mask for p in asset.parts]
        for part, allowed in zip(asset.parts, allowed_of, strict=True):
            if not allowed.any():
                raise InvalidAsset(f"mesh part {part.name!r} may bind to no deforming bone")
        spans = [slice(o, o + len(p.vertices)) for p, o in zip(asset.parts, offsets, strict=True)]
        scores = [weights.part_scores(heat_at_vertices[s], power, a) for s, a in zip(spans, allowed_of, strict=True)]
        rigid = None
        if params.rigid_parts != "off":
            dominant = np.concatenate([weights.dominant_bone(part) for part in scores])
            agreement = RIGID_AGREEMENT if params.rigid_parts == "auto" else 0.0
            pieces = weights.loose_pieces(vertices, faces)
            rigid = weights.rigid_bones(dominant, pieces, agreement)
            boxes = weights.piece_boxes(seeds, grid, vertices, pieces)
            has_children = np.isin(np.arange(len(skeleton)), skeleton.parents)
            ends = ~skeleton.deform & ~has_children & ~misleading
            holds = weights.filament_bones(boxes, heads, skeleton.parents, sources, ends)
            rigid = np.where(holds >= 0, holds, rigid)
            weighted = {name: j for j, name in enumerate(skeleton.names) if sources[j]}
            named = np.concatenate(
                [np.full(len(p.vertices), _named_bone(p.object_name, weighted)) for p in asset.parts]
            )
            named = weights.named_bones(named, boxes)
            rigid = np.where(named >= 0, named, rigid)
            for span, allowed in zip(spans, allowed_of, strict=True):  # a piece welded across two skins
                bone = rigid[span]
                bone[(bone >= 0) & ~allowed[np.maximum(bone, 0)]] = -1
            report["rigid_vertices"] = int((rigid >= 0).sum())
        results, islands = [], 0
        for part, span, allowed, part_score in zip(asset.parts, spans, allowed_of, scores, strict=True):
            part_weights, cold = weights.vertex_weights(
                part_score,
                allowed,
                part.vertices,
                segments,
                owner,
                params.max_influences,
                params.min_weight,
                None if rigid is None else rigid[span],
            )
            results.append(part_weights)
            islands += cold
    report["island_vertices"] = islands
    if islands:
        report["warnings"].append(f"{islands} vertices lie on parts no heat reaches; bound to the nearest bone")
    report["vertices"] = len(vertices)
    report["triangles"] = len(faces)
    report["joints"] = len(skeleton)
    return SkinResult(results, report, Volume(grid, solid, seeds, index, fields) if keep_volume else None)
