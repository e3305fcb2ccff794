"""The explorer's viser viewer: one :class:`Viewer` per browser client, bound to one session.

A viewer builds its scene nodes and GUI once (on ``target``: a viser ``ClientHandle``, or the
``ViserServer`` itself in tests) and then only updates handles in place: after every step the
session's worker thread calls :meth:`Viewer.on_snapshot`, which prepares the new values outside
any lock and assigns them inside one short ``atomic()`` block (one websocket message window).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import viser

from sg2loc.learned.choice import encoder_title

from ..session import Session, _short
from .controls import rays_short, training_text
from .cameras import CamerasView
from .compare import CompareView
from .depth_refine import DepthRefineView, decision_text
from .controls import Controls
from .features import KidnapView, RecordingsView, TeachingView
from .images import IMAGE_WIDTH, ImagesView
from .inspector import InspectorView, pick_particle
from .particles import SCALES, ParticlesView
from .plots import PlotsView
from .retrieval import RetrievalView
from .scene import COLOR_MODES, WALL_MODES, MapView
from .timeline import TimelineView

log = logging.getLogger("sg2loc.app")
PANEL_MARGIN = 40  #: px the docked image panel is wider than its images
CONTROL_WIDTH = 320  #: px of the docked control panel (viser's "medium"; with the image panel, 3D keeps 616 px at 1280 wide)

PHASE_TEXT = {
    "init": "init: particles spread uniformly over the floor",
    "reinit": "reinit: particles re-drawn around the last round's MLE (or its modes)",
    "predict": "predict: particles moved by the odometry plus noise",
    "update": "update: particles weighted by how well their rendered view matches the query",
    "resample": "resample: particles redrawn by weight (KLD sets the count)",
    "refine": "refine: the depth refinement (query depth aligned to the map) and/or PnP on rendered views "
              "refine the final pose",
    "done": "done: the final pose is the last round's estimate (refined where the refinement accepted it)",
}
FINISHED = ("**Reset** runs it again; rewind the timeline and **Re-run from here** to try other settings")
"""What the status says a user can do once the run has ended (steps do nothing then)."""


def format_timings(t: dict) -> str:
    if not t:
        return ""
    total = t.get("total", 0.0)
    parts = [f"{k} {v * 1e3:.0f}" for k, v in t.items() if k != "total" and v * 1e3 >= 0.5]
    return f"{total * 1e3:.0f} ms" + (f" ({', '.join(parts)})" if parts else "")


STATUS_LINES = 6  #: the status block always has this many lines, so the controls below it never move
BLANK_LINE = "&nbsp;"


def has_estimate(snap, estimate: bool | None = None) -> bool:
    """False before the run's first update: at init every particle weighs the same, so the
    "MLE" would only be particle 0 (often outside the room); nothing is drawn as an estimate.
    ``estimate``: the history's answer (app.page.estimate_at: also False after a global
    re-initialisation until the next update), when known."""
    if estimate is not None:
        return snap is not None and bool(estimate)
    return snap is not None and snap.phase != "init"


STATUS_BOX = '<div style="height: 11em; overflow-y: auto">\n\n{}\n\n</div>'
"""The status block's fixed-height box: a fixed line count alone still let long lines wrap into
one or two screen lines (the Step button moved 18-37 px between phases); the box keeps the
controls below it still whatever wraps (it scrolls if a decision line makes it overflow)."""


def fixed_lines(lines: list[str], n: int = STATUS_LINES) -> str:
    """``lines`` padded with blank lines (or cut) to exactly ``n`` markdown lines, in the
    fixed-height :data:`STATUS_BOX`."""
    lines = [ln if ln else BLANK_LINE for ln in lines[:n]]
    lines += [BLANK_LINE] * (n - len(lines))
    return STATUS_BOX.format("  \n".join(lines))


def status_text(session: Session, snap, draw_ms: float | None = None, live: bool = True,
                head: str = "", estimate: bool | None = None) -> str:
    """The status block (markdown), always :data:`STATUS_LINES` lines: ``head`` (the timeline's
    "viewing snapshot" line, or the live notice), round/frame/phase, counts and errors, the depth
    refinement's decision (or blank), timings, and what the phase did.

    ``live``: ``snap`` is the newest snapshot, and "next" is the phase the session runs next;
    otherwise (the timeline is rewound) every field, "next" included, is the stored snapshot's."""
    if snap is None:
        return fixed_lines([head, "no step yet"])
    L = len(session.window)
    if not has_estimate(snap, estimate):
        err = " · error – (no estimate before the first update)"
    else:
        err = "" if snap.pos_error is None else f" · error **{snap.pos_error:.2f} m / {snap.rot_error:.1f}°**"
    st = session.state if live else getattr(snap, "state", None)
    nxt = getattr(st, "next_phase", None)
    nxt = "" if nxt is None else (f" (next: {nxt})" if live else f" (then: {nxt})")
    t = format_timings(snap.timings)
    draw = "" if draw_ms is None else f" · draw {draw_ms:.0f} ms"
    dr = getattr(snap, "depth_refine", None)
    if snap.phase == "done":  # not "phase done (next: done)": say that the run has ended
        where = (f"round **{snap.round + 1}/{snap.n_rounds}** · frame **{snap.frame + 1}/{L}** · **run finished**"
                 f" · {FINISHED}")
    else:
        where = (f"round **{snap.round + 1}/{snap.n_rounds}** · frame **{snap.frame + 1}/{L}** · "
                 f"phase **{snap.phase}**{nxt} · {rays_short(session.config, snap.stride)}")
    return fixed_lines([
        head or "<small>live: the newest snapshot</small>",
        where,
        f"N **{snap.n_particles}** · ESS {snap.ess:.1f} · entropy {snap.entropy:.2f}{err}",
        "" if dr is None else decision_text(dr),
        f"<small>step {snap.step}: filter {t}{draw} · encoder: {_encoder_word(session, snap)}</small>",
        f"<small>{PHASE_TEXT.get(snap.phase, '')}</small>"])


