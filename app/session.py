"""One localization session: scene + sequence window + config + filter state + history.

Each session owns one worker thread. Everything that touches the filter runs there, in the
order it was asked for: steps (one phase, a frame, a round, to the end), play/pause, reset,
re-opening on another scene or window, and parameter changes. A parameter change is applied
between two steps, so it takes effect from the next step, and it is logged in the history.

Callers (viewer callbacks, REST handlers) never block the worker: they enqueue a command and,
if they want the outcome, wait on the returned future.

The patch encoder is one of ``sg2loc.learned.choice.ENCODER_KINDS``: simulated (default),
learned (the map's shipped or cached weights; when there are none, they are trained on a
background thread while the filter keeps its current encoder, with "encoder" events reporting
progress, and swapped in between two steps when ready), or precomputed (stored features). Listeners (the viewer) are called on
the worker thread after every step and every event; they must not call back into the session
synchronously (they may enqueue).

The library (``sg2loc``) knows nothing of this module.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import queue
import secrets
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Protocol

import numpy as np

from sg2loc.core.config import ConfigError, LocalizerConfig, preset as make_preset, with_overrides
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.learned.choice import ENCODER_KINDS
from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.core.filter import init_box_in_scene, init_uniform
from sg2loc.core.geometry import yaw_of
from sg2loc.core.localizer import Localizer, QueryWindow, Snapshot, check_strides
from sg2loc.core.scene import SceneFormatError
from sg2loc.experiments.windows import Pairing, make_window, pairings, seen_graph

log = logging.getLogger("sg2loc.app")

UNITS = ("phase", "frame", "round", "all")
DEFAULT_PRESET = "teaching"
DEFAULT_LENGTH = 10
MAX_HISTORY = 5000  #: snapshots kept per session (oldest dropped beyond)
ENCODER_FIELDS = ("accuracy", "same_class_share", "noise")


class SessionError(Exception):
    """A request the session cannot honour; ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.message = message
        self.status = status


@dataclass
class Branch:
    """One line of snapshots. A branch made by "re-run from here" shares its parent's
    snapshots up to ``fork_index`` (the same objects) and continues from that snapshot's
    state under its own parameters; the parent stays as it was."""

    id: int
    name: str
    parent: int | None  #: the branch it was forked from (None: the session's first branch)
    fork_index: int | None  #: parent snapshot it continues from (None: from the very start)
    snapshots: list = field(default_factory=list)
    dropped: int = 0
    created_step: int = 0
    note: str = ""  #: what differs from the parent (for the branch picker)
    saved: dict | None = None  #: config, encoder, localizer, window, state while not current

    def label(self) -> str:
        at = "start" if self.fork_index is None else f"snapshot {self.fork_index}"
        if self.parent is None:
            return f"{self.name} (main)"
        parent = chr(ord("A") + self.parent) if self.parent < 26 else f"#{self.parent}"
        return f"{self.name} (from {at} of {parent}{': ' + self.note if self.note else ''})"


class Listener(Protocol):
    def on_snapshot(self, session: "Session", snap: Snapshot) -> None: ...

    def on_event(self, session: "Session", kind: str, info: dict) -> None: ...


@dataclass
class SessionSpec:
    """What a session is opened on. ``None`` fields take defaults from the scene."""

    scene: str
    sequence: str | None = None
    start: int = 0
    length: int | None = None
    preset: str = DEFAULT_PRESET
    overrides: dict = field(default_factory=dict)
    seed: int | None = None
    encoder: dict = field(default_factory=dict)  #: kind (ENCODER_KINDS), accuracy, same_class_share, noise


@dataclass(frozen=True)
class LearnedOptions:
    """How sessions get learned encoders (the server's ``--encoder-preset``; tests: a fast config)."""

    config: Any = None  #: a sg2loc.learned.LearnedEncoderConfig; None: its default
    cache_dir: str | None = None  #: None: sg2loc.learned.default_cache_dir()


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def flatten_config(cfg: LocalizerConfig) -> dict[str, Any]:
    """LocalizerConfig -> {"observation.sigma": 0.2, ...} (tuples as lists)."""
    out: dict[str, Any] = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                out[f"{prefix}{k}"] = _plain(v)

    walk(cfg.to_dict(), "")
    return out


