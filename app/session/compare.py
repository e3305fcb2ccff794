"""The A/B compare: a second branch (B) stepped in lock-step with the current one (A), up to
the same snapshot count, quietly (the viewer hears of B's snapshots through A's)."""

from __future__ import annotations

from typing import Any

from sg2loc.core.config import LocalizerConfig
from sg2loc.core.encoders import SimulatedEncoderConfig
from sg2loc.core.localizer import Snapshot

from .branches import describe_changes
from .spec import SessionError


class Comparison:
    """Which branch runs next to the current one, and stepping it.

    Uses ``session.timeline`` (new branches, context swaps), the session's ``n_snapshots``,
    ``history``, ``_do_step_once``, ``_apply_config``, ``_stop_goals``, ``_log`` and ``_emit``."""

    def __init__(self, session: Any):
        self.session = session
        self.id: int | None = None  #: the branch shown next to the current one (B)
        self.quiet = False  #: True while B steps (its snapshots and events are not emitted)

    def snapshots(self) -> list[Snapshot]:
        """The compare branch's snapshots (empty when no A/B compare runs)."""
        s = self.session
        with s._lock:
            b = s.timeline.branches.get(self.id) if self.id is not None else None
            return list(b.snapshots) if b is not None else []

    def check_new(self, cfg: LocalizerConfig, kind: str | None) -> None:
        """(caller) Refuse a B run on a learned encoder that would have to train first."""
        s = self.session
        if (kind or s.encoder_wanted) == "learned" and not s.encoders.learned_ready(cfg):
            raise SessionError("the learned encoder of this map is not trained yet: choose it for this run "
                               "first (it trains in the background), then compare", 409)

    def start(self, bid: int | None, cfg: LocalizerConfig | None = None,
              enc_cfg: SimulatedEncoderConfig | None = None, preset: str | None = None,
              kind: str | None = None) -> int:
        """(worker) Compare with branch ``bid``, or (None) with a new branch from the start
        under ``cfg``/``enc_cfg``; B is stepped up to A's snapshot count. B's id."""
        s = self.session
        tl = s.timeline
        s._stop_goals()
        s.playing = False
        if bid is not None:
            if bid not in tl.branches or bid == tl.current:
                raise SessionError(f"cannot compare with branch {bid} (pick another branch than the current one)",
                                   404 if bid not in tl.branches else 400)
            cid = bid
        else:
            b = tl.new_branch(None, "", None)
            a_id = tl.current
            self.quiet = True
            try:
                tl.swap_to(b.id)
                res = s._apply_config(cfg, enc_cfg, source="compare", preset=preset, kind=kind)
                s._state = s.loc.initial_state(s.seed)
                b.note = describe_changes(res["changes"], res["encoder"]) or "same parameters"
            finally:
                tl.swap_to(a_id)
                self.quiet = False
            cid = b.id
        self.id = cid
        self.sync()
        s._log("compare", branch=tl.branches[cid].name, note=tl.branches[cid].note)
        s._emit("compare", branch=cid)
        return cid

    def stop(self) -> bool:
        """(worker) End the compare (B stays as a branch)."""
        if self.id is not None:
            self.id = None
            self.session._log("compare_off")
            self.session._emit("compare", branch=None)
        return True

    def sync(self) -> None:
        """(worker) Step the compare branch (quietly) until it has as many snapshots as the current one."""
        s = self.session
        tl = s.timeline
        cid, aid = self.id, tl.current
        if cid is None or cid not in tl.branches or cid == aid:
            return
        target = s.n_snapshots
        self.quiet = True
        err = None
        try:
            tl.swap_to(cid)
            while s.n_snapshots < target and not (s.history and s.history[-1].done):
                s._do_step_once()
        except SessionError as e:
            err = e.message
        finally:
            tl.swap_to(aid)
            self.quiet = False
        if err is not None:
            self.id = None
            s._emit("error", message=f"compare branch {tl.branches[cid].name}: {err}")