def _encoder_word(session, snap) -> str:
    """The status line's name of the encoder that produced ``snap`` (the oracle named as one)."""
    info = session.snapshot_encoder(snap) if hasattr(session, "snapshot_encoder") else None
    if info is None:
        kind = getattr(session, "encoder_kind", None)
        return "unknown" if kind is None else encoder_title(kind)
    return ("**" + info["title"] + "**") if info.get("kind") == "simulated" else info["title"]


def history_text(entries: list[dict], n: int = 8) -> str:
    lines = []
    for e in entries[-n:][::-1]:
        ev = e.get("event")
        if ev == "config":
            ch = {**e.get("changes", {}), **{f"encoder.{k}": v for k, v in e.get("encoder", {}).items()}}
            desc = ", ".join(f"{k} {_short(a)} → {_short(b)}" for k, (a, b) in list(ch.items())[:4])
            if len(ch) > 4:
                desc += f" (+{len(ch) - 4} more)"
            if not ch:
                desc = f"preset {e.get('preset')}"
            lines.append(f"- step {e['step']}: {desc} <small>({e.get('source', '')})</small>")
        elif ev == "open":
            lines.append(f"- opened {e['scene']}/{e['sequence']} frames {e['start']}+{e['length']}"
                         + _dropped(e))
        elif ev == "reset":
            lines.append(f"- reset (seed {e.get('seed')})" + _dropped(e))
        elif ev == "error":
            lines.append(f"- step {e['step']}: **error** {e.get('message', '')}")
        elif ev == "encoder_training":
            lines.append(f"- step {e['step']}: training the learned encoder of map {e.get('map', '?')} "
                         "<small>(background)</small>")
        elif ev == "fork":
            at = "the start" if e.get("at") is None else f"snapshot {e['at']}"
            lines.append(f"- step {e['step']}: **{e.get('branch', 'fork')}** from {at}"
                         + (f" <small>({e['note']})</small>" if e.get("note") else ""))
        elif ev == "compare":
            lines.append(f"- step {e['step']}: A/B compare, run B = **{e.get('branch', '?')}**"
                         + (f" <small>({e['note']})</small>" if e.get("note") else ""))
        elif ev == "compare_off":
            lines.append(f"- step {e['step']}: A/B compare ended")
        elif ev in ("play", "pause"):
            continue
        else:
            lines.append(f"- step {e['step']}: {ev}")
    return "\n".join(lines) if lines else "<small>parameter changes apply from the next step and are listed here</small>"