class Session:
    """A steppable localization with a worker thread. Thread-safe public methods."""

    def __init__(self, root: SampleRoot, spec: SessionSpec, kind: str = "api", sid: str | None = None,
                 recording: tuple[list, dict] | None = None, slots=None, learned: LearnedOptions | None = None):
        self.id = sid or secrets.token_hex(4)
        self.learned = learned or LearnedOptions()
        self.encoder_training: dict | None = None  #: {map, stage, done, total} while the learned one trains
        self._trainer: threading.Thread | None = None
        self.step_slots = slots if slots is not None else contextlib.nullcontext()  #: global worker limit
        self.kind = kind
        self.root = root
        self.created = time.time()
        self.last_active = self.created
        self._lock = threading.RLock()
        self._listeners: list[Listener] = []
        self.history: list[Snapshot] = []
        self.log: list[dict] = []
        self.playing = False
        self.speed = 4.0  #: steps per second while playing
        self.busy = False
        self.last_error: str | None = None
        self._dropped = 0  #: snapshots dropped from the front of the history
        self._queue: queue.Queue = queue.Queue()
        self._goals: list[tuple[str, Future]] = []
        self._closed = threading.Event()
        self._quiet = False  #: True while a compare branch steps (its snapshots are not emitted)
        self.compare_id: int | None = None  #: the branch shown next to the current one (A/B)
        self._build(spec)  # raises SessionError on a bad spec, before any thread exists
        self._state = self.loc.initial_state(self.seed)
        self._init_branches()
        self.replayed: dict | None = None  #: {"snapshots", "branches"} when opened from a recording
        if recording is not None:
            self._load_recording(*recording)
            self.replayed = {"snapshots": len(recording[0]), "branches": len(self.branches)}
        self._worker = threading.Thread(target=self._run, name=f"session-{self.id}", daemon=True)
        self._worker.start()
        self._ensure_learned()
        try:
            if recording is None:
                self.submit(self._do_step_once).result()  # the init phase: particles exist from the start
        except BaseException:
            self.close()
            raise

    # ---- building ------------------------------------------------------------------------
    def _build(self, spec: SessionSpec) -> None:
        """Resolve the spec into pairing, window, encoder and localizer (no thread changes)."""
        root = self.root
        if not isinstance(spec.scene, str) or spec.scene not in root.scenes:
            known = ", ".join(root.scenes) or "none"
            raise SessionError(f"unknown scene {spec.scene!r} (available: {known})", 404)
        info = root.scenes[spec.scene]
        if not info.sequences:
            raise SessionError(f"scene {spec.scene!r} has no query sequences", 400)
        sequence = spec.sequence or info.sequences[0]
        if sequence not in info.sequences:
            raise SessionError(f"scene {spec.scene!r} has no sequence {sequence!r} "
                               f"(available: {', '.join(info.sequences)})", 404)
        try:
            n = len(root.sequence(spec.scene, sequence))
        except SceneFormatError as e:
            raise SessionError(str(e), 400) from None
        start = int(spec.start or 0)
        if not 0 <= start < n:
            raise SessionError(f"start {start} is outside {spec.scene}/{sequence} (frames 0..{n - 1})")
        length = int(spec.length) if spec.length is not None else min(DEFAULT_LENGTH, n - start)
        if length < 1 or start + length > n:
            raise SessionError(f"{spec.scene}/{sequence} has {n} frames; cannot take {length} from frame {start}")
        cfg = self._make_config(spec.preset, spec.overrides, spec.seed)
        enc_cfg = self._make_encoder_config(spec.encoder, cfg.seed)
        enc_kind = self._check_kind((spec.encoder or {}).get("kind"), spec.scene, sequence)
        if enc_kind == "precomputed":
            cfg = self._make_config(spec.preset, {**(spec.overrides or {}), "patch_grid": self._features_grid(
                spec.scene, sequence)}, spec.seed)
        try:
            pairing: Pairing = pairings(root, [spec.scene])[0]
            window = make_window(root, pairing, sequence, start, length)
            graph = root.scene_graph(pairing.map_scene)
            query_graph = seen_graph(root, pairing)  # a rescan: the objects as the query saw them
        except (SceneFormatError, ValueError, IndexError, OSError) as e:
            raise SessionError(f"cannot open {spec.scene}/{sequence}: {e}", 400) from None
        self.spec = replace(spec, sequence=sequence, start=start, length=length,
                            overrides=dict(spec.overrides or {}), encoder=dict(spec.encoder or {}))
        self.pairing = pairing
        self.window = window
        self.graph = graph
        self.query_graph = query_graph
        self.config = cfg
        self.encoder_config = enc_cfg
        try:
            check_strides(cfg, window.intrinsics)
        except ValueError as e:
            raise SessionError(str(e), 400) from None
        self.encoder_wanted = enc_kind  #: the kind asked for (learned: maybe still training)
        self.encoder, self.encoder_kind = self._encoder_or_fallback(enc_kind, cfg, enc_cfg)
        self.loc = Localizer(graph, window, self.encoder, cfg)

    # ---- encoders ------------------------------------------------------------------------
    def _features_path(self, scene: str, sequence: str):
        return self.root.root / scene / "sequences" / sequence / "features.npz"

    def encoder_kinds(self) -> list[str]:
        """The encoder kinds this session's window can use (precomputed: where features.npz is)."""
        have = self._features_path(self.spec.scene, self.spec.sequence).is_file()
        return [k for k in ENCODER_KINDS if k != "precomputed" or have]

    def _check_kind(self, kind: str | None, scene: str, sequence: str) -> str:
        kind = kind or "simulated"
        if kind not in ENCODER_KINDS:
            raise SessionError(f"unknown encoder kind {kind!r} (choose from {', '.join(ENCODER_KINDS)})")
        if kind == "precomputed" and not self._features_path(scene, sequence).is_file():
            raise SessionError(f"{scene}/{sequence} has no stored patch features (features.npz, from "
                               "`sg2loc import --features`): choose the simulated or learned encoder")
        return kind

    def _features_grid(self, scene: str, sequence: str) -> str:
        from sg2loc.io.datasets.sgloc import read_native_features

        try:
            _, g = read_native_features(self._features_path(scene, sequence).parent)
        except Exception as e:  # noqa: BLE001 - a broken features file is the user's to fix
            raise SessionError(f"{scene}/{sequence}: cannot read features.npz ({e})") from None
        return f"{g[0]},{g[1]}"

    def _learned_args(self, cfg: LocalizerConfig) -> tuple:
        return (self.graph, self.root.root / self.pairing.map_scene / "map", tuple(cfg.patch_grid),
                self.window.intrinsics)

    def learned_ready(self, cfg: LocalizerConfig | None = None) -> bool:
        """Whether this map's learned encoder (for ``cfg``'s grid) is on disk: shipped or cached."""
        from sg2loc.learned.choice import locate_learned
        from sg2loc.learned import LearnedEncoderConfig

        graph, folder, grid, cam = self._learned_args(cfg or self.config)
        try:
            _, _, source = locate_learned(graph, folder, grid, cam, self.learned.config or LearnedEncoderConfig(),
                                          self.learned.cache_dir)
        except ValueError as e:
            raise SessionError(f"learned encoder: {e}") from None
        return source != "trained"

    def _encoder_or_fallback(self, kind: str, cfg: LocalizerConfig, enc_cfg: SimulatedEncoderConfig):
        """(encoder, the kind it is) for ``kind``: the learned one when it is on disk, else the
        simulated one until training (_ensure_learned) has made it."""
        self.encoder_source = None
        if kind == "precomputed":
            from sg2loc.io.datasets.sgloc import native_encoder

            try:
                return native_encoder(self.root.root, [self.pairing.query_scene]), kind
            except Exception as e:  # noqa: BLE001
                raise SessionError(f"cannot read the stored features: {e}") from None
        if kind == "learned" and self.learned_ready(cfg):
            from sg2loc.learned.choice import LearnedEncoderFactory

            graph, _, grid, cam = self._learned_args(cfg)
            try:
                enc, src = LearnedEncoderFactory(self.learned.config, self.learned.cache_dir).get(
                    self.root, self.pairing.map_scene, grid, cam, graph)
            except ValueError as e:  # a file for another map or version
                raise SessionError(f"learned encoder: {e}") from None
            self.encoder_source = src.as_dict()
            return enc, kind
        return SimulatedEncoder(self.graph, tuple(cfg.patch_grid), enc_cfg, seen=self.query_graph), "simulated"

    def _ensure_learned(self) -> None:
        """Train the learned encoder on a background thread when it is wanted but not on disk;
        the filter keeps its encoder meanwhile and the new one is applied between two steps."""
        if self.encoder_wanted != "learned" or self.encoder_kind == "learned" or self._closed.is_set():
            return
        with self._lock:
            if self._trainer is not None and self._trainer.is_alive():
                return  # when it ends, _learned_done looks again at what is wanted then
            args = self._learned_args(self.config)
            self.encoder_training = {"map": self.pairing.map_scene, "stage": "render", "done": 0, "total": 0}
            self._trainer = threading.Thread(target=self._train_learned, args=args, daemon=True,
                                             name=f"train-encoder-{self.id}")
            self._trainer.start()
        self._log("encoder_training", map=self.pairing.map_scene)
        self._emit("encoder", training=dict(self.encoder_training))

    def _train_learned(self, graph, folder, grid, cam) -> None:
        from sg2loc.learned.choice import learned_encoder

        last = [0.0]
        name = graph.name

        def progress(stage: str, done: int, total: int) -> None:
            with self._lock:
                self.encoder_training = {"map": name, "stage": stage, "done": int(done), "total": int(total)}
            now = time.monotonic()
            if now - last[0] >= 0.25 or done >= total:
                last[0] = now
                self._emit("encoder", training=dict(self.encoder_training))

        err = None
        try:
            learned_encoder(graph, folder, grid, cam, self.learned.config, self.learned.cache_dir, progress)
        except Exception as e:  # noqa: BLE001 - reported to the session, the server goes on
            log.exception("session %s: training the learned encoder failed", self.id)
            err = f"{type(e).__name__}: {e}".split("\n")[0]
        with self._lock:
            self.encoder_training = None
        try:
            self.submit(lambda: self._learned_done(err))
        except SessionError:
            pass  # closed meanwhile; the weights are in the cache for the next session

    def _learned_done(self, err: str | None) -> bool:
        """(worker) Training ended: swap the learned encoder in if it is still wanted."""
        if err is not None:
            if self.encoder_wanted == "learned" and self.encoder_kind != "learned":
                self.encoder_wanted = self.encoder_kind
            self._log("error", message=f"learned encoder: {err}")
            self._emit("error", message=f"learned encoder: {err}")
            self._emit("encoder", training=None)
            return False
        if self.encoder_wanted == "learned" and self.encoder_kind != "learned":
            self._apply_config(self.config, None, source="encoder", kind="learned")
        self._emit("encoder", training=self.encoder_training)
        return True

    @staticmethod
    def _make_config(preset_name: str, overrides: dict | None, seed: int | None) -> LocalizerConfig:
        try:
            cfg = make_preset(preset_name or DEFAULT_PRESET)
            ov = dict(overrides or {})
            if seed is not None:
                ov["seed"] = int(seed)
            return with_overrides(cfg, ov)
        except ConfigError as e:
            raise SessionError(str(e), 400) from None
        except (TypeError, ValueError) as e:
            raise SessionError(f"bad override: {e}", 400) from None

    @staticmethod
    def _make_encoder_config(encoder: dict | None, seed: int) -> SimulatedEncoderConfig:
        enc = {k: v for k, v in (encoder or {}).items() if k != "kind"}  # the kind: _check_kind
        bad = sorted(set(enc) - set(ENCODER_FIELDS))
        if bad:
            raise SessionError(f"unknown encoder setting {bad[0]!r} (known: {', '.join(ENCODER_FIELDS)})")
        vals = {}
        for k, v in enc.items():
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise SessionError(f"encoder.{k} must be a number, got {v!r}") from None
            lo, hi = (0.0, 1.0) if k != "noise" else (0.0, 5.0)
            if not (lo <= f <= hi) or not np.isfinite(f):
                raise SessionError(f"encoder.{k} must be in [{lo:g}, {hi:g}], got {v!r}")
            vals[k] = f
        return SimulatedEncoderConfig(seed=int(seed), **vals)

    # ---- read access ---------------------------------------------------------------------
    @property
    def seed(self) -> int:
        return int(self.config.seed)

    @property
    def state(self):
        return self._state

    def latest(self) -> Snapshot | None:
        with self._lock:
            return self.history[-1] if self.history else None

    def snapshot(self, k: int) -> Snapshot:
        """Snapshot number ``k`` (0 = the init snapshot); negative k counts from the end."""
        with self._lock:
            n = len(self.history) + self._dropped
            idx = k if k >= 0 else n + k
            if not self._dropped <= idx < n:
                lo = self._dropped
                raise SessionError(f"no snapshot {k}: this session has snapshots {lo}..{n - 1}", 404)
            return self.history[idx - self._dropped]

    @property
    def n_snapshots(self) -> int:
        with self._lock:
            return len(self.history) + self._dropped

    def snapshots(self) -> list[Snapshot]:
        with self._lock:
            return list(self.history)

    def overrides(self) -> dict[str, Any]:
        """The session's settings that differ from its preset (dotted keys)."""
        base = flatten_config(make_preset(self.spec.preset))
        cur = flatten_config(self.config)
        return {k: v for k, v in cur.items() if base.get(k) != v}

    def describe(self) -> dict:
        """A JSON-ready summary (the REST state endpoint)."""
        with self._lock:
            s = self.history[-1] if self.history else None
            st = self._state
        out = {
            "id": self.id, "kind": self.kind, "scene": self.spec.scene, "map_scene": self.pairing.map_scene,
            "sequence": self.spec.sequence, "start": self.spec.start, "length": self.spec.length,
            "preset": self.spec.preset, "seed": self.seed, "snapshots": self.n_snapshots,
            "playing": self.playing, "busy": self.busy, "next_phase": st.next_phase,
            "done": bool(s is not None and s.done), "last_error": self.last_error,
            "encoder": self.encoder_kind, "encoder_wanted": self.encoder_wanted,
            "encoder_kinds": self.encoder_kinds(), "encoder_training": self.encoder_training,
            "encoder_source": self.encoder_source,
        }
        out.update(snapshot_summary(s) if s is not None else {})
        return out

    # ---- listeners -----------------------------------------------------------------------
    def add_listener(self, listener: Listener) -> None:
        with self._lock:
            self._listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def _emit_snapshot(self, snap: Snapshot) -> None:
        for li in list(self._listeners):
            try:
                li.on_snapshot(self, snap)
            except Exception:  # a broken view never stops the filter
                log.exception("session %s: listener failed on snapshot %d", self.id, snap.step)

    def _emit(self, kind: str, **info) -> None:
        if self._quiet:  # a compare branch is stepping: the viewer hears of it afterwards
            return
        for li in list(self._listeners):
            try:
                li.on_event(self, kind, info)
            except Exception:
                log.exception("session %s: listener failed on event %s", self.id, kind)

    def _log(self, event: str, **info) -> dict:
        entry = {"step": self._state.step_index, "time": time.time(), "event": event, **info}
        with self._lock:
            self.log.append(entry)
            del self.log[:-500]
        return entry

    # ---- commands (any thread) -----------------------------------------------------------
    def submit(self, fn: Callable[[], Any]) -> Future:
        """Run ``fn`` on the worker between two steps; its result or exception in the future."""
        if self._closed.is_set():
            raise SessionError(f"session {self.id} is closed", 410)
        fut: Future = Future()
        self._queue.put((fn, fut))
        return fut

    def step(self, unit: str = "phase") -> Future:
        """Advance by ``unit`` ("phase" | "frame" | "round" | "all"); the future gives the last
        snapshot. Steps queue behind each other; pause() or reset() ends them early."""
        if unit not in UNITS:
            raise SessionError(f"unknown step unit {unit!r} (choose from {', '.join(UNITS)})")
        fut: Future = Future()
        self.last_active = time.time()

        def add():
            self._goals.append((unit, fut))

        self.submit(add)
        return fut

    def play(self, speed: float | None = None) -> Future:
        def do():
            if speed is not None:
                self.speed = float(min(max(speed, 0.2), 60.0))
            if self.history and self.history[-1].done:
                return False
            if not self.playing:
                self.playing = True
                self._log("play", speed=self.speed)
                self._emit("playing", playing=True)
            return True

        return self.submit(do)

    def pause(self) -> Future:
        def do():
            self._stop_goals()
            if self.playing:
                self.playing = False
                self._log("pause")
                self._emit("playing", playing=False)
            return True

        return self.submit(do)

    def set_speed(self, speed: float) -> Future:
        def do():
            self.speed = float(min(max(speed, 0.2), 60.0))
            return self.speed

        return self.submit(do)

    def reset(self, seed: int | None = None) -> Future:
        """Start over (same scene, window and config; optionally a new seed)."""
        if seed is not None:
            seed = self._check_seed(seed)

        def do():
            self._stop_goals()
            self.playing = False
            if seed is not None and seed != self.seed:
                self._apply_config(replace(self.config, seed=int(seed)), None, source="reset")
            dropped = self._other_branches()
            self._restart()
            self.replayed = None
            self._log("reset", seed=self.seed, dropped_branches=dropped)
            self._emit("reset", seed=self.seed, dropped_branches=dropped)
            return self._do_step_once()

        return self.submit(do)

    @staticmethod
    def _check_seed(seed) -> int:
        try:
            s = int(seed)
        except (TypeError, ValueError):
            raise SessionError(f"seed must be an integer, got {seed!r}") from None
        if not 0 <= s < 2 ** 32:
            raise SessionError(f"seed must be in [0, 2^32), got {seed!r}")
        return s

    def open(self, scene: str | None = None, sequence: str | None = None, start: int | None = None,
             length: int | None = None) -> Future:
        """Re-open on another scene and/or window (keeps preset, overrides, encoder); restarts.

        Validated on the caller's thread: a bad request raises SessionError at once."""
        new = replace(self.spec)
        if scene is not None and scene != self.spec.scene:
            new.scene = scene
            new.sequence = sequence  # None: the new scene's first sequence
            new.start = start or 0
            new.length = length
        else:
            if sequence is not None and sequence != self.spec.sequence:
                new.sequence = sequence
                new.start = start or 0
                new.length = length
            if start is not None:
                new.start = start
            if length is not None:
                new.length = length
            elif start is not None:
                new.length = None  # default length from the new start
        new.overrides = self.overrides()
        new.encoder = {**{k: getattr(self.encoder_config, k) for k in ENCODER_FIELDS}, "kind": self.encoder_wanted}
        if new.encoder["kind"] == "precomputed" and not self._features_path(
                new.scene, new.sequence or self.root.scenes[new.scene].sequences[0]).is_file():
            new.encoder["kind"] = "simulated"  # the other window has no stored features
        new.seed = None
        # Validate (and load) on this thread; swap on the worker.
        probe = object.__new__(Session)
        probe.root = self.root
        probe.learned = self.learned
        Session._build(probe, new)

        def do():
            self._stop_goals()
            self.playing = False
            old_map = self.pairing.map_scene
            dropped = self._other_branches()
            for k in ("spec", "pairing", "window", "graph", "query_graph", "config", "encoder_config", "encoder",
                      "encoder_kind", "encoder_wanted", "encoder_source", "loc"):
                setattr(self, k, getattr(probe, k))
            self._restart()
            self._ensure_learned()
            self.replayed = None
            self._log("open", scene=self.spec.scene, sequence=self.spec.sequence, start=self.spec.start,
                      length=self.spec.length, dropped_branches=dropped)
            self._emit("opened", map_changed=old_map != self.pairing.map_scene, dropped_branches=dropped)
            return self._do_step_once()

        return self.submit(do)

    def configure(self, preset: str | None = None, overrides: dict | None = None,
                  encoder: dict | None = None, source: str = "api", origin: str | None = None) -> Future:
        """Change parameters from the next step on. A preset replaces all overrides; then
        ``overrides`` (dotted keys) and ``encoder`` settings apply; ``encoder["kind"]`` picks
        the encoder (a learned one not on disk yet trains in the background). Validated here."""
        cfg, enc_cfg, base_preset = self._resolve(preset, overrides, encoder)
        kind = (encoder or {}).get("kind")

        def do():
            return self._apply_config(cfg, enc_cfg, source=source, preset=base_preset, origin=origin, kind=kind)

        return self.submit(do)

    def close(self) -> None:
        if self._closed.is_set():
            return
        fut: Future = Future()
        self._queue.put((None, fut))
        self._closed.set()
        if threading.current_thread() is not self._worker:
            self._worker.join(timeout=5)

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    # ---- branches, rewind, A/B compare, kidnap, recordings (any thread) ------------------
    def _other_branches(self) -> list[str]:
        """Names of the branches besides the current one (what a reset or re-open drops)."""
        with self._lock:
            return [b.name for b in getattr(self, "branches", {}).values() if b.id != self.branch_id]

    def _init_branches(self) -> None:
        """One branch ("A") holding the history; forget the others."""
        self._next_branch = 1
        self.branches: dict[int, Branch] = {0: Branch(0, "A", None, None, self.history)}
        self.branch_id = 0
        self.compare_id = None
        self.segments = [(self.spec.sequence, int(self.spec.start), int(self.spec.length))]

    @staticmethod
    def _branch_name(bid: int) -> str:
        return chr(ord("A") + bid) if bid < 26 else f"#{bid}"

    @property
    def branch(self) -> Branch:
        return self.branches[self.branch_id]

    def branch_list(self) -> list[dict]:
        """JSON-ready branches (the branch picker and GET /branches)."""
        with self._lock:
            out = []
            for b in self.branches.values():
                out.append({"id": b.id, "name": b.name, "label": b.label(), "parent": b.parent,
                            "fork_index": b.fork_index, "snapshots": len(b.snapshots) + b.dropped,
                            "note": b.note, "current": b.id == self.branch_id,
                            "compare": b.id == self.compare_id,
                            "done": bool(b.snapshots and b.snapshots[-1].done)})
            return out

    def compare_snapshots(self) -> list[Snapshot]:
        """The compare branch's snapshots (empty when no A/B compare runs)."""
        with self._lock:
            b = self.branches.get(self.compare_id) if self.compare_id is not None else None
            return list(b.snapshots) if b is not None else []

    def _ctx(self) -> dict:
        return {"config": self.config, "encoder_config": self.encoder_config, "encoder": self.encoder,
                "encoder_kind": self.encoder_kind, "encoder_wanted": self.encoder_wanted,
                "encoder_source": self.encoder_source, "loc": self.loc, "window": self.window, "state": self._state, "preset": self.spec.preset,
                "last_error": self.last_error, "segments": list(self.segments)}

    def _swap_to(self, bid: int) -> None:
        """Make branch ``bid`` current (worker thread): save this one's context, load that one's."""
        if bid == self.branch_id:
            return
        cur, tgt = self.branches[self.branch_id], self.branches[bid]
        with self._lock:
            cur.saved = self._ctx()
            cur.dropped = self._dropped
            ctx, tgt.saved = tgt.saved, None
            self.config, self.encoder_config, self.encoder = ctx["config"], ctx["encoder_config"], ctx["encoder"]
            self.encoder_kind = ctx.get("encoder_kind", "simulated")
            self.encoder_wanted = ctx.get("encoder_wanted", self.encoder_kind)
            self.encoder_source = ctx.get("encoder_source")
            self.loc, self.window, self._state = ctx["loc"], ctx["window"], ctx["state"]
            self.spec = replace(self.spec, preset=ctx["preset"])
            self.last_error, self.segments = ctx["last_error"], list(ctx["segments"])
            self.history, self._dropped = tgt.snapshots, tgt.dropped
            self.branch_id = bid

    def _resolve(self, preset: str | None, overrides: dict | None, encoder: dict | None):
        """(config, encoder config, preset) for changed parameters, relative to the current ones
        (a config change, a fork, an A/B run). Validated here, before the worker changes anything."""
        base_preset = preset or self.spec.preset
        ov = {} if preset is not None else self.overrides()
        ov.pop("seed", None)
        ov.update(overrides or {})
        if "seed" in (overrides or {}):
            raise SessionError("the seed defines the run: change it with reset")
        kind = self._check_kind((encoder or {}).get("kind") or self.encoder_wanted, self.spec.scene,
                                self.spec.sequence)
        if kind == "precomputed":  # the stored features fix the patch grid
            ov["patch_grid"] = self._features_grid(self.spec.scene, self.spec.sequence)
        cfg = self._make_config(base_preset, ov, self.seed)
        try:
            check_strides(cfg, self.window.intrinsics)
        except ValueError as e:
            raise SessionError(str(e), 400) from None
        enc = {k: getattr(self.encoder_config, k) for k in ENCODER_FIELDS}
        enc.update(encoder or {})
        return cfg, self._make_encoder_config(enc, cfg.seed), base_preset

    def _new_branch(self, fork_index: int | None, note: str, name: str | None = None) -> Branch:
        """A branch continuing from snapshot ``fork_index`` of the current one (None: the start);
        it shares the snapshots up to there and starts with the current context."""
        cur = self.branch
        bid = self._next_branch
        self._next_branch += 1
        if fork_index is None:
            snaps, dropped = [], 0
            state = self.loc.initial_state(self.seed)
        else:
            snaps, dropped = list(self.history[: fork_index - self._dropped + 1]), self._dropped
            state = self.history[fork_index - self._dropped].state
        b = Branch(bid, name or self._branch_name(bid), cur.id, fork_index, snaps, dropped,
                   created_step=self._state.step_index, note=note)
        ctx = self._ctx()
        ctx["state"] = state
        ctx["last_error"] = None
        b.saved = ctx
        with self._lock:
            self.branches[bid] = b
        return b

    def _check_index(self, index: int | None) -> int | None:
        if index is None:
            return None
        n = self.n_snapshots
        idx = int(index) if int(index) >= 0 else n + int(index)
        if not self._dropped <= idx < n:
            raise SessionError(f"no snapshot {index}: this branch has snapshots {self._dropped}..{n - 1}", 404)
        return idx

    @staticmethod
    def _describe_changes(changes: dict, enc: dict) -> str:
        ch = {**changes, **{f"encoder.{k}": v for k, v in enc.items()}}
        return ", ".join(f"{k} {_short(a)}→{_short(b)}" for k, (a, b) in list(ch.items())[:3]) + (
            f" (+{len(ch) - 3})" if len(ch) > 3 else "")

    def fork(self, index: int | None, preset: str | None = None, overrides: dict | None = None,
             encoder: dict | None = None, name: str | None = None, source: str = "api") -> Future:
        """Re-run from snapshot ``index`` (None: from the very start, same seed) under changed
        parameters, on a new branch that becomes current; the old branch stays unchanged.
        The future gives the new branch's id."""
        cfg, enc_cfg, base = self._resolve(preset, overrides, encoder)

        def do():
            self._stop_goals()
            self.playing = False
            idx = self._check_index(index)
            b = self._new_branch(idx, "", name)
            if self.compare_id == b.id:
                self.compare_id = None
            self._swap_to(b.id)
            res = self._apply_config(cfg, enc_cfg, source=source, preset=base, kind=(encoder or {}).get("kind"))
            if idx is None:
                self._state = self.loc.initial_state(self.seed)
            b.note = self._describe_changes(res["changes"], res["encoder"]) or "same parameters"
            self._log("fork", branch=b.name, at=idx, note=b.note)
            self._emit("branch", branch=b.id)
            if idx is None:
                self._do_step_once()
            return b.id

        return self.submit(do)

    def switch_branch(self, bid: int) -> Future:
        """Make branch ``bid`` current (its parameters and state come back with it)."""
        def do():
            if bid not in self.branches:
                raise SessionError(f"no branch {bid} (branches: {', '.join(map(str, self.branches))})", 404)
            self._stop_goals()
            self.playing = False
            if self.compare_id == bid:
                self.compare_id = self.branch_id  # swap the roles of A and B
            self._swap_to(bid)
            self._log("branch", branch=self.branch.name)
            self._emit("branch", branch=bid)
            return bid

        return self.submit(do)

    def compare(self, bid: int | None = None, preset: str | None = None, overrides: dict | None = None,
                encoder: dict | None = None) -> Future:
        """A/B: run another config (a new branch from the start, same seed) or an existing
        branch ``bid`` in lockstep with the current one: every step of the current branch
        steps it too, up to the same snapshot count. The future gives its branch id."""
        if bid is None:
            cfg, enc_cfg, base = self._resolve(preset, overrides, encoder)
            if (encoder or {}).get("kind") == "learned" and self.encoder_kind != "learned" \
                    and not self.learned_ready(cfg):
                raise SessionError("the learned encoder of this map is not trained yet: choose it for this run "
                                   "first (it trains in the background), then compare", 409)

        def do():
            self._stop_goals()
            self.playing = False
            if bid is not None:
                if bid not in self.branches or bid == self.branch_id:
                    raise SessionError(f"cannot compare with branch {bid} (pick another branch than the current one)",
                                       404 if bid not in self.branches else 400)
                cid = bid
            else:
                b = self._new_branch(None, "", None)
                a_id = self.branch_id
                self._quiet = True
                try:
                    self._swap_to(b.id)
                    res = self._apply_config(cfg, enc_cfg, source="compare", preset=base,
                                             kind=(encoder or {}).get("kind"))
                    self._state = self.loc.initial_state(self.seed)
                    b.note = self._describe_changes(res["changes"], res["encoder"]) or "same parameters"
                finally:
                    self._swap_to(a_id)
                    self._quiet = False
                cid = b.id
            self.compare_id = cid
            self._sync_compare()
            self._log("compare", branch=self.branches[cid].name, note=self.branches[cid].note)
            self._emit("compare", branch=cid)
            return cid

        return self.submit(do)

    def stop_compare(self) -> Future:
        def do():
            if self.compare_id is not None:
                self.compare_id = None
                self._log("compare_off")
                self._emit("compare", branch=None)
            return True

        return self.submit(do)

    def _sync_compare(self) -> None:
        """Step the compare branch (quietly) until it has as many snapshots as the current one."""
        cid, aid = self.compare_id, self.branch_id
        if cid is None or cid not in self.branches or cid == aid:
            return
        target = self.n_snapshots
        self._quiet = True
        err = None
        try:
            self._swap_to(cid)
            while self.n_snapshots < target and not (self.history and self.history[-1].done):
                self._do_step_once()
        except SessionError as e:
            err = e.message
        finally:
            self._swap_to(aid)
            self._quiet = False
        if err is not None:
            self.compare_id = None
            self._emit("error", message=f"compare branch {self.branches[cid].name}: {err}")

    def _replace_particles(self, ps, event: str, box=None, **info) -> Snapshot:
        try:
            new, snap = self.loc.with_particles(self._state, ps, phase="reinit", box=box)
        except ValueError as e:
            raise SessionError(str(e), 409) from None
        self._state = new
        self._append(snap)
        self._log(event, n=len(ps), **info)
        self._emit("kidnap", what=event)
        self._emit_snapshot(snap)
        return snap

    def _rng(self):
        rng = np.random.default_rng()
        rng.bit_generator.state = self._state.rng_state
        return rng

    def reinit_global(self) -> Future:
        """Forget the estimate: particles uniform over the floor again, at the current frame."""
        def do():
            self._stop_goals()
            rng = self._rng()
            ps = init_uniform(self.graph, self.config.init, rng)
            self._state = replace(self._state, rng_state=rng.bit_generator.state)
            return self._replace_particles(ps, "reinit_global")

        return self.submit(do)

    def set_pose(self, xyz, yaw: float, edge: float = 0.6, yaw_sigma: float = 0.3) -> Future:
        """A user's pose estimate (AMCL's "2D pose estimate"): particles in a cube of ``edge`` m
        around ``xyz`` (3,) with yaw ~ N(yaw, yaw_sigma²), at the current frame."""
        try:
            c = np.asarray(xyz, float).reshape(3)
            yaw = float(yaw)
            edge, yaw_sigma = float(edge), float(yaw_sigma)
        except (TypeError, ValueError):
            raise SessionError("a pose estimate needs xyz (3 numbers) and a yaw") from None
        if not (np.isfinite(c).all() and np.isfinite(yaw) and edge > 0 and yaw_sigma >= 0):
            raise SessionError("a pose estimate needs finite xyz and yaw, edge > 0 and yaw_sigma >= 0")

        def do():
            self._stop_goals()
            rng = self._rng()
            rs = self.config.resample
            n = len(self._state.particles) if self._state.particles is not None else rs.min_particles
            n = int(np.clip(n, rs.min_particles, rs.max_particles))
            ps = init_box_in_scene(self.graph, c[None], np.array([yaw]), np.array([n]), edge, yaw_sigma, rng)
            self._state = replace(self._state, rng_state=rng.bit_generator.state)
            return self._replace_particles(ps, "pose_estimate", box=(c.copy(), edge),
                                           xyz=[round(float(v), 3) for v in c], yaw=round(yaw, 3))

        return self.submit(do)

    def teleport(self, start: int, sequence: str | None = None) -> Future:
        """Kidnap: the query jumps to frame ``start`` of ``sequence`` (default: this one) after
        the current frame, and the filter is not told: the odometry across the jump says the
        camera stood still. The window keeps its length."""
        seq = sequence or self.spec.sequence
        info = self.root.scenes[self.spec.scene]
        if seq not in info.sequences:
            raise SessionError(f"scene {self.spec.scene!r} has no sequence {seq!r} "
                               f"(available: {', '.join(info.sequences)})", 404)
        n = len(self.root.sequence(self.spec.scene, seq))
        try:
            start = int(start)
        except (TypeError, ValueError):
            raise SessionError(f"start must be an integer, got {start!r}") from None

        def do():
            self._stop_goals()
            st = self._state
            k = max(st.frame, 0)
            rest = len(self.window) - k - 1
            if rest < 1 or st.next_phase in ("reinit", "refine", "done"):
                raise SessionError("no frames left in this round after the current one: teleport earlier in a round", 409)
            if not 0 <= start <= n - rest:
                raise SessionError(f"{self.spec.scene}/{seq} has {n} frames; cannot take {rest} from frame {start}")
            self.window = teleported_window(self.window, k, make_window(self.root, self.pairing, seq, start, rest))
            self.loc = Localizer(self.graph, self.window, self.encoder, self.config)
            kept, segs = k + 1, []
            for sq, s0, ln in self.segments:
                if kept <= 0:
                    break
                segs.append((sq, s0, min(ln, kept)))
                kept -= ln
            self.segments = segs + [(seq, start, rest)]
            self._log("teleport", at_frame=k, sequence=seq, start=start)
            self._emit("teleport", frame=k)
            return self.segments

        return self.submit(do)

    # ---- recordings ----------------------------------------------------------------------
    def recording_meta(self) -> dict:
        """Scene reference, parameters and the branch table of this session (worker thread)."""
        branches = []
        ctx_cur = self._ctx()
        for b in self.branches.values():
            ctx = ctx_cur if b.id == self.branch_id else b.saved
            base = flatten_config(make_preset(ctx["preset"]))
            cur = flatten_config(ctx["config"])
            own_from = 0 if b.fork_index is None or b.parent is None else b.fork_index + 1 - b.dropped
            branches.append({"id": b.id, "name": b.name, "parent": b.parent, "fork_index": b.fork_index,
                             "note": b.note, "own": len(b.snapshots) - own_from, "preset": ctx["preset"],
                             "overrides": {k: v for k, v in cur.items() if base.get(k) != v},
                             "encoder": {k: float(getattr(ctx["encoder_config"], k)) for k in ENCODER_FIELDS},
                             "encoder_kind": ctx.get("encoder_kind", "simulated"),
                             "segments": [list(x) for x in ctx["segments"]]})
        return {"kind": "sg2loc-session", "scene": self.spec.scene, "map_scene": self.pairing.map_scene,
                "sequence": self.spec.sequence, "start": self.spec.start, "length": self.spec.length,
                "seed": self.seed, "current": self.branch_id, "compare": self.compare_id,
                "branches": branches, "log": self.log[-200:]}

    def save_recording(self, path) -> Future:
        """Write every branch's snapshots (with their states), parameters and the scene
        reference to ``path`` (sg2loc.io.recording format). The future gives the snapshot count."""
        from sg2loc.io.recording import write_recording

        def do():
            meta = self.recording_meta()
            snaps = []
            for bm in meta["branches"]:
                b = self.branches[bm["id"]]
                snaps.extend(b.snapshots[len(b.snapshots) - bm["own"]:])
            try:
                write_recording(path, snaps, meta)
            except OSError as e:
                raise SessionError(f"{path}: cannot write the recording ({e.strerror or e})") from None
            return len(snaps)

        return self.submit(do)

    def _load_recording(self, snaps: list, meta: dict) -> None:
        """Rebuild the branches of a recording (constructor; no filter step is run)."""
        if meta.get("kind") != "sg2loc-session":  # `sg2loc localize --record`: one branch
            if snaps:
                self.history.extend(snaps)
                self._state = snaps[-1].state
            return
        pos = 0
        by_id: dict[int, Branch] = {}
        main_ctx = self._ctx()
        for bm in meta["branches"]:
            bid = int(bm["id"])
            own = snaps[pos: pos + int(bm["own"])]
            pos += int(bm["own"])
            parent = bm.get("parent")
            fi = bm.get("fork_index")
            prefix = [] if parent is None or fi is None else by_id[int(parent)].snapshots[: int(fi) + 1]
            b = Branch(bid, bm["name"], parent, fi, prefix + list(own), note=bm.get("note", ""))
            cfg = self._make_config(bm.get("preset", DEFAULT_PRESET), bm.get("overrides") or {}, self.seed)
            enc_cfg = self._make_encoder_config(bm.get("encoder") or {}, cfg.seed)
            segs = [tuple(x) for x in bm.get("segments") or [(self.spec.sequence, self.spec.start, self.spec.length)]]
            window = self._segments_window(segs)
            try:  # the recorded encoder kind where it is available here, else the simulated one
                encoder, ekind = self._encoder_or_fallback(bm.get("encoder_kind") or "simulated", cfg, enc_cfg)
            except SessionError:
                encoder, ekind = self._encoder_or_fallback("simulated", cfg, enc_cfg)
            loc = Localizer(self.graph, window, encoder, cfg)
            state = b.snapshots[-1].state if b.snapshots else loc.initial_state(self.seed)
            b.saved = {**main_ctx, "config": cfg, "encoder_config": enc_cfg, "encoder": encoder, "loc": loc,
                       "encoder_kind": ekind, "encoder_wanted": ekind, "encoder_source": self.encoder_source,
                       "window": window, "state": state, "preset": bm.get("preset", DEFAULT_PRESET),
                       "last_error": None, "segments": segs}
            by_id[bid] = b
        if 0 not in by_id:
            raise SessionError("the recording has no main branch")
        self.branches = by_id
        self._next_branch = max(by_id) + 1
        # Make branch 0 current from its saved context, then the recorded current one.
        b0 = by_id[0]
        ctx, b0.saved = b0.saved, None
        self.config, self.encoder_config, self.encoder = ctx["config"], ctx["encoder_config"], ctx["encoder"]
        self.encoder_kind, self.encoder_wanted = ctx["encoder_kind"], ctx["encoder_wanted"]
        self.encoder_source = ctx["encoder_source"]
        self.loc, self.window, self._state = ctx["loc"], ctx["window"], ctx["state"]
        self.spec = replace(self.spec, preset=ctx["preset"])
        self.segments = list(ctx["segments"])
        self.history, self._dropped, self.branch_id = b0.snapshots, 0, 0
        cur = int(meta.get("current", 0))
        if cur in by_id:
            self._swap_to(cur)
        cmp_ = meta.get("compare")
        self.compare_id = int(cmp_) if cmp_ is not None and int(cmp_) in by_id and int(cmp_) != self.branch_id else None
        self.log = list(meta.get("log") or [])

    def _segments_window(self, segs) -> QueryWindow:
        win = None
        for seq, s0, ln in segs:
            part = make_window(self.root, self.pairing, seq, int(s0), int(ln))
            win = part if win is None else teleported_window(win, len(win) - 1, part)
        return win

    # ---- worker --------------------------------------------------------------------------
    def _apply_config(self, cfg: LocalizerConfig, enc_cfg: SimulatedEncoderConfig | None, *,
                      source: str, preset: str | None = None, origin: str | None = None,
                      kind: str | None = None) -> dict:
        old = flatten_config(self.config)
        new = flatten_config(cfg)
        changes = {k: [old.get(k), v] for k, v in new.items() if old.get(k) != v}
        enc_changes = {}
        if enc_cfg is not None:
            enc_changes = {k: [getattr(self.encoder_config, k), getattr(enc_cfg, k)]
                           for k in ENCODER_FIELDS if getattr(self.encoder_config, k) != getattr(enc_cfg, k)}
        else:
            enc_cfg = replace(self.encoder_config, seed=cfg.seed)
        preset_changed = preset is not None and preset != self.spec.preset
        if preset_changed:
            self.spec = replace(self.spec, preset=preset)
        wanted = kind or self.encoder_wanted
        # the simulated encoder's settings and seed only matter while it is the one in use
        sim_changed = bool(enc_changes) or enc_cfg.seed != self.encoder_config.seed
        rebuild_encoder = (tuple(cfg.patch_grid) != tuple(self.config.patch_grid) or wanted != self.encoder_kind
                           or (self.encoder_kind == "simulated" and sim_changed))
        self.config = cfg
        self.encoder_config = enc_cfg
        self.encoder_wanted = wanted
        if rebuild_encoder:
            self.encoder, now = self._encoder_or_fallback(wanted, cfg, enc_cfg)
            if now != self.encoder_kind:
                enc_changes["kind"] = [self.encoder_kind, now]
            self.encoder_kind = now
            self.loc = Localizer(self.graph, self.window, self.encoder, cfg)
        else:
            self.loc = self.loc.with_config(cfg)
        self._ensure_learned()
        if changes or enc_changes or preset_changed:
            entry = self._log("config", source=source, preset=self.spec.preset, changes=changes,
                              encoder=enc_changes)
            self._emit("config", origin=origin, **entry)
        return {"config": new, "changes": changes, "encoder": enc_changes}

    def _restart(self) -> None:
        with self._lock:
            self.history = []
            self._dropped = 0
            self.last_error = None
        self._state = self.loc.initial_state(self.seed)
        self._init_branches()

    def _stop_goals(self) -> None:
        snap = self.latest()
        goals, self._goals = self._goals, []
        for _, fut in goals:
            if not fut.done():
                fut.set_result(snap)

    def _do_step_once(self) -> Snapshot:
        st = self._state
        if self.history and self.history[-1].done:
            return self.history[-1]
        self.busy = True
        try:
            with self.step_slots:  # at most SessionManager.max_workers filter steps run at once
                new, snap = self.loc.step(st)
        except Exception as e:  # the filter failed on this input: stop and say why
            self.busy = False
            msg = f"step {st.step_index} ({st.next_phase}) failed: {type(e).__name__}: {e}".split("\n")[0]
            self.last_error = msg
            self.playing = False
            self._log("error", message=msg)
            self._emit("error", message=msg)
            raise SessionError(msg, 409) from None
        self.busy = False
        self._state = new
        self._append(snap)
        if self.compare_id is not None and not self._quiet:
            self._sync_compare()
        if not self._quiet:
            self._emit_snapshot(snap)
        return snap

    def _append(self, snap: Snapshot) -> None:
        with self._lock:
            self.history.append(snap)
            if len(self.history) > MAX_HISTORY:
                drop = len(self.history) - MAX_HISTORY
                del self.history[:drop]
                self._dropped += drop

    @staticmethod
    def goal_reached(unit: str, snap: Snapshot) -> bool:
        if snap.done or unit == "phase":
            return True
        if unit == "frame":
            return snap.phase in ("update", "refine")
        if unit == "round":
            return snap.phase == "refine" or (
                snap.phase == "update" and snap.state.next_phase in ("reinit", "refine", "done"))
        return False  # "all": only done

    def _run(self) -> None:
        next_tick = 0.0
        while True:
            if self._goals:
                timeout = 0.0
            elif self.playing:
                timeout = max(0.0, next_tick - time.monotonic())
            else:
                timeout = None
            try:
                fn, fut = self._queue.get(timeout=timeout) if timeout != 0.0 else self._queue.get_nowait()
            except queue.Empty:
                fn = fut = None
            if fut is not None:
                if fn is None:  # close
                    self._stop_goals()
                    fut.set_result(None)
                    return
                if not fut.set_running_or_notify_cancel():
                    continue
                try:
                    fut.set_result(fn())
                except BaseException as e:  # noqa: BLE001 - handed to the waiting caller
                    fut.set_exception(e)
                continue
            if self._goals:
                unit, gfut = self._goals[0]
                try:
                    snap = self._do_step_once()
                except SessionError as e:
                    goals, self._goals = self._goals, []
                    for _, f in goals:
                        if not f.done():
                            f.set_exception(e)
                    continue
                if self.goal_reached(unit, snap):
                    self._goals.pop(0)
                    if not gfut.done():
                        gfut.set_result(snap)
                continue
            if self.playing:
                next_tick = time.monotonic() + 1.0 / max(self.speed, 1e-3)
                try:
                    snap = self._do_step_once()
                except SessionError:
                    continue
                if snap.done:
                    self.playing = False
                    self._log("pause", reason="done")
                    self._emit("playing", playing=False)


