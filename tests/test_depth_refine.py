"""Depth refinement (sg2loc/core/depth_refine.py): a perturbed pose is pulled back, a wrong basin is
refused, an object missing from the map does not pull the pose, and the refine phase carries the
decision into the snapshot, a recording and the evaluation CSV."""

from dataclasses import replace

import numpy as np
import pytest

from sg2loc.core import depth_refine as D
from sg2loc.core.config import ConfigError, preset, with_overrides
from sg2loc.io.datasets.native import SampleRoot, default_root
from sg2loc.core.encoders import SimulatedEncoder
from sg2loc.experiments.evaluate import make_window, refine_columns
from sg2loc.io.datasets.pairing import Pairing
from sg2loc.core.geometry import pose_errors, pose_from_state, state_from_pose
from sg2loc.core.localizer import FilterState, Localizer, QueryWindow
from sg2loc.io.recording import read_recording, write_recording
from sg2loc.core.scene import SceneGraph

WARDROBE = 16  #: studio's wardrobe: 23 % of the last five frames of seq2@10


@pytest.fixture(scope="module")
def studio():
    root = SampleRoot(default_root())
    sg = root.scene_graph("studio")
    win = make_window(root, Pairing("studio", "studio", np.eye(4)), "seq2", 10, 10)
    return sg, win


def _cfg(**over):
    # PnP off: these tests are about the depth stage (and PnP would cost seconds per test)
    return with_overrides(preset("refined"), {"refine.enabled": False, **over})


def _offset(win, shift, yaw_deg):
    p, y, tilt = state_from_pose(win.gt(len(win) - 1))
    return pose_from_state((p + np.asarray(shift, float))[None], [y + np.radians(yaw_deg)], tilt)[0].astype(float)


def _refine_state(loc, start):
    """A state whose rounds are over with ``start`` as the last round's MLE."""
    rng = np.random.default_rng(0)
    return FilterState(round=loc.n_rounds - 1, frame=len(loc.window) - 1, next_phase="refine",
                       particles=None, rng_state=rng.bit_generator.state, round_mles=(start,))


def test_perturbed_pose_is_pulled_back_through_the_refine_phase(studio, tmp_path):
    """0.15 m and 3° of yaw off (the filter's typical last error on coarse maps): the refine
    phase brings the pose within 0.03 m and 0.5° of the ground truth, records its decision in
    the snapshot and the CSV columns, and is pure. Without the stage the error stays."""
    sg, win = studio
    start = _offset(win, (0.106, -0.106, 0.0), 3.0)
    assert pose_errors(start, win.gt(9))[0] == pytest.approx(0.15, abs=1e-3)
    loc = Localizer(sg, win, SimulatedEncoder(sg, (16, 9)), _cfg())
    state = _refine_state(loc, start)
    new, snap = loc.step(state)
    d = snap.depth_refine
    assert d is not None and d.accepted, d.reason
    pe, re = pose_errors(new.final_pose, win.gt(9))
    assert pe < 0.03 and re < 0.5, (pe, re)
    assert snap.phase == "refine" and new.next_phase == "done" and snap.refine is None  # PnP off
    assert d.cost_after < d.cost_before and d.inliers_after > d.inliers_before
    assert d.semantic_after >= d.semantic_before - loc.config.depth_refine.semantic_tolerance
    assert abs(d.delta_yaw_deg) == pytest.approx(3.0, abs=0.5) and d.frames == (5, 6, 7, 8, 9)
    cols = refine_columns(new)
    assert cols["DepthRefined"] is True and cols["DepthReason"] == "accepted"
    assert cols["DepthInliersAfter"] == pytest.approx(d.inliers_after)
    again, _ = loc.step(state)  # pure: the same state gives the same pose
    np.testing.assert_array_equal(again.final_pose, new.final_pose)
    write_recording(tmp_path / "rec.zip", [snap], {})  # the summary survives a recording
    (back,), _ = read_recording(tmp_path / "rec.zip")
    assert back.depth_refine.reason == "accepted" and back.depth_refine.frames == d.frames
    np.testing.assert_array_equal(back.state.depth_refine.world_from_cam, d.world_from_cam)
    off = Localizer(sg, win, None, _cfg(**{"depth_refine.enabled": False}))
    assert off._refine(state)[2] is not None
    assert pose_errors(off._refine(state)[2], win.gt(9))[1] == pytest.approx(3.0, abs=0.05)


