"""Procedural furniture builders.

Each builder is a pure function `build(**params) -> list[Part]` in the object frame: metres, z up,
origin at the centre of the footprint on the floor (or on the wall for wall-mounted items), front
facing +y, back at -y (against the wall). Builders are deterministic in their parameters, so twins
(office desks, the symmetric room) are exact copies and rescans rebuild the same object.
"""
from __future__ import annotations

import numpy as np

from .primitives import Part, box, cylinder, ellipsoid, folded_sheet, revolve, rz, translate


# ---------------------------------------------------------------- sleeping / seating

def bed(w=1.6, l=2.05, frame="oak", sheet="sheet_white", duvet="blue_fabric", pillow="sheet_white",
        headboard="oak", **_) -> list[Part]:
    """Double bed, headboard at -y. Footprint (w + 0.1) x (l + 0.06)."""
    y0 = -l / 2
    parts = [
        box((w + 0.06, l + 0.04, 0.22), (0, 0, 0.19), "wood", frame, round_r=0.01),
        box((w, l, 0.22), (0, 0.0, 0.41), "fabric", sheet, round_r=0.06),
        box((w + 0.05, l * 0.66, 0.07), (0, l * 0.17, 0.54), "fabric", duvet, round_r=0.035),
        box((w + 0.1, 0.06, 0.75), (0, y0 - 0.03, 0.375 + 0.3 / 2 + 0.15), "wood", headboard, round_r=0.015),
    ]
    for sx in (-1, 1):
        parts.append(ellipsoid((w / 4.6, 0.19, 0.07), (sx * w / 4.3, y0 + 0.3, 0.58), "fabric", pillow,
                               bumps=0.12, seed=5 + sx))
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(cylinder(0.03, 0.08, (sx * (w / 2 - 0.05), sy * (l / 2 - 0.05), 0.04), "wood", frame,
                                  sections=12))
    return parts


def sofa(w=2.0, d=0.9, n_seats=3, fabric="grey_fabric", legs="walnut", **_) -> list[Part]:
    """Sofa with seat and back cushions, back at -y."""
    arm = 0.16
    inner = w - 2 * arm
    cw = inner / n_seats
    parts = [
        box((w, d, 0.2), (0, 0, 0.2), "fabric", fabric, round_r=0.03),
        box((w, 0.16, 0.55), (0, -d / 2 + 0.08, 0.575), "fabric", fabric, round_r=0.04),
    ]
    for sx in (-1, 1):
        parts.append(box((arm, d, 0.55), (sx * (w / 2 - arm / 2), 0, 0.375), "fabric", fabric, round_r=0.06))
    for i in range(n_seats):
        x = -inner / 2 + cw * (i + 0.5)
        parts.append(box((cw - 0.01, d - 0.22, 0.15), (x, 0.1, 0.375), "fabric", fabric, round_r=0.05))
        parts.append(box((cw - 0.02, 0.2, 0.42), (x, -d / 2 + 0.25, 0.66), "fabric", fabric, round_r=0.07))
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(cylinder(0.025, 0.1, (sx * (w / 2 - 0.08), sy * (d / 2 - 0.08), 0.05), "wood", legs,
                                  sections=12))
    return parts


def armchair(fabric="mustard_fabric", legs="walnut", **_) -> list[Part]:
    return sofa(w=0.9, d=0.85, n_seats=1, fabric=fabric, legs=legs)


def chair(seat="oak", frame="oak", cushion=None, seat_h=0.46, **_) -> list[Part]:
    """Dining chair, backrest at -y."""
    sw, sd = 0.44, 0.42
    parts = [box((sw, sd, 0.035), (0, 0, seat_h - 0.0175), "wood", seat, round_r=0.008)]
    if cushion:
        parts.append(box((sw - 0.04, sd - 0.04, 0.04), (0, 0.0, seat_h + 0.02), "fabric", cushion, round_r=0.018))
    for sx in (-1, 1):
        for sy in (-1, 1):
            h = seat_h - 0.035
            parts.append(cylinder(0.016, h, (sx * (sw / 2 - 0.03), sy * (sd / 2 - 0.03), h / 2), "wood", frame,
                                  sections=10))
        parts.append(box((0.03, 0.03, 0.48), (sx * (sw / 2 - 0.03), -sd / 2 + 0.03, seat_h + 0.24), "wood", frame))
    parts.append(box((sw - 0.04, 0.02, 0.2), (0, -sd / 2 + 0.03, seat_h + 0.36), "wood", seat, round_r=0.008))
    parts.append(box((sw - 0.06, 0.02, 0.05), (0, -sd / 2 + 0.03, seat_h + 0.14), "wood", frame))
    return parts


