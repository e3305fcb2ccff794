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

from conftest import wait_for, tiny_learned_options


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
    s = Session(root, SessionSpec(scene="tiny", preset="ci", overrides={"display_cap": 40, "refine.enabled": False}), learned=tiny_learned_options())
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


def test_a_browser_drag_draws_once_it_pauses_and_never_pulls_the_handle_back(viewer, session, monkeypatch):
    """A drag as a browser sends it: one value every 30 ms, each callback on viser's thread
    pool. Each draw sends ~0.3 MB that a slow browser needs seconds for, so the old handler's
    draw per ~0.15 s (6+ draws for this drag) piled up there; and it pushed each stale drawn
    value back into the slider the user was still dragging."""
    from viser._gui_handles import GuiEvent

    session.step("round").result(timeout=60)
    drawn(viewer, session)
    n, sl = session.n_snapshots, viewer.timeline.slider
    ws = sl._impl.gui_api._websock_interface
    pushed, queue = [], ws.queue_message

    def spy(msg):
        if getattr(msg, "uuid", None) == sl._impl.uuid and "value" in getattr(msg, "updates", {}):
            pushed.append(msg.updates["value"])
        return queue(msg)

    monkeypatch.setattr(ws, "queue_message", spy)
    before = viewer.renders
    values = [k % (n - 1) for k in range(30)]
    pool = viewer.target._thread_executor  # where viser runs a client's update callbacks
    for v in values:
        sl._impl.value = v  # what viser does with a client's value before the callbacks
        for cb in sl._impl.update_cb:
            pool.submit(cb, GuiEvent(client_id=None, client=None, target=sl))
        time.sleep(0.03)
    wait_for(lambda: viewer.cursor == values[-1] and not viewer.timeline._drawing, timeout=30, what="settle")
    assert viewer.renders - before <= 3, viewer.renders - before
    assert viewer.displayed() is session.snapshot(values[-1])
    assert pushed == [], pushed  # the server never moved the handle under the user's drag


def test_status_says_the_run_has_finished_at_its_end(viewer, session):
    session.step("all").result(timeout=120)
    drawn(viewer, session)
    assert session.latest().phase == "done"
    L = len(session.window)
    st = viewer.status.content
    assert "next: done" not in st and "phase **done**" not in st  # the old "phase done (next: done)"
    assert f"frame **{L}/{L}** · **run finished**" in st and "**Reset** runs it again" in st
    assert status_lines(viewer) == STATUS_LINES
    viewer.show_index(session.n_snapshots - 3)  # a rewound mid-run snapshot still names its phase
    assert "run finished" not in viewer.status.content and "phase **" in viewer.status.content


