"""Time and peak memory per stage: `python -m bench.speed [--resolutions 64 128 256] [models...]`.

Each model is skinned REPEATS times at each resolution from file bytes to written file; the
median of each stage is printed, with the process's peak resident memory in that stage (the
engine resets the kernel's peak counter per stage, so getrusage would under-report).
"""

import argparse
import json
import statistics
from pathlib import Path

from bench.models import model_paths
from worker.local import skin_files
from worker.params import SkinParams

REPEATS = 3


def measure(path: Path, resolution: int) -> dict:
    data = path.read_bytes()
    runs = [skin_files((path.name, data), SkinParams(resolution=resolution)).report for _ in range(REPEATS)]
    stages = {
        name: {
            "seconds": statistics.median(r["stages"][name]["seconds"] for r in runs),
            "peak_mib": max(r["stages"][name].get("peak_mib", 0) for r in runs),
        }
        for name in runs[0]["stages"]
    }
    return {
        "model": path.stem,
        "resolution": resolution,
        "engine_seconds": statistics.median(r["engine_seconds"] for r in runs),
        "solid_voxels": runs[0]["solid_voxels"],
        "stages": stages,
        "peak_mib": max(stage["peak_mib"] for stage in stages.values()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolutions", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--json", type=Path, default=Path("bench/results/speed.json"))
    parser.add_argument("models", nargs="*")
    args = parser.parse_args()
    rows = []
    print(f"{'model':<16}{'res':>5}{'voxels':>9}{'total s':>9}  per stage (s, peak MiB)")
    for path in model_paths():
        if args.models and path.stem not in args.models:
            continue
        for resolution in args.resolutions:
            row = measure(path, resolution)
            rows.append(row)
            stages = "  ".join(f"{k} {v['seconds']:.3f}/{v['peak_mib']:.0f}" for k, v in row["stages"].items())
            print(f"{row['model']:<16}{resolution:>5}{row['solid_voxels']:>9}{row['engine_seconds']:>9.3f}  {stages}")
    print(f"process peak RSS: {max(r['peak_mib'] for r in rows):.0f} MiB" if rows else "no models")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
