"""Scene layouts: which objects stand where, which lights are on.

A layout is plain data (`RoomSpec`); `model.build_detailed_model` turns it into geometry. Positions
are hand-designed so rooms are plausible and walkable; the seed only varies clutter and small
details, so every build with the same seed is identical and different seeds stay sensible.

Room frame: floor z = 0, interior [0, sx] x [0, sy], walls S (y = 0), N (y = sy), W (x = 0),
E (x = sx). An object's front (+y in its own frame) faces into the room.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from . import furniture as F

# yaw that turns an object's front (+y) away from each wall, into the room
WALL_YAW = {"S": 0.0, "N": np.pi, "W": -np.pi / 2, "E": np.pi / 2}


@dataclass
class Placement:
    instance_id: int          # >= 1 for map objects; 0 for clutter (rendered, never in the map)
    label: str                # class label; "clutter" for clutter
    kind: str                 # builder name in furniture.BUILDERS
    x: float
    y: float
    yaw: float = 0.0
    z: float = 0.0
    params: dict = field(default_factory=dict)
    color_name: str = ""
    twin_of: int | None = None   # symmetric room: the instance this one is an exact copy of


@dataclass
class Light:
    position: tuple[float, float, float]
    color: tuple[float, float, float]   # linear RGB radiant intensity (arbitrary units)
    shadows: bool = True
    radius: float = 0.0                  # > 0: soft falloff near the source (area-like)
    direction: tuple[float, float, float] | None = None  # set: emits a cosine lobe around it (windows)


@dataclass
class RoomSpec:
    name: str
    sx: float
    sy: float
    height: float
    placements: list[Placement]
    lights: list[Light]
    ambient: tuple[float, float, float] = (0.18, 0.18, 0.19)
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    # "rescan_of" rooms are stored in their own frame: scan_from_reference applied at output time
    rescan_of: str | None = None
    reference_from_scan: np.ndarray | None = None
    texture_seed: int = 0

    def next_id(self) -> int:
        return max(p.instance_id for p in self.placements) + 1


def _local_bounds(kind: str, params: dict) -> tuple[np.ndarray, np.ndarray]:
    parts = F.build(kind, params)
    lo = np.min([p.mesh.bounds[0] for p in parts], axis=0)
    hi = np.max([p.mesh.bounds[1] for p in parts], axis=0)
    return lo, hi


class _Room:
    """Small helper that hands out instance ids and places objects against walls."""

    def __init__(self, name: str, sx: float, sy: float, height: float):
        self.name, self.sx, self.sy, self.h = name, sx, sy, height
        self.placements: list[Placement] = []
        self._next = 1

    def add(self, label: str, kind: str, x: float, y: float, yaw: float = 0.0, z: float = 0.0,
            color_name: str = "", twin_of: int | None = None, **params) -> Placement:
        iid = 0 if label == "clutter" else self._next
        if iid:
            self._next += 1
        p = Placement(iid, label, kind, float(x), float(y), float(yaw), float(z), params, color_name, twin_of)
        self.placements.append(p)
        return p

    def against(self, wall: str, s: float, label: str, kind: str, gap: float = 0.0, z: float = 0.0,
                color_name: str = "", twin_of: int | None = None, **params) -> Placement:
        """Place with the object's back (local min y) touching `wall`, centred at s along it."""
        lo, _ = _local_bounds(kind, params)
        depth = gap - lo[1]   # distance from wall to the object origin
        yaw = WALL_YAW[wall]
        if wall == "S":
            x, y = s, depth
        elif wall == "N":
            x, y = s, self.sy - depth
        elif wall == "W":
            x, y = depth, s
        else:
            x, y = self.sx - depth, s
        return self.add(label, kind, x, y, yaw, z, color_name, twin_of, **params)

    def structure(self, wall_color: str = "white_paint", floor_material: str = "parquet",
                  floor_color: str = "oak", twins: bool = False) -> None:
        sx, sy, h = self.sx, self.sy, self.h
        self.add("floor", "floor", sx / 2, sy / 2, w=sx, l=sy, material=floor_material, color=floor_color,
                 color_name=floor_color)
        self.add("ceiling", "ceiling", sx / 2, sy / 2, w=sx, l=sy, height=h, color_name="ceiling_white")
        s = self.add("wall", "wall", sx / 2, 0.0, WALL_YAW["S"], length=sx, height=h, color=wall_color,
                     color_name=wall_color)
        self.add("wall", "wall", sx / 2, sy, WALL_YAW["N"], length=sx, height=h, color=wall_color,
                 color_name=wall_color, twin_of=s.instance_id if twins else None)
        w = self.add("wall", "wall", 0.0, sy / 2, WALL_YAW["W"], length=sy, height=h, color=wall_color,
                     color_name=wall_color)
        self.add("wall", "wall", sx, sy / 2, WALL_YAW["E"], length=sy, height=h, color=wall_color,
                 color_name=wall_color, twin_of=w.instance_id if twins else None)

    def spec(self, lights: list[Light], **kw) -> RoomSpec:
        return RoomSpec(self.name, self.sx, self.sy, self.h, self.placements, lights, **kw)