def test_unchanged_label_grids_are_not_sent_again(viewer, session, monkeypatch):
    """A re-sent image makes viser's client revoke the shown blob URL; a busy page then logs
    "net::ERR_FILE_NOT_FOUND" (the visitor's four console errors). Redraws send only what changed."""
    session.step("frame").result(timeout=60)
    drawn(viewer, session)
    im = viewer.images
    handles = {id(getattr(im, n)): n for n in ("query", "depth", "predicted", "mle", "gt")}
    cls = type(im.mle)  # viser's image handle: count what is assigned
    sent, fset = [], cls.image.fset
    monkeypatch.setattr(cls, "image", property(cls.image.fget,
                                               lambda h, v: (sent.append(handles.get(id(h))), fset(h, v))))
    viewer.redraw()
    viewer.redraw()
    assert sent == [], sent
    assert session.latest().frame == 0
    session.reset().result(timeout=60)  # the same window and frame: the query images stay
    drawn(viewer, session)
    assert "query" not in sent and "depth" not in sent, sent
    viewer.images.show_names.value = not viewer.images.show_names.value  # an option change redraws them
    assert "mle" in sent and "gt" in sent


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

    from app.viewer import CONTROL_WIDTH, PANEL_MARGIN
    from app.viewer.images import IMAGE_WIDTH

    t, c = viewer.teaching, viewer.controls
    # the card first in the Teaching folder, right under the Run buttons; the picker and the key
    # after it, the particle count and colour bar after the folder (the old order put the key
    # and the picker first, the count above the Run buttons: the card fell below 1280x720)
    assert c.seed.order < t.explain_md.order < t.lesson_md.order < t.on.order < t.btn_lesson.order < t.key_md.order
    assert t.key_md.order < viewer.particles.count_md.order < viewer.timeline.slider.order
    assert 1280 - CONTROL_WIDTH - (IMAGE_WIDTH + PANEL_MARGIN) >= 600  # px left to the 3D view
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
    viewer.show_index(2)  # rewound: the titles name the frame; no series carries it
    assert len(e.data) == len(e.series) == 4 and "timeline at frame" in e.title
    viewer.show_index(None)
    assert len(e.data) == 4 and "timeline" not in e.title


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
    # above the room's centre (the panels are docked beside the canvas: nothing covers it)
    assert look[1] == pytest.approx(c[1]) and look[0] == pytest.approx(c[0]) and pos[2] > g.bounds_max[2]
    down = (look - pos) / np.linalg.norm(look - pos)
    assert down[2] < -0.999  # ... looking straight down
    assert tuple(cam.up_direction) == (0.0, 0.0, 1.0)
    half_h = (pos[2] - look[2]) * np.tan(cam.fov / 2)
    assert ext[1] / 2 <= half_h and ext[0] <= 2 * half_h * cam.aspect  # the room fits ...
    assert min(half_h / (ext[1] / 2), 2 * half_h * cam.aspect / ext[0]) < 1.4  # ... and fills the view
    m = viewer.map
    assert not any(h.visible for h in [*m.nodes, *m.labels]) and not m.edges.visible
    assert viewer.particles.cloud.visible
    viewer._overview(NS(client=client))
    assert not any(h.visible for h in m.nodes)  # the scene graph stays as its toggle says: off by default
    viewer.show_graph.value = True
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
    note = html.split('id="encoder-note"')[1].split("</p>")[0]  # issue 34: pixels by default, the oracle named
    assert "<strong>learned</strong>" in note and "<strong>oracle</strong>" in note and "ground-truth" in note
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


# ---- 13. the panel and the status name the same rays ----------------------------------------
@pytest.mark.parametrize("preset", ["ci", "teaching"])
def test_panel_and_status_name_the_same_ray_spacing(viser_server, root, preset):
    from conftest import viewed
    from app.viewer.controls import ray_spacings

    spec = SessionSpec(scene="tiny", length=3, preset=preset, overrides={"refine.enabled": False})
    with viewed(viser_server, root, spec) as (s, v):
        s.step("phase").result(timeout=60)  # init -> the first update
        drawn(v, s)
        snap = s.latest()
        sp = ray_spacings(s.config, s.window.intrinsics)
        assert snap.stride == sp[0]  # the spacing the run really cast
        if preset == "teaching":  # one ray per patch centre: the strides only count the rounds
            words = f"1 ray per patch ({sp[0]} px)"
            assert s.config.patch_centre_rays
            assert "stride" not in v.status.content.split("  \n")[1]
            assert "only set the number of rounds" in v.controls.rays_md.content
        else:
            words = f"stride {sp[0]} px"
        assert words in v.status.content and f"round **1/{len(sp)}**" in v.status.content
        assert f"round 1: {words}" in v.controls.rays_md.content
        assert "round 2: " in v.controls.rays_md.content
        v.controls.widgets["rounds.strides"].value = "20,8,4"  # the panel line follows the config
        wait_for(lambda: "round 3: " in v.controls.rays_md.content, what="rays line")


# ---- 14. "particle depletion" only when the cloud stays collapsed ----------------------------
def _resample_texts(server, spec, rounds=1):
    """Teaching texts of every resample of the first ``rounds`` rounds of ``spec`` (sample scenes)."""
    from conftest import viewed
    from sg2loc.io.datasets.native import SampleRoot, default_root

    with viewed(server, SampleRoot(default_root()), spec) as (s, v):
        v.teaching.on.value = True
        for _ in range(rounds):
            s.step("round").result(timeout=300)
        out = []
        for k, x in enumerate(s.snapshots()):
            if x.phase == "resample":
                v.show_index(k)
                out.append(v.explain_md.content)
        return out


def _sample_scenes():
    from sg2loc.io.datasets.native import default_root

    return (default_root() / "office").is_dir() and (default_root() / "studio").is_dir()


