"""Training data from the map alone: camera poses in free space and their renders.

Poses are of the kind the filter considers (hand-held heights, pitch/roll ranges, any yaw);
each view is cast through the map's Embree caster at the network's input size (or s x s finer
and downsampled as photos are: ``render_supersample``), giving RGB
(vertex colours), Z-depth, camera-frame normals, per-pixel object index and per-patch labels
with the ray casts' majority / "mixed" rule (raycast.patch_labels, min fraction 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from sg2loc.core.encoders import patch_majority
from sg2loc.core.filter import above_geometry, inside_objects
from sg2loc.core.geometry import Intrinsics, ray_bundle, rot_z, tilt_matrix
from sg2loc.core.scene import SceneGraph
from .config import LearnedEncoderConfig

#: Share of a patch that its majority object must cover (observation.patch_min_fraction).
PATCH_MIN_FRACTION = 0.5

#: 14 directions (6 axes + 8 diagonals) for the clearance test.
_DIRS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
                 + [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32)
_DIRS /= np.linalg.norm(_DIRS, axis=1, keepdims=True)


@dataclass(frozen=True, eq=False)
class TrainingViews:
    """N rendered views at the network input size (H, W); labels over the patch grid."""

    rgb: np.ndarray  #: (N, H, W, 3) uint8 vertex colours, 0 on a miss
    depth: np.ndarray  #: (N, H, W) float32 Z-depth (m), 0 on a miss
    normals: np.ndarray  #: (N, H, W, 3) int8 camera-frame normals x 127
    ids: np.ndarray  #: (N, H, W) int16 object index, -1 on a miss
    labels: np.ndarray  #: (N, P) int64 object index per patch, n_objects = none / mixed
    poses: np.ndarray  #: (N, 4, 4) float32 world_from_cam
    #: the hit fraction the views had to reach (cfg.min_hit_fraction, lower on an open map)
    min_hit_fraction: float | None = None

    def __len__(self) -> int:
        return len(self.rgb)

    def subset(self, idx) -> "TrainingViews":
        return TrainingViews(self.rgb[idx], self.depth[idx], self.normals[idx], self.ids[idx],
                             self.labels[idx], self.poses[idx], self.min_hit_fraction)


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (h, w, 3) uint8 at size (w, h), area-averaged like a camera."""
    if rgb.shape[1] == size[0] and rgb.shape[0] == size[1]:
        return rgb
    return cv2.resize(np.ascontiguousarray(rgb), size, interpolation=cv2.INTER_AREA)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Hole-aware area resize of Z-depth (0 = invalid): a pixel is the mean of the valid
    depths it covers, or 0 when fewer than half are valid."""
    d = np.asarray(depth, np.float32)
    if d.shape[1] == size[0] and d.shape[0] == size[1]:
        return d
    valid = (d > 1e-3).astype(np.float32)
    interp = cv2.INTER_AREA if d.shape[1] >= size[0] else cv2.INTER_NEAREST
    s = cv2.resize(d * valid, size, interpolation=interp)
    v = cv2.resize(valid, size, interpolation=interp)
    return np.where(v >= 0.5, s / np.maximum(v, 1e-6), 0.0).astype(np.float32)


def pixels_per_patch(grid: tuple[int, int], input_width: int) -> int:
    """Input pixels s a patch side spans: 2, or a multiple of 4, closest to input_width / cols."""
    s = 2 * max(1, round(input_width / (2 * grid[0])))
    return s if s <= 4 else 4 * round(s / 4)


def input_size(grid: tuple[int, int], input_width: int) -> tuple[int, int]:
    """Network input (W, H) for a patch grid (cols, rows): (cols s, rows s)."""
    s = pixels_per_patch(grid, input_width)
    return grid[0] * s, grid[1] * s


def training_camera(grid: tuple[int, int], cfg: LearnedEncoderConfig,
                    camera: Intrinsics | None = None) -> Intrinsics:
    """The pinhole the views are rendered with, at network input size: the query camera
    resampled (when known), else ``cfg.hfov_deg`` with the grid's aspect and square pixels."""
    W, H = input_size(grid, cfg.input_width)
    if camera is not None:
        return camera.scaled(W, H)
    f = (W / 2) / math.tan(math.radians(cfg.hfov_deg) / 2)
    return Intrinsics(fx=f, fy=f, cx=W / 2 - 0.5, cy=H / 2 - 0.5, width=W, height=H)


