"""Explorer sessions and viewer panels without a browser: a viser server in-process, the
viewer built on the server itself (as a client would get it), handles checked after steps."""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest

from app.session import Session, SessionError, SessionManager, SessionSpec
from app.viewer import Viewer, history_text, status_text
from app.viewer.common import colorbar, pose_to_viser, weight_values
from app.viewer.plots import series_from_history

from conftest import wait_for, tiny_learned_options




@pytest.fixture(scope="module")
def root(tiny_sample_root):
    return tiny_sample_root


@pytest.fixture(scope="module")
def server(viser_server):
    return viser_server


@pytest.fixture
def session(panel_session):
    return panel_session


@pytest.fixture
def viewer(panel_viewer):
    return panel_viewer


# ---- session ---------------------------------------------------------------------------
def test_session_starts_initialised_and_steps_by_unit(session):
    assert session.n_snapshots == 1 and session.latest().phase == "init"
    s = session.step("phase").result(timeout=30)
    assert s.phase == "update" and s.frame == 0
    s = session.step("frame").result(timeout=30)
    assert s.phase == "update" and s.frame == 1
    s = session.step("round").result(timeout=30)
    assert s.phase == "update" and s.frame == len(session.window) - 1 and s.state.next_phase == "reinit"
    s = session.step("all").result(timeout=60)
    assert s.done
    n = session.n_snapshots
    assert session.step("phase").result(timeout=10).done and session.n_snapshots == n  # done stays done


def test_session_matches_the_library_run(root, session):
    """The session's snapshots are the localizer's own stream (same seed, same config)."""
    session.step("all").result(timeout=60)
    ref = list(session.loc.run(seed=session.seed))
    got = session.snapshots()
    assert [s.phase for s in got] == [s.phase for s in ref]
    assert np.allclose(got[-1].mle_pose, ref[-1].mle_pose)


def test_config_change_applies_from_next_step_and_is_logged(session):
    before = session.step("phase").result(timeout=30)
    session.configure(overrides={"observation.sigma": 1.5}, source="test").result(timeout=10)
    assert session.config.observation.sigma == 1.5
    entry = [e for e in session.log if e["event"] == "config"][-1]
    assert entry["changes"] == {"observation.sigma": [0.2, 1.5]} and entry["step"] == before.step
    assert session.overrides() == {"refine.enabled": False, "observation.sigma": 1.5}
    # A preset replaces every override.
    session.configure(preset="teaching", source="test").result(timeout=10)
    assert session.spec.preset == "teaching" and session.overrides() == {}


def test_bad_config_is_refused_and_changes_nothing(session):
    with pytest.raises(SessionError, match="observation.sigma must be > 0"):
        session.configure(overrides={"observation.sigma": 0})
    with pytest.raises(SessionError, match="unknown setting"):
        session.configure(overrides={"observation.nope": 1})
    with pytest.raises(SessionError, match="encoder.accuracy"):
        session.configure(encoder={"accuracy": 2})
    assert session.config.observation.sigma == 0.2


def test_encoder_change_rebuilds_the_encoder(session):
    # the oracle's knobs: asked for explicitly (the learned encoder is the default)
    session.configure(encoder={"kind": "simulated", "accuracy": 0.2, "same_class_share": 0.9}).result(timeout=10)
    assert session.encoder.config.accuracy == 0.2 and session.encoder.config.same_class_share == 0.9
    e = session.log[-1]
    assert e["encoder"]["accuracy"] == [0.6, 0.2] and e["encoder"]["kind"] == ["learned", "simulated"]


def test_reset_with_seed_and_reopen(session):
    session.step("frame").result(timeout=30)
    s = session.reset(seed=7).result(timeout=30)
    assert s.phase == "init" and session.n_snapshots == 1 and session.seed == 7
    s = session.open(start=1, length=3).result(timeout=30)
    assert len(session.window) == 3 and session.spec.start == 1 and s.phase == "init"
    assert session.seed == 7 and session.overrides().get("refine.enabled") is False
    with pytest.raises(SessionError, match="cannot take 10 from frame 0"):
        session.open(start=0, length=10)
    with pytest.raises(SessionError, match="unknown scene"):
        session.open(scene="nope")


def test_play_and_pause(session):
    session.play(speed=30).result(timeout=10)
    wait_for(lambda: session.n_snapshots >= 4, what="playing")
    session.pause().result(timeout=10)
    n = session.n_snapshots
    time.sleep(0.3)
    assert session.n_snapshots == n and not session.playing


