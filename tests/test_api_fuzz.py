"""Fuzz the whole OpenAPI with schemathesis (bounded): no request may get a server error.

Every operation of ``/openapi.json`` gets property-based requests generated from its schema
(valid and invalid bodies, path and query values). Half of the requests that name a session
are pointed at a live session, and half of the session-creation bodies at the real scene, so
the fuzz reaches the filter and not only the 404/422 paths. Every answer must be < 500, and
every error must be a JSON ``{"detail": "<one line>"}``.
"""

from __future__ import annotations

import json

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from app.server import BackgroundServer
from conftest import tiny_learned_options


EXAMPLES = 12  #: per operation; about 25 operations -> ~300 requests, well under a minute


@pytest.fixture(scope="module")
def srv(tiny_root):  # noqa: F811
    with BackgroundServer(root=tiny_root, max_sessions=3, idle_timeout_s=None, learned=tiny_learned_options()) as s:
        yield s


def _operations(url: str):
    schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
    ops = []
    for result in schema.get_all_operations():
        ops.append(result.ok())
    return ops


def test_openapi_fuzz_has_no_server_errors(srv):
    ops = _operations(srv.url)
    labels = sorted(op.label for op in ops)
    assert len(ops) >= 14 and "POST /api/sessions" in labels and "POST /api/sessions/{sid}/step" in labels, labels
    http = httpx.Client(base_url=srv.url, timeout=120)
    live: dict[str, str] = {}

    def live_sid() -> str:
        sid = live.get("id")
        if sid is None or http.get(f"/api/sessions/{sid}/state").status_code != 200:
            for s in http.get("/api/sessions").json():  # free the cap from fuzz-created sessions
                http.delete(f"/api/sessions/{s['id']}")
            r = http.post("/api/sessions", json={"scene": "tiny", "preset": "ci", "length": 3,
                                                 "overrides": {"refine.enabled": False}})
            assert r.status_code == 201, r.text
            sid = live["id"] = r.json()["id"]
        return sid

    failures: list[str] = []
    counts = {"requests": 0, "2xx": 0, "4xx": 0}

    for op in ops:
        @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                  phases=[Phase.explicit, Phase.generate],
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy(), aim=st.booleans())
        def run(case, aim):
            if aim and case.path_parameters and "sid" in case.path_parameters:
                case.path_parameters["sid"] = live_sid()
            if aim and op.label == "POST /api/sessions" and isinstance(case.body, dict):
                case.body["scene"] = "tiny"
                case.body["length"] = min(int(case.body.get("length") or 3), 3) if isinstance(
                    case.body.get("length"), int) else 3
                case.body.pop("sequence", None)
                case.body.pop("start", None)
            r = case.call(base_url=srv.url, timeout=120)
            counts["requests"] += 1
            if r.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path} {r.status_code}: {r.text[:300]} "
                                f"body={json.dumps(case.body, default=str)[:300]}")
            elif r.status_code >= 400:
                counts["4xx"] += 1
                detail = r.json().get("detail")
                if not isinstance(detail, str) or "\n" in detail:
                    failures.append(f"{case.method} {case.formatted_path} {r.status_code}: not one line: {r.text[:200]}")
            else:
                counts["2xx"] += 1

        run()
        assert http.get("/api/health").json()["ok"]  # still serving after each operation
    http.close()
    print(f"fuzz: {counts}")
    assert not failures, "\n".join(failures[:10])
    assert counts["2xx"] > 20 and counts["4xx"] > 20, counts  # it reached both the happy and the error paths