def sample_poses(scene: SceneGraph, n: int, rng: np.random.Generator,
                 cfg: LearnedEncoderConfig, aim: bool = False) -> np.ndarray:
    """n world_from_cam poses (n, 4, 4) float32 in the map's free space (see module docstring).

    Positions: uniform over the floor region at a uniform height, not inside furniture boxes,
    map geometry straight below, at least ``min_clearance`` from the map in 14 directions.
    ``aim`` (open maps, see ``make_views``): heights are not capped by the map's top (an open
    map has no ceiling to stay under), and each view looks towards a point of the map
    (``aim_yaws``) instead of along a uniform yaw.
    """
    lo, hi = np.asarray(scene.bounds_min, float), np.asarray(scene.bounds_max, float)
    top = hi[2] - 0.05 if not aim else max(hi[2] - 0.05, scene.floor_z + cfg.height_range[1])
    caster = scene.caster
    kept: list[np.ndarray] = []
    total, tries = 0, 0
    while total < n:
        tries += 1
        if tries > 50:
            raise ValueError(f"scene {scene.name!r}: found only {total} free camera positions of {n} "
                             "(is the map a closed room with a floor?)")
        m = max(64, 3 * (n - total))
        xy = lo[:2] + rng.random((m, 2)) * (hi[:2] - lo[:2])
        z = scene.floor_z + rng.uniform(*cfg.height_range, m)
        xyz = np.column_stack([xy, np.minimum(z, top)])
        xyz = xyz[~inside_objects(scene, xyz, 0.1)]
        if len(xyz):
            xyz = xyz[above_geometry(scene, xyz)]
        if len(xyz):
            dirs = np.tile(_DIRS, (len(xyz), 1))
            t = caster.trace(xyz.astype(np.float32), dirs, len(_DIRS))["tfar"]
            xyz = xyz[t.reshape(len(xyz), -1).min(1) >= cfg.min_clearance]
        kept.append(xyz)
        total += len(xyz)
    xyz = np.concatenate(kept)[:n]
    yaw = rng.uniform(-np.pi, np.pi, n) if not aim else aim_yaws(scene, xyz, cfg.hfov_deg, rng)
    pitch = np.radians(rng.uniform(*cfg.pitch_range_deg, n))
    roll = np.radians(rng.uniform(-cfg.roll_range_deg, cfg.roll_range_deg, n))
    T = np.zeros((n, 4, 4), np.float32)
    for i in range(n):
        T[i, :3, :3] = rot_z(yaw[i]) @ tilt_matrix(float(pitch[i]), float(roll[i]))
    T[:, :3, 3] = xyz
    T[:, 3, 3] = 1.0
    return T


def aim_yaws(scene: SceneGraph, xyz: np.ndarray, hfov_deg: float, rng: np.random.Generator) -> np.ndarray:
    """(n,) yaws from positions xyz (n, 3) towards a point of the map: an object drawn with
    equal odds (so a large floor does not swamp a few boxes), a point on it by area, then a
    uniform offset within half the horizontal field of view."""
    objs = [o for o in scene.objects if len(o.faces)]
    pick = rng.integers(0, len(objs), len(xyz))
    target = np.zeros((len(xyz), 3))
    for k in np.unique(pick):
        o = objs[k]
        tri = o.vertices[o.faces].astype(np.float64)
        area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        sel = np.flatnonzero(pick == k)
        f = rng.choice(len(tri), len(sel), p=area / area.sum() if area.sum() > 0 else None)
        u = rng.random((len(sel), 2))
        u = np.where(u.sum(1, keepdims=True) > 1, 1 - u, u)
        target[sel] = tri[f, 0] + u[:, :1] * (tri[f, 1] - tri[f, 0]) + u[:, 1:] * (tri[f, 2] - tri[f, 0])
    d = target[:, :2] - xyz[:, :2]
    half = math.radians(hfov_deg) / 2
    # rot_z(yaw) @ tilt_matrix(0, 0) looks along (cos yaw, sin yaw, 0).
    return np.arctan2(d[:, 1], d[:, 0]) + rng.uniform(-half, half, len(xyz))


