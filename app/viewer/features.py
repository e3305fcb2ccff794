"""Control folders for the teaching mode and lessons, kidnap and relocalisation (teleport the
query, global re-initialisation, a pose estimate by transform gizmo, augmented MCL), and
recordings and exports (session file, current view PNG, timeline GIF/MP4 rendered on the
server with :mod:`sg2loc.io.export`)."""

from __future__ import annotations

import tempfile
import threading
from pathlib import Path

import numpy as np
import viser

from sg2loc.io.export import ExportError, export_timeline, render_topdown

from sg2loc.learned.choice import ORACLE

from ..session import encoder_label, encoders_label
from .common import pose_to_viser
from .teaching import LESSON_BY_TITLE, LESSONS, explain, weight_modes

MAX_MODE_LABELS = 4
GIZMO_ABOVE = 0.4  #: m the pose gizmo sits above the highest particle


VIEW_KEY = ("**Key:** <span style='color:#1eaa3c'>■ green camera</span>: ground truth (GT, where the query "
            "camera really was) · <span style='color:#2864eb'>■ blue camera</span>: the estimate (MLE) · "
            "dots: particles, dark (light) → yellow (heavy)  \n"
            "<small>**MLE**: the maximum-likelihood estimate, the pose of the heaviest particle. "
            "**ESS**: effective sample size 1/Σw², how many particles really carry the weight "
            "(N when all weigh the same, 1 when one has it all). "
            "**stride**: the pixel spacing of the query rays scored this round (coarse rounds: large); "
            "\"1 ray per patch (40 px)\": the teaching preset casts one ray per patch centre instead."
            "</small>")


def lesson_for(spec):
    """The lesson whose window and preset ``spec`` opens exactly (the landing page's lesson
    links), or None."""
    for ls in LESSONS:
        if (spec.scene, spec.sequence, int(spec.start), int(spec.length or 0), spec.preset) == \
                (ls.scene, ls.sequence, ls.start, ls.length, ls.preset) and not getattr(spec, "overrides", None):
            return ls
    return None


def teaching_default(session) -> bool:
    """Teaching mode starts on for the sample scenes the lessons use (a visitor's first view)."""
    return session.spec.scene in {ls.scene for ls in LESSONS}