def office_chair(fabric="anthracite", frame="black", **_) -> list[Part]:
    """Swivel chair: five-star base, gas column, seat, back, armrests; back at -y."""
    parts = []
    for k in range(5):
        a = 2 * np.pi * k / 5 + np.pi / 2
        leg = box((0.31, 0.045, 0.035), (0, 0, 0), "plastic", frame)
        T = translate((0, 0, 0.075)) @ rz(a) @ translate((0.155, 0, 0))
        parts.append(leg.transformed(T))
        c = np.array([np.cos(a), np.sin(a)]) * 0.3
        parts.append(ellipsoid((0.025, 0.025, 0.025), (c[0], c[1], 0.027), "plastic", "black", subdivisions=1))
    parts.append(cylinder(0.028, 0.36, (0, 0, 0.27), "chrome", "chrome", sections=12))
    parts.append(box((0.5, 0.48, 0.09), (0, 0.02, 0.48), "fabric", fabric, round_r=0.035))
    parts.append(box((0.46, 0.07, 0.5), (0, -0.26, 0.86), "fabric", fabric, round_r=0.03))
    parts.append(box((0.06, 0.04, 0.3), (0, -0.25, 0.58), "plastic", frame))
    for sx in (-1, 1):
        parts.append(box((0.05, 0.26, 0.035), (sx * 0.27, 0.0, 0.69), "plastic", frame, round_r=0.012))
        parts.append(box((0.03, 0.03, 0.18), (sx * 0.27, -0.05, 0.6), "plastic", frame))
    return parts


# ---------------------------------------------------------------- tables / surfaces

def table(w=1.2, d=0.8, h=0.75, top="oak", legs="oak", leg_style="round", **_) -> list[Part]:
    parts = [box((w, d, 0.035), (0, 0, h - 0.0175), "wood", top, round_r=0.008)]
    inset = 0.06
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (w / 2 - inset), sy * (d / 2 - inset)
            if leg_style == "round":
                parts.append(cylinder(0.022, h - 0.035, (x, y, (h - 0.035) / 2), "wood", legs, sections=12))
            else:
                parts.append(box((0.045, 0.045, h - 0.035), (x, y, (h - 0.035) / 2), "metal", legs))
    # apron: a real table has one; it also makes the underside cast a proper shadow
    parts.append(box((w - 2 * inset, 0.02, 0.08), (0, d / 2 - inset, h - 0.075), "wood", top))
    parts.append(box((w - 2 * inset, 0.02, 0.08), (0, -d / 2 + inset, h - 0.075), "wood", top))
    return parts


def coffee_table(w=1.0, d=0.55, h=0.42, top="walnut", **_) -> list[Part]:
    parts = table(w, d, h, top=top, legs=top, leg_style="round")
    parts.append(box((w - 0.14, d - 0.14, 0.02), (0, 0, 0.12), "wood", top))
    return parts


