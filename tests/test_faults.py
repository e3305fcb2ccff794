"""Faults: a client that disconnects mid-run, an exception inside a step, a process killed
while it writes a recording, idle sessions, the worker limit, the access token, the host
warning. Each leaves the server serving, the session in a clear state, any recording readable.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time

import httpx
import pytest

from app.server import BackgroundServer, encode_open, host_warning
from sg2loc.io.recording import read_recording

from viser_client import ViewerClient, wait_for
from conftest import tiny_learned_options

BODY = {"scene": "tiny", "preset": "ci", "length": 4, "overrides": {"refine.enabled": False}}


@pytest.fixture(scope="module")
def srv(tiny_root):  # noqa: F811
    with BackgroundServer(root=tiny_root, max_sessions=4, max_workers=1, idle_timeout_s=None, learned=tiny_learned_options()) as s:
        yield s


@pytest.fixture(scope="module")
def http(srv):
    with httpx.Client(base_url=srv.url, timeout=120) as c:
        yield c


def _no_sessions(http, timeout=30.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if http.get("/api/health").json()["sessions"] == 0:
            return True
        time.sleep(0.05)
    return False


def test_viewer_disconnects_mid_run(srv, http):
    """A tab that vanishes (TCP cut, no close handshake) while "Run to end" runs: its session
    stops and goes, the server keeps serving."""
    ex = srv.explorer

    async def go():
        c = ViewerClient(srv.url, "/viewer/o/" + encode_open({"scene": "tiny", "preset": "ci", "seed": 3}))
        await c.__aenter__()
        v = await wait_for(lambda: next(iter(list(ex.viewers.values())), None), 60)
        assert v is not None
        await c.click(v.controls.btn_all._impl.uuid)
        assert await wait_for(lambda: v.session.n_snapshots > 2, 60)  # it is running
        await c.abort()
        return v.session

    session = asyncio.run(go())
    assert _no_sessions(http, 60)
    assert session.closed
    session._worker.join(timeout=30)
    assert not session._worker.is_alive()  # the worker stopped; no thread left behind
    r = http.post("/api/sessions", json=BODY)  # and the server takes new work
    assert r.status_code == 201
    assert http.delete(f"/api/sessions/{r.json()['id']}").status_code == 200


def test_rest_client_disconnects_mid_step(srv, http):
    r = http.post("/api/sessions", json={**BODY, "preset": "teaching"})
    sid = r.json()["id"]
    with httpx.Client(base_url=srv.url, timeout=0.05) as impatient:
        with pytest.raises(httpx.TimeoutException):
            impatient.post(f"/api/sessions/{sid}/step", json={"unit": "all"})
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        st = http.get(f"/api/sessions/{sid}/state").json()
        if st["done"]:
            break
        time.sleep(0.1)
    assert st["done"] and st["last_error"] is None  # the step finished in the background, intact
    assert http.delete(f"/api/sessions/{sid}").status_code == 200


def test_exception_inside_a_step(srv, http):
    """An injected worker failure: 409 with one line, the session keeps its state and steps on."""
    sid = http.post("/api/sessions", json=BODY).json()["id"]
    s = srv.explorer.sessions.get(sid)
    before = http.get(f"/api/sessions/{sid}/state").json()
    real = s.loc.step

    def broken(state):
        raise RuntimeError("injected fault\nsecond line")

    s.loc.step = broken
    try:
        r = http.post(f"/api/sessions/{sid}/step", json={"unit": "frame"})
        assert r.status_code == 409
        detail = r.json()["detail"]
        assert "injected fault" in detail and "\n" not in detail
        st = http.get(f"/api/sessions/{sid}/state").json()
        assert st["last_error"] and "injected fault" in st["last_error"]
        assert st["snapshots"] == before["snapshots"] and st["next_phase"] == before["next_phase"]
        assert http.get("/api/health").json()["ok"]
    finally:
        s.loc.step = real
    r = http.post(f"/api/sessions/{sid}/step", json={"unit": "all"})
    assert r.status_code == 200 and r.json()["done"]
    assert http.delete(f"/api/sessions/{sid}").status_code == 200


def test_worker_limit_is_shared(tiny_root):  # noqa: F811
    """With max_workers=1, two sessions never run filter steps at the same time."""
    with BackgroundServer(root=tiny_root, max_sessions=3, max_workers=1, idle_timeout_s=None, learned=tiny_learned_options()) as srv:
        ex = srv.explorer
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            ids = [c.post("/api/sessions", json={**BODY, "seed": k}).json()["id"] for k in range(2)]
            running, peak, lock = [0], [0], threading.Lock()
            for sid in ids:
                s = ex.sessions.get(sid)
                real = s.loc.step

                def counted(state, real=real):
                    with lock:
                        running[0] += 1
                        peak[0] = max(peak[0], running[0])
                    try:
                        time.sleep(0.01)
                        return real(state)
                    finally:
                        with lock:
                            running[0] -= 1

                s.loc.step = counted
            ths = [threading.Thread(target=c.post, args=(f"/api/sessions/{sid}/step",), kwargs={"json": {"unit": "round"}})
                   for sid in ids]
            [t.start() for t in ths]
            [t.join() for t in ths]
            assert peak[0] == 1
            assert all(c.get(f"/api/sessions/{sid}/state").json()["frame"] == 3 for sid in ids)


def test_idle_sessions_are_evicted(tiny_root):  # noqa: F811
    with BackgroundServer(root=tiny_root, max_sessions=2, idle_timeout_s=0.6, learned=tiny_learned_options()) as srv:
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            a = c.post("/api/sessions", json=BODY).json()["id"]
            b = c.post("/api/sessions", json=BODY).json()["id"]
            for _ in range(6):  # b is kept busy with requests; a is left alone
                time.sleep(0.25)
                assert c.get(f"/api/sessions/{b}/state").status_code == 200
            assert c.get(f"/api/sessions/{a}/state").status_code == 404
            assert c.post("/api/sessions", json=BODY).status_code == 201  # the cap is free again
            assert srv.explorer.sessions.evicted >= 1


def test_cap_evicts_idle_before_refusing(tiny_root):  # noqa: F811
    with BackgroundServer(root=tiny_root, max_sessions=1, idle_timeout_s=3600, learned=tiny_learned_options()) as srv:
        mgr = srv.explorer.sessions
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            a = c.post("/api/sessions", json=BODY).json()["id"]
            assert c.post("/api/sessions", json=BODY).status_code == 429
            mgr.get(a).last_active -= 7200  # as if idle for two hours
            r = c.post("/api/sessions", json=BODY)
            assert r.status_code == 201 and c.get(f"/api/sessions/{a}/state").status_code == 404


def test_token(tiny_root):  # noqa: F811
    tok = "s3cret-token-123"
    with BackgroundServer(root=tiny_root, token=tok, learned=tiny_learned_options()) as srv:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            assert c.get("/api/health").status_code == 200  # liveness stays open
            for path in ("/", "/api/scenes", "/viewer/", "/docs", "/openapi.json"):
                r = c.get(path)
                assert r.status_code == 401 and "access token" in r.json()["detail"], path
            assert c.get("/api/scenes", headers={"Authorization": "Bearer wrong"}).status_code == 401
            assert c.get("/api/scenes", headers={"Authorization": f"Bearer {tok}"}).status_code == 200
            r = c.get("/viewer/", params={"token": tok})
            assert r.status_code == 200 and "sg2loc_token" in r.headers.get("set-cookie", "")
            assert c.get("/api/scenes").status_code == 200  # the cookie now carries it

        import viser
        import websockets

        async def ws(headers):
            url = srv.url.replace("http", "ws") + "/viewer"
            async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"],
                                          additional_headers=headers) as w:
                return await asyncio.wait_for(w.recv(), 10)

        with pytest.raises(websockets.exceptions.InvalidStatus):
            asyncio.run(ws({}))
        assert isinstance(asyncio.run(ws({"Cookie": f"sg2loc_token={tok}"})), bytes)


def test_host_warning():
    assert host_warning("127.0.0.1") is None and host_warning("localhost") is None
    w = host_warning("0.0.0.0")
    assert "warning: listening on 0.0.0.0" in w and "--token" in w and "deployment.md" in w


def test_serve_refuses_short_token(tiny_root, capsys):  # noqa: F811
    from app.server import serve

    assert serve(root=str(tiny_root), token="short") == 2
    assert "at least 8 characters" in capsys.readouterr().err


def test_killed_while_recording_leaves_a_readable_file(tiny_root, tmp_path):  # noqa: F811
    """A process killed (SIGKILL) at any moment while `localize --record` runs or writes:
    the recording is the previous complete one, never a truncated zip."""
    rec = tmp_path / "run.sg2rec"
    args = [sys.executable, "-m", "sg2loc.cli", "--root", str(tiny_root), "localize", "--scene", "tiny",
            "--preset", "ci", "--length", "6", "--record", str(rec), "--encoder", "simulated"]
    p = subprocess.run(args + ["--set", "refine.enabled=false"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    snaps, meta = read_recording(rec)
    good = rec.read_bytes()
    env = {**os.environ}
    for delay in (0.5, 1.5, 3.0, 4.5):
        q = subprocess.Popen(args + ["--seed", "5"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        time.sleep(delay)
        q.send_signal(signal.SIGKILL)
        q.wait(timeout=30)
        data = rec.read_bytes()
        again, _ = read_recording(rec)  # readable whatever the moment of the kill
        assert data == good or again[-1].phase == "done"
    for leftover in tmp_path.glob(".sg2loc-tmp-*"):  # a SIGKILL cannot clean up; the next run may
        leftover.unlink()
