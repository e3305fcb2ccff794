"""Particles: one point cloud coloured by weight (log or rank scale) with a colour-bar legend,
optional heading ticks for the top particles, and an honest "showing N of M"."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sg2loc.core.geometry import pose_from_state

from .common import colorbar, colorize, weight_values

SCALES = ("log", "rank")
TICKS = 60  #: heading ticks drawn for the top particles
TICK_LEN = 0.28  #: m
COLLAPSED_RADIUS = 0.3  #: m: particles this close to the heaviest one count as one blob
COLLAPSED_SHARE = 0.5  #: ... and when at least this share of the shown ones are, the blob gets a count


def collapsed_count(xyz: np.ndarray, total: int) -> tuple[np.ndarray, str] | None:
    """(label position, text) when the cloud has collapsed into a blob around its heaviest
    particle (which draws as a ~40 px dot: its count is not readable from the dots), else None."""
    if len(xyz) < 2:
        return None
    d = np.linalg.norm(xyz[:, :2] - xyz[0, :2], axis=1)
    near = int((d <= COLLAPSED_RADIUS).sum())
    if near < COLLAPSED_SHARE * len(xyz):
        return None
    share = near / len(xyz)
    n = int(round(share * total))
    return (np.asarray(xyz[0], float) + np.array([0.0, 0.0, 0.45]),
            f"{n} of {total} particles within {COLLAPSED_RADIUS * 100:.0f} cm")


@dataclass
class ParticlePayload:
    points: np.ndarray
    colors: np.ndarray
    ticks: np.ndarray | None
    tick_colors: np.ndarray | None
    legend: np.ndarray | None
    legend_key: tuple
    shown: int
    total: int
    cap: int
    weight_range: str = ""  #: "weights 5e-09 … 5e-03" (the colour bar's ends)
    blob: tuple | None = None  #: (position, text) of a collapsed cloud's count label


class ParticlesView:
    def __init__(self, target, point_size: float = 0.06):
        self.target = target
        self.scale = "log"
        self.show_ticks = True
        self.cloud = target.scene.add_point_cloud(
            "/particles", points=np.zeros((1, 3), np.float32), colors=np.zeros((1, 3), np.uint8),
            point_size=point_size, point_shape="circle", precision="float32", visible=False)
        self.ticks = target.scene.add_line_segments(
            "/particle_ticks", np.zeros((1, 2, 3), np.float32), (0, 0, 0), thickness=0.012, visible=False)
        self.count_md = target.gui.add_markdown("particles: –")
        self.legend = target.gui.add_image(colorbar("log", 1e-6, 1.0, numbers=False), label=None, format="png",
                                           visible=False)  # shown with its first draw (see ImagesView)
        self.blob = target.scene.add_label("/particles_count", "", position=(0.0, 0.0, 0.0),
                                           font_screen_scale=0.9, anchor="bottom-center", visible=False)
        self._legend_key: tuple = ()
        self._last = None  # (snapshot, tilt) to recolour without a new step

    def prepare(self, snap, tilt: np.ndarray | None) -> ParticlePayload:
        self._last = (snap, tilt)
        xyz = np.asarray(snap.xyz, np.float32)
        w = np.asarray(snap.weight, np.float64)
        vals, (lo, hi) = weight_values(w, self.scale)
        colors = colorize(vals)
        ticks = tcols = None
        if self.show_ticks and len(xyz) and tilt is not None:
            k = min(TICKS, len(xyz))
            T = pose_from_state(xyz[:k].astype(np.float64), np.asarray(snap.yaw[:k], np.float64), tilt)
            fwd = T[:, :3, 2].copy()
            fwd[:, 2] = 0.0
            n = np.linalg.norm(fwd, axis=1, keepdims=True)
            fwd = np.where(n > 1e-6, fwd / np.maximum(n, 1e-9), 0.0)
            ticks = np.stack([xyz[:k], xyz[:k] + TICK_LEN * fwd.astype(np.float32)], 1).astype(np.float32)
            tcols = np.repeat(colors[:k, None, :], 2, axis=1)
        # The bar's image changes only with the scale; its numbers go in the count line: a new
        # image every step made viser's client revoke the one still loading (console errors).
        key = (self.scale,)
        legend = colorbar(self.scale, lo, hi, numbers=False) if key != self._legend_key else None
        rng = f"weights {lo:.0e} … {hi:.0e}" if self.scale == "log" else "weights by rank"
        return ParticlePayload(xyz, colors, ticks, tcols, legend, key, len(xyz), int(snap.n_particles),
                               int(len(xyz)), rng, collapsed_count(xyz, int(snap.n_particles)))

    def apply(self, p: ParticlePayload) -> None:
        if p.shown:
            self.cloud.points = p.points
            self.cloud.colors = p.colors
            self.cloud.visible = True
        else:
            self.cloud.visible = False
        if p.blob is not None and p.shown:
            self.blob.position = tuple(float(v) for v in p.blob[0])
            self.blob.text = p.blob[1]
            self.blob.visible = True
        elif self.blob.visible:
            self.blob.visible = False
        if p.ticks is not None and len(p.ticks):
            self.ticks.points = p.ticks
            self.ticks.colors = p.tick_colors
            self.ticks.visible = True
        else:
            self.ticks.visible = False
        if p.legend is not None:
            self.legend.image = p.legend
            self._legend_key = p.legend_key
            if not self.legend.visible:
                self.legend.visible = True
        # Always two lines (the second blank when all are shown): a wrapping note would move
        # the Run buttons below by a line whenever the count crosses the display cap.
        note = f"<small>the {p.shown} heaviest (display cap)</small>" if p.shown < p.total else "&nbsp;"
        self.count_md.content = (f"particles: showing **{p.shown}** of **{p.total}** · "
                                 f"<small>{p.weight_range}</small>  \n{note}")

    def redraw(self) -> None:
        """Recolour the last snapshot (after a scale or tick toggle)."""
        if self._last is None:
            return
        p = self.prepare(*self._last)
        with self.target.atomic():
            self.apply(p)

    def set_scale(self, scale: str) -> None:
        if scale not in SCALES:
            raise ValueError(f"unknown weight scale {scale!r}")
        self.scale = scale
        self.redraw()

    def set_ticks(self, on: bool) -> None:
        self.show_ticks = bool(on)
        self.redraw()

    def set_point_size(self, size: float) -> None:
        self.cloud.point_size = float(size)