def desk(w=1.4, d=0.7, h=0.75, top="white_laminate", legs="steel", drawers="white_laminate",
         with_drawers=True, **_) -> list[Part]:
    """Desk, user side +y, wall side -y."""
    parts = [box((w, d, 0.03), (0, 0, h - 0.015), "plastic", top, round_r=0.006)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(box((0.04, 0.04, h - 0.03), (sx * (w / 2 - 0.04), sy * (d / 2 - 0.04), (h - 0.03) / 2),
                             "metal", legs))
    parts.append(box((w - 0.1, 0.015, 0.3), (0, -d / 2 + 0.06, h - 0.2), "metal", legs))
    if with_drawers:
        dw = 0.4
        x = w / 2 - 0.08 - dw / 2
        parts.append(box((dw, d - 0.15, 0.55), (x, 0.0, 0.3), "plastic", drawers))
        for k in range(3):
            z = 0.1 + k * 0.18
            parts.append(box((dw - 0.02, 0.012, 0.16), (x, (d - 0.15) / 2 + 0.006, z + 0.08), "plastic", drawers))
            parts.append(box((0.1, 0.02, 0.015), (x, (d - 0.15) / 2 + 0.02, z + 0.14), "chrome", "chrome"))
    return parts


def counter(w=2.0, d=0.62, h=0.92, body="white_laminate", top="granite", splash="tile_white", **_) -> list[Part]:
    """Kitchenette: base cabinets, stone worktop, sink, hob and a tiled splashback; wall at -y."""
    parts = [
        box((w, d - 0.05, h - 0.1), (0, -0.025, 0.1 + (h - 0.14) / 2), "plastic", body),
        box((w - 0.02, d - 0.12, 0.1), (0, -0.07, 0.05), "plastic", "anthracite"),
        box((w + 0.02, d + 0.02, 0.04), (0, 0, h - 0.02), "stone", top, round_r=0.006),
        box((w, 0.012, 0.6), (0, -d / 2 + 0.006, h + 0.3), "tile", splash),
    ]
    n = max(2, int(round(w / 0.5)))
    dw = w / n
    for k in range(n):
        x = -w / 2 + dw * (k + 0.5)
        parts.append(box((dw - 0.006, 0.018, h - 0.16), (x, (d - 0.05) / 2 - 0.016, 0.1 + (h - 0.16) / 2),
                         "plastic", body))
        parts.append(box((0.012, 0.025, 0.14), (x + (dw / 2 - 0.05) * (1 if k % 2 else -1), d / 2 - 0.01, h - 0.2),
                         "chrome", "chrome"))
    sx = -w / 4
    parts.append(box((0.5, 0.4, 0.006), (sx, 0.0, h + 0.003), "chrome", "steel"))
    parts.append(cylinder(0.014, 0.25, (sx, -d / 2 + 0.08, h + 0.125), "chrome", "chrome", sections=10))
    parts.append(box((0.025, 0.18, 0.025), (sx, -d / 2 + 0.16, h + 0.24), "chrome", "chrome"))
    hx = w / 4
    parts.append(box((0.56, 0.48, 0.006), (hx, 0.0, h + 0.003), "screen", "black"))
    return parts


def upper_cabinet(w=2.0, d=0.35, h=0.7, body="white_laminate", **_) -> list[Part]:
    """Wall cabinet; origin at its bottom centre (place with z = mounting height)."""
    parts = [box((w, d - 0.02, h), (0, -0.01, h / 2), "plastic", body)]
    n = max(2, int(round(w / 0.5)))
    dw = w / n
    for k in range(n):
        x = -w / 2 + dw * (k + 0.5)
        parts.append(box((dw - 0.006, 0.018, h - 0.006), (x, d / 2 - 0.011, h / 2), "plastic", body))
        parts.append(box((0.012, 0.025, 0.12), (x + (dw / 2 - 0.05) * (1 if k % 2 else -1), d / 2 + 0.008, 0.1),
                         "chrome", "chrome"))
    return parts


# ---------------------------------------------------------------- storage

def bookshelf(w=1.0, d=0.32, h=1.8, n_shelves=5, wood="birch", back="white_laminate", **_) -> list[Part]:
    t = 0.022
    parts = [
        box((t, d, h), (-w / 2 + t / 2, 0, h / 2), "wood", wood),
        box((t, d, h), (w / 2 - t / 2, 0, h / 2), "wood", wood),
        box((w, 0.008, h), (0, -d / 2 + 0.004, h / 2), "plastic", back),
    ]
    for z in shelf_levels(h, n_shelves):
        parts.append(box((w - 2 * t, d - 0.01, t), (0, 0.005, z - t / 2), "wood", wood))
    parts.append(box((w, d, t), (0, 0, h - t / 2), "wood", wood))
    parts.append(box((w - 2 * t, 0.02, 0.06), (0, d / 2 - 0.01, 0.03), "wood", wood))
    return parts


def shelf_levels(h: float, n_shelves: int) -> list[float]:
    """Top-surface heights of the boards of a bookshelf (bottom board first)."""
    return [float(z) for z in np.linspace(0.08, h - 0.02, n_shelves + 1)[:-1]]


def cabinet(w=0.8, d=0.45, h=0.9, body="white_laminate", n_doors=2, handle="chrome", **_) -> list[Part]:
    parts = [box((w, d - 0.02, h - 0.06), (0, -0.01, 0.06 + (h - 0.06) / 2), "plastic", body),
             box((w - 0.04, d - 0.08, 0.06), (0, -0.03, 0.03), "plastic", "anthracite")]
    dw = w / n_doors
    for k in range(n_doors):
        x = -w / 2 + dw * (k + 0.5)
        parts.append(box((dw - 0.006, 0.018, h - 0.07), (x, d / 2 - 0.011, 0.065 + (h - 0.07) / 2), "plastic", body))
        sx = (dw / 2 - 0.05) * (1 if k % 2 == 0 else -1) if n_doors > 1 else dw / 2 - 0.05
        parts.append(box((0.012, 0.025, 0.12), (x - sx, d / 2 + 0.008, h * 0.75), handle, handle))
    return parts


def wardrobe(w=1.2, d=0.6, h=2.1, body="walnut", handle="chrome", **_) -> list[Part]:
    parts = [box((w, d - 0.02, h - 0.08), (0, -0.01, 0.08 + (h - 0.08) / 2), "wood", body),
             box((w - 0.04, d - 0.08, 0.08), (0, -0.03, 0.04), "plastic", "anthracite")]
    for k, sx in enumerate((-1, 1)):
        parts.append(box((w / 2 - 0.006, 0.02, h - 0.09), (sx * w / 4, d / 2 - 0.012, 0.085 + (h - 0.09) / 2),
                         "wood", body))
        parts.append(box((0.016, 0.03, 0.4), (sx * 0.05, d / 2 + 0.01, 1.05), "chrome", handle))
    return parts


def nightstand(w=0.45, d=0.4, h=0.55, body="oak", **_) -> list[Part]:
    parts = [box((w, d - 0.02, h), (0, -0.01, h / 2), "wood", body, round_r=0.006)]
    for k in range(2):
        z = 0.05 + k * (h - 0.07) / 2
        hh = (h - 0.09) / 2
        parts.append(box((w - 0.03, 0.015, hh), (0, d / 2 - 0.012, z + hh / 2), "wood", body))
        parts.append(cylinder(0.012, 0.025, (0, d / 2 + 0.006, z + hh / 2), "chrome", "chrome", axis="y",
                              sections=10))
    return parts


def tv_stand(w=1.4, d=0.4, h=0.45, body="walnut", **_) -> list[Part]:
    parts = [box((w, d, 0.03), (0, 0, h - 0.015), "wood", body),
             box((w, d, 0.03), (0, 0, 0.08), "wood", body),
             box((w, 0.01, h - 0.1), (0, -d / 2 + 0.005, 0.065 + (h - 0.1) / 2), "wood", body)]
    for sx in (-1, 0, 1):
        parts.append(box((0.03, d, h - 0.095), (sx * (w / 2 - 0.015), 0, 0.065 + (h - 0.095) / 2), "wood", body))
    for sx in (-1, 1):
        parts.append(box((w / 2 - 0.04, 0.015, h - 0.12), (sx * w / 4, d / 2 - 0.008, 0.095 + (h - 0.12) / 2),
                         "wood", body))
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(cylinder(0.02, 0.065, (sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), 0.0325), "metal", "black"))
    return parts


