"""The encoder choice in the REST API and the session (issue 15): simulated / learned /
precomputed, the learned encoder training in the background while the server keeps serving,
and its predictions' confidence in snapshots and images. A fast training config (seconds)."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from app.server import BackgroundServer
from app.session import LearnedOptions
from sg2loc.learned.choice import learned_config

from conftest import build_tiny_root

FAST = {"n_views": "16", "n_holdout": "8", "steps": "10", "batch_size": "4"}  # plumbing, not accuracy


def poll(fn, timeout=60.0, what="condition"):
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = fn()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = build_tiny_root(tmp_path_factory.mktemp("enc_root"))
    # stored features for the precomputed kind: an 8x6 grid, one unit vector per patch
    seq = r / "tiny" / "sequences" / "walk"
    ids = sorted(p.stem for p in (seq / "rgb").glob("*.jpg"))
    f = np.random.default_rng(0).normal(size=(len(ids), 48, 16)).astype(np.float32)
    np.savez(seq / "features.npz", frame_ids=np.array(ids, dtype="<U16"), features=f,
             grid=np.array([8, 6], np.int32), layout=np.array("image"), dataset=np.array("test"))
    return r


@pytest.fixture(scope="module")
def http(root, tmp_path_factory):
    opts = LearnedOptions(learned_config("tiny", FAST), str(tmp_path_factory.mktemp("enc_cache")))
    with BackgroundServer(root=root, max_sessions=3, learned=opts) as s:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            yield c


def new_session(http, **body):
    r = http.post("/api/sessions", json={"scene": "tiny", "preset": "ci",
                                         "overrides": {"refine.enabled": False}, **body})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_learned_trains_in_the_background_while_steps_wait_then_predicts_with_confidence(http):
    """A new session defaults to the learned encoder; not on disk, it trains in the background
    while the server keeps serving and the steps wait (202, status waiting_for_encoder): no
    snapshot is made by the oracle meanwhile."""
    r = http.post("/api/sessions", json={"scene": "tiny", "preset": "ci", "overrides": {"refine.enabled": False}})
    assert r.status_code == 201, r.text
    created = r.json()
    sid = created["id"]
    assert created["status"] == "waiting_for_encoder" and "waiting for the learned encoder" in created["message"]
    st = http.get(f"/api/sessions/{sid}/state").json()
    assert st["encoder_wanted"] == "learned" and st["encoder"] is None and st["snapshots"] == 0
    assert st["encoder_kinds"] == ["learned", "simulated", "precomputed"] and st["encoder_status"] == "training"
    assert st["encoder_title"] == "learned (from pixels)"
    r = http.post(f"/api/sessions/{sid}/step", json={"unit": "frame"})  # queued: answered at once
    assert r.status_code == 202 and r.json()["status"] == "waiting_for_encoder", r.text
    assert http.get("/api/health").status_code == 200  # the server keeps serving
    st = poll(lambda: (s := http.get(f"/api/sessions/{sid}/state").json())["snapshots"] >= 2 and s, 240,
              what="the learned encoder, then the queued init and frame")
    assert st["encoder"] == "learned" and st["status"] != "waiting_for_encoder" and st["message"] is None
    assert st["encoder_training"] is None and st["encoder_source"]["map"] == "tiny"
    assert 0 <= st["encoder_source"]["held_out_accuracy"] <= 1
    assert st["snapshot_encoder"]["kind"] == "learned" and st["snapshot_encoder"]["key"] == st["encoder_source"]["key"]
    for k in range(st["snapshots"]):  # every snapshot from the learned encoder, none from the oracle
        assert http.get(f"/api/sessions/{sid}/snapshots/{k}").json()["encoder"]["kind"] == "learned"
    log = http.get(f"/api/sessions/{sid}/config").json()["log"]
    assert any(e["event"] == "encoder_training" for e in log)
    swap = [e for e in log if e["event"] == "config" and e.get("source") == "encoder"]
    assert swap and swap[-1]["encoder"]["kind"] == ["waiting", "learned"]
    http.post(f"/api/sessions/{sid}/step", json={"unit": "frame"})
    snap = http.get(f"/api/sessions/{sid}/snapshots/-1").json()
    conf = np.array(snap["predicted_confidence"])
    pred = np.array(snap["predicted_labels"])
    assert conf.shape == pred.shape == (9, 16) and 0 <= conf.min() and conf.max() <= 1
    assert (conf[pred > 0] > 0).all() and (conf[pred == 0] == 0).all()
    png = http.get(f"/api/sessions/{sid}/images/predicted_confidence.png")
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    # back to the simulated encoder: no confidence any more
    assert http.post(f"/api/sessions/{sid}/config", json={"encoder": {"kind": "simulated"}}).json()[
        "encoder_kind"] == "simulated"
    http.post(f"/api/sessions/{sid}/step", json={"unit": "frame"})
    last = http.get(f"/api/sessions/{sid}/snapshots/-1").json()
    assert last["predicted_confidence"] is None
    assert last["encoder"] == {"kind": "simulated", "title": "oracle (reads the frame's ground-truth labels)"}
    r = http.get(f"/api/sessions/{sid}/images/predicted_confidence.png")
    assert r.status_code == 404 and "only the learned encoder" in r.json()["detail"]
    http.delete(f"/api/sessions/{sid}")


def test_a_session_opened_with_the_learned_encoder_loads_it_at_once(http):
    sid = new_session(http)  # the default kind, cached by the test above
    st = http.get(f"/api/sessions/{sid}/state").json()
    assert st["encoder"] == "learned" and st["encoder_training"] is None
    assert st["encoder_source"]["source"] == "cache"
    http.delete(f"/api/sessions/{sid}")


def test_precomputed_where_available_fixes_the_grid(http):
    sid = new_session(http)
    r = http.post(f"/api/sessions/{sid}/config", json={"encoder": {"kind": "precomputed"}})
    assert r.status_code == 200, r.text
    assert r.json()["encoder_kind"] == "precomputed" and r.json()["config"]["patch_grid"] == [8, 6]
    st = http.post(f"/api/sessions/{sid}/step", json={"unit": "frame"}).json()
    assert st["encoder"] == "precomputed" and st["last_error"] is None
    http.delete(f"/api/sessions/{sid}")


def test_bad_encoder_kinds_are_one_line_errors(http, root):
    sid = new_session(http)
    r = http.post(f"/api/sessions/{sid}/config", json={"encoder": {"kind": "dino"}})
    assert r.status_code == 422
    (root / "tiny" / "sequences" / "walk" / "features.npz").rename(root / "features.bak")
    try:
        r = http.post(f"/api/sessions/{sid}/config", json={"encoder": {"kind": "precomputed"}})
        assert r.status_code == 400 and "no stored patch features" in r.json()["detail"]
        assert http.get(f"/api/sessions/{sid}/state").json()["encoder_kinds"] == ["learned", "simulated"]
    finally:
        (root / "features.bak").rename(root / "tiny" / "sequences" / "walk" / "features.npz")
    http.delete(f"/api/sessions/{sid}")


def test_reopening_keeps_the_encoder_settings_and_takes_the_new_query_graph():
    """Regression: open() rebuilt the encoder from the settings the session was created with
    (a changed accuracy was lost), and kept the old scene's query graph (a rescan's), so the
    next encoder change on a same-scan scene aimed at the old scan's objects."""
    from app.session import Session, SessionSpec
    from sg2loc.io.datasets.native import SampleRoot, default_root

    s = Session(SampleRoot(default_root()), SessionSpec(scene="studio_rescan", preset="ci", length=2,
                                                        encoder={"kind": "simulated"}))  # the oracle's knobs
    try:
        s.configure(encoder={"accuracy": 0.3}).result(60)
        assert s.encoder.seen is not None  # a rescan: its own scene graph
        s.open(scene="office").result(120)
        assert s.encoder_config.accuracy == 0.3 and s.query_graph is None and s.encoder.seen is None
        s.configure(encoder={"noise": 0.5}).result(60)
        assert s.encoder.seen is None and s.encoder_config.accuracy == 0.3
    finally:
        s.close()