class TeachingView:
    """Built right after the Run buttons: the lesson card sits next to the buttons it refers to."""

    def __init__(self, viewer):
        self.viewer = viewer
        g = viewer.target.gui
        on = teaching_default(viewer.session)
        # The card first (what the phase did, then the lesson's text), so at 1280x720 it shows
        # under the Run buttons; the lesson picker and the key (read once) come after it.
        with g.add_folder("Teaching", expand_by_default=on):
            self.explain_md = g.add_markdown("")
            self.lesson_md = g.add_markdown("")
            self.on = g.add_checkbox("teaching mode", initial_value=on,
                                     hint="Explain each phase with its live numbers")
            self.lesson = g.add_dropdown("lesson", options=tuple(ls.title for ls in LESSONS),
                                         initial_value=LESSONS[0].title)
            self.btn_lesson = g.add_button("Start lesson", icon=viser.Icon.SCHOOL, color="violet")
            self.btn_contrast = g.add_button("Compare with the contrast (A/B)", icon=viser.Icon.ARROWS_SPLIT,
                                             hint="Run the lesson's healthy setting as B, same seed, in lockstep")
            self.key_md = g.add_markdown(VIEW_KEY, visible=on)
        self.current = None  #: the lesson started last
        # Teaching mode marks the weight's separated modes in 3D ("mode 1 · 45 %").
        self.mode_labels = [viewer.target.scene.add_label(
            f"/teaching/mode_{i}", "", position=(0.0, 0.0, 0.0), visible=False, font_screen_scale=1.1)
            for i in range(MAX_MODE_LABELS)]
        self.on.on_update(lambda ev: self._toggled())
        self.btn_lesson.on_click(lambda ev: self.start_lesson(self.lesson.value))
        self.btn_contrast.on_click(lambda ev: self.compare_contrast())

    def autostart(self, key: str | None = None) -> bool:
        """A lesson link (the landing page's "Start the lesson": ``lesson=<key>`` in the viewer
        link) opened at its lesson's exact window: start it. A scene card's link at the same
        window (``key`` None) no longer starts a lesson silently."""
        s = self.viewer.session
        ls = lesson_for(s.spec)
        if key is None or ls is None or ls.key != key or getattr(s, "replayed", None) or s.n_snapshots > 1:
            return False
        self.lesson.value = ls.title
        self.start_lesson(ls.title)
        return True

    def _toggled(self) -> None:
        self.key_md.visible = bool(self.on.value)
        self.viewer.redraw()

    def modes(self, snap) -> list[tuple[np.ndarray, str]]:
        """(position, text) of the snapshot's weight modes while teaching mode is on (else [])."""
        st = getattr(snap, "state", None)
        if not self.on.value or st is None or st.particles is None or snap.phase not in ("update", "resample"):
            return []
        ps = st.particles
        ms = weight_modes(ps)
        if len(ms) < 2 and snap.phase == "resample":
            return []
        return [(np.asarray(ps.xyz[i], float) + np.array([0.0, 0.0, 0.35]), f"mode {k + 1} · {m:.0%}")
                for k, (i, m) in enumerate(ms[:MAX_MODE_LABELS])]

    def apply_modes(self, modes) -> None:
        """Inside the viewer's atomic block."""
        for k, h in enumerate(self.mode_labels):
            if k < len(modes):
                h.position, h.text = tuple(float(x) for x in modes[k][0]), modes[k][1]
                h.visible = True
            elif h.visible:
                h.visible = False

    def text(self, prev, snap, index: int | None = None) -> str:
        if not self.on.value or snap is None:
            return ""
        s = self.viewer.session
        earlier = self.earlier_resample(snap, index) if snap.phase == "resample" and index else None
        return explain(prev, snap, s.config, len(s.window), earlier)

    def earlier_resample(self, snap, k: int):
        """The previous resample snapshot of ``snap`` (snapshot ``k``)'s round, or None when an
        init/reinit (or the round's start) comes first (:func:`app.viewer.teaching.depletion_text`)."""
        s = self.viewer.session
        for j in range(k - 1, max(k - 8, -1), -1):
            try:
                x = s.snapshot(j)
            except Exception:  # noqa: BLE001 - dropped from the history: unknown
                return None
            if x.round != snap.round or x.phase in ("init", "reinit"):
                return None
            if x.phase == "resample":
                return x
        return None

    def start_lesson(self, title: str) -> None:
        """Open the lesson's scene and window with its parameters (:meth:`Lesson.spec`), from the start."""
        ls = LESSON_BY_TITLE[title]
        v = self.viewer
        s = v.session
        if ls.scene not in s.root.scenes:
            v.notify("Lesson", f"this server has no {ls.scene!r} scene (the lessons use the sample scenes)",
                     error=True)
            return
        spec = ls.spec()
        self.current = ls
        self.on.value = True
        extra = f"\n\n<small>contrast: {ls.contrast}</small>" if ls.contrast else ""
        acc = spec.encoder.get("accuracy")
        extra += (f"\n\n<small>encoder: the simulated **{ORACLE}**, set to accuracy {acc:g}: this lesson turns "
                  "its knobs on purpose; it is not localization from pixels</small>")
        self.lesson_md.content = (f"**{ls.title}** ({ls.scene}/{ls.sequence}, frames {ls.start}+{ls.length})"
                                  f"\n\n{ls.text}{extra}")
        # Open first (it keeps the current parameters), then set the lesson's, then start over.
        v.controls._call(s.open, scene=spec.scene, sequence=spec.sequence, start=spec.start, length=spec.length)
        v.controls._call(s.configure, preset=spec.preset, overrides=spec.overrides, encoder=spec.encoder,
                         source="lesson")
        v.controls._call(s.reset)

    def compare_contrast(self) -> None:
        ls = self.current
        v = self.viewer
        if ls is None or not (ls.contrast_overrides or ls.contrast_encoder):
            v.notify("Lesson", "start a lesson with a contrast first (the symmetric room has none)")
            return
        v.controls._call(v.session.compare, overrides=dict(ls.contrast_overrides),
                         encoder=dict(ls.contrast_encoder) or None)