def fridge(w=0.7, d=0.68, h=1.85, body="white_laminate", **_) -> list[Part]:
    split = 0.62
    parts = [box((w, d - 0.04, h), (0, -0.02, h / 2), "metal", body, round_r=0.02),
             box((w - 0.01, 0.035, split - 0.02), (0, d / 2 - 0.04, 0.01 + (split - 0.02) / 2), "metal", body,
                 round_r=0.01),
             box((w - 0.01, 0.035, h - split - 0.02), (0, d / 2 - 0.04, split + 0.01 + (h - split - 0.02) / 2), "metal",
                 body, round_r=0.01)]
    parts.append(box((0.025, 0.04, 0.35), (-w / 2 + 0.06, d / 2 + 0.0, split + 0.25), "chrome", "chrome"))
    parts.append(box((0.025, 0.04, 0.25), (-w / 2 + 0.06, d / 2 + 0.0, split - 0.2), "chrome", "chrome"))
    return parts


# ---------------------------------------------------------------- lights, plants, appliances

def floor_lamp(h=1.6, shade="shade", metal="black", lit=True, **_) -> list[Part]:
    parts = [cylinder(0.15, 0.03, (0, 0, 0.015), "metal", metal, sections=24),
             cylinder(0.012, h - 0.3, (0, 0, 0.03 + (h - 0.3) / 2), "metal", metal, sections=10)]
    parts.append(revolve([(0.23, 0), (0.14, 0.32)], (0, 0, h - 0.32), "lampshade_lit" if lit else "lampshade", shade,
                         sections=28))
    return parts


