"""The fuzz suite's short, seeded run (issue 10, "How it must be tested").

Every reader target in `tests.fuzzing` and the HTTP API (`tests.fuzz_http`) gets a fixed number
of mutants from a fixed seed; each is read in a forked child with a memory limit and a timeout.
The property: a HeatskinError or a result, never another exception, a crash or a hang; for the
API, no 5xx and every 4xx a JSON error. `python -m bench.fuzz --minutes N` runs the same targets
for longer.
"""

import ast
import json
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from tests import fuzz_http, fuzzing
from tests.conftest import OUTPUT_DIR
from worker.errors import InvalidAsset
from worker.formats import buffers

SEED = 20261216
SHORT_RUN = {
    "glb-json": 250, "glb-binary": 200, "glb-compressed": 200, "obj": 80, "ply": 100, "stl": 100, "off": 100,
    "bvh": 200, "smd": 100, "skeleton-json": 150, "zip": 100, "job-zip": 100, "fbx": 60, "skin": 30,
}  # fmt: skip
"""Mutants per target: about a minute in all on a slow 2-core machine."""
TARGET_BUDGET_S = 45.0
"""A target stops early past this, so a loaded machine shortens the run instead of stalling it."""
HTTP_EXAMPLES = 200
"""Schemathesis cases, then as many mutated uploads."""
HTTP_BUDGET_S = 40.0


def _describe(failures: list[fuzzing.Failure]) -> str:
    return "\n".join(f"{f.count} x {f.signature}\n{f.detail}" for f in failures)


@pytest.fixture(scope="module")
def short_run() -> Iterator[Callable[[str], fuzzing.TargetStats]]:
    """Each target's short run, made once per module and shared by the tests below; the figures
    are left in test-output/fuzz-short.json."""
    runs: dict[str, fuzzing.TargetStats] = {}

    def run(name: str) -> fuzzing.TargetStats:
        if name not in runs:
            runs[name] = fuzzing.explore(fuzzing.TARGETS[name], SHORT_RUN[name], TARGET_BUDGET_S, SEED)
        return runs[name]

    yield run
    OUTPUT_DIR.mkdir(exist_ok=True)
    (OUTPUT_DIR / "fuzz-short.json").write_text(json.dumps([stats.summary() for stats in runs.values()], indent=2))


@pytest.mark.parametrize("name", list(fuzzing.TARGETS))
def test_reader_returns_or_raises_a_heatskin_error(name, short_run):
    stats = short_run(name)
    assert stats.tried > 0
    failures = [f for f in stats.failures.values() if not f.signature.startswith(fuzzing.BYPASS)]
    assert not failures, _describe(failures)


def test_no_strided_window_bypasses_the_checked_helper(short_run):
    """At run time, during every target's run: as_strided is called by buffers.strided_window only."""
    bypasses = [
        f
        for name in fuzzing.TARGETS
        for f in short_run(name).failures.values()
        if f.signature.startswith(fuzzing.BYPASS)
    ]
    assert not bypasses, _describe(bypasses)


def test_http_api_answers_no_5xx_and_only_json_4xx(redis_url, tmp_path):
    stats = fuzz_http.explore_http(redis_url, tmp_path, HTTP_EXAMPLES, HTTP_BUDGET_S, SEED)
    OUTPUT_DIR.mkdir(exist_ok=True)
    (OUTPUT_DIR / "fuzz-short-http.json").write_text(json.dumps(stats.summary(), indent=2))
    assert stats.tried > HTTP_EXAMPLES / 2
    assert not stats.failures, _describe(list(stats.failures.values()))


def _case_target(path: Path) -> fuzzing.Target:
    return next(
        t for name, t in sorted(fuzzing.TARGETS.items(), key=lambda kv: -len(kv[0])) if path.name.startswith(name)
    )


@pytest.mark.parametrize("case", [p.name for p in sorted(fuzzing.CASES_DIR.glob("*.*"))])
def test_fuzz_case_regression(case):
    """Each small input that showed a failure; the file name starts with its target's name."""
    path = fuzzing.CASES_DIR / case
    target = _case_target(path)
    data = path.read_bytes()
    with fuzzing.strided_guard():
        outcome = fuzzing.run_isolated(lambda: target.check(f"case{path.suffix}", data), target.timeout_s)
    assert not outcome.failed, f"{outcome.signature}\n{outcome.detail}"
    assert not outcome.bypasses, f"{fuzzing.BYPASS}: {outcome.bypasses}"


def test_zip_bomb_is_refused_within_the_memory_limit():
    bomb = fuzzing.zip_bomb(5 * 2**29)
    outcome = fuzzing.run_isolated(lambda: fuzzing.read_batch("bomb.zip", bomb), fuzzing.READ_TIMEOUT_S)
    assert outcome.kind == "rejected", f"{outcome.signature}\n{outcome.detail}"


# --- the harness itself: it must see what it is there to see --------------------------------


