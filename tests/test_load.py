"""Load test (bounded, loopback only): 8 viewer websocket clients stepping their sessions by
clicking Step/Reset over viser's protocol, plus REST clients creating, stepping and deleting
sessions, for 60 s (``SG2LOC_LOAD_SECONDS`` changes it). The health endpoint is polled all
along: it must always answer. No session may be lost or corrupted (viewer histories stay
contiguous, REST answers consistent, a fixed-seed run under load equals the same run alone),
and the process's memory must come back to its baseline once every session has ended.

The figures (requests, health p50/p95, sessions, memory) are printed and written to
``test-artifacts/load.json``.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest

from app.server import BackgroundServer, encode_open

from viser_client import ViewerClient, wait_for
from conftest import tiny_learned_options

pytestmark = pytest.mark.load

SECONDS = float(os.environ.get("SG2LOC_LOAD_SECONDS", "60"))
VIEWERS = 8
REST_CLIENTS = 3
REST_BODY = {"scene": "tiny", "preset": "ci", "length": 3, "overrides": {"refine.enabled": False}}
PROBE = {"scene": "tiny", "preset": "ci", "length": 4, "seed": 7, "overrides": {"refine.enabled": False}}


def _rss() -> int:
    gc.collect()
    try:  # glibc keeps freed arenas; give them back before measuring (what the OS would see)
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    return psutil.Process().memory_info().rss


def _percentile(xs, q):
    return float(np.percentile(np.asarray(xs, float), q)) if xs else float("nan")


def _probe_run(http: httpx.Client) -> list:
    """A fixed-seed run to the end through REST: its final MLE pose."""
    r = http.post("/api/sessions", json=PROBE)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    st = http.post(f"/api/sessions/{sid}/step", json={"unit": "all"}).json()
    assert http.delete(f"/api/sessions/{sid}").status_code == 200
    assert st["done"], st
    return st["mle_pose"]


def test_load_viewers_and_rest(tiny_root, tmp_path, caplog):  # noqa: F811
    # Headroom over the 8 viewer + 3 REST + 1 probe sessions, so that the cap is never what turns
    # a viewer away here (the cap itself is tested in test_faults.py). This test found that
    # viewers built at the same time could fail in ast.parse (CPython 3.11 is not thread-safe
    # there: config.field_docs now parses once, under a lock); its failure message carries the
    # server's logged exceptions for that reason.
    with BackgroundServer(root=tiny_root, max_sessions=VIEWERS + 2 * REST_CLIENTS + 4, max_workers=2,
                          idle_timeout_s=120, learned=tiny_learned_options()) as srv:
        ex = srv.explorer
        http = httpx.Client(base_url=srv.url, timeout=120)
        reference_pose = _probe_run(http)  # also warms caches (scene, caster, encoder) before the baseline

        def run_load(seconds: float):
            stats = {"health": [], "health_fail": 0, "rest_created": 0, "rest_deleted": 0, "rest_requests": 0,
                     "rest_errors": [], "viewer_clicks": 0, "viewer_resets": 0, "probe_runs": 0,
                     "viewer_steps_seen": 0}
            peak = [psutil.Process().memory_info().rss]
            stop = threading.Event()

            def health_poller():
                with httpx.Client(base_url=srv.url, timeout=10) as c:
                    while not stop.is_set():
                        t0 = time.perf_counter()
                        try:
                            ok = c.get("/api/health").status_code == 200
                        except httpx.HTTPError:
                            ok = False
                        stats["health"].append(time.perf_counter() - t0) if ok else None
                        stats["health_fail"] += 0 if ok else 1
                        peak[0] = max(peak[0], psutil.Process().memory_info().rss)
                        stop.wait(0.2)

            def rest_client(k: int):
                with httpx.Client(base_url=srv.url, timeout=120) as c:
                    n = 0
                    while not stop.is_set():
                        n += 1
                        if k == 0 and n % 3 == 0:  # a fixed-seed run under load must equal the one alone
                            pose = _probe_run(c)
                            stats["rest_requests"] += 3
                            stats["probe_runs"] += 1
                            if not np.allclose(pose, reference_pose, atol=0, rtol=0):
                                stats["rest_errors"].append(f"probe run differs under load: {pose} vs {reference_pose}")
                            continue
                        r = c.post("/api/sessions", json={**REST_BODY, "seed": 1000 * k + n})
                        stats["rest_requests"] += 1
                        if r.status_code != 201:
                            stats["rest_errors"].append(f"create {r.status_code} {r.text[:200]}")
                            continue
                        stats["rest_created"] += 1
                        sid = r.json()["id"]
                        prev, offset = 1, None
                        for unit in ("phase", "phase", "frame", "phase"):
                            r = c.post(f"/api/sessions/{sid}/step", json={"unit": unit})
                            stats["rest_requests"] += 1
                            st = r.json()
                            offset = st.get("step", 0) - st.get("snapshots", 0) if offset is None else offset
                            if (r.status_code != 200 or st["snapshots"] <= prev or st["seed"] != 1000 * k + n
                                    or st["step"] - st["snapshots"] != offset):  # one snapshot per step, this session's
                                stats["rest_errors"].append(f"step {unit}: {r.status_code} {str(st)[:300]}")
                            prev = st.get("snapshots", prev)
                        for path in (f"/api/sessions/{sid}/state", f"/api/sessions/{sid}/snapshots/-1",
                                     f"/api/sessions/{sid}/images/query.png"):
                            r = c.get(path)
                            stats["rest_requests"] += 1
                            if r.status_code != 200:
                                stats["rest_errors"].append(f"GET {path}: {r.status_code} {r.text[:200]}")
                        r = c.delete(f"/api/sessions/{sid}")
                        stats["rest_requests"] += 1
                        if r.status_code == 200:
                            stats["rest_deleted"] += 1
                        else:
                            stats["rest_errors"].append(f"delete {r.status_code} {r.text[:200]}")

            async def viewers_run():
                clients = [ViewerClient(srv.url, "/viewer/o/" + encode_open(
                    {"scene": "tiny", "preset": "ci", "length": 3, "seed": 500 + i})) for i in range(VIEWERS)]
                await asyncio.gather(*(c.__aenter__() for c in clients))
                by_seed = await wait_for(lambda: (lambda m: m if len(m) == VIEWERS else None)(
                    {v.session.seed: v for v in list(ex.viewers.values())}), 120)
                assert by_seed, (f"only {len(ex.viewers)} of {VIEWERS} viewers connected; sessions: "
                                 f"{[(x.kind, x.seed) for x in ex.sessions.list()]}, viser clients: "
                                 f"{len(ex.viser.get_clients())}; server errors: "
                                 f"{[r.getMessage() + ' ' + repr(r.exc_info[1]) for r in caplog.records if r.levelname == 'ERROR' and r.exc_info]}")
                views = [by_seed[500 + i] for i in range(VIEWERS)]
                sessions = [v.session for v in views]
                t_end = time.monotonic() + seconds

                async def drive(i: int):
                    c, v = clients[i], views[i]
                    seen = None
                    while time.monotonic() < t_end:
                        last = v.session.latest()
                        if last is not None and (last.step, id(last)) != seen:
                            seen = (last.step, id(last))
                            stats["viewer_steps_seen"] += 1
                        if last is not None and last.done:
                            await c.click(v.controls.btn_reset._impl.uuid)
                            stats["viewer_resets"] += 1
                        else:
                            await c.click(v.controls.btn_step._impl.uuid)
                            stats["viewer_clicks"] += 1
                        await asyncio.sleep(0.25)

                await asyncio.gather(*(drive(i) for i in range(VIEWERS)))
                # Not lost: every viewer session is still open, listed, and its history contiguous.
                listed = {s["id"] for s in http.get("/api/sessions").json() if s["kind"] == "viewer"}
                integrity = []
                for s in sessions:
                    await wait_for(lambda s=s: not s.busy and s._queue.empty(), 120)
                    hist = s.snapshots()
                    steps = [h.step for h in hist]
                    contiguous = all(b == a + 1 for a, b in zip(steps, steps[1:]))
                    integrity.append((s.id in listed, not s.closed, contiguous, s.last_error))
                mid = {"viewer_frames": sum(c.frames for c in clients), "viewer_bytes": sum(c.bytes for c in clients)}
                await asyncio.gather(*(c.close() for c in clients))
                return integrity, mid

            threads = [threading.Thread(target=health_poller, daemon=True)]
            threads += [threading.Thread(target=rest_client, args=(k,), daemon=True) for k in range(REST_CLIENTS)]
            t0 = time.monotonic()
            for t in threads:
                t.start()
            integrity, mid = asyncio.run(viewers_run())
            stop.set()
            for t in threads:
                t.join(timeout=180)
            wall = time.monotonic() - t0
            return stats, peak[0], integrity, mid, wall

        # Warm-up: a short burst of the same load. The first concurrent burst grows the heap once
        # (per-thread malloc arenas, viser's and the server's thread pools) and it stays flat
        # after; the baseline is taken after it, so "back to baseline" means "nothing kept".
        run_load(5.0)
        assert asyncio.run(wait_for(lambda: len(ex.sessions) == 0, 60))
        mem_before = _rss()
        stats, peak_rss, integrity, mid, wall = run_load(SECONDS)
        assert asyncio.run(wait_for(lambda: len(ex.sessions) == 0, 60)), [s.id for s in ex.sessions.list()]
        time.sleep(1.0)
        mem_after = _rss()
        health = http.get("/api/health").json()
        http.close()

    h = stats["health"]
    figures = {
        "seconds": round(wall, 1), "viewers": VIEWERS, "rest_clients": REST_CLIENTS,
        "health_requests": len(h), "health_failures": stats["health_fail"],
        "health_p50_ms": round(_percentile(h, 50) * 1e3, 1), "health_p95_ms": round(_percentile(h, 95) * 1e3, 1),
        "health_max_ms": round(max(h) * 1e3, 1) if h else None,
        "rest_requests": stats["rest_requests"], "rest_sessions_created": stats["rest_created"],
        "rest_sessions_deleted": stats["rest_deleted"], "probe_runs_identical": stats["probe_runs"],
        "viewer_step_clicks": stats["viewer_clicks"], "viewer_resets": stats["viewer_resets"],
        "viewer_steps_seen": stats["viewer_steps_seen"], **mid,
        "rss_before_mb": round(mem_before / 2 ** 20, 1), "rss_peak_mb": round(peak_rss / 2 ** 20, 1),
        "rss_after_mb": round(mem_after / 2 ** 20, 1),
    }
    print("load figures:", json.dumps(figures))
    out = Path(__file__).resolve().parents[1] / "test-artifacts"
    out.mkdir(exist_ok=True)
    (out / "load.json").write_text(json.dumps(figures, indent=1) + "\n")

    assert stats["health_fail"] == 0 and len(h) > SECONDS  # always answered, all along
    assert not stats["rest_errors"], stats["rest_errors"][:5]
    assert stats["rest_created"] == stats["rest_deleted"] > 0 and stats["probe_runs"] >= 1
    assert all(a and b and c and e is None for a, b, c, e in integrity), integrity
    assert stats["viewer_clicks"] > VIEWERS * 10 and stats["viewer_steps_seen"] > VIEWERS * 10
    assert stats["viewer_resets"] >= VIEWERS  # every viewer ran at least one window to the end
    assert health["sessions"] == 0
    # Memory comes back to the baseline once every session has ended (10 %, at least 32 MB, of slack).
    assert mem_after <= mem_before + max(32 * 2 ** 20, 0.10 * mem_before), figures
