"""Timeline, rewind and branches.

- A slider over every snapshot of the current branch: scrubbing redraws particles, cameras,
  panels and the plots' cursor line from the stored snapshot (nothing is recomputed; the
  filter's state is untouched). **Live** follows the newest snapshot again.
- **Re-run from here**: a new branch that continues from the shown snapshot's state (change
  parameters, then step); the old branch stays, and the branch picker switches between them.
- **Compare with branch**: show another branch next to the current one (A/B).
"""

from __future__ import annotations

import threading
import time

import viser

SCRUB_SETTLE_S = 0.15  #: a drag is drawn once its values pause this long (only the newest value)
SCRUB_MAX_WAIT_S = 1.0  #: a long drag that never pauses still draws its newest value this often
SCRUB_POLL_S = 0.02


class TimelineView:
    def __init__(self, viewer):
        self.viewer = viewer
        self._sync = threading.local()
        g = viewer.target.gui
        with g.add_folder("Timeline", expand_by_default=True):
            self.slider = g.add_slider("snapshot", 0, 1, 1, 0, hint="Scrub through the stored snapshots (no recompute)")
            self.btn_prev = g.add_button("◀ back", icon=viser.Icon.PLAYER_TRACK_PREV)
            self.btn_next = g.add_button("forward ▶", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.btn_live = g.add_button("Live", icon=viser.Icon.PLAYER_SKIP_FORWARD, color="green",
                                         hint="Follow the newest snapshot")
            self.md = g.add_markdown("live")
            self.pending_md = g.add_markdown("")
            self.btn_fork = g.add_button("Re-run from here", icon=viser.Icon.GIT_BRANCH, color="orange",
                                         hint="A new branch continues from the shown snapshot's state; change "
                                              "parameters, then step. The old branch is kept.")
            self.branch = g.add_dropdown("branch", options=("main",), initial_value="main",
                                         hint="Switch between the runs made by 'Re-run from here' (fork 1, 2, …)")
            self.other = g.add_dropdown("compare with", options=(NO_OTHER,), initial_value=NO_OTHER,
                                        hint="The branch 'Compare with branch' shows next to the current one "
                                             "(the current one is run A, this one run B)")
            self.btn_compare = g.add_button("Compare with branch", icon=viser.Icon.ARROWS_SPLIT,
                                            hint="Show the branch picked here next to the current one (run A / run B)")
        self._labels: dict[str, int] = {"main": 0}
        self._other_labels: dict[str, int] = {}
        self.pending: dict = {}  #: parameter changes made while rewound (for the next re-run)
        self._scrub_lock = threading.Lock()
        self._want: int | None = None  #: the newest scrubbed index not drawn yet
        self._want_t = 0.0  #: when it arrived (perf_counter)
        self._drawing = False
        self.draws = 0  #: scrub draws made (a drag over many values draws O(1) times)
        self.slider.on_update(self._guard(lambda ev: self.scrub(int(self.slider.value))))
        self.btn_prev.on_click(lambda ev: self._nudge(-1))
        self.btn_next.on_click(lambda ev: self._nudge(+1))
        self.btn_live.on_click(lambda ev: self._live())
        self.btn_fork.on_click(lambda ev: self._fork())
        self.branch.on_update(self._guard(lambda ev: self._switch()))
        self.btn_compare.on_click(lambda ev: self._compare())

    def _guard(self, fn):
        def cb(ev):
            if getattr(self._sync, "on", False):
                return
            fn(ev)
        return cb

    def scrub(self, index: int) -> None:
        """Show snapshot ``index`` soon. A drag sends every value it passes, and each draw sends
        the browser ~0.3 MB (images, plots) that a slow client takes seconds to apply, so draws
        during a drag pile up there (16-31 s in the tour): a value only replaces the pending
        newest one, which is drawn once the values pause for :data:`SCRUB_SETTLE_S` (or the
        drag has gone on for :data:`SCRUB_MAX_WAIT_S`); values arriving during a draw are
        drawn once after it, never as a backlog."""
        with self._scrub_lock:
            self._want, self._want_t = int(index), time.perf_counter()
            if self._drawing:
                return
            self._drawing = True
        threading.Thread(target=self._draw_latest, daemon=True, name="sg2loc-scrub").start()

    def _next_settled(self) -> int | None:
        """Wait until the pending value has settled; take it (None: nothing pending)."""
        t0 = time.perf_counter()
        while True:
            with self._scrub_lock:
                if self._want is None:
                    self._drawing = False
                    return None
                now = time.perf_counter()
                if now - self._want_t >= SCRUB_SETTLE_S or now - t0 >= SCRUB_MAX_WAIT_S:
                    want, self._want = self._want, None
                    return want
            time.sleep(SCRUB_POLL_S)

    def _draw_latest(self) -> None:
        while (want := self._next_settled()) is not None:
            try:
                self.viewer.show_index(want)
            finally:
                self.draws += 1

    def dragging(self) -> bool:
        """A scrubbed value waits to be drawn (the user is still moving the slider)."""
        return self._want is not None

    def _live(self) -> None:
        self.viewer.show_index(None)
        self.apply_pending_live()

    def _nudge(self, d: int) -> None:
        v = self.viewer
        n = v.session.n_snapshots
        cur = v.cursor if v.cursor is not None else n - 1
        v.show_index(max(0, min(n - 1, cur + d)))

    # ---- parameter changes made while rewound ---------------------------------------------
    def hold(self, preset: str | None = None, overrides: dict | None = None, encoder: dict | None = None) -> None:
        """Keep a parameter change made while rewound for the next "Re-run from here" (the
        current branch keeps its parameters, so its stored run stays what it was)."""
        if preset is not None:
            self.pending = {"preset": preset, "overrides": {}, "encoder": {}}
        self.pending.setdefault("overrides", {}).update(overrides or {})
        self.pending.setdefault("encoder", {}).update(encoder or {})
        self._show_pending()

    def _show_pending(self) -> None:
        p = self.pending
        items = ([f"preset {p['preset']}"] if p.get("preset") else []) + [
            f"{k} {_fmt(v)}" for k, v in {**p.get("overrides", {}),
                                          **{f"encoder.{k}": v for k, v in p.get("encoder", {}).items()}}.items()]
        self.pending_md.content = ("" if not items else
                                   "<small>**for the re-run:** " + ", ".join(items) + " (press **Re-run from "
                                   "here**; **Live** applies them to this branch instead)</small>")

    def take_pending(self) -> dict:
        p, self.pending = self.pending, {}
        self._show_pending()
        return p

    def apply_pending_live(self) -> None:
        """Back to live with held changes: they apply to the current branch, as live edits do."""
        p = self.take_pending()
        if p.get("preset") or p.get("overrides") or p.get("encoder"):
            v = self.viewer
            v.controls._call(v.session.configure, preset=p.get("preset"), overrides=p.get("overrides") or None,
                             encoder=p.get("encoder") or None, source="viewer")

    def _fork(self) -> None:
        v = self.viewer
        idx = v.cursor if v.cursor is not None else v.session.n_snapshots - 1
        p = self.take_pending()
        v.controls._call(v.session.fork, idx, preset=p.get("preset"), overrides=p.get("overrides") or None,
                         encoder=p.get("encoder") or None, source="viewer")

    def _selected(self) -> int | None:
        return self._labels.get(self.branch.value)

    def _switch(self) -> None:
        bid = self._selected()
        if bid is not None and bid != self.viewer.session.branch_id:
            self.viewer.controls._call(self.viewer.session.switch_branch, bid)

    def _compare(self) -> None:
        v = self.viewer
        bid = self._other_labels.get(self.other.value)
        if bid is None or bid == v.session.branch_id:
            v.notify("Compare", "pick another branch than the current one under 'compare with' first")
            return
        v.controls._call(v.session.compare, bid)

    def sync(self, index: int, n: int, live: bool) -> None:
        """Slider range/value and the branch picker from the session (no callbacks fire)."""
        s = self.viewer.session
        self._sync.on = True
        try:
            hi = max(n - 1, 1)
            if self.slider.max != hi:
                self.slider.max = hi
            if self.slider.value != index and not self.dragging():
                self.slider.value = index  # not mid-drag: that would pull the handle back
            self.md.content = (f"snapshot **{index}** of {n - 1} · branch **{s.branch.name}** · "
                               + ("live" if live else "**rewound** (the filter goes on from the newest; "
                                  "**Re-run from here** continues from this one)"))
            items = s.branch_list()
            labels = {picker_label(b, s.compare_id is not None): b["id"] for b in items}
            if labels != self._labels:
                self._labels = labels
                self.branch.options = tuple(labels)
            cur = next((lbl for lbl, bid in labels.items() if bid == s.branch_id), None)
            if cur is not None and self.branch.value != cur:
                self.branch.value = cur
            # "compare with" lists only the other branches (an entry of a branch gone, or of the
            # current one, would be stale), with their run B / compare marks as the branch picker
            others = {lbl: bid for lbl, bid in labels.items() if bid != s.branch_id}
            if others != self._other_labels:
                self._other_labels = others
                self.other.options = tuple(others) or (NO_OTHER,)
                self.other.value = next(iter(reversed(others)), NO_OTHER)
        finally:
            self._sync.on = False


NO_OTHER = "(no other branch yet)"


def picker_label(b: dict, comparing: bool) -> str:
    """A branch picker entry: the branch's label (``Branch.label``: "main", "fork 2 (from frame 3 ·
    snapshot 8 of main: …)"), marked "· run A" / "· run B" while an A/B compare shows it."""
    mark = " · run B" if b.get("compare") else (" · run A" if comparing and b.get("current") else "")
    return b["label"] + mark


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ",".join(_fmt(x) for x in v)
    return str(v)
