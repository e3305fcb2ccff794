"""The refine phase's depth refinement in the 3D view: the window's query depth points at the
pose before (the filter's) and after (the solver's), two toggleable point clouds coloured by
|residual| (inliers blue → cyan, outliers orange → red, unmatched grey), a grey frustum at the
pose before, and the decision in the status line (:func:`decision_text`). The inspector's
"Depth refine from this particle" runs the stage from any pose of a snapshot
(:func:`depth_refine_from`, on the session's worker) and draws the same.

The points and residuals are the solver's own (``sg2loc.core.depth_refine.point_residuals``),
under the session's current ``depth_refine`` parameters; docs/explorer.md, "Depth refinement".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sg2loc.core.depth_refine import DRAW_POINTS, PointResiduals, point_residuals, refine_depth_window, refine_frames
from sg2loc.core.geometry import oplus, pose_errors, pose_from_state, state_from_pose

from .common import pose_to_viser
from .inspector import select_pose

INLIER_RAMP = ((20, 70, 215), (40, 205, 205))  #: |r| from 0 to the inlier threshold: blue → cyan
OUTLIER_RAMP = ((255, 170, 0), (205, 15, 25))  #: from the inlier threshold to the gate: orange → red
UNMATCHED = (150, 150, 150)  #: beyond the gates (moved, removed or unmapped surfaces): grey
START_COLOR = (110, 110, 110)  #: frustum at the pose before
POINT_SIZE = 0.03  #: m
IDLE_TEXT = ("<small>Shown after the **refine** phase when depth refinement is on (preset **refined**, "
             "or `depth_refine.enabled`); the Inspector's **Depth refine from this particle** runs it from "
             "any pose.</small>")


class Unavailable(ValueError):
    """Depth refinement cannot run in this session (it is off, or the window has no query depth)."""


def _ramp(ends, t: np.ndarray) -> np.ndarray:
    a, b = (np.asarray(e, np.float64) for e in ends)
    return a + np.clip(t, 0.0, 1.0)[:, None] * (b - a)


def residual_colors(res: PointResiduals, inlier_threshold: float) -> np.ndarray:
    """(n, 3) uint8 colours of ``res``'s points by |residual| (module docstring's scale)."""
    a = np.abs(np.asarray(res.residual, np.float64))
    out = np.tile(np.asarray(UNMATCHED, np.float64), (len(a), 1))
    inl = np.asarray(res.inlier, bool)
    out[inl] = _ramp(INLIER_RAMP, a[inl] / max(inlier_threshold, 1e-9))
    out_ = np.isfinite(a) & ~inl
    out[out_] = _ramp(OUTLIER_RAMP, (a[out_] - inlier_threshold) / max(res.gate - inlier_threshold, 1e-9))
    return np.round(out).astype(np.uint8)


def legend_image(inlier_threshold: float, gate: float, width: int = 300, height: int = 50) -> np.ndarray:
    """(H, W, 3) uint8: the |residual| colour bar from 0 to the gate, then the unmatched grey."""
    img = np.full((height, width, 3), 255, np.uint8)
    x0, x1, g0, g1 = 8, width - 86, width - 72, width - 8  # the bar, then the grey box
    thr = min(inlier_threshold, gate)
    v = (np.arange(x0, x1) - x0) / max(x1 - x0 - 1, 1) * gate
    cols = np.where((v < thr)[:, None], _ramp(INLIER_RAMP, v / max(thr, 1e-9)),
                    _ramp(OUTLIER_RAMP, (v - thr) / max(gate - thr, 1e-9)))
    img[16:30, x0:x1] = np.round(cols).astype(np.uint8)[None]
    img[16:30, g0:g1] = UNMATCHED
    xt = int(x0 + (x1 - x0) * thr / max(gate, 1e-9))
    img[14:32, max(xt - 1, x0):xt + 1] = 0
    font = cv2.FONT_HERSHEY_SIMPLEX

    def text(s, x, y, align, color=(40, 40, 40)):
        (tw, _), _ = cv2.getTextSize(s, font, 0.38, 1)
        x = {"left": x, "centre": x - tw // 2, "right": x - tw}[align]
        cv2.putText(img, s, (int(np.clip(x, 0, width - tw)), y), font, 0.38, color, 1, cv2.LINE_AA)

    grey = (110, 110, 110)
    text("inlier", (x0 + xt) // 2, 11, "centre", grey)
    text("outlier", (xt + x1) // 2, 11, "centre", grey)
    text("unmatched", (g0 + g1) // 2, 11, "centre", grey)
    text("0", x0, 44, "left")
    text(f"{thr * 100:.0f} cm", xt, 44, "centre")
    text(f"{gate * 100:.0f} cm", x1, 44, "right")
    return img


def _fin(*v) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)


def decision_text(d) -> str:
    """One markdown line: accepted or refused (with the reason), cost and inliers before → after,
    the solver's correction (Δyaw, Δ m) and the stage's seconds. Missing numbers are left out."""
    parts = ["depth refine **accepted**" if d.accepted else f"depth refine **refused** ({d.reason})"]
    if _fin(d.cost_before, d.cost_after):
        parts.append(f"cost {d.cost_before:.3f} → {d.cost_after:.3f}")
    if _fin(d.inliers_before, d.inliers_after):
        parts.append(f"inliers {d.inliers_before:.0%} → {d.inliers_after:.0%}")
    if _fin(d.delta_yaw_deg, d.delta_m):
        parts.append(f"Δyaw {d.delta_yaw_deg:+.2f}° · Δ {d.delta_m:.3f} m")
    parts.append(f"{d.seconds:.2f} s")
    return " · ".join(parts)


def after_pose(d) -> np.ndarray | None:
    """The pose the "after" points are drawn at: the solver's (also when refused); recordings
    made before the summary carried it have it only when accepted."""
    if getattr(d, "solver_pose", None) is not None:
        return np.asarray(d.solver_pose, float)
    return np.asarray(d.world_from_cam, float) if d.accepted else None


def refine_clouds(window, scene, d, cfg, max_points: int = DRAW_POINTS
                  ) -> tuple[PointResiduals | None, PointResiduals | None]:
    """(before, after) points of summary ``d``, or None where there is nothing to place."""
    if d is None:
        return None, None
    try:
        before = point_residuals(window, scene, d.start_pose, cfg, max_points)
    except ValueError:  # no query depth
        return None, None
    T = after_pose(d)
    return before, None if T is None else point_residuals(window, scene, T, cfg, max_points)


def carry_to_last(window, pose: np.ndarray, k: int) -> np.ndarray:
    """(4, 4) pose of the window's last frame from ``pose`` (4, 4) of frame ``k``, by the odometry
    (the stage refines the last frame, as the refine phase does)."""
    L = len(window)
    if k >= L - 1:
        return np.asarray(pose, float)
    xyz, yaw, _ = state_from_pose(pose)
    x1, y1 = oplus(xyz[None], np.array([yaw]), window.motion_between(k, L - 1))
    return pose_from_state(x1, y1, window.tilt(L - 1))[0].astype(float)


def depth_refine_from(session, snap, which: str, rank: int = 1, max_points: int = DRAW_POINTS) -> dict:
    """Worker-thread work: the depth refinement from the inspector's choice in ``snap`` (carried
    to the window's last frame) under the session's parameters, with the points to draw.
    One-line :class:`Unavailable` when refinement is off or there is no query depth;
    ValueError when the snapshot has no such pose."""
    loc = session.loc
    win, cfg = loc.window, loc.config.depth_refine
    if not cfg.enabled:
        raise Unavailable("depth refinement is off in this session's parameters: pick the 'refined' preset "
                          "(or set depth_refine.enabled)")
    L = len(win)
    frames = refine_frames(L, cfg)
    if win.depth_intrinsics is None or all(win.frames[j].depth is None for j in frames):
        raise Unavailable(f"sequence {session.spec.sequence!r} has no query depth in frames {frames[0] + 1}–"
                          f"{frames[-1] + 1} of the window: depth refinement needs it")
    pose, weight_rank, title = select_pose(session, snap, which, rank)
    k = int(snap.frame)
    start = carry_to_last(win, pose, k)
    d = refine_depth_window(loc, start)
    before, after = refine_clouds(win, loc.scene, d, cfg, max_points)
    gt = win.gt(L - 1)
    errors = None if gt is None else {"before": pose_errors(start, gt), "after": pose_errors(d.world_from_cam, gt)}
    return {"which": which, "title": title, "weight_rank": weight_rank, "frame": k, "last_frame": L - 1,
            "step": int(snap.step), "pose": pose, "start_pose": start, "summary": d, "before": before,
            "after": after, "errors": errors}


def _cell(v, f: str) -> str:
    return f.format(v) if _fin(v) else "–"


def result_markdown(res: dict) -> str:
    """The inspector's table of one :func:`depth_refine_from` result."""
    d = res["summary"]
    carried = (f", carried from frame {res['frame'] + 1} to frame {res['last_frame'] + 1} by the odometry"
               if res["frame"] != res["last_frame"] else "")
    lines = [f"**depth refine from the {res['title']}** · step {res['step']}{carried}  ", decision_text(d), "",
             "| | before | after |", "|---|---|---|",
             f"| robust cost (0–1) | {_cell(d.cost_before, '{:.3f}')} | {_cell(d.cost_after, '{:.3f}')} |",
             f"| inliers | {_cell(d.inliers_before, '{:.0%}')} | {_cell(d.inliers_after, '{:.0%}')} |",
             f"| inlier RMS | {_cell(d.rms_before * 100, '{:.1f} cm')} | {_cell(d.rms_after * 100, '{:.1f} cm')} |",
             f"| semantic (0–2) | {_cell(d.semantic_before, '{:.3f}')} | {_cell(d.semantic_after, '{:.3f}')} |"]
    if res.get("errors"):
        (pb, rb), (pa, ra) = res["errors"]["before"], res["errors"]["after"]
        lines.append(f"| error to GT | {pb:.3f} m / {rb:.2f}° | {pa:.3f} m / {ra:.2f}° |")
    fr = f"frames {d.frames[0] + 1}–{d.frames[-1] + 1}" if d.frames else "no frames"
    lines.append(f"\n<small>{d.points} depth points of {fr}; {d.iterations} iterations, rank {d.rank}; "
                 "'after' is the solver's pose (kept only when accepted); current parameters</small>")
    return "\n".join(lines)


