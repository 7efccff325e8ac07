"""Submission throughput under concurrent clients: `python -m bench.concurrency [--clients N] [--workers W]`.

Starts `heatskin serve` on its embedded defaults, with no workers unless asked (so only the API
is measured), in a temporary data dir, on loopback, then sends N tiny uploads (SimpleSkin.glb, 2 KB) at once,
each with distinct params so the content cache cannot answer, and prints how long each took to
be answered, the requests per second over the whole burst, and the API process's CPU time per
request (the client shares the machine, so requests/s also moves with the client's own cost).
"""

import argparse
import asyncio
import json
import os
import statistics
import time
from pathlib import Path

import httpx

from bench.models import model_paths
from bench.serving import serving

PORT = 18790
BASE = f"http://127.0.0.1:{PORT}"
REQUEST_TIMEOUT_S = 120


async def _submit(client: httpx.AsyncClient, data: bytes, index: int) -> tuple[float, int]:
    """One upload; returns (seconds until answered, HTTP status)."""
    params = json.dumps({"resolution": 64, "min_weight": 0.01 + index * 1e-5})
    start = time.perf_counter()
    answer = await client.post("/v1/jobs", files={"mesh": ("simple.glb", data)}, data={"params": params})
    return time.perf_counter() - start, answer.status_code


async def burst(clients: int, data: bytes, first_index: int = 0) -> dict:
    """Send `clients` uploads at once (params numbered from `first_index`); returns latency figures and requests/s."""
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=BASE, timeout=REQUEST_TIMEOUT_S, limits=limits) as client:
        start = time.perf_counter()
        answers = await asyncio.gather(*(_submit(client, data, first_index + i) for i in range(clients)))
        elapsed = time.perf_counter() - start
    seconds = [s for s, _ in answers]
    return {
        "clients": clients,
        "statuses": sorted({status for _, status in answers}),
        "median_s": statistics.median(seconds),
        "max_s": max(seconds),
        "total_s": elapsed,
        "requests_per_s": clients / elapsed,
    }


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process `pid` so far (Linux /proc), in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measured_burst(server_pid: int, clients: int, data: bytes, first_index: int) -> dict:
    """`burst`, plus the CPU milliseconds per request spent by the API process and by this client."""
    pids = {"server": server_pid, "client": os.getpid()}
    before = {role: cpu_seconds(pid) for role, pid in pids.items()}
    result = asyncio.run(burst(clients, data, first_index))
    return result | {
        f"{role}_cpu_ms_per_request": 1000 * (cpu_seconds(pid) - before[role]) / clients for role, pid in pids.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=200)
    parser.add_argument("--workers", type=int, default=0, help="workers running the jobs meanwhile (default none)")
    parser.add_argument("--rounds", type=int, default=3, help="bursts to send; the median round is reported")
    args = parser.parse_args()
    data = next(p for p in model_paths() if p.stem == "SimpleSkin").read_bytes()
    with serving(PORT, args.workers) as server:
        asyncio.run(burst(8, data, first_index=-8))  # warm imports and connections before measuring
        rounds = [measured_burst(server.pid, args.clients, data, i * args.clients) for i in range(args.rounds)]
        result = sorted(rounds, key=lambda r: r["requests_per_s"])[len(rounds) // 2]
    print(
        f"{result['clients']} concurrent submissions (median of {args.rounds} rounds): "
        f"median {result['median_s']:.2f} s, max {result['max_s']:.2f} s, {result['requests_per_s']:.1f} requests/s, "
        f"CPU per request: API process {result['server_cpu_ms_per_request']:.1f} ms, "
        f"this client {result['client_cpu_ms_per_request']:.1f} ms; statuses {result['statuses']}"
    )
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/concurrency.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
