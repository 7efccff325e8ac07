"""Quality against the artists' weights: `python -m bench.quality [--set shared|zoo|all] [--resolution N...]`.

For each model in ../shared/models (or its zoo/ of other rigs): strip the weights, skin it, compare with the artist's
(influence precision and recall, mean L1 error, strongest-bone agreement) and measure the
linear-blend-skinning deformation error under the model's own animation frames and under
random poses, in % of the bounding-box diagonal. The nearest-bone-by-distance baseline is
measured the same way, and so are two references built from the artist's own weights, which show
how much of the random-pose ratio is the artist's particular blend: their strongest bone alone,
and their weights squared (same bones, same blend centres, joints a little harder).
"""

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from bench import checks
from bench.models import MODEL_SETS, artist_weights, densify, model_paths, scored_vertices
from worker import filaments, pipeline, weights
from worker.asset import Asset
from worker.formats import gltf
from worker.params import SkinParams

INFLUENCE_THRESHOLD = 0.01
"""A joint 'influences' a vertex when its weight is above this."""
TIE_TOLERANCE = 1e-3
"""Artist weights this close to a vertex's largest all count as its strongest bone (Fox has 134
vertices split exactly 50/50, where argmax alone would pick one side by joint order)."""
RANDOM_POSES = 8
RANDOM_POSE_MAX_DEGREES = 40.0
ANIMATION_FRAMES_PER_CLIP = 6
SEED = 7


def random_poses(asset: Asset, rng: np.random.Generator) -> list[np.ndarray]:
    """(J, 4, 4) skinning matrices: every joint turned about its head, composed down the chain."""
    skeleton = asset.skeleton
    poses = []
    for _ in range(RANDOM_POSES):
        pose = np.zeros((len(skeleton), 4, 4))
        for j in range(len(skeleton)):
            turn = np.eye(4)
            axis = rng.normal(size=3)
            angle = np.radians(rng.uniform(0, RANDOM_POSE_MAX_DEGREES))
            turn[:3, :3] = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
            head = skeleton.heads[j]
            about_head = np.eye(4)
            about_head[:3, 3] = head - turn[:3, :3] @ head
            turn[:3, 3] = about_head[:3, 3]
            parent = skeleton.parents[j]
            pose[j] = turn if parent < 0 else pose[parent] @ turn
        poses.append(pose)
    return poses


def _sample(times: np.ndarray, values: np.ndarray, t: float, rotation: bool) -> np.ndarray:
    i = int(np.clip(np.searchsorted(times, t) - 1, 0, len(times) - 1))
    if i + 1 >= len(times) or values.shape[0] < len(times):
        return values[min(i, len(values) - 1)]
    f = float(np.clip((t - times[i]) / max(times[i + 1] - times[i], 1e-9), 0, 1))
    a, b = values[i], values[i + 1]
    if rotation and np.dot(a, b) < 0:
        b = -b
    out = (1 - f) * a + f * b
    return out / np.linalg.norm(out) if rotation else out


def animation_poses(asset: Asset) -> list[np.ndarray]:
    """(J, 4, 4) skinning matrices at evenly spaced times of each of the file's animations."""
    document, binding = asset.document
    doc = document.json
    poses = []
    for animation in doc.get("animations", []):
        channels = []
        end = 0.0
        for channel in animation["channels"]:
            sampler = animation["samplers"][channel["sampler"]]
            if sampler.get("interpolation", "LINEAR") == "CUBICSPLINE" or channel["target"].get("path") == "weights":
                continue
            times = gltf.read_accessor(document, sampler["input"]).ravel()
            values = gltf.read_accessor(document, sampler["output"]).astype(np.float64)
            channels.append((channel["target"]["node"], channel["target"]["path"], times, values))
            end = max(end, float(times.max()))
        for t in np.linspace(0, end, ANIMATION_FRAMES_PER_CLIP):
            nodes = json.loads(json.dumps(doc["nodes"]))
            for node, path, times, values in channels:
                nodes[node].pop("matrix", None)
                nodes[node][path] = _sample(times, values, t, path == "rotation").tolist()
            world = gltf._hierarchy({"nodes": nodes}).world
            poses.append(world[list(binding.joint_nodes)] @ np.linalg.inv(asset.skeleton.bind))
    return poses


