"""PnP refinement (sg2loc/core/refine.py, docs/architecture.md): the rendered views, the correction
of a known perturbation, the acceptance rule, and the choice and carry of the refined frame.

The PnP tests use queries rendered from the sample studio map itself at the GT poses of
studio/seq0 (exact data): SIFT finds too few true matches between the detailed-model queries
and the one-colour-per-object coarse map for a test that must pass (docs/results.md)."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

import sg2loc.core.refine as refine
from sg2loc.core.config import preset
from sg2loc.io.datasets.native import SampleRoot, default_root
from sg2loc.experiments.evaluate import make_window
from sg2loc.io.datasets.pairing import pairings
from sg2loc.core.geometry import pose_errors, pose_from_state, state_from_pose
from sg2loc.core.refine import FrameRefinement, refine_frame, refine_window, render_view, view_pans

from render_fixture import tiny_window

ROOT = default_root()
CFG = preset("paper").refine


def test_view_pans_paper():
    """Paper Sec. 3.6: the MLE view plus five others within ±45°; no view rendered twice."""
    pans = view_pans(6, 45.0)
    assert pans[0] == 0.0 and len(set(pans)) == 6 and 0.0 not in pans[1:]
    assert min(pans) == -45.0 and max(pans) == 45.0
    assert view_pans(1, 45.0) == [0.0] and view_pans(3, 30.0) == [0.0, -30.0, 30.0]
    for n in range(1, 12):
        p = view_pans(n, 45.0)
        assert len(p) == n == len(set(p)) and all(abs(a) <= 45.0 for a in p)
    with pytest.raises(ValueError, match="n_views"):
        view_pans(0, 45.0)


def test_refine_frame_renders_distinct_views(monkeypatch, tiny_scene):
    """Regression: the pans were [0] + linspace(-45, 45, 5), which renders the MLE view twice
    (its matches counted twice in RANSAC, the acceptance and the most-inliers choice)."""
    win = tiny_window(tiny_scene, n=1)
    seen = []

    def spy(caster, T, intr):
        seen.append(state_from_pose(T)[1])
        shape = (intr.height, intr.width)
        return np.zeros(shape + (3,), np.uint8), np.full(shape, np.inf, np.float32)

    monkeypatch.setattr(refine, "render_view", spy)
    fr = refine_frame(tiny_scene.caster, win.frames[0].rgb, win.intrinsics, win.gt(0), CFG)
    assert not fr.accepted  # blank renders: nothing to match
    yaw0 = state_from_pose(win.gt(0))[1]
    pans = np.degrees(np.angle(np.exp(1j * (np.array(seen) - yaw0))))
    assert len(pans) == CFG.n_views
    assert len(np.unique(np.round(pans, 3))) == CFG.n_views, pans  # old code: 0 twice
    assert np.allclose(pans, view_pans(CFG.n_views, CFG.yaw_range_deg), atol=1e-6)


# ------------------------------------------------------------------------------------------
# PnP on queries rendered from the map


@pytest.fixture(scope="module")
def studio():
    """(map caster, half-resolution intrinsics, GT poses, map renders) of studio/seq0 frames."""
    if not (ROOT / "studio").is_dir():
        pytest.skip("sample scenes not built")
    root = SampleRoot(ROOT)
    pr = pairings(root, ["studio"])[0]
    win = make_window(root, pr, "seq0", 0, 6)
    caster = root.scene_graph(pr.map_scene).caster
    intr = win.intrinsics.scaled(320, 180)
    gts = [win.gt(k) for k in range(len(win))]
    return SimpleNamespace(caster=caster, intr=intr, gts=gts,
                           query=lambda k: render_view(caster, gts[k], intr)[0])


def _perturbed(T, dxy, dyaw_deg):
    xyz, yaw, tilt = state_from_pose(T)
    return pose_from_state(xyz[None] + np.array([[dxy, -dxy / 2, 0.0]]), [yaw + np.radians(dyaw_deg)],
                           tilt)[0].astype(float)


def test_refine_frame_corrects_a_perturbation(studio):
    gt = studio.gts[3]
    T0 = _perturbed(gt, 0.3, 6.0)  # 0.34 m, 6°
    fr = refine_frame(studio.caster, studio.query(3), studio.intr, T0, CFG, seed=0)
    pe, re = pose_errors(fr.world_from_cam, gt)
    # Measured: 0.033 m, 0.55° with 55 of 105 matches. Not exact on exact data: keypoints on
    # the flat-coloured map sit on object (depth) edges, and the nearest-pixel lift puts some
    # on the wrong side (from the GT pose itself the solve lands 1.2 cm off at this size).
    assert fr.accepted and fr.reason == "accepted", fr
    assert pe < 0.05 and re < 0.8, (pe, re)
    assert fr.inliers >= CFG.min_inliers and fr.inliers >= CFG.min_inlier_ratio * fr.matches


def test_acceptance_rejects_a_correction_beyond_the_bound(studio):
    """A PnP pose 0.88 m from the filter pose is beyond RefineConfig.max_correction_m (0.75 m,
    the guard against a confident wrong match): rejected, the filter pose kept unchanged. With
    the bound raised the same solve is accepted, so the bound alone rejected it."""
    T0 = _perturbed(studio.gts[3], 0.8, 0.0)
    fr = refine_frame(studio.caster, studio.query(3), studio.intr, T0, CFG, seed=0)
    assert not fr.accepted and fr.reason.startswith("correction"), fr
    assert np.array_equal(fr.world_from_cam, T0)
    loose = dataclasses.replace(CFG, max_correction_m=2.0)
    fl = refine_frame(studio.caster, studio.query(3), studio.intr, T0, loose, seed=0)
    assert fl.accepted and np.linalg.norm(fl.world_from_cam[:3, 3] - T0[:3, 3]) > CFG.max_correction_m, fl


def test_acceptance_rejects_wrong_matches(studio):
    """A mirrored query (a view of no place in the room) still gives ratio-test matches; PnP
    fits a few of them (20 of 76 measured) and the inlier floor (30) rejects the pose. A
    noise image gives almost no matches at all. Both keep the filter pose."""
    T0 = studio.gts[3]
    mirrored = np.ascontiguousarray(studio.query(3)[:, ::-1])
    fr = refine_frame(studio.caster, mirrored, studio.intr, T0, CFG, seed=0)
    assert not fr.accepted and 0 < fr.inliers < CFG.min_inliers and fr.matches > CFG.min_inliers, fr
    assert np.array_equal(fr.world_from_cam, T0)
    noise = np.random.default_rng(0).integers(0, 256, (180, 320, 3), dtype=np.uint8)
    fn = refine_frame(studio.caster, noise, studio.intr, T0, CFG, seed=0)
    assert not fn.accepted and fn.reason.startswith("too few matches"), fn
    assert np.array_equal(fn.world_from_cam, T0)


# ------------------------------------------------------------------------------------------
# refine_window: which frame wins, and the carry to the last frame


@pytest.fixture(scope="module")
def window_loc(tiny_scene):
    """A rendered window whose odometry is exact up to a fixed rigid offset (odom_from_cam =
    G @ world_from_cam_gt), so the poses refine_window must produce are known in closed form."""
    win = tiny_window(tiny_scene, n=4)
    # No semantic check here: these fakes test the choice and the carry (a stand-in caster
    # cannot cast); the check has its own tests below, on a real localizer.
    cfg = dataclasses.replace(preset("paper"), refine=dataclasses.replace(CFG, frames="all", semantic_check=False),
                              seed=0)
    caster = SimpleNamespace(threads=1)
    return SimpleNamespace(config=cfg, window=win, caster=caster)


def _fake_refine(outcomes, seen):
    """refine_frame stand-in: records the pose it is asked around; returns outcomes[j]
    (inliers, accepted, pose function of the initial pose)."""
    def fake(caster, rgb, intr, T0, cfg, seed=0):
        j = seed  # refine_window seeds frame j with config.seed + j, and config.seed is 0
        seen[j] = np.asarray(T0, float)
        inliers, accepted, f = outcomes[j]
        reason = "accepted" if accepted else "rejected"
        return FrameRefinement(f(T0) if accepted else T0, inliers, 100, accepted, reason)
    return fake


def test_refine_window_carries_the_best_accepted_frame(monkeypatch, window_loc):
    loc, win = window_loc, window_loc.window
    L = len(win)
    gts = [win.gt(k) for k in range(L)]
    # A world-frame offset W applied to frame 1's pose must reach the last frame as W @ GT_last
    # (W GT_1 · O_1⁻¹ O_3 with O_k = G GT_k), whatever the odometry frame G.
    W = pose_from_state([[0.12, -0.07, 0.03]], [0.04], np.eye(3))[0].astype(float)
    outcomes = {0: (40, True, lambda T: T),
                1: (90, True, lambda T: W @ T),
                2: (500, False, lambda T: T),  # most inliers, but rejected: must not win
                3: (60, True, lambda T: T)}
    seen = {}
    monkeypatch.setattr(refine, "refine_frame", _fake_refine(outcomes, seen))
    state = SimpleNamespace(round_mles=[gts[-1]])
    out = refine_window(loc, state)
    # The last MLE went back to every frame through the odometry: exact here (4-DoF motion, gravity tilt).
    for j in range(L):
        assert np.allclose(seen[j], gts[j], atol=1e-5), j
    assert out.accepted and out.best_frame == 1 and out.inliers == 90
    assert [p[0] for p in out.per_frame] == list(range(L))
    assert np.allclose(out.world_from_cam, W @ gts[-1], atol=1e-6)
    # Not the filter's own last pose: the offset came through the carry.
    assert not np.allclose(out.world_from_cam, gts[-1], atol=1e-3)


def test_refine_window_keeps_the_filter_pose_when_nothing_is_accepted(monkeypatch, window_loc):
    loc, win = window_loc, window_loc.window
    outcomes = {j: (1000, False, lambda T: T) for j in range(len(win))}
    monkeypatch.setattr(refine, "refine_frame", _fake_refine(outcomes, {}))
    last = _perturbed(win.gt(len(win) - 1), 0.2, 4.0)
    out = refine_window(loc, SimpleNamespace(round_mles=[last]))
    assert not out.accepted and out.best_frame == -1 and np.array_equal(out.world_from_cam, last)


@pytest.fixture(scope="module")
def studio_loc():
    """A real localizer on studio/seq2@10 (L=10; simulated encoder, exact labels), PnP on all frames."""
    from sg2loc.core.encoders import SimulatedEncoder
    from sg2loc.core.localizer import Localizer
    from sg2loc.io.datasets.pairing import Pairing

    root = SampleRoot(ROOT)
    sg = root.scene_graph("studio")
    win = make_window(root, Pairing("studio", "studio", np.eye(4)), "seq2", 10, 10)
    cfg = dataclasses.replace(preset("paper"), refine=dataclasses.replace(CFG, frames="all"), seed=0)
    return Localizer(sg, win, SimulatedEncoder(sg, (16, 9)), cfg)


def _off(T, shift, yaw_deg):
    p, y, tilt = state_from_pose(T)
    return pose_from_state((p + np.asarray(shift, float))[None], [y + np.radians(yaw_deg)], tilt)[0].astype(float)


def _semantic_outcomes(loc, wrong_frames, right_frame):
    """PnP stand-ins for every frame: ``wrong_frames`` return the true pose moved 0.3 m and
    8° (a wrong basin that SIFT could match on a repetitive map) with many inliers;
    ``right_frame`` returns the true pose with fewer; the rest are rejected."""
    win = loc.window
    out = {j: (5, False, lambda T: T) for j in range(len(win))}
    for j in wrong_frames:
        out[j] = (300 + j, True, lambda T, j=j: _off(win.gt(j), (0.21, -0.21, 0.0), 8.0))
    if right_frame is not None:
        out[right_frame] = (60, True, lambda T, j=right_frame: win.gt(j))
    return out


def test_pnp_pose_that_explains_the_labels_worse_is_refused(monkeypatch, studio_loc):
    """The accepted PnP frame with the most inliers carries a pose 0.3 m / 8° off: the window's
    semantic score falls, so the next accepted frame (the true pose, fewer inliers) wins; with
    the check off the wrong pose would win (the failure this rule exists for)."""
    loc = studio_loc
    L = len(loc.window)
    last = _off(loc.window.gt(L - 1), (0.035, 0.035, 0.0), 1.0)  # the filter: 5 cm, 1° off
    monkeypatch.setattr(refine, "refine_frame", _fake_refine(_semantic_outcomes(loc, [3, 5], L - 1), {}))
    out = refine_window(loc, SimpleNamespace(round_mles=[last]))
    assert out.accepted and out.best_frame == L - 1 and out.inliers == 60, out.reason
    pe, re = pose_errors(out.world_from_cam, loc.window.gt(L - 1))
    assert pe < 1e-4 and re < 1e-3
    assert out.semantic_after >= out.semantic_before - CFG.semantic_tolerance
    assert "2 frame(s) with more inliers lowered it" in out.reason

    off = loc.with_config(dataclasses.replace(loc.config, refine=dataclasses.replace(loc.config.refine,
                                                                                    semantic_check=False)))
    plain = refine_window(off, SimpleNamespace(round_mles=[last]))
    assert plain.accepted and plain.best_frame == 5
    assert pose_errors(plain.world_from_cam, loc.window.gt(L - 1))[0] > 0.25
    assert np.isnan(plain.semantic_before)


def test_pnp_keeps_the_filter_pose_when_every_accepted_pose_lowers_the_score(monkeypatch, studio_loc):
    loc = studio_loc
    L = len(loc.window)
    last = _off(loc.window.gt(L - 1), (0.035, 0.035, 0.0), 1.0)
    monkeypatch.setattr(refine, "refine_frame", _fake_refine(_semantic_outcomes(loc, [2, 7], None), {}))
    out = refine_window(loc, SimpleNamespace(round_mles=[last]))
    assert not out.accepted and out.best_frame == -1 and np.array_equal(out.world_from_cam, last)
    assert "semantic score fell" in out.reason and out.semantic_after < out.semantic_before - CFG.semantic_tolerance
