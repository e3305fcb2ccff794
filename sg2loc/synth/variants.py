"""Procedurally generated extra rooms for scene retrieval (`sg2loc samples build --rooms N`).

Scene retrieval (paper Sec. 4) needs a database of many scene graphs whose objects share one
vocabulary, so that telling rooms apart is not trivial: every room here is furnished from the
same classes, builders and colour names as the sample scenes (beds, chairs, desks, ... in oak,
walnut, white laminate ...), so two rooms share most of their object classes and many
(class, colour) pairs; what separates them is which objects they hold and each object's
instance component of the embedding (sg2loc/sim/object_embeddings.py).

Each room ``room_KKK`` comes as two states, as in 3RScan and the paper's cross-temporal
protocol: the reference map ``room_KKK`` (the database entry) and ``room_KKK_rescan`` (a few
objects moved or gone, embeddings perturbed as in the sample rescan) with the query sequences.

These rooms are built for retrieval and are cheaper than the sample scenes:
- the map meshes are the furniture primitives themselves (not coarsened, no colour texture
  averaging): retrieval reads only the object embeddings;
- the query frames are flat-colour ray casts of the rescan's primitives at 320 x 180 with exact
  depth and GT instance labels (the simulated encoder reads only the labels); they are *not* an
  honest localization benchmark (no lighting, no texture, no sensor noise), and their scenes say
  so in ``meta["queries"]``.
Deterministic: every draw comes from a Generator seeded by (seed, room index, stream), so a
rebuild is byte-identical. The shipped ``sample_scenes/`` are never touched.
"""
from __future__ import annotations

import json
import shutil
import time
import zlib
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from sg2loc.io.datasets.native import write_pose_file
from sg2loc.sim.object_embeddings import EMBED_DIM
from sg2loc.sim.odometry import simulate_odometry
from sg2loc.core.raycast import Mesh, RayCaster
from sg2loc.core.scene import SceneGraph, SceneObject, compute_edges
from sg2loc.sim.vocabulary import semantic_class
from . import embeddings as E
from . import furniture as F
from . import trajectories as TR
from .build import GENERATOR_VERSION, RGB_INTRINSICS, frame_id
from .coarse import srgb_encode
from .layouts import Placement, RoomSpec, _local_bounds, _Room, _world
from .model import DetailedModel, DetailedObject, object_transform
from .render import render_map_view

QUERY_SIZE = (320, 180)
VARIANT_SEQUENCES, VARIANT_FRAMES = 2, 25

#: wall items: (label, builder, params, colour names to draw from). Colour names are the
#: sample scenes' (they key the colour component of the embeddings).
WALL_ITEMS: list[tuple[str, str, dict, tuple[str, ...]]] = [
    ("bed", "bed", {}, ("blue_fabric", "green_fabric", "grey_fabric")),
    ("nightstand", "nightstand", {}, ("oak", "walnut", "white_laminate")),
    ("wardrobe", "wardrobe", {}, ("walnut", "oak", "white_laminate")),
    ("bookshelf", "bookshelf", {"w": 1.0}, ("birch", "white_laminate", "walnut")),
    ("cabinet", "cabinet", {"w": 0.8, "d": 0.45, "h": 0.9}, ("white_laminate", "oak", "walnut")),
    ("desk", "desk", {"w": 1.4}, ("white_laminate", "oak")),
    ("counter", "counter", {"w": 2.0}, ("white_laminate",)),
    ("refrigerator", "fridge", {}, ("white_laminate",)),
    ("sofa", "sofa", {"w": 1.9}, ("grey_fabric", "blue_fabric", "beige_fabric")),
    ("armchair", "armchair", {}, ("mustard_fabric", "grey_fabric")),
    ("whiteboard", "whiteboard", {}, ("whiteboard",)),
    ("window", "window", {}, ("white_laminate",)),
    ("picture", "picture", {"z_center": 1.55, "w": 0.6, "h": 0.45}, ("walnut", "black")),
    ("printer", "printer", {}, ("light_grey",)),
    ("plant", "plant", {}, ("leaf_green",)),
    ("trash can", "trash_can", {}, ("dark_red_plastic", "steel")),
    ("tv", "tv_stand", {}, ("walnut",)),  # a TV stand with a TV on it (two objects)
]
WALL_COLORS = ("white_paint", "warm_white", "light_grey", "sage")
FLOORS = (("parquet", "oak"), ("tile", "light_grey"), ("parquet", "birch"))


