"""The REST API with httpx against the running app (uvicorn on a free loopback port)."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest

from app.server import BackgroundServer, decode_open, encode_open, serve
from conftest import tiny_learned_options


@pytest.fixture(scope="module")
def srv(tiny_root):  # noqa: F811
    with BackgroundServer(root=tiny_root, max_sessions=3, learned=tiny_learned_options()) as s:
        yield s


@pytest.fixture(scope="module")
def http(srv):
    with httpx.Client(base_url=srv.url, timeout=60) as c:
        yield c


@pytest.fixture
def sid(http):
    r = http.post("/api/sessions", json={"scene": "tiny", "preset": "ci", "overrides": {"refine.enabled": False}})
    assert r.status_code == 201, r.text
    i = r.json()["id"]
    yield i
    http.delete(f"/api/sessions/{i}")


def test_a_new_session_defaults_to_the_learned_encoder_and_the_default_preset(http):
    from sg2loc.core.config import DEFAULT_PRESET

    r = http.post("/api/sessions", json={"scene": "tiny"})
    assert r.status_code == 201 and r.json()["status"] == "idle", r.text  # the encoder is in the cache
    st = http.get(f"/api/sessions/{r.json()['id']}/state").json()
    assert st["preset"] == DEFAULT_PRESET and st["encoder"] == st["encoder_wanted"] == "learned"
    assert st["snapshots"] == 1 and st["snapshot_encoder"]["title"] == "learned (from pixels)"
    snap = http.get(f"/api/sessions/{r.json()['id']}/snapshots/0").json()
    assert snap["phase"] == "init" and snap["encoder"]["kind"] == "learned"
    http.delete(f"/api/sessions/{r.json()['id']}")


def test_scenes(http):
    r = http.get("/api/scenes")
    assert r.status_code == 200
    (tiny,) = r.json()
    assert tiny["name"] == "tiny" and tiny["map_scene"] == "tiny" and tiny["objects"] == 9
    assert tiny["sequences"] == [{"name": "walk", "frames": 6}]
    d = http.get("/api/scenes/tiny").json()
    assert {o["label"] for o in d["object_list"]} >= {"table", "chair", "cabinet"} and d["edges"] > 0
    png = http.get(tiny["thumbnail"])
    assert png.status_code == 200 and png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"


def test_session_lifecycle(http, sid):
    st = http.get(f"/api/sessions/{sid}/state").json()
    assert st["phase"] == "init" and st["snapshots"] == 1 and st["next_phase"] == "update"
    assert np.asarray(st["gt_pose"]).shape == (4, 4) and st["kind"] == "api" and st["n_particles"] > 0
    steps = {}
    for unit in ("phase", "frame", "round", "all"):
        r = http.post(f"/api/sessions/{sid}/step", json={"unit": unit})
        assert r.status_code == 200, r.text
        steps[unit] = r.json()
    assert steps["phase"]["phase"] == "update" and steps["phase"]["frame"] == 0
    assert steps["frame"]["frame"] == 1
    assert steps["round"]["frame"] == 5 and steps["round"]["next_phase"] == "reinit"
    done = steps["all"]
    assert done["done"] and done["phase"] == "done" and done["pos_error"] is not None
    assert http.post(f"/api/sessions/{sid}/step").json()["step"] == done["step"]  # default unit; stays done
    snap = http.get(f"/api/sessions/{sid}/snapshots/1", params={"particles": 5}).json()
    assert snap["index"] == 1 and snap["phase"] == "update" and snap["particles"]["shown"] == 5
    assert len(snap["particles"]["xyz"]) == 5 and np.asarray(snap["predicted_labels"]).shape == (9, 16)
    last = http.get(f"/api/sessions/{sid}/snapshots/-1").json()
    assert last["phase"] == "done" and last["index"] == done["snapshots"] - 1
    for kind in ("query", "depth", "predicted_labels", "rendered_labels_mle", "rendered_labels_gt"):
        r = http.get(f"/api/sessions/{sid}/images/{kind}.png")
        assert r.status_code == 200 and r.content[:4] == b"\x89PNG", kind
    assert http.get(f"/api/sessions/{sid}/images/query.png", params={"k": 0}).status_code == 200
    listed = [s["id"] for s in http.get("/api/sessions").json()]
    assert sid in listed


def test_config_endpoint_logs_changes(http, sid):
    r = http.post(f"/api/sessions/{sid}/config", json={"overrides": {"observation.sigma": 0.33},
                                                      "encoder": {"accuracy": 0.4}})
    assert r.status_code == 200, r.text
    c = r.json()
    assert c["config"]["observation.sigma"] == 0.33 and c["encoder"]["accuracy"] == 0.4
    assert c["overrides"]["observation.sigma"] == 0.33
    e = c["log"][-1]
    assert e["event"] == "config" and e["changes"]["observation.sigma"] == [0.2, 0.33]
    assert e["encoder"]["accuracy"] == [0.6, 0.4]
    s = http.post(f"/api/sessions/{sid}/step").json()
    assert s["phase"] == "update"
    assert http.get(f"/api/sessions/{sid}/config").json()["preset"] == "ci"


def test_config_with_a_stride_larger_than_the_image_is_refused_unchanged(http, sid):
    """Refused when given (400, one line), not at the next update; the session keeps its
    parameters and steps on."""
    before = http.get(f"/api/sessions/{sid}/config").json()["config"]
    r = http.post(f"/api/sessions/{sid}/config", json={"overrides": {"rounds.strides": [20, 1000]}})
    assert r.status_code == 400 and "stride 1000 is larger than the" in r.json()["detail"]
    assert "\n" not in r.json()["detail"]
    assert http.get(f"/api/sessions/{sid}/config").json()["config"] == before
    assert http.post(f"/api/sessions/{sid}/step").json()["phase"] in ("init", "update")


@pytest.mark.parametrize("route,body", [("fork", {"index": 0}), ("compare", {})])
def test_fork_and_compare_with_a_stride_larger_than_the_image_are_refused(http, sid, route, body):
    """The same check as a config change: refused when asked (400, one line), no new branch."""
    http.post(f"/api/sessions/{sid}/step")
    n = len(http.get(f"/api/sessions/{sid}/branches").json())
    r = http.post(f"/api/sessions/{sid}/{route}", json={**body, "overrides": {"rounds.strides": [20, 1000]}})
    assert r.status_code == 400 and "stride 1000 is larger than the" in r.json()["detail"]
    assert "\n" not in r.json()["detail"]
    assert len(http.get(f"/api/sessions/{sid}/branches").json()) == n


def test_create_with_everything(http):
    r = http.post("/api/sessions", json={"scene": "tiny", "sequence": "walk", "start": 2, "length": 3,
                                         "preset": "teaching", "overrides": {"rounds.strides": "20"},
                                         "seed": 3, "encoder": {"accuracy": 0.9}})
    assert r.status_code == 201, r.text
    i = r.json()["id"]
    st = http.get(f"/api/sessions/{i}/state").json()
    assert (st["start"], st["length"], st["preset"], st["seed"], st["n_rounds"]) == (2, 3, "teaching", 3, 1)
    assert http.delete(f"/api/sessions/{i}").json() == {"id": i, "deleted": True}
    assert http.get(f"/api/sessions/{i}/state").status_code == 404


BAD = [
    ("post", "/api/sessions", {"json": {}}, 422, "scene"),
    ("post", "/api/sessions", {"json": {"scene": "nope"}}, 404, "unknown scene 'nope'"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "sequence": "x"}}, 404, "no sequence 'x'"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "length": 0}}, 422, "length"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "start": 5, "length": 4}}, 400, "cannot take 4 from frame 5"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "start": 99}}, 400, "outside"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "preset": "fast"}}, 400, "unknown preset 'fast'"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "overrides": {"observation.sigma": 0}}}, 400, "sigma must be > 0"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "overrides": {"a.b": 1}}}, 400, "unknown setting 'a.b'"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "overrides": {"rounds.strides": "x"}}}, 400, "bad value"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "encoder": {"accuracy": 3}}}, 422, "accuracy"),
    ("post", "/api/sessions", {"json": {"scene": "tiny", "bogus": 1}}, 422, "bogus"),
    ("post", "/api/sessions", {"content": b"{not json", "headers": {"content-type": "application/json"}}, 422,
     "not valid JSON"),
    ("post", "/api/sessions/nope/step", {"json": {"unit": "phase"}}, 404, "no session 'nope'"),
    ("get", "/api/sessions/nope/state", {}, 404, "no session"),
    ("delete", "/api/sessions/nope", {}, 404, "no session"),
    ("get", "/api/scenes/nope", {}, 404, "unknown scene"),
    ("get", "/api/scenes/nope/thumbnail.png", {}, 404, "unknown scene"),
    ("get", "/api/nothing", {}, 404, "no such page"),
]


@pytest.mark.parametrize("method,path,kw,status,text", BAD, ids=[f"{b[0]} {b[1]} {b[4]}" for b in BAD])
def test_bad_requests_answer_one_line(http, method, path, kw, status, text):
    r = getattr(http, method)(path, **kw)
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str) and "\n" not in detail and text in detail, detail


@pytest.mark.parametrize("method,path,kw,status,text", [
    ("post", "step", {"json": {"unit": "second"}}, 422, "unit: Input should be 'phase'"),
    ("get", "snapshots/999", {}, 404, "no snapshot 999"),
    ("get", "snapshots/abc", {}, 422, "k:"),
    ("get", "images/nope.png", {}, 404, "unknown image 'nope'"),
    ("post", "config", {"json": {"overrides": {"resample.min_particles": 10 ** 9}}}, 400, "min_particles"),
    ("post", "config", {"json": {"overrides": {"seed": 3}}}, 400, "reset"),
    ("post", "config", {"json": {"preset": "nope"}}, 400, "unknown preset"),
])
def test_bad_session_requests(http, sid, method, path, kw, status, text):
    r = getattr(http, method)(f"/api/sessions/{sid}/{path}", **kw)
    assert r.status_code == status, r.text
    detail = r.json()["detail"]
    assert "\n" not in detail and text in detail, detail
    assert http.get(f"/api/sessions/{sid}/state").status_code == 200  # still serving


def test_session_cap(http):
    ids = []
    try:
        for _ in range(3):
            r = http.post("/api/sessions", json={"scene": "tiny", "preset": "ci"})
            assert r.status_code == 201
            ids.append(r.json()["id"])
        r = http.post("/api/sessions", json={"scene": "tiny", "preset": "ci"})
        assert r.status_code == 429 and "the explorer is full: 3 of 3" in r.json()["detail"]
    finally:
        for i in ids:
            http.delete(f"/api/sessions/{i}")
    assert http.get("/api/health").json()["sessions"] == 0


def test_pages_and_openapi(http):
    r = http.get("/")
    assert r.status_code == 200 and "SG2Loc explorer" in r.text and "/docs" in r.text
    assert http.get("/static/app.js").status_code == 200
    assert http.get("/docs").status_code == 200
    paths = http.get("/openapi.json").json()["paths"]
    for p in ("/api/scenes", "/api/scenes/{name}", "/api/sessions", "/api/sessions/{sid}/step",
              "/api/sessions/{sid}/state", "/api/sessions/{sid}/snapshots/{k}",
              "/api/sessions/{sid}/images/{kind}.png", "/api/sessions/{sid}"):
        assert p in paths, p
    v = http.get("/viewer/")
    assert v.status_code == 200 and len(v.content) > 100_000  # viser's self-contained client
    r = http.get("/viewer/?scene=tiny&sequence=walk", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/viewer/o/")
    token = r.headers["location"].split("/")[3]
    assert decode_open(token) == {"scene": "tiny", "sequence": "walk"}
    assert http.get(r.headers["location"]).status_code == 200


def test_open_tokens():
    t = encode_open({"scene": "studio", "start": 3, "length": None})
    assert decode_open(t) == {"scene": "studio", "start": 3}
    for bad in ("!!!", encode_open({"scene": "a"})[:-3] + "@@", "W10"):
        with pytest.raises(ValueError, match="malformed"):
            decode_open(bad)


def test_viewer_websocket_is_relayed(srv, http):
    """A websocket client speaking viser's subprotocol reaches viser through /viewer."""
    import viser
    import websockets

    async def talk():
        url = srv.url.replace("http", "ws") + "/viewer"
        async with websockets.connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
            assert ws.subprotocol == f"viser-v{viser.__version__}"
            first = await asyncio.wait_for(ws.recv(), timeout=10)
            return first

    first = asyncio.run(talk())
    assert isinstance(first, bytes) and len(first) > 16
    assert http.get("/api/health").json()["ok"]


def test_serve_refuses_bad_arguments(tiny_root, capsys):  # noqa: F811
    assert serve(scene="nope", root=str(tiny_root)) == 2
    assert "unknown scene 'nope'" in capsys.readouterr().err
    assert serve(root="/nonexistent/scenes") == 2
    assert "no such scene folder" in capsys.readouterr().err
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert serve(port=port, root=str(tiny_root)) == 2
    assert "cannot listen" in capsys.readouterr().err
