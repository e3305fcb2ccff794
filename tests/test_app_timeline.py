"""Branches, rewind and A/B compare of a session, the timeline/inspector/teaching helpers,
and augmented MCL in the localizer (no browser)."""

from __future__ import annotations

import numpy as np
import pytest

from app.session import Session, SessionError, SessionSpec
from app.viewer.plots import compare_errors
from app.viewer.teaching import LESSONS, distinct_particles, explain, weight_modes
from sg2loc.core.config import ConfigError, preset, with_overrides
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.core.geometry import relative_motion
from sg2loc.experiments.inspect import inspect_pose, likelihood_rank
from conftest import tiny_learned_options



@pytest.fixture(scope="module")
def root(tiny_root):  # noqa: F811
    return SampleRoot(tiny_root)


@pytest.fixture
def session(root):
    s = Session(root, SessionSpec(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False}), learned=tiny_learned_options())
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


def test_compare_series():
    class S:
        def __init__(self, e):
            self.pos_error = e
    b = compare_errors(np.array([0.0, 1.0, 1.5, 2.0, 3.0]), [S(None), S(1.0), S(0.5)])
    assert np.isnan(b[0]) and b[1] == 1.0 and b[3] == 0.5 and np.isnan(b[4])


def test_teaching_explains_with_live_numbers(session):
    s = session
    s.step("frame").result()
    s.step("phase").result()
    hist = s.snapshots()
    upd, res = hist[1], hist[2]
    t = explain(upd, res, s.config, 4)
    assert "Resample" in t and f"{res.n_particles}" in t and f"{upd.ess:.0f}" in t
    t = explain(hist[0], upd, s.config, 4)
    assert "ESS" in t and f"{upd.ess:.0f}" in t and "σ = " in t
    nm = len(weight_modes(upd.state.particles))  # the modes of the weights, counted
    assert ("**one** mode" in t) if nm == 1 else (f"**{nm}** separated modes" in t)
    t = explain(upd, res, s.config, 4)
    assert f"**{distinct_particles(res.state.particles)}** distinct" in t
    assert [ls.key for ls in LESSONS] == ["depletion", "ambiguity", "symmetry"]
    assert {ls.scene for ls in LESSONS} == {"office", "symmetric"}


def test_augmented_mcl_config_and_injection(root):
    with pytest.raises(ConfigError, match="alpha_fast must be > alpha_slow"):
        with_overrides(preset("ci"), {"resample.alpha_slow": 0.2, "resample.alpha_fast": 0.1})
    off = Session(root, SessionSpec(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False}), learned=tiny_learned_options())
    on = Session(root, SessionSpec(scene="tiny", length=4, preset="ci", overrides={
        "refine.enabled": False, "resample.alpha_slow": 0.001, "resample.alpha_fast": 0.9}), learned=tiny_learned_options())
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


@pytest.fixture
def viewer(root):
    import contextlib
    import io

    import viser

    from app.viewer import Viewer

    with contextlib.redirect_stdout(io.StringIO()):
        srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    s = Session(root, SessionSpec(scene="tiny", length=4, preset="ci", overrides={"refine.enabled": False}), learned=tiny_learned_options())
    v = Viewer(srv, s, client=None)
    yield v
    v.close()
    s.close()
    srv.stop()


def test_rewound_status_describes_the_shown_snapshot(viewer):
    v, s = viewer, viewer.session
    s.step("round").result()
    v.show_index(3)
    shown = s.snapshot(3)
    assert v._shown == (3, shown) and v.cursor == 3
    st = v.status.content
    assert f"viewing snapshot 3 of {s.n_snapshots - 1}" in st
    assert f"phase **{shown.phase}** (then: {shown.state.next_phase})" in st
    assert f"frame **{shown.frame + 1}/4**" in st and f"step {shown.step}:" in st
    assert "(next:" not in st  # not the live filter's next phase
    s.step("phase").result()  # the filter goes on; the shown snapshot stays
    assert v._shown[1] is shown and f"(then: {shown.state.next_phase})" in v.status.content
    v.show_index(None)
    assert v.cursor is None and f"(next: {s.state.next_phase})" in v.status.content