@dataclass
class DepthPayload:
    before: PointResiduals | None
    after: PointResiduals | None
    before_colors: np.ndarray | None
    after_colors: np.ndarray | None
    start: np.ndarray | None  #: (4, 4) the pose before (its frustum)
    text: str
    legend_key: tuple  #: (inlier threshold, gate)


class DepthRefineView:
    """Folder "Depth refinement" (toggles, legend, what is drawn) and its scene nodes."""

    def __init__(self, viewer):
        self.viewer = viewer
        t = viewer.target
        g, sc = t.gui, t.scene
        z, zc = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)
        self.before = sc.add_point_cloud("/depth_refine/before", points=z, colors=zc, point_size=POINT_SIZE * 0.8,
                                         point_shape="square", precision="float32", visible=False)
        self.after = sc.add_point_cloud("/depth_refine/after", points=z, colors=zc, point_size=POINT_SIZE,
                                        point_shape="circle", precision="float32", visible=False)
        self.start = None  # the frustum at the pose before (made on first use)
        cfg = viewer.session.config.depth_refine
        self._legend_key = (cfg.inlier_threshold, cfg.thresholds[-1])
        with g.add_folder("Depth refinement", expand_by_default=False):
            self.md = g.add_markdown(IDLE_TEXT)
            self.show_before = g.add_checkbox("depth points before", initial_value=True,
                                              hint="The query depth at the filter's pose (squares, grey frustum)")
            self.show_after = g.add_checkbox("depth points after", initial_value=True,
                                             hint="The query depth at the solver's pose (circles; kept only when accepted)")
            self.legend = g.add_image(legend_image(*self._legend_key), label="|residual| of each depth point",
                                      format="png")
        self.show_before.on_update(lambda ev: self._toggle())
        self.show_after.on_update(lambda ev: self._toggle())
        self.shown: DepthPayload | None = None
        self._cache: dict[int, tuple] = {}  # id(summary) -> (summary, before, after)
        self._pinned = None  # (snapshot, payload): an inspector result, until another snapshot is drawn
        self.last: dict | None = None  #: the inspector's last result (or {"error": message})

    # ---- payloads (outside any lock) ----------------------------------------------------
    def _clouds(self, session, d):
        hit = self._cache.get(id(d))
        if hit is not None and hit[0] is d:
            return hit[1], hit[2]
        cfg = session.config.depth_refine
        before, after = refine_clouds(session.window, session.loc.scene, d, cfg)
        if len(self._cache) > 8:
            self._cache.clear()
        self._cache[id(d)] = (d, before, after)
        return before, after

    def payload(self, session, d, before, after, source: str) -> DepthPayload:
        cfg = session.config.depth_refine
        thr = cfg.inlier_threshold
        if before is None:
            text = f"**{source}**: {decision_text(d)}  \n<small>no query depth to draw</small>"
        else:
            fr = f"frames {d.frames[0] + 1}–{d.frames[-1] + 1}" if d.frames else "the window"
            after_what = ("the solver's pose, kept" if d.accepted else
                          "the solver's proposal, refused: the filter's pose is kept") if after is not None else "none"
            text = (f"**{source}**: {decision_text(d)}  \n"
                    f"<small>{before.total} depth points of {fr} (drawn {len(before.points)}); "
                    f"**before** (squares, grey frustum): the pose it started from, {before.inliers:.0%} inliers; "
                    f"**after** (circles): {after_what}"
                    + (f", {after.inliers:.0%} inliers" if after is not None else "") + "</small>")
        return DepthPayload(before, after, None if before is None else residual_colors(before, thr),
                            None if after is None else residual_colors(after, thr),
                            np.asarray(d.start_pose, float), text, (thr, before.gate if before else cfg.thresholds[-1]))

    def prepare(self, session, snap) -> DepthPayload | None:
        if self._pinned is not None:
            if self._pinned[0] is snap:
                return self._pinned[1]
            self._pinned = None
        d = getattr(snap, "depth_refine", None)
        if d is None:
            return None
        before, after = self._clouds(session, d)
        return self.payload(session, d, before, after, f"refine phase (step {snap.step})")

    # ---- handles (inside the viewer's atomic block) --------------------------------------
    def apply(self, p: DepthPayload | None) -> None:
        self.shown = p
        for h, res, cols, on in ((self.before, p and p.before, p and p.before_colors, self.show_before.value),
                                 (self.after, p and p.after, p and p.after_colors, self.show_after.value)):
            if res is None or len(res.points) == 0:
                h.visible = False
                continue
            h.points = res.points
            h.colors = cols
            h.visible = bool(on)
        self._show_start(None if p is None or p.before is None else p.start)
        if p is None:
            if self.md.content != IDLE_TEXT:
                self.md.content = IDLE_TEXT
            return
        self.md.content = p.text
        if p.legend_key != self._legend_key:
            self.legend.image = legend_image(*p.legend_key)
            self._legend_key = p.legend_key

    def _show_start(self, T) -> None:
        if T is None:
            if self.start is not None:
                self.start.visible = False
            return
        if self.start is None:
            intr = self.viewer.cameras.intr
            self.start = self.viewer.target.scene.add_camera_frustum(
                "/depth_refine/start", fov=float(2 * np.arctan2(intr.height / 2, intr.fy)),
                aspect=intr.width / intr.height, scale=0.3, color=START_COLOR, thickness=0.015,
                cast_shadow=False, receive_shadow=False, visible=False)
        self.start.position, self.start.wxyz = pose_to_viser(T)
        self.start.visible = bool(self.show_before.value)

    def _toggle(self) -> None:
        p = self.shown
        self.before.visible = bool(self.show_before.value and p is not None and p.before is not None
                                   and len(p.before.points))
        self.after.visible = bool(self.show_after.value and p is not None and p.after is not None
                                  and len(p.after.points))
        if self.start is not None:
            self.start.visible = bool(self.show_before.value and p is not None and p.before is not None)

    # ---- the inspector's action ---------------------------------------------------------
    def request(self, which: str, rank: int, md=None) -> None:
        """Run :func:`depth_refine_from` on the displayed snapshot (session worker); its table goes
        to ``md`` (the inspector's markdown), its points to the 3D view."""
        v = self.viewer
        snap = v.displayed()
        if snap is None:
            return
        if md is not None:
            md.content = f"depth-refining from the {which} pose…"
        try:
            fut = v.session.submit(lambda: depth_refine_from(v.session, snap, which, rank))
        except Exception as e:  # noqa: BLE001 - a closed session
            v.notify("Depth refine", str(e), error=True)
            return

        def done(f):
            exc = f.exception()
            if exc is not None:
                msg = (str(exc).splitlines() or [type(exc).__name__])[0]
                if not isinstance(exc, ValueError):
                    msg = f"{type(exc).__name__}: {msg}"
                if md is not None:
                    md.content = f"**cannot depth-refine:** {msg}"
                v.notify("Depth refine", msg, error=True)
                self.last = {"error": msg}
                return
            res = f.result()
            p = self.payload(v.session, res["summary"], res["before"], res["after"],
                             f"inspector: from the {res['title']}")
            with v._render_lock, v.target.atomic():  # not between a scrub's prepare and apply
                self._pinned = (snap, p)
                if md is not None:
                    md.content = result_markdown(res)
                self.apply(p)
            v.cameras.show_inspected(res["start_pose"])
            self.last = res

        fut.add_done_callback(done)
