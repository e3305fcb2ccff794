"""app.session.kidnap: teleported windows, window segments and the Kidnap collaborator
(teleport, pose estimate, global re-init) driven directly on the session's worker."""

from __future__ import annotations

import numpy as np
import pytest

from app.session import SessionError
from app.session.kidnap import Kidnap, cut_segments, teleported_window
from sg2loc.core.geometry import relative_motion
from sg2loc.experiments.windows import make_window

from conftest import on_worker
from session_aliases import root, session  # noqa: F401


def test_a_teleported_window_keeps_the_true_poses_and_hides_the_jump(session, root):
    win = make_window(root, session.pairing, "walk", 0, 4)
    other = make_window(root, session.pairing, "walk", 3, 3)
    t = teleported_window(win, 1, other)
    assert len(t) == 5 and t.keys == win.keys[:2] + other.keys
    assert all(a is b for a, b in zip(t.frames[:2], win.frames[:2]))
    for a, b in zip(t.frames[2:], other.frames):
        assert np.array_equal(a.world_from_cam_gt, b.world_from_cam_gt)
    # No motion across the jump; the motion within the new part is the recorded one.
    assert np.allclose(relative_motion(t.frames[1].odom_from_cam, t.frames[2].odom_from_cam), 0, atol=1e-6)  # poses: 6 decimals
    for i in range(2):
        assert np.allclose(relative_motion(t.frames[2 + i].odom_from_cam, t.frames[3 + i].odom_from_cam),
                           relative_motion(other.frames[i].odom_from_cam, other.frames[i + 1].odom_from_cam),
                           atol=1e-6)
    # The true motion across the jump is not zero: the filter is really kidnapped.
    assert not np.allclose(relative_motion(t.frames[1].world_from_cam_gt, t.frames[2].world_from_cam_gt), 0)


def test_cut_segments_keeps_the_frames_before_the_jump():
    segs = [("a", 0, 3), ("b", 5, 4)]
    assert cut_segments(segs, 4) == [("a", 0, 3), ("b", 5, 1)]
    assert cut_segments(segs, 2) == [("a", 0, 2)]
    assert cut_segments(segs, 0) == []


def test_teleport_moves_the_window_and_rebuilds_the_localizer(session, root):
    s = session
    s.step("frame").result()
    k = s.state.frame
    old_loc = s.loc
    start, seq, n = s.kidnap.check_teleport(2, None)
    assert (start, seq, n) == (2, "walk", 6)
    segs = on_worker(s, lambda: s.kidnap.teleport(start, seq, n))
    rest = 4 - k - 1
    assert segs == s.segments == [("walk", 0, k + 1), ("walk", 2, rest)]
    assert len(s.window) == 4 and s.window.keys[k + 1] == make_window(root, s.pairing, "walk", 2, 1).keys[0]
    assert np.array_equal(s.window.frames[k + 1].world_from_cam_gt,
                          root.sequence("tiny", "walk").frame(2).world_from_cam_gt)
    assert s.loc is not old_loc and s.loc.window is s.window
    assert s.log[-1]["event"] == "teleport" and s.log[-1]["at_frame"] == k


def test_teleport_refuses_bad_targets_and_a_finished_round(session):
    s = session
    with pytest.raises(SessionError, match="has no sequence 'nope'") as e:
        s.kidnap.check_teleport(0, "nope")
    assert e.value.status == 404
    with pytest.raises(SessionError, match="start must be an integer"):
        s.kidnap.check_teleport("x", None)
    s.step("frame").result()
    with pytest.raises(SessionError, match="cannot take 3 from frame 5"):
        on_worker(s, lambda: s.kidnap.teleport(5, "walk", 6))
    s.step("all").result()
    with pytest.raises(SessionError, match="no frames left") as e:
        on_worker(s, lambda: s.kidnap.teleport(0, "walk", 6))
    assert e.value.status == 409


def test_check_pose_rejects_bad_estimates():
    c, yaw, edge, sig = Kidnap.check_pose([1, 2, 3], "0.5", 1, 0)
    assert c.shape == (3,) and (yaw, edge, sig) == (0.5, 1.0, 0.0)
    for bad in (([1, 2], 0, 0.6, 0.3), ([1, 2, "x"], 0, 0.6, 0.3), ([1, 2, 3], 0, 0.0, 0.3),
                ([1, 2, 3], 0, 0.6, -1), ([1, 2, np.nan], 0, 0.6, 0.3)):
        with pytest.raises(SessionError, match="a pose estimate needs"):
            Kidnap.check_pose(*bad)


def test_set_pose_puts_the_particles_in_the_cube_and_advances_the_rng(session):
    s = session
    s.step("frame").result()
    rng_before = s.state.rng_state
    n_before = len(s.state.particles)
    xyz = np.array([1.1, 1.3, 1.6])
    snap = on_worker(s, lambda: s.kidnap.set_pose(xyz, 0.2, 0.4, 0.1))
    assert snap.phase == "reinit" and s.latest() is snap
    assert np.all(np.abs(snap.xyz - xyz) <= 0.2 + 1e-6)
    rs = s.config.resample
    assert len(s.state.particles) == int(np.clip(n_before, rs.min_particles, rs.max_particles))
    assert s.state.rng_state != rng_before
    assert s.log[-1]["event"] == "pose_estimate" and s.log[-1]["xyz"] == [1.1, 1.3, 1.6]


def test_reinit_global_spreads_the_particles_over_the_floor_again(session):
    s = session
    s.step("frame").result()
    on_worker(s, lambda: s.kidnap.set_pose(np.array([1.1, 1.3, 1.6]), 0.0, 0.2, 0.0))
    tight = np.ptp(s.latest().xyz[:, :2], axis=0)
    snap = on_worker(s, s.kidnap.reinit_global)
    wide = np.ptp(snap.xyz[:, :2], axis=0)
    assert snap.phase == "reinit" and np.all(wide > 5 * tight)
    assert s.log[-1]["event"] == "reinit_global"