@pytest.mark.skipif(not _sample_scenes(), reason="sample scenes not built")
def test_the_default_run_reports_no_depletion_but_the_sigma_lesson_does(viser_server):
    from app.server import DEFAULT_SCENES
    from sg2loc.io.datasets.native import SampleRoot, default_root
    from app.viewer.teaching import LESSON_BY_KEY

    scenes = SampleRoot(default_root()).scenes
    default = next(sc for sc in DEFAULT_SCENES if sc in scenes)
    texts = _resample_texts(viser_server, SessionSpec(scene=default), rounds=2)  # default σ 0.2
    assert len(texts) >= 10 and not any("depletion:" in t or "depletion —" in t for t in texts), texts
    assert not any("particle depletion: the cloud" in t for t in texts)
    assert "the first update of a grid" in texts[0]  # the healthy collapse after init, said as such
    lesson = _resample_texts(viser_server, LESSON_BY_KEY["depletion"].spec())  # σ 0.03
    assert "particle depletion: the cloud is copies of a few" in " ".join(lesson[1:]), lesson
    assert sum("particle depletion: the cloud" in t for t in lesson) >= len(lesson) - 2


# ---- 15. Overview restores the first view exactly ---------------------------------------------
def _real_camera(pos=(0.0, 0.0, 3.0), look=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov=1.0):
    """A client stub around viser's own CameraHandle (its setters' semantics: a position moves
    look_at with it, equal values are skipped), in the state a browser's first camera message sets."""
    import contextlib

    from viser._viser import CameraHandle

    sent = []
    client = NS(_websock_connection=NS(queue_message=sent.append), atomic=contextlib.nullcontext)
    cam = CameraHandle(client)
    st = cam._state
    st.position, st.look_at, st.up_direction = (np.array(v, float) for v in (pos, look, up))
    st.fov, st.image_width, st.image_height, st.update_timestamp = fov, 1600, 1000, time.time()
    cam._update_wxyz()
    client.camera = cam
    return client


def _pose(cam):
    return (*(np.asarray(x, float).copy() for x in (cam.position, cam.look_at, cam.up_direction)), float(cam.fov))


def test_overview_restores_the_first_view_exactly(viewer, session):
    client = _real_camera(fov=1.1)
    viewer.home_camera(client)  # what a new browser tab gets (Viewer.__init__ with its client)
    first = _pose(client.camera)
    session.step("phase").result(timeout=60)
    drawn(viewer, session)
    for leave in (lambda: viewer._view_from(NS(client=client), "gt"), lambda: viewer.top_down(client)):
        leave()
        moved = _pose(client.camera)
        assert not np.allclose(moved[0], first[0])
        viewer._overview(NS(client=client))
        back = _pose(client.camera)
        for a, b in zip(back, first):
            assert np.allclose(a, b, atol=1e-9), (back, first)


# ---- 16. one naming scheme: branches "main", "fork k"; the compare's "run A" / "run B" -------
def test_branch_and_compare_names_never_collide(viewer, session):
    s, tl = session, viewer.timeline
    for _ in range(3):
        s.step("frame").result(timeout=60)
    fork = s.fork(4, overrides={"observation.sigma": 0.3}).result(timeout=60)
    s.step("frame").result(timeout=60)
    b = s.compare(overrides={"observation.sigma": 0.5}).result(timeout=120)
    s.step("frame").result(timeout=60)
    drawn(viewer, s)
    wait_for(lambda: any("run B" in o for o in tl.branch.options), what="picker")
    names = [x["name"] for x in s.branch_list()]
    assert names == ["main", f"fork {fork}", f"fork {b}"] and len(set(names)) == 3
    assert not any(len(n) == 1 for n in names)  # no letter, so nothing reads as run A / run B
    frame = s.branches[fork].snapshots[4].frame + 1
    assert s.branch_list()[1]["label"].startswith(f"fork {fork} (from frame {frame} · snapshot 4 of main: ")
    opts = tl.branch.options
    assert len(set(opts)) == len(opts) == 3
    assert sum(o.endswith(" · run A") for o in opts) == 1 and sum(o.endswith(" · run B") for o in opts) == 1
    assert next(o for o in opts if o.endswith("run A")).startswith(f"fork {fork} ")  # the current branch
    assert next(o for o in opts if o.endswith("run B")).startswith(f"fork {b} ")
    assert all(tl._other_labels[o] != s.branch_id for o in tl.other.options)  # never the current one
    labels = [x["label"] for x in viewer.plots.errors.series]
    assert "run A position error (m)" in labels and "run B position error (m)" in labels
    assert all(l.startswith("run ") or l in ("frame", "rounds 2, 4… (shaded)", "timeline") for l in labels)
    ess = [x["label"] for x in viewer.plots.particles.series]
    assert "run A ESS" in ess
    md = viewer.compare.md.content
    assert f"**run A**: branch fork {fork}" in md and f"**run B**: branch fork {b}" in md

    s.stop_compare().result(timeout=60)  # the compare ends: no stale "run A/B" anywhere
    wait_for(lambda: not any("run " in o for o in tl.branch.options), what="picker after stop")
    drawn(viewer, s)
    assert not any("run " in o for o in (*tl.branch.options, *tl.other.options))
    assert not any(x["label"].startswith("run ") for x in viewer.plots.errors.series)
    assert "no A/B compare running" in viewer.compare.md.content
    s.reset().result(timeout=60)  # a reset drops the forks: the pickers forget them
    wait_for(lambda: tl.branch.options == ("main",), what="picker after reset")
    from app.viewer.timeline import NO_OTHER

    assert tl.other.options == (NO_OTHER,)


