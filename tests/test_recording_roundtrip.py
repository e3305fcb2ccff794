"""A session with branches saved to a recording and opened again (as `sg2loc replay` and the
landing page do): same snapshots, same branches, and it resumes exactly; plus the API upload
and the server-side exports."""

from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
from PIL import Image

from app.replay import RecordingStore
from app.server import BackgroundServer
from app.session import Session, SessionError, SessionSpec
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.io.export import ExportError, export_timeline, render_topdown, write_animation
from sg2loc.io.recording import read_recording
from conftest import tiny_learned_options


SPEC = dict(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False})


def eq(a, b):
    return (a.step == b.step and a.phase == b.phase and np.array_equal(a.xyz, b.xyz)
            and np.array_equal(a.weight, b.weight) and a.pos_error == b.pos_error)


def mp4_frames(data: bytes, tmp_path) -> tuple[int, float, np.ndarray]:
    """(frame count, fps, first frame RGB) of an MP4, decoded with OpenCV."""
    import cv2

    p = tmp_path / "read.mp4"
    p.write_bytes(data)
    cap = cv2.VideoCapture(str(p))
    ok, first = cap.read()
    n = 1 if ok else 0
    while cap.read()[0]:
        n += 1
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    assert ok, "the MP4 does not decode"
    return n, fps, first[:, :, ::-1]


def test_mp4_and_gif_export_one_frame_per_snapshot(tiny_root, tmp_path, monkeypatch):  # noqa: F811
    root = SampleRoot(tiny_root)
    s = Session(root, SessionSpec(**SPEC), learned=tiny_learned_options())
    try:
        s.step("frame").result()
        s.step("frame").result()
        snaps = s.snapshots()
        frames = [render_topdown(s.graph, x) for x in snaps]
        mp4 = export_timeline(tmp_path / "t.mp4", s.graph, snaps, fps=4)
        n, fps, first = mp4_frames(mp4.read_bytes(), tmp_path)
        assert n == len(snaps) and fps == pytest.approx(4.0)
        assert first.shape == frames[0].shape and np.abs(first.astype(float) - frames[0]).mean() < 12  # lossy
        gif = export_timeline(tmp_path / "t.gif", s.graph, snaps, fps=4)
        im = Image.open(gif)
        assert im.n_frames == len(snaps)
        im.seek(2)
        assert np.abs(np.asarray(im.convert("RGB"), float) - frames[2]).mean() < 12
    finally:
        s.close()

    # A machine whose OpenCV has no MP4 encoder: one clear line, no traceback.
    import cv2

    class NoEncoder:
        def __init__(self, *a, **k):
            pass

        def isOpened(self):  # noqa: N802 - OpenCV's name
            return False

        def release(self):
            pass

    monkeypatch.setattr(cv2, "VideoWriter", NoEncoder)
    with pytest.raises(ExportError, match=r"^cannot write MP4 here: .*export a GIF instead\)$"):
        write_animation(tmp_path / "x.mp4", frames)
    with BackgroundServer(root=tiny_root, learned=tiny_learned_options()) as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        sid = c.post("/api/sessions", json={**SPEC}).json()["id"]
        r = c.get(f"/api/sessions/{sid}/export.mp4")
        assert r.status_code == 501 and r.json()["detail"].startswith("cannot write MP4 here")
        assert "\n" not in r.json()["detail"]
        assert c.get(f"/api/sessions/{sid}/export.gif").status_code == 200  # GIF still works


