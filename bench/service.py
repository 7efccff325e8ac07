"""Service figures: `python -m bench.service [--uploads N]`.

Starts `heatskin serve` on its embedded defaults (private Redis, 2 workers) in a temporary data
dir, then measures: API overhead from upload to queued for the 2 MB Soldier.glb (median of N
uploads, each with distinct params so the content cache cannot answer), the time from upload to
downloaded result for each shared model with warm workers against the engine's own time for it
(medians of jobs taking turns with in-process runs), and jobs per minute with 2 workers.
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import httpx

from bench.models import model_paths
from bench.serving import serving
from service.records import TERMINAL
from worker.local import skin_files
from worker.params import SkinParams

PORT = 18999
"""Default port of the private server; --port picks another (sessions sharing a machine)."""
WORKERS = 2


def _wait(client: httpx.Client, job_id: str) -> dict:
    """The job's final status, asked for as `heatskin.Client` does: each request held until it changes."""
    while True:
        body = client.get(f"/v1/jobs/{job_id}", params={"wait": 10}).json()
        if body["status"] in TERMINAL:
            return body


STUDIO_MODEL = "platformer_game-Character_Gun"
"""The issue's studio case: a 3.5k-vertex, 29-joint character (the zoo's)."""
STUDIO_JOBS = 24


SINGLE_JOB_ROUNDS = 5
"""Jobs of each model for its upload-to-download figure, each after an in-process run of the same
file and params: medians of alternated runs, as the machine's speed drifts between minutes."""


def _one_job(client: httpx.Client, path: Path, min_weight: float) -> dict:
    """A job of `path` from upload to downloaded result against the engine's own in-process time
    for the same file and params, split by where it goes: medians of SINGLE_JOB_ROUNDS, taking
    turns (after one in-process warm-up)."""
    data = path.read_bytes()
    skin_files((path.name, data), SkinParams(min_weight=min_weight))
    rounds = []
    for i in range(SINGLE_JOB_ROUNDS):
        params = {"min_weight": min_weight + i * 1e-5}  # a job each: the content cache must not answer
        engine = skin_files((path.name, data), SkinParams(**params)).report["engine_seconds"]
        start = time.perf_counter()
        answer = client.post("/v1/jobs", files={"mesh": (path.name, data)}, data={"params": json.dumps(params)})
        final = _wait(client, answer.json()["id"])
        client.get(f"/v1/jobs/{final['id']}/result")
        single = time.perf_counter() - start
        rounds.append(
            {
                "engine_in_process_s": engine,
                "upload_to_download_s": single,
                "ratio_to_engine": single / engine,
                "queued_s": final["started_at"] - final["created_at"],
                "in_worker_s": final["finished_at"] - final["started_at"],
                "engine_in_worker_s": final["report"]["engine_seconds"],
                # upload, queue, hearing of the end and download: what the service adds to the horse
                "outside_worker_s": single - (final["finished_at"] - final["started_at"]),
            }
        )
    median = {key: statistics.median(r[key] for r in rounds) for key in rounds[0]}
    split = ("queued_s", "in_worker_s", "engine_in_worker_s", "outside_worker_s")
    return {key: value for key, value in median.items() if key not in split} | {
        "split": {key: median[key] for key in split},
        "rounds": SINGLE_JOB_ROUNDS,
    }


def _studio(client: httpx.Client) -> dict:
    """24 jobs of one character at resolution 128, and one job's time from upload to download
    against the engine's own in-process time for the same file, split by where it goes."""
    path = next(p for p in model_paths("zoo") if p.stem == STUDIO_MODEL)
    data = path.read_bytes()
    one = _one_job(client, path, 0.0101)
    start = time.perf_counter()
    ids = [
        client.post(
            "/v1/jobs", files={"mesh": (path.name, data)}, data={"params": json.dumps({"min_weight": 0.02 + i * 1e-4})}
        ).json()["id"]
        for i in range(STUDIO_JOBS)
    ]
    for job_id in ids:
        _wait(client, job_id)
    elapsed = time.perf_counter() - start
    return {
        "model": path.stem,
        **one,
        "jobs": STUDIO_JOBS,
        "seconds": elapsed,
        "jobs_per_minute": 60 * STUDIO_JOBS / elapsed,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uploads", type=int, default=15)
    parser.add_argument("--port", type=int, default=PORT)
    args = parser.parse_args()
    results: dict = {}
    with serving(args.port, WORKERS), httpx.Client(base_url=f"http://127.0.0.1:{args.port}", timeout=60) as client:
        soldier = next(p for p in model_paths() if p.stem == "Soldier")
        data = soldier.read_bytes()
        overhead, ids = [], []
        for i in range(args.uploads):
            params = json.dumps({"resolution": 64, "min_weight": 0.01 + i * 1e-4})
            start = time.perf_counter()
            answer = client.post("/v1/jobs", files={"mesh": (soldier.name, data)}, data={"params": params})
            overhead.append(time.perf_counter() - start)
            ids.append(answer.json()["id"])
        for job_id in ids:
            _wait(client, job_id)
        results["upload_to_queued_ms"] = {
            "median": 1000 * statistics.median(overhead),
            "max": 1000 * max(overhead),
            "bytes": len(data),
        }
        results["end_to_end"] = {path.stem: _one_job(client, path, 0.01) for path in model_paths()}
        results["studio"] = _studio(client)
        start = time.perf_counter()
        batch = [
            client.post(
                "/v1/jobs",
                files={"mesh": (p.name, p.read_bytes())},
                data={"params": json.dumps({"resolution": 96})},
            ).json()["id"]
            for p in model_paths()
            for _ in range(2)
        ]
        for job_id in batch:
            _wait(client, job_id)
        elapsed = time.perf_counter() - start
        results["jobs_per_minute_2_workers"] = {
            "jobs": len(batch),
            "seconds": elapsed,
            "rate": 60 * len(batch) / elapsed,
        }
    print(
        f"upload to queued, {results['upload_to_queued_ms']['bytes'] / 1e6:.1f} MB GLB: "
        f"median {results['upload_to_queued_ms']['median']:.1f} ms, max {results['upload_to_queued_ms']['max']:.1f} ms"
    )
    for stem, row in results["end_to_end"].items():
        print(
            f"upload to download {stem:<16} (median of {row['rounds']}) {row['upload_to_download_s']:6.3f} s = "
            f"{row['ratio_to_engine']:.2f}x the engine in process ({row['engine_in_process_s']:.2f} s): "
            + ", ".join(f"{k} {v:.3f}" for k, v in row["split"].items())
        )
    studio = results["studio"]
    print(
        f"studio: {studio['jobs']} jobs of {studio['model']} at resolution 128 in {studio['seconds']:.1f} s = "
        f"{studio['jobs_per_minute']:.0f} jobs/min; one job upload to download {studio['upload_to_download_s']:.2f} s "
        f"= {studio['ratio_to_engine']:.2f}x the engine in process ({studio['engine_in_process_s']:.2f} s): "
        + ", ".join(f"{k} {v:.3f}" for k, v in studio["split"].items())
    )
    rate = results["jobs_per_minute_2_workers"]
    print(f"throughput: {rate['jobs']} jobs (resolution 96) in {rate['seconds']:.1f} s = {rate['rate']:.1f} jobs/min")
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/service.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
