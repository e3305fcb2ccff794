"""One localization session: scene + sequence window + config + filter state + history.

Each session owns one worker thread. Everything that touches the filter runs there, in the
order it was asked for: steps (one phase, a frame, a round, to the end), play/pause, reset,
re-opening on another scene or window, and parameter changes. A parameter change is applied
between two steps, so it takes effect from the next step, and it is logged in the history.

Callers (viewer callbacks, REST handlers) never block the worker: they enqueue a command and,
if they want the outcome, wait on the returned future. Listeners (the viewer) are called on
the worker thread after every step and every event; they must not call back into the session
synchronously (they may enqueue).

The library (``sg2loc``) knows nothing of this module.
"""

from __future__ import annotations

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

from sg2loc.config import ConfigError, LocalizerConfig, preset as make_preset, with_overrides
from sg2loc.datasets.native import SampleRoot
from sg2loc.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.evaluate import Pairing, make_window, pairings
from sg2loc.localizer import Localizer, Snapshot
from sg2loc.scene import SceneFormatError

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
    encoder: dict = field(default_factory=dict)  #: accuracy, same_class_share, noise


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

    def __init__(self, root: SampleRoot, spec: SessionSpec, kind: str = "api", sid: str | None = None):
        self.id = sid or secrets.token_hex(4)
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
        self._build(spec)  # raises SessionError on a bad spec, before any thread exists
        self._state = self.loc.initial_state(self.seed)
        self._worker = threading.Thread(target=self._run, name=f"session-{self.id}", daemon=True)
        self._worker.start()
        try:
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
        try:
            pairing: Pairing = pairings(root, [spec.scene])[0]
            window = make_window(root, pairing, sequence, start, length)
            graph = root.scene_graph(pairing.map_scene)
        except (SceneFormatError, ValueError, IndexError, OSError) as e:
            raise SessionError(f"cannot open {spec.scene}/{sequence}: {e}", 400) from None
        self.spec = replace(spec, sequence=sequence, start=start, length=length,
                            overrides=dict(spec.overrides or {}), encoder=dict(spec.encoder or {}))
        self.pairing = pairing
        self.window = window
        self.graph = graph
        self.config = cfg
        self.encoder_config = enc_cfg
        self.encoder = SimulatedEncoder(graph, tuple(cfg.patch_grid), enc_cfg)
        self.loc = Localizer(graph, window, self.encoder, cfg)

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
        enc = dict(encoder or {})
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
            self._restart()
            self._log("reset", seed=self.seed)
            self._emit("reset", seed=self.seed)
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
        new.seed = None
        # Validate (and load) on this thread; swap on the worker.
        probe = object.__new__(Session)
        probe.root = self.root
        Session._build(probe, new)

        def do():
            self._stop_goals()
            self.playing = False
            old_map = self.pairing.map_scene
            for k in ("spec", "pairing", "window", "graph", "config", "encoder_config", "encoder", "loc"):
                setattr(self, k, getattr(probe, k))
            self._restart()
            self._log("open", scene=self.spec.scene, sequence=self.spec.sequence, start=self.spec.start,
                      length=self.spec.length)
            self._emit("opened", map_changed=old_map != self.pairing.map_scene)
            return self._do_step_once()

        return self.submit(do)

    def configure(self, preset: str | None = None, overrides: dict | None = None,
                  encoder: dict | None = None, source: str = "api", origin: str | None = None) -> Future:
        """Change parameters from the next step on. A preset replaces all overrides; then
        ``overrides`` (dotted keys) and ``encoder`` settings apply. Validated here."""
        base_preset = preset or self.spec.preset
        ov = {} if preset is not None else self.overrides()
        ov.pop("seed", None)
        ov.update(overrides or {})
        if "seed" in (overrides or {}):
            raise SessionError("change the seed with reset (the seed defines the run)")
        cfg = self._make_config(base_preset, ov, self.seed)
        enc = {k: getattr(self.encoder_config, k) for k in ENCODER_FIELDS}
        enc.update(encoder or {})
        enc_cfg = self._make_encoder_config(enc, cfg.seed)

        def do():
            return self._apply_config(cfg, enc_cfg, source=source, preset=base_preset, origin=origin)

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

    # ---- worker --------------------------------------------------------------------------
    def _apply_config(self, cfg: LocalizerConfig, enc_cfg: SimulatedEncoderConfig | None, *,
                      source: str, preset: str | None = None, origin: str | None = None) -> dict:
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
        rebuild_encoder = (enc_changes or enc_cfg.seed != self.encoder_config.seed
                           or tuple(cfg.patch_grid) != tuple(self.config.patch_grid))
        self.config = cfg
        self.encoder_config = enc_cfg
        if rebuild_encoder:
            self.encoder = SimulatedEncoder(self.graph, tuple(cfg.patch_grid), enc_cfg)
            self.loc = Localizer(self.graph, self.window, self.encoder, cfg)
        else:
            self.loc = self.loc.with_config(cfg)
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
        with self._lock:
            self.history.append(snap)
            if len(self.history) > MAX_HISTORY:
                drop = len(self.history) - MAX_HISTORY
                del self.history[:drop]
                self._dropped += drop
        self._emit_snapshot(snap)
        return snap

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


class SessionLimitError(SessionError):
    pass


class SessionManager:
    """All sessions of the server (viewer and API), with a cap."""

    def __init__(self, root: SampleRoot, max_sessions: int = 4):
        self.root = root
        self.max_sessions = int(max_sessions)
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self._reserved = 0
        self._counter = itertools.count(1)

    def full_message(self) -> str:
        return (f"the explorer is full: {self.max_sessions} of {self.max_sessions} sessions are in use; "
                "close another explorer tab or delete a session (DELETE /api/sessions/{id}) and try again")

    def create(self, spec: SessionSpec, kind: str = "api") -> Session:
        with self._lock:
            if len(self._sessions) + self._reserved >= self.max_sessions:
                raise SessionLimitError(self.full_message(), 429)
            self._reserved += 1
        try:
            s = Session(self.root, spec, kind=kind)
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
        return s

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
        for s in self.list():
            self.discard(s)
