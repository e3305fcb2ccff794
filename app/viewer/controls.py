"""Controls: the status line, scene/sequence pickers, run buttons (Step = one phase, Next frame,
Run round, Run to end, Play/Pause with speed, Reset, Seed), live filter parameters with a
preset picker, the encoder picker (learned, the default / simulated, the oracle / precomputed,
by their titles from sg2loc.learned.choice) with the oracle's settings, view toggles, and the
history log.

Callbacks only enqueue work on the session (its worker thread runs it) and never wait for it;
outcomes come back through the session's listener (the Viewer) or a future's callback.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import viser
from scipy.stats import norm

from sg2loc.core.config import PRESETS, field_docs
from sg2loc.learned.choice import ENCODER_KINDS, ORACLE, encoder_title

from ..session import SessionError
from ..session.encoders import duration_text

STRIDE_OPTIONS = ("20", "20,12", "20,8", "20,8,4", "20,12,20", "16,8,4", "12,6")
BOX_OPTIONS = ("1.2", "1.6", "1.6,0.8", "1.2,0.6", "2.0,1.0", "1.6,0.8,0.4")


@dataclass(frozen=True)
class Param:
    key: str  #: dotted config key, or "encoder.<field>", or a pseudo key (kld.delta)
    label: str
    kind: str  #: "slider" | "number" | "choice"
    lo: float = 0.0
    hi: float = 1.0
    step: float = 0.01
    options: tuple = ()


FILTER_PARAMS = (
    Param("observation.sigma", "σ likelihood", "slider", 0.02, 2.0, 0.01),
    Param("observation.lambda_semantic", "λ semantic", "slider", 0.0, 2.0, 0.05),
    Param("observation.lambda_depth", "λ depth", "slider", 0.0, 2.0, 0.05),
    Param("observation.lambda_rgb", "λ RGB", "slider", 0.0, 2.0, 0.05),
    Param("rounds.strides", "strides per round", "choice", options=STRIDE_OPTIONS),
    Param("rounds.box_sizes", "box sizes (m)", "choice", options=BOX_OPTIONS),
    Param("motion.sigma_trans", "motion noise (m)", "slider", 0.0, 0.3, 0.005),
    Param("motion.sigma_rot", "motion noise (rad)", "slider", 0.0, 0.3, 0.005),
    Param("init.cell_size", "init cell size (m)", "slider", 0.1, 1.0, 0.05),
    Param("init.samples_per_cell", "init samples per cell", "number", 1, 10, 1),
    Param("resample.epsilon", "KLD ε", "slider", 0.01, 0.5, 0.01),
    Param("kld.delta", "KLD δ", "slider", 0.001, 0.3, 0.001),
    Param("resample.min_particles", "KLD min particles", "number", 1, 20000, 10),
    Param("resample.max_particles", "KLD max particles", "number", 1, 20000, 10),
)
ENCODER_PARAMS = (
    Param("encoder.accuracy", "encoder accuracy", "slider", 0.0, 1.0, 0.05),
    Param("encoder.same_class_share", "confusion (same class)", "slider", 0.0, 1.0, 0.05),
    Param("encoder.noise", "embedding noise", "slider", 0.0, 2.0, 0.05),
)
HINTS = {
    "kld.delta": "KLD δ: the bound holds with probability 1 - δ (sets resample.z_quantile = z_{1-δ}).",
    "encoder.accuracy": "Probability that a patch's embedding points to its true object.",
    "encoder.same_class_share": "Of the wrong patches, the share pointing to another object of the same class.",
    "encoder.noise": "Std. dev. of the Gaussian added to the target embedding.",
}


ENCODER_HINT = ("learned (the default): the map's encoder trained from the map alone, reading only the query's "
                "pixels (shipped or cached, else trained now while the steps wait); simulated: an " + ORACLE
                + " at the set accuracy, for teaching: its results are an upper bound; precomputed: stored features")
KIND_BY_TITLE = {encoder_title(k): k for k in ENCODER_KINDS}  #: the picker shows titles, the session takes kinds


def encoder_text(session) -> str:
    """One markdown line: the encoder in use, where its weights came from, or training progress."""
    kind, wanted, tr = session.encoder_kind, session.encoder_wanted, session.encoder_training
    if kind is None and wanted == "learned":
        if tr is not None:
            return "<small>" + training_text(tr) + "; steps wait for it (no oracle meanwhile)</small>"
        msg = session.encoders.waiting_message() if hasattr(session, "encoders") else None
        return f"<small>**waiting:** {msg or 'waiting for the learned encoder'}</small>"
    if kind == "learned":
        src = session.encoder_source or {}
        acc = src.get("held_out_accuracy")
        how = {"shipped": "shipped with the map", "cache": "from the cache", "trained": "trained now"}.get(
            src.get("source"), "")
        n, nd = int(src.get("networks", 1)), int(src.get("depth_networks", 0))
        return (f"<small>learned encoder of map **{src.get('map', session.pairing.map_scene)}** ({how}"
                + (f"; {n} networks averaged" if n > 1 else "")
                + (f", {nd} with depth" if n > 1 and nd else "; reads depth" if nd else "")
                + (f"; held-out render accuracy {acc:.0%}" if acc is not None else "")
                + "): reads only the query's RGB and depth; the panel shows its predictions and confidence</small>")
    if kind == "precomputed":
        return "<small>precomputed: the stored patch features of this sequence</small>"
    return (f"<small>**{ORACLE}**: the simulated encoder, from the frame's GT labels at the settings below; "
            "its results are an upper bound, not localization from pixels</small>")


def training_eta(tr: dict) -> str:
    """", about 40 s left in this stage" from the progress record's ``eta_s`` (blank before the rate is known)."""
    eta = tr.get("eta_s")
    if eta is None:
        return ""
    return f", about {duration_text(eta)} left in this stage"


