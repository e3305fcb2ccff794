"""Image panels: query RGB and depth, the encoder's predicted patch labels next to the patch
labels ray-cast at the MLE and at GT (instance colours, the same as the 3D instance colours),
the encoder's confidence per patch (the learned encoder's top object probability), and a
legend with the object names."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sg2loc.io.visualize import depth_image
from sg2loc.learned.choice import encoder_title

from ..session import encoder_label, predicted_confidence
from ..session.encoders import duration_text
from .common import hex_color, instance_color, label_lut, patch_grid_image, resize_width, upscale_nearest

PANEL_WIDTH = 320  #: px; the inspector's images (GUI images show at natural size up to the panel width)
IMAGE_WIDTH = 304  #: px; the query and label images by default (twice the old 151; the size slider changes it; 360+ squeezes the 3D view at 1280x720)
WIDTH_RANGE = (240, 800)
OVERLAY_ALPHA = 0.45  #: opacity of the predicted labels drawn over the query RGB
AGREE_COLOR = (40, 200, 80)
DISAGREE_COLOR = (230, 40, 40)


@dataclass
class ImagePayload:
    query: np.ndarray | None  #: the query RGB (labels over it, if asked), only when it changed
    depth: np.ndarray | None  #: the query depth (turbo), with the RGB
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


def label_overlay(rgb: np.ndarray, pred: np.ndarray, ref: np.ndarray | None = None,
                  alpha: float = OVERLAY_ALPHA, labels: dict[int, str] | None = None) -> np.ndarray:
    """The query RGB (H, W, 3) uint8 with the predicted patch labels (rows, cols) blended over
    it in instance colours (patches with no prediction left clear); with ``ref`` (the labels
    rendered at the MLE), each predicted patch also gets a border: green where it agrees with
    ``ref``, red where it does not."""
    rgb = np.asarray(rgb, np.uint8)
    H, W = rgb.shape[:2]
    pred = np.asarray(pred)
    rows, cols = pred.shape
    lut = label_lut(pred, labels)  # labels (id -> label): structure muted
    small = np.array([[lut[int(v)] for v in row] for row in pred], np.uint8).reshape(rows, cols, 3)
    big = cv2.resize(small, (W, H), interpolation=cv2.INTER_NEAREST)
    on = cv2.resize((pred > 0).astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
    out = rgb.astype(np.float32)
    out[on] = (1 - alpha) * out[on] + alpha * big[on].astype(np.float32)
    out = out.astype(np.uint8)
    if ref is not None:
        ref = np.asarray(ref)
        t = max(1, min(H // rows, W // cols) // 8)
        for r in range(rows):
            for c in range(cols):
                if pred[r, c] <= 0:
                    continue
                col = AGREE_COLOR if ref[r, c] == pred[r, c] else DISAGREE_COLOR
                y0, y1 = r * H // rows, (r + 1) * H // rows - 1
                x0, x1 = c * W // cols, (c + 1) * W // cols - 1
                cv2.rectangle(out, (x0 + t // 2, y0 + t // 2), (x1 - t // 2, y1 - t // 2), col, t)
    return np.ascontiguousarray(out)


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


def predicted_title(info: dict | str | None) -> str:
    """The predicted-labels panel's title, naming the encoder that produced them (an
    encoder_info, or a kind): "predicted patch labels · learned (from pixels), 2 networks, …",
    "predicted patch labels · oracle (reads the frame's ground-truth labels)"."""
    if isinstance(info, str):
        info = {"kind": info, "title": encoder_title(info)}
    return "predicted patch labels · " + encoder_label(info)


def training_card(tr: dict | None, message: str | None, width: int = PANEL_WIDTH) -> np.ndarray:
    """The image shown in place of the predicted labels while no encoder is ready: the learned
    encoder's training progress (a bar, the percent and the stage's time left) or why it waits."""
    img = np.full((max(1, int(width * 9 / 16)), width, 3), 245, np.uint8)
    h, w = img.shape[:2]
    s = w / 320.0
    font = cv2.FONT_HERSHEY_SIMPLEX

    def text(y, t, scale=0.45, color=(40, 40, 40), thick=1):
        cv2.putText(img, t, (int(10 * s), int(y * s)), font, scale * s, color, max(1, int(round(thick * s))),
                    cv2.LINE_AA)

    if tr is None:
        text(40, "waiting for the learned encoder", 0.5, thick=1)
        words, line, y = (message or "").split(), "", 70
        for wd in words:  # wrap the one-line reason
            if len(line) + len(wd) > 44:
                text(y, line, 0.38)
                line, y = "", y + 18
            line = (line + " " + wd).strip()
        if line:
            text(y, line, 0.38)
        return img
    frac = min(1.0, tr["done"] / tr["total"]) if tr.get("total") else 0.0
    kind, _, member = str(tr.get("stage", "")).partition(" ")
    stage = ("rendering training views" if kind == "render" else "training") + (f" (network {member})" if member else "")
    text(32, "training the learned encoder", 0.55, thick=1)
    text(56, f"map {tr.get('map', '?')}: {stage}", 0.42)
    x0, x1, y0, y1 = int(10 * s), w - int(10 * s), int(70 * s), int(92 * s)
    cv2.rectangle(img, (x0, y0), (x1, y1), (190, 190, 190), -1)
    cv2.rectangle(img, (x0, y0), (x0 + int((x1 - x0) * frac), y1), (40, 100, 235), -1)
    eta = tr.get("eta_s")
    left = "" if eta is None else f" - about {duration_text(eta)} left"
    text(118, f"{tr.get('percent', 100 * frac):.0f}% ({tr.get('done', 0)}/{tr.get('total', 0) or '?'}){left}", 0.5)
    text(146, "steps wait for it; the labels appear here", 0.38, (90, 90, 90))
    text(164, "when it is ready (no oracle meanwhile)", 0.38, (90, 90, 90))
    return img


def training_label(tr: dict | None, message: str | None) -> str:
    """The panel title while it shows :func:`training_card`."""
    if tr is None:
        return "predicted patch labels · " + (message or "waiting for the learned encoder")
    from .controls import training_eta

    return (f"predicted patch labels · learned encoder training: {tr.get('stage')} "
            f"{tr.get('percent', 0):.0f}%{training_eta(tr)}")


def legend_html(ids, names: dict[int, str]) -> str:
    items = []
    for i in sorted(int(v) for v in ids):
        if i <= 0:
            continue
        c = hex_color(instance_color(i, names.get(i)))
        items.append(f'<span style="display:inline-block;margin:1px 6px 1px 0;white-space:nowrap">'
                     f'<span style="display:inline-block;width:11px;height:11px;background:{c};'
                     f'border:1px solid #555;vertical-align:middle;margin-right:3px"></span>'
                     f'{names.get(i, "?")} #{i}</span>')
    items.append('<span style="display:inline-block;white-space:nowrap"><span style="display:inline-block;'
                 'width:11px;height:11px;background:#000;border:1px solid #555;vertical-align:middle;'
                 'margin-right:3px"></span>none / mixed</span>')
    return '<div style="font-size:12px;line-height:1.5">' + "".join(items) + "</div>"


def target_encoder(session) -> dict | str:
    """The encoder a session runs (encoder_info), or the kind it waits for."""
    if session is None:
        return "learned"
    cur = session.current_encoder() if hasattr(session, "current_encoder") else None
    return cur or getattr(session, "encoder_wanted", "learned")


class ImagesView:
    """Builds its GUI in the current GUI container (the viewer puts it in a docked panel)."""

    def __init__(self, target, names: dict[int, str] | None = None, on_resize=None, session=None):
        self.target = target
        self.names = names or {}
        self.width = IMAGE_WIDTH
        self.enabled = True  #: False on the explorer page, which draws the images itself (nothing sent)
        self._on_resize = on_resize  #: called with the new width (the viewer widens its panel, redraws)
        g = target.gui
        self.size = g.add_slider("image width (px)", WIDTH_RANGE[0], WIDTH_RANGE[1], 40, IMAGE_WIDTH,
                                 hint="The query and label images fill this width (the panel follows)")
        self.overlay = g.add_checkbox("predicted labels over the query RGB", initial_value=False,
                                      hint="The encoder's patch labels blended over the query image")
        self.agreement = g.add_checkbox("agreement mask (vs the MLE render)", initial_value=False,
                                        hint="A border per predicted patch: green where it names the object the "
                                             "MLE's render sees there, red where not")
        self.show_names = g.add_checkbox("object names in the label grids", initial_value=True,
                                         hint="Each object's patches carry its name (viser images have no hover)")
        # Hidden until their first content: a placeholder replaced at once made viser's client
        # revoke its blob URL before the <img> had loaded it ("net::ERR_FILE_NOT_FOUND" at open).
        self.query = g.add_image(blank(self.width), label="query RGB", format="jpeg", visible=False)
        self.depth = g.add_image(blank(self.width), label="query depth (turbo, 0–6 m)", format="jpeg",
                                 visible=False)
        # titled from the first screen by the encoder the session runs (or waits for)
        self.predicted = g.add_image(blank(), label=predicted_title(target_encoder(session)), format="png",
                                     visible=False)
        self.confidence = g.add_image(blank(), label="encoder confidence per patch (top object probability: "
                                                     "dark 0 … yellow 1)", format="png", visible=False)
        self.mle = g.add_image(blank(), label="rendered patch labels at the MLE", format="png", visible=False)
        self.gt = g.add_image(blank(), label="rendered patch labels at GT", format="png", visible=False)
        self.stats = g.add_markdown("")
        self.legend = g.add_html(legend_html([], {}))
        self._frame_key = None
        self._pred_key = None
        self._conf_key = None
        self._mle_key = self._gt_key = None  #: what the MLE / GT label grids show now
        self._legend_ids: tuple = ()
        self.size.on_update(lambda ev: self.set_width(int(self.size.value)))
        self.overlay.on_update(lambda ev: self._options_changed())
        self.agreement.on_update(lambda ev: self._options_changed())
        self.show_names.on_update(lambda ev: self._options_changed())

    def set_width(self, width: int) -> None:
        self.width = int(np.clip(width, *WIDTH_RANGE))
        self.reset()
        if self._on_resize is not None:
            self._on_resize(self.width)

    def _options_changed(self) -> None:
        self._frame_key = None
        self._pred_key = None
        self._mle_key = self._gt_key = None
        if self._on_resize is not None:
            self._on_resize(self.width)

    def set_names(self, names: dict[int, str]) -> None:
        self.names = dict(names)
        self._legend_ids = ()
        self._mle_key = self._gt_key = None

    def reset(self) -> None:
        self._frame_key = None
        self._pred_key = None
        self._conf_key = None
        self._mle_key = self._gt_key = None

    def prepare(self, session, snap, estimate: bool | None = None) -> ImagePayload:
        if estimate is None:  # no estimate before the first update (or after a global re-init)
            estimate = snap.phase != "init"
        win = session.window
        k = int(snap.frame)
        key = (id(win), k)
        W = self.width
        query = depth = None
        pl = snap.predicted_labels
        over = bool(self.overlay.value) and pl is not None
        agree = bool(self.agreement.value) and pl is not None and snap.rendered_labels_mle is not None \
            and estimate
        qkey = (key, W, over, agree, None if not (over or agree) else (pl.tobytes(), None if not agree else
                                                                       snap.rendered_labels_mle.tobytes()))
        if qkey != self._frame_key:
            fr = win.frames[k]
            query = resize_width(np.asarray(fr.rgb), W)
            if over or agree:
                base = query if over else query.copy()
                query = label_overlay(base, pl, snap.rendered_labels_mle if agree else None,
                                      alpha=OVERLAY_ALPHA if over else 0.0, labels=self.names)
            d = fr.depth if fr.depth is not None else np.zeros(fr.rgb.shape[:2], np.float32)
            depth = np.ascontiguousarray(cv2.resize(depth_image(d), (W, query.shape[0]),
                                                    interpolation=cv2.INTER_NEAREST))
            self._frame_key = qkey
        pred = mle = gt = None
        nm = self.names if self.show_names.value else None
        pkey = (key, W, nm is not None, None if pl is None else pl.tobytes())
        if pl is not None and pkey != self._pred_key:
            pred = patch_grid_image(pl, W, nm, self.names)
            self._pred_key = pkey
        # Each grid is sent only when it changed: a re-sent image costs the browser a decode, and
        # viser's client revokes the old blob URL at once, which a busy page then fails to load
        # ("net::ERR_FILE_NOT_FOUND" in the console).
        mle_ids = None if not estimate else snap.rendered_labels_mle
        mkey = (W, nm is not None, "init" if not estimate else
                None if mle_ids is None else (mle_ids.shape, mle_ids.tobytes()))
        if mkey != self._mle_key and (not estimate or mle_ids is not None):
            mle = blank(W) if not estimate else patch_grid_image(mle_ids, W, nm, self.names)
            self._mle_key = mkey
        gt_ids = snap.rendered_labels_gt
        gkey = (W, nm is not None, None if gt_ids is None else (gt_ids.shape, gt_ids.tobytes()))
        if gt_ids is not None and gkey != self._gt_key:
            gt = patch_grid_image(gt_ids, W, nm, self.names)
            self._gt_key = gkey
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
            ckey = (key, W, conf.tobytes())
            if ckey != self._conf_key:
                conf_img = confidence_grid_image(conf, W)
                self._conf_key = ckey
        stats = match_stats(snap.predicted_labels, snap.rendered_labels_mle, snap.rendered_labels_gt)
        info = session.snapshot_encoder(snap) if hasattr(session, "snapshot_encoder") else None
        cstats = confidence_stats(conf, snap.predicted_labels)
        return ImagePayload(query, depth, pred, mle, gt, html, stats + ("  \n" + cstats if cstats else ""),
                            conf_img, conf is not None,
                            predicted_title(info or target_encoder(session)))

    def disable(self) -> None:
        """The explorer page draws the images (app/page.py): none are sent to viser's panel, so
        viser's client never revokes a blob an <img> still loads, and a step costs fewer bytes."""
        self.enabled = False
        for h in (self.size, self.overlay, self.agreement, self.show_names, self.query, self.depth, self.predicted,
                  self.confidence, self.mle, self.gt, self.stats, self.legend):
            h.visible = False

    def show_query(self, frame) -> None:
        """The query RGB and depth of ``frame`` before any snapshot exists (the session waits for
        its encoder), so the first screen shows what is being localised."""
        if not self.enabled:
            return
        rgb = resize_width(np.asarray(frame.rgb), self.width)
        d = frame.depth if frame.depth is not None else np.zeros(frame.rgb.shape[:2], np.float32)
        dep = np.ascontiguousarray(cv2.resize(depth_image(d), (self.width, rgb.shape[0]),
                                              interpolation=cv2.INTER_NEAREST))
        for h, img in ((self.query, rgb), (self.depth, dep)):
            h.image = img
            if not h.visible:
                h.visible = True
        self._frame_key = None

    def show_training(self, tr: dict | None, message: str | None) -> None:
        """No encoder yet: the training progress (or why it waits) in place of the predicted
        labels; the next snapshot's labels replace it (their key is forgotten here)."""
        if not self.enabled:
            return
        self.predicted.image = training_card(tr, message, self.width)
        self.predicted.label = training_label(tr, message)
        if not self.predicted.visible:
            self.predicted.visible = True
        self._pred_key = None

    def apply(self, p: ImagePayload) -> None:
        for h, img in ((self.query, p.query), (self.depth, p.depth), (self.predicted, p.predicted),
                       (self.mle, p.mle), (self.gt, p.gt)):
            if img is not None:
                h.image = img
                if not h.visible:
                    h.visible = True
        if p.confidence is not None:
            self.confidence.image = p.confidence
        if self.confidence.visible != p.show_confidence:
            self.confidence.visible = p.show_confidence
        if p.predicted_label and self.predicted.label != p.predicted_label:
            self.predicted.label = p.predicted_label
        if p.legend_html is not None:
            self.legend.content = p.legend_html
        self.stats.content = p.stats
