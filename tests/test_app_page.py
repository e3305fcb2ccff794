"""The explorer page's server side without a browser (issue 36): its REST routes and event
stream (app/page.py), the page's link keys, and the viewer fixes that came with it (scene graph
off by default, a fitted overview, distinct colours, a count on a collapsed cloud, lessons only
from a lesson link, no estimate after a global re-initialisation)."""

from __future__ import annotations

import json
import threading
from types import SimpleNamespace as NS

import httpx
import numpy as np
import pytest

from app.page import estimate_at, series_rows, verdict
from app.server import BackgroundServer, decode_open, encode_open
from conftest import PANEL_SPEC, tiny_learned_options, viewed, wait_for


def snaps(*phases, box=None):
    return [NS(phase=p, box=(box if p == "reinit" else None), step=i, round=0, n_rounds=2, frame=max(i - 1, 0),
               n_particles=100, ess=50.0, entropy=2.0, pos_error=1.0 + i, rot_error=10.0) for i, p in enumerate(phases)]


# ---- pure helpers -------------------------------------------------------------------------------
def test_no_estimate_before_the_first_update_after_an_init_or_a_global_reinit():
    s = snaps("init", "update", "resample", "predict", "update", "reinit", "predict", "update")
    assert [estimate_at(s, j) for j in range(len(s))] == [False, True, True, True, True, False, False, True]
    rows = series_rows(s, 10)
    assert [r["estimate"] for r in rows] == [False, True, True, True, True, False, False, True]
    assert rows[5]["pos"] is None and rows[7]["pos"] == 8.0 and rows[0]["i"] == 10
    # a round's re-initialisation (it has a search box) keeps the estimate
    s2 = snaps("init", "update", "reinit", "predict", box=(np.zeros(3), 1.0))
    assert [estimate_at(s2, j) for j in range(4)] == [False, True, True, True]


def test_the_final_line_says_found_or_failed():
    assert verdict(None, series_rows(snaps("init", "update"), 0)) is None  # still running
    done = series_rows(snaps("init", "update", "done"), 0)
    done[-1].update(pos=0.04, rot=0.3)
    v = verdict(None, done)
    assert v["found"] and v["text"].startswith("found: final pose 0.04 m / 0.3° from GT (within 0.25 m / 10°)")
    done[-1].update(pos=3.5, rot=179.0)
    assert verdict(None, done)["text"].startswith("failed: final pose 3.50 m")


def test_the_viewer_link_carries_the_page_and_the_lesson():
    tok = encode_open({"scene": "office", "page": "0123456789abcdef", "lesson": "depletion"})
    assert decode_open(tok) == {"scene": "office", "page": "0123456789abcdef", "lesson": "depletion"}
    with pytest.raises(ValueError, match="page must be 8-32 lowercase hex digits"):
        decode_open(encode_open({"page": "../../etc"}))


# ---- the viewer's fixes ---------------------------------------------------------------------
def test_page_mode_viewer_sends_no_images_reports_draws_and_toggles_the_graph(viser_server, tiny_sample_root):
    from app.session import SessionSpec
    from app.viewer import Viewer

    shown = []
    with viewed(viser_server, tiny_sample_root, SessionSpec(**PANEL_SPEC)) as (s, v0):
        assert not v0.show_graph.value and not any(n.visible for n in v0.map.nodes)  # off by default
        assert not v0.map.edges.visible and not any(lb.visible for lb in v0.map.labels)
        v = Viewer(viser_server, s, client=None, page_mode=True, on_shown=shown.append)
        try:
            assert not v.images.enabled and not v.images.query.visible
            s.step("frame").result(timeout=120)
            wait_for(lambda: shown and shown[-1]["index"] == s.n_snapshots - 1, 30, "the shown event")
            assert shown[-1] == {"type": "shown", "index": s.n_snapshots - 1, "n": s.n_snapshots, "live": True}
            assert not v.images.query.visible  # nothing sent to viser's image panel
            v.show_index(0)
            assert shown[-1]["index"] == 0 and shown[-1]["live"] is False
            v.set_graph(True)
            assert v.show_graph.value and all(n.visible for n in v.map.nodes) and v.map.edges.visible
            v.set_graph(False)
            assert not any(n.visible for n in v.map.nodes)
        finally:
            v.close()


