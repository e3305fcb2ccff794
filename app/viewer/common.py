"""Small helpers shared by the viewer panels: poses, colour maps, image scaling, legends."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np
import viser.transforms as vtf


GT_COLOR = (30, 170, 60)  #: ground truth: green everywhere (frustum, path, plots)
MLE_COLOR = (40, 100, 235)  #: estimate: blue everywhere
BOX_COLOR = (235, 140, 20)
MODE_BOX_COLOR = (170, 90, 30)  #: the other modes' cubes: BOX_COLOR, darker


def pose_to_viser(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """world_from_cam (4, 4) (OpenCV camera) -> (position (3,), wxyz (4,)) for viser nodes."""
    T = np.asarray(T, np.float64)
    R = T[:3, :3]
    u, _, vt = np.linalg.svd(R)  # re-orthonormalise: SO3.from_matrix expects a rotation
    R = u @ vt
    return T[:3, 3].copy(), np.asarray(vtf.SO3.from_matrix(R).wxyz)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_from_cam (4, 4), OpenCV camera at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def _lut(cmap: int) -> np.ndarray:
    v = np.arange(256, dtype=np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(v, cmap)[:, 0, ::-1].copy()  # (256, 3) RGB


WEIGHT_LUT = _lut(cv2.COLORMAP_PLASMA)
LOG_DECADES = 6.0  #: the log scale spans this many decades below the top weight


def weight_values(weight: np.ndarray, scale: str) -> tuple[np.ndarray, tuple[float, float]]:
    """Weights -> values in [0, 1] for the colour map, and the (low, high) weight range shown.

    "log": log10(w) from max-LOG_DECADES (0) to the top weight (1).
    "rank": rank among the displayed particles, lowest 0, highest 1 (SG2Loc's GIF).
    """
    w = np.asarray(weight, np.float64)
    if len(w) == 0:
        return np.zeros(0), (0.0, 0.0)
    if scale == "rank":
        order = np.argsort(np.argsort(w, kind="stable"), kind="stable")
        v = order / max(len(w) - 1, 1)
        return v, (float(w.min()), float(w.max()))
    top = float(np.log10(max(w.max(), 1e-300)))
    lw = np.log10(np.maximum(w, 1e-300))
    v = np.clip((lw - (top - LOG_DECADES)) / LOG_DECADES, 0.0, 1.0)
    return v, (10 ** (top - LOG_DECADES), 10 ** top)


def colorize(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] (N,) -> (N, 3) uint8 from the weight colour map."""
    idx = np.clip(np.round(np.asarray(values) * 255), 0, 255).astype(np.intp)
    return WEIGHT_LUT[idx]


def colorbar(scale: str, lo: float, hi: float, width: int = 300, height: int = 46,
             numbers: bool = True) -> np.ndarray:
    """A horizontal colour bar legend (H, W, 3) uint8 with end labels: ``lo`` and ``hi`` on the
    log scale, or (``numbers=False``, a bar that never changes within a scale) "light" / "heavy"."""
    img = np.full((height, width, 3), 255, np.uint8)
    bar = np.linspace(0, 1, width - 20)
    img[4:20, 10:width - 10] = colorize(bar)[None]
    if scale == "rank":
        left, right, mid = "lowest", "highest weight", "rank"
    elif not numbers:
        left, right, mid = "light", "heavy", "weight (log)"
    else:
        left, right, mid = f"{lo:.0e}", f"{hi:.0e}", "weight (log)"
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, left, (8, 38), font, 0.42, (40, 40, 40), 1, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(right, font, 0.42, 1)
    cv2.putText(img, right, (width - 8 - tw, 38), font, 0.42, (40, 40, 40), 1, cv2.LINE_AA)
    (mw, _), _ = cv2.getTextSize(mid, font, 0.42, 1)
    cv2.putText(img, mid, ((width - mw) // 2, 38), font, 0.42, (110, 110, 110), 1, cv2.LINE_AA)
    return img


def srgb_to_lab(rgb) -> np.ndarray:
    """sRGB (..., 3) in 0..255 -> CIELAB (..., 3) (D65): distances are ΔE76, about perceptual."""
    c = np.asarray(rgb, float) / 255.0
    c = np.where(c > 0.04045, ((c + 0.055) / 1.055) ** 2.4, c / 12.92)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = c @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def _glasbey(n: int = 64) -> np.ndarray:
    """``n`` colours picked greedily, each the farthest (CIELAB) from those before it and from
    black (no object) and white (the patch borders), from an RGB grid of lightness 30-90
    (as Glasbey et al.'s palettes): neighbours in the list differ as much as possible."""
    v = np.arange(0, 256, 15)
    grid = np.stack(np.meshgrid(v, v, v, indexing="ij"), -1).reshape(-1, 3)
    lab = srgb_to_lab(grid)
    ok = (lab[:, 0] > 30) & (lab[:, 0] < 90)
    grid, lab = grid[ok], lab[ok]
    first = int(np.argmin(np.linalg.norm(lab - srgb_to_lab([230, 25, 75]), axis=1)))
    chosen = [first]
    d = np.linalg.norm(lab - lab[first], axis=1)
    for ref in ([0, 0, 0], [255, 255, 255]):
        d = np.minimum(d, np.linalg.norm(lab - srgb_to_lab(ref), axis=1))
    for _ in range(n - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(lab - lab[k], axis=1))
    return grid[chosen].astype(np.uint8)


PALETTE = _glasbey(64)  #: the instance colours; ids 1..64 get 64 colours >= 23 ΔE apart (1..40: >= 28)


STRUCTURE_COLORS = {"floor": (150, 142, 130), "wall": (178, 176, 170), "ceiling": (205, 204, 200)}
"""Muted greys for the room's structure: the floor fills most label grids and the 3D view, so a
palette colour there (the first is a loud crimson) drowns the objects' colours."""


def instance_color(instance_id: int, label: str | None = None) -> tuple[int, int, int]:
    """The explorer's colour of an object (3D map, label grids, legend): a function of the id
    (and label) alone, so it is the same in every frame; 0 (no object) is black. Structure
    (``label`` floor / wall / ceiling) gets a muted grey (:data:`STRUCTURE_COLORS`; walls a few
    shades apart by id); ids 1..64 of objects get distinct, well-separated colours
    (:data:`PALETTE`); beyond 64 the palette repeats."""
    if instance_id <= 0:
        return (0, 0, 0)
    if label in STRUCTURE_COLORS:
        shade = 0 if label != "wall" else 8 * (int(instance_id) % 3) - 8
        return tuple(int(min(max(c + shade, 0), 255)) for c in STRUCTURE_COLORS[label])
    r, g, b = PALETTE[(int(instance_id) - 1) % len(PALETTE)]
    return int(r), int(g), int(b)


def label_lut(ids: np.ndarray, labels: dict[int, str] | None = None) -> dict[int, tuple[int, int, int]]:
    """Instance id -> colour for the ids in ``ids``; ``labels`` (id -> label) mutes structure."""
    labels = labels or {}
    return {int(i): instance_color(int(i), labels.get(int(i))) for i in np.unique(ids)}


def class_color(semantic_class: int) -> tuple[int, int, int]:
    """A colour per semantic class (a different palette from the instance colours)."""
    h = (semantic_class * 0.381966 + 0.13) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.5, 0.85)
    return int(r * 255), int(g * 255), int(b * 255)


def hex_color(rgb) -> str:
    return "#%02x%02x%02x" % tuple(int(c) for c in rgb[:3])


def upscale_nearest(img: np.ndarray, width: int) -> np.ndarray:
    """Upscale a small image (patch labels) to ``width`` px wide with nearest neighbour."""
    h, w = img.shape[:2]
    f = max(1, int(round(width / max(w, 1))))
    return np.ascontiguousarray(np.repeat(np.repeat(img, f, axis=0), f, axis=1))


def resize_width(img: np.ndarray, width: int, nearest: bool = False) -> np.ndarray:
    h, w = img.shape[:2]
    if w == width:
        return np.ascontiguousarray(img)
    height = max(1, int(round(h * width / w)))
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return np.ascontiguousarray(cv2.resize(img, (width, height), interpolation=interp))


def patch_grid_image(ids: np.ndarray, width: int = 288, names: dict[int, str] | None = None,
                     labels: dict[int, str] | None = None) -> np.ndarray:
    """(rows, cols) instance ids -> upscaled colour image with thin white patch borders; with
    ``names`` (id -> label), each object's region carries its name (:func:`draw_region_names`:
    viser's images have no hover, so the grid names its objects itself); ``labels`` (default
    ``names``) colour structure muted (:func:`instance_color`)."""
    ids = np.asarray(ids)
    rows, cols = ids.shape
    lut = label_lut(ids, labels if labels is not None else names)
    small = np.array([[lut[int(v)] for v in row] for row in ids], np.uint8).reshape(rows, cols, 3)
    big = upscale_nearest(small, width)
    f = big.shape[1] // cols
    if f >= 6:
        big[::f, :] = 255
        big[:, ::f] = 255
    if names:
        draw_region_names(big, ids, names)
    return big


NAME_FONT = cv2.FONT_HERSHEY_SIMPLEX


def region_names(ids: np.ndarray, names: dict[int, str], min_patches: int = 2) -> list[tuple[int, int, int, int]]:
    """Where to write names into a (rows, cols) label grid: for each object's connected region
    of at least ``min_patches`` patches, (id, row, col, width in patches) of the region's widest
    row (the text's line), centred."""
    ids = np.asarray(ids)
    out = []
    for i in np.unique(ids):
        if i <= 0 or int(i) not in names:
            continue
        n, lab, stats, _ = cv2.connectedComponentsWithStats((ids == i).astype(np.uint8), connectivity=4)
        for c in range(1, n):
            if stats[c, cv2.CC_STAT_AREA] < min_patches:
                continue
            m = lab == c
            r = int(np.argmax(m.sum(1)))  # the widest row
            cs = np.flatnonzero(m[r])
            out.append((int(i), r, int(cs.min()), int(cs.max() - cs.min() + 1)))
    return out


def draw_region_names(img: np.ndarray, ids: np.ndarray, names: dict[int, str]) -> None:
    """Write each object's name (cut to fit) into its regions of the upscaled grid ``img`` in
    place: white with a dark outline, readable on every palette colour."""
    rows, cols = np.asarray(ids).shape
    f = img.shape[1] // cols
    if f < 12:  # too small to read
        return
    scale = max(0.3, min(0.5, f / 40))
    (cw, ch), _ = cv2.getTextSize("m", NAME_FONT, scale, 1)
    for i, r, c0, w in region_names(ids, names):
        room = max(1, (w * f - 4) // max(cw, 1))
        text = names[i][:room]
        if len(text) < min(3, len(names[i])):
            continue
        (tw, th), _ = cv2.getTextSize(text, NAME_FONT, scale, 1)
        x = int(c0 * f + (w * f - tw) / 2)
        y = int(r * f + (f + th) / 2)
        cv2.putText(img, text, (x, y), NAME_FONT, scale, (20, 20, 20), 3, cv2.LINE_AA)
        cv2.putText(img, text, (x, y), NAME_FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)


__all__ = ["GT_COLOR", "MLE_COLOR", "BOX_COLOR", "pose_to_viser", "look_at", "weight_values",
           "colorize", "colorbar", "class_color", "hex_color", "upscale_nearest", "resize_width",
           "patch_grid_image", "instance_color", "label_lut", "STRUCTURE_COLORS", "srgb_to_lab", "PALETTE", "draw_region_names", "region_names"]
