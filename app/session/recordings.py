"""Recordings of a session: every branch's snapshots, parameters and window segments written
to one file (sg2loc.io.recording format), and a session rebuilt from one."""

from __future__ import annotations

import json
from typing import Any

from sg2loc.core.config import preset as make_preset
from sg2loc.core.localizer import Localizer, QueryWindow
from sg2loc.experiments.windows import make_window
from sg2loc.learned.choice import UNRECORDED_ENCODER, encoder_title

from .branches import Branch
from .encoders import encoder_info
from .kidnap import teleported_window
from .spec import DEFAULT_PRESET, ENCODER_FIELDS, SessionError, flatten_config, make_config, make_encoder_config


class Recordings:
    """Saving and loading a session's branches.

    Uses ``session.timeline`` (the branches and the current context), ``session.encoders``
    (the encoder of a recorded kind) and the session's scene (``root``, ``pairing``,
    ``graph``, ``spec``, ``seed``, ``log``)."""

    def __init__(self, session: Any):
        self.session = session

    def meta(self) -> dict:
        """(worker) Scene reference, parameters and the branch table of the session."""
        s = self.session
        tl = s.timeline
        branches = []
        ctx_cur = tl.context()
        for b in tl.branches.values():
            ctx = ctx_cur if b.id == tl.current else b.saved
            base = flatten_config(make_preset(ctx["preset"]))
            cur = flatten_config(ctx["config"])
            own_from = 0 if b.fork_index is None or b.parent is None else b.fork_index + 1 - b.dropped
            branches.append({"id": b.id, "name": b.name, "parent": b.parent, "fork_index": b.fork_index,
                             "note": b.note, "own": len(b.snapshots) - own_from, "preset": ctx["preset"],
                             "overrides": {k: v for k, v in cur.items() if base.get(k) != v},
                             "encoder": {k: float(getattr(ctx["encoder_config"], k)) for k in ENCODER_FIELDS},
                             # the kind the branch uses (learned: also while it waits for the weights)
                             "encoder_kind": ctx.get("encoder_kind") or ctx.get("encoder_wanted"),
                             "encoder_title": encoder_title(ctx.get("encoder_kind") or ctx.get("encoder_wanted")),
                             "encoder_source": ctx.get("encoder_source"),
                             "segments": [list(x) for x in ctx["segments"]]})
        return {"kind": "sg2loc-session", "scene": s.spec.scene, "map_scene": s.pairing.map_scene,
                "sequence": s.spec.sequence, "start": s.spec.start, "length": s.spec.length,
                "seed": s.seed, "current": tl.current, "compare": s.compare_id,
                "branches": branches, "log": s.log[-200:]}

    def save(self, path) -> int:
        """(worker) Write every branch's own snapshots and :meth:`meta` to ``path``; the count."""
        from sg2loc.io.recording import write_recording

        meta = self.meta()
        snaps = []
        for bm in meta["branches"]:
            b = self.session.timeline.branches[bm["id"]]
            snaps.extend(b.snapshots[len(b.snapshots) - bm["own"]:])
        # which encoder produced each snapshot: a table of encoder_info and one index a snapshot
        table: list[dict] = []
        seen: dict[str, int] = {}
        index = []
        for sn in snaps:
            info = self.session.snapshot_encoder(sn)
            k = json.dumps(info, sort_keys=True)
            if info is not None and k not in seen:
                seen[k] = len(table)
                table.append(info)
            index.append(-1 if info is None else seen[k])
        meta["encoders"], meta["snapshot_encoders"] = table, index
        try:
            write_recording(path, snaps, meta)
        except OSError as e:
            raise SessionError(f"{path}: cannot write the recording ({e.strerror or e})") from None
        return len(snaps)

    def load(self, snaps: list, meta: dict) -> None:
        """Rebuild the branches of a recording (constructor; no filter step is run)."""
        s = self.session
        tl = s.timeline
        if meta.get("kind") != "sg2loc-session":  # `sg2loc localize --record`: one branch
            res = meta.get("result") or {}
            info = encoder_info(res.get("encoder") or UNRECORDED_ENCODER, res.get("encoder_source"))
            for sn in snaps:
                s.snapshot_encoders[sn] = info
            if snaps:
                s.history.extend(snaps)
                s._state = snaps[-1].state
            self._mark_missing(s.encoder_kind, s.encoder_wanted, res.get("encoder_source"))
            return
        table = list(meta.get("encoders") or [])
        index = list(meta.get("snapshot_encoders") or [])
        for i, sn in enumerate(snaps):  # recorded per snapshot (older files: per branch, below)
            if i < len(index) and 0 <= int(index[i]) < len(table):
                s.snapshot_encoders[sn] = table[int(index[i])]
        pos = 0
        by_id: dict[int, Branch] = {}
        main_ctx = tl.context()
        for bm in meta["branches"]:
            bid = int(bm["id"])
            own = snaps[pos: pos + int(bm["own"])]
            pos += int(bm["own"])
            parent = bm.get("parent")
            fi = bm.get("fork_index")
            prefix = [] if parent is None or fi is None else by_id[int(parent)].snapshots[: int(fi) + 1]
            b = Branch(bid, bm["name"], parent, fi, prefix + list(own), note=bm.get("note", ""))
            cfg = make_config(bm.get("preset", DEFAULT_PRESET), bm.get("overrides") or {}, s.seed)
            enc_cfg = make_encoder_config(bm.get("encoder") or {}, cfg.seed)
            segs = [tuple(x) for x in bm.get("segments") or [(s.spec.sequence, s.spec.start, s.spec.length)]]
            window = self.segments_window(segs)
            # the recorded kind (files from before the kind was recorded: the simulated one, then
            # the only kind); a learned encoder not on disk here is reported, never replaced
            kind = bm.get("encoder_kind") or UNRECORDED_ENCODER
            if kind not in s.encoder_kinds():
                raise SessionError(f"the recording's branch {bm.get('name')!r} used the {kind} encoder, which "
                                   f"{s.spec.scene}/{s.spec.sequence} does not have here")
            encoder, ekind = s.encoders.build(kind, cfg, enc_cfg)
            self._mark_missing(ekind, kind, bm.get("encoder_source"))
            recorded = encoder_info(kind, bm.get("encoder_source"))
            for sn in own:
                s.snapshot_encoders.setdefault(sn, recorded)
            loc = Localizer(s.graph, window, encoder, cfg)
            state = b.snapshots[-1].state if b.snapshots else loc.initial_state(s.seed)
            b.saved = {**main_ctx, "config": cfg, "encoder_config": enc_cfg, "encoder": encoder, "loc": loc,
                       "encoder_kind": ekind, "encoder_wanted": kind, "encoder_source": s.encoder_source,
                       "window": window, "state": state, "preset": bm.get("preset", DEFAULT_PRESET),
                       "last_error": None, "segments": segs}
            by_id[bid] = b
        if 0 not in by_id:
            raise SessionError("the recording has no main branch")
        tl.branches = by_id
        tl.next_id = max(by_id) + 1
        # Make branch 0 current from its saved context, then the recorded current one.
        b0 = by_id[0]
        ctx, b0.saved = b0.saved, None
        tl.load_context(ctx, b0)
        cur = int(meta.get("current", 0))
        if cur in by_id:
            tl.swap_to(cur)
        cmp_ = meta.get("compare")
        s.compare_id = int(cmp_) if cmp_ is not None and int(cmp_) in by_id and int(cmp_) != tl.current else None
        s.log = list(meta.get("log") or [])

    def _mark_missing(self, ekind: str | None, wanted: str, source: dict | None) -> None:
        """A replayed branch's learned encoder is not on disk: say so (``encoders.missing``) and
        train it only on request (a replay re-runs nothing by itself)."""
        if ekind is None and wanted == "learned":
            s = self.session
            s.encoders.missing = {"map": s.pairing.map_scene, "recorded_key": (source or {}).get("key"),
                                  "key": s.encoders.learned_key()}

    def segments_window(self, segs) -> QueryWindow:
        """The window of (sequence, start, length) segments joined by teleports."""
        s = self.session
        win = None
        for seq, s0, ln in segs:
            part = make_window(s.root, s.pairing, seq, int(s0), int(ln))
            win = part if win is None else teleported_window(win, len(win) - 1, part)
        return win