def test_the_overview_looks_at_the_room_centre_and_the_colours_differ(viser_server, tiny_sample_root):
    from app.session import SessionSpec
    from app.viewer.cameras import INSPECT_COLOR
    from app.viewer.scene import RELATION_COLORS

    with viewed(viser_server, tiny_sample_root, SessionSpec(**PANEL_SPEC)) as (s, v):
        eye, target = v.map.home_view()
        g = s.graph
        c = (np.array([*g.bounds_min[:2]]) + np.asarray(g.bounds_max[:2])) / 2
        assert np.allclose(target[:2], c)  # not shifted sideways for a floating panel any more
        ext = np.asarray(g.bounds_max) - np.array([*g.bounds_min[:2], g.floor_z])
        r = 0.5 * np.linalg.norm(ext)
        d = np.linalg.norm(eye - target)
        assert d * np.sin(np.deg2rad(33)) >= r - 1e-6  # the room's bounding sphere fits a 66° cone
        pos, look = v.map.top_view(0.9, 1.6)
        assert np.allclose(look[:2], c)
    assert INSPECT_COLOR != RELATION_COLORS["same class"]
    diff = np.abs(np.array(INSPECT_COLOR, float) - np.array(RELATION_COLORS["same class"], float)).sum()
    assert diff > 150


def test_a_collapsed_cloud_gets_a_count():
    from app.viewer.particles import collapsed_count

    rng = np.random.default_rng(0)
    blob = np.concatenate([np.full((1, 3), 1.0), 1.0 + 0.05 * rng.standard_normal((299, 3))]).astype(np.float32)
    pos, text = collapsed_count(blob, 2500)
    assert text == "2500 of 2500 particles within 30 cm" and pos[2] > blob[0, 2]
    spread = rng.uniform(0, 5, (300, 3)).astype(np.float32)
    assert collapsed_count(spread, 300) is None


def test_a_lesson_starts_only_from_its_lesson_link(viser_server, tiny_sample_root):
    from app.viewer.teaching import LESSONS

    ls = LESSONS[0]
    calls = []

    class Fake:  # a viewer whose session sits at the lesson's exact window
        session = NS(spec=NS(scene=ls.scene, sequence=ls.sequence, start=ls.start, length=ls.length,
                             preset="teaching", overrides={}), replayed=None, n_snapshots=1)

    from app.viewer.features import TeachingView

    t = TeachingView.__new__(TeachingView)
    t.viewer = Fake()
    t.lesson = NS(value=None)
    t.start_lesson = calls.append
    assert t.autostart(None) is False and calls == []  # a scene card's link: no lesson
    assert t.autostart("ambiguity" if ls.key != "ambiguity" else "symmetry") is False
    assert t.autostart(ls.key) is True and calls == [ls.title]


def test_no_estimate_is_drawn_after_a_global_reinit(viser_server, tiny_sample_root):
    from app.session import SessionSpec

    with viewed(viser_server, tiny_sample_root, SessionSpec(**PANEL_SPEC)) as (s, v):
        s.step("frame").result(timeout=120)
        wait_for(lambda: v.cameras.mle_frustum.visible, 30, "the estimate after the first update")
        s.reinit_global().result(timeout=60)
        wait_for(lambda: s.latest().phase == "reinit" and v._shown[1] is s.latest(), 30, "the reinit drawn")
        assert not v.cameras.mle_frustum.visible
        assert "no estimate before the first update" in v.status.content
        s.step("frame").result(timeout=120)
        wait_for(lambda: v.cameras.mle_frustum.visible, 30, "the estimate after the next update")


# ---- REST and the event stream ----------------------------------------------------------------
@pytest.fixture(scope="module")
def srv(tiny_root):
    with BackgroundServer(root=tiny_root, learned=tiny_learned_options()) as s:
        yield s


