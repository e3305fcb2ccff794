"""The session core: one localization (scene + sequence window + config + filter state +
snapshot history) stepped by its own worker thread.

Everything that touches the filter runs on the worker, in the order it was asked for: steps
(one phase, a frame, a round, to the end), play/pause, reset, re-opening on another scene or
window, and parameter changes. A parameter change is applied between two steps, so it takes
effect from the next step, and it is logged in the history.

Callers (viewer callbacks, REST handlers) never block the worker: they enqueue a command and,
if they want the outcome, wait on the returned future. The feature concerns live in
collaborators, each in its own module and each holding its own state; the public methods
here only validate on the caller's thread and submit the collaborator's work:

- ``timeline`` (:mod:`.branches`): branches, fork / switch, the per-branch context swap;
- ``comparison`` (:mod:`.compare`): the A/B compare stepped in lock-step;
- ``kidnap`` (:mod:`.kidnap`): teleports, pose estimates, global re-initialisation;
- ``recordings`` (:mod:`.recordings`): saving and loading every branch;
- ``encoders`` (:mod:`.encoders`): the encoder kind and the learned encoder's background
  training (learned by default, from the map's shipped or cached weights, else trained in
  the background while the steps wait, with "encoder" events reporting progress; simulated:
  the oracle that reads the frame's GT labels, only when asked for; precomputed: stored
  features).

Listeners (the viewer) are called on the worker thread after every step and every event;
they must not call back into the session synchronously (they may enqueue).

The library (``sg2loc``) knows nothing of this package.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import secrets
import threading
import time
import weakref
from concurrent.futures import Future
from dataclasses import replace
from typing import Any, Callable

from sg2loc.core.config import LocalizerConfig, preset as make_preset
from sg2loc.core.encoders import SimulatedEncoderConfig
from sg2loc.core.localizer import Localizer, Snapshot, check_strides
from sg2loc.core.scene import SceneFormatError
from sg2loc.experiments.windows import Pairing, make_window, pairings, seen_graph
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.learned.choice import DEFAULT_ENCODER, encoder_title

from .branches import Branch, Timeline
from .compare import Comparison
from .encoders import EncoderChoice, encoder_info, training_progress
from .kidnap import Kidnap
from .recordings import Recordings
from .spec import (DEFAULT_LENGTH, ENCODER_FIELDS, MAX_HISTORY, UNITS, LearnedOptions, Listener, SessionError,
                   SessionSpec, check_seed, flatten_config, make_config, make_encoder_config)
from .summary import snapshot_summary

log = logging.getLogger("sg2loc.app")


class Session:
    """A steppable localization with a worker thread. Thread-safe public methods."""

    def __init__(self, root: SampleRoot, spec: SessionSpec, kind: str = "api", sid: str | None = None,
                 recording: tuple[list, dict] | None = None, slots=None, learned: LearnedOptions | None = None):
        self.id = sid or secrets.token_hex(4)
        self.learned = learned or LearnedOptions()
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
        #: the encoder that produced each snapshot (encoder_info), shared by the branches holding it
        self.snapshot_encoders: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self.encoders = EncoderChoice(self)
        self.comparison = Comparison(self)
        self.timeline = Timeline(self)
        self.kidnap = Kidnap(self)
        self.recordings = Recordings(self)
        self._build(spec)  # raises SessionError on a bad spec, before any thread exists
        self._state = self.loc.initial_state(self.seed)
        self._init_branches()
        self.replayed: dict | None = None  #: {"snapshots", "branches"} when opened from a recording
        if recording is not None:
            self.recordings.load(*recording)
            self.replayed = {"snapshots": len(recording[0]), "branches": len(self.branches)}
        self._worker = threading.Thread(target=self._run, name=f"session-{self.id}", daemon=True)
        self._worker.start()
        self.encoders.ensure_learned()
        try:
            if recording is None:  # the init phase: particles exist from the start (or once the encoder is)
                self.submit(self._start_run).result()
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
        enc_kind = self.encoders.check_kind((spec.encoder or {}).get("kind"), spec.scene, sequence)
        if enc_kind == "precomputed":
            ov = {**(spec.overrides or {}), "patch_grid": self.encoders.features_grid(spec.scene, sequence)}
        else:
            ov = self._with_grid_hint(spec.overrides, spec.scene)
        cfg = make_config(spec.preset, ov, spec.seed)
        enc_cfg = make_encoder_config(spec.encoder, cfg.seed)
        try:
            pairing: Pairing = pairings(root, [spec.scene])[0]
            window = make_window(root, pairing, sequence, start, length)
            graph = root.scene_graph(pairing.map_scene)
            query_graph = seen_graph(root, pairing)  # a rescan: the objects as the query saw them
        except (SceneFormatError, ValueError, IndexError, OSError) as e:
            raise SessionError(f"cannot open {spec.scene}/{sequence}: {e}", 400) from None
        self.spec = replace(spec, sequence=sequence, start=start, length=length,
                            overrides=dict(ov), encoder=dict(spec.encoder or {}))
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
        self.encoder_wanted = enc_kind  #: the kind asked for
        #: the kind that runs the steps; None while the learned one is not on disk (steps wait)
        self.encoder, self.encoder_kind = self.encoders.build(enc_kind, cfg, enc_cfg)
        self.loc = Localizer(graph, window, self.encoder, cfg)

    def _with_grid_hint(self, overrides: dict | None, scene: str) -> dict:
        """``overrides`` plus the dataset's patch-grid hint (an imported ScanNet scene: 32x24)
        unless they set ``patch_grid`` themselves, as `sg2loc eval` does."""
        ov = dict(overrides or {})
        if "patch_grid" not in ov:
            try:
                hint = self.root.patch_grid_hint([scene])
            except SceneFormatError as e:
                raise SessionError(str(e).split("\n")[0], 400) from None
            if hint is not None:
                ov["patch_grid"] = f"{hint[0]},{hint[1]}"
        return ov

    # ---- read access ---------------------------------------------------------------------
    @property
    def seed(self) -> int:
        return int(self.config.seed)

    @property
    def state(self):
        return self._state

    @property
    def idle(self) -> bool:
        """No step running, none queued, no play/step goal pending (tests and tours wait on it)."""
        return not self.busy and not self._goals and self._queue.empty()

    @property
    def branches(self) -> dict[int, Branch]:
        """The session's branches by id (``timeline``'s)."""
        return self.timeline.branches

    @property
    def branch_id(self) -> int:
        """The current branch's id."""
        return self.timeline.current

    @property
    def branch(self) -> Branch:
        return self.timeline.branch

    @property
    def compare_id(self) -> int | None:
        """The branch shown next to the current one (A/B), or None."""
        return self.comparison.id

    @compare_id.setter
    def compare_id(self, bid: int | None) -> None:
        self.comparison.id = bid

    @property
    def encoder_training(self) -> dict | None:
        """{map, stage, done, total, percent, elapsed_s, eta_s} while the learned encoder trains, else None."""
        return training_progress(self.encoders.training)

    @property
    def waiting_for_encoder(self) -> bool:
        """No encoder yet (the learned one trains, is missing or failed): steps wait."""
        return self.encoder_kind is None

    def encoder_status(self) -> str:
        """ready | training | missing (a replay's learned encoder, trained on request) | failed."""
        if not self.waiting_for_encoder:
            return "ready"
        if self.encoders.error is not None:
            return "failed"
        return "missing" if self.encoders.missing is not None else "training"

    def current_encoder(self) -> dict | None:
        """encoder_info of the encoder that runs the next step (None while waiting)."""
        return encoder_info(self.encoder_kind, self.encoder_source)

    def snapshot_encoder(self, snap: Snapshot) -> dict | None:
        """encoder_info of the encoder that produced ``snap`` (None: not known)."""
        return self.snapshot_encoders.get(snap)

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
            "encoder_title": encoder_title(self.encoder_wanted),
            "encoder_kinds": self.encoder_kinds(), "encoder_training": self.encoder_training,
            "encoder_source": self.encoder_source, "encoder_status": self.encoder_status(),
            "encoder_missing": self.encoders.missing, "encoder_error": self.encoders.error,
            "status": self.status(), "message": self.encoders.waiting_message(),
        }
        if s is not None:
            summ = snapshot_summary(s, self.snapshot_encoder(s))
            out["snapshot_encoder"] = summ.pop("encoder")  # "encoder" is the kind in use
            out.update(summ)
        return out

    def status(self) -> str:
        """waiting_for_encoder | error | busy | playing | done | idle (the REST state's ``status``)."""
        if self.waiting_for_encoder:
            return "waiting_for_encoder"
        s = self.latest()
        if self.busy or self._goals:
            return "busy"
        if self.playing:
            return "playing"
        if s is not None and s.done:
            return "done"
        return "error" if self.last_error else "idle"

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
        if self.comparison.quiet:  # a compare branch is stepping: the viewer hears of it afterwards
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
        if self.encoder_status() in ("failed", "missing"):  # nothing would ever run it: say so now
            raise SessionError(self.encoders.waiting_message(), 409)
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
            seed = check_seed(seed)

        def do():
            self._stop_goals()
            self.playing = False
            if seed is not None and seed != self.seed:
                self._apply_config(replace(self.config, seed=int(seed)), None, source="reset")
            dropped = self.timeline.others()
            self._restart()
            self.replayed = None
            self._log("reset", seed=self.seed, dropped_branches=dropped)
            self._emit("reset", seed=self.seed, dropped_branches=dropped)
            return self._start_run()

        return self.submit(do)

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
        if self._with_grid_hint({}, self.spec.scene).get("patch_grid") == new.overrides.get("patch_grid"):
            new.overrides.pop("patch_grid", None)  # the old scene's hint: the new scene's own applies
        new.encoder = {**{k: getattr(self.encoder_config, k) for k in ENCODER_FIELDS}, "kind": self.encoder_wanted}
        if new.encoder["kind"] == "precomputed" and not self.encoders.features_path(
                new.scene, new.sequence or self.root.scenes[new.scene].sequences[0]).is_file():
            new.encoder["kind"] = DEFAULT_ENCODER  # the other window has no stored features
        new.seed = None
        # Validate (and load) on this thread; swap on the worker.
        probe = object.__new__(Session)
        probe.root = self.root
        probe.learned = self.learned
        probe.encoders = EncoderChoice(probe)
        probe.id = self.id
        Session._build(probe, new)

        def do():
            self._stop_goals()
            self.playing = False
            old_map = self.pairing.map_scene
            dropped = self.timeline.others()
            for k in ("spec", "pairing", "window", "graph", "query_graph", "config", "encoder_config", "encoder",
                      "encoder_kind", "encoder_wanted", "encoder_source", "loc"):
                setattr(self, k, getattr(probe, k))
            self.encoders.missing = self.encoders.error = None  # a new window: a fresh start
            self._restart()
            self.encoders.ensure_learned()
            self.replayed = None
            self._log("open", scene=self.spec.scene, sequence=self.spec.sequence, start=self.spec.start,
                      length=self.spec.length, dropped_branches=dropped)
            self._emit("opened", map_changed=old_map != self.pairing.map_scene, dropped_branches=dropped)
            return self._start_run()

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

    # ---- the feature concerns: validated here, run by their collaborator on the worker ---
    def encoder_kinds(self) -> list[str]:
        """The encoder kinds this session's window can use (precomputed: where features.npz is)."""
        return self.encoders.kinds()

    def learned_ready(self, cfg: LocalizerConfig | None = None) -> bool:
        """Whether this map's learned encoder (for ``cfg``'s grid) is on disk: shipped or cached."""
        return self.encoders.learned_ready(cfg)

    def train_encoder(self) -> Future:
        """Train the learned encoder this session waits for (a replay's missing one, a retry
        after a failure); the future gives True when training started (progress: the state)."""
        if self.encoder_wanted != "learned":
            raise SessionError(f"this session uses the {encoder_title(self.encoder_wanted)} encoder, not the "
                               "learned one: pick it first ({\"encoder\": {\"kind\": \"learned\"}})", 409)
        return self.submit(self.encoders.train)

    def branch_list(self) -> list[dict]:
        """JSON-ready branches (the branch picker and GET /branches)."""
        return self.timeline.branch_list()

    def compare_snapshots(self) -> list[Snapshot]:
        """The compare branch's snapshots (empty when no A/B compare runs)."""
        return self.comparison.snapshots()

    def fork(self, index: int | None, preset: str | None = None, overrides: dict | None = None,
             encoder: dict | None = None, name: str | None = None, source: str = "api") -> Future:
        """Re-run from snapshot ``index`` (None: from the very start, same seed) under changed
        parameters, on a new branch that becomes current; the old branch stays unchanged.
        The future gives the new branch's id."""
        cfg, enc_cfg, base = self._resolve(preset, overrides, encoder)
        kind = (encoder or {}).get("kind")
        return self.submit(lambda: self.timeline.fork(index, cfg, enc_cfg, base, kind, name, source))

    def switch_branch(self, bid: int) -> Future:
        """Make branch ``bid`` current (its parameters and state come back with it)."""
        return self.submit(lambda: self.timeline.switch(bid))

    def compare(self, bid: int | None = None, preset: str | None = None, overrides: dict | None = None,
                encoder: dict | None = None) -> Future:
        """A/B: run another config (a new branch from the start, same seed) or an existing
        branch ``bid`` in lockstep with the current one: every step of the current branch
        steps it too, up to the same snapshot count. The future gives its branch id."""
        kind = (encoder or {}).get("kind")
        if bid is None:
            cfg, enc_cfg, base = self._resolve(preset, overrides, encoder)
            self.comparison.check_new(cfg, kind)
            return self.submit(lambda: self.comparison.start(None, cfg, enc_cfg, base, kind))
        return self.submit(lambda: self.comparison.start(bid))

    def stop_compare(self) -> Future:
        return self.submit(self.comparison.stop)

    def reinit_global(self) -> Future:
        """Forget the estimate: particles uniform over the floor again, at the current frame."""
        return self.submit(self.kidnap.reinit_global)

    def set_pose(self, xyz, yaw: float, edge: float = 0.6, yaw_sigma: float = 0.3) -> Future:
        """A user's pose estimate (AMCL's "2D pose estimate"): particles in a cube of ``edge`` m
        around ``xyz`` (3,) with yaw ~ N(yaw, yaw_sigma²), at the current frame."""
        pose = self.kidnap.check_pose(xyz, yaw, edge, yaw_sigma)
        return self.submit(lambda: self.kidnap.set_pose(*pose))

    def teleport(self, start: int, sequence: str | None = None) -> Future:
        """Kidnap: the query jumps to frame ``start`` of ``sequence`` (default: this one) after
        the current frame, and the filter is not told: the odometry across the jump says the
        camera stood still. The window keeps its length."""
        target = self.kidnap.check_teleport(start, sequence)
        return self.submit(lambda: self.kidnap.teleport(*target))

    def recording_meta(self) -> dict:
        """Scene reference, parameters and the branch table of this session (worker thread)."""
        return self.recordings.meta()

    def save_recording(self, path) -> Future:
        """Write every branch's snapshots (with their states), parameters and the scene
        reference to ``path`` (sg2loc.io.recording format). The future gives the snapshot count."""
        return self.submit(lambda: self.recordings.save(path))

    # ---- worker --------------------------------------------------------------------------
    def _resolve(self, preset: str | None, overrides: dict | None, encoder: dict | None):
        """(config, encoder config, preset) for changed parameters, relative to the current ones
        (a config change, a fork, an A/B run). Validated here, before the worker changes anything."""
        base_preset = preset or self.spec.preset
        ov = {} if preset is not None else self.overrides()
        ov.pop("seed", None)
        ov.update(overrides or {})
        if "seed" in (overrides or {}):
            raise SessionError("the seed defines the run: change it with reset")
        kind = self.encoders.check_kind((encoder or {}).get("kind") or self.encoder_wanted, self.spec.scene,
                                self.spec.sequence)
        if kind == "precomputed":  # the stored features fix the patch grid
            ov["patch_grid"] = self.encoders.features_grid(self.spec.scene, self.spec.sequence)
        else:
            ov = self._with_grid_hint(ov, self.spec.scene)
        cfg = make_config(base_preset, ov, self.seed)
        try:
            check_strides(cfg, self.window.intrinsics)
        except ValueError as e:
            raise SessionError(str(e), 400) from None
        enc = {k: getattr(self.encoder_config, k) for k in ENCODER_FIELDS}
        enc.update(encoder or {})
        return cfg, make_encoder_config(enc, cfg.seed), base_preset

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
        if wanted != "learned":  # the wait (training, missing, failed) is over
            self.encoders.missing = self.encoders.error = None
        if rebuild_encoder:
            self.encoder, now = self.encoders.build(wanted, cfg, enc_cfg)
            if now != self.encoder_kind:  # "waiting": no encoder until the learned one is on disk
                enc_changes["kind"] = [self.encoder_kind or "waiting", now or "waiting"]
            self.encoder_kind = now
            self.loc = Localizer(self.graph, self.window, self.encoder, cfg)
        else:
            self.loc = self.loc.with_config(cfg)
        self.encoders.ensure_learned()
        if changes or enc_changes or preset_changed:
            entry = self._log("config", source=source, preset=self.spec.preset, changes=changes,
                              encoder=enc_changes)
            self._emit("config", origin=origin, **entry)
        return {"config": new, "changes": changes, "encoder": enc_changes}

    def _init_branches(self) -> None:
        """One branch ("A") holding the history, no compare, one window segment."""
        self.timeline.reset()
        self.comparison.id = None
        self.segments = [(self.spec.sequence, int(self.spec.start), int(self.spec.length))]

    def _restart(self) -> None:
        with self._lock:
            self.history = []
            self._dropped = 0
            self.last_error = None
        self._state = self.loc.initial_state(self.seed)
        self._init_branches()

    def _start_run(self) -> Snapshot | None:
        """(worker) The run's first step (init) now, or, while the encoder is not ready, queued
        behind it (None)."""
        if self.waiting_for_encoder:
            self._goals.append(("phase", Future()))
            return None
        return self._do_step_once()

    def _fail_goals(self, err: SessionError) -> None:
        """(worker) Every pending step goal fails with ``err`` (nothing would run them)."""
        goals, self._goals = self._goals, []
        for _, fut in goals:
            if not fut.done():
                fut.set_exception(err)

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
        if self.waiting_for_encoder:  # never with a stand-in: the caller waits or says so
            raise SessionError(self.encoders.waiting_message() or "waiting for the learned encoder", 409)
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
        if self.compare_id is not None and not self.comparison.quiet:
            self.comparison.sync()
        if not self.comparison.quiet:
            self._emit_snapshot(snap)
        return snap

    def _append(self, snap: Snapshot) -> None:
        with self._lock:
            self.snapshot_encoders[snap] = self.current_encoder()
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
            ready = not self.waiting_for_encoder  # else goals and play wait for the encoder's command
            if self._goals and ready:
                timeout = 0.0
            elif self.playing and ready:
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
            if not ready:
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