class KidnapView:
    def __init__(self, viewer):
        self.viewer = viewer
        s = viewer.session
        g = viewer.target.gui
        with g.add_folder("Kidnap and relocalize", expand_by_default=False):
            self.seq = g.add_dropdown("teleport to sequence", options=tuple(s.root.scenes[s.spec.scene].sequences),
                                      initial_value=s.spec.sequence)
            self.start = g.add_number("teleport to frame", 0, min=0, step=1)
            self.btn_teleport = g.add_button("Teleport the query", icon=viser.Icon.ARROWS_SHUFFLE,
                                             hint="The next frames come from there; the filter is not told")
            self.btn_global = g.add_button("Reinitialise globally", icon=viser.Icon.REFRESH,
                                           hint="Throw the estimate away: particles over the whole floor again")
            self.gizmo_on = g.add_checkbox("pose estimate gizmo", initial_value=False,
                                           hint="Drag the gizmo to where the camera is, then set it (AMCL's 2D pose estimate)")
            self.edge = g.add_slider("estimate spread (m)", 0.1, 2.0, 0.05, 0.6)
            self.btn_pose = g.add_button("Set pose estimate at gizmo", icon=viser.Icon.MAP_PIN)
            self.alpha_slow = g.add_number("augmented MCL α_slow", float(s.config.resample.alpha_slow),
                                           min=0.0, max=0.99, step=0.001,
                                           hint="0 = off. With α_fast > α_slow, resampling injects random "
                                                "particles when the likelihood drops (Thrun, AMCL)")
            self.alpha_fast = g.add_number("augmented MCL α_fast", float(s.config.resample.alpha_fast),
                                           min=0.0, max=0.99, step=0.01)
            self.btn_alpha = g.add_button("Apply α (augmented MCL)")
        self.gizmo = None
        self._gizmo_dz = 0.0
        c = viewer.controls
        self.btn_teleport.on_click(lambda ev: c._call(viewer.session.teleport, int(self.start.value), self.seq.value))
        self.btn_global.on_click(lambda ev: c._call(viewer.session.reinit_global))
        self.gizmo_on.on_update(lambda ev: self.show_gizmo(self.gizmo_on.value))
        self.btn_pose.on_click(lambda ev: self.set_pose())
        self.btn_alpha.on_click(lambda ev: c._call(
            viewer.session.configure, overrides={"resample.alpha_slow": float(self.alpha_slow.value),
                                                 "resample.alpha_fast": float(self.alpha_fast.value)},
            source="viewer"))

    def show_gizmo(self, on: bool) -> None:
        v = self.viewer
        if on and self.gizmo is None:
            T = v.cameras.last_mle
            g = v.session.graph
            if T is not None:
                pos, _ = pose_to_viser(T)
                yaw = float(np.arctan2(T[1, 2], T[0, 2]))
            else:
                pos = (np.asarray(g.bounds_min) + np.asarray(g.bounds_max)) / 2
                pos[2] = g.floor_z + 1.6
                yaw = 0.0
            wxyz = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
            pos = np.array(pos, float)
            z = self.gizmo_height(pos[2])
            self._gizmo_dz = z - pos[2]  # drawn higher; the estimate keeps the camera's height
            pos[2] = z
            self.gizmo = v.target.scene.add_transform_controls(
                "/pose_estimate", scale=0.8, position=tuple(float(x) for x in pos), wxyz=wxyz,
                active_axes=(True, True, False), disable_rotations=False, depth_test=False)
        elif not on and self.gizmo is not None:
            self.gizmo.remove()
            self.gizmo = None

    def gizmo_height(self, z: float) -> float:
        """The gizmo sits above the particle cloud (else the points hide its handles)."""
        snap = self.viewer.displayed()
        if snap is None or len(snap.xyz) == 0:
            return float(z)
        return max(float(z), float(np.max(np.asarray(snap.xyz)[:, 2])) + GIZMO_ABOVE)

    def gizmo_pose(self) -> tuple[np.ndarray, float] | None:
        if self.gizmo is None:
            return None
        w, x, y, z = (float(a) for a in self.gizmo.wxyz)
        yaw = float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))  # the gizmo's +x heading
        p = np.asarray(self.gizmo.position, float).copy()
        p[2] -= self._gizmo_dz
        return p, yaw

    def set_pose(self) -> None:
        gp = self.gizmo_pose()
        if gp is None:
            self.viewer.notify("Pose estimate", "tick 'pose estimate gizmo' and drag it first")
            return
        v = self.viewer
        xyz, yaw, edge = gp[0], gp[1], float(self.edge.value)
        try:
            fut = v.session.set_pose(xyz, yaw, edge)
        except Exception as e:  # noqa: BLE001 - a bad pose or a closed session: one line
            v.notify("Pose estimate not set", getattr(e, "message", str(e)), error=True)
            return
        v.notify("Setting the pose estimate", f"particles in a {edge:g} m cube around "
                                              f"({xyz[0]:.2f}, {xyz[1]:.2f}), heading {np.degrees(yaw):.0f}°")

        def done(f):
            exc = f.exception()
            if exc is not None:
                v.notify("Pose estimate not set", getattr(exc, "message", str(exc)), error=True)
            else:
                v.notify("Pose estimate set", f"{f.result().n_particles} particles around "
                                              f"({xyz[0]:.2f}, {xyz[1]:.2f}); step to see the filter refine it")
        fut.add_done_callback(done)