def desk_lamp(metal="black", shade="black", lit=False, **_) -> list[Part]:
    parts = [cylinder(0.08, 0.02, (0, 0, 0.01), "metal", metal, sections=20)]
    arm = box((0.02, 0.02, 0.38), (0, 0, 0), "metal", metal)
    parts.append(arm.transformed(translate((0, -0.04, 0.2)) @ np.array(
        [[1, 0, 0, 0], [0, np.cos(0.3), -np.sin(0.3), 0], [0, np.sin(0.3), np.cos(0.3), 0], [0, 0, 0, 1]])))
    parts.append(revolve([(0.09, 0.0), (0.03, 0.12)], (0, 0.05, 0.3), "lampshade_lit" if lit else "metal", shade,
                         sections=20))
    return parts


def ceiling_lamp(ceiling_h=2.7, drop=0.45, shade="shade", lit=True, **_) -> list[Part]:
    """Pendant lamp; origin on the floor below it (place with z = 0)."""
    zc = ceiling_h
    parts = [cylinder(0.06, 0.03, (0, 0, zc - 0.015), "plastic", "white_laminate", sections=16),
             cylinder(0.004, drop - 0.2, (0, 0, zc - 0.03 - (drop - 0.2) / 2), "plastic", "black", sections=6,
                      coarse=False)]
    parts.append(revolve([(0.24, 0.0), (0.16, 0.12), (0.05, 0.18)], (0, 0, zc - drop), "lampshade_lit" if lit else
                         "lampshade", shade, sections=32))
    return parts


def plant(pot="terracotta", leaves="leaf_green", size=1.0, seed=0, **_) -> list[Part]:
    """Potted plant: revolved pot, soil, bumpy foliage blobs (seeded)."""
    s = size
    rng = np.random.default_rng(seed)
    parts = [revolve([(0.11 * s, 0), (0.16 * s, 0.3 * s), (0.17 * s, 0.32 * s)], (0, 0, 0), "ceramic", pot),
             cylinder(0.15 * s, 0.01, (0, 0, 0.3 * s), "soil", "soil", sections=20)]
    parts.append(cylinder(0.015 * s, 0.35 * s, (0, 0, 0.45 * s), "wood", "walnut", sections=8))
    n = 5
    for k in range(n):
        a = 2 * np.pi * k / n + rng.uniform(-0.3, 0.3)
        r = rng.uniform(0.05, 0.12) * s
        c = (np.cos(a) * r, np.sin(a) * r, (0.62 + rng.uniform(0.0, 0.35)) * s)
        radii = np.array([rng.uniform(0.14, 0.2), rng.uniform(0.14, 0.2), rng.uniform(0.16, 0.24)]) * s
        parts.append(ellipsoid(radii, c, "leaf", leaves, subdivisions=3, bumps=0.35, seed=seed * 10 + k))
    return parts


def tv(w=1.1, h=0.64, **_) -> list[Part]:
    """Flat TV on a small foot; origin at the foot (place on a stand with z = stand height)."""
    parts = [box((0.3, 0.2, 0.015), (0, 0, 0.0075), "plastic", "black"),
             box((0.06, 0.03, 0.08), (0, -0.02, 0.055), "plastic", "black"),
             box((w, 0.05, h), (0, -0.03, 0.09 + h / 2), "plastic", "black", round_r=0.008),
             box((w - 0.03, 0.004, h - 0.03), (0, -0.003, 0.09 + h / 2), "screen", "black")]
    return parts


def monitor(w=0.56, h=0.34, **_) -> list[Part]:
    parts = [box((0.22, 0.16, 0.012), (0, -0.02, 0.006), "plastic", "anthracite", round_r=0.004),
             box((0.04, 0.03, 0.16), (0, -0.06, 0.09), "plastic", "anthracite"),
             box((w, 0.03, h), (0, -0.04, 0.13 + h / 2), "plastic", "black", round_r=0.005),
             box((w - 0.02, 0.004, h - 0.02), (0, -0.0235, 0.13 + h / 2), "screen", "black")]
    return parts