def test_reset_and_reopen_say_which_branches_they_drop(viewer):
    v, s = viewer, viewer.session
    s.step("frame").result()
    s.fork(1, overrides={"observation.sigma": 0.4}).result()
    s.fork(0).result()
    assert len(s.branch_list()) == 3
    s.reset().result()
    assert s.log[-1]["event"] == "reset" and s.log[-1]["dropped_branches"] == ["main", "fork 1"]
    assert v.notices[-1][0] == "Branches dropped" and "(main, fork 1)" in v.notices[-1][1]
    assert len(s.branch_list()) == 1 and v.timeline.branch.options == ("main",)
    n = len(v.notices)
    s.reset().result()  # nothing to drop: no notice
    assert len(v.notices) == n and s.log[-1]["dropped_branches"] == []
    s.fork(0).result()
    s.open(length=3).result()
    assert s.log[-1]["event"] == "open" and s.log[-1]["dropped_branches"] == ["main"]
    assert "Opening another window removed" in v.notices[-1][1]
    assert "dropped branches main" in v.history.content


def test_parameters_changed_while_rewound_wait_for_the_rerun(viewer):
    v, s = viewer, viewer.session
    s.step("round").result()
    old = s.snapshots()
    sigma0 = s.config.observation.sigma
    v.show_index(4)
    v.controls.widgets["observation.sigma"].value = 0.05  # as a user's edit (fires on_update)
    assert s.submit(lambda: s.config.observation.sigma).result() == sigma0  # branch A keeps its σ
    assert v.timeline.pending["overrides"] == {"observation.sigma": 0.05}
    assert "observation.sigma 0.05" in v.timeline.pending_md.content
    v.timeline.btn_fork.value = True  # "Re-run from here"
    bid = s.submit(lambda: s.branch_id).result()
    assert bid == 1 and s.config.observation.sigma == 0.05 and s.n_snapshots == 5
    assert all(a is b for a, b in zip(s.snapshots(), old[:5]))
    labels = [b["label"] for b in s.branch_list()]
    assert labels[1] == f"fork 1 (from frame {s.branches[1].snapshots[4].frame + 1} · snapshot 4 of main: observation.sigma {sigma0:g}→0.05)"
    assert v.timeline.pending == {} and v.timeline.pending_md.content == ""
    s.switch_branch(0).result()
    assert s.config.observation.sigma == sigma0 and s.snapshots() == old
    # Held changes and "Live": they apply to the current branch.
    v.show_index(2)
    v.controls.widgets["observation.sigma"].value = 0.3
    v.timeline.btn_live.value = True
    assert v.cursor is None
    assert s.submit(lambda: s.config.observation.sigma).result() == 0.3


def test_teaching_mode_marks_the_weight_modes_in_3d(viewer):
    v, s = viewer, viewer.session
    upd = s.step("phase").result()  # the first update
    assert not any(h.visible for h in v.teaching.mode_labels)  # teaching mode is off
    v.teaching.on.value = True  # redraws
    modes = weight_modes(upd.state.particles)
    shown = [h for h in v.teaching.mode_labels if h.visible]
    assert len(shown) == min(len(modes), 4) >= 1
    i, mass = modes[0]
    assert shown[0].text == f"mode 1 · {mass:.0%}"
    assert np.allclose(shown[0].position, upd.state.particles.xyz[i] + [0, 0, 0.35], atol=1e-5)
    assert "ESS fell" in v.explain_md.content or "ESS rose" in v.explain_md.content
    v.teaching.on.value = False
    assert not any(h.visible for h in v.teaching.mode_labels) and v.explain_md.content == ""
