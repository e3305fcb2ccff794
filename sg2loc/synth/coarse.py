"""Detailed model -> coarse map meshes, the way a scan-derived scene graph is coarse.

Per map object: merge its parts (minus sub-centimetre detail such as cords), resample the surface
(subdivide), perturb it with a smooth noise field (reconstruction wobble, ~1 cm), decimate with
quadric simplification to a few hundred .. ~1000 vertices (3RScan averages 863 per object), and
apply a small rigid registration error per object. Colours are flat: the object's mean albedo,
measured on its textured surface, at a typical capture exposure (MAP_EXPOSURE), in sRGB.
"""
from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import numpy as np
import trimesh

from . import materials as MAT
from .model import DetailedModel, DetailedObject
from .noise import value_noise

MIN_VERTS, MAX_VERTS = 100, 1500        # hard bounds (tested)
TARGET_MIN, TARGET_MAX = 160, 1000      # what we aim for
WOBBLE = 0.009                          # amplitude of the smooth surface perturbation (m)
JITTER_T, JITTER_YAW = 0.01, np.radians(0.6)   # per-object registration error (std)
# A scan's texture records albedo x irradiance x the scanning camera's exposure, not albedo: map
# colours are the mean albedo scaled to the brightness an auto-exposed camera gives the room (the
# query renderer's exposure lands at about this level), so colour terms compare like with like.
MAP_EXPOSURE = 0.62


@dataclass
class CoarseObject:
    vertices: np.ndarray   # (V, 3) float32
    faces: np.ndarray      # (F, 3) int32
    colors: np.ndarray     # (V, 3) uint8, one flat colour
    mean_albedo: np.ndarray  # (3,) linear


def srgb_encode(lin: np.ndarray) -> np.ndarray:
    lin = np.clip(np.asarray(lin, np.float64), 0, 1)
    return np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)