def printer(**_) -> list[Part]:
    parts = cabinet(w=0.6, d=0.5, h=0.6, n_doors=1)
    parts += [box((0.45, 0.4, 0.25), (0, 0, 0.725), "plastic", "light_grey", round_r=0.02),
              box((0.35, 0.02, 0.03), (0, 0.2, 0.66), "plastic", "anthracite")]
    return parts


def trash_can(color="dark_red_plastic", **_) -> list[Part]:
    return [revolve([(0.12, 0.0), (0.15, 0.36), (0.155, 0.37)], (0, 0, 0), "plastic", color, sections=24)]


def box_item(w=0.4, d=0.3, h=0.3, color="cardboard", **_) -> list[Part]:
    return [box((w, d, h), (0, 0, h / 2), "cardboard", color, round_r=0.004)]


# ---------------------------------------------------------------- wall-mounted (origin on the wall, +y into room)

def door(w=0.9, h=2.05, leaf="white_laminate", casing="white_paint", **_) -> list[Part]:
    parts = [box((w, 0.04, h), (0, 0.02, h / 2), "paint", leaf)]
    for sx in (-1, 1):
        parts.append(box((0.07, 0.02, h + 0.07), (sx * (w / 2 + 0.035), 0.01, (h + 0.07) / 2), "paint", casing))
    parts.append(box((w + 0.14, 0.02, 0.07), (0, 0.01, h + 0.035), "paint", casing))
    parts.append(cylinder(0.025, 0.02, (w / 2 - 0.08, 0.05, 1.02), "chrome", "chrome", axis="y", sections=12))
    parts.append(box((0.13, 0.02, 0.02), (w / 2 - 0.125, 0.07, 1.02), "chrome", "chrome"))
    return parts


def window(w=1.1, h=1.3, sill_z=0.9, frame="white_laminate", sill="white_laminate", mullion=True, **_) -> list[Part]:
    zc = sill_z + h / 2
    t = 0.06
    parts = [box((w, 0.01, h), (0, 0.005, zc), "glass", "glass")]
    parts += [box((w + 2 * t, 0.06, t), (0, 0.03, sill_z - t / 2), "plastic", frame),
              box((w + 2 * t, 0.06, t), (0, 0.03, sill_z + h + t / 2), "plastic", frame),
              box((t, 0.06, h), (-w / 2 - t / 2, 0.03, zc), "plastic", frame),
              box((t, 0.06, h), (w / 2 + t / 2, 0.03, zc), "plastic", frame)]
    if mullion:
        parts.append(box((0.04, 0.05, h), (0, 0.025, zc), "plastic", frame))
    parts.append(box((w + 0.2, 0.16, 0.03), (0, 0.08, sill_z - t - 0.015), "plastic", sill))
    return parts


def picture(w=0.6, h=0.45, z_center=1.55, frame="walnut", seed=0, **_) -> list[Part]:
    t = 0.03
    parts = [box((w, 0.012, h), (0, 0.006, z_center), "picture", (0.5, 0.5, 0.5))]
    parts[0].tex_from_object = parts[0].tex_from_object.copy()
    parts[0].tex_from_object[:3, 3] += seed * 1.37  # each picture paints a different part of the pattern
    parts += [box((w + 2 * t, 0.03, t), (0, 0.015, z_center - h / 2 - t / 2), "wood", frame),
              box((w + 2 * t, 0.03, t), (0, 0.015, z_center + h / 2 + t / 2), "wood", frame),
              box((t, 0.03, h), (-w / 2 - t / 2, 0.015, z_center), "wood", frame),
              box((t, 0.03, h), (w / 2 + t / 2, 0.015, z_center), "wood", frame)]
    return parts


def whiteboard(w=1.8, h=1.1, z_center=1.45, **_) -> list[Part]:
    t = 0.025
    parts = [box((w, 0.015, h), (0, 0.0075, z_center), "whiteboard", "whiteboard")]
    parts += [box((w + 2 * t, 0.025, t), (0, 0.0125, z_center - h / 2 - t / 2), "metal", "steel"),
              box((w + 2 * t, 0.025, t), (0, 0.0125, z_center + h / 2 + t / 2), "metal", "steel"),
              box((t, 0.025, h), (-w / 2 - t / 2, 0.0125, z_center), "metal", "steel"),
              box((t, 0.025, h), (w / 2 + t / 2, 0.0125, z_center), "metal", "steel"),
              box((w * 0.6, 0.07, 0.02), (0, 0.035, z_center - h / 2 - t - 0.01), "metal", "steel")]
    return parts