def test_round_trip_with_branches_and_resume(tiny_root, tmp_path):  # noqa: F811
    root = SampleRoot(tiny_root)
    s = Session(root, SessionSpec(**SPEC), learned=tiny_learned_options())
    try:
        s.step("all").result()
        s.fork(5, overrides={"observation.sigma": 0.4}).result()
        s.step("frame").result()
        path = tmp_path / "run.sg2rec"
        n = s.save_recording(path).result()
        snaps, meta = read_recording(path)
        assert n == len(snaps) == len(s.branches[0].snapshots) + (s.n_snapshots - 6)
        store = RecordingStore()
        rid = store.add_path(path)
        rec, spec = store.open(rid)
        r = Session(root, spec, recording=rec, learned=tiny_learned_options())
        try:
            assert r.replayed == {"snapshots": len(snaps), "branches": 2}
            assert [b["label"] for b in r.branch_list()] == [b["label"] for b in s.branch_list()]
            assert r.branch_id == s.branch_id and r.config.observation.sigma == 0.4
            assert len(r.snapshots()) == len(s.snapshots())
            assert all(eq(a, b) for a, b in zip(r.snapshots(), s.snapshots()))
            # Resumes from the recorded state: the same next steps as the live session.
            a = s.step("frame").result()
            b = r.step("frame").result()
            assert eq(a, b)
            r.switch_branch(0).result()
            assert all(eq(x, y) for x, y in zip(r.snapshots(), s.branches[0].snapshots))
        finally:
            r.close()
    finally:
        s.close()
    with pytest.raises(SessionError, match="unreadable recording"):
        bad = tmp_path / "bad.sg2rec"
        bad.write_bytes(b"not a zip")
        RecordingStore().add_path(bad)


def test_export_and_api_upload(tiny_root, tmp_path):  # noqa: F811
    root = SampleRoot(tiny_root)
    s = Session(root, SessionSpec(**SPEC), learned=tiny_learned_options())
    try:
        snaps = s.step("frame").result() and s.snapshots()
        img = render_topdown(s.graph, snaps[-1], snaps[0])
        assert img.ndim == 3 and img.shape[2] == 3 and img.std() > 5
        gif = write_animation(tmp_path / "t.gif", [render_topdown(s.graph, x) for x in snaps], fps=4)
        assert Image.open(gif).n_frames == len(snaps)
        with pytest.raises(ValueError, match="gif or .mp4"):
            write_animation(tmp_path / "t.avi", [img])
    finally:
        s.close()
    with BackgroundServer(root=tiny_root, learned=tiny_learned_options()) as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        sid = c.post("/api/sessions", json={**SPEC}).json()["id"]
        c.post(f"/api/sessions/{sid}/step", json={"unit": "frame"})
        assert c.post(f"/api/sessions/{sid}/fork", json={"index": 1, "overrides": {"observation.sigma": 0.5}}).status_code == 200
        assert len(c.get(f"/api/sessions/{sid}/branches").json()) == 2
        ins = c.get(f"/api/sessions/{sid}/inspect", params={"pose": "GT", "k": 1}).json()
        assert set(ins["scores"]) >= {"selected", "MLE"} and "semantic" in ins["scores"]["selected"]
        data = c.get(f"/api/sessions/{sid}/recording").content
        up = c.post("/api/recordings", content=data, params={"name": "../dir/run 1.sg2rec"})
        assert up.status_code == 201 and up.json()["viewer"].startswith("/viewer/?recording=")
        listed = c.get("/api/recordings").json()
        assert [x["id"] for x in listed] == [up.json()["id"]]
        n_rec = 2  # stored once: A's init and update; B (forked at 1, not stepped) shares them
        assert {k: listed[0][k] for k in ("name", "scene", "sequence", "branches")} == {
            "name": "run 1.sg2rec", "scene": "tiny", "sequence": "walk", "branches": 2}
        assert listed[0]["snapshots"] == n_rec
        bad = c.post("/api/recordings", content=b"garbage")
        detail = bad.json()["detail"]  # one clean line: no server temp path, no Python message
        assert bad.status_code == 400 and "is not an SG2Loc recording" in detail and "/tmp" not in detail
        png = c.get(f"/api/sessions/{sid}/export.png")
        assert png.status_code == 200 and Image.open(io.BytesIO(png.content)).size == (640, 520)
        n = c.get(f"/api/sessions/{sid}/state").json()["snapshots"]
        gif = c.get(f"/api/sessions/{sid}/export.gif")
        assert gif.status_code == 200 and Image.open(io.BytesIO(gif.content)).n_frames == n  # one per snapshot
        mp4 = c.get(f"/api/sessions/{sid}/export.mp4", params={"fps": 5})
        assert mp4.status_code == 200 and mp4.headers["content-type"] == "video/mp4"
        assert mp4_frames(mp4.content, tmp_path)[0] == n
        assert c.get(f"/api/sessions/{sid}/export.bmp").status_code == 404
        r = c.post(f"/api/sessions/{sid}/kidnap", json={"action": "reinit"})
        assert r.status_code == 200 and r.json()["phase"] == "reinit"
