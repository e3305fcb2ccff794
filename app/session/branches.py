"""Branches and the timeline: re-run from a snapshot on a new branch, switch between branches,
and the per-branch context (config, encoder, localizer, window, state) swapped in and out."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from sg2loc.core.config import LocalizerConfig
from sg2loc.core.encoders import SimulatedEncoderConfig

from .spec import SessionError, _short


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

    def label(self, parent_name: str | None = None) -> str:
        """"fork 2 (from frame 3 · snapshot 8 of main: …)"; ``parent_name``: the parent's own
        name (a branch may be named at its fork), else its default name."""
        if self.parent is None:
            return self.name
        at = "the start" if self.fork_index is None else f"frame {self.fork_frame()} · snapshot {self.fork_index}"
        parent = parent_name or branch_name(self.parent)
        return f"{self.name} (from {at} of {parent}{': ' + self.note if self.note else ''})"

    def fork_frame(self) -> int:
        """The frame (1-based; 0: before the first) of the snapshot this branch continues from."""
        k = (self.fork_index or 0) - self.dropped
        return int(self.snapshots[k].frame) + 1 if 0 <= k < len(self.snapshots) else 0


def branch_name(bid: int) -> str:
    """"main" (the session's first run), then "fork 1", "fork 2", …: no letters, so a branch is
    never mistaken for an A/B compare's "run A" / "run B" (the viewer's words for the two runs)."""
    return "main" if bid == 0 else f"fork {bid}"


def describe_changes(changes: dict, enc: dict) -> str:
    """A branch note: the first three changed settings as "key old→new" (+ how many more)."""
    ch = {**changes, **{f"encoder.{k}": v for k, v in enc.items()}}
    return ", ".join(f"{k} {_short(a)}→{_short(b)}" for k, (a, b) in list(ch.items())[:3]) + (
        f" (+{len(ch) - 3})" if len(ch) > 3 else "")


class Timeline:
    """The branches of one session and which one is current.

    The current branch's context lives on ``session`` (``config``, ``encoder_config``,
    ``encoder``, ``encoder_kind``, ``encoder_wanted``, ``encoder_source``, ``loc``, ``window``,
    ``_state``, ``spec.preset``, ``last_error``, ``segments``, and ``history``/``_dropped``
    for its snapshots); the others keep theirs in ``Branch.saved``. Worker-thread methods
    are marked (worker)."""

    def __init__(self, session: Any):
        self.session = session
        self.reset()

    def reset(self) -> None:
        """One branch ("main") holding the session's history; forget the others."""
        self.next_id = 1
        self.branches: dict[int, Branch] = {0: Branch(0, branch_name(0), None, None, self.session.history)}
        self.current = 0

    @property
    def branch(self) -> Branch:
        return self.branches[self.current]

    def others(self) -> list[str]:
        """Names of the branches besides the current one (what a reset or re-open drops)."""
        with self.session._lock:
            return [b.name for b in self.branches.values() if b.id != self.current]

    def branch_list(self) -> list[dict]:
        """JSON-ready branches (the branch picker and GET /branches)."""
        s = self.session
        with s._lock:
            out = []
            for b in self.branches.values():
                parent = self.branches.get(b.parent) if b.parent is not None else None
                out.append({"id": b.id, "name": b.name, "label": b.label(parent and parent.name),
                            "parent": b.parent,
                            "fork_index": b.fork_index, "snapshots": len(b.snapshots) + b.dropped,
                            "note": b.note, "current": b.id == self.current,
                            "compare": b.id == s.compare_id,
                            "done": bool(b.snapshots and b.snapshots[-1].done)})
            return out

    def context(self) -> dict:
        """The current branch's context, as stored in ``Branch.saved``."""
        s = self.session
        return {"config": s.config, "encoder_config": s.encoder_config, "encoder": s.encoder,
                "encoder_kind": s.encoder_kind, "encoder_wanted": s.encoder_wanted,
                "encoder_source": s.encoder_source, "loc": s.loc, "window": s.window, "state": s._state,
                "preset": s.spec.preset, "last_error": s.last_error, "segments": list(s.segments)}

    def load_context(self, ctx: dict, b: Branch) -> None:
        """Put ``ctx`` (a saved context) and ``b``'s snapshots on the session; ``b`` is current."""
        s = self.session
        s.config, s.encoder_config, s.encoder = ctx["config"], ctx["encoder_config"], ctx["encoder"]
        s.encoder_kind = ctx.get("encoder_kind", "simulated")
        s.encoder_wanted = ctx.get("encoder_wanted", s.encoder_kind)
        s.encoder_source = ctx.get("encoder_source")
        s.loc, s.window, s._state = ctx["loc"], ctx["window"], ctx["state"]
        s.spec = replace(s.spec, preset=ctx["preset"])
        s.last_error, s.segments = ctx["last_error"], list(ctx["segments"])
        s.history, s._dropped = b.snapshots, b.dropped
        self.current = b.id

    def swap_to(self, bid: int) -> None:
        """(worker) Make branch ``bid`` current: save this one's context, load that one's."""
        if bid == self.current:
            return
        s = self.session
        cur, tgt = self.branches[self.current], self.branches[bid]
        with s._lock:
            cur.saved = self.context()
            cur.dropped = s._dropped
            ctx, tgt.saved = tgt.saved, None
            self.load_context(ctx, tgt)

    def new_branch(self, fork_index: int | None, note: str, name: str | None = None) -> Branch:
        """(worker) A branch continuing from snapshot ``fork_index`` of the current one (None: the
        start); it shares the snapshots up to there and starts with the current context."""
        s = self.session
        cur = self.branch
        bid = self.next_id
        self.next_id += 1
        if fork_index is None:
            snaps, dropped = [], 0
            state = s.loc.initial_state(s.seed)
        else:
            snaps, dropped = list(s.history[: fork_index - s._dropped + 1]), s._dropped
            state = s.history[fork_index - s._dropped].state
        b = Branch(bid, name or branch_name(bid), cur.id, fork_index, snaps, dropped,
                   created_step=s._state.step_index, note=note)
        ctx = self.context()
        ctx["state"] = state
        ctx["last_error"] = None
        b.saved = ctx
        with s._lock:
            self.branches[bid] = b
        return b

    def check_index(self, index: int | None) -> int | None:
        """``index`` as a snapshot number of the current branch (negative: from the end)."""
        if index is None:
            return None
        s = self.session
        n = s.n_snapshots
        idx = int(index) if int(index) >= 0 else n + int(index)
        if not s._dropped <= idx < n:
            raise SessionError(f"no snapshot {index}: this branch has snapshots {s._dropped}..{n - 1}", 404)
        return idx

    def fork(self, index: int | None, cfg: LocalizerConfig, enc_cfg: SimulatedEncoderConfig, preset: str,
             kind: str | None, name: str | None, source: str) -> int:
        """(worker) Re-run from snapshot ``index`` (None: the start) under ``cfg``/``enc_cfg``
        (validated by the caller) on a new branch that becomes current; its id."""
        s = self.session
        s._stop_goals()
        s.playing = False
        idx = self.check_index(index)
        b = self.new_branch(idx, "", name)
        if s.compare_id == b.id:
            s.compare_id = None
        self.swap_to(b.id)
        res = s._apply_config(cfg, enc_cfg, source=source, preset=preset, kind=kind)
        if idx is None:
            s._state = s.loc.initial_state(s.seed)
        b.note = describe_changes(res["changes"], res["encoder"]) or "same parameters"
        s._log("fork", branch=b.name, at=idx, note=b.note)
        s._emit("branch", branch=b.id)
        if idx is None:
            s._start_run()
        return b.id

    def switch(self, bid: int) -> int:
        """(worker) Make branch ``bid`` current (its parameters and state come back with it)."""
        s = self.session
        if bid not in self.branches:
            raise SessionError(f"no branch {bid} (branches: {', '.join(map(str, self.branches))})", 404)
        s._stop_goals()
        s.playing = False
        if s.compare_id == bid:
            s.compare_id = self.current  # swap the roles of A and B
        self.swap_to(bid)
        s.encoders.refresh()  # its learned encoder may be on disk by now (or start training)
        s._log("branch", branch=self.branch.name)
        s._emit("branch", branch=bid)
        return bid
