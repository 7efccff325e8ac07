"""Fuzz every reader and the HTTP API for longer: `python -m bench.fuzz --minutes N [--target NAME]`.

The targets are those of `tests/test_fuzz.py` (`tests.fuzzing`, `tests.fuzz_http`); the minutes
are split evenly between the targets run. Per target it prints the inputs tried, the distinct
failures (exception type, message prefix and innermost project frame; or a 5xx / non-JSON 4xx
for the API) and the crash, hang and 5xx counts, and writes them to bench/results/fuzz.json.
With --save-cases DIR the smallest input of each reader failure is written to DIR, named as
tests/fuzz_cases/ expects (target name first) so a case can be moved there as a regression test.
"""

import argparse
import json
import re
import tempfile
from pathlib import Path

from service import embedded
from tests import fuzz_http, fuzzing

HTTP = "http"
SERVER_ERROR = re.compile(r": 5\d\d ")


def run_target(name: str, budget_s: float, random_seed: int) -> fuzzing.TargetStats:
    """One target for `budget_s` seconds (the HTTP one on a private redis-server of its own)."""
    unbounded = 10**9
    if name != HTTP:
        return fuzzing.explore(fuzzing.TARGETS[name], unbounded, budget_s, random_seed)
    with tempfile.TemporaryDirectory(prefix="heatskin-fuzz-") as scratch:
        process, url = embedded.start_redis(Path(scratch) / "redis")
        try:
            return fuzz_http.explore_http(url, Path(scratch) / "data", unbounded, budget_s, random_seed)
        finally:
            embedded.stop([process])


def server_errors(stats: fuzzing.TargetStats) -> int:
    return sum(f.count for f in stats.failures.values() if SERVER_ERROR.search(f.signature))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=5.0, help="total, split evenly between the targets")
    parser.add_argument("--target", choices=[*fuzzing.TARGETS, HTTP], action="append", help="default: all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save-cases", type=Path, metavar="DIR", help="write each reader failure's input there")
    parser.add_argument("--json", type=Path, default=Path("bench/results/fuzz.json"))
    args = parser.parse_args()
    names = args.target or [*fuzzing.TARGETS, HTTP]
    budget_s = args.minutes * 60 / len(names)
    rows = []
    print(f"{'target':<15}{'inputs':>8}{'failures':>10}{'crash/hang':>12}{'5xx':>6}{'seconds':>9}", flush=True)
    for name in names:
        stats = run_target(name, budget_s, args.seed)
        row = stats.summary() | {"server_errors": server_errors(stats)}
        rows.append(row)
        print(
            f"{name:<15}{stats.tried:>8}{len(stats.failures):>10}{stats.crashes:>12}"
            f"{row['server_errors']:>6}{stats.seconds:>9.0f}",
            flush=True,
        )
        for failure in stats.failures.values():
            keep = args.save_cases and name != HTTP and failure.example[1]
            saved = f"  -> {fuzzing.save_case(name, failure, args.save_cases)}" if keep else ""
            print(f"    {failure.count:>5} x {failure.signature}{saved}", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