def _jit(rng: np.random.Generator, s: float) -> float:
    return float(rng.uniform(-s, s))


def _shelf_books(room: _Room, shelf: Placement, rng: np.random.Generator, fill: float = 0.85) -> None:
    """Clutter: book rows on every board of a bookshelf placement."""
    h = shelf.params.get("h", 1.8)
    n = shelf.params.get("n_shelves", 5)
    w = shelf.params.get("w", 1.0)
    levels = F.shelf_levels(h, n)
    gap = levels[1] - levels[0] if len(levels) > 1 else 0.3
    c, s = np.cos(shelf.yaw), np.sin(shelf.yaw)
    for k, zb in enumerate(levels):
        if rng.uniform() < 0.15:
            continue
        ox = _jit(rng, 0.05)
        x = shelf.x + c * ox
        y = shelf.y + s * ox
        room.add("clutter", "book_row", x, y, shelf.yaw, z=zb + 0.001, width=w - 0.12, depth=0.22,
                 max_h=min(0.3, gap - 0.04), seed=int(rng.integers(1 << 30)), fill=fill)


def _world(p: Placement, lx: float, ly: float) -> tuple[float, float]:
    c, s = np.cos(p.yaw), np.sin(p.yaw)
    return p.x + c * lx - s * ly, p.y + s * lx + c * ly


# ---------------------------------------------------------------- studio

STUDIO_SIZE = (7.0, 5.0, 2.7)