def test_the_api_schema_names_the_oracle_and_the_defaults(http):
    from sg2loc.core.config import DEFAULT_PRESET
    from sg2loc.learned.choice import ORACLE

    schema = http.get("/openapi.json").json()["components"]["schemas"]
    kind = schema["EncoderSettings"]["properties"]["kind"]
    assert ORACLE in kind["description"] and "default learned" in kind["description"]
    assert [x for x in kind["anyOf"] if "enum" in x][0]["enum"] == ["learned", "simulated", "precomputed"]
    assert "the oracle" in schema["EncoderSettings"]["properties"]["accuracy"]["description"]
    assert f"default: {DEFAULT_PRESET}" in schema["CreateSession"]["properties"]["preset"]["description"]
    assert "waiting_for_encoder" in schema["SessionState"]["properties"]["status"]["description"]
    assert "oracle" in schema["SnapshotOut"]["properties"]["encoder"]["description"]
    assert "/api/sessions/{sid}/encoder/train" in http.get("/openapi.json").json()["paths"]


def test_a_replay_missing_its_learned_encoder_reports_it_and_trains_over_rest(root, tmp_path):
    """A recording made with a learned encoder this server does not have (another cache):
    the state says so; POST .../encoder/train trains it; then the session steps with it."""
    from app.session import Session, SessionSpec
    from sg2loc.io.datasets.native import SampleRoot
    from sg2loc.io.recording import read_recording

    from conftest import tiny_learned_options

    spec = SessionSpec(scene="tiny", length=3, preset="ci", overrides={"refine.enabled": False})
    src = Session(SampleRoot(root), spec, learned=tiny_learned_options())  # another machine's cache
    try:
        src.step("frame").result(60)
        src.save_recording(tmp_path / "r.sg2rec").result(60)
        key = src.encoder_source["key"]
    finally:
        src.close()
    here = LearnedOptions(learned_config("tiny", FAST), str(tmp_path / "empty_cache"))  # this server's
    with BackgroundServer(root=root, max_sessions=2, learned=here) as srv, \
            httpx.Client(base_url=srv.url, timeout=60) as http:
        replay_missing(http, srv.explorer, spec, tmp_path / "r.sg2rec", key)


