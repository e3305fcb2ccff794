"""The explorer's UX fixes (issue 18), checked in-process: a viser server, the viewer built on
the server itself, handles and texts read back after steps (as tests/test_app_panels.py)."""

from __future__ import annotations

import time
from types import SimpleNamespace as NS

import numpy as np
import pytest

from app.session import Session, SessionSpec
from app.viewer import STATUS_LINES, Viewer
from app.viewer.common import pose_to_viser

from conftest import wait_for


@pytest.fixture(scope="module")
def root(tiny_sample_root):
    return tiny_sample_root


@pytest.fixture
def session(panel_session):
    return panel_session


@pytest.fixture
def viewer(panel_viewer):
    return panel_viewer


def drawn(v, s):
    wait_for(lambda: v.renders >= s.n_snapshots and v.displayed() is s.latest(), what="render")


def status_lines(v) -> int:
    return len(v.status.content.split("  \n"))


# ---- 1. no estimate before the first update -------------------------------------------------
def test_no_estimate_is_drawn_before_the_first_update(viewer, session):
    cams = viewer.cameras
    assert session.latest().phase == "init"
    assert not cams.mle_frustum.visible and not cams.est_path.visible and cams.last_mle is None
    assert cams.gt_frustum.visible
    assert "no estimate before the first update" in viewer.status.content
    s = session.step("phase").result(timeout=60)
    drawn(viewer, session)
    assert s.phase == "update" and cams.mle_frustum.visible
    assert np.allclose(cams.mle_frustum.position, s.mle_pose[:3, 3])


# ---- 2. fixed-height status -----------------------------------------------------------------
def test_status_block_keeps_its_line_count(viewer, session):
    counts = {session.latest().phase: status_lines(viewer)}
    for _ in range(7):  # init -> update, resample, predict, update, ...
        session.step("phase").result(timeout=60)
        drawn(viewer, session)
        counts[session.latest().phase] = status_lines(viewer)
    session.step("all").result(timeout=120)
    drawn(viewer, session)
    counts["done"] = status_lines(viewer)
    viewer.show_index(1)  # rewound: the "viewing snapshot" line takes the first line's place
    counts["rewound"] = status_lines(viewer)
    assert "viewing snapshot 1" in viewer.status.content
    assert {"init", "update", "resample", "predict", "done"} <= set(counts)
    assert set(counts.values()) == {STATUS_LINES}, counts


def test_particle_count_keeps_two_lines_across_the_display_cap(viser_server, root):
    s = Session(root, SessionSpec(scene="tiny", preset="ci", overrides={"display_cap": 40, "refine.enabled": False}))
    v = Viewer(viser_server, s)
    try:
        md = v.particles.count_md
        capped = md.content
        assert "display cap" in capped and len(capped.split("  \n")) == 2
        v.particles.apply(v.particles.prepare(s.latest(), None).__class__(
            **{**v.particles.prepare(s.latest(), None).__dict__, "total": 40}))  # all shown
        assert "display cap" not in md.content and len(md.content.split("  \n")) == 2
    finally:
        v.close()
        s.close()
        viser_server.gui.reset()
        viser_server.scene.reset()


# ---- 3. reset asks for a second click ------------------------------------------------------
def test_reset_needs_a_confirming_second_click(viewer, session):
    c = viewer.controls
    session.step("frame").result(timeout=60)
    n = session.n_snapshots
    c.btn_reset.value = True  # first click: only armed
    assert c.btn_reset.label == c.CONFIRM_LABEL
    time.sleep(0.3)
    assert session.n_snapshots == n
    c.btn_reset.value = True  # second click: resets
    wait_for(lambda: session.n_snapshots == 1, what="reset")
    assert c.btn_reset.label == c.RESET_LABEL


def test_an_unconfirmed_reset_disarms_itself(viewer, session):
    c = viewer.controls
    c.confirm_seconds = 0.2
    session.step("frame").result(timeout=60)
    n = session.n_snapshots
    c.btn_reset.value = True
    wait_for(lambda: c.btn_reset.label == c.RESET_LABEL, timeout=5, what="disarm")
    c.btn_reset.value = True  # a first click again, not a confirmation
    assert c.btn_reset.label == c.CONFIRM_LABEL
    time.sleep(0.5)
    assert session.n_snapshots == n and c.btn_reset.label == c.RESET_LABEL