def _key(*parts) -> int:
    return zlib.crc32("|".join(map(str, parts)).encode()) & 0x7FFFFFFF


_BOUNDS: dict = {}


def _bounds(kind: str, params: dict) -> tuple[np.ndarray, np.ndarray]:
    key = (kind, tuple(sorted(params.items())))
    if key not in _BOUNDS:
        _BOUNDS[key] = _local_bounds(kind, params)
    return _BOUNDS[key]


def room_names(n: int) -> list[str]:
    return [f"room_{k:03d}" for k in range(n)]


def variant_layout(index: int, seed: int = 0, attempt: int = 0) -> RoomSpec:
    """Room ``room_<index>``: a random size, structure and wall furniture from WALL_ITEMS, and a
    central table with chairs or a coffee table on a rug in larger rooms."""
    rng = np.random.default_rng([seed, 7001, index, attempt])
    name = room_names(index + 1)[index]
    sx, sy = float(np.round(rng.uniform(4.5, 8.0), 2)), float(np.round(rng.uniform(4.0, 6.5), 2))
    h = float(np.round(rng.uniform(2.5, 2.9), 2))
    r = _Room(name, sx, sy, h)
    fl = FLOORS[int(rng.integers(len(FLOORS)))]
    r.structure(WALL_COLORS[int(rng.integers(len(WALL_COLORS)))], fl[0], fl[1])
    door_wall = "SNWE"[int(rng.integers(4))]
    for wall in "SNWE":
        length = sx if wall in "SN" else sy
        margin = 0.3 if wall in "SN" else 0.85   # W/E walls keep clear of the S/N walls' items
        s = margin + float(rng.uniform(0.0, 0.4))
        if wall == door_wall:
            r.against(wall, s + 0.45, "door", "door", color_name="white_laminate")
            s += 0.9 + 0.3
        for _ in range(12):
            label, kind, params, colors = WALL_ITEMS[int(rng.integers(len(WALL_ITEMS)))]
            lo, hi = _bounds(kind, params)
            w = float(hi[0] - lo[0])
            if s + w > length - margin:
                break
            c = colors[int(rng.integers(len(colors)))]
            p = r.against(wall, s + w / 2, label if kind != "tv_stand" else "cabinet", kind,
                          color_name=c, **params)
            if kind == "tv_stand":
                r.add("tv", "tv", p.x, p.y, p.yaw, z=0.45, color_name="black")
            elif kind == "desk" and rng.uniform() < 0.8:
                mx, my = _world(p, 0.0, -0.12)
                r.add("monitor", "monitor", mx, my, p.yaw, z=0.75, color_name="black")
            s += w + float(rng.uniform(0.1, 0.6))
    cx, cy = sx / 2 + float(rng.uniform(-0.3, 0.3)), sy / 2 + float(rng.uniform(-0.3, 0.3))
    if min(sx, sy) >= 5.2:
        if rng.uniform() < 0.5:
            top = ("oak", "walnut", "white_laminate")[int(rng.integers(3))]
            r.add("table", "table", cx, cy, 0.0, w=1.2, d=0.8, top=top, color_name=top)
            cc = ("oak", "birch")[int(rng.integers(2))]
            for dy, yaw in ((-0.75, 0.0), (0.75, np.pi)):
                r.add("chair", "chair", cx, cy + dy, yaw, color_name=cc)
        else:
            rc = ("rug_red", "rug_blue")[int(rng.integers(2))]
            r.add("rug", "rug", cx, cy, 0.0, w=1.8, l=1.2, color=rc, color_name=rc)
            r.add("table", "coffee_table", cx, cy, 0.0, w=0.9, d=0.5, color_name="walnut")
    r.add("lamp", "ceiling_lamp", cx, cy, 0.0, ceiling_h=h, color_name="shade")
    return r.spec([], texture_seed=9000 + index)