def test_a_failing_step_is_reported_and_the_session_survives(session, monkeypatch):
    loc = session.loc

    def boom(state):
        raise RuntimeError("injected\nsecond line")

    monkeypatch.setattr(loc, "step", boom)
    with pytest.raises(SessionError) as ei:
        session.step("phase").result(timeout=10)
    assert "injected" in ei.value.message and "\n" not in ei.value.message and ei.value.status == 409
    assert session.log[-1]["event"] == "error" and session.last_error
    monkeypatch.undo()
    assert session.step("phase").result(timeout=30).phase == "update"


def test_manager_caps_sessions(root):
    m = SessionManager(root, max_sessions=2, learned=tiny_learned_options())
    a = m.create(SessionSpec(scene="tiny", preset="ci"))
    m.create(SessionSpec(scene="tiny", preset="ci"))
    with pytest.raises(SessionError, match="the explorer is full: 2 of 2") as ei:
        m.create(SessionSpec(scene="tiny", preset="ci"))
    assert ei.value.status == 429
    m.delete(a.id)
    m.create(SessionSpec(scene="tiny", preset="ci"))
    with pytest.raises(SessionError, match="no session"):
        m.get("zzz")
    m.close_all()
    assert len(m) == 0


# ---- panels ----------------------------------------------------------------------------
def test_viewer_draws_the_first_snapshot(viewer, session):
    snap = session.latest()
    pc = viewer.particles.cloud
    assert pc.points.shape == snap.xyz.shape and pc.points.dtype == np.float32
    assert np.allclose(pc.points, snap.xyz)
    assert pc.colors.shape == (len(snap.xyz), 3) and pc.visible
    assert f"showing **{len(snap.xyz)}** of **{snap.n_particles}**" in viewer.particles.count_md.content
    pos, wxyz = pose_to_viser(snap.gt_pose)
    assert np.allclose(viewer.cameras.gt_frustum.position, pos) and viewer.cameras.gt_frustum.visible
    assert not viewer.cameras.mle_frustum.visible  # no estimate before the first update
    assert "phase **init**" in viewer.status.content
    n_obj = len(session.graph.objects)
    assert len(viewer.map.meshes) == n_obj
    assert viewer.map.meshes[2].visible is False  # the ceiling is hidden by default
    assert len(viewer.map.nodes) == 3 and viewer.map.edges is not None  # table, chair, cabinet


def test_viewer_updates_handles_in_place_on_steps(viewer, session):
    pc = viewer.particles.cloud
    handle_ids = (id(pc), id(viewer.cameras.mle_frustum), id(viewer.plots.errors))
    session.step("frame").result(timeout=30)  # scores frame 0
    s = session.step("frame").result(timeout=30)  # resample, predict, update frame 1
    assert s.frame == 1
    wait_for(lambda: viewer.renders >= session.n_snapshots, what="render")
    assert (id(viewer.particles.cloud), id(viewer.cameras.mle_frustum), id(viewer.plots.errors)) == handle_ids
    assert np.allclose(pc.points, s.xyz)
    # Colours follow the weights: the heaviest particle (first) has the top colour.
    vals, _ = weight_values(s.weight, "log")
    assert vals[0] == vals.max()
    assert np.allclose(viewer.cameras.mle_frustum.position, s.mle_pose[:3, 3])
    x = viewer.plots.errors.data[0]
    assert len(x) == sum(sn.phase == "update" for sn in session.snapshots()) and np.allclose(viewer.plots.errors.data[1][-1], s.pos_error)
    assert np.allclose(viewer.plots.particles.data[2][-1], s.ess)
    from app.viewer.images import IMAGE_WIDTH

    assert viewer.images.mle.image.shape[1] == viewer.images.predicted.image.shape[1] == IMAGE_WIDTH
    assert "agreeing with the render" in viewer.images.stats.content
    assert "table #10" in viewer.images.legend.content
    assert viewer.cameras.gt_path.visible  # two GT positions by frame 1
    assert f"frame **{s.frame + 1}/{len(session.window)}**" in viewer.status.content


