"""Kidnap and recovery: teleport the query to other frames without telling the filter, a
user's pose estimate (AMCL's "2D pose estimate"), and a global re-initialisation."""

from __future__ import annotations

import dataclasses
from dataclasses import replace
from typing import Any

import numpy as np

from sg2loc.core.filter import init_box_in_scene, init_uniform
from sg2loc.core.geometry import yaw_of
from sg2loc.core.localizer import Localizer, QueryWindow, Snapshot
from sg2loc.experiments.windows import make_window

from .spec import SessionError


def teleported_window(win: QueryWindow, k: int, other: QueryWindow) -> QueryWindow:
    """Frames 0..k of ``win`` followed by ``other``'s frames, whose odometry is moved (a yaw
    about gravity plus a shift) so the motion from frame k to the first new frame is zero:
    the filter is not told about the jump. GT poses stay true."""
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


def cut_segments(segments: list, kept: int) -> list:
    """The (sequence, start, length) segments covering the first ``kept`` frames of a window."""
    segs = []
    for sq, s0, ln in segments:
        if kept <= 0:
            break
        segs.append((sq, s0, min(ln, kept)))
        kept -= ln
    return segs


class Kidnap:
    """Particle replacement and teleports of one session, at its current frame.

    Reads and replaces the session's ``_state``, ``window``, ``loc`` and ``segments``, with
    its ``graph``, ``config``, ``encoder``, ``root``, ``pairing``, ``spec``; reports through
    ``_append``, ``_log``, ``_emit`` and ``_emit_snapshot``."""

    def __init__(self, session: Any):
        self.session = session

    def _rng(self) -> np.random.Generator:
        rng = np.random.default_rng()
        rng.bit_generator.state = self.session._state.rng_state
        return rng

    def replace_particles(self, ps, event: str, box=None, **info) -> Snapshot:
        """(worker) Put particles ``ps`` in the filter as a "reinit" snapshot at the current frame."""
        s = self.session
        try:
            new, snap = s.loc.with_particles(s._state, ps, phase="reinit", box=box)
        except ValueError as e:
            raise SessionError(str(e), 409) from None
        s._state = new
        s._append(snap)
        s._log(event, n=len(ps), **info)
        s._emit("kidnap", what=event)
        s._emit_snapshot(snap)
        return snap

    def reinit_global(self) -> Snapshot:
        """(worker) Forget the estimate: particles uniform over the floor again."""
        s = self.session
        s._stop_goals()
        rng = self._rng()
        ps = init_uniform(s.graph, s.config.init, rng)
        s._state = replace(s._state, rng_state=rng.bit_generator.state)
        return self.replace_particles(ps, "reinit_global")

    @staticmethod
    def check_pose(xyz, yaw, edge, yaw_sigma) -> tuple[np.ndarray, float, float, float]:
        """(caller) The pose estimate as (xyz (3,), yaw, edge, yaw_sigma); SessionError when bad."""
        try:
            c = np.asarray(xyz, float).reshape(3)
            yaw = float(yaw)
            edge, yaw_sigma = float(edge), float(yaw_sigma)
        except (TypeError, ValueError):
            raise SessionError("a pose estimate needs xyz (3 numbers) and a yaw") from None
        if not (np.isfinite(c).all() and np.isfinite(yaw) and edge > 0 and yaw_sigma >= 0):
            raise SessionError("a pose estimate needs finite xyz and yaw, edge > 0 and yaw_sigma >= 0")
        return c, yaw, edge, yaw_sigma

    def set_pose(self, c: np.ndarray, yaw: float, edge: float, yaw_sigma: float) -> Snapshot:
        """(worker) Particles in a cube of ``edge`` m around ``c`` (3,) with yaw ~ N(yaw, yaw_sigma²)."""
        s = self.session
        s._stop_goals()
        rng = self._rng()
        rs = s.config.resample
        n = len(s._state.particles) if s._state.particles is not None else rs.min_particles
        n = int(np.clip(n, rs.min_particles, rs.max_particles))
        ps = init_box_in_scene(s.graph, c[None], np.array([yaw]), np.array([n]), edge, yaw_sigma, rng)
        s._state = replace(s._state, rng_state=rng.bit_generator.state)
        return self.replace_particles(ps, "pose_estimate", box=(c.copy(), edge),
                                      xyz=[round(float(v), 3) for v in c], yaw=round(yaw, 3))

    def check_teleport(self, start, sequence: str | None) -> tuple[int, str, int]:
        """(caller) (start, sequence, its frame count) of a teleport target; SessionError when bad."""
        s = self.session
        seq = sequence or s.spec.sequence
        info = s.root.scenes[s.spec.scene]
        if seq not in info.sequences:
            raise SessionError(f"scene {s.spec.scene!r} has no sequence {seq!r} "
                               f"(available: {', '.join(info.sequences)})", 404)
        n = len(s.root.sequence(s.spec.scene, seq))
        try:
            start = int(start)
        except (TypeError, ValueError):
            raise SessionError(f"start must be an integer, got {start!r}") from None
        return start, seq, n

    def teleport(self, start: int, seq: str, n: int) -> list:
        """(worker) After the current frame, the window goes on at frame ``start`` of ``seq``
        (``n`` frames), keeping its length; the session's segments after the jump."""
        s = self.session
        s._stop_goals()
        st = s._state
        k = max(st.frame, 0)
        rest = len(s.window) - k - 1
        if rest < 1 or st.next_phase in ("reinit", "refine", "done"):
            raise SessionError("no frames left in this round after the current one: teleport earlier in a round", 409)
        if not 0 <= start <= n - rest:
            raise SessionError(f"{s.spec.scene}/{seq} has {n} frames; cannot take {rest} from frame {start}")
        s.window = teleported_window(s.window, k, make_window(s.root, s.pairing, seq, start, rest))
        s.loc = Localizer(s.graph, s.window, s.encoder, s.config)
        s.segments = cut_segments(s.segments, k + 1) + [(seq, start, rest)]
        s._log("teleport", at_frame=k, sequence=seq, start=start)
        s._emit("teleport", frame=k)
        return s.segments
