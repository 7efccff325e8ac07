"""The "http" fuzz target: schemathesis over the app's OpenAPI schema, then mutated uploads.

The app is `service.app.create_app(settings)` on a real private Redis, reached in-process
through ASGI. The property of every answer: no 5xx, and every 4xx is JSON with string
`error.code` and `error.message`. The whole session runs in one forked child (`fuzzing.run_isolated`)
so a crash in the pre-queue check is counted instead of ending the caller.
"""

import contextlib
import json
import re
import time
from pathlib import Path
from typing import Any

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import given, seed, settings
from hypothesis import strategies as st
from redis import Redis
from schemathesis import GenerationMode

from service import keys
from service.app import create_app
from service.settings import Settings
from tests import fuzzing

UPLOAD_TARGETS = ("glb-json", "glb-binary", "obj", "ply", "stl", "off", "smd", "bvh", "skeleton-json", "zip")
SKELETON_TARGETS = ("bvh", "skeleton-json")
NUMBERS_AND_IDS = re.compile(r"[0-9a-f]{8,}|\d+")
"""Replaced by N in a signature, so one problem met with many ids or sizes is one failure."""
SESSION_SLACK_S = 120.0
"""Time the child gets beyond its budget to start the app and finish its last request."""


def answer_problem(status: int, content_type: str, body: bytes) -> str | None:
    """What is wrong with an answer, or None: 5xx, or a 4xx that is not {"error": {"code", "message"}}."""
    if status >= 500:
        return f"{status} {content_type.split(';')[0]}: {body[:80]!r}"
    if 400 <= status < 500:
        try:
            error = json.loads(body)["error"]
            if isinstance(error["code"], str) and isinstance(error["message"], str):
                return None
        except (ValueError, KeyError, TypeError):
            pass
        return f"{status} without a JSON error body ({content_type.split(';')[0]}): {body[:80]!r}"
    return None


def _record(stats: fuzzing.TargetStats, what: str, status: int, content_type: str, body: bytes, example: bytes) -> None:
    problem = answer_problem(status, content_type, body)
    kind = "failure" if problem else ("rejected" if status >= 400 else "ok")
    signature = f"{what}: {status} {NUMBERS_AND_IDS.sub('N', problem.split(' ', 1)[1])[:100]}" if problem else ""
    stats.record(what, example, fuzzing.Outcome(kind, signature))


def _schema_cases(app: Any, key: str, stats: fuzzing.TargetStats, examples: int, deadline: float, rng: int) -> None:
    """schemathesis cases, positive and negative, for every operation in /openapi.json."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    cases = schema.as_strategy(GenerationMode.POSITIVE) | schema.as_strategy(GenerationMode.NEGATIVE)
    with_key = st.sampled_from(({}, {"X-API-Key": key}, {"X-API-Key": "wrong"}))

    @seed(rng)
    @settings(fuzzing.FUZZ_SETTINGS, max_examples=examples)
    @given(case=cases, headers=with_key)
    def one(case: Any, headers: dict[str, str]) -> None:
        if time.monotonic() > deadline:
            raise fuzzing.TimeUp
        response = case.call(headers=headers)
        what = f"{case.method} {case.path}"
        content_type = (response.headers.get("content-type") or [""])[0]
        example = case.as_curl_command().encode()
        _record(stats, what, response.status_code, content_type, response.content, example)

    with contextlib.suppress(fuzzing.TimeUp):
        one()


def _uploads(
    client: TestClient, key: str, stats: fuzzing.TargetStats, examples: int, deadline: float, rng: int
) -> None:
    """Mutants of every reader target, posted as a job (multipart or raw) or, for zips, as a batch."""
    targets = {name: fuzzing.TARGETS[name] for name in UPLOAD_TARGETS}
    seeds = {name: target.seeds() for name, target in targets.items()}
    body = fuzzing.mesh_seeds("obj")[0]
    auth = {"X-API-Key": key}

    @seed(rng)
    @settings(fuzzing.FUZZ_SETTINGS, max_examples=examples)
    @given(st.data())
    def one(data: st.DataObject) -> None:
        name = data.draw(st.sampled_from(UPLOAD_TARGETS))
        filename, base = data.draw(st.sampled_from(seeds[name]))
        mutant = data.draw(targets[name].mutate(base))
        as_form = data.draw(st.booleans())
        if time.monotonic() > deadline:
            raise fuzzing.TimeUp  # after drawing, as in fuzzing.explore
        if name == "zip":
            response = client.post("/v1/batches", files={"mesh": (filename, mutant)}, headers=auth)
        elif name in SKELETON_TARGETS:
            response = client.post("/v1/jobs", files={"mesh": body, "skeleton": (filename, mutant)})
        elif as_form:
            response = client.post("/v1/jobs", files={"mesh": (filename, mutant)})
        else:
            response = client.post("/v1/jobs", params={"filename": filename}, content=mutant)
        content_type = response.headers.get("content-type", "")
        _record(stats, f"POST {name}", response.status_code, content_type, response.content, mutant)

    with contextlib.suppress(fuzzing.TimeUp):
        one()


def http_session(redis_url: str, data_dir: Path, examples: int, budget_s: float, rng: int = 0) -> fuzzing.TargetStats:
    """Half the budget for schemathesis cases, half for mutated uploads, on a flushed Redis."""
    started = time.monotonic()
    redis = Redis.from_url(redis_url)
    redis.flushall()
    app = create_app(
        Settings(redis_url=redis_url, data_dir=data_dir, rate_limit_per_minute=10**9, cleanup_interval_s=3600)
    )
    key = keys.add(redis, "fuzz")
    stats = fuzzing.TargetStats("http")
    with fuzzing.strided_guard(), TestClient(app, raise_server_exceptions=False) as client:
        _schema_cases(app, key, stats, examples, started + budget_s / 2, rng)
        _uploads(client, key, stats, examples, started + budget_s, rng)
    stats.seconds = time.monotonic() - started
    return stats


def explore_http(redis_url: str, data_dir: Path, examples: int, budget_s: float, rng: int = 0) -> fuzzing.TargetStats:
    """`http_session` in a forked child: a crash or hang of the app becomes a recorded failure."""
    outcome = fuzzing.run_isolated(
        lambda: http_session(redis_url, data_dir, examples, budget_s, rng), budget_s + SESSION_SLACK_S, 4 * 2**30
    )
    if outcome.kind == "ok":
        outcome.value.note_bypasses(outcome.bypasses)
        return outcome.value
    stats = fuzzing.TargetStats("http")
    stats.record("session", b"", outcome if outcome.failed else fuzzing.Outcome("failure", outcome.signature))
    return stats