def rescan_layout(spec: RoomSpec, index: int, seed: int = 0) -> RoomSpec:
    """The same room some time later: 1-2 objects gone, 2-3 moved a little (ids persist)."""
    rng = np.random.default_rng([seed, 7002, index])
    movable = [p for p in spec.placements if p.label not in ("floor", "ceiling", "wall", "door", "window",
                                                             "picture", "whiteboard", "lamp", "tv")]
    out = [Placement(**{**p.__dict__, "params": dict(p.params)}) for p in spec.placements]
    by_id = {p.instance_id: p for p in out}
    if movable:
        gone = set(int(i) for i in rng.choice([p.instance_id for p in movable],
                                              size=min(len(movable), int(rng.integers(1, 3))), replace=False))
        for iid in rng.choice([p.instance_id for p in movable], size=min(len(movable), 3), replace=False):
            p = by_id[int(iid)]
            p.yaw += float(rng.normal(0, 0.15))
            p.x += float(rng.uniform(-0.1, 0.1))
            p.y += float(rng.uniform(-0.1, 0.1))
        out = [p for p in out if p.instance_id not in gone]
    return RoomSpec(spec.name + "_rescan", spec.sx, spec.sy, spec.height, out, [], rescan_of=spec.name,
                    reference_from_scan=np.eye(4), texture_seed=spec.texture_seed)


def primitive_model(spec: RoomSpec) -> DetailedModel:
    """The room's furniture primitives as a DetailedModel (no subdivision, no AO): enough for
    the trajectory planner and the flat-colour query casts."""
    objects, meshes, p_obj, p_inst = [], [], [], []
    for oi, pl in enumerate(spec.placements):
        T = object_transform(pl)
        parts = [p.transformed(T) for p in F.build(pl.kind, pl.params)]
        objects.append(DetailedObject(pl, T, parts))
        for part in parts:
            col = np.round(255 * srgb_encode(np.asarray(part.color, float))).astype(np.uint8)
            meshes.append(Mesh(part.mesh.vertices.astype(np.float32), part.mesh.faces.astype(np.int32),
                               np.tile(col, (len(part.mesh.vertices), 1))))
            p_obj.append(oi)
            p_inst.append(pl.instance_id)
    n = len(meshes)
    return DetailedModel(spec, objects, meshes, np.array(p_obj, np.int32), np.array(p_inst, np.int32),
                         np.zeros(n, np.int32), np.zeros(n, np.int64), np.zeros((n, 3, 4), np.float32))


def map_graph(model: DetailedModel, emb: dict[int, np.ndarray], seed: int) -> SceneGraph:
    """The scene graph of a primitive model: one object per placement with instance id >= 1."""
    spec = model.spec
    objects = []
    for oi, o in enumerate(model.objects):
        p = o.placement
        if p.instance_id <= 0:
            continue
        sel = np.flatnonzero(model.part_object == oi)
        V = np.concatenate([model.meshes[k].vertices for k in sel])
        offs = np.cumsum([0] + [len(model.meshes[k].vertices) for k in sel])
        Fc = np.concatenate([model.meshes[k].faces + offs[i] for i, k in enumerate(sel)])
        col = np.concatenate([model.meshes[k].colors for k in sel]).mean(0).round().astype(np.uint8)
        objects.append(SceneObject(instance_id=int(p.instance_id), label=p.label,
                                   semantic_class=semantic_class(p.label), embedding=emb[p.instance_id],
                                   vertices=V.astype(np.float32), faces=Fc.astype(np.int32),
                                   colors=np.tile(col, (len(V), 1)),
                                   attributes={"color_name": p.color_name, "kind": p.kind}))
    meta = {"generator": "sg2loc.synth.variants", "generator_version": GENERATOR_VERSION, "seed": int(seed),
            "room_size": [spec.sx, spec.sy, spec.height], "rescan_of": spec.rescan_of, "synthetic": True,
            "embedding_dim": EMBED_DIM, "variant": True,
            "queries": "flat-colour primitive casts for retrieval; not a localization benchmark"}
    if spec.rescan_of:
        meta["reference_from_scan"] = np.eye(4).tolist()
    return SceneGraph(name=spec.name, objects=objects, edges=compute_edges(objects), floor_z=0.0,
                      bounds_min=np.array([0.0, 0.0, 0.0]), bounds_max=np.array([spec.sx, spec.sy, spec.height]),
                      meta=meta)