def training_text(tr: dict) -> str:
    """"learned encoder for map M: training 340/1500 steps (23 %)", with "network 2/2" for
    an ensemble's second member (stage "train 2/2")."""
    kind, _, member = str(tr.get("stage", "")).partition(" ")
    stage = "rendering training views" if kind == "render" else "training"
    unit = "views" if kind == "render" else "steps"
    net = f" network {member}:" if member else ""
    done, total = int(tr.get("done", 0)), int(tr.get("total", 0))
    frac = f" ({done / total:.0%})" if total else ""
    return (f"learned encoder for map **{tr.get('map', '?')}**:{net} {stage} {done}/{total or '?'} {unit}{frac}"
            + training_eta(tr))


def ray_spacings(cfg, intr) -> list[int]:
    """The ray spacing (px) of each round as the run casts it (``Localizer.bundle``): the round's
    stride, or, with ``patch_centre_rays`` (the teaching preset), the patch size in every round."""
    if cfg.patch_centre_rays:
        cols, rows = cfg.patch_grid
        return [min(intr.width // cols, intr.height // rows)] * len(cfg.rounds.strides)
    return [int(x) for x in cfg.rounds.strides]


def rays_short(cfg, spacing: int) -> str:
    """The status's words for one round's rays: "stride 20 px", or "1 ray per patch (40 px)"."""
    return f"1 ray per patch ({spacing} px)" if cfg.patch_centre_rays else f"stride {spacing} px"


def rays_text(cfg, intr) -> str:
    """The Parameters panel's line under "strides per round": the rays each round really casts,
    in the status's words, so the panel and the status never disagree."""
    sp = ray_spacings(cfg, intr)
    per = ", ".join(f"round {k + 1}: {rays_short(cfg, x)}" for k, x in enumerate(sp))
    if cfg.patch_centre_rays:
        return (f"<small>rays this run: {per}. This preset casts one ray per patch centre, so the strides "
                f"{_fmt_tuple(cfg.rounds.strides)} only set the number of rounds ({len(sp)}).</small>")
    return f"<small>rays this run: {per}.</small>"


def _fmt_tuple(v) -> str:
    return ",".join(f"{x:g}" for x in v)


def config_value(session, p: Param) -> Any:
    """The widget value of ``p`` from the session's current config."""
    if p.key.startswith("encoder."):
        return float(getattr(session.encoder_config, p.key.split(".", 1)[1]))
    cfg = session.config
    if p.key == "kld.delta":
        return float(np.clip(round(float(norm.sf(cfg.resample.z_quantile)), 3), p.lo, p.hi))
    group, name = p.key.split(".")
    v = getattr(getattr(cfg, group), name)
    if p.kind == "choice":
        return _fmt_tuple(v)
    if p.kind == "number":
        return int(v)
    return float(np.clip(v, p.lo, p.hi))


def widget_overrides(session, p: Param, value) -> tuple[dict, dict]:
    """(config overrides, encoder settings) for a widget value."""
    if p.key.startswith("encoder."):
        return {}, {p.key.split(".", 1)[1]: float(value)}
    if p.key == "kld.delta":
        d = float(np.clip(value, 1e-6, 0.5))
        return {"resample.z_quantile": round(float(norm.isf(d)), 4)}, {}
    if p.key == "rounds.strides":
        strides = [int(x) for x in str(value).split(",") if x.strip()]
        rc = session.config.rounds
        need = max(len(strides) - 1, 0)
        boxes, yaws = list(rc.box_sizes), list(rc.yaw_sigmas)
        while len(boxes) < need:  # a round more: halve the last box, as the paper's 1.6 -> 0.8
            boxes.append(round((boxes[-1] if boxes else 1.6) / 2, 3))
        while len(yaws) < need:
            yaws.append(round((yaws[-1] if yaws else 0.2) / 2, 3))
        return {"rounds.strides": _fmt_tuple(strides), "rounds.box_sizes": _fmt_tuple(boxes),
                "rounds.yaw_sigmas": _fmt_tuple(yaws)}, {}
    if p.kind == "number":
        return {p.key: int(value)}, {}
    return {p.key: value}, {}


class Controls:
    """The main control panel of one viewer."""

    def __init__(self, viewer, scenes: list[str]):
        self.viewer = viewer
        self.session = viewer.session
        self._sync = threading.local()
        self.widgets: dict[str, Any] = {}
        self._reset_lock = threading.Lock()
        self._reset_timer: threading.Timer | None = None

        self.params = {p.key: p for p in (*FILTER_PARAMS, *ENCODER_PARAMS)}
        self._docs = field_docs()
        self._scenes = scenes

    def build_run(self) -> None:
        g, s = self.viewer.target.gui, self.session
        with g.add_folder("Run", expand_by_default=True):
            self.btn_step = g.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT,
                                         hint="One phase: init, predict, update, resample, reinit, refine")
            self.btn_frame = g.add_button("Next frame", icon=viser.Icon.PLAYER_SKIP_FORWARD,
                                          hint="Run to the next frame's update")
            self.btn_round = g.add_button("Run round", icon=viser.Icon.REPEAT_ONCE,
                                          hint="Run to the end of the current coarse-to-fine round")
            self.btn_all = g.add_button("Run to end", icon=viser.Icon.PLAYER_TRACK_NEXT_FILLED)
            self.btn_play = g.add_button("Play", icon=viser.Icon.PLAYER_PLAY, color="green")
            self.speed = g.add_slider("speed (steps/s)", 0.5, 30.0, 0.5, float(s.speed))
            self.btn_reset = g.add_button("Reset", icon=viser.Icon.REFRESH, color="gray")
            self.seed = g.add_number("seed", int(s.seed), min=0, step=1, hint="Seed of the run (reset with it)")
        self.btn_step.on_click(lambda ev: self._step("phase"))
        self.btn_frame.on_click(lambda ev: self._step("frame"))
        self.btn_round.on_click(lambda ev: self._step("round"))
        self.btn_all.on_click(lambda ev: self._step("all"))
        self.btn_play.on_click(lambda ev: self._toggle_play())
        self.btn_reset.on_click(lambda ev: self._reset_clicked())
        self.speed.on_update(self._guard(lambda ev: self._call(self.session.set_speed, float(self.speed.value))))
        self.seed.on_update(self._guard(lambda ev: self._call(self.session.reset, int(self.seed.value))))

    def build_query(self) -> None:
        g, s = self.viewer.target.gui, self.session
        with g.add_folder("Query", expand_by_default=True):
            self.scene = g.add_dropdown("scene", options=tuple(self._scenes), initial_value=s.spec.scene,
                                        hint="Query scene (its map: the cross-temporal pairing)")
            self.sequence = g.add_dropdown("sequence", options=self._sequences(s.spec.scene),
                                           initial_value=s.spec.sequence)
            self.start = g.add_number("start frame", int(s.spec.start), min=0, step=1)
            self.length = g.add_number("length", int(s.spec.length), min=1, step=1,
                                       hint="Frames in the window (the paper's L)")
        self.scene.on_update(self._guard(lambda ev: self._open(scene=self.scene.value)))
        self.sequence.on_update(self._guard(lambda ev: self._open(sequence=self.sequence.value)))
        self.start.on_update(self._guard(lambda ev: self._open(start=int(self.start.value))))
        self.length.on_update(self._guard(lambda ev: self._open(length=int(self.length.value))))

    def build_params(self) -> None:
        g, s = self.viewer.target.gui, self.session
        with g.add_folder("Parameters", expand_by_default=False):
            self.preset = g.add_dropdown("preset", options=tuple(PRESETS), initial_value=s.spec.preset,
                                         hint="Replaces every parameter with the preset's values")
            for p in FILTER_PARAMS:
                self.widgets[p.key] = self._add_param(g, p, HINTS.get(p.key) or self._docs.get(p.key))
                if p.key == "rounds.strides":
                    self.rays_md = g.add_markdown(rays_text(s.config, s.window.intrinsics))
        self.preset.on_update(self._guard(lambda ev: self._preset_changed()))
        with g.add_folder("Encoder", expand_by_default=False):
            self.encoder_kind = g.add_dropdown("encoder", options=tuple(encoder_title(k) for k in s.encoder_kinds()),
                                               initial_value=encoder_title(s.encoder_wanted), hint=ENCODER_HINT)
            self.encoder_info = g.add_markdown(encoder_text(s))
            for p in ENCODER_PARAMS:
                self.widgets[p.key] = self._add_param(g, p, HINTS.get(p.key))
        for p in (*FILTER_PARAMS, *ENCODER_PARAMS):
            w = self.widgets[p.key]
            w.on_update(self._guard(self._param_changed(p, w)))
        self.encoder_kind.on_update(self._guard(lambda ev: self._encoder_picked()))
        self.sync_encoder()

    def _encoder_picked(self) -> None:
        # applied to the live run at once (a learned encoder not on disk trains meanwhile)
        kind = KIND_BY_TITLE.get(self.encoder_kind.value, self.encoder_kind.value)
        self._call(self.session.configure, encoder={"kind": kind}, source="viewer", origin="encoder.kind")

    def sync_encoder(self) -> None:
        """The picker, its info line and the simulated sliders (enabled only while it is chosen)."""
        s = self.session
        self._sync.on = True
        try:
            kinds = tuple(encoder_title(k) for k in s.encoder_kinds())
            if tuple(self.encoder_kind.options) != kinds:
                self.encoder_kind.options = kinds
            if self.encoder_kind.value != encoder_title(s.encoder_wanted):
                self.encoder_kind.value = encoder_title(s.encoder_wanted)
            text = encoder_text(s)
            if self.encoder_info.content != text:
                self.encoder_info.content = text
            off = s.encoder_wanted != "simulated"
            for p in ENCODER_PARAMS:
                if self.widgets[p.key].disabled != off:
                    self.widgets[p.key].disabled = off
        finally:
            self._sync.on = False

    # ---- widgets -------------------------------------------------------------------------
    def _sequences(self, scene: str) -> tuple[str, ...]:
        seqs = self.session.root.scenes[scene].sequences
        return tuple(seqs) or ("(none)",)

    def _add_param(self, g, p: Param, hint: str | None):
        v = config_value(self.session, p)
        if p.kind == "slider":
            return g.add_slider(p.label, p.lo, p.hi, p.step, float(v), hint=hint)
        if p.kind == "number":
            return g.add_number(p.label, int(v), min=int(p.lo), max=int(p.hi), step=int(p.step), hint=hint)
        opts = tuple(p.options) if v in p.options else (v, *p.options)
        return g.add_dropdown(p.label, options=opts, initial_value=v, hint=hint)

    def _guard(self, fn: Callable) -> Callable:
        """Ignore callbacks fired by our own server-side value syncs."""
        def cb(ev):
            if getattr(self._sync, "on", False):
                return
            fn(ev)
        return cb

    def _param_changed(self, p: Param, w) -> Callable:
        def cb(ev):
            ov, enc = widget_overrides(self.session, p, w.value)
            if self.viewer.cursor is not None:  # rewound: the change waits for "Re-run from here"
                self.viewer.timeline.hold(overrides=ov, encoder=enc)
                return
            self._call(self.session.configure, overrides=ov, encoder=enc, source="viewer", origin=p.key)
        return cb

    def _preset_changed(self) -> None:
        if self.viewer.cursor is not None:
            self.viewer.timeline.hold(preset=self.preset.value)
            return
        self._call(self.session.configure, preset=self.preset.value, source="viewer")

    def _step(self, unit: str) -> None:
        """A Run button: queued on the session; while the learned encoder trains, say it waits."""
        self._call(self.session.step, unit)
        if self.session.encoder_status() == "training":
            self.viewer.notify("Step queued", "waiting for the learned encoder: the step runs when it is ready "
                                              "(the predicted-labels panel shows the training)")

    def _call(self, fn, *args, **kwargs) -> None:
        """Enqueue on the session; report failures as a notification and resync widgets."""
        try:
            fut = fn(*args, **kwargs)
        except SessionError as e:
            self.viewer.notify("Not applied", e.message, error=True)
            self.sync_from_session()
            return
        except Exception as e:  # noqa: BLE001 - keep serving; say why
            self.viewer.notify("Not applied", f"{type(e).__name__}: {e}", error=True)
            self.sync_from_session()
            return

        def done(f):
            exc = f.exception()
            if exc is not None:
                msg = exc.message if isinstance(exc, SessionError) else f"{type(exc).__name__}: {exc}"
                self.viewer.notify("Failed", msg, error=True)
                self.sync_from_session()

        fut.add_done_callback(done)

    RESET_LABEL = "Reset"
    CONFIRM_LABEL = "Confirm reset (click again)"
    confirm_seconds = 4.0  #: how long the second click of a reset stays armed

    def _reset_clicked(self) -> None:
        """A reset wipes the run: the first click only arms it (the button asks to confirm for
        :attr:`confirm_seconds`), the second resets; a click aimed elsewhere cannot wipe a run."""
        with self._reset_lock:
            armed = self._reset_timer is not None
            if armed:
                self._reset_timer.cancel()
                self._reset_timer = None
            else:
                self._reset_timer = threading.Timer(self.confirm_seconds, self._disarm_reset)
                self._reset_timer.daemon = True
                self._reset_timer.start()
        if armed:
            self._show_reset(False)
            self._call(self.session.reset, int(self.seed.value))
        else:
            self._show_reset(True)

    def _disarm_reset(self) -> None:
        with self._reset_lock:
            self._reset_timer = None
        self._show_reset(False)

    def _show_reset(self, armed: bool) -> None:
        self.btn_reset.label = self.CONFIRM_LABEL if armed else self.RESET_LABEL
        self.btn_reset.color = "red" if armed else "gray"

    def _toggle_play(self) -> None:
        if self.session.playing:
            self._call(self.session.pause)
        else:
            self._call(self.session.play, float(self.speed.value))

    def _open(self, **kw) -> None:
        if kw.get("scene") is not None:
            # New scene: its first sequence, from frame 0, default length.
            self._call(self.session.open, scene=kw["scene"])
        else:
            self._call(self.session.open, **kw)

    # ---- sync from the session (worker thread or callbacks) ------------------------------
    def sync_from_session(self, skip: str | None = None) -> None:
        """Set every widget to the session's values. ``skip``: the widget whose own edit caused
        this (left alone, so a slider being dragged is not pulled back to an older value)."""
        s = self.session
        self._sync.on = True
        try:
            if self.scene.value != s.spec.scene:
                self.scene.value = s.spec.scene
            seqs = self._sequences(s.spec.scene)
            if tuple(self.sequence.options) != seqs:
                self.sequence.options = seqs
            self.sequence.value = s.spec.sequence
            self.start.value = int(s.spec.start)
            self.length.value = int(s.spec.length)
            self.seed.value = int(s.seed)
            self.preset.value = s.spec.preset
            for key, w in self.widgets.items():
                if key == skip:
                    continue
                p = self.params[key]
                v = config_value(s, p)
                if p.kind == "choice" and v not in w.options:
                    w.options = (v, *p.options)
                w.value = v
            text = rays_text(s.config, s.window.intrinsics)
            if self.rays_md.content != text:
                self.rays_md.content = text
            self.set_playing(s.playing)
        finally:
            self._sync.on = False
        self.sync_encoder()

    def set_playing(self, playing: bool) -> None:
        self.btn_play.label = "Pause" if playing else "Play"
        self.btn_play.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
        self.btn_play.color = "orange" if playing else "green"