# ---- 4. a timeline drag draws O(1) times ----------------------------------------------------
def test_timeline_drag_draws_only_the_settled_value(viewer, session):
    session.step("round").result(timeout=60)
    drawn(viewer, session)
    n = session.n_snapshots
    assert n >= 4
    before = viewer.renders
    values = [(i * 3) % (n - 1) for i in range(50)]
    values = [v for k, v in enumerate(values) if k == 0 or v != values[k - 1]]
    for v in values:  # what a drag sends: every value it passes, quickly
        viewer.timeline.slider.value = v
    wait_for(lambda: viewer.cursor == values[-1] and not getattr(viewer.timeline, "_drawing", False), timeout=30,
             what="settle")
    assert len(values) >= 40
    assert viewer.renders - before <= 3, viewer.renders - before
    assert viewer.displayed() is session.snapshot(values[-1])


# ---- 5. the inspector follows the timeline and is drawn in 3D -------------------------------
def test_inspector_follows_the_timeline(viewer, session):
    session.step("frame").result(timeout=60)
    session.step("frame").result(timeout=60)
    drawn(viewer, session)
    ins = viewer.inspector
    ins.request("particle", 2)
    wait_for(lambda: ins.last is not None, what="inspection")
    assert ins.last["step"] == session.latest().step
    md = ins.md.content
    assert "↑" in md and "↓" in md and "decided by" in md
    assert viewer.cameras.inspected.visible
    viewer.show_index(1)  # scrub: the same weight rank is re-scored at snapshot 1
    target = session.snapshot(1)
    wait_for(lambda: ins.last["step"] == target.step and not ins._busy, what="re-inspection")
    assert ins.last["which"] == "particle" and ins.last["rank"] == 2
    assert f"step {target.step}" in ins.md.content
    assert np.allclose(viewer.cameras.inspected.position, pose_to_viser(ins.last["pose"])[0])
    viewer.show_index(None)
    wait_for(lambda: ins.last["step"] == session.latest().step and not ins._busy, what="back to live")
    session.step("phase").result(timeout=60)  # a new live step: marked stale, not re-scored
    drawn(viewer, session)
    assert ins.md.content.startswith("**stale:**")


# ---- 6. teleport and the pose gizmo show at once ---------------------------------------------
def test_teleport_shows_at_once_and_the_gizmo_notices(viewer, session):
    session.open(length=3).result(timeout=60)
    session.step("phase").result(timeout=60)  # frame 0 scored
    drawn(viewer, session)
    r = viewer.renders
    session.teleport(3, "walk").result(timeout=30)
    wait_for(lambda: viewer.cameras.teleport.visible, what="teleport drawn")
    assert viewer.renders >= r and "teleported to walk frame 3" in viewer.status.content
    assert status_lines(viewer) == STATUS_LINES
    assert np.allclose(viewer.cameras.teleport.position, session.window.gt(1)[:3, 3])
    assert any(t == "Teleported" for t, _ in viewer.notices)
    session.step("frame").result(timeout=60)  # the filter reaches the jump: the notice goes
    drawn(viewer, session)
    assert not viewer.cameras.teleport.visible and "teleported" not in viewer.status.content

    k = viewer.kidnap
    k.gizmo_on.value = True
    top = float(np.max(session.latest().xyz[:, 2]))
    assert k.gizmo is not None and k.gizmo.position[2] > top  # drawn above the particle cloud
    gp = k.gizmo_pose()
    assert gp is not None and gp[0][2] < k.gizmo.position[2]  # the estimate keeps the camera's height
    k.btn_pose.value = True
    wait_for(lambda: any(t == "Pose estimate set" for t, _ in viewer.notices), what="pose notice")
    assert any(t == "Setting the pose estimate" for t, _ in viewer.notices)