def curtain(w=0.5, h=2.3, color="beige_fabric", **_) -> list[Part]:
    return [folded_sheet(w, h, 0.14, 0.035, (0, 0.06, 0.15), "fabric", color),
            cylinder(0.012, w + 0.2, (0, 0.06, 0.15 + h + 0.03), "metal", "steel", axis="x", sections=8)]


def rug(w=2.0, l=1.4, color="rug_red", **_) -> list[Part]:
    return [box((w, l, 0.012), (0, 0, 0.006), "rug", color)]


# ---------------------------------------------------------------- clutter (never in the map)

def book_row(width=0.6, depth=0.22, max_h=0.28, seed=0, fill=0.8, **_) -> list[Part]:
    """Books standing on a shelf board, left to right, with gaps; origin at the row's centre."""
    rng = np.random.default_rng(seed)
    palette = [(0.35, 0.05, 0.04), (0.05, 0.12, 0.3), (0.08, 0.2, 0.1), (0.6, 0.5, 0.3), (0.05, 0.05, 0.05),
               (0.55, 0.3, 0.05), (0.7, 0.7, 0.65), (0.3, 0.1, 0.25)]
    parts = []
    x = -width / 2
    while x < width / 2 - 0.03:
        t = float(rng.uniform(0.018, 0.05))
        if rng.uniform() > fill:
            x += t * 2
            continue
        hgt = float(rng.uniform(0.6, 1.0) * max_h)
        dep = float(rng.uniform(0.7, 1.0) * depth)
        col = palette[int(rng.integers(len(palette)))]
        b = box((t, dep, hgt), (x + t / 2, 0.0, hgt / 2), "book", col)
        parts.append(b)
        x += t + 0.002
    return parts


def book_stack(n=3, seed=0, **_) -> list[Part]:
    rng = np.random.default_rng(seed)
    parts, z = [], 0.0
    for k in range(n):
        t = float(rng.uniform(0.02, 0.05))
        col = [(0.35, 0.05, 0.04), (0.05, 0.12, 0.3), (0.6, 0.5, 0.3), (0.7, 0.7, 0.65)][k % 4]
        parts.append(box((rng.uniform(0.16, 0.24), rng.uniform(0.22, 0.3), t), (0, 0, z + t / 2), "book", col,
                         yaw=float(rng.uniform(-0.2, 0.2))))
        z += t
    return parts


def mug(color=(0.7, 0.7, 0.65), **_) -> list[Part]:
    return [revolve([(0.04, 0.0), (0.045, 0.1)], (0, 0, 0), "ceramic", color, sections=16)]


def bottle(color=(0.1, 0.25, 0.1), **_) -> list[Part]:
    return [cylinder(0.035, 0.2, (0, 0, 0.1), "ceramic", color, sections=16),
            revolve([(0.035, 0.0), (0.013, 0.07)], (0, 0, 0.2), "ceramic", color, sections=12),
            cylinder(0.013, 0.04, (0, 0, 0.29), "ceramic", color, sections=10)]


def laptop(**_) -> list[Part]:
    lid = box((0.33, 0.008, 0.22), (0, 0, 0.11), "plastic", "steel")
    T = translate((0, -0.11, 0.012)) @ np.array([[1, 0, 0, 0], [0, np.cos(-0.25), -np.sin(-0.25), 0],
                                                   [0, np.sin(-0.25), np.cos(-0.25), 0], [0, 0, 0, 1]])
    return [box((0.33, 0.23, 0.018), (0, 0, 0.009), "plastic", "steel", round_r=0.004),
            lid.transformed(T)]


def keyboard(**_) -> list[Part]:
    return [box((0.44, 0.14, 0.025), (0, 0, 0.0125), "plastic", "anthracite", round_r=0.005),
            ellipsoid((0.03, 0.055, 0.018), (0.3, 0.0, 0.018), "plastic", "anthracite", subdivisions=2)]


