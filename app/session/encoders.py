"""The session's encoder choice: which kinds its window can use, building the encoder of a
kind (the simulated one standing in while a learned one is not on disk), and training the
learned encoder on a background thread, swapped in between two steps when it is ready."""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from sg2loc.core.config import LocalizerConfig
from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.learned.choice import ENCODER_KINDS

from .spec import SessionError

log = logging.getLogger("sg2loc.app")


class EncoderChoice:
    """Encoder kinds and learned-encoder training of one session.

    ``session`` (a Session) gives the scene root, the learned options, the current map and
    window (``root``, ``learned``, ``pairing``, ``graph``, ``query_graph``, ``window``,
    ``config``) and the encoder fields it sets (``encoder_source``); training reports through
    its ``_lock``, ``_log``, ``_emit``, ``submit`` and ``_apply_config``."""

    def __init__(self, session: Any):
        self.session = session
        self.training: dict | None = None  #: {map, stage, done, total} while the learned one trains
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
        kind = kind or "simulated"
        if kind not in ENCODER_KINDS:
            raise SessionError(f"unknown encoder kind {kind!r} (choose from {', '.join(ENCODER_KINDS)})")
        if kind == "precomputed" and not self.features_path(scene, sequence).is_file():
            raise SessionError(f"{scene}/{sequence} has no stored patch features (features.npz, from "
                               "`sg2loc import --features`): choose the simulated or learned encoder")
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

    def encoder_or_fallback(self, kind: str, cfg: LocalizerConfig, enc_cfg: SimulatedEncoderConfig):
        """(encoder, the kind it is) for ``kind``: the learned one when it is on disk, else the
        simulated one until training (ensure_learned) has made it. Sets ``session.encoder_source``."""
        s = self.session
        s.encoder_source = None
        if kind == "precomputed":
            from sg2loc.io.datasets.sgloc import native_encoder

            try:
                return native_encoder(s.root.root, [s.pairing.query_scene]), kind
            except Exception as e:  # noqa: BLE001
                raise SessionError(f"cannot read the stored features: {e}") from None
        if kind == "learned" and self.learned_ready(cfg):
            from sg2loc.learned.choice import LearnedEncoderFactory

            graph, _, grid, cam = self._learned_args(cfg)
            try:
                enc, src = LearnedEncoderFactory(s.learned.config, s.learned.cache_dir).get(
                    s.root, s.pairing.map_scene, grid, cam, graph)
            except ValueError as e:  # a file for another map or version
                raise SessionError(f"learned encoder: {e}") from None
            s.encoder_source = src.as_dict()
            return enc, kind
        return SimulatedEncoder(s.graph, tuple(cfg.patch_grid), enc_cfg, seen=s.query_graph), "simulated"

    # ---- background training -------------------------------------------------------------
    def ensure_learned(self) -> None:
        """Train the learned encoder on a background thread when it is wanted but not on disk;
        the filter keeps its encoder meanwhile and the new one is applied between two steps."""
        s = self.session
        if s.encoder_wanted != "learned" or s.encoder_kind == "learned" or s.closed:
            return
        with s._lock:
            if self._trainer is not None and self._trainer.is_alive():
                return  # when it ends, learned_done looks again at what is wanted then
            args = self._learned_args(s.config)
            self.training = {"map": s.pairing.map_scene, "stage": "render", "done": 0, "total": 0}
            started = dict(self.training)  # a quick trainer may have ended (training None) by the emit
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
                self.training = {"map": name, "stage": stage, "done": int(done), "total": int(total)}
            now = time.monotonic()
            if now - last[0] >= 0.25 or done >= total:
                last[0] = now
                s._emit("encoder", training=dict(self.training))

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
        """(worker) Training ended: swap the learned encoder in if it is still wanted."""
        s = self.session
        if err is not None:
            if s.encoder_wanted == "learned" and s.encoder_kind != "learned":
                s.encoder_wanted = s.encoder_kind
            s._log("error", message=f"learned encoder: {err}")
            s._emit("error", message=f"learned encoder: {err}")
            s._emit("encoder", training=None)
            return False
        if s.encoder_wanted == "learned" and s.encoder_kind != "learned":
            s._apply_config(s.config, None, source="encoder", kind="learned")
        s._emit("encoder", training=self.training)
        return True