def _studio_room() -> tuple[_Room, dict[str, Placement]]:
    """The studio's persistent furniture (shared by studio and studio_rescan, same ids)."""
    sx, sy, h = STUDIO_SIZE
    r = _Room("studio", sx, sy, h)
    r.structure("warm_white", "parquet", "oak")
    P: dict[str, Placement] = {}
    P["door"] = r.against("S", 6.2, "door", "door", color_name="white_laminate")
    P["window1"] = r.against("N", 1.1, "window", "window", color_name="white_laminate")
    P["window2"] = r.against("N", 3.6, "window", "window", color_name="white_laminate")
    P["bed"] = r.against("W", 4.0, "bed", "bed", color_name="blue_fabric")
    P["nightstand"] = r.against("W", 2.85, "nightstand", "nightstand", color_name="oak")
    P["tv_stand"] = r.against("W", 1.6, "cabinet", "tv_stand", w=1.2, color_name="walnut")
    P["tv"] = r.add("tv", "tv", P["tv_stand"].x - 0.02, 1.6, P["tv_stand"].yaw, z=0.45, color_name="black")
    P["bookshelf"] = r.against("S", 1.3, "bookshelf", "bookshelf", w=1.0, color_name="birch")
    P["plant_s"] = r.add("plant", "plant", 3.0, 0.3, 0.0, seed=11, color_name="leaf_green")
    P["wardrobe"] = r.against("S", 4.5, "wardrobe", "wardrobe", color_name="walnut")
    P["sofa"] = r.add("sofa", "sofa", 3.0, 1.6, np.pi / 2, w=1.9, fabric="grey_fabric", color_name="grey_fabric")
    P["coffee_table"] = r.add("table", "coffee_table", 1.55, 1.6, np.pi / 2, w=0.9, d=0.5, color_name="walnut")
    P["rug"] = r.add("rug", "rug", 1.5, 1.6, np.pi / 2, w=1.8, l=1.2, color="rug_red", color_name="rug_red")
    P["floor_lamp"] = r.add("lamp", "floor_lamp", 0.3, 0.42, 0.0, color_name="shade")
    P["counter"] = r.against("E", 3.0, "counter", "counter", w=2.0, color_name="white_laminate")
    P["upper_cabinet"] = r.against("E", 3.0, "cabinet", "upper_cabinet", z=1.52, w=2.0, color_name="white_laminate")
    P["fridge"] = r.against("E", 4.6, "refrigerator", "fridge", color_name="white_laminate")
    P["trash"] = r.add("trash can", "trash_can", 6.8, 1.5, 0.0, color_name="dark_red_plastic")
    P["dining_table"] = r.add("table", "table", 5.0, 2.9, 0.0, w=0.9, d=0.9, top="oak", color_name="oak")
    P["chair1"] = r.add("chair", "chair", 5.0, 2.05, 0.0, cushion="beige_fabric", color_name="oak")
    P["chair2"] = r.add("chair", "chair", 5.0, 3.75, np.pi, cushion="beige_fabric", color_name="oak")
    P["desk"] = r.against("N", 3.6, "desk", "desk", w=1.4, color_name="white_laminate")
    P["desk_chair"] = r.add("chair", "office_chair", 3.6, 3.95, 0.0, color_name="anthracite")
    mx, my = _world(P["desk"], 0.1, -0.12)
    P["monitor"] = r.add("monitor", "monitor", mx, my, P["desk"].yaw, z=0.75, color_name="black")
    lx, ly = _world(P["desk"], -0.5, -0.15)
    P["desk_lamp"] = r.add("lamp", "desk_lamp", lx, ly, P["desk"].yaw + 0.4, z=0.75, color_name="black")
    P["plant_n"] = r.add("plant", "plant", 4.9, 4.68, 0.0, seed=23, size=1.1, color_name="leaf_green")
    P["picture_w"] = r.against("W", 4.0, "picture", "picture", z_center=1.6, w=0.7, h=0.5, seed=3,
                               color_name="walnut")
    P["picture_n"] = r.against("N", 5.4, "picture", "picture", z_center=1.55, w=0.45, h=0.6, seed=8,
                               frame="black", color_name="black")
    P["curtain"] = r.against("N", 0.28, "curtain", "curtain", w=0.42, color="beige_fabric", color_name="beige_fabric")
    P["lamp_c1"] = r.add("lamp", "ceiling_lamp", 1.5, 1.6, 0.0, ceiling_h=h, color_name="shade")
    P["lamp_c2"] = r.add("lamp", "ceiling_lamp", 5.0, 2.9, 0.0, ceiling_h=h, drop=0.55, color_name="shade")
    return r, P


def _studio_clutter(r: _Room, P: dict[str, Placement], rng: np.random.Generator) -> None:
    _shelf_books(r, P["bookshelf"], rng)
    ct = P["coffee_table"]
    r.add("clutter", "book_stack", ct.x + _jit(rng, 0.1), ct.y + _jit(rng, 0.25), _jit(rng, 1.0), z=0.42,
          n=int(rng.integers(2, 4)), seed=int(rng.integers(1 << 30)))
    dt = P["dining_table"]
    for k in range(2):
        r.add("clutter", "mug", dt.x + _jit(rng, 0.3), dt.y + _jit(rng, 0.3), 0.0, z=0.75,
              color=(0.7, 0.7, 0.65) if k else (0.5, 0.12, 0.05))
    r.add("clutter", "fruit_bowl", dt.x + _jit(rng, 0.1), dt.y + _jit(rng, 0.1), 0.0, z=0.75)
    d = P["desk"]
    x, y = _world(d, 0.15 + _jit(rng, 0.05), 0.12)
    r.add("clutter", "keyboard", x, y, d.yaw + _jit(rng, 0.1), z=0.75)
    x, y = _world(d, 0.5, 0.05)
    r.add("clutter", "papers", x, y, d.yaw, z=0.75, seed=int(rng.integers(1 << 30)))
    c = P["counter"]
    x, y = _world(c, 0.6 + _jit(rng, 0.1), 0.0)
    r.add("clutter", "kettle", x, y, c.yaw + _jit(rng, 1.0), z=0.92)
    x, y = _world(c, -0.05 + _jit(rng, 0.1), -0.1)
    r.add("clutter", "bottle", x, y, 0.0, z=0.92)
    r.add("clutter", "shoes", 5.95 + _jit(rng, 0.1), 0.35, _jit(rng, 0.3))
    s = P["sofa"]
    x, y = _world(s, -0.6, -0.2)
    r.add("clutter", "cushion", x, y, s.yaw + 0.15, z=0.45, color="mustard_fabric")
    ns = P["nightstand"]
    r.add("clutter", "book_stack", ns.x, ns.y, _jit(rng, 1.0), z=0.55, n=2, seed=int(rng.integers(1 << 30)))
    w = P["wardrobe"]
    r.add("clutter", "box", w.x + _jit(rng, 0.2), w.y, _jit(rng, 0.2), z=2.1, w=0.5, d=0.4, h=0.25)