def test_isolation_reports_a_segfault_an_out_of_memory_and_a_hang():
    assert (
        fuzzing.run_isolated(lambda: os.kill(os.getpid(), signal.SIGSEGV), 30).signature == "crash: killed by SIGSEGV"
    )
    memory = fuzzing.run_isolated(lambda: np.ones(2**31, dtype=np.uint8) + 1, 30, memory_bytes=2**30)
    assert memory.kind == "failure" and memory.signature.startswith("MemoryError")
    assert fuzzing.run_isolated(lambda: time.sleep(60), 1).kind == "hang"
    assert fuzzing.run_isolated(lambda: 1 / 0, 30).signature.startswith("ZeroDivisionError")
    assert fuzzing.run_isolated(lambda: (_ for _ in ()).throw(InvalidAsset("bad")), 30).kind == "rejected"


def test_strided_guard_records_direct_as_strided_calls_only():
    blob = np.zeros(64, dtype=np.uint8)
    with fuzzing.strided_guard():
        checked = fuzzing.run_isolated(lambda: buffers.strided_window(blob, 0, 4, 4, 8, "test"), 30)
        direct = fuzzing.run_isolated(lambda: np.lib.stride_tricks.as_strided(blob, (4, 4), (8, 1)), 30)
    assert checked.bypasses == ()
    assert direct.bypasses and direct.bypasses[0].startswith("tests/test_fuzz.py:")
    assert np.lib.stride_tricks.as_strided is fuzzing._ORIGINAL_AS_STRIDED


# --- the static half of "every strided window goes through one helper" ------------------------

ROOT = Path(__file__).resolve().parents[1]
HELPER = "worker/formats/buffers.py"
SCANNED = sorted(str(p.relative_to(ROOT)) for package in ("worker", "service") for p in (ROOT / package).rglob("*.py"))


def unchecked_views(source: str) -> list[str]:
    """Ways the module could build a numpy view of raw bytes without `buffers.strided_window`.

    The rule, exactly:

    1. Any mention of `as_strided` (attribute, name or import) or of `stride_tricks` is refused:
       it is how a window of arbitrary strides and offsets is made.
    2. `frombuffer(...)` may take the whole buffer and a dtype only: a call with an `offset` or
       `count` (keyword, or third and fourth positional argument) is a window at an unchecked
       place. Reading a whole bytes object as a flat array creates no strided view and is allowed.
    3. `ndarray(...)` with a `buffer=` keyword or a third positional argument (the buffer) is a
       raw window and is refused.
    4. `.view(...)` directly on a `frombuffer(...)` or `ndarray(...)` call is refused: it
       reinterprets raw bytes before any bounds check. A `.view` of an array made by the helper
       (or of a contiguous copy) is allowed: numpy keeps such a view inside its base array.
    """
    problems: list[str] = []
    for node in ast.walk(ast.parse(source)):
        line = getattr(node, "lineno", 0)
        names = {getattr(node, "attr", None), getattr(node, "id", None)}
        if isinstance(node, ast.ImportFrom | ast.Import):
            names |= {alias.name for alias in node.names} | {getattr(node, "module", None)}
        if names & {"as_strided", "stride_tricks"} or any("stride_tricks" in str(n) for n in names if n):
            problems.append(f"line {line}: as_strided / stride_tricks")
        if not isinstance(node, ast.Call):
            continue
        called = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
        keywords = {k.arg for k in node.keywords}
        if called == "frombuffer" and (len(node.args) > 2 or keywords & {"offset", "count"}):
            problems.append(f"line {line}: frombuffer with an offset or count")
        if called == "ndarray" and (len(node.args) > 2 or "buffer" in keywords):
            problems.append(f"line {line}: ndarray over a buffer")
        receiver = node.func.value if isinstance(node.func, ast.Attribute) else None
        if called == "view" and isinstance(receiver, ast.Call):
            inner = receiver.func.attr if isinstance(receiver.func, ast.Attribute) else getattr(receiver.func, "id", "")
            if inner in ("frombuffer", "ndarray"):
                problems.append(f"line {line}: .view of raw bytes from {inner}")
    return problems


@pytest.mark.parametrize("module", [m for m in SCANNED if m != HELPER])
def test_no_module_builds_its_own_view_of_raw_bytes(module):
    assert unchecked_views((ROOT / module).read_text()) == []


@pytest.mark.parametrize(
    "source",
    [
        "import numpy as np\nnp.lib.stride_tricks.as_strided(a, (2,), (1,))",
        "from numpy.lib.stride_tricks import as_strided",
        "from numpy.lib import stride_tricks",
        "np.frombuffer(data, np.uint8, 4, 8)",
        "np.frombuffer(data, dtype=np.uint8, offset=-12)",
        "np.ndarray((4,), np.float32, data)",
        "np.ndarray(shape=(4,), dtype=np.float32, buffer=data, offset=8)",
        "np.frombuffer(data, np.uint8).view(np.float32)",
    ],
)
def test_the_scan_finds_each_kind_of_raw_window(source):
    assert unchecked_views(source)


def test_the_scan_allows_plain_reads_and_views_of_checked_windows():
    source = "a = np.frombuffer(blob, dtype=np.uint8)\nb = np.ascontiguousarray(window).view(np.float32)"
    assert unchecked_views(source) == []
