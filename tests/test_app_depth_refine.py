"""The explorer's depth-refinement view without a browser (issue 16): a ``refined`` run's refine
snapshot draws the window's depth points before and after, coloured by residual, with the
decision in the status line; the inspector's "Depth refine from this particle"; one-line
messages when refinement is off or the sequence has no depth; the REST snapshot and route."""

from __future__ import annotations

import json
import shutil

import httpx
import numpy as np
import pytest

from app.server import BackgroundServer
from app.session import Session, SessionSpec
from app.viewer import Viewer
from app.viewer.inspector import inspect_snapshot
from app.viewer.depth_refine import (INLIER_RAMP, OUTLIER_RAMP, UNMATCHED, Unavailable, decision_text,
                                     depth_refine_from, residual_colors, result_markdown)
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.core.depth_refine import point_residuals

from conftest import build_tiny_root, viewed, wait_for, tiny_learned_options

# The refined preset at the ci preset's sizes (a seconds-long run on the tiny room), PnP off.
FAST = {"init.cell_size": 0.3, "init.heights": "1.6", "init.samples_per_cell": 2, "observation.ssim_gray": True,
        "resample.min_particles": 150, "resample.max_particles": 600, "rounds.strides": "20,10",
        "rounds.box_sizes": "1.2", "rounds.yaw_sigmas": "0.2", "refine.enabled": False, "display_cap": 600}



@pytest.fixture(scope="module")
def root(tiny_sample_root):
    return tiny_sample_root


@pytest.fixture(scope="module")
def server(viser_server):
    return viser_server


@pytest.fixture(scope="module")
def refined(root, server):
    """A refined session run to the end, with a viewer on the in-process viser server."""
    s = Session(root, SessionSpec(scene="tiny", length=5, preset="refined", overrides=dict(FAST)), learned=tiny_learned_options())
    v = Viewer(server, s, client=None)
    s.step("all").result(timeout=300)
    wait_for(lambda: v._shown is not None and v._shown[1] is s.latest(), what="the last draw")
    yield s, v
    v.close()
    s.close()
    server.gui.reset()
    server.scene.reset()


def _refine_index(s) -> int:
    return next(i for i, x in enumerate(s.snapshots()) if x.phase == "refine")


def test_refine_snapshot_draws_points_before_and_after(refined):
    s, v = refined
    i = _refine_index(s)
    snap = s.snapshot(i)
    d = snap.depth_refine
    assert d is not None and d.solver_pose is not None and d.points > 0, d
    v.show_index(i)
    dv = v.depth
    assert dv.before.visible and dv.after.visible and dv.start is not None and dv.start.visible
    cfg = s.config.depth_refine
    want = point_residuals(s.window, s.loc.scene, d.start_pose, cfg)
    np.testing.assert_array_equal(dv.before.points, want.points)  # the solver's own points, as drawn
    np.testing.assert_array_equal(dv.before.colors, residual_colors(want, cfg.inlier_threshold))
    after = point_residuals(s.window, s.loc.scene, d.solver_pose, cfg)
    np.testing.assert_array_equal(dv.after.points, after.points)
    assert dv.after.points.shape == (len(after.points), 3) and dv.after.colors.shape == (len(after.points), 3)
    # The decision and its numbers in the status line (and the done snapshot keeps them).
    line = decision_text(d)
    assert line in v.status.content and f"cost {d.cost_before:.3f} → {d.cost_after:.3f}" in line
    assert f"inliers {d.inliers_before:.0%} → {d.inliers_after:.0%}" in line and f"Δ {d.delta_m:.3f} m" in line
    assert ("**accepted**" in line) == d.accepted and f"{d.seconds:.2f} s" in line
    assert f"{want.total} depth points" in dv.md.content
    v.show_index(None)  # the done snapshot: the same summary, still drawn
    assert s.latest().phase == "done" and s.latest().depth_refine is d and dv.after.visible
    assert line in v.status.content
    # Toggles hide one cloud each; an earlier snapshot (no refinement yet) hides both.
    dv.show_before.value = False
    dv._toggle()
    assert not dv.before.visible and not dv.start.visible and dv.after.visible
    dv.show_before.value = True
    dv._toggle()
    assert dv.before.visible
    v.show_index(i - 1)
    assert not dv.before.visible and not dv.after.visible and "depth refine" not in v.status.content
    v.show_index(None)


def test_residual_colours_separate_inliers_outliers_and_unmatched():
    from sg2loc.core.depth_refine import PointResiduals

    r = np.array([0.0, 0.029, 0.031, 0.05, np.nan], np.float32)
    pr = PointResiduals(points=np.zeros((5, 3), np.float32), residual=r, inlier=np.abs(np.nan_to_num(r, nan=1)) < 0.03,
                        structure=np.zeros(5, bool), frame=np.zeros(5, np.int32), total=5, inliers=0.4, gate=0.05)
    c = residual_colors(pr, 0.03).astype(int)
    assert tuple(c[0]) == INLIER_RAMP[0] and tuple(c[3]) == OUTLIER_RAMP[1] and tuple(c[4]) == UNMATCHED
    assert c[1, 2] > 150 and c[2, 0] > 200 and c[2, 2] < 50  # cyan-ish inlier vs orange outlier at the threshold