def test_round_marks_and_search_box(viewer, session):
    session.step("round").result(timeout=30)
    s = session.step("phase").result(timeout=30)  # reinit
    wait_for(lambda: viewer.renders >= session.n_snapshots, what="render")
    assert s.phase == "reinit" and s.box is not None
    box = viewer.cameras.box
    assert box.visible and np.allclose(box.dimensions, (1.2, 1.2, 1.2))
    assert np.allclose(box.position, s.box[0])
    session.step("phase").result(timeout=30)  # round 2's first scored frame
    wait_for(lambda: viewer.renders >= session.n_snapshots, what="render")
    shade = viewer.plots.errors.data[3]
    n_upd = sum(sn.phase == "update" for sn in session.snapshots())
    assert shade[-1] == 1.0 and shade[0] == 0.0 and len(viewer.plots.errors.data[0]) == n_upd + 2
    session.step("all").result(timeout=60)
    wait_for(lambda: viewer.renders >= session.n_snapshots, what="render")
    assert not box.visible  # no search box once done


def test_multimode_draws_a_cube_per_seeded_mode(server, root):
    from app.api import snapshot_out

    s = Session(root, SessionSpec(scene="tiny", preset="ci", overrides={
        "rounds.reinit_modes": 8, "rounds.mode_pool": "round", "refine.enabled": False}), learned=tiny_learned_options())
    v = Viewer(server, s)
    try:
        s.step("round").result(timeout=30)
        snap = s.step("phase").result(timeout=30)  # reinit
        wait_for(lambda: v.renders >= s.n_snapshots, what="render")
        seeds = snap.state.round_seeds
        assert snap.phase == "reinit" and len(seeds) >= 2
        shown = [b for b in v.cameras.mode_boxes if b.visible]
        assert len(shown) == min(len(seeds) - 1, len(v.cameras.mode_boxes))
        for b, (c, _, _, _) in zip(shown, seeds[1:]):
            assert np.allclose(b.position, c) and np.allclose(b.dimensions, (1.2, 1.2, 1.2))
        modes = snapshot_out(snap, 0, 0)["box"]["modes"]
        assert [m["particles"] for m in modes] == [n for _, _, _, n in seeds]
        from app.viewer.teaching import explain
        prev = s.snapshots()[-2]
        text = explain(prev, snap, s.config, len(s.window))
        assert f"**{len(seeds)}** heaviest modes" in text and f"**{seeds[0][3]}** around the heaviest" in text
        s.step("all").result(timeout=60)
        wait_for(lambda: v.renders >= s.n_snapshots, what="render")
        assert not any(b.visible for b in v.cameras.mode_boxes)  # none once done
    finally:
        v.close()


def test_display_cap_is_honest(server, root):
    s = Session(root, SessionSpec(scene="tiny", preset="ci", overrides={"display_cap": 40, "refine.enabled": False}), learned=tiny_learned_options())
    v = Viewer(server, s)
    try:
        assert len(v.particles.cloud.points) == 40
        assert f"showing **40** of **{s.latest().n_particles}**" in v.particles.count_md.content
    finally:
        v.close()
        s.close()


def test_buttons_and_sliders_drive_the_session(viewer, session):
    c = viewer.controls
    c.btn_step.value = True  # a click
    wait_for(lambda: session.n_snapshots == 2, what="Step")
    assert session.latest().phase == "update"
    c.btn_frame.value = True
    wait_for(lambda: session.latest().frame == 1 and session.latest().phase == "update", what="Next frame")
    sigma = c.widgets["observation.sigma"]
    sigma.value = 0.45
    wait_for(lambda: session.config.observation.sigma == 0.45, what="sigma")
    wait_for(lambda: "observation.sigma 0.2 → 0.45" in viewer.history.content, what="history")
    c.widgets["encoder.accuracy"].value = 0.3
    wait_for(lambda: session.encoder_config.accuracy == 0.3, what="encoder accuracy")
    c.widgets["rounds.strides"].value = "20,8,4"  # a round more: box sizes grow with it
    wait_for(lambda: session.config.rounds.strides == (20, 8, 4), what="strides")
    assert len(session.config.rounds.box_sizes) == 2
    c.widgets["kld.delta"].value = 0.05
    wait_for(lambda: abs(session.config.resample.z_quantile - 1.6449) < 1e-3, what="delta")
    # A preset resets every widget to the preset's values (without logging each widget).
    n_log = len(session.log)
    c.preset.value = "teaching"
    wait_for(lambda: session.spec.preset == "teaching", what="preset")
    wait_for(lambda: sigma.value == 0.2 and c.widgets["rounds.strides"].value == "20,12", what="sync")
    assert len(session.log) == n_log + 1
    c.btn_reset.value = True  # Reset asks for a confirming second click
    c.btn_reset.value = True
    wait_for(lambda: session.n_snapshots == 1, what="reset")


