"""SessionManager: every session of the server (viewer and API), a cap, idle eviction and a
shared limit on filter steps running at once (docs/deployment.md)."""

from __future__ import annotations

import itertools
import logging
import secrets
import threading
import time
from typing import Callable

from sg2loc.io.datasets.native import SampleRoot

from .core import Session
from .spec import LearnedOptions, SessionError, SessionSpec

log = logging.getLogger("sg2loc.app")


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