def _f(x) -> float | None:
    return None if x is None else float(x)


def _pose(T) -> list | None:
    return None if T is None else np.asarray(T, float).round(6).tolist()


def snapshot_summary(s: Snapshot) -> dict:
    """The scalar part of a snapshot, JSON-ready."""
    return {
        "step": int(s.step), "round": int(s.round), "n_rounds": int(s.n_rounds), "frame": int(s.frame),
        "phase": s.phase, "stride": int(s.stride), "n_particles": int(s.n_particles),
        "ess": float(s.ess), "entropy": float(s.entropy),
        "mle_pose": _pose(s.mle_pose), "gt_pose": _pose(s.gt_pose),
        "pos_error": _f(s.pos_error), "rot_error": _f(s.rot_error),
        "kld_bins": None if s.kld_bins is None else int(s.kld_bins),
        "timings": {k: float(v) for k, v in s.timings.items()},
    }


def predicted_confidence(session: "Session", snap: Snapshot) -> np.ndarray | None:
    """(rows, cols) float32: the encoder's top object probability per patch of ``snap``'s frame
    (the learned encoder reports it), or None when the encoder has none or the snapshot's
    predicted labels came from another encoder than the current one (swapped since)."""
    if snap.predicted_labels is None or snap.frame < 0:
        return None
    loc = session.loc
    try:
        emb = loc.embeddings(int(snap.frame))
    except Exception:  # noqa: BLE001 - a teleported or re-opened window: nothing to show
        return None
    if emb.confidence is None or emb.pred_index is None:
        return None
    pred = np.asarray(snap.predicted_labels)
    ids = loc.scene.instance_ids
    mine = np.where(emb.pred_index >= 0, ids[np.maximum(emb.pred_index, 0)], 0)
    if mine.size != pred.size or not np.array_equal(mine.reshape(pred.shape), pred):
        return None
    return np.where(emb.pred_index >= 0, emb.confidence, 0.0).astype(np.float32).reshape(pred.shape)


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return ",".join(_short(x) for x in v)
    return str(v)


