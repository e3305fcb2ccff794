"""Image panels: query RGB and depth, the encoder's predicted patch labels next to the patch
labels ray-cast at the MLE and at GT (instance colours, the same as the 3D instance colours),
the encoder's confidence per patch (the learned encoder's top object probability), and a
legend with the object names."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sg2loc.io.visualize import depth_image

from ..session import predicted_confidence
from .common import hex_color, instance_color, patch_grid_image, resize_width, upscale_nearest

PANEL_WIDTH = 320  #: px; GUI images show at natural size up to the panel width


@dataclass
class ImagePayload:
    query: np.ndarray | None  #: RGB | depth strip, only when the frame changed
    predicted: np.ndarray | None
    mle: np.ndarray | None
    gt: np.ndarray | None
    legend_html: str
    stats: str
    confidence: np.ndarray | None = None  #: the confidence image (None: unchanged)
    show_confidence: bool = False
    predicted_label: str = ""


def blank(width: int = PANEL_WIDTH, aspect: float = 16 / 9) -> np.ndarray:
    return np.full((max(1, int(width / aspect)), width, 3), 235, np.uint8)


def query_strip(frame, width: int = PANEL_WIDTH) -> np.ndarray:
    """Query RGB and its depth (turbo) side by side, ``width`` px wide in all."""
    half = width // 2
    rgb = resize_width(np.asarray(frame.rgb), half)
    d = frame.depth if frame.depth is not None else np.zeros(frame.rgb.shape[:2], np.float32)
    dep = depth_image(d)
    dep = np.ascontiguousarray(cv2.resize(dep, (half, rgb.shape[0]), interpolation=cv2.INTER_NEAREST))
    gap = np.full((rgb.shape[0], width - 2 * half + 2, 3), 255, np.uint8)
    return np.ascontiguousarray(np.hstack([rgb[:, :-1], gap, dep[:, :-1]]))


def match_stats(pred, mle, gt) -> str:
    """How many patches the prediction shares with the MLE and the GT renders."""
    if pred is None:
        return ""
    pred = np.asarray(pred)
    valid = pred > 0
    parts = []
    for name, r in (("MLE", mle), ("GT", gt)):
        if r is not None:
            agree = int(((np.asarray(r) == pred) & valid).sum())
            parts.append(f"{name} {agree}/{int(valid.sum())}")
    return "predicted labels agreeing with the render: " + ", ".join(parts) if parts else ""


def confidence_stats(conf: np.ndarray | None, pred) -> str:
    """"confidence of the predicted patches: mean 0.71, 64 % >= 0.5"."""
    if conf is None or pred is None:
        return ""
    c = np.asarray(conf, np.float32).ravel()[np.asarray(pred).ravel() > 0]
    if c.size == 0:
        return "encoder confidence: no object predicted in this frame"
    return (f"encoder confidence of the {c.size} predicted patches: mean **{float(c.mean()):.2f}**, "
            f"{float((c >= 0.5).mean()):.0%} ≥ 0.5")


def confidence_grid_image(conf: np.ndarray, width: int = PANEL_WIDTH) -> np.ndarray:
    """(rows, cols) probabilities in [0, 1] -> (H, width, 3) uint8, viridis (dark 0, yellow 1)."""
    g = (np.clip(np.asarray(conf, np.float32), 0, 1) * 255).astype(np.uint8)
    small = np.ascontiguousarray(cv2.applyColorMap(g, cv2.COLORMAP_VIRIDIS)[:, :, ::-1])
    big = upscale_nearest(small, width)  # the same size and borders as the label panels
    f = big.shape[1] // g.shape[1]
    if f >= 6:
        big[::f, :] = 255
        big[:, ::f] = 255
    return big


def predicted_title(kind: str) -> str:
    return {"learned": "predicted patch labels (learned encoder)",
            "precomputed": "predicted patch labels (precomputed features)"}.get(
        kind, "predicted patch labels (simulated encoder)")


def legend_html(ids, names: dict[int, str]) -> str:
    items = []
    for i in sorted(int(v) for v in ids):
        if i <= 0:
            continue
        c = hex_color(instance_color(i))
        items.append(f'<span style="display:inline-block;margin:1px 6px 1px 0;white-space:nowrap">'
                     f'<span style="display:inline-block;width:11px;height:11px;background:{c};'
                     f'border:1px solid #555;vertical-align:middle;margin-right:3px"></span>'
                     f'{names.get(i, "?")} #{i}</span>')
    items.append('<span style="display:inline-block;white-space:nowrap"><span style="display:inline-block;'
                 'width:11px;height:11px;background:#000;border:1px solid #555;vertical-align:middle;'
                 'margin-right:3px"></span>none / mixed</span>')
    return '<div style="font-size:12px;line-height:1.5">' + "".join(items) + "</div>"


class ImagesView:
    """Builds its GUI in the current GUI container (the viewer puts it in a docked panel)."""

    def __init__(self, target, names: dict[int, str] | None = None):
        self.target = target
        self.names = names or {}
        g = target.gui
        self.query = g.add_image(blank(aspect=32 / 9), label="query RGB | depth (turbo, 0–6 m)", format="jpeg")
        self.predicted = g.add_image(blank(), label=predicted_title("simulated"), format="png")
        self.confidence = g.add_image(blank(), label="encoder confidence per patch (top object probability: "
                                                     "dark 0 … yellow 1)", format="png", visible=False)
        self.mle = g.add_image(blank(), label="rendered patch labels at the MLE", format="png")
        self.gt = g.add_image(blank(), label="rendered patch labels at GT", format="png")
        self.stats = g.add_markdown("")
        self.legend = g.add_html(legend_html([], {}))
        self._frame_key = None
        self._pred_key = None
        self._conf_key = None
        self._legend_ids: tuple = ()

    def set_names(self, names: dict[int, str]) -> None:
        self.names = dict(names)
        self._legend_ids = ()

    def reset(self) -> None:
        self._frame_key = None
        self._pred_key = None
        self._conf_key = None

    def prepare(self, session, snap) -> ImagePayload:
        win = session.window
        k = int(snap.frame)
        key = (id(win), k)
        query = None
        if key != self._frame_key:
            query = query_strip(win.frames[k], PANEL_WIDTH)
            self._frame_key = key
        pred = mle = gt = None
        pkey = (key, None if snap.predicted_labels is None else snap.predicted_labels.tobytes())
        if snap.predicted_labels is not None and pkey != self._pred_key:
            pred = patch_grid_image(snap.predicted_labels, PANEL_WIDTH)
            self._pred_key = pkey
        if snap.rendered_labels_mle is not None:
            mle = patch_grid_image(snap.rendered_labels_mle, PANEL_WIDTH)
        if snap.rendered_labels_gt is not None:
            gt = patch_grid_image(snap.rendered_labels_gt, PANEL_WIDTH)
        ids = set()
        for a in (snap.predicted_labels, snap.rendered_labels_mle, snap.rendered_labels_gt):
            if a is not None:
                ids.update(int(v) for v in np.unique(a))
        ids_t = tuple(sorted(ids))
        html = legend_html(ids_t, self.names) if ids_t != self._legend_ids else None
        self._legend_ids = ids_t
        conf = predicted_confidence(session, snap)
        conf_img = None
        if conf is not None:
            ckey = (key, conf.tobytes())
            if ckey != self._conf_key:
                conf_img = confidence_grid_image(conf)
                self._conf_key = ckey
        stats = match_stats(snap.predicted_labels, snap.rendered_labels_mle, snap.rendered_labels_gt)
        cstats = confidence_stats(conf, snap.predicted_labels)
        return ImagePayload(query, pred, mle, gt, html, stats + ("  \n" + cstats if cstats else ""),
                            conf_img, conf is not None, predicted_title(getattr(session, "encoder_kind", "")))

    def apply(self, p: ImagePayload) -> None:
        for h, img in ((self.query, p.query), (self.predicted, p.predicted),
                       (self.mle, p.mle), (self.gt, p.gt)):
            if img is not None:
                h.image = img
        if p.confidence is not None:
            self.confidence.image = p.confidence
        if self.confidence.visible != p.show_confidence:
            self.confidence.visible = p.show_confidence
        if p.predicted_label and self.predicted.label != p.predicted_label:
            self.predicted.label = p.predicted_label
        if p.legend_html is not None:
            self.legend.content = p.legend_html
        self.stats.content = p.stats