def _studio_lights(h: float, rescan: bool = False) -> list[Light]:
    if not rescan:  # late afternoon: warm lamps on, daylight through the north windows
        return [Light((1.5, 1.6, h - 0.5), (2.2, 1.8, 1.3)),
                Light((5.0, 2.9, h - 0.6), (2.0, 1.7, 1.25)),
                Light((0.3, 0.42, 1.45), (0.5, 0.4, 0.25), shadows=False),
                Light((1.1, 4.6, 1.6), (1.6, 1.8, 2.1), radius=0.6, direction=(0, -1, -0.35)),
                Light((3.6, 4.6, 1.6), (1.6, 1.8, 2.1), radius=0.6, direction=(0, -1, -0.35))]
    # rescan: bright morning, only one pendant on
    return [Light((5.0, 2.9, h - 0.6), (1.6, 1.45, 1.15)),
            Light((1.1, 4.6, 1.7), (2.9, 3.0, 3.2), radius=0.7, direction=(0, -1, -0.4)),
            Light((3.6, 4.6, 1.7), (2.9, 3.0, 3.2), radius=0.7, direction=(0, -1, -0.4))]


def studio(seed: int = 0) -> RoomSpec:
    rng = np.random.default_rng([seed, 101])
    r, P = _studio_room()
    _studio_clutter(r, P, rng)
    return r.spec(_studio_lights(r.h), texture_seed=1000 + seed)


def reference_from_scan_transform() -> np.ndarray:
    """Rigid transform (4, 4) from the rescan's own frame into the studio's frame (about z + shift)."""
    a = 0.52  # ~30 degrees: far from identity, as between real 3RScan scans
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = (1.35, -0.85, 0.04)
    return T


def studio_rescan(seed: int = 0) -> RoomSpec:
    """The studio weeks later: some objects moved, some gone, new ones, new clutter, other light.

    Persisting objects keep their instance ids (3RScan style); added objects get new ids. Geometry
    is laid out in the studio's frame here and moved into the rescan's own frame when written.
    """
    rng = np.random.default_rng([seed, 202])
    r, P = _studio_room()
    moves = {  # key: (x, y, yaw)
        "desk_chair": (3.95, 3.85, 0.55),
        "chair2": (5.05, 3.95, np.pi + 0.45),
        "plant_n": (5.9, 4.72, 0.8),
        "coffee_table": (1.55, 1.75, np.pi / 2 + 0.18),
        "trash": (4.7, 4.72, 0.0),
    }
    for k, (x, y, yaw) in moves.items():
        P[k].x, P[k].y, P[k].yaw = float(x), float(y), float(yaw)
    removed = {"floor_lamp", "picture_n", "desk_lamp"}
    gone = {P[k].instance_id for k in removed}
    r.placements = [p for p in r.placements if p.instance_id not in gone]
    r._next = 38
    r.add("box", "box", 5.42, 0.24, 0.05, w=0.45, d=0.42, h=0.4, color_name="cardboard")
    r.add("plant", "plant", 2.2, 0.32, 0.3, seed=31, size=0.85, color_name="leaf_green")
    r.add("chair", "chair", 2.5, 4.62, np.pi - 0.5, cushion="beige_fabric", color_name="oak")
    _studio_clutter(r, P, rng)
    return r.spec(_studio_lights(r.h, rescan=True), white_balance=(0.96, 1.0, 1.06), rescan_of="studio",
                  reference_from_scan=reference_from_scan_transform(), texture_seed=1000 + seed)


# ---------------------------------------------------------------- office