# ---- 7. teaching: on for the sample scenes, next to the Run buttons, with a key -------------
def test_teaching_card_sits_after_the_run_buttons_with_a_key(viewer):
    from app.viewer.features import teaching_default

    t, c = viewer.teaching, viewer.controls
    assert c.btn_reset.order < t.on.order < t.lesson_md.order < viewer.timeline.slider.order
    assert not t.on.value  # the tiny test room is no sample scene
    assert teaching_default(NS(spec=NS(scene="office"))) and teaching_default(NS(spec=NS(scene="symmetric")))
    assert not teaching_default(NS(spec=NS(scene="tiny")))
    t.on.value = True
    assert t.key_md.visible
    key = t.key_md.content
    for word in ("green camera", "blue camera", "**MLE**", "**ESS**", "**stride**"):
        assert word in key


# ---- 8. plots: x in frames, ESS once per frame, no unused series ---------------------------
def test_plots_count_frames_and_show_only_used_series(viewer, session):
    session.step("round").result(timeout=60)
    drawn(viewer, session)
    updates = [sn for sn in session.snapshots() if sn.phase == "update"]
    e, p = viewer.plots.errors, viewer.plots.particles
    assert len(e.data) == len(e.series) == 4  # x, position, rotation, shade: no B, no cursor while live
    assert [s["label"] for s in e.series][1:3] == ["position error (m)", "rotation error (°)"]
    assert list(e.data[0]) == list(range(1, len(updates) + 1))  # one sample per scored frame
    assert np.isfinite(e.data[1]).all() and np.allclose(e.data[1], [u.pos_error for u in updates])
    assert np.allclose(p.data[2], [u.ess for u in updates])  # ESS once per frame: no saw-tooth
    assert "frames" in e.axes[0]["label"]
    # after the Run buttons and the lesson card (Step above the fold), before the timeline
    assert viewer.controls.btn_step.order < viewer.explain_md.order < e.order < viewer.timeline.slider.order
    viewer.show_index(2)  # rewound: the cursor line appears, at that snapshot's frame
    assert len(e.data) == len(e.series) == 5 and e.series[-1]["label"] == "timeline"
    viewer.show_index(None)
    assert len(e.data) == 4


# ---- 9. large, scalable images; labels over the query; agreement mask ----------------------
def test_query_images_fill_the_panel_and_scale(viewer, session):
    from app.viewer.images import IMAGE_WIDTH

    session.step("phase").result(timeout=60)
    drawn(viewer, session)
    im = viewer.images
    assert im.query.image.shape[1] == IMAGE_WIDTH and im.depth.image.shape[1] == IMAGE_WIDTH
    assert im.query.image.shape[1] >= 2 * 151  # the RGB alone was 151 px wide
    plain = im.query.image.copy()
    im.size.value = 560
    assert im.query.image.shape[1] == 560 and im.depth.image.shape[1] == 560
    assert abs(im.mle.image.shape[1] - 560) <= 40
    im.overlay.value = True
    assert im.query.image.shape[1] == 560 and not np.array_equal(im.query.image[:, :plain.shape[1]], plain)


def test_label_overlay_marks_agreement_per_patch():
    from app.viewer.images import AGREE_COLOR, DISAGREE_COLOR, label_overlay

    rgb = np.full((40, 80, 3), 128, np.uint8)
    pred = np.array([[3, 4], [0, 5]])
    ref = np.array([[3, 9], [7, 5]])
    out = label_overlay(rgb, pred, ref, alpha=0.5)
    assert out.shape == rgb.shape
    assert tuple(out[1, 1]) == AGREE_COLOR and tuple(out[1, 41]) == DISAGREE_COLOR  # patch borders
    assert tuple(out[30, 20]) == (128, 128, 128)  # no prediction: left clear
    assert tuple(out[10, 20]) != (128, 128, 128)  # blended in the instance colour


# ---- 10. top-down 2D map mode; the camera follows the estimate -----------------------------
def _fake_client(fov=0.9, aspect=1.6):
    import contextlib

    cam = NS(position=(5.0, 5.0, 5.0), look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0), fov=fov,
             aspect=aspect, wxyz=None)
    return NS(camera=cam, atomic=contextlib.nullcontext)