def test_a_fork_names_its_real_parent(viewer, session):
    s, tl = session, viewer.timeline
    for _ in range(2):
        s.step("frame").result(timeout=60)
    low = s.fork(2, overrides={"observation.sigma": 0.3}, name="low sigma").result(timeout=60)
    s.step("frame").result(timeout=60)
    sub = s.fork(3, overrides={"observation.sigma": 0.5}).result(timeout=60)  # a fork of the named branch
    s.step("phase").result(timeout=60)
    sub2 = s.fork(2).result(timeout=60)  # a fork of a fork: neither main nor named
    drawn(viewer, s)
    lab = {b["id"]: b["label"] for b in s.branch_list()}
    assert " of main: " in lab[low]
    assert f"fork {sub} (from " in lab[sub] and " of low sigma: " in lab[sub], lab[sub]  # old: "of fork 1"
    assert " of fork " + str(sub) + ":" in lab[sub2], lab[sub2]
    wait_for(lambda: any(" of low sigma" in o for o in tl.branch.options), what="picker")


# ---- 17. label grids name their objects; the legend's colours are far apart ----------------
def test_legend_colours_of_40_objects_are_far_apart_and_stable():
    from app.viewer.common import instance_color, srgb_to_lab
    from app.viewer.images import legend_html

    cols = np.array([instance_color(i) for i in range(1, 41)], float)
    lab = srgb_to_lab(cols)
    d = np.linalg.norm(lab[:, None] - lab[None], axis=-1)
    d[np.eye(40, dtype=bool)] = np.inf
    assert d.min() >= 25.0, d.min()  # CIE76 ΔE: ~2.3 is "just noticeable"; the old palette's nearest pair: 6
    for c in cols:  # none near black ("none / mixed") or the white patch borders
        assert min(np.linalg.norm(srgb_to_lab(c) - srgb_to_lab(ref)) for ref in ([0, 0, 0], [255, 255, 255])) >= 25
    assert [instance_color(i) for i in range(1, 41)] == [tuple(int(x) for x in c) for c in cols]  # stable
    html = legend_html(range(1, 41), {i: f"obj{i}" for i in range(1, 41)})
    assert "#%02x%02x%02x" % instance_color(17) in html


def _saturation(rgb) -> float:
    c = np.asarray(rgb, float)
    return float((c.max() - c.min()) / max(c.max(), 1.0))