def office(seed: int = 0) -> RoomSpec:
    """Open-plan office: six identical desk + chair + monitor sets (semantic ambiguity)."""
    rng = np.random.default_rng([seed, 303])
    sx, sy, h = 9.0, 7.0, 2.8
    r = _Room("office", sx, sy, h)
    r.structure("light_grey", "tile", "light_grey")
    r.against("S", 7.8, "door", "door", leaf="oak", color_name="oak")
    for x in (1.6, 4.2, 6.8):
        r.against("N", x, "window", "window", w=1.4, h=1.5, sill_z=0.8, color_name="white_laminate")
    xs = (1.4, 3.0, 4.6)
    desks = []
    for row, (yd, ych, ydesk_yaw) in enumerate(((2.45, 1.7, np.pi), (4.15, 4.9, 0.0))):
        for x in xs:
            d = r.add("desk", "desk", x, yd, ydesk_yaw, w=1.4, color_name="white_laminate")
            desks.append(d)
            r.add("chair", "office_chair", x + _jit(rng, 0.05), ych + _jit(rng, 0.05),
                  ydesk_yaw + np.pi + _jit(rng, 0.35), color_name="anthracite")
            mx, my = _world(d, 0.0, -0.12)
            r.add("monitor", "monitor", mx, my, d.yaw, z=0.75, color_name="black")
    r.add("table", "table", 7.5, 3.3, np.pi / 2, w=1.6, d=0.9, top="white_laminate", legs="steel",
          leg_style="square", color_name="white_laminate")
    for x, y, yaw in ((6.6, 2.9, -np.pi / 2), (6.6, 3.7, -np.pi / 2), (8.4, 2.9, np.pi / 2), (8.4, 3.7, np.pi / 2)):
        r.add("chair", "chair", x, y, yaw + _jit(rng, 0.2), seat="birch", frame="steel", color_name="birch")
    r.against("E", 3.3, "whiteboard", "whiteboard", color_name="whiteboard")
    shelves = [r.against("N", x, "bookshelf", "bookshelf", w=1.0, h=1.9, wood="white_laminate",
                         color_name="white_laminate") for x in (2.9, 5.5)]
    for x in (2.2, 3.8):
        r.against("S", x, "cabinet", "cabinet", w=0.8, d=0.45, h=0.9, color_name="white_laminate")
    r.against("S", 5.4, "printer", "printer", color_name="light_grey")
    r.add("plant", "plant", 0.35, 6.65, 0.0, seed=41, size=1.2, color_name="leaf_green")
    r.add("plant", "plant", 8.65, 6.65, 0.0, seed=42, size=1.2, color_name="leaf_green")
    r.add("trash can", "trash_can", 0.3, 0.3, 0.0, color="steel", color_name="steel")
    r.add("trash can", "trash_can", 6.3, 0.3, 0.0, color="steel", color_name="steel")
    for lx in (2.25, 6.75):
        for ly in (2.3, 4.7):
            r.add("lamp", "ceiling_lamp", lx, ly, 0.0, ceiling_h=h, drop=0.5, shade="white_laminate",
                  color_name="white_laminate")
    # clutter: what a scene graph would not segment
    for s in shelves:
        _shelf_books(r, s, rng, fill=0.7)
    for d in desks:
        x, y = _world(d, _jit(rng, 0.05), 0.12)
        r.add("clutter", "keyboard", x, y, d.yaw + _jit(rng, 0.1), z=0.75)
        if rng.uniform() < 0.6:
            x, y = _world(d, 0.45 + _jit(rng, 0.1), 0.05)
            r.add("clutter", "mug", x, y, 0.0, z=0.75, color=(0.1, 0.3, 0.55))
        if rng.uniform() < 0.5:
            x, y = _world(d, -0.45 + _jit(rng, 0.1), 0.0)
            r.add("clutter", "papers", x, y, d.yaw, z=0.75, seed=int(rng.integers(1 << 30)))
    r.add("clutter", "laptop", 7.5 + _jit(rng, 0.1), 3.0 + _jit(rng, 0.2), np.pi / 2 + _jit(rng, 0.3), z=0.75)
    r.add("clutter", "bag", 4.95, 1.45, _jit(rng, 0.5))
    r.add("clutter", "box", 3.0, 0.25, _jit(rng, 0.1), w=0.5, d=0.4, h=0.3)
    lights = [Light((lx, ly, h - 0.55), (1.5, 1.5, 1.45)) for lx in (2.25, 6.75) for ly in (2.3, 4.7)]
    lights += [Light((x, sy - 0.35, 1.6), (1.3, 1.4, 1.65), shadows=False, radius=0.8, direction=(0, -1, -0.3))
               for x in (1.6, 4.2, 6.8)]
    return r.spec(lights, ambient=(0.2, 0.2, 0.21), texture_seed=3000 + seed)


# ---------------------------------------------------------------- symmetric