def _dropped(e: dict) -> str:
    d = e.get("dropped_branches")
    return f"; **dropped branches {', '.join(d)}**" if d else ""




class Viewer:
    """All panels of one browser client, bound to one session (a session listener)."""

    def __init__(self, target, session: Session, client: viser.ClientHandle | None = None,
                 scenes: list[str] | None = None, set_camera: bool = True, page_mode: bool = False,
                 lesson: str | None = None, on_shown=None):
        """``page_mode``: the 3D view of the explorer page (app/page.py), which draws the
        timeline, plots, images and status around it: the left edge is left to the 3D view (the
        image and inspector tabs split the right column under the controls) and the control
        column starts minimised (one click on its rail, or the page's "Controls", opens it).
        ``lesson``: a lesson link's key (only then a lesson starts). ``on_shown``: called with
        ``{"type": "shown", "index", "n", "live"}`` after each draw."""
        self.target = target
        self.page_mode = bool(page_mode)
        self.lesson_key = lesson
        self.on_shown = on_shown
        self.client = client
        self.session = session
        self.notices: list[tuple[str, str]] = []
        self.closed = False
        self.last_draw_ms: float | None = None
        self.renders = 0
        self.pov: str | None = None  #: "mle" / "gt" while looking through that camera
        self.map_mode = False  #: the top-down 2D map view is on (scene graph hidden)
        self._camera_client = client  #: whose camera "follow the estimate" moves
        self.home_fov: float | None = None  #: the first view's fov, which "Overview" restores
        self.cursor: int | None = None  #: the timeline's snapshot index; None = live (the newest)
        self._shown = None  #: (index, snapshot) drawn last
        self._training_shown = False  #: the predicted panel shows the encoder's training, not labels
        self.last_pick: int | None = None  #: particle index of the last 3D click (None: missed)
        self._from_timeline = False  #: render() called by the timeline (scrub / Live), not a new step
        self._render_lock = threading.RLock()  #: render() runs on the worker and on GUI callback threads
        g = target.gui
        scenes = scenes or list(session.root.scenes)
        # The control panel docked right at CONTROL_WIDTH: floating, it covered the right third
        # of the 3D view, where the room sat at 1280x720; docked, the view is what lies between.
        # Docked first: moving a built panel remounts its images, and viser's client revokes
        # their blob URLs while the <img>s still load them (net::ERR_FILE_NOT_FOUND).
        g.main_panel.dock_right()
        g.main_panel.set_width(CONTROL_WIDTH)
        if self.page_mode:  # minimised before its contents exist too (a later collapse remounts them)
            g.main_panel.minimize()

        self.map = MapView(target)
        self.map.load(session.graph)
        self.cameras = CamerasView(target, session.window.intrinsics)

        self.header = g.add_markdown(self._header())
        self._teleport_frame: int | None = None  #: the frame after which the query was teleported
        self.status_head = ""  #: a one-off first status line (a teleport's notice) until the next step
        self.status = g.add_markdown(fixed_lines(["starting…"]))
        self.encoder_line = g.add_markdown("")  #: why no step runs: the learned encoder trains, is missing or failed
        self.btn_train = g.add_button("Train the learned encoder", icon=viser.Icon.SCHOOL, visible=False,
                                      hint="This session's learned encoder is not on disk (or its training failed): "
                                           "train it now (minutes with the default config); steps wait for it")
        self.btn_train.on_click(lambda ev: self.controls._call(self.session.train_encoder))
        self.controls = Controls(self, scenes)
        self.controls.build_run()
        self.teaching = TeachingView(self)  # the lesson card right after the Run buttons
        self.explain_md = self.teaching.explain_md
        self.particles = ParticlesView(target)  # its count and colour bar after the card, above the plots
        # viser 1.1.1 docks panels only at the left/right edges (or split in a side column): no
        # full-width strip under the 3D view, so the plots come right after the Run buttons and
        # the lesson card (Step stays above the fold at 1280x720).
        with g.add_folder("Plots", expand_by_default=True):
            self.plots = PlotsView(target, on_seek=self._seek_plot)
        with g.add_folder("Camera", expand_by_default=True):
            self.btn_topdown = g.add_button("Top-down map (2D)", icon=viser.Icon.MAP,
                                            hint="Straight above the room, scene graph hidden: the particle cloud "
                                                 "and its modes read as on a map (RViz/AMCL)")
            self.follow = g.add_checkbox("camera follows the estimate", initial_value=False,
                                         hint="After each step the view moves with the MLE")
            self.btn_view_home = g.add_button("Overview", icon=viser.Icon.HOME)
        self.timeline = TimelineView(self)
        self.depth = DepthRefineView(self)
        self.controls.build_query()
        self.controls.build_params()
        self.compare = CompareView(self)
        self.kidnap = KidnapView(self)
        self.recordings = RecordingsView(self)
        self.retrieval = RetrievalView(self)
        with g.add_folder("View", expand_by_default=False):
            self.color_mode = g.add_dropdown("map colours", options=COLOR_MODES, initial_value="instance")
            self.show_graph = g.add_checkbox("scene graph", initial_value=False,
                                             hint="Objects as labelled spheres, relations as lines (off by default: "
                                                  "29-47 labels and their edges hid the particles)")
            self.walls = g.add_dropdown("walls", options=WALL_MODES, initial_value="translucent")
            self.show_ceiling = g.add_checkbox("ceiling", initial_value=False)
            self.weight_scale = g.add_dropdown("weight colour scale", options=SCALES, initial_value="log")
            self.show_ticks = g.add_checkbox("heading ticks (top particles)", initial_value=True)
            self.point_size = g.add_slider("particle size", 0.01, 0.2, 0.01, 0.06)
            self.btn_view_mle = g.add_button("View from MLE camera", icon=viser.Icon.CAMERA)
            self.btn_view_gt = g.add_button("View from GT camera", icon=viser.Icon.CAMERA)
        with g.add_folder("History", expand_by_default=True):
            self.history = g.add_markdown(history_text([]))

        self.color_mode.on_update(lambda ev: self.map.set_color_mode(self.color_mode.value))
        self.show_graph.on_update(lambda ev: self.map.set_graph_visible(self.show_graph.value))
        self.walls.on_update(lambda ev: self.map.set_structure(walls=self.walls.value))
        self.show_ceiling.on_update(lambda ev: self.map.set_structure(ceiling=self.show_ceiling.value))
        self.weight_scale.on_update(lambda ev: self.particles.set_scale(self.weight_scale.value))
        self.show_ticks.on_update(lambda ev: self.particles.set_ticks(self.show_ticks.value))
        self.point_size.on_update(lambda ev: self.particles.set_point_size(self.point_size.value))
        self.btn_view_mle.on_click(lambda ev: self._view_from(ev, "mle"))
        self.btn_view_gt.on_click(lambda ev: self._view_from(ev, "gt"))
        self.btn_view_home.on_click(lambda ev: self._overview(ev))
        self.btn_topdown.on_click(lambda ev: self.top_down(ev.client or self.client))
        self.follow.on_update(lambda ev: self._follow_toggled(ev))

        self.image_panel = g.add_panel()
        if self.page_mode:  # the page shows the images: the tabs go under the controls, right
            self.image_panel.dock_below(g.main_panel)
        else:
            self.image_panel.dock_left()  # docked before its images exist (see the main panel above)
            self.image_panel.set_width(IMAGE_WIDTH + PANEL_MARGIN)
        with self.image_panel.add_tab("Query and patch labels", viser.Icon.PHOTO):
            self.images = ImagesView(target, self._names(), on_resize=self._images_resized, session=session)
            if self.page_mode:
                self.images.disable()
                g.add_markdown("The query, its labels and depth are on the explorer page, beside the 3D view "
                               "(hover them to name the objects).")
        with self.image_panel.add_tab("Inspector", viser.Icon.ZOOM_IN):
            self.inspector = InspectorView(self)
        target.scene.on_click()(self._scene_click)

        if set_camera:
            self.home_camera(client)
        session.add_listener(self)
        snap = session.latest()
        self._show_encoder_wait(session)
        if snap is not None:
            self.render(snap)
        self.teaching.autostart(self.lesson_key)

    # ---- the explorer page's commands (app/page.py) ---------------------------------------
    def set_graph(self, on: bool) -> None:
        """The scene graph toggle (View → scene graph), from the page."""
        self.show_graph.value = bool(on)  # fires its on_update: the map follows

    def set_panel(self, how: str) -> None:
        """viser's control column: "expand" or "minimize" (the page's Controls button)."""
        if how == "expand":
            self.target.gui.main_panel.expand()
        else:
            self.target.gui.main_panel.minimize()

    def estimate_shown(self, index: int | None) -> bool:
        """Whether snapshot ``index`` (None: the newest) has an estimate (app.page.estimate_at)."""
        from ..page import estimate_at

        snaps = self.session.snapshots()
        if not snaps:
            return False
        n = self.session.n_snapshots
        j = len(snaps) - 1 if index is None else int(index) - (n - len(snaps))
        return estimate_at(snaps, max(0, min(j, len(snaps) - 1)))

    # ---- helpers -------------------------------------------------------------------------
    def _images_resized(self, width: int) -> None:
        """The image size slider: widen the docked panel to fit, redraw the images."""
        self.image_panel.set_width(width + PANEL_MARGIN)
        self.redraw()

    def _header(self) -> str:
        s = self.session
        rep = getattr(s, "replayed", None)
        rep = "" if not rep else (f"  \n<small>**replayed from a recording**: {rep['snapshots']} stored snapshots, "
                                  f"{rep['branches']} branch{'es' if rep['branches'] != 1 else ''}, nothing re-run"
                                  f"</small>")
        return (f"**SG2Loc explorer** · session `{s.id}`  \n"
                f"<small>{s.spec.scene} queries on the {s.pairing.map_scene} map · "
                f"API: /api/sessions/{s.id}/state</small>{rep}")

    def _names(self) -> dict[int, str]:
        return {int(o.instance_id): o.label for o in self.session.graph.objects}

    def notify(self, title: str, body: str, error: bool = False) -> None:
        self.notices.append((title, body))
        del self.notices[:-50]
        if self.client is not None and not self.closed:
            try:
                self.client.add_notification(title, body, auto_close_seconds=6.0 if error else 3.0,
                                             color="red" if error else "blue")
            except Exception:  # the client may be gone
                log.debug("notification failed", exc_info=True)

    def home_camera(self, client) -> None:
        pos, target = self.map.home_view()
        if client is None:
            srv = self.target if isinstance(self.target, viser.ViserServer) else None
            if srv is not None:
                srv.initial_camera.position = tuple(pos)
                srv.initial_camera.look_at = tuple(target)
            return
        if self.home_fov is None:  # the client's own field of view at its first view
            try:
                self.home_fov = float(client.camera.fov)
            except Exception:  # noqa: BLE001 - no camera message yet
                self.home_fov = None
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = pos  # shifts look_at with it (viser): look_at is set after
            client.camera.look_at = target
            if self.home_fov is not None:  # "View from GT camera" set the query camera's fov
                client.camera.fov = self.home_fov

    def _view_from(self, ev, which: str) -> None:
        """Look through the MLE or GT camera. The frustums (whose images would fill the view),
        the particles (which sit at the camera) and the scene graph are hidden meanwhile;
        "Overview" brings them back."""
        client = ev.client or self.client
        if not self.cameras.view_from(client, which):
            self.notify("No camera yet", f"there is no {which.upper()} pose to look from yet")
            return
        self.pov = which
        with self.target.atomic():
            self._hide_for_pov()
        self.notify(f"Viewing from the {which.upper()} camera",
                    "frustums and particles are hidden; press Overview to return")

    def _hide_for_pov(self) -> None:
        if self.pov is None:
            return
        self.cameras.mle_frustum.visible = False  # both: they nearly coincide when converged
        self.cameras.gt_frustum.visible = False
        self.cameras.show_inspected(None)
        self.particles.cloud.visible = False
        self.particles.ticks.visible = False
        m = self.map
        for h in [*m.nodes, *m.labels] + ([m.edges] if m.edges is not None else []):
            h.visible = False

    def top_down(self, client) -> None:
        """The 2D map mode: the camera straight above the room, looking down, and the scene
        graph's nodes, labels and edges hidden, so the particle cloud and its modes read."""
        if self.pov is not None:  # leave a camera's point of view first
            self.pov = None
        self.map_mode = True
        self.map.set_graph_visible(False)
        if client is not None:
            fov = float(getattr(client.camera, "fov", None) or 0.9)
            aspect = float(getattr(client.camera, "aspect", None) or 1.6)
            pos, target = self.map.top_view(fov, aspect)
            with client.atomic():
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(float(v) for v in pos)
                client.camera.look_at = tuple(float(v) for v in target)
        self.redraw()
        self.notify("Top-down map", "scene graph hidden; press Overview for the 3D view")

    def _follow_toggled(self, ev) -> None:
        if ev.client is not None:
            self._camera_client = ev.client
        if self.follow.value:
            self._follow_estimate()

    def _follow_estimate(self) -> None:
        """Move the camera with the MLE, keeping its offset from what it looks at."""
        c, T = self._camera_client, self.cameras.last_mle
        if c is None or T is None or self.pov is not None:
            return
        try:
            pos = np.asarray(c.camera.position, float)
            look = np.asarray(c.camera.look_at, float)
        except Exception:  # noqa: BLE001 - a client gone
            return
        d = np.array([T[0, 3] - look[0], T[1, 3] - look[1], 0.0])
        with c.atomic():
            c.camera.position = tuple(float(v) for v in pos + d)
            c.camera.look_at = tuple(float(v) for v in look + d)

    def _overview(self, ev) -> None:
        self.pov = None
        self.map_mode = False
        self.map.show_graph = bool(self.show_graph.value)
        self.map.refresh()
        self.home_camera(ev.client or self.client)
        snap = self.session.latest()
        if snap is not None:
            self.render(snap)

    def _seek_plot(self, rel: int) -> None:
        """The plots' "seek to frame": ``rel`` indexes ``session.snapshots()`` (the kept ones)."""
        s = self.session
        n = s.n_snapshots
        idx = min(n - 1, rel + n - len(s.snapshots()))
        self.show_index(None if idx >= n - 1 else idx)

    # ---- timeline ------------------------------------------------------------------------
    def displayed(self):
        """The snapshot on screen (the timeline's, or the newest)."""
        if self._shown is not None:
            return self._shown[1]
        return self.session.latest()

    def compare_snapshot_for(self, snap):
        """Run B's snapshot shown with ``snap`` (A/B), or None."""
        if self.session.compare_id is None or self._shown is None:
            return None
        b = self.session.compare_snapshots()
        return b[min(self._shown[0] - self.session._dropped, len(b) - 1)] if b else None

    def show_index(self, index: int | None) -> None:
        """Draw stored snapshot ``index`` (None: live, the newest) without recomputing."""
        s = self.session
        with self._render_lock:  # one draw at a time: the worker's live draw cannot undo a scrub
            if index is None or index >= s.n_snapshots - 1:
                self.cursor = None
                snap = s.latest()
            else:
                try:
                    snap = s.snapshot(max(int(index), 0))
                except Exception:  # noqa: BLE001 - dropped from the front
                    return
                self.cursor = max(int(index), s.n_snapshots - len(s.snapshots()))
            if snap is not None:
                self._from_timeline = True
                try:
                    self.render(snap, self.cursor)
                finally:
                    self._from_timeline = False

    def redraw(self) -> None:
        self.show_index(self.cursor)

    def _scene_click(self, ev) -> None:
        """A click in the 3D view: inspect the particle under the cursor (if any)."""
        if self.pov is not None or not self.particles.cloud.visible:
            return  # looking through a camera: the particles are hidden
        snap = self.displayed()
        i = pick_particle(snap, ev.ray_origin, ev.ray_direction,
                          point_size=float(self.particles.cloud.point_size))
        self.last_pick = i
        if i is None:
            return
        self.notify("Inspector", f"scoring the particle of weight rank {i + 1} (see the Inspector tab)")
        self.inspector.request("particle", i + 1)

    # ---- session listener (worker thread) ------------------------------------------------
    def render(self, snap, index: int | None = None) -> None:
        """Draw ``snap`` (snapshot ``index`` of the current branch; None: the newest)."""
        if self.closed:
            return
        with self._render_lock:
            self._render(snap, index)

    def _render(self, snap, index: int | None) -> None:
        t0 = time.perf_counter()
        if self._teleport_frame is not None and int(snap.frame) > self._teleport_frame:
            self._clear_teleport()  # the filter has seen the jump: the GT camera is there now
        s = self.session
        n = s.n_snapshots
        idx = n - 1 if index is None else int(index)
        try:
            tilt = s.window.tilt(int(snap.frame))
        except Exception:
            tilt = None
        est = self.estimate_shown(index) if (index is not None or snap is s.latest()) else None
        pp = self.particles.prepare(snap, tilt)
        cp = self.cameras.prepare(s, snap, estimate=est)
        ip = self.images.prepare(s, snap, estimate=est) if self.images.enabled else None
        snaps = s.snapshots()
        cmp_snaps = s.compare_snapshots() if s.compare_id is not None else None
        plp = self.plots.prepare(snaps, cursor=None if index is None else idx - (n - len(snaps)),
                                 compare=cmp_snaps)
        bp = self.compare.prepare(idx)
        rp = self.retrieval.prepare(snap)
        dp = self.depth.prepare(s, snap)
        head = "" if index is None else f"**viewing snapshot {idx} of {n - 1}** (timeline; **Live** returns to {n - 1})"
        status = status_text(s, snap, self.last_draw_ms, live=index is None, head=self.status_head or head,
                             estimate=est)
        prev = None
        if idx > 0 and self.teaching.on.value:
            try:
                prev = s.snapshot(idx - 1)
            except Exception:  # noqa: BLE001
                prev = None
        explanation = self.teaching.text(prev, snap, idx)
        modes = self.teaching.modes(snap) if self.pov is None else []
        with self.target.atomic():
            self.particles.apply(pp)
            self.cameras.apply(cp)
            if ip is not None:
                self.images.apply(ip)
            self.plots.apply(plp)
            self.compare.apply(bp)
            self.retrieval.apply(rp)
            self.depth.apply(dp)
            self.status.content = status
            self.explain_md.content = explanation
            self.teaching.apply_modes(modes)
            self._hide_for_pov()
        self._shown = (idx, snap)
        self.timeline.sync(idx, n, index is None)
        self.inspector.follow(snap, rescore=self._from_timeline)
        if self.follow.value:
            self._follow_estimate()
        self.last_draw_ms = (time.perf_counter() - t0) * 1e3
        self.renders += 1
        if self.on_shown is not None:
            try:
                self.on_shown({"type": "shown", "index": idx, "n": n, "live": index is None})
            except Exception:  # noqa: BLE001 - the page's stream never stops a draw
                log.debug("on_shown failed", exc_info=True)

    def on_snapshot(self, session: Session, snap) -> None:
        with self._render_lock:
            if self.cursor is None:
                self.render(snap)
            else:  # rewound: stay on the shown snapshot, let the timeline grow
                self.timeline.sync(self.cursor, session.n_snapshots, False)

    def on_event(self, session: Session, kind: str, info: dict) -> None:
        if self.closed:
            return
        dropped = info.get("dropped_branches") if kind in ("opened", "reset") else None
        if kind in ("opened", "reset", "branch"):
            self.timeline.take_pending()  # held re-run parameters belong to the old view
        if dropped:
            what = "Reset" if kind == "reset" else "Opening another window"
            self.notify("Branches dropped",
                        f"{what} removed the other branches ({', '.join(dropped)}): a run starts with one "
                        f"branch. Save a recording first to keep them.")
        if kind in ("opened", "reset", "branch"):
            self._clear_teleport()
        if kind == "opened":
            self.cursor = None
            if info.get("map_changed"):
                self.map.load(session.graph)
                self.map.refresh()
                self.images.set_names(self._names())
                self.home_camera(self.client)
            self.cameras.set_intrinsics(session.window.intrinsics)
            self.images.reset()
            self.header.content = self._header()
            self.controls.sync_from_session()
        elif kind == "reset":  # same window and frames: the images' keys still hold (re-sending
            self.cursor = None  # them made the client revoke blobs still loading, e.g. at a lesson's start)
            self.header.content = self._header()
            self.cameras.reset()
            self.controls.sync_from_session()
        elif kind == "config":
            self.controls.sync_from_session(skip=info.get("origin") if info.get("source") == "viewer" else None)
            if info.get("source") == "encoder":
                self.notify("Learned encoder ready", f"trained for map {session.pairing.map_scene}; "
                                                     "used from the next step")
            elif info.get("source") != "viewer":
                self.notify("Parameters changed", "applied from the next step (see History)")
            self._show_encoder_wait(session)
        elif kind in ("encoder", "error"):
            self._show_encoder_wait(session)
            self.controls.sync_encoder()
            if kind == "error":
                self.notify("Filter error", info.get("message", ""), error=True)
        elif kind in ("branch", "compare", "teleport"):
            self.cursor = None
            if kind == "teleport":
                self._show_teleport(session, int(info.get("frame", 0)))
            if kind != "teleport":
                self.controls.sync_from_session()
            self.images.reset()
            self.cameras.reset()
            self.redraw()
            if kind == "compare" and info.get("branch") is None:
                self.compare.hide()
        elif kind == "playing":
            self.controls.set_playing(bool(info.get("playing")))
        self.history.content = history_text(session.log)

    def _show_teleport(self, session: Session, k: int) -> None:
        """Teleport (kidnap): say so in the status and draw where the query goes, at once."""
        self._teleport_frame = k
        seg = session.segments[-1] if getattr(session, "segments", None) else None
        where = f" to {seg[0]} frame {seg[1]}" if seg else ""
        self.status_head = (f"**teleported{where}:** from frame {k + 2} the query is there (thick green "
                            "camera); the filter is not told")
        T = session.window.gt(k + 1) if k + 1 < len(session.window) else None
        with self.target.atomic():
            self.cameras.show_teleport(T)
        self.notify("Teleported", f"the query jumps{where} after frame {k + 1}; step to see whether the "
                                  "filter notices")

    def _clear_teleport(self) -> None:
        self._teleport_frame = None
        self.status_head = ""
        self.cameras.show_teleport(None)

    @staticmethod
    def _encoder_line(session: Session) -> str:
        if not session.waiting_for_encoder:
            return ""
        tr = session.encoder_training
        if tr is not None:
            return (f"**Training:** {training_text(tr)} <small>(steps wait for it: nothing runs with the oracle "
                    "meanwhile)</small>")
        return f"**Waiting:** {session.encoders.waiting_message()}"

    def _show_encoder_wait(self, session: Session) -> None:
        """While no encoder is ready: the line under the status, the Train button (missing or
        failed), and the training progress in place of the predicted labels; once it is ready,
        the shown snapshot again."""
        waiting = session.waiting_for_encoder
        self.encoder_line.content = self._encoder_line(session)
        want_btn = session.encoder_status() in ("missing", "failed")
        if self.btn_train.visible != want_btn:
            self.btn_train.visible = want_btn
        if waiting:
            self.images.show_training(session.encoder_training, session.encoders.waiting_message())
            if session.latest() is None and not self.images.query.visible:
                self.images.show_query(session.window.frames[0])
            if session.latest() is None:
                self.status.content = fixed_lines(["<small>live</small>", "**waiting for the learned encoder**: "
                                                   "no step runs until it is ready",
                                                   f"<small>{session.encoders.waiting_message()}</small>"])
            self._training_shown = True
        elif self._training_shown:
            self._training_shown = False
            if self._shown is not None:
                self.redraw()  # the labels back in place of the progress

    def close(self) -> None:
        self.closed = True
        self.session.remove_listener(self)