def papers(seed=0, **_) -> list[Part]:
    rng = np.random.default_rng(seed)
    return [box((0.21, 0.297, 0.004), (rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.002 + 0.004 * k),
                "paper", "paper", yaw=float(rng.uniform(-0.4, 0.4))) for k in range(int(rng.integers(1, 4)))]


def shoes(color=(0.05, 0.05, 0.06), **_) -> list[Part]:
    return [box((0.1, 0.28, 0.1), (sx * 0.07, 0, 0.05), "fabric", color, round_r=0.045) for sx in (-1, 1)]


def bag(color=(0.25, 0.15, 0.08), **_) -> list[Part]:
    return [box((0.38, 0.18, 0.3), (0, 0, 0.15), "fabric", color, round_r=0.06)]


def fruit_bowl(**_) -> list[Part]:
    parts = [revolve([(0.06, 0.0), (0.14, 0.07)], (0, 0, 0), "ceramic", (0.6, 0.6, 0.58), sections=24)]
    for k, col in enumerate([(0.6, 0.1, 0.03), (0.55, 0.45, 0.05), (0.2, 0.45, 0.05)]):
        a = 2 * np.pi * k / 3
        parts.append(ellipsoid((0.04, 0.04, 0.04), (0.05 * np.cos(a), 0.05 * np.sin(a), 0.07), "plastic", col,
                               subdivisions=2))
    return parts


def kettle(**_) -> list[Part]:
    return [revolve([(0.08, 0.0), (0.085, 0.12), (0.06, 0.2)], (0, 0, 0), "metal", "steel", sections=20),
            box((0.025, 0.08, 0.12), (0, -0.1, 0.14), "plastic", "black")]


def cushion(color="mustard_fabric", **_) -> list[Part]:
    return [box((0.42, 0.14, 0.4), (0, 0, 0.2), "fabric", color, round_r=0.06)]


BUILDERS = {
    "bed": bed, "sofa": sofa, "armchair": armchair, "chair": chair, "office_chair": office_chair,
    "table": table, "coffee_table": coffee_table, "desk": desk, "counter": counter,
    "upper_cabinet": upper_cabinet, "bookshelf": bookshelf, "cabinet": cabinet, "wardrobe": wardrobe,
    "nightstand": nightstand, "tv_stand": tv_stand, "fridge": fridge, "floor_lamp": floor_lamp,
    "desk_lamp": desk_lamp, "ceiling_lamp": ceiling_lamp, "plant": plant, "tv": tv, "monitor": monitor,
    "printer": printer, "trash_can": trash_can, "box": box_item, "door": door, "window": window,
    "picture": picture, "whiteboard": whiteboard, "curtain": curtain, "rug": rug,
    "book_row": book_row, "book_stack": book_stack, "mug": mug, "bottle": bottle, "laptop": laptop,
    "keyboard": keyboard, "papers": papers, "shoes": shoes, "bag": bag, "fruit_bowl": fruit_bowl,
    "kettle": kettle, "cushion": cushion,
}


def build(kind: str, params: dict) -> list[Part]:
    """Parts of a `kind` object in its own frame."""
    return BUILDERS[kind](**params)


# ---------------------------------------------------------------- room structure (one object each)

def floor(w=5.0, l=4.0, material="parquet", color="oak", **_) -> list[Part]:
    """Floor plane covering [-w/2, w/2] x [-l/2, l/2] at z = 0."""
    from .primitives import plane
    return [plane(w + 0.04, l + 0.04, np.eye(4), material, color, cell=0.3)]


def ceiling(w=5.0, l=4.0, height=2.7, color="ceiling_white", **_) -> list[Part]:
    from .primitives import plane
    return [plane(w + 0.04, l + 0.04, translate((0, 0, height)), "paint", color, cell=0.4)]


def wall(length=5.0, height=2.7, color="white_paint", **_) -> list[Part]:
    """Wall plane in the object x-z plane (y = 0), spanning [-length/2, length/2] x [0, height]."""
    from .primitives import plane, rx
    T = translate((0, 0, height / 2)) @ rx(-np.pi / 2)
    # a skirting board: real rooms have one, and it gives the wall-floor seam some structure
    return [plane(length + 0.04, height + 0.02, T, "paint", color, cell=0.35),
            box((length, 0.012, 0.07), (0, 0.006, 0.035), "paint", "white_laminate")]


BUILDERS.update({"floor": floor, "ceiling": ceiling, "wall": wall})