def replay_missing(http, explorer, spec, path, key):
    from sg2loc.io.recording import read_recording

    s = explorer.sessions.create(spec, kind="api", recording=read_recording(path))
    st = http.get(f"/api/sessions/{s.id}/state").json()
    assert st["status"] == "waiting_for_encoder" and st["encoder_status"] == "missing"
    assert st["encoder_missing"]["recorded_key"] == key and "not on disk here" in st["message"]
    r = http.post(f"/api/sessions/{s.id}/step", json={"unit": "phase"})
    assert r.status_code == 409 and "encoder/train" in r.json()["detail"] and "\n" not in r.json()["detail"]
    r = http.post(f"/api/sessions/{s.id}/encoder/train")
    assert r.status_code == 202 and r.json()["encoder_status"] in ("training", "ready"), r.text
    poll(lambda: http.get(f"/api/sessions/{s.id}/state").json()["encoder"] == "learned", 240, what="training")
    st = http.post(f"/api/sessions/{s.id}/step", json={"unit": "phase"}).json()
    assert st["snapshot_encoder"]["kind"] == "learned" and st["status"] != "waiting_for_encoder"
    r = http.post(f"/api/sessions/{s.id}/config", json={"encoder": {"kind": "simulated"}})
    assert r.status_code == 200
    r = http.post(f"/api/sessions/{s.id}/encoder/train")
    assert r.status_code == 409 and "not the learned one" in r.json()["detail"]
    http.delete(f"/api/sessions/{s.id}")