def test_dead_zone_jacobian_reaches_the_long_run_optimum_in_the_iteration_budget(studio):
    """Points inside their band used to add curvature without gradient, damping every step:
    after the default 10 iterations per threshold the old solver was ~1 cm and 0.2° short of
    its own optimum (reached after ~100). The new solver reaches that optimum within the
    default budget and stops early at it."""
    sg, win = studio
    cfg = _cfg().depth_refine
    surf = D.map_surface(sg, cfg.map_spacing)
    pts = D.window_points(win, 9, D.refine_frames(10, cfg), cfg)
    p0, yaw0, _ = state_from_pose(_offset(win, (0.106, -0.106, 0.0), 3.0))
    old = replace(cfg, dead_zone_jacobian=False)
    ref = D.align(pts, surf, yaw0, p0, replace(old, iterations=100), 1)  # the old solver, run out
    short = D.align(pts, surf, yaw0, p0, old, 1)
    new = D.align(pts, surf, yaw0, p0, cfg, 1)
    long_new = D.align(pts, surf, yaw0, p0, replace(cfg, iterations=100), 1)

    def gap(a, b):
        return np.linalg.norm(a.p - b.p), abs(np.degrees(a.yaw - b.yaw))

    assert gap(short, ref)[0] > 0.005 or gap(short, ref)[1] > 0.1  # the old default was short
    assert gap(new, ref)[0] < 0.002 and gap(new, ref)[1] < 0.02, gap(new, ref)
    assert gap(new, long_new)[0] < 0.002 and gap(new, long_new)[1] < 0.02
    assert long_new.iterations < 0.6 * ref.iterations, (long_new.iterations, ref.iterations)


def test_wrong_basin_is_refused(studio):
    """Started 1 m off, the solver still proposes a move (towards whatever surfaces lie near),
    but the acceptance rule refuses it and the start pose is kept."""
    sg, win = studio
    start = _offset(win, (0.8, -0.6, 0.0), 3.0)
    loc = Localizer(sg, win, SimulatedEncoder(sg, (16, 9)), _cfg())
    s = D.refine_depth_window(loc, start)
    assert not s.accepted, s.reason
    np.testing.assert_array_equal(s.world_from_cam, start)
    assert s.delta_m > 0.02 or abs(s.delta_yaw_deg) > 0.5  # it would have moved


def test_object_missing_from_the_map_does_not_pull_the_pose(studio):
    """A rescan whose map lost the wardrobe (the query still sees it: 23 % of the view): the
    robust kernel, the shrinking gates and the normal gate leave its points unmatched, and the
    refined pose stays within 0.03 m and 0.5°. Plain point-to-plane (a 1 m gate, no normal
    gate, no band) drags the pose towards the wall behind it, by more than 0.5 m."""
    sg, win = studio
    rescan = SceneGraph(f"{sg.name}-no-wardrobe", [o for o in sg.objects if o.instance_id != WARDROBE], [],
                        sg.floor_z, sg.bounds_min, sg.bounds_max, dict(sg.meta))
    start = _offset(win, (0.106, -0.106, 0.0), 3.0)
    s = D.refine_depth_window(Localizer(rescan, win, None, _cfg(**{"depth_refine.semantic_check": False})), start)
    pe, re = pose_errors(s.world_from_cam, win.gt(9))
    assert s.accepted and pe < 0.03 and re < 0.5, (s.reason, pe, re)
    plain = _cfg(**{"depth_refine.semantic_check": False, "depth_refine.thresholds": "1.0",
                    "depth_refine.normal_gate_deg": 90.0, "depth_refine.object_band": 0.0,
                    "depth_refine.iterations": 30})
    s = D.refine_depth_window(Localizer(rescan, win, None, plain), start)
    assert s.delta_m > 0.5 and not s.accepted, (s.delta_m, s.reason)


def test_without_depth_the_pose_is_kept(studio):
    sg, win = studio
    nodepth = QueryWindow(frames=tuple(replace(f, depth=None) for f in win.frames), keys=win.keys,
                          intrinsics=win.intrinsics, depth_intrinsics=None)
    start = _offset(win, (0.1, 0.0, 0.0), 2.0)
    s = D.refine_depth_window(Localizer(sg, nodepth, None, _cfg()), start)
    assert not s.accepted and s.reason == "no query depth"
    np.testing.assert_array_equal(s.world_from_cam, start)


def test_depth_points_normals_face_the_camera():
    """A fronto-parallel wall 2 m away: every point at z = 2 with normal (0, 0, -1); the depth
    edge of a step is dropped."""
    from sg2loc.core.geometry import Intrinsics

    intr = Intrinsics(fx=200.0, fy=200.0, cx=63.5, cy=47.5, width=128, height=96)
    depth = np.full((96, 128), 2.0, np.float32)
    cfg = replace(preset("refined").depth_refine, points_per_frame=300)  # below it: no thinning
    p, n = D.depth_points(depth, intr, cfg)
    assert 200 < len(p) <= 300
    np.testing.assert_allclose(p[:, 2], 2.0, atol=1e-6)
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, -1.0], (len(n), 1)), atol=1e-6)
    depth[:, 64:] = 3.0
    p2, _ = D.depth_points(depth, intr, cfg)
    u = p2[:, 0] / p2[:, 2] * intr.fx + intr.cx
    assert len(p2) < len(p) and not np.any(np.abs(u - 63.5) < 1.5)