def test_structure_is_muted_in_the_label_grids_and_the_3d_map(viewer, session):
    from app.viewer.common import PALETTE, instance_color, patch_grid_image, srgb_to_lab
    from app.viewer.images import legend_html

    names = viewer._names()
    structure = {i: n for i, n in names.items() if n in ("floor", "wall", "ceiling")}
    objects = {i: n for i, n in names.items() if i not in structure}
    assert {"floor", "wall", "ceiling"} <= set(structure.values()) and objects
    for i, n in structure.items():  # the old floor (id 1): crimson (230, 25, 75), saturation 0.9
        assert _saturation(instance_color(i, n)) <= 0.15, (n, instance_color(i, n))
        c = viewer.map.meshes[i].color  # the 3D map's label colouring
        assert _saturation(c) <= 0.15, (n, c)
        assert min(np.linalg.norm(srgb_to_lab(instance_color(i, n)) - srgb_to_lab(ref))
                   for ref in ([0, 0, 0], [255, 255, 255])) >= 15  # not "none" nor a patch border
    for i, n in objects.items():  # objects keep their palette colours
        assert instance_color(i, n) == tuple(int(x) for x in PALETTE[i - 1]) == tuple(viewer.map.meshes[i].color)
    floor = next(i for i, n in structure.items() if n == "floor")
    ids = np.full((9, 16), floor)
    ids[:, 8:] = next(iter(objects))
    img = patch_grid_image(ids, 480, labels=names)
    assert _saturation(img[45, 105]) <= 0.15 and tuple(img[45, 315]) == instance_color(next(iter(objects)))
    assert "#%02x%02x%02x" % instance_color(floor, "floor") in legend_html([floor], names)
    session.step("frame").result(timeout=60)  # the drawn grids: no pixel of the floor's old crimson
    drawn(viewer, session)
    from app.viewer.images import label_overlay

    over = label_overlay(np.full((90, 160, 3), 128, np.uint8), ids, alpha=1.0, labels=names)
    assert _saturation(over[10, 10]) <= 0.15


def test_label_grids_write_the_object_names_into_their_regions():
    from app.viewer.common import patch_grid_image, region_names

    ids = np.zeros((9, 16), int)
    ids[:, :8], ids[:, 8:], ids[0, 0] = 3, 7, 5  # two big regions and a single patch
    names = {3: "chair", 7: "table", 5: "lamp"}
    at = region_names(ids, names)
    assert sorted(i for i, *_ in at) == [3, 7]  # the lone "lamp" patch has no room for text
    plain, named = patch_grid_image(ids, 480), patch_grid_image(ids, 480, names)
    assert plain.shape == named.shape and (plain != named).any(axis=2).sum() > 100
    changed = (plain != named).any(axis=2)
    assert changed[:, :240].any() and changed[:, 240:].any()  # a name in each region


# ---- 18. plots: no timeline series, padded axes, seek to a frame ---------------------------
def test_plots_name_the_rewound_frame_in_titles_and_seek_to_a_frame(viewer, session):
    from app.viewer.plots import PADDING

    session.step("round").result(timeout=60)
    drawn(viewer, session)
    pl = viewer.plots
    hs = (pl.errors, pl.particles, pl.entropy)
    ups = [k for k, x in enumerate(session.snapshots()) if x.phase == "update"]
    viewer.show_index(ups[1] + 1)  # rewound, just after the second frame's update
    for h in hs:
        assert all(x["label"] != "timeline" for x in h.series) and len(h.data) == len(h.series)
        assert all(np.isfinite(np.asarray(col, float)).all() for col in h.data)  # hover never reads -1 / NaN
        assert h.title.endswith("· timeline at frame 2") and h.padding == PADDING and PADDING[1] >= 12
    assert all(a.get("size", 0) >= 44 for a in pl.errors.axes if a.get("show", True))
    assert int(pl.seek.value) == 2  # the input shows where the timeline is
    pl.seek.value = 3  # seek: the timeline jumps to the third scored frame's update
    wait_for(lambda: viewer.cursor == ups[2], what="seek")
    assert viewer.displayed() is session.snapshot(ups[2]) and hs[0].title.endswith("frame 3")
    pl.seek.value = 1
    wait_for(lambda: viewer.cursor == ups[0], what="seek back")
    viewer.show_index(None)
    assert all("timeline" not in h.title for h in hs) and int(pl.seek.value) == len(ups)


def test_status_block_sits_in_a_fixed_height_box(viewer, session):
    from app.viewer import STATUS_BOX

    head, tail = STATUS_BOX.split("{}")
    for _ in range(3):
        c = viewer.status.content
        assert c.startswith(head) and c.endswith(tail) and "height:" in head  # wrapping lines cannot move the controls
        session.step("phase").result(timeout=60)
        drawn(viewer, session)