class RecordingsView:
    """Save the session, export the current view (PNG) and the timeline (GIF / MP4)."""

    def __init__(self, viewer):
        self.viewer = viewer
        g = viewer.target.gui
        with g.add_folder("Recordings and export", expand_by_default=False):
            self.btn_save = g.add_button("Save recording", icon=viser.Icon.DEVICE_FLOPPY,
                                         hint="Every branch's snapshots, parameters and the scene reference "
                                              "(open it with `sg2loc replay FILE` or from the landing page)")
            self.btn_png = g.add_button("Export view (PNG)", icon=viser.Icon.PHOTO,
                                        hint="The shown snapshot from above, rendered on the server")
            self.fmt = g.add_dropdown("animation format", options=("gif", "mp4"), initial_value="gif")
            self.btn_anim = g.add_button("Export timeline", icon=viser.Icon.MOVIE,
                                         hint="Every snapshot of this branch (and B when comparing), rendered on the server")
            self.md = g.add_markdown("")
        self.last_files: list[tuple[str, bytes]] = []
        self.btn_save.on_click(lambda ev: self._bg(self.save))
        self.btn_png.on_click(lambda ev: self._bg(self.export_png))
        self.btn_anim.on_click(lambda ev: self._bg(lambda: self.export_animation(self.fmt.value)))

    def _bg(self, fn) -> None:
        def run():
            try:
                fn()
            except ExportError as e:  # e.g. no MP4 encoder on this machine: one line
                self.md.content = f"<small>**not exported:** {e}</small>"
                self.viewer.notify("Export failed", str(e), error=True)
            except Exception as e:  # noqa: BLE001 - say why, keep serving
                self.viewer.notify("Export failed", f"{type(e).__name__}: {e}", error=True)
        threading.Thread(target=run, daemon=True, name="sg2loc-export").start()

    def _send(self, name: str, data: bytes) -> None:
        self.last_files.append((name, data))
        del self.last_files[:-4]
        t = self.viewer.client or self.viewer.target
        t.send_file_download(name, data, save_immediately=True)
        self.md.content = f"<small>sent {name} ({len(data) / 1024:.0f} KB)</small>"

    def save(self) -> None:
        s = self.viewer.session
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / f"sg2loc-{s.id}.sg2rec"
            s.save_recording(p).result(timeout=300)
            self._send(p.name, p.read_bytes())

    def export_png(self) -> None:
        from ..thumbnails import png_bytes

        v = self.viewer
        snap = v.displayed()
        if snap is None:
            return
        img = render_topdown(v.session.graph, snap, v.compare_snapshot_for(snap),
                             title=f"{v.session.spec.scene} · branch {v.session.branch.name} · encoder: "
                                   f"{encoder_label(v.session.snapshot_encoder(snap))}")
        self._send(f"sg2loc-{v.session.id}-step{snap.step}.png", png_bytes(img))

    def export_animation(self, fmt: str) -> None:
        v = self.viewer
        s = v.session
        snaps = s.snapshots()
        others = s.compare_snapshots() or None
        title = f"{s.spec.scene}/{s.spec.sequence} · branch {s.branch.name} · encoder: {encoders_label(s, snaps)}"
        self.md.content = f"<small>rendering {len(snaps)} frames…</small>"
        with tempfile.TemporaryDirectory() as d:
            p = export_timeline(Path(d) / f"sg2loc-{s.id}.{fmt}", s.graph, snaps, others, fps=4, title=title)
            self._send(p.name, p.read_bytes())