def deform(vertices: np.ndarray, dense: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Linear blend skinning of (V, 3) vertices with (V, J) weights under (J, 4, 4) matrices."""
    moved = np.einsum("jab,vb->vja", pose[:, :3, :3], vertices) + pose[None, :, :3, 3]
    return np.einsum("vj,vja->va", dense, moved)


def nearest_bone(asset: Asset) -> list[np.ndarray]:
    """The naive baseline: each vertex wholly on the bone segment nearest in straight line, a segment
    from each joint to each of its children (none of the engine's rules on which segments a bone
    owns, so that the baseline does not move with them)."""
    segments, owner, _ = filaments.joint_segments(asset.skeleton, asset.skeleton.deform)
    out = []
    for part in asset.parts:
        mine = np.ones(len(owner), dtype=bool) if part.joint_mask is None else part.joint_mask[owner]
        bone = weights.nearest_segment_bone(part.vertices, segments[mine], owner[mine])
        out.append(np.eye(len(asset.skeleton))[bone])
    return out


def artist_references(truth: list[np.ndarray]) -> dict[str, list[np.ndarray]]:
    """Weights derived from the artist's own (V, J) per part: the strongest bone alone, and squared."""
    strongest = [np.eye(t.shape[1])[np.nan_to_num(t).argmax(axis=1)] for t in truth]
    squared = [t**2 / (t**2).sum(axis=1, keepdims=True) for t in truth]
    return {"artist_strongest_only": strongest, "artist_squared": squared}


def strongest_bone_agrees(ours: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(V,) bool: our strongest bone is one of the artist's strongest (ties included)."""
    mine = truth[np.arange(len(truth)), ours.argmax(axis=1)]
    return mine >= truth.max(axis=1) - TIE_TOLERANCE


def compare(asset: Asset, ours: list[np.ndarray], truth: list[np.ndarray], poses: dict[str, list[np.ndarray]]) -> dict:
    """Weight and deformation metrics of `ours` against `truth` (lists of (V, J) per part)."""
    w, t = np.concatenate(ours), np.concatenate(truth)
    vertices = np.concatenate([p.vertices for p in asset.parts])
    scored = scored_vertices(t)
    w, t, vertices = w[scored], t[scored], vertices[scored]
    ours_on, truth_on = w > INFLUENCE_THRESHOLD, t > INFLUENCE_THRESHOLD
    both = (ours_on & truth_on).sum()
    result = {
        "precision": float(both / max(ours_on.sum(), 1)),
        "recall": float(both / max(truth_on.sum(), 1)),
        "l1": float(np.abs(w - t).sum(axis=1).mean()),
        "dominant_agreement": float(strongest_bone_agrees(w, t).mean()),
        "unweighted_vertices": int((w.sum(axis=1) < 0.999).sum()),
        "scored_vertices": int(scored.sum()),
    }
    for name, pose_list in poses.items():
        errors = []
        for pose in pose_list:
            expected = deform(vertices, t, pose)
            diagonal = np.linalg.norm(expected.max(axis=0) - expected.min(axis=0))
            errors.append(np.linalg.norm(deform(vertices, w, pose) - expected, axis=1) / diagonal * 100)
        if errors:
            stacked = np.stack(errors)
            result[f"{name}_mean_pct"] = float(stacked.mean())
            result[f"{name}_max_pct"] = float(stacked.max())
    return result


def evaluate(path: Path, params: SkinParams) -> dict:
    asset = gltf.read(path.read_bytes())
    truth = artist_weights(asset)
    skinned = pipeline.skin(asset, params, keep_volume=True)
    ours = [densify(pw, len(asset.skeleton)) for pw in skinned.weights]
    vertices, dense = np.concatenate([p.vertices for p in asset.parts]), np.concatenate(ours)
    rng = np.random.default_rng(SEED)
    poses = {"random": random_poses(asset, rng), "anim": animation_poses(asset)}
    references = {name: compare(asset, w, truth, poses) for name, w in artist_references(truth).items()}
    return {
        "model": path.stem,
        "heatskin": compare(asset, ours, truth, poses),
        "nearest_bone": compare(asset, nearest_bone(asset), truth, poses),
        "references": references,
        "seconds": sum(s["seconds"] for s in skinned.report["stages"].values()),
        "island_vertices": skinned.report["island_vertices"],
        "torn_seam_vertices": checks.torn_seam_vertices(vertices, dense),
        "bled_vertices": checks.bled_vertices(skinned.volume, vertices, dense),
        "strongest_is_nearest_through_solid": checks.strongest_is_nearest_through_solid(
            skinned.volume, vertices, dense
        ),
    }


def _print_table(rows: list[dict]) -> None:
    """One line per model; sets each row's random_ratio_to_nearest_bone."""
    print(
        f"{'model':<40}{'prec':>6}{'rec':>6}{'L1':>6}{'dom%':>6}{'rand%':>7}{'max%':>7}{'anim%':>7}"
        f"{'NB rand%':>9}{'NB anim%':>9}{'ratio':>7}{'torn':>6}{'bled':>6}{'geo%':>6}"
    )
    for r in rows:
        h, nb = r["heatskin"], r["nearest_bone"]
        ratio = h["random_mean_pct"] / nb["random_mean_pct"]
        r["random_ratio_to_nearest_bone"] = ratio
        print(
            f"{r['model']:<40}{h['precision']:6.2f}{h['recall']:6.2f}{h['l1']:6.2f}{100 * h['dominant_agreement']:6.1f}"
            f"{h['random_mean_pct']:7.2f}{h['random_max_pct']:7.1f}{h.get('anim_mean_pct', float('nan')):7.2f}"
            f"{nb['random_mean_pct']:9.2f}{nb.get('anim_mean_pct', float('nan')):9.2f}{ratio:7.2f}"
            f"{r['torn_seam_vertices']:6d}{r['bled_vertices']:6d}{100 * r['strongest_is_nearest_through_solid']:6.1f}"
        )


def _summary(rows: list[dict]) -> dict:
    """Means over the models of one run."""
    return {
        "mean_random_ratio": float(np.mean([r["random_ratio_to_nearest_bone"] for r in rows])),
        "mean_dominant_agreement": float(np.mean([r["heatskin"]["dominant_agreement"] for r in rows])),
        "reference_mean_random_ratios": {
            name: float(
                np.mean([r["references"][name]["random_mean_pct"] / r["nearest_bone"]["random_mean_pct"] for r in rows])
            )
            for name in rows[0]["references"]
        },
    }


def run_set(model_set: str, resolutions: list[int], params: SkinParams, stems: list[str]) -> dict:
    """Every model of one set at each resolution: a table per resolution, and the means over them."""
    runs = []
    for resolution in resolutions:
        params_here = params.model_copy(update={"resolution": resolution})
        rows = [evaluate(p, params_here) for p in model_paths(model_set) if not stems or p.stem in stems]
        if not rows:
            continue
        print(f"{model_set} models, resolution {resolution}")
        _print_table(rows)
        summary = _summary(rows)
        references = summary["reference_mean_random_ratios"]
        print(
            f"mean random-pose error ratio to nearest bone: {summary['mean_random_ratio']:.2f}; "
            f"mean strongest-bone agreement: {100 * summary['mean_dominant_agreement']:.1f}%; "
            f"the artist's own weights score {references['artist_strongest_only']:.2f} "
            f"(strongest bone alone) and {references['artist_squared']:.2f} (squared)\n"
        )
        runs.append({"params": params_here.model_dump(), "models": rows, **summary})
    if not runs:
        return {"runs": []}
    overall = {
        "mean_random_ratio": float(np.mean([run["mean_random_ratio"] for run in runs])),
        "mean_dominant_agreement": float(np.mean([run["mean_dominant_agreement"] for run in runs])),
    }
    if len(runs) > 1:
        print(
            f"{model_set} models over resolutions {', '.join(map(str, resolutions))}: "
            f"ratio {overall['mean_random_ratio']:.3f}, "
            f"strongest-bone agreement {100 * overall['mean_dominant_agreement']:.1f}%"
        )
        for i, row in enumerate(runs[0]["models"]):
            ratios = [run["models"][i]["random_ratio_to_nearest_bone"] for run in runs]
            print(f"  {row['model']:<40} ratio {np.mean(ratios):.2f} (from {min(ratios):.2f} to {max(ratios):.2f})")
    return {"runs": runs, **overall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--resolution",
        type=int,
        nargs="+",
        default=[SkinParams().resolution],
        help="one or more; several (say 120 124 128 132 136) average out where the voxel grid happens to fall, "
        "which moves one model's ratio by 0.2 or more",
    )
    parser.add_argument(
        "--set",
        dest="model_set",
        choices=MODEL_SETS,
        default="shared",
        help="shared: the seven characters; zoo: the 28 game rigs of other kinds; all: both, a table each",
    )
    parser.add_argument("--sharpness", type=float, default=SkinParams().sharpness)
    parser.add_argument("--min-weight", type=float, default=SkinParams().min_weight)
    parser.add_argument("--tolerance", type=float, default=SkinParams().tolerance)
    parser.add_argument("--json", type=Path, default=Path("bench/results/quality.json"))
    parser.add_argument("models", nargs="*", help="model stems to run (default: all of the set)")
    args = parser.parse_args()
    params = SkinParams(sharpness=args.sharpness, min_weight=args.min_weight, tolerance=args.tolerance)
    sets = ["shared", "zoo"] if args.model_set == "all" else [args.model_set]
    stems = {p.stem for name in sets for p in model_paths(name)}
    if not stems:
        parser.error(f"no .glb models in {', '.join(str(f) for f in MODEL_SETS[args.model_set])}")
    if unknown := sorted(set(args.models) - stems):
        parser.error(f"not in the {args.model_set} set: {', '.join(unknown)}")
    results = {name: run_set(name, args.resolution, params, args.models) for name in sets}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