def patch_labels(ids: np.ndarray, grid: tuple[int, int], n_objects: int) -> np.ndarray:
    """(H, W) object index per pixel (-1: nothing) -> (P,) int64 label per patch by the ray
    casts' rule: the majority object covering >= PATCH_MIN_FRACTION, else ``n_objects``
    ("none" / mixed)."""
    lab, share = patch_majority(ids.astype(np.int32), tuple(grid))
    return np.where((lab >= 0) & (share >= PATCH_MIN_FRACTION), lab, n_objects).astype(np.int64)


def render_views(scene: SceneGraph, poses: np.ndarray, intr: Intrinsics, grid: tuple[int, int],
                 chunk: int = 32, progress=None, supersample: int = 1) -> tuple[TrainingViews, np.ndarray]:
    """Render every pose at ``intr`` -> (views, hit fraction (N,) float32).

    ``supersample`` s > 1 casts s x s rays per pixel and downsamples as a photo is (area mean
    of RGB, hole-aware mean of depth, mean normal); patch labels come from the fine object
    ids; a view's per-pixel id is that of the fine ray at offset (s // 2, s // 2) in its block."""
    caster = scene.caster
    s = int(supersample)
    N, H, W = len(poses), intr.height, intr.width
    fine = intr if s == 1 else intr.scaled(W * s, H * s)
    b = ray_bundle(fine, 1, tuple(grid))
    O = len(scene.objects)
    rgb = np.zeros((N, H, W, 3), np.uint8)
    depth = np.zeros((N, H, W), np.float32)
    normals = np.zeros((N, H, W, 3), np.int8)
    ids = np.zeros((N, H, W), np.int16)
    labels = np.zeros((N, grid[0] * grid[1]), np.int64)
    hitfrac = np.zeros(N, np.float32)
    Hf, Wf = fine.height, fine.width
    for a in range(0, N, chunk):
        T = poses[a:a + chunk]
        h = caster.cast(T, b, rgb=True, normals=True)
        n = len(T)
        hit = h.mesh_index >= 0
        hitfrac[a:a + n] = hit.mean(1)
        c_rgb = np.clip(h.rgb * 255 + 0.5, 0, 255).astype(np.uint8).reshape(n, Hf, Wf, 3)
        c_depth = np.where(hit, h.range * b.z_factor[None], 0.0).astype(np.float32).reshape(n, Hf, Wf)
        # Camera-frame normals: n_cam = R^T n_world, i.e. row vectors n_world @ R.
        # (matmul is ~40x faster; einsum stays for s = 1, whose int8 normals the shipped
        # encoders were trained on: matmul flips 42 of the 133 M int8 values of the four
        # sample maps' training views, so the shipped weights would not reproduce.)
        rot = np.matmul if s > 1 else (lambda nw, R: np.einsum("nrk,nkj->nrj", nw, R))
        c_norm = rot(h.normal, T[:, :3, :3]).reshape(n, Hf, Wf, 3)
        c_ids = h.mesh_index.reshape(n, Hf, Wf)
        for k in range(n):
            labels[a + k] = patch_labels(c_ids[k], grid, O)
        if s > 1:
            c_rgb = np.stack([resize_rgb(c_rgb[k], (W, H)) for k in range(n)])
            c_depth = np.stack([resize_depth(c_depth[k], (W, H)) for k in range(n)])
            c_norm = c_norm.reshape(n, H, s, W, s, 3).mean((2, 4))
            c_norm /= np.maximum(np.linalg.norm(c_norm, axis=-1, keepdims=True), 1e-6)
            c_ids = c_ids[:, s // 2::s, s // 2::s]
        rgb[a:a + n] = c_rgb
        depth[a:a + n] = c_depth
        normals[a:a + n] = np.clip(c_norm * 127, -127, 127).astype(np.int8)
        ids[a:a + n] = c_ids
        if progress:
            progress("render", min(a + chunk, N), N)
    return TrainingViews(rgb, depth, normals, ids, labels, poses.astype(np.float32)), hitfrac


#: On an open map (no ceiling, partial walls) a view need only hit the map on this share of its
#: rays, the least the adapted threshold of ``make_views`` may fall to.
OPEN_MIN_HIT_FRACTION = 0.3


def make_views(scene: SceneGraph, n: int, intr: Intrinsics, grid: tuple[int, int],
               cfg: LearnedEncoderConfig, rng: np.random.Generator, progress=None) -> TrainingViews:
    """n accepted views (hit fraction >= cfg.min_hit_fraction), zoom levels in equal shares.

    A closed room fills its views; an open map (a few boxes, a floor, partial walls, no
    ceiling: what box-level importers write) leaves most uniform views looking past it. When
    six rounds of uniform views fall short, the rest are drawn as open-map views: aimed at the
    map (``sample_poses(aim=True)``) and kept when they hit the map on at least the median hit
    fraction of the first aimed round (between OPEN_MIN_HIT_FRACTION and cfg.min_hit_fraction),
    so the threshold follows how much of a view the map can fill. The views accepted so far
    stay; ``TrainingViews.min_hit_fraction`` records the threshold the last views met. A map
    that is closed enough trains exactly as before: its views never reach the fallback.
    """
    out: list[TrainingViews] = []
    got, rounds, aim, thr, acc = 0, 0, False, float(cfg.min_hit_fraction), None
    while got < n:
        rounds += 1
        if rounds > 6:
            if aim:
                raise ValueError(f"scene {scene.name!r}: only {got} of {n} rendered views see enough of the "
                                 f"map (hit fraction >= {thr:.2f}, aimed at the map); is the map empty?")
            aim, rounds, thr, acc = True, 1, None, None
        # An aimed round draws for the share its predecessors kept (about half, by the median).
        want = int((n - got) * 1.15 / (acc if aim and acc else 1.0)) + 4
        poses = sample_poses(scene, want, rng, cfg, aim=aim)
        zoom = np.asarray(cfg.zoom_levels)[np.arange(want) % len(cfg.zoom_levels)]
        rendered = []
        for z in np.unique(zoom):
            sel = np.flatnonzero(zoom == z)
            zi = Intrinsics(intr.fx * z, intr.fy * z, intr.cx, intr.cy, intr.width, intr.height)
            rendered.append(render_views(scene, poses[sel], zi, grid, supersample=cfg.render_supersample,
                                         progress=(lambda s, d, t, base=got: progress(s, min(n, base + d), n))
                                         if progress else None))
        if thr is None:  # the first aimed round sets the open map's threshold
            med = float(np.median(np.concatenate([hf for _, hf in rendered])))
            thr = min(float(cfg.min_hit_fraction), max(OPEN_MIN_HIT_FRACTION, med))
        kept = 0
        for v, hf in rendered:
            v = v.subset(np.flatnonzero(hf >= thr))
            out.append(v)
            kept += len(v)
        got += kept
        acc = max(kept / want, 0.05)
    views = _concat(out)
    # Shuffle (the concatenation is sorted by zoom level), then keep n.
    views = views.subset(rng.permutation(len(views))[:n])
    return replace(views, min_hit_fraction=thr)


def _concat(vs: list[TrainingViews]) -> TrainingViews:
    return TrainingViews(*(np.concatenate([getattr(v, f) for v in vs]) for f in
                           ("rgb", "depth", "normals", "ids", "labels", "poses")))