def teleported_window(win: QueryWindow, k: int, other: QueryWindow) -> QueryWindow:
    """Frames 0..k of ``win`` followed by ``other``'s frames, whose odometry is moved (a yaw
    about gravity plus a shift) so the motion from frame k to the first new frame is zero:
    the filter is not told about the jump. GT poses stay true."""
    import dataclasses

    last, first = win.frames[k].odom_from_cam, other.frames[0].odom_from_cam
    d = yaw_of(np.asarray(last, float)) - yaw_of(np.asarray(first, float))
    R = np.array([[np.cos(d), -np.sin(d), 0.0], [np.sin(d), np.cos(d), 0.0], [0.0, 0.0, 1.0]])
    base = np.eye(4)
    base[:3, :3] = R
    base[:3, 3] = np.asarray(last, float)[:3, 3] - R @ np.asarray(first, float)[:3, 3]
    moved = tuple(dataclasses.replace(f, odom_from_cam=base @ np.asarray(f.odom_from_cam, float)) for f in other.frames)
    return QueryWindow(frames=tuple(win.frames[: k + 1]) + moved, keys=tuple(win.keys[: k + 1]) + tuple(other.keys),
                       intrinsics=win.intrinsics, depth_intrinsics=win.depth_intrinsics,
                       map_from_query=win.map_from_query)