def symmetric(seed: int = 0) -> RoomSpec:
    """Twin room, symmetric under a 180 degree rotation about its centre: a known failure case.

    Every object but the floor, ceiling and rug has a twin at the rotated pose with the same
    geometry, colour and (almost) the same embedding, so the map alone cannot tell a pose from its
    rotated twin. Only unmapped clutter breaks the symmetry in the images.
    """
    rng = np.random.default_rng([seed, 404])
    sx, sy, h = 6.0, 4.4, 2.6
    r = _Room("symmetric", sx, sy, h)
    r.structure("sage", "parquet", "birch", twins=True)
    cx, cy = sx / 2, sy / 2

    def pair(label, kind, x, y, yaw, z=0.0, color_name="", **params):
        a = r.add(label, kind, x, y, yaw, z, color_name, **params)
        b = r.add(label, kind, 2 * cx - x, 2 * cy - y, yaw + np.pi, z, color_name, twin_of=a.instance_id, **params)
        return a, b

    def pair_against(wall, s, label, kind, z=0.0, color_name="", **params):
        a = r.against(wall, s, label, kind, z=z, color_name=color_name, **params)
        b = r.add(label, kind, 2 * cx - a.x, 2 * cy - a.y, a.yaw + np.pi, z, color_name, twin_of=a.instance_id,
                  **params)
        return a, b

    pair_against("S", 2.6, "door", "door", color_name="white_laminate")
    pair_against("W", 3.3, "window", "window", w=1.0, color_name="white_laminate")
    bed, _ = pair_against("W", 1.25, "bed", "bed", w=1.0, l=2.0, duvet="green_fabric", color_name="green_fabric")
    pair_against("W", 2.1, "nightstand", "nightstand", color_name="oak")
    desk, _ = pair_against("N", 1.2, "desk", "desk", w=1.2, d=0.6, with_drawers=False, top="oak", legs="black",
                           color_name="oak")
    pair("chair", "chair", 1.2, 3.4, 0.0, cushion="green_fabric", color_name="oak")
    pair_against("N", 4.9, "wardrobe", "wardrobe", body="oak", color_name="oak")
    pair("plant", "plant", 0.27, 4.12, 0.0, seed=51, size=0.9, color_name="leaf_green")
    pair_against("W", 1.25, "picture", "picture", z_center=1.55, w=0.8, h=0.55, seed=12, color_name="walnut")
    lx, ly = _world(desk, 0.42, -0.1)
    pair("lamp", "desk_lamp", lx, ly, desk.yaw - 0.3, z=0.75, color_name="black")
    pair("lamp", "ceiling_lamp", 2.0, 2.2, 0.0, ceiling_h=h, color_name="shade")
    r.add("rug", "rug", cx, cy, 0.0, w=1.6, l=1.1, color="rug_blue", color_name="rug_blue")
    # asymmetric clutter (not in the map)
    bx, by = _world(bed, 0.1, 0.9)
    r.add("clutter", "bag", bx + 0.45, by + _jit(rng, 0.1), 0.3 + _jit(rng, 0.2))
    r.add("clutter", "book_stack", sx - 0.25, 2.3, _jit(rng, 1.0), z=0.55, n=3, seed=int(rng.integers(1 << 30)))
    dx, dy = _world(desk, -0.2 + _jit(rng, 0.1), 0.05)
    r.add("clutter", "mug", dx, dy, 0.0, z=0.75)
    r.add("clutter", "shoes", 3.7, 0.4, _jit(rng, 0.4))
    lights = [Light((2.0, 2.2, h - 0.5), (1.9, 1.7, 1.35)), Light((4.0, 2.2, h - 0.5), (1.9, 1.7, 1.35)),
              Light((0.35, 3.3, 1.6), (1.4, 1.5, 1.75), radius=0.6, direction=(1, 0, -0.35)),
              Light((5.65, 1.1, 1.6), (1.4, 1.5, 1.75), radius=0.6, direction=(-1, 0, -0.35))]
    return r.spec(lights, ambient=(0.17, 0.17, 0.18), texture_seed=5000 + seed)


SCENE_BUILDERS = {"studio": studio, "office": office, "symmetric": symmetric, "studio_rescan": studio_rescan}
SCENE_NAMES: tuple[str, ...] = ("studio", "office", "symmetric", "studio_rescan")


def make_layout(name: str, seed: int = 0) -> RoomSpec:
    return copy.deepcopy(SCENE_BUILDERS[name](seed))