def test_bad_settings_are_one_line_errors():
    for key, value in (("depth_refine.order", "sideways"), ("depth_refine.thresholds", "0"),
                       ("depth_refine.min_eigen", "1.5"), ("depth_refine.points_per_frame", "0")):
        with pytest.raises(ConfigError, match=r"^depth_refine") as e:
            with_overrides(preset("paper"), {key: value})
        assert "\n" not in str(e.value)


def test_point_residuals_are_small_at_gt_and_larger_off_it(studio):
    """The refinement's own points at one pose, for drawing (the explorer's refine view): at the
    ground truth most are inliers and their residuals are near 0; 0.15 m and 3° of yaw off,
    far fewer are and the residuals grow. Thinned evenly to ``max_points`` after scoring, so
    the inlier share is over all points."""
    sg, win = studio
    cfg = _cfg().depth_refine
    at = D.point_residuals(win, sg, win.gt(9), cfg, max_points=2000)
    off = D.point_residuals(win, sg, _offset(win, (0.106, -0.106, 0.0), 3.0), cfg, max_points=2000)
    n = len(at.points)
    assert n == 2000 < at.total and at.total == off.total
    assert at.points.shape == (n, 3) and at.points.dtype == np.float32
    assert at.residual.shape == (n,) and at.residual.dtype == np.float32
    assert at.inlier.dtype == bool and at.structure.dtype == bool and at.frame.dtype == np.int32
    assert set(at.frame.tolist()) == {5, 6, 7, 8, 9} and at.gate == cfg.thresholds[-1]
    m = np.isfinite(at.residual)
    assert np.all(np.abs(at.residual[m]) <= at.gate + 1e-6)
    np.testing.assert_array_equal(at.inlier, m & (np.abs(np.where(m, at.residual, 1.0)) < cfg.inlier_threshold))

    def med(pr):  # median |residual|, an unmatched point counted at the gate
        return float(np.median(np.abs(np.where(np.isfinite(pr.residual), pr.residual, pr.gate))))

    # measured: 95 % inliers, median |r| 0 (the noise band) at GT; 42 %, median beyond the gate off it
    assert at.inliers > 0.9 and med(at) < 0.005, (at.inliers, med(at))
    assert off.inliers < 0.5 and med(off) >= cfg.inlier_threshold, (off.inliers, med(off))


def test_point_residuals_match_the_summary(studio):
    """At the summary's start pose the drawn points score exactly the summary's inliers_before;
    at its solver pose (carried by the summary, also when refused) its inliers_after."""
    sg, win = studio
    start = _offset(win, (0.106, -0.106, 0.0), 3.0)
    loc = Localizer(sg, win, SimulatedEncoder(sg, (16, 9)), _cfg())
    s = D.refine_depth_window(loc, start)
    assert s.accepted and s.solver_pose is not None
    np.testing.assert_array_equal(s.solver_pose, s.world_from_cam)
    cfg = loc.config.depth_refine
    before = D.point_residuals(win, sg, s.start_pose, cfg)
    after = D.point_residuals(win, sg, s.solver_pose, cfg)
    assert before.total == after.total == s.points and len(before.points) == D.DRAW_POINTS
    assert before.inliers == s.inliers_before
    assert after.inliers == pytest.approx(s.inliers_after, abs=0.005)
    refused = D.refine_depth_window(loc, _offset(win, (0.8, -0.6, 0.0), 3.0))
    assert not refused.accepted and refused.solver_pose is not None
    assert not np.array_equal(refused.solver_pose, refused.world_from_cam)  # the proposal is kept for drawing
    assert "solver_pose" in s.as_dict() and np.asarray(s.as_dict()["solver_pose"]).shape == (4, 4)


def test_point_residuals_bad_inputs_are_one_line_errors(studio):
    sg, win = studio
    cfg = _cfg().depth_refine
    nodepth = QueryWindow(frames=tuple(replace(f, depth=None) for f in win.frames), keys=win.keys,
                          intrinsics=win.intrinsics, depth_intrinsics=None)
    for args, match in (((win, sg, np.eye(3), cfg), "finite \\(4, 4\\) pose"),
                        ((win, sg, np.full((4, 4), np.nan), cfg), "finite \\(4, 4\\) pose"),
                        ((win, sg, win.gt(9), cfg, 0), "max_points"),
                        ((nodepth, sg, win.gt(9), cfg), "no query depth")):
        with pytest.raises(ValueError, match=match) as e:
            D.point_residuals(*args)
        assert "\n" not in str(e.value)