def test_bad_widget_value_is_reported_and_reverted(viewer, session):
    c = viewer.controls
    c.widgets["resample.min_particles"].value = 20000  # > max_particles (600 in ci)
    wait_for(lambda: viewer.notices, what="notice")
    assert "min_particles" in viewer.notices[-1][1]
    wait_for(lambda: c.widgets["resample.min_particles"].value == 150, what="revert")


def test_view_toggles(viewer, session):
    mesh = viewer.map.meshes[10]  # the table
    inst = tuple(mesh.color)
    viewer.color_mode.value = "class"
    assert tuple(mesh.color) != inst
    viewer.color_mode.value = "RGB"
    assert tuple(mesh.color) == (150, 90, 40)
    assert not any(n.visible for n in viewer.map.nodes) and not viewer.map.edges.visible  # off by default
    viewer.show_graph.value = True
    assert all(n.visible for n in viewer.map.nodes) and viewer.map.edges.visible
    viewer.show_graph.value = False
    assert not any(n.visible for n in viewer.map.nodes) and not viewer.map.edges.visible
    viewer.walls.value = "hidden"
    assert not viewer.map.meshes[3].visible
    viewer.show_ceiling.value = True
    assert viewer.map.meshes[2].visible
    viewer.weight_scale.value = "rank"
    assert "rank" in str(viewer.particles._legend_key)
    viewer.show_ticks.value = False
    assert not viewer.particles.ticks.visible


def test_session_change_of_scene_window_rebuilds(viewer, session):
    c = viewer.controls
    c.length.value = 3
    wait_for(lambda: len(session.window) == 3, what="length")
    wait_for(lambda: viewer.controls.length.value == 3 and session.n_snapshots == 1, what="sync")
    assert "opened tiny/walk frames 0+3" in viewer.history.content


# ---- pure helpers ----------------------------------------------------------------------
def test_weight_scales_and_colorbar():
    w = np.array([0.5, 0.3, 1e-3, 1e-9])
    v, (lo, hi) = weight_values(w, "log")
    assert v[0] == 1.0 and v[-1] == 0.0 and 0 < v[2] < v[1] < 1 and hi == pytest.approx(0.5)
    r, _ = weight_values(w, "rank")
    assert list(r) == [1.0, 2 / 3, 1 / 3, 0.0]
    assert colorbar("log", lo, hi).shape == (46, 300, 3)


def test_plot_series_mark_round_boundaries():
    from types import SimpleNamespace as S

    snaps = [S(round=r, phase=p, pos_error=e, rot_error=2 * e, ess=10.0, n_particles=100, entropy=1.0)
             for r, p, e in [(0, "init", 1.0), (0, "update", 0.8), (1, "reinit", 0.6), (1, "update", 0.4)]]
    d = series_from_history(snaps)
    assert list(d["x"]) == [1, 1.5, 1.5, 2]  # one sample per scored frame (the updates)
    assert list(d["shade"]) == [0, 0, 1, 1]
    assert d["pos"][1] == pytest.approx(0.6)  # interpolated: the error line is unchanged


def test_status_and_history_text(session):
    text = status_text(session, session.latest(), 3.0)
    assert "round **1/2**" in text and "phase **init**" in text and "draw 3 ms" in text
    h = history_text([{"step": 4, "event": "config", "source": "viewer",
                       "changes": {"observation.sigma": [0.2, 0.35]}, "encoder": {}}])
    assert "step 4: observation.sigma 0.2 → 0.35" in h


def test_view_from_camera_and_back(viewer, session):
    from types import SimpleNamespace

    viewer.show_graph.value = True  # off by default: on, to see it hidden and brought back
    cam = SimpleNamespace(position=None, wxyz=None, fov=None, look_at=None, up_direction=None)
    client = SimpleNamespace(camera=cam, atomic=contextlib.nullcontext)
    viewer._view_from(SimpleNamespace(client=client), "gt")
    snap = session.latest()
    assert np.allclose(cam.position, snap.gt_pose[:3, 3]) and cam.fov > 0
    assert viewer.pov == "gt" and not viewer.particles.cloud.visible and not viewer.cameras.gt_frustum.visible
    assert not any(n.visible for n in viewer.map.nodes)
    s = session.step("phase").result(timeout=30)  # stays hidden across steps
    wait_for(lambda: viewer.renders >= session.n_snapshots, what="render")
    assert not viewer.particles.cloud.visible and s.phase == "update"
    viewer._overview(SimpleNamespace(client=client))
    assert viewer.pov is None and viewer.particles.cloud.visible and viewer.cameras.gt_frustum.visible
    assert all(n.visible for n in viewer.map.nodes)