class SessionLimitError(SessionError):
    pass


class SessionManager:
    """All sessions of the server (viewer and API): a cap, idle eviction and a worker limit.

    - ``max_sessions``: sessions open at once, viewer and API together (429 beyond).
    - ``idle_timeout_s``: an API session nobody has touched (no request naming it) for this
      long, and that is neither playing nor busy, is closed by a reaper thread, and before a
      new session is refused for the cap. Viewer sessions live as long as their browser tab.
      None or 0 disables eviction.
    - ``max_workers``: filter steps running at once over all sessions (a shared semaphore
      around ``Localizer.step``); the other sessions' steps wait their turn, so N busy sessions
      cannot take every CPU while the server still answers (health, state, images).
    """

    def __init__(self, root: SampleRoot, max_sessions: int = 4, idle_timeout_s: float | None = 900.0,
                 max_workers: int | None = None, on_evict: Callable[[Session], None] | None = None,
                 learned: LearnedOptions | None = None):
        import os

        self.root = root
        self.learned = learned or LearnedOptions()  #: every session's learned encoder config and cache
        self.max_sessions = int(max_sessions)
        self.idle_timeout_s = float(idle_timeout_s) if idle_timeout_s else None
        self.max_workers = int(max_workers or max(1, min(4, os.cpu_count() or 1)))
        self._slots = threading.BoundedSemaphore(self.max_workers)
        self.on_evict = on_evict  #: called with each evicted session after it is closed
        self.evicted = 0  #: sessions closed for idleness so far
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self._reserved = 0
        self._counter = itertools.count(1)
        self._stop = threading.Event()
        self._reaper: threading.Thread | None = None
        if self.idle_timeout_s:
            self._reaper = threading.Thread(target=self._reap, name="session-reaper", daemon=True)
            self._reaper.start()

    def full_message(self) -> str:
        return (f"the explorer is full: {self.max_sessions} of {self.max_sessions} sessions are in use; "
                "close another explorer tab or delete a session (DELETE /api/sessions/{id}) and try again")

    def create(self, spec: SessionSpec, kind: str = "api", **kwargs) -> Session:
        with self._lock:
            full = len(self._sessions) + self._reserved >= self.max_sessions
        if full:
            self.evict_idle()
        with self._lock:
            if len(self._sessions) + self._reserved >= self.max_sessions:
                raise SessionLimitError(self.full_message(), 429)
            self._reserved += 1
        try:
            s = Session(self.root, spec, kind=kind, slots=self._slots, learned=self.learned, **kwargs)
        finally:
            with self._lock:
                self._reserved -= 1
        with self._lock:
            while s.id in self._sessions:
                s.id = secrets.token_hex(4)
            self._sessions[s.id] = s
        return s

    def get(self, sid: str) -> Session:
        with self._lock:
            s = self._sessions.get(sid)
        if s is None:
            raise SessionError(f"no session {sid!r} (it may have been closed; list them at /api/sessions)", 404)
        s.last_active = time.time()  # any request naming a session keeps it alive
        return s

    def idle_seconds(self, s: Session) -> float:
        return max(0.0, time.time() - float(getattr(s, "last_active", s.created)))

    def evict_idle(self) -> list[str]:
        """Close the API sessions idle past ``idle_timeout_s`` (not playing, not busy)."""
        if not self.idle_timeout_s:
            return []
        with self._lock:
            idle = [s for s in self._sessions.values()
                    if s.kind == "api" and not s.playing and not s.busy
                    and self.idle_seconds(s) >= self.idle_timeout_s]
            for s in idle:
                del self._sessions[s.id]
        for s in idle:
            log.info("session %s closed after %.0f s idle", s.id, self.idle_seconds(s))
            s.close()
            self.evicted += 1
            if self.on_evict is not None:
                try:
                    self.on_evict(s)
                except Exception:  # noqa: BLE001 - eviction must go on
                    log.exception("on_evict failed for session %s", s.id)
        return [s.id for s in idle]

    def _reap(self) -> None:
        period = max(0.05, min(30.0, self.idle_timeout_s / 4))
        while not self._stop.wait(period):
            try:
                self.evict_idle()
            except Exception:  # noqa: BLE001 - the reaper never dies
                log.exception("session reaper failed")

    def delete(self, sid: str) -> None:
        with self._lock:
            s = self._sessions.pop(sid, None)
        if s is None:
            raise SessionError(f"no session {sid!r}", 404)
        s.close()

    def discard(self, s: Session) -> None:
        with self._lock:
            if self._sessions.get(s.id) is s:
                del self._sessions[s.id]
        s.close()

    def list(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)

    def close_all(self) -> None:
        self._stop.set()
        for s in self.list():
            self.discard(s)