@pytest.fixture(scope="module")
def api(srv):
    with httpx.Client(base_url=srv.url, timeout=60) as c:
        yield c


def test_the_page_routes_answer_and_bad_input_gets_one_line(srv, api):
    r = api.get("/explore/")
    assert r.status_code == 200 and 'data-role="view3d"' in r.text and "/static/explorer.js" in r.text
    assert api.get("/static/vendor/uplot/uPlot.esm.js").status_code == 200
    assert "MIT" in api.get("/static/vendor/uplot/LICENSE").text
    assert api.get("/explore", follow_redirects=False).status_code == 307
    r = api.get("/api/pages/0123456789abcdef")
    assert r.status_code == 200 and r.json()["session"] is None and r.json()["waiting"]
    for path, code in (("/api/pages/NOT-HEX", 400), ("/api/sessions/nope/series", 404),
                       ("/api/sessions/nope/events", 404), ("/api/sessions/nope/patches", 404)):
        r = api.get(path)
        assert r.status_code == code and list(r.json()) == ["detail"] and "\n" not in r.json()["detail"], (path, r.text)
    sid = api.post("/api/sessions", json={"scene": "tiny", "preset": "ci", "length": 4}).json()["id"]
    try:
        r = api.post(f"/api/sessions/{sid}/view", json={"index": 0})
        assert r.status_code == 409 and "no 3D view" in r.json()["detail"]
        r = api.post(f"/api/sessions/{sid}/view", json={"panel": "sideways"})
        assert r.status_code == 422 and "\n" not in r.json()["detail"]
        r = api.get(f"/api/sessions/{sid}/patches?k=99")
        assert r.status_code == 404 and "\n" not in r.json()["detail"]
        api.post(f"/api/sessions/{sid}/step", json={"unit": "frame"})
        d = api.get(f"/api/sessions/{sid}/series").json()
        assert d["encoder"] == "learned (from pixels)" and d["preset"] == "ci" and not d["oracle"]
        assert [r["phase"] for r in d["rows"]][:2] == ["init", "update"] and d["rows"][0]["pos"] is None
        assert d["rows"][1]["pos"] is not None and d["verdict"] is None and d["b"] is None
        p = api.get(f"/api/sessions/{sid}/patches?k=1").json()
        cols, rows = p["grid"]
        assert len(p["predicted"]) == cols * rows and len(p["top3"]) == cols * rows
        named = [i for i in p["predicted"] if i > 0]
        assert named and all(str(i) in p["names"] for i in named)
        k = next(j for j, i in enumerate(p["predicted"]) if i > 0)
        assert p["top3"][k] and p["top3"][k][0][1] >= p["top3"][k][-1][1]
        assert api.get("/api/health").status_code == 200  # still serving
    finally:
        api.delete(f"/api/sessions/{sid}")


def test_the_event_stream_follows_steps_from_the_rest_api(srv, api):
    sid = api.post("/api/sessions", json={"scene": "tiny", "preset": "ci", "length": 4}).json()["id"]
    got: list[dict] = []
    ready = threading.Event()

    def read():
        with httpx.Client(base_url=srv.url, timeout=30) as c, c.stream("GET", f"/api/sessions/{sid}/events") as r:
            assert r.headers["content-type"].startswith("text/event-stream")
            for line in r.iter_lines():
                if line.startswith("data: "):
                    got.append(json.loads(line[6:]))
                    ready.set()
                    if any(e["type"] == "snapshot" for e in got):
                        return

    t = threading.Thread(target=read, daemon=True)
    t.start()
    try:
        assert ready.wait(30) and got[0] == {"type": "hello", "session": sid}
        api.post(f"/api/sessions/{sid}/step", json={"unit": "phase"})
        t.join(30)
        assert any(e["type"] == "snapshot" and e["n"] >= 2 for e in got), got
    finally:
        api.delete(f"/api/sessions/{sid}")
