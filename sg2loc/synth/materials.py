"""Materials and procedural solid textures for the detailed (query-rendering) model.

Texture detail is evaluated per pixel at the ray hit point, in the part's own frame, so it is far finer
than the mesh (wood grain, weave, tile grout, plank seams) and moves with the object when a rescan moves
it. The coarse map never sees it: its colours are one flat mean albedo per object.

All albedos are linear RGB in [0, 1].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .noise import fbm, hash01, value_noise


@dataclass(frozen=True)
class Material:
    name: str
    specular: float = 0.0      # Blinn-Phong strength: a view-dependent cue the flat map cannot reproduce
    shininess: float = 10.0
    emissive: float = 0.0      # > 0: radiance = albedo * emissive, lights ignored (window glass, lit shades)
    depth_dropout: float = 0.0  # probability that a ToF/structured-light sensor returns no depth here


MATERIALS: tuple[Material, ...] = (
    Material("paint", 0.02, 8.0),
    Material("wood", 0.06, 15.0),
    Material("parquet", 0.12, 25.0),
    Material("tile", 0.22, 60.0),
    Material("stone", 0.18, 40.0),
    Material("fabric"),
    Material("rug"),
    Material("metal", 0.35, 30.0, depth_dropout=0.03),
    Material("chrome", 0.7, 90.0, depth_dropout=0.3),
    Material("plastic", 0.12, 20.0),
    Material("ceramic", 0.3, 60.0),
    Material("leaf", 0.05, 12.0),
    Material("soil"),
    Material("screen", 0.55, 120.0, depth_dropout=0.85),
    Material("glass", emissive=2.2, depth_dropout=0.97),
    Material("lampshade", emissive=0.0),
    Material("lampshade_lit", emissive=2.5),
    Material("picture", 0.05, 30.0),
    Material("whiteboard", 0.35, 60.0),
    Material("book", 0.04, 15.0),
    Material("cardboard"),
    Material("paper"),
)
MATERIAL_INDEX: dict[str, int] = {m.name: i for i, m in enumerate(MATERIALS)}

# Named linear albedos. The map stores the object's mean albedo, so names double as attribute values.
COLORS: dict[str, tuple[float, float, float]] = {
    "white_paint": (0.72, 0.71, 0.67),
    "warm_white": (0.74, 0.68, 0.58),
    "sage": (0.36, 0.42, 0.33),
    "light_grey": (0.50, 0.50, 0.50),
    "ceiling_white": (0.80, 0.80, 0.78),
    "oak": (0.42, 0.26, 0.12),
    "walnut": (0.17, 0.09, 0.05),
    "birch": (0.60, 0.46, 0.29),
    "pine": (0.55, 0.36, 0.16),
    "white_laminate": (0.70, 0.70, 0.68),
    "black": (0.025, 0.025, 0.028),
    "anthracite": (0.06, 0.065, 0.07),
    "steel": (0.50, 0.51, 0.53),
    "chrome": (0.62, 0.63, 0.65),
    "grey_fabric": (0.20, 0.20, 0.21),
    "blue_fabric": (0.05, 0.10, 0.26),
    "beige_fabric": (0.50, 0.41, 0.30),
    "green_fabric": (0.09, 0.20, 0.10),
    "mustard_fabric": (0.55, 0.36, 0.05),
    "red_fabric": (0.40, 0.05, 0.04),
    "sheet_white": (0.78, 0.78, 0.76),
    "terracotta": (0.45, 0.17, 0.08),
    "leaf_green": (0.07, 0.20, 0.04),
    "soil": (0.08, 0.05, 0.03),
    "granite": (0.16, 0.16, 0.17),
    "tile_white": (0.74, 0.74, 0.72),
    "tile_blue": (0.12, 0.26, 0.40),
    "cream": (0.70, 0.62, 0.46),
    "paper": (0.80, 0.79, 0.75),
    "cardboard": (0.45, 0.30, 0.16),
    "glass": (1.0, 1.0, 1.0),
    "shade": (0.85, 0.78, 0.62),
    "whiteboard": (0.85, 0.86, 0.86),
    "rug_red": (0.35, 0.07, 0.06),
    "rug_blue": (0.08, 0.12, 0.25),
    "rug_grey": (0.30, 0.29, 0.27),
    "dark_red_plastic": (0.25, 0.03, 0.03),
    "yellow_plastic": (0.65, 0.50, 0.05),
}


def _wood(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    # grain runs along local axis 0 (the part's longest extent)
    s = np.asarray(seed, np.int64)
    warp = fbm(p * np.float32([0.4, 6.0, 6.0]), 1.0, 3, s)
    t = (p[:, 1] * 0.8 + p[:, 2] * 0.6) * 30.0 + 5.0 * warp + 0.37 * s
    rings = (0.5 + 0.5 * np.sin(2 * np.pi * t)) ** 3
    fibre = value_noise(p * np.float32([3.0, 260.0, 260.0]), 1.0, s + 3)
    f = 0.78 + 0.24 * (1.0 - rings) + 0.10 * (fibre - 0.5) + 0.10 * (warp - 0.5)
    return base * f[:, None]


def _parquet(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    pw, pl = 0.16, 1.25
    row = np.floor(p[:, 1] / pw)
    off = hash01(row, 0, 0, s) * pl
    xx = p[:, 0] + off
    col = np.floor(xx / pl)
    plank = hash01(row, col, 1, s)
    fy = p[:, 1] / pw - row
    fx = xx / pl - col
    d = np.minimum(np.minimum(fy, 1 - fy) * pw, np.minimum(fx, 1 - fx) * pl)
    seam = 1.0 - 0.55 * np.exp(-((d / 0.0022) ** 2))
    warp = fbm(p * np.float32([0.5, 9.0, 9.0]), 1.0, 3, s + 11)
    t = p[:, 1] * 48.0 + 5.0 * warp + plank * 13.0
    rings = (0.5 + 0.5 * np.sin(2 * np.pi * t)) ** 2
    f = (0.74 + 0.40 * plank) * (0.86 + 0.16 * (1 - rings)) * seam
    tint = np.stack([1.0 + 0.05 * (plank - 0.5), np.ones_like(plank), 1.0 - 0.08 * (plank - 0.5)], 1)
    return base * f[:, None] * tint


def _tile(p: np.ndarray, base: np.ndarray, seed: np.ndarray, size: float = 0.30) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    i = np.floor(p[:, 0] / size)
    j = np.floor(p[:, 1] / size)
    jit = hash01(i, j, 5, s)
    fu = p[:, 0] / size - i
    fv = p[:, 1] / size - j
    d = np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv)) * size
    g = np.exp(-((d / 0.0025) ** 2))[:, None]
    speck = 0.97 + 0.06 * value_noise(p, 90.0, s + 2)
    tile = base * ((0.93 + 0.10 * jit) * speck)[:, None]
    grout = np.float32([0.42, 0.41, 0.38])
    return tile * (1 - g) + grout * g


def _stone(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    n = fbm(p, 14.0, 4, s)
    flecks = (hash01(*np.floor(p * 260.0).astype(np.int64).T, s) > 0.93).astype(np.float32)
    f = 0.75 + 0.5 * n + 0.9 * flecks
    return base * f[:, None]


def _fabric(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    n = fbm(p, 16.0, 3, s)
    heather = hash01(*np.floor(p * 240.0).astype(np.int64).T, s + 1)
    f = (0.84 + 0.30 * n) * (0.93 + 0.14 * heather)
    return base * f[:, None]


def _rug(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    u = p[:, 0] * 2.2
    v = p[:, 1] * 2.2
    d = np.abs(u - np.floor(u) - 0.5) + np.abs(v - np.floor(v) - 0.5)
    band = ((d > 0.30) & (d < 0.40)).astype(np.float32)
    dots = (d < 0.08).astype(np.float32)
    second = np.float32([0.62, 0.52, 0.34])
    out = base * (1 - band[:, None]) + second * band[:, None]
    out = out * (1 - dots[:, None]) + (second * 0.5) * dots[:, None]
    return _fabric(p, out, seed + 17)


def _metal(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    brushed = value_noise(p * np.float32([4.0, 500.0, 500.0]), 1.0, s)
    smudge = fbm(p, 6.0, 2, s + 5)
    return base * (0.90 + 0.12 * brushed + 0.10 * (smudge - 0.5))[:, None]


def _plastic(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    return base * (0.96 + 0.07 * value_noise(p, 35.0, s))[:, None]


def _leaf(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    n = fbm(p, 24.0, 3, s)
    vein = value_noise(p, 90.0, s + 1)
    f = 0.45 + 1.1 * n
    out = base * f[:, None] + np.float32([0.05, 0.06, -0.01]) * (vein - 0.5)[:, None]
    return np.clip(out, 0.0, 1.0)


def _screen(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    return base * (0.8 + 0.4 * fbm(p, 3.0, 2, s))[:, None]


def _glass(p: np.ndarray, pw: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    # outdoor view: sky gradient, clouds and a tree line; in world coordinates so panes agree
    s = np.asarray(seed, np.int64)
    t = np.clip((pw[:, 2] - 0.9) / 1.3, 0.0, 1.0)[:, None]
    horizon = np.float32([0.85, 0.90, 0.95])
    sky = np.float32([0.45, 0.62, 0.95])
    out = horizon * (1 - t) + sky * t
    cloud = np.clip((fbm(pw * np.float32([1.0, 1.0, 2.5]), 1.6, 4, s) - 0.55) * 4.0, 0, 1)[:, None]
    out = out * (1 - cloud) + np.float32([0.95, 0.95, 0.95]) * cloud
    tree_top = 1.05 + 0.35 * fbm(pw * np.float32([1, 1, 0]), 2.5, 3, s + 3)
    tree = (pw[:, 2] < tree_top).astype(np.float32)[:, None]
    leaves = np.float32([0.10, 0.20, 0.06]) * (0.6 + 0.8 * fbm(pw, 14.0, 3, s + 4))[:, None]
    return out * (1 - tree) + leaves * tree


def _lampshade(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    return base * (0.95 + 0.1 * value_noise(p, 60.0, np.asarray(seed, np.int64)))[:, None]


def _picture(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    # an abstract painting; palette and composition depend on the part seed (one picture each)
    out = np.empty_like(base)
    for s in np.unique(seed):
        m = seed == s
        pal = np.stack([np.array([hash01(k, c, 9, int(s)) for c in range(3)], np.float32) * 0.75 + 0.04
                        for k in range(4)])
        q = p[m]
        a = fbm(q, 3.0 + 3.0 * float(hash01(1, 1, 1, int(s))), 3, int(s))
        b = fbm(q, 9.0, 2, int(s) + 1)
        k = np.clip((a * 4.0).astype(np.int64), 0, 3)
        col = pal[k]
        col = col * (0.85 + 0.3 * b)[:, None]
        out[m] = col
    return out


def _whiteboard(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    ink = value_noise(p * np.float32([9.0, 40.0, 1.0]), 1.0, s)
    rows = np.sin(p[:, 1] * 2 * np.pi * 6.0) > 0.2
    m = ((ink > 0.68) & rows).astype(np.float32)[:, None]
    return base * (1 - m) + np.float32([0.03, 0.06, 0.25]) * m


def _book(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    # base already carries a per-book colour; add cover texture and a lighter title band
    s = np.asarray(seed, np.int64)
    c = (hash01(s, 1, 2, 7) - 0.5) * 0.14 + 0.02          # title band position differs per book
    band = (np.abs(p[:, 0] - c) < 0.012 + 0.01 * hash01(s, 3, 4, 7)).astype(np.float32)[:, None]
    out = base * (0.9 + 0.15 * value_noise(p, 120.0, s))[:, None]
    return out * (1 - band) + np.float32([0.7, 0.65, 0.5]) * band


def _cardboard(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    f = 0.85 + 0.25 * fbm(p, 25.0, 3, s)
    tape = (np.abs(p[:, 1]) < 0.025).astype(np.float32)[:, None]
    out = base * f[:, None]
    return out * (1 - tape) + np.float32([0.55, 0.45, 0.30]) * tape


def _paint(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    m = 0.93 + 0.10 * fbm(p, 1.3, 3, s)
    fine = 0.985 + 0.03 * value_noise(p, 140.0, s + 1)
    return base * (m * fine)[:, None]


def _soil(p: np.ndarray, base: np.ndarray, seed: np.ndarray) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    return base * (0.6 + 0.8 * fbm(p, 60.0, 2, s))[:, None]


_PATTERNS = {
    "paint": _paint, "wood": _wood, "parquet": _parquet, "tile": _tile, "stone": _stone,
    "fabric": _fabric, "rug": _rug, "metal": _metal, "chrome": _metal, "plastic": _plastic,
    "ceramic": _plastic, "leaf": _leaf, "soil": _soil, "screen": _screen,
    "lampshade": _lampshade, "lampshade_lit": _lampshade, "picture": _picture,
    "whiteboard": _whiteboard, "book": _book, "cardboard": _cardboard, "paper": _plastic,
}


def albedo(material: str, p_local: np.ndarray, p_world: np.ndarray, base: np.ndarray,
           seed: np.ndarray) -> np.ndarray:
    """Textured linear albedo, (M, 3) float32.

    p_local: (M, 3) hit points in the part's texture frame (axis 0 = longest extent, axis 2 = thinnest);
    p_world: (M, 3) hit points in the world; base: (M, 3) interpolated base albedo; seed: (M,) int part
    seeds (texture phase and per-object variation).
    """
    p_local = np.asarray(p_local, np.float32)
    base = np.asarray(base, np.float32)
    if material == "glass":
        out = _glass(p_local, np.asarray(p_world, np.float32), base, seed)
    else:
        out = _PATTERNS[material](p_local, base, seed)
    return np.clip(out, 0.0, 1.0).astype(np.float32)
