"""Branches, rewind and A/B compare of a session, the timeline/inspector/teaching helpers,
and augmented MCL in the localizer (no browser)."""

from __future__ import annotations

import numpy as np
import pytest

from app.session import Session, SessionError, SessionSpec, teleported_window
from app.viewer.plots import add_cursor, compare_errors
from app.viewer.teaching import LESSONS, explain
from sg2loc.config import ConfigError, preset, with_overrides
from sg2loc.datasets.native import SampleRoot
from sg2loc.geometry import relative_motion
from sg2loc.inspect import inspect_pose, likelihood_rank

from test_app_support import tiny_root  # noqa: F401  (fixture)


@pytest.fixture(scope="module")
def root(tiny_root):  # noqa: F811
    return SampleRoot(tiny_root)


@pytest.fixture
def session(root):
    s = Session(root, SessionSpec(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False}))
    yield s
    s.close()


def same_particles(a, b) -> bool:
    return np.array_equal(a.xyz, b.xyz) and np.array_equal(a.weight, b.weight)


def test_fork_keeps_old_branch_and_resumes_from_snapshot_state(session):
    s = session
    s.step("all").result()
    old = s.snapshots()
    bid = s.fork(4, overrides={"observation.sigma": 0.5}).result()
    assert s.branch_id == bid and s.n_snapshots == 5
    assert all(a is b for a, b in zip(s.snapshots(), old[:5]))  # shared prefix, same objects
    assert s.config.observation.sigma == 0.5
    assert s.state is old[4].state  # rewind: the current state is the stored snapshot's
    nxt = s.step("phase").result()
    assert nxt.step == old[5].step and nxt.phase == old[5].phase
    s.step("all").result()
    new = s.snapshots()
    # A different sigma gives different weights after the next update, same RNG stream before.
    assert any(not same_particles(a, b) for a, b in zip(new[5:], old[5:]))
    # The old branch is untouched and comes back with its parameters.
    s.switch_branch(0).result()
    assert s.branch_id == 0 and s.config.observation.sigma == preset("ci").observation.sigma
    assert s.snapshots() == old
    labels = [b["label"] for b in s.branch_list()]
    assert len(labels) == 2 and "observation.sigma" in labels[1]


def test_fork_with_same_parameters_replays_identically(session):
    s = session
    s.step("all").result()
    old = s.snapshots()
    s.fork(3).result()
    s.step("all").result()
    new = s.snapshots()
    assert len(new) == len(old)
    for a, b in zip(old, new):
        assert same_particles(a, b) and a.phase == b.phase


def test_fork_from_start_and_bad_requests(session):
    s = session
    s.step("frame").result()
    bid = s.fork(None, overrides={"motion.sigma_trans": 0.1}).result()
    assert s.branch_id == bid and s.n_snapshots == 1 and s.snapshots()[0].phase == "init"
    with pytest.raises(SessionError, match="no snapshot 99"):
        s.fork(99).result()
    with pytest.raises(SessionError, match="no branch 7"):
        s.switch_branch(7).result()
    with pytest.raises(SessionError, match="seed"):
        s.fork(0, overrides={"seed": 3})


def test_compare_runs_b_in_lockstep_with_the_same_seed(session):
    s = session
    s.step("frame").result()
    cid = s.compare(overrides={"observation.sigma": 0.6}).result()
    b = s.compare_snapshots()
    assert s.compare_id == cid and len(b) == s.n_snapshots
    assert same_particles(b[0], s.snapshots()[0])  # same seed, same init
    s.step("frame").result()
    assert len(s.compare_snapshots()) == s.n_snapshots
    assert s.branch_id == 0 and s.config.observation.sigma != 0.6  # A keeps its own config
    s.stop_compare().result()
    assert s.compare_id is None


