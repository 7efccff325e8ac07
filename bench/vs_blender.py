"""Whole-process time of `heatskin skin` against Blender's import + Automatic Weights + export.

`python -m bench.vs_blender --blender-python PATH [models...]`, where PATH is a Python with
`bpy` installed (`python3 -m venv /tmp/bpy && /tmp/bpy/bin/pip install 'bpy==4.5.*'`). Each tool
runs REPEATS times per model as a fresh process, the two taking turns; medians and their ratio
are printed.
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.models import model_paths

REPEATS = 5
BLENDER_SCRIPT = Path(__file__).with_name("blender_auto_weights.py")


def _wall(command: list[str]) -> tuple[float, str]:
    start = time.perf_counter()
    run = subprocess.run(command, capture_output=True, text=True, check=False)
    return time.perf_counter() - start, run.stdout if run.returncode == 0 else f"failed: {run.stderr[-300:]}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blender-python", required=True)
    parser.add_argument("models", nargs="*")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in model_paths():
            if args.models and path.stem not in args.models:
                continue
            # Alternate the two tools so that the machine's drift hits both alike.
            heatskin = [sys.executable, "-m", "service.cli", "skin", str(path), "-q", "-o", f"{tmp}/h.glb"]
            ours, theirs, detail = [], [], ""
            for _ in range(REPEATS):
                ours.append(_wall(heatskin)[0])
                seconds, detail = _wall([args.blender_python, str(BLENDER_SCRIPT), str(path), f"{tmp}/b.glb"])
                theirs.append(seconds)
            row = {
                "model": path.stem,
                "heatskin_s": statistics.median(ours),
                "blender_s": statistics.median(theirs),
                "blender_steps": detail.strip().splitlines()[-1] if detail else "",
            }
            row["ratio"] = row["heatskin_s"] / row["blender_s"]
            rows.append(row)
            print(
                f"{row['model']:<16} heatskin {row['heatskin_s']:6.2f} s   blender {row['blender_s']:6.2f} s   "
                f"ratio {row['ratio']:.2f}   blender steps {row['blender_steps']}"
            )
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/vs_blender.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
