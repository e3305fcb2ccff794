"""Live plots (viser's bundled uPlot): position and rotation error, ESS and particle count,
weight entropy, per step; rounds are marked by alternating shading with sharp edges at the
round boundaries."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser.uplot as up

from .common import GT_COLOR, MLE_COLOR

SHADE = "rgba(120, 120, 120, 0.13)"


def _css(rgb) -> str:
    return "rgb(%d, %d, %d)" % tuple(rgb)


@dataclass
class PlotPayload:
    errors: tuple
    particles: tuple
    entropy: tuple
    has_b: bool = False  #: the error columns carry run B's (A/B compare)
    cursor: float | None = None  #: the timeline's plot x while rewound (named in the titles, not a series)
    seek_x: tuple = ()  #: plot x of each scored frame (the "seek to frame" input's range)
    seek_index: tuple = ()  #: ... and the snapshot index it comes from


SAMPLED_PHASES = ("update", "refine", "done")  #: one sample per scored frame (+ the final pose)


def series_from_history(snaps) -> dict[str, np.ndarray]:
    """One sample per scored frame: x counts the frames scored so far, over all rounds (the
    update snapshots; a refine / done snapshot adds the final pose half a frame later), so ESS
    is read once per frame (not at each phase: no saw-tooth) and nothing is plotted before the
    first update (no estimate yet). ``index``: the snapshot each sample comes from. At each
    round change two extra samples at x = b - 0.5 (values interpolated) carry the shading's
    step, so the data lines are unchanged."""
    xs, pos, rot, ess, n, ent, shade, index = [], [], [], [], [], [], [], []
    prev = None
    last_pe = last_re = 0.0
    k = 0
    for i, s in enumerate(snaps):
        if s.phase not in SAMPLED_PHASES:
            continue
        if s.phase == "update":
            k += 1
            x = float(k)
        else:
            x = k + 0.5
        pe = s.pos_error if s.pos_error is not None else last_pe
        re = s.rot_error if s.rot_error is not None else last_re
        last_pe, last_re = pe, re
        cur = (x, float(pe), float(re), float(s.ess), float(s.n_particles), float(s.entropy))
        r = int(s.round) + (1 if s.phase in ("refine", "done") else 0)
        if prev is not None and r != prev[1]:
            mid = [(a + b) / 2 for a, b in zip(prev[0], cur)]
            mid[0] = x - 0.5 if s.phase == "update" else (prev[0][0] + x) / 2
            for par in (prev[1] % 2, r % 2):
                xs.append(mid[0]); pos.append(mid[1]); rot.append(mid[2])
                ess.append(mid[3]); n.append(mid[4]); ent.append(mid[5]); shade.append(float(par))
                index.append(float(i))
        xs.append(cur[0]); pos.append(cur[1]); rot.append(cur[2])
        ess.append(cur[3]); n.append(cur[4]); ent.append(cur[5]); shade.append(float(r % 2))
        index.append(float(i))
        prev = (cur, r)
    f = lambda a: np.asarray(a, np.float64)  # noqa: E731
    return {"x": f(xs), "pos": f(pos), "rot": f(rot), "ess": f(ess), "n": f(n), "entropy": f(ent),
            "shade": f(shade), "index": f(index)}


def cursor_x(d: dict, snapshot_index: int | None) -> float | None:
    """The plot x of timeline snapshot ``snapshot_index``: its frame's sample (the last
    sample at or before it; 0 before the first update)."""
    if snapshot_index is None:
        return None
    ok = np.flatnonzero(d["index"] <= snapshot_index)
    return float(d["x"][ok[-1]]) if len(ok) else 0.0


def compare_series(xs: np.ndarray, snaps_b) -> np.ndarray:
    """Run B's position error at A's frame positions ``xs`` (B's series interpolated; NaN past
    B's last scored frame)."""
    b = series_from_history(snaps_b or [])
    out = np.full(len(xs), np.nan)
    if len(b["x"]) == 0:
        return out
    ok = np.asarray(xs) <= b["x"][-1]
    out[ok] = np.interp(np.asarray(xs)[ok], b["x"], b["pos"])
    return out


B_COLOR = "rgb(240, 140, 20)"  #: A/B compare: run B (orange; A is blue)


def compare_errors(xs: np.ndarray, snaps_b) -> np.ndarray:
    """Run B's position error at A's sample positions (NaN where B has no value yet)."""
    vals = np.full(len(xs), np.nan)
    last = np.nan
    per = []
    for s in snaps_b:
        last = s.pos_error if s.pos_error is not None else last
        per.append(np.nan if last is None else float(last))
    if not per:
        return vals
    idx = np.clip(np.floor(np.asarray(xs) + 0.5).astype(int), 0, None)
    ok = idx < len(per)
    vals[ok] = np.asarray(per)[idx[ok]]
    return vals


def _shade_series() -> up.Series:
    return up.Series(label="rounds 2, 4… (shaded)", scale="shade", stroke="rgba(0,0,0,0)", fill=SHADE, width=0,
                     points=up.Series_Points(show=False))


NOT_A_RUN = ("frame", "timeline", "rounds 2, 4… (shaded)")  #: series that belong to neither run


def run_labels(series: tuple, has_b: bool) -> tuple:
    """In an A/B compare every data series says whose it is: "run A ESS", "run B position error
    (m)" (the words of the compare panel and the branch pickers; branches are "main", "fork k")."""
    if not has_b:
        return series
    return tuple(x if x["label"] in NOT_A_RUN or x["label"].startswith("run ") else {**x, "label": "run A " + x["label"]}
                 for x in series)


TITLES = {"errors": "pose error", "particles": "particle count and effective sample size (per frame)",
          "entropy": "weight entropy"}
PADDING = (10, 18, 0, 6)  #: px (top, right, bottom, left) around each plot: the last x tick label and the
#: top y tick label are drawn half outside the plot area, and were clipped at uPlot's default padding


def plot_title(name: str, cursor: float | None) -> str:
    """The plot's title; while the timeline is rewound it names the shown frame (viser 1.1.1's
    uPlot takes no JS hooks, so the position is said here rather than drawn as a series, whose
    hover would read "timeline: -1")."""
    t = TITLES[name]
    return t if cursor is None else f"{t} · timeline at frame {cursor:g}"


class PlotsView:
    def __init__(self, target, on_seek=None):
        g = target.gui
        z = np.zeros(1)
        shade_scale = up.Scale(auto=False, range=(0.0, 1.0))
        x_axis = up.Axis(label="frames scored (all rounds)", size=44, labelSize=16,
                         incrs=(1, 2, 5, 10, 20, 50, 100, 200, 500, 1000))  # whole frames: no "1.5" ticks
        self._shown_series: dict[str, tuple] = {}
        self.errors = g.add_uplot(
            data=(z, z, z, z, z),
            series=(up.Series(label="frame"),
                    up.Series(label="position error (m)", scale="m", stroke=_css(MLE_COLOR), width=2,
                              points=up.Series_Points(show=False)),
                    up.Series(label="rotation error (°)", scale="deg", stroke="rgb(220, 60, 60)", width=1.5,
                              points=up.Series_Points(show=False)),
                    _shade_series(),
                    up.Series(label="run B position error (m)", scale="m", stroke=B_COLOR, width=2, dash=(6, 3),
                              points=up.Series_Points(show=False))),
            scales={"x": up.Scale(time=False, auto=True), "m": up.Scale(auto=True),
                    "deg": up.Scale(auto=True), "shade": shade_scale},
            axes=(x_axis, up.Axis(scale="m", label="m", size=48, labelSize=16),
                  up.Axis(scale="deg", side=1, label="°", size=44, labelSize=16, grid=up.Axis_Grid(show=False)),
                  up.Axis(scale="shade", show=False)),
            title=TITLES["errors"], aspect=3.0, padding=PADDING)
        self.particles = g.add_uplot(
            data=(z, z, z, z),
            series=(up.Series(label="frame"),
                    up.Series(label="particles", scale="n", stroke="rgb(90, 90, 90)", width=2,
                              points=up.Series_Points(show=False)),
                    up.Series(label="ESS", scale="n", stroke=_css(GT_COLOR), width=2,
                              points=up.Series_Points(show=False)),
                    _shade_series()),
            scales={"x": up.Scale(time=False, auto=True), "n": up.Scale(auto=True),
                    "shade": shade_scale},
            axes=(x_axis, up.Axis(scale="n", size=52), up.Axis(scale="shade", show=False)),
            title=TITLES["particles"], aspect=3.0, padding=PADDING)
        self.entropy = g.add_uplot(
            data=(z, z, z),
            series=(up.Series(label="frame"),
                    up.Series(label="weight entropy (nats)", scale="h", stroke="rgb(160, 60, 200)", width=2,
                              points=up.Series_Points(show=False)),
                    _shade_series()),
            scales={"x": up.Scale(time=False, auto=True), "h": up.Scale(auto=True),
                    "shade": shade_scale},
            axes=(x_axis, up.Axis(scale="h", size=48), up.Axis(scale="shade", show=False)),
            title=TITLES["entropy"], aspect=3.6, padding=PADDING)
        # Click-to-seek substitute: viser 1.1.1's uPlot sends no clicks back to Python.
        self.seek = g.add_number("seek to frame (plot x)", 0, min=0, step=1,
                                 hint="Show the timeline at this scored frame (the plots' x); 0: the start")
        self._seek_index: dict[int, int] = {}
        self._on_seek = on_seek
        self._syncing = False
        self.seek.on_update(lambda ev: self._seek_changed())

        # The full series lists; a plot shows B's series only in an A/B compare (else its hover
        # would read "NaN").
        self._all = {name: tuple(getattr(self, name).series) for name in ("errors", "particles", "entropy")}
        self._shown_series = dict(self._all)
        self._titles = {name: TITLES[name] for name in TITLES}

    def _seek_changed(self) -> None:
        if self._syncing or self._on_seek is None:
            return
        k = int(self.seek.value)
        if k <= 0:
            self._on_seek(0)
            return
        ks = sorted(self._seek_index)
        if not ks:
            return
        k = min(ks, key=lambda x: abs(x - k))  # the nearest scored frame
        self._on_seek(self._seek_index[k])

    def prepare(self, snaps, cursor: int | None = None, compare=None) -> PlotPayload:
        """``cursor``: the timeline's snapshot index (a vertical line at its frame);
        ``compare``: run B's snapshots (its position error drawn dashed next to A's)."""
        d = series_from_history(snaps)
        if len(d["x"]) == 0:  # before the first update: nothing to plot yet
            z = np.zeros(1)
            return PlotPayload((z, z, z, z), (z, z, z, z), (z, z, z), cursor=None if cursor is None else 0.0)
        c = cursor_x(d, cursor)
        errs = [d["x"], d["pos"], d["rot"], d["shade"]]
        if compare is not None:
            errs.append(compare_series(d["x"], compare))
        whole = d["x"] == np.round(d["x"])  # the update samples (not the round-change steps or refine)
        return PlotPayload(tuple(errs), (d["x"], d["n"], d["ess"], d["shade"]),
                           (d["x"], d["entropy"], d["shade"]), compare is not None, c,
                           tuple(int(x) for x in d["x"][whole]), tuple(int(i) for i in d["index"][whole]))

    def _series_for(self, name: str, n_cols: int, has_b: bool) -> tuple:
        return run_labels(self._pick(name, n_cols, has_b), has_b)

    def _pick(self, name: str, n_cols: int, has_b: bool) -> tuple:
        return self._all[name][:n_cols]  # (x, ..., shade[, run B])

    def apply(self, p: PlotPayload) -> None:
        for name, data in (("errors", p.errors), ("particles", p.particles), ("entropy", p.entropy)):
            h = getattr(self, name)
            ser = self._series_for(name, len(data), p.has_b)
            if self._shown_series.get(name) != ser:
                h.series = ser
                self._shown_series[name] = ser
            h.data = data
            title = plot_title(name, p.cursor)
            if self._titles[name] != title:
                h.title = title
                self._titles[name] = title
        self._seek_index = dict(zip(p.seek_x, p.seek_index))
        want = int(np.floor(p.cursor)) if p.cursor is not None else (max(p.seek_x) if p.seek_x else 0)
        if int(self.seek.value) != want:  # the input shows where the timeline is
            self._syncing = True
            try:
                self.seek.value = want
            finally:
                self._syncing = False