def test_kidnap_reinit_pose_and_teleport(session, root):
    s = session
    s.step("frame").result()
    n0 = s.n_snapshots
    snap = s.reinit_global().result()
    assert s.n_snapshots == n0 + 1 and snap.phase == "reinit" and s.state.next_phase == "update"
    xyz = np.array([1.0, 1.2, 1.6])
    snap = s.set_pose(xyz, 0.3, edge=0.4).result()
    assert np.all(np.abs(snap.xyz - xyz) <= 0.2 + 1e-6)
    s.step("phase").result()  # update
    s.teleport(0).result()
    w = s.window
    k = s.state.frame
    assert len(w) == 4 and np.allclose(w.frames[k + 1].world_from_cam_gt, s.root.sequence("tiny", "walk").frame(0).world_from_cam_gt)
    assert np.allclose(relative_motion(w.frames[k].odom_from_cam, w.frames[k + 1].odom_from_cam), 0, atol=1e-6)
    assert s.segments[-1] == ("walk", 0, 4 - k - 1)
    with pytest.raises(SessionError, match="cannot take"):
        s.teleport(5).result()


def test_inspect_pose_matches_the_filter_scores(session):
    s = session
    snap = s.step("frame").result()  # an update
    st = snap.state
    i = int(np.argmax(st.particles.log_w))
    T = s.loc._poses_of(st.particles, [i], snap.frame)[0]
    ins = inspect_pose(s.loc, T, snap.frame, snap.round)
    assert ins.log_likelihood == pytest.approx(float(st.last_scores.log_likelihood[i]), rel=1e-5, abs=1e-5)
    assert ins.semantic == pytest.approx(float(st.last_scores.semantic[i]), abs=1e-6)
    assert ins.labels.shape == snap.rendered_labels_mle.shape
    assert np.array_equal(ins.labels, snap.rendered_labels_mle)
    assert likelihood_rank(ins.log_likelihood, st.last_scores.log_likelihood)[0] >= 1
    assert likelihood_rank(0.0, None) is None


def test_cursor_and_compare_series():
    x = np.arange(5.0)
    cols = add_cursor([x, x * 2], 2)
    assert len(cols) == 3 and len(cols[0]) == 7
    assert np.all(np.diff(cols[0]) >= 0)
    assert list(cols[2][2:5]) == [-1.0, 1.5, -1.0] and cols[0][3] == 2.0
    assert np.allclose(cols[1][2:5], 4.0)

    class S:
        def __init__(self, e):
            self.pos_error = e
    b = compare_errors(np.array([0.0, 1.0, 1.5, 2.0, 3.0]), [S(None), S(1.0), S(0.5)])
    assert np.isnan(b[0]) and b[1] == 1.0 and b[3] == 0.5 and np.isnan(b[4])


def test_teaching_explains_with_live_numbers(session):
    s = session
    s.step("frame").result()
    snaps = s.step("phase").result(), None
    hist = s.snapshots()
    upd, res = hist[1], hist[2]
    t = explain(upd, res, s.config, 4)
    assert "Resample" in t and f"{res.n_particles}" in t and f"{upd.ess:.0f}" in t
    t = explain(hist[0], upd, s.config, 4)
    assert "ESS" in t and f"{upd.ess:.0f}" in t and "σ = " in t
    assert len(LESSONS) == 3 and {ls.scene for ls in LESSONS} == {"studio_rescan", "office", "symmetric"}


def test_augmented_mcl_config_and_injection(root):
    with pytest.raises(ConfigError, match="alpha_fast must be > alpha_slow"):
        with_overrides(preset("ci"), {"resample.alpha_slow": 0.2, "resample.alpha_fast": 0.1})
    off = Session(root, SessionSpec(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False}))
    on = Session(root, SessionSpec(scene="tiny", length=4, preset="ci", overrides={
        "refine.enabled": False, "resample.alpha_slow": 0.001, "resample.alpha_fast": 0.9}))
    try:
        off.step("all").result()
        # A kidnap drops the likelihood: the fast average falls below the slow one -> injection.
        on.step("frame").result()
        on.step("phase").result()  # resample
        on.step("phase").result()  # predict
        on.set_pose([0.3, 0.3, 1.6], 3.0, edge=0.2).result()
        on.step("phase").result()  # update far from the truth
        st = on.state
        assert st.w_slow > 0 and st.w_fast > 0
        on.step("all").result()
        assert any(s.state.injected > 0 for s in on.snapshots() if s.phase == "resample")
        assert all(s.state.injected == 0 for s in off.snapshots())
    finally:
        off.close()
        on.close()