def mean_albedo(obj: DetailedObject, seeds: list[int], rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """Area-weighted mean textured albedo (3,) of an object (linear), from surface samples."""
    parts = obj.parts
    areas = np.array([p.mesh.area for p in parts])
    counts = np.maximum(1, np.round(n * areas / areas.sum())).astype(int)
    acc, wsum = np.zeros(3), 0.0
    for p, c, s, a in zip(parts, counts, seeds, areas):
        pts, _ = trimesh.sample.sample_surface(p.mesh, int(c), seed=int(rng.integers(1 << 31)))
        loc = pts @ p.tex_from_object[:3, :3].T + p.tex_from_object[:3, 3]
        base = np.broadcast_to(np.asarray(p.color, np.float32), (len(pts), 3))
        alb = MAT.albedo(p.material, loc, pts, base, np.full(len(pts), s, np.int64))
        acc += alb.mean(0) * a
        wsum += a
    return acc / max(wsum, 1e-12)


def _grid_box(extents: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed box (or a single sheet if one extent is ~0) centred at 0, gridded at ~step."""
    h = np.asarray(extents, float) / 2
    ax = [np.linspace(-h[i], h[i], max(1, int(np.ceil(2 * h[i] / step))) + 1) for i in range(3)]
    verts, faces, off = [], [], 0
    flat = [i for i in range(3) if h[i] < 5e-5]
    normals = flat[:1] if flat else [0, 1, 2]
    for n in normals:
        i, j = [k for k in range(3) if k != n]
        A, B = np.meshgrid(ax[i], ax[j], indexing="xy")
        idx = np.arange(A.size).reshape(A.shape)
        q0, q1, q2, q3 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
        f = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3), np.stack([q0, q2, q3], -1).reshape(-1, 3)])
        for sgn in ((0.0,) if flat else (-1.0, 1.0)):
            v = np.zeros((A.size, 3))
            v[:, i], v[:, j], v[:, n] = A.ravel(), B.ravel(), sgn * h[n]
            verts.append(v)
            faces.append((f if sgn >= 0 else f[:, ::-1]) + off)
            off += len(v)
    m = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=True)
    return m.vertices, m.faces


def _coarse_part(mesh: trimesh.Trimesh, tex_from_world: np.ndarray, target: int, amp: float, rng: np.random.Generator, noise_seed: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Resample one part to ~2x its vertex budget, wobble it, decimate to the budget."""
    area = max(float(mesh.area), 1e-9)
    edge = float(np.clip(np.sqrt(area / (0.43 * 2.0 * 2.0 * target)), 0.006, 0.4))
    # extents in the part's own primitive frame (its oriented box; tex_from_world maps into it),
    # so thinness does not depend on how the room is rotated
    loc = mesh.vertices @ tex_from_world[:3, :3].T + tex_from_world[:3, 3]
    lo, hi = loc.min(0), loc.max(0)
    ext = np.sort(hi - lo)
    thin = ext[0] < max(2.5 * edge, 0.04) or ext[0] < 0.15 * ext[2]
    decimate = True
    if thin:
        # thin slabs, sticks and sheets: a scan sees them as plain boxes; a structured grid keeps
        # the vertex budget (subdivide_to_size would shred them into slivers)
        edge = float(np.clip(np.sqrt(area / (0.43 * target)), 0.006, 0.6))
        v, f = _grid_box(hi - lo, edge)
        v = v + (lo + hi) / 2
        world_from_tex = np.linalg.inv(tex_from_world)
        v = v @ world_from_tex[:3, :3].T + world_from_tex[:3, 3]
        decimate = False
    else:
        v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge, max_iter=12)
    m = trimesh.Trimesh(v, f, process=True)
    w = (value_noise(m.vertices, 3.0, noise_seed) - 0.5) * 2.0 * amp
    w += (value_noise(m.vertices, 11.0, noise_seed + 1) - 0.5) * 0.6 * amp
    v = m.vertices + m.vertex_normals * w[:, None]
    # plus per-vertex scan noise; it also keeps the quadric decimator from stalling on exact planes
    v = v + rng.normal(0.0, 0.0015, v.shape)
    faces = m.faces
    if decimate and len(v) > 1.2 * target and len(faces) > 24:
        # open sheets (walls, floor, ceiling) keep their border: it closes the room's corners
        v, faces = fast_simplification.simplify(v.astype(np.float64), faces.astype(np.int32),
                                                target_count=max(2 * target, 12), agg=7.0,
                                                preserve_border=not m.is_watertight)
        mm = trimesh.Trimesh(v, faces, process=True)
        mm.remove_unreferenced_vertices()
        v, faces = mm.vertices, mm.faces
    return np.asarray(v), np.asarray(faces)


def _target_vertices(area: float, label: str) -> int:
    if label in ("floor", "ceiling"):
        return 900
    if label == "wall":
        return int(np.clip(35 * area, 300, 800))
    return int(np.clip(TARGET_MIN + 140 * area, TARGET_MIN, TARGET_MAX))


def coarse_object(obj: DetailedObject, seeds: list[int], rng: np.random.Generator, noise_seed: int) -> CoarseObject:
    label = obj.placement.label
    parts = [p for p in obj.parts if p.coarse] or obj.parts
    areas = np.array([p.mesh.area for p in parts])
    target = _target_vertices(float(areas.sum()), label)
    amp = WOBBLE * (0.5 if label in ("wall", "floor", "ceiling") else 1.0)
    vs, fs, off = [], [], 0
    for k, (pm, a) in enumerate(zip(parts, areas)):
        t = max(8, int(round(target * a / areas.sum())))
        v, f = _coarse_part(pm.mesh, pm.tex_from_object, t, amp, rng, noise_seed + 101 * k)
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    v, faces = np.concatenate(vs), np.concatenate(fs)
    # rigid registration error (rotation about the object's centre + shift)
    c = v.mean(0)
    if label in ("wall", "floor", "ceiling"):
        a, t = 0.0, rng.normal(0, JITTER_T * 0.4, 3)
    else:
        a, t = rng.normal(0, JITTER_YAW), rng.normal(0, JITTER_T, 3) * np.array([1, 1, 0.4])
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    v = (v - c) @ R.T + c + t
    alb = mean_albedo(obj, seeds, rng)
    col = np.round(255 * srgb_encode(alb * MAP_EXPOSURE)).astype(np.uint8)
    return CoarseObject(v.astype(np.float32), faces.astype(np.int32), np.tile(col, (len(v), 1)), alb)


def coarse_map(model: DetailedModel, seed: int) -> dict[int, CoarseObject]:
    """Coarse mesh of every map object (instance id >= 1), by instance id."""
    rng = np.random.default_rng([seed, 909, model.spec.texture_seed])
    out: dict[int, CoarseObject] = {}
    for oi, obj in enumerate(model.objects):
        iid = obj.placement.instance_id
        if iid <= 0:
            continue
        seeds = [int(s) for s in model.part_seed[model.part_object == oi]]
        out[iid] = coarse_object(obj, seeds, rng, noise_seed=int(seed * 7919 + iid * 31 + model.spec.texture_seed))
    return out