def test_top_down_map_mode_and_follow_the_estimate(viewer, session):
    g = session.graph
    client = _fake_client()
    viewer.top_down(client)
    cam = client.camera
    c = (np.asarray(g.bounds_min[:2]) + np.asarray(g.bounds_max[:2])) / 2
    pos, look = np.asarray(cam.position), np.asarray(cam.look_at)
    ext = np.asarray(g.bounds_max[:2]) - np.asarray(g.bounds_min[:2])
    # above the room (the target east of its centre: the control panel covers the canvas' right)
    assert look[1] == pytest.approx(c[1]) and c[0] < look[0] < c[0] + ext[0] / 2 and pos[2] > g.bounds_max[2]
    down = (look - pos) / np.linalg.norm(look - pos)
    assert down[2] < -0.999  # ... looking straight down
    assert tuple(cam.up_direction) == (0.0, 0.0, 1.0)
    half_h = (pos[2] - look[2]) * np.tan(cam.fov / 2)
    assert ext[1] / 2 <= half_h and ext[0] <= 2 * half_h * cam.aspect * (1 - 0.28)  # the room fits ...
    assert min(half_h / (ext[1] / 2), 2 * half_h * cam.aspect * 0.72 / ext[0]) < 1.4  # ... and fills the view
    m = viewer.map
    assert not any(h.visible for h in [*m.nodes, *m.labels]) and not m.edges.visible
    assert viewer.particles.cloud.visible
    viewer._overview(NS(client=client))
    assert all(h.visible for h in m.nodes) and m.edges.visible

    viewer.follow.value = True
    viewer._camera_client = client
    s = session.step("phase").result(timeout=60)
    drawn(viewer, session)
    assert np.allclose(np.asarray(client.camera.look_at)[:2], s.mle_pose[:2, 3])


# ---- 11. landing page: distinct buttons, lessons linked --------------------------------------
def test_landing_page_links_the_lessons_and_names_its_buttons():
    import re
    from pathlib import Path

    from app.viewer.features import lesson_for
    from app.viewer.teaching import LESSONS

    static = Path(__file__).resolve().parents[1] / "static"
    js, html = (static / "app.js").read_text(), (static / "index.html").read_text()
    assert '"Open " + s.name + "/" + q.name + " in the explorer"' in js and 'text: "Open in explorer"' not in js
    assert 'id="lessons"' in html and 'href="#lessons"' in html
    found = re.findall(r'key: "(\w+)", title: "([^"]+)", scene: "(\w+)", sequence: "(\w+)", start: (\d+), '
                       r'length: (\d+)', js)
    assert [(k, t, sc, sq, int(a), int(b)) for k, t, sc, sq, a, b in found] == \
        [(ls.key, ls.title, ls.scene, ls.sequence, ls.start, ls.length) for ls in LESSONS]
    assert all(ls.preset == "teaching" for ls in LESSONS)  # the links open preset=teaching
    for ls in LESSONS:  # the link's window starts the lesson in the explorer
        spec = NS(scene=ls.scene, sequence=ls.sequence, start=ls.start, length=ls.length, preset="teaching",
                  overrides={})
        assert lesson_for(spec) is ls
    assert lesson_for(NS(scene="office", sequence="seq1", start=0, length=6, preset="teaching", overrides={})) is None


# ---- 12. a bad recording upload: one clean line -----------------------------------------------
@pytest.mark.parametrize("data", [b"garbage", None])
def test_bad_upload_gives_one_clean_line(data):
    import io
    import zipfile

    from app.replay import RecordingStore
    from app.session import SessionError

    if data is None:  # a zip, but not a recording
        b = io.BytesIO()
        with zipfile.ZipFile(b, "w") as z:
            z.writestr("x.txt", "hi")
        data = b.getvalue()
    store = RecordingStore()
    try:
        with pytest.raises(SessionError) as ei:
            store.add_bytes(data, name="my run.sg2rec")
    finally:
        store.close()
    msg = ei.value.message
    assert msg.startswith("my run.sg2rec is not an SG2Loc recording") and ei.value.status == 400
    assert "\n" not in msg and "/tmp" not in msg and "sg2loc-recordings" not in msg
    assert "File is not a zip file" not in msg and "There is no item named" not in msg
