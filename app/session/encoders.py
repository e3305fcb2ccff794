"""The session's encoder choice: which kinds its window can use, building the encoder of a
kind, and training the learned encoder on a background thread, swapped in between two steps
when it is ready.

The learned encoder is every session's default. While it is not on disk the session has *no*
encoder (:class:`PendingEncoder`, ``encoder_kind`` None): steps wait in the queue until it is
trained; nothing runs with the simulated encoder, which reads the frame's ground-truth labels
(an oracle), unless the user picks it.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from sg2loc.core.config import LocalizerConfig
from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.learned.choice import DEFAULT_ENCODER, ENCODER_KINDS, encoder_title

from .spec import SessionError

log = logging.getLogger("sg2loc.app")


class PendingEncoder:
    """The encoder slot while the learned encoder is not loaded: the session never steps with
    it (its worker waits), so an encode here is a bug or a side path (the inspector); it says why."""

    def encode(self, frame, key: str):
        raise SessionError("waiting for the learned encoder: no frame is encoded until it is ready", 409)


def encoder_info(kind: str | None, source: dict | None = None) -> dict | None:
    """What produced a snapshot: {kind, title} and, for the learned encoder, its map, key,
    networks, depth networks and where the weights came from. None: no encoder (waiting)."""
    if kind is None:
        return None
    out = {"kind": kind, "title": encoder_title(kind)}
    if kind == "learned" and source:
        out.update({k: source.get(k) for k in ("map", "key", "networks", "depth_networks", "source")
                    if source.get(k) is not None})
    return out


def duration_text(seconds: float) -> str:
    """"40 s" below two minutes, else "16 min" (training times left)."""
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"


def training_progress(tr: dict | None, now: float | None = None) -> dict | None:
    """The training record as the API and the panels show it: {map, stage, done, total} plus
    ``percent`` of the current stage, ``elapsed_s`` in it and ``eta_s`` (its time left, from
    the rate so far; None before the first unit is done)."""
    if tr is None:
        return None
    now = time.monotonic() if now is None else now
    done, total = int(tr.get("done", 0)), int(tr.get("total", 0))
    elapsed = max(0.0, now - float(tr.get("stage_t0", now)))
    eta = elapsed * (total - done) / done if done > 0 and total >= done else None
    out = {k: tr[k] for k in ("map", "stage", "done", "total") if k in tr}
    out.update(percent=round(100.0 * done / total, 1) if total else 0.0, elapsed_s=round(elapsed, 1),
               eta_s=None if eta is None else round(eta, 1))
    return out


class EncoderChoice:
    """Encoder kinds and learned-encoder training of one session.

    ``session`` (a Session) gives the scene root, the learned options, the current map and
    window (``root``, ``learned``, ``pairing``, ``graph``, ``query_graph``, ``window``,
    ``config``) and the encoder fields it sets (``encoder_source``); training reports through
    its ``_lock``, ``_log``, ``_emit``, ``submit`` and ``_apply_config``."""

    def __init__(self, session: Any):
        self.session = session
        self.training: dict | None = None  #: {map, stage, done, total, stage_t0} while the learned one trains
        self.error: str | None = None  #: why the last training failed (steps wait until a retry or another kind)
        self.missing: dict | None = None  #: a replay's learned encoder not on disk: trained only on request
        self._trainer: threading.Thread | None = None

    # ---- kinds ---------------------------------------------------------------------------
    def features_path(self, scene: str, sequence: str):
        return self.session.root.root / scene / "sequences" / sequence / "features.npz"

    def kinds(self) -> list[str]:
        """The encoder kinds this session's window can use (precomputed: where features.npz is)."""
        spec = self.session.spec
        have = self.features_path(spec.scene, spec.sequence).is_file()
        return [k for k in ENCODER_KINDS if k != "precomputed" or have]

    def check_kind(self, kind: str | None, scene: str, sequence: str) -> str:
        kind = kind or DEFAULT_ENCODER
        if kind not in ENCODER_KINDS:
            raise SessionError(f"unknown encoder kind {kind!r} (choose from {', '.join(ENCODER_KINDS)})")
        if kind == "precomputed" and not self.features_path(scene, sequence).is_file():
            raise SessionError(f"{scene}/{sequence} has no stored patch features (features.npz, from "
                               "`sg2loc import --features`): choose the learned encoder (or the simulated "
                               "oracle)")
        return kind

    def features_grid(self, scene: str, sequence: str) -> str:
        """The patch grid ("rows,cols") the stored features of ``scene/sequence`` were made on."""
        from sg2loc.io.datasets.sgloc import read_native_features

        try:
            _, g = read_native_features(self.features_path(scene, sequence).parent)
        except Exception as e:  # noqa: BLE001 - a broken features file is the user's to fix
            raise SessionError(f"{scene}/{sequence}: cannot read features.npz ({e})") from None
        return f"{g[0]},{g[1]}"

    # ---- building ------------------------------------------------------------------------
    def _learned_args(self, cfg: LocalizerConfig) -> tuple:
        s = self.session
        return (s.graph, s.root.root / s.pairing.map_scene / "map", tuple(cfg.patch_grid), s.window.intrinsics)

    def learned_key(self, cfg: LocalizerConfig | None = None) -> str:
        """The cache key this map's learned encoder (for ``cfg``'s grid) has under this server's options."""
        from sg2loc.learned.choice import locate_learned
        from sg2loc.learned import LearnedEncoderConfig

        graph, folder, grid, cam = self._learned_args(cfg or self.session.config)
        try:
            return locate_learned(graph, folder, grid, cam, self.session.learned.config or LearnedEncoderConfig(),
                                  self.session.learned.cache_dir)[0]
        except ValueError as e:
            raise SessionError(f"learned encoder: {e}") from None

    def learned_ready(self, cfg: LocalizerConfig | None = None) -> bool:
        """Whether this map's learned encoder (for ``cfg``'s grid) is on disk: shipped or cached."""
        from sg2loc.learned.choice import locate_learned
        from sg2loc.learned import LearnedEncoderConfig

        learned = self.session.learned
        graph, folder, grid, cam = self._learned_args(cfg or self.session.config)
        try:
            _, _, source = locate_learned(graph, folder, grid, cam, learned.config or LearnedEncoderConfig(),
                                          learned.cache_dir)
        except ValueError as e:
            raise SessionError(f"learned encoder: {e}") from None
        return source != "trained"

    def build(self, kind: str, cfg: LocalizerConfig, enc_cfg: SimulatedEncoderConfig):
        """(encoder, the kind it is) for ``kind``; a learned encoder not on disk gives
        (PendingEncoder, None): the session waits for training (ensure_learned), never falling
        back to the simulated oracle. Sets ``session.encoder_source``."""
        s = self.session
        s.encoder_source = None
        if kind == "precomputed":
            from sg2loc.io.datasets.sgloc import native_encoder

            try:
                return native_encoder(s.root.root, [s.pairing.query_scene]), kind
            except Exception as e:  # noqa: BLE001
                raise SessionError(f"cannot read the stored features: {e}") from None
        if kind == "learned":
            if not self.learned_ready(cfg):
                return PendingEncoder(), None
            from sg2loc.learned.choice import LearnedEncoderFactory

            graph, _, grid, cam = self._learned_args(cfg)
            try:
                enc, src = LearnedEncoderFactory(s.learned.config, s.learned.cache_dir).get(
                    s.root, s.pairing.map_scene, grid, cam, graph)
            except ValueError as e:  # a file for another map or version
                raise SessionError(f"learned encoder: {e}") from None
            s.encoder_source = src.as_dict()
            self.missing = None
            return enc, kind
        return SimulatedEncoder(s.graph, tuple(cfg.patch_grid), enc_cfg, seen=s.query_graph), "simulated"

    # ---- what the session waits for ------------------------------------------------------
    def waiting_message(self) -> str | None:
        """One line on why no step runs (the REST state's ``message``, the viewer's notice), or
        None when the session has an encoder."""
        s = self.session
        if s.encoder_kind is not None:
            return None
        sid = s.id
        if self.error is not None:
            return (f"the learned encoder failed to train ({self.error}): retry with POST "
                    f"/api/sessions/{sid}/encoder/train, or pick another encoder")
        if self.missing is not None:
            return (f"this recording's learned encoder (map {self.missing['map']}) is not on disk here: "
                    f"train it (POST /api/sessions/{sid}/encoder/train, or the viewer's button) to step on")
        tr = training_progress(self.training)
        if tr is None:
            return "waiting for the learned encoder"
        eta = "" if tr["eta_s"] is None else f", about {duration_text(tr['eta_s'])} left in this stage"
        return (f"waiting for the learned encoder of map {tr.get('map')}: {tr.get('stage')} "
                f"{tr['percent']:.0f}%{eta}; steps are queued and run when it is ready")

    # ---- background training -------------------------------------------------------------
    def train(self) -> bool:
        """Train on request (a replay's missing encoder, a retry after a failure): True when
        training runs now, False when the learned encoder is not what the session waits for."""
        s = self.session
        if s.encoder_wanted != "learned" or s.encoder_kind is not None:
            return False
        self.missing = None
        self.error = None
        self.ensure_learned()
        return True

    def ensure_learned(self) -> None:
        """Train the learned encoder on a background thread when it is wanted but not on disk;
        the session's steps wait meanwhile and it is applied between two steps. A replay's
        missing encoder (``missing``) and a failed training (``error``) wait for :meth:`train`."""
        s = self.session
        if (s.encoder_wanted != "learned" or s.encoder_kind is not None or s.closed
                or self.missing is not None or self.error is not None):
            return
        with s._lock:
            if self._trainer is not None and self._trainer.is_alive():
                return  # when it ends, learned_done looks again at what is wanted then
            args = self._learned_args(s.config)
            self.training = {"map": s.pairing.map_scene, "stage": "render", "done": 0, "total": 0,
                             "stage_t0": time.monotonic()}
            started = training_progress(self.training)  # a quick trainer may have ended (training None) by the emit
            self._trainer = threading.Thread(target=self._train, args=args, daemon=True,
                                             name=f"train-encoder-{s.id}")
            self._trainer.start()
        s._log("encoder_training", map=s.pairing.map_scene)
        s._emit("encoder", training=started)

    def _train(self, graph, folder, grid, cam) -> None:
        from sg2loc.learned.choice import learned_encoder

        s = self.session
        last = [0.0]
        name = graph.name

        def progress(stage: str, done: int, total: int) -> None:
            with s._lock:
                old = self.training or {}
                t0 = old.get("stage_t0") if old.get("stage") == stage else time.monotonic()
                self.training = {"map": name, "stage": stage, "done": int(done), "total": int(total),
                                 "stage_t0": t0}
            now = time.monotonic()
            if now - last[0] >= 0.25 or done >= total:
                last[0] = now
                s._emit("encoder", training=training_progress(self.training, now))

        err = None
        try:
            learned_encoder(graph, folder, grid, cam, s.learned.config, s.learned.cache_dir, progress)
        except Exception as e:  # noqa: BLE001 - reported to the session, the server goes on
            log.exception("session %s: training the learned encoder failed", s.id)
            err = f"{type(e).__name__}: {e}".split("\n")[0]
        with s._lock:
            self.training = None
        try:
            s.submit(lambda: self.learned_done(err))
        except SessionError:
            pass  # closed meanwhile; the weights are in the cache for the next session

    def learned_done(self, err: str | None) -> bool:
        """(worker) Training ended: swap the learned encoder in if it is still wanted. A failure
        leaves the session without an encoder: the queued steps fail with the reason (one line)."""
        s = self.session
        if err is not None:
            msg = f"learned encoder: {err}"
            if s.encoder_wanted == "learned" and s.encoder_kind is None:
                self.error = err
                s._fail_goals(SessionError(self.waiting_message(), 409))
            s._log("error", message=msg)
            s._emit("error", message=msg)
            s._emit("encoder", training=None)
            return False
        if s.encoder_wanted == "learned" and s.encoder_kind is None:
            s._apply_config(s.config, None, source="encoder", kind="learned")
        s._emit("encoder", training=training_progress(self.training))
        return True

    def refresh(self) -> None:
        """(worker) After a branch swap: a branch waiting for a learned encoder that is on disk by
        now (trained for another branch) gets it at once; one not on disk starts training."""
        s = self.session
        if s.encoder_wanted == "learned" and s.encoder_kind is None and self.learned_ready():
            s._apply_config(s.config, None, source="encoder", kind="learned")
        else:
            self.ensure_learned()