def test_inspector_depth_refine_from_a_particle(refined):
    s, v = refined
    i = _refine_index(s)
    v.show_index(i)
    v.depth.last = None
    v.inspector.request_depth("particle", 3)
    wait_for(lambda: v.depth.last is not None, 60, "the inspector's depth refinement")
    res = v.depth.last
    assert "error" not in res, res
    snap = s.snapshot(i)
    assert res["title"] == "particle of weight rank 3" and res["frame"] == res["last_frame"] == snap.frame
    np.testing.assert_allclose(res["start_pose"][:3, 3], snap.xyz[2], atol=1e-5)  # that particle's pose
    d = res["summary"]
    np.testing.assert_allclose(d.start_pose, res["start_pose"])
    assert "depth refine from the particle of weight rank 3" in v.inspector.md.content
    assert decision_text(d) in v.inspector.md.content and "| inliers |" in v.inspector.md.content
    assert "inspector: from the particle of weight rank 3" in v.depth.md.content
    np.testing.assert_array_equal(v.depth.before.points, res["before"].points)
    # From an earlier frame, the pose is carried to the last frame by the odometry.
    early = next(x for x in s.snapshots() if x.phase == "update" and x.frame == 1)
    r2 = s.submit(lambda: depth_refine_from(s, early, "MLE")).result(timeout=60)
    assert r2["frame"] == 1 and r2["last_frame"] == len(s.window) - 1
    assert "carried from frame 2 to frame 5" in result_markdown(r2)
    # The inspector's own scoring picks its pose with the same helper (select_pose).
    ins = s.submit(lambda: inspect_snapshot(s, snap, "particle", 3)).result(timeout=60)
    np.testing.assert_allclose(ins["pose"], res["pose"])
    v.show_index(None)


def test_refinement_off_is_a_one_line_message(root, server):
    with viewed(server, root, SessionSpec(scene="tiny", length=4, preset="ci",
                                          overrides={"refine.enabled": False})) as (s, v):
        s.step("frame").result(timeout=60)
        wait_for(lambda: v._shown is not None and v._shown[1] is s.latest(), what="a draw")
        v.depth.last = None
        v.inspector.request_depth("MLE")
        wait_for(lambda: v.depth.last is not None, 30, "the refusal")
        msg = v.depth.last["error"]
        assert msg.startswith("depth refinement is off") and "'refined' preset" in msg and "\n" not in msg
        assert v.inspector.md.content == f"**cannot depth-refine:** {msg}"
        assert not v.depth.before.visible and not v.depth.after.visible


@pytest.fixture(scope="module")
def nodepth_root(tmp_path_factory):
    """The tiny room with its sequence stripped of depth (no depth folder, no depth intrinsics)."""
    r = build_tiny_root(tmp_path_factory.mktemp("nodepth"))
    seq = r / "tiny" / "sequences" / "walk"
    shutil.rmtree(seq / "depth")
    intr = json.loads((seq / "intrinsics.json").read_text())
    (seq / "intrinsics.json").write_text(json.dumps({"rgb": intr["rgb"]}))
    return SampleRoot(r)


def test_no_depth_in_the_sequence_is_a_one_line_message(nodepth_root, server):
    with viewed(server, nodepth_root, SessionSpec(scene="tiny", length=5, preset="refined",
                                                  overrides=dict(FAST))) as (s, v):
        assert s.window.depth_intrinsics is None
        with pytest.raises(Unavailable, match=r"^sequence 'walk' has no query depth in frames 1–5") as e:
            s.submit(lambda: depth_refine_from(s, s.latest(), "MLE")).result(timeout=30)
        assert "\n" not in str(e.value)
        s.step("all").result(timeout=300)  # the refine phase reports it and keeps the pose
        wait_for(lambda: v._shown is not None and v._shown[1] is s.latest(), what="the last draw")
        d = s.latest().depth_refine
        assert d is not None and not d.accepted and d.reason == "no query depth"
        assert "depth refine **refused** (no query depth)" in v.status.content
        assert "no query depth to draw" in v.depth.md.content
        assert not v.depth.before.visible and not v.depth.after.visible


def test_rest_snapshot_and_depth_refine_route(tiny_root):  # noqa: F811
    with BackgroundServer(root=tiny_root, learned=tiny_learned_options()) as srv, httpx.Client(base_url=srv.url, timeout=300) as c:
        sid = c.post("/api/sessions", json={"scene": "tiny", "length": 5, "preset": "refined",
                                            "overrides": FAST}).json()["id"]
        assert c.post(f"/api/sessions/{sid}/step", json={"unit": "all"}).json()["done"]
        r = c.get(f"/api/sessions/{sid}/snapshots/-1", params={"particles": 0})
        assert r.status_code == 200 and "NaN" not in r.text  # strict JSON: nan goes out as null
        d = r.json()["depth_refine"]
        assert d is not None and set(d) >= {"accepted", "reason", "cost_before", "cost_after", "inliers_before",
                                             "inliers_after", "delta_yaw_deg", "delta_m", "seconds", "start_pose",
                                             "world_from_cam", "solver_pose"}
        assert np.asarray(d["solver_pose"]).shape == (4, 4)
        assert c.get(f"/api/sessions/{sid}/snapshots/1").json()["depth_refine"] is None  # an update
        r = c.get(f"/api/sessions/{sid}/depth_refine", params={"pose": "particle", "rank": 2, "points": 300})
        assert r.status_code == 200 and "NaN" not in r.text, r.text[:300]
        out = r.json()
        assert out["title"] == "particle of weight rank 2" and set(out["points"]) == {"before", "after"}
        b = out["points"]["before"]
        assert len(b["xyz"]) == len(b["residual"]) == len(b["inlier"]) == 300 and b["total"] > 300
        np.testing.assert_allclose(out["depth_refine"]["start_pose"], out["start_pose"], atol=1e-5)
        assert set(out["errors"]) == {"before", "after"}  # the tiny room has GT
        off = c.post("/api/sessions", json={"scene": "tiny", "length": 3, "preset": "ci"}).json()["id"]
        r = c.get(f"/api/sessions/{off}/depth_refine")
        assert r.status_code == 409 and r.json()["detail"].startswith("depth refinement is off")
        assert "\n" not in r.json()["detail"]