def _write_sequences(model: DetailedModel, out: Path, seed: int, index: int, n_sequences: int,
                     n_frames: int) -> list[str]:
    fs = TR.free_space(model)
    tree = TR.surface_tree(model, spacing=0.06, seed=seed)
    vscene = TR.view_scene(model)
    intr = RGB_INTRINSICS.scaled(*QUERY_SIZE)
    caster = RayCaster(model.meshes, threads=1)
    lut = model.part_instance
    starts, names = [], []
    for s in range(n_sequences):
        rng = np.random.default_rng([seed, 7003, index, s])
        tr = TR.plan_trajectory(model, fs, tree, rng, n_frames, starts, scene=vscene)
        starts.append(tr.xyz[0, :2])
        poses = tr.world_from_cam.astype(np.float64)
        odo = simulate_odometry(poses, np.random.default_rng([seed, 7004, index, s]))
        sdir = out / "sequences" / f"seq{s}"
        for sub in ("rgb", "depth", "labels"):
            (sdir / sub).mkdir(parents=True, exist_ok=True)
        ids = [frame_id(k) for k in range(len(poses))]
        write_pose_file(sdir / "poses_gt.txt", ids, poses)
        write_pose_file(sdir / "odometry.txt", ids, odo)
        (sdir / "intrinsics.json").write_text(json.dumps(
            {"rgb": intr.to_dict(), "depth": intr.to_dict(), "depth_scale": 1000.0}, indent=1) + "\n")
        for fid, T in zip(ids, poses):
            rgb, z, mi = render_map_view(caster, lut, T, intr)
            depth = np.where(np.isfinite(z) & (z < 6.0), np.round(z * 1000.0), 0).astype(np.uint16)
            lab = mi.astype(np.uint8) if mi.max() < 256 else mi.astype(np.uint16)
            cv2.imwrite(str(sdir / "rgb" / f"{fid}.jpg"), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
            cv2.imwrite(str(sdir / "depth" / f"{fid}.png"), depth, [cv2.IMWRITE_PNG_COMPRESSION, 6])
            cv2.imwrite(str(sdir / "labels" / f"{fid}.png"), lab, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        names.append(f"seq{s}")
    return names


def build_variant(index: int, out_dir: str | Path, seed: int = 0, *, n_sequences: int = VARIANT_SEQUENCES,
                  n_frames: int = VARIANT_FRAMES) -> list[dict]:
    """Build room ``index`` (reference map + rescan with queries) into out_dir. -> index entries."""
    out_dir = Path(out_dir)
    for attempt in range(8):  # a layout the walker cannot cross is redrawn (deterministically)
        spec = variant_layout(index, seed, attempt)
        rescan = rescan_layout(spec, index, seed)
        ref_model, scan_model = primitive_model(spec), primitive_model(rescan)
        ref_dir, scan_dir = out_dir / spec.name, out_dir / rescan.name
        for d in (ref_dir, scan_dir):
            if d.exists():
                shutil.rmtree(d)
        try:
            seqs = _write_sequences(scan_model, scan_dir, seed, index, n_sequences, n_frames)
        except RuntimeError:
            continue
        emb_ref = E.scene_embeddings(spec, seed)
        emb_scan = E.scene_embeddings(rescan, seed)
        map_graph(ref_model, emb_ref, seed).save(ref_dir / "map")
        map_graph(scan_model, emb_scan, seed).save(scan_dir / "map")
        return [{"name": spec.name, "rescan_of": None, "sequences": []},
                {"name": rescan.name, "rescan_of": spec.name, "sequences": seqs}]
    raise RuntimeError(f"room {index}: no walkable layout in 8 attempts")


def build_variants(out_dir: str | Path, n_rooms: int, seed: int = 0, *, n_sequences: int = VARIANT_SEQUENCES,
                   n_frames: int = VARIANT_FRAMES, log: Callable[[str], None] | None = None) -> dict:
    """Build ``n_rooms`` generated rooms into out_dir (index.json + 2 folders per room)."""
    if n_rooms < 1:
        raise ValueError(f"--rooms must be at least 1, got {n_rooms}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    t0 = time.perf_counter()
    for k in range(n_rooms):
        entries += build_variant(k, out, seed, n_sequences=n_sequences, n_frames=n_frames)
        if log:
            log(f"  {entries[-2]['name']}: {time.perf_counter() - t0:.1f} s")
    index = {"scenes": entries, "generator": {"name": "sg2loc.synth.variants", "seed": int(seed),
                                              "version": GENERATOR_VERSION, "rooms": n_rooms}}
    (out / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    return index
