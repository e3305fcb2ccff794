"""Depth refinement: align the window's query depth to the coarse map by 4-DoF point-to-plane ICP.

The filter's final pose is good to a few degrees; the query depth of the window's frames,
chained to the last (key) frame by the odometry, pins down the rest (docs/architecture.md,
"Depth refinement"). Gravity is known (the odometry's tilt), so only x, y, z and yaw are solved.

- **Points**: each frame's depth image on a pixel grid (about ``points_per_frame`` per frame),
  normals from the depth grid, depth edges and grazing pixels dropped. A point c of frame j lies
  at q = Rz(θ) a + p in the map, with a = Rz(Δθ_j) tilt_j c + d_j fixed by the odometry
  (Δθ_j, d_j from the key frame to frame j) and (p, θ) the key frame's state: one 4-DoF
  transform moves every frame's points.
- **Map**: the coarse meshes sampled every ``map_spacing`` metres with their face normals, in a
  scipy ``cKDTree`` (built once per map). The residual is point-to-plane along the face normal,
  so the sample spacing only limits the association, not the accuracy.
- **Residual**: s = n · (q - m) with n oriented like the query normal (towards the camera). A
  coarse hull is grown outwards, so the observed surface lies *behind* it: object residuals use
  a band, r = s - clip(s, -object_band, surface_band), structure (floor, wall, ceiling) the
  symmetric noise band ±``surface_band``. Geman-McClure weights (scale = threshold / 3), a
  normal gate and a distance gate that shrinks over the ``thresholds`` schedule reject moved,
  removed and added objects.
- **Solver**: Gauss-Newton on the 4x4 normal equations, updating only well-conditioned
  eigen-directions (the filter's value is kept in a degenerate one); then the translation
  again from structure matches only. Options (off by default): per-frame yaw offsets for the
  odometry's drift (``frame_yaw``), the last frame's roll and pitch (``key_tilt``).
- **Acceptance** (:func:`accept`): a bounded correction, a lower robust cost, a higher inlier
  share, most frames improved, and a semantic score of the window at the refined pose at most
  ``semantic_tolerance`` below the filter pose's (the localizer's own observation model).
  Otherwise the filter pose is kept.
- **Drawing** (:func:`point_residuals`): the same points at any pose of the last frame (the
  summary's ``start_pose`` and ``solver_pose``) in the map, with their residuals and inlier
  flags, thinned for display (the explorer's refine view, docs/explorer.md).
"""

from __future__ import annotations

import math
import threading
import time
import weakref
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .config import DepthRefineConfig
from .geometry import Intrinsics, pose_from_state, rot_z, state_from_pose, wrap_angle
from .scene import STRUCTURE_LABELS, SceneGraph
from .window_semantics import window_semantic


# ------------------------------------------------------------------------------------------
# The map's surface samples


@dataclass(frozen=True, eq=False)
class MapSurface:
    """Area-uniform samples of the coarse map's triangles, with their face normals."""

    points: np.ndarray  #: (M, 3) float32 world points
    normals: np.ndarray  #: (M, 3) float32 unit face normals (winding orientation; re-oriented per match)
    structure: np.ndarray  #: (M,) bool: sample lies on floor / wall / ceiling
    tree: cKDTree
    spacing: float  #: metres between samples (about)
    build_seconds: float


_SURFACES: dict[tuple[int, float], tuple[weakref.ref, MapSurface]] = {}
_SURFACES_LOCK = threading.Lock()
MAX_MAP_SAMPLES = 1_500_000
"""Cap on the map samples: the spacing grows for a larger map (bounds memory and build time)."""


def map_surface(scene: SceneGraph, spacing: float) -> MapSurface:
    """The cached :class:`MapSurface` of ``scene`` (built on first use, about 0.1-0.5 s)."""
    key = (id(scene), float(spacing))
    with _SURFACES_LOCK:
        hit = _SURFACES.get(key)
        if hit is not None and hit[0]() is scene:
            return hit[1]
        surf = build_surface(scene, spacing)
        for k in [k for k, (ref, _) in _SURFACES.items() if ref() is None]:
            del _SURFACES[k]  # maps that are gone
        _SURFACES[key] = (weakref.ref(scene), surf)
        return surf


def build_surface(scene: SceneGraph, spacing: float, seed: int = 0) -> MapSurface:
    """Sample every triangle of the map with density 1 / spacing² (deterministic)."""
    t0 = time.perf_counter()
    tris, struct = [], []
    for o in scene.objects:
        if len(o.faces) == 0:
            continue
        tris.append(np.asarray(o.vertices, np.float64)[np.asarray(o.faces)])
        struct.append(np.full(len(o.faces), o.label in STRUCTURE_LABELS))
    if not tris:
        raise ValueError(f"map {scene.name!r} has no triangles to align depth to")
    T = np.concatenate(tris)  # (F, 3, 3)
    S = np.concatenate(struct)
    cross = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    keep = area2 > 1e-12
    T, S, cross, area2 = T[keep], S[keep], cross[keep], area2[keep]
    normals = cross / area2[:, None]
    area = 0.5 * area2
    spacing = max(float(spacing), math.sqrt(area.sum() / MAX_MAP_SAMPLES))
    rng = np.random.default_rng(seed)
    expect = area / spacing ** 2
    counts = np.floor(expect).astype(np.int64) + (rng.random(len(expect)) < expect % 1.0)
    idx = np.repeat(np.arange(len(T)), counts)
    u, v = rng.random(len(idx)), rng.random(len(idx))
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    Ti = T[idx]
    pts = Ti[:, 0] + u[:, None] * (Ti[:, 1] - Ti[:, 0]) + v[:, None] * (Ti[:, 2] - Ti[:, 0])
    pts = pts.astype(np.float32)
    return MapSurface(points=pts, normals=normals[idx].astype(np.float32), structure=S[idx],
                      tree=cKDTree(pts), spacing=spacing, build_seconds=time.perf_counter() - t0)


# ------------------------------------------------------------------------------------------
# The query's points


def depth_points(depth: np.ndarray, intr: Intrinsics, cfg: DepthRefineConfig
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (n, 3) and unit normals (n, 3) facing the camera, float64, from a
    Z-depth image (h, w) in metres (0 = invalid) on a grid of about ``cfg.points_per_frame``.

    Normals are cross products of neighbours ``k`` pixels away on each side, read from the
    back-projected image box-averaged over its valid pixels (raw Kinect-class depth is
    quantised: neighbour differences alone give normals off by ~25°). A point whose neighbours
    jump in depth (an edge) or whose surface is seen at a grazing angle (|n · ray| <
    ``cfg.min_incidence``) is dropped: both give wrong normals and mixed pixels."""
    import cv2

    d = np.asarray(depth, np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be a (h, w) image, got shape {d.shape}")
    h, w = d.shape
    s = max(1, int(math.sqrt(h * w / max(cfg.points_per_frame, 1))))
    k = max(2, s // 2)
    sx, sy = w / intr.width, h / intr.height  # a depth image of another size than its K
    fx, fy, cx, cy = intr.fx * sx, intr.fy * sy, (intr.cx + 0.5) * sx - 0.5, (intr.cy + 0.5) * sy - 0.5
    valid = ((d > cfg.min_depth) & (d < cfg.max_depth)).astype(np.float32)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    P = np.stack([(uu - cx) / fx * d, (vv - cy) / fy * d, d], -1) * valid[..., None]
    win = (2 * (k // 2) + 1,) * 2
    cnt = cv2.blur(valid, win, borderType=cv2.BORDER_CONSTANT)
    Ps = cv2.blur(P, win, borderType=cv2.BORDER_CONSTANT) / np.maximum(cnt, 1e-6)[..., None]
    gv, gu = np.mgrid[k + s // 2:h - k:s, k + s // 2:w - k:s]
    gv, gu = gv.ravel(), gu.ravel()
    z = d[gv, gu].astype(np.float64)
    ok = valid[gv, gu] > 0
    jump = cfg.edge_jump * z
    for dv, du in ((0, -k), (0, k), (-k, 0), (k, 0)):
        zn = d[gv + dv, gu + du]
        ok &= (valid[gv + dv, gu + du] > 0) & (np.abs(zn - z) < jump) & (cnt[gv + dv, gu + du] > 0.5)
    n = np.cross(Ps[gv, gu + k] - Ps[gv, gu - k], Ps[gv + k, gu] - Ps[gv - k, gu]).astype(np.float64)
    nn = np.linalg.norm(n, axis=1)
    ok &= nn > 1e-12
    n = n / np.maximum(nn, 1e-12)[:, None]
    p = P[gv, gu].astype(np.float64)
    ray = p / np.maximum(np.linalg.norm(p, axis=1), 1e-12)[:, None]
    cosi = np.einsum("ij,ij->i", n, ray)
    n = np.where((cosi > 0)[:, None], -n, n)  # face the camera
    ok &= np.abs(cosi) >= cfg.min_incidence
    p, n = p[ok], n[ok]
    if len(p) > cfg.points_per_frame:  # evenly thinned, deterministic
        sel = np.linspace(0, len(p) - 1, cfg.points_per_frame).round().astype(np.int64)
        p, n = p[sel], n[sel]
    return p, n


@dataclass(frozen=True, eq=False)
class WindowPoints:
    """The window's points in the key frame's gravity-aligned heading frame: q = Rz(θ) a + p."""

    local: np.ndarray  #: (N, 3) float64 a
    normals: np.ndarray  #: (N, 3) float64 unit normals in the same frame
    frame: np.ndarray  #: (N,) int32 window index of each point's frame
    frames: tuple[int, ...]  #: the window indices used
    slot: np.ndarray  #: (N,) int32 index of each point's frame in ``frames``
    centres: np.ndarray  #: (F, 3) each used frame's camera centre (odometry) in the same frame
    key_slot: int  #: index of the key frame in ``frames`` (-1 if its depth is unused)

    def place(self, yaw: float, p: np.ndarray, frame_yaw: np.ndarray | None = None):
        """Points and normals (N, 3) in the map at the key state (p, yaw), each frame turned
        by its own yaw offset (F,) about its camera centre (None: the odometry as it is)."""
        a, n = self.local, self.normals
        if frame_yaw is not None and np.any(frame_yaw):
            c, sn = np.cos(frame_yaw)[self.slot], np.sin(frame_yaw)[self.slot]
            d = a - self.centres[self.slot]
            a = np.column_stack([c * d[:, 0] - sn * d[:, 1], sn * d[:, 0] + c * d[:, 1], d[:, 2]]) \
                + self.centres[self.slot]
            n = np.column_stack([c * n[:, 0] - sn * n[:, 1], sn * n[:, 0] + c * n[:, 1], n[:, 2]])
        R = rot_z(yaw)
        return a @ R.T + p, n @ R.T


def window_points(window, key: int, frames, cfg: DepthRefineConfig) -> WindowPoints:
    """Stack the depth points of ``frames`` (window indices) through the odometry from ``key``."""
    if window.depth_intrinsics is None:
        raise ValueError("depth refinement needs query depth (the window has no depth intrinsics)")
    A, N, F, used, C = [], [], [], [], []
    for j in frames:
        depth = window.frames[j].depth
        if depth is None:
            continue
        c, nc = depth_points(depth, window.depth_intrinsics, cfg)
        if len(c) == 0:
            continue
        m = window.motion_between(key, j) if j != key else np.zeros(4)
        R = rot_z(m[3]) @ window.tilt(j)
        A.append(c @ R.T + m[:3])
        N.append(nc @ R.T)
        F.append(np.full(len(c), j, np.int32))
        C.append(m[:3])
        used.append(int(j))
    if not A:
        e = np.zeros(0, np.int32)
        return WindowPoints(np.zeros((0, 3)), np.zeros((0, 3)), e, (), e, np.zeros((0, 3)), -1)
    slot = np.concatenate([np.full(len(a), i, np.int32) for i, a in enumerate(A)])
    return WindowPoints(np.concatenate(A), np.concatenate(N), np.concatenate(F), tuple(used), slot,
                        np.array(C, float), used.index(key) if key in used else -1)


# ------------------------------------------------------------------------------------------
# Residuals and the 4-DoF solver


@dataclass(frozen=True, eq=False)
class Residuals:
    """Matches of the window's points at one pose, for one distance threshold."""

    r: np.ndarray  #: (N,) band residual (m); nan where unmatched (beyond the gates)
    structure: np.ndarray  #: (N,) bool: matched to floor / wall / ceiling
    normal: np.ndarray  #: (N, 3) matched map normal, oriented like the query normal
    q: np.ndarray  #: (N, 3) the points in the map frame

    @property
    def matched(self) -> np.ndarray:
        return np.isfinite(self.r)


def residuals(pts: WindowPoints, surf: MapSurface, yaw: float, p: np.ndarray, thr: float,
              cfg: DepthRefineConfig, workers: int = 1, frame_yaw: np.ndarray | None = None,
              tilt: np.ndarray | None = None) -> Residuals:
    """Point-to-plane band residuals at the key state (p, yaw) (and per-frame yaw offsets, the
    key frame's tilt correction), gated at ``thr`` metres."""
    q, nq = pts.place(yaw, p, frame_yaw)
    if tilt is not None and np.any(tilt) and pts.key_slot >= 0:
        kk = pts.slot == pts.key_slot
        Rt = tilt_rotation(tilt)
        q, nq = q.copy(), nq.copy()
        q[kk] = (q[kk] - p) @ Rt.T + p
        nq[kk] = nq[kk] @ Rt.T
    reach = thr + max(cfg.object_band, cfg.surface_band) + surf.spacing
    _, idx = surf.tree.query(q, k=1, distance_upper_bound=reach, workers=workers)
    found = idx < len(surf.points)
    idx = np.where(found, idx, 0)
    n = surf.normals[idx].astype(np.float64)
    dot = np.einsum("ij,ij->i", n, nq)
    n = np.where((dot < 0)[:, None], -n, n)  # orient like the query normal (towards the camera)
    ok = found & (np.abs(dot) >= math.cos(math.radians(cfg.normal_gate_deg)))
    st = surf.structure[idx]
    s = np.einsum("ij,ij->i", n, q - surf.points[idx])
    lo = np.where(st, -cfg.surface_band, -cfg.object_band)
    hi = cfg.surface_band  # in front of any surface: only the noise margin is free
    r = s - np.clip(s, lo, hi)
    ok &= np.abs(r) <= thr
    return Residuals(r=np.where(ok, r, np.nan), structure=st & ok, normal=n, q=q)


def tilt_rotation(tilt: np.ndarray) -> np.ndarray:
    """(3, 3) rotation by the small angles (about world x, about world y) (2,) in radians."""
    import cv2

    return cv2.Rodrigues(np.array([tilt[0], tilt[1], 0.0]))[0]


def gm_weight(r: np.ndarray, sigma: float) -> np.ndarray:
    """Geman-McClure IRLS weight (σ² / (σ² + r²))²."""
    s2 = sigma * sigma
    return (s2 / (s2 + r * r)) ** 2


def gm_cost(r: np.ndarray, sigma: float) -> np.ndarray:
    """Geman-McClure cost r² / (σ² + r²) in [0, 1); an unmatched point (nan) costs 1."""
    r2 = np.where(np.isfinite(r), r * r, 0.0)
    return np.where(np.isfinite(r), r2 / (sigma * sigma + r2), 1.0)


def _solve(H: np.ndarray, g: np.ndarray, lever: float, min_eigen: float) -> tuple[np.ndarray, int]:
    """Δ = -H⁺ g restricted to the well-conditioned eigen-directions of H (yaw scaled by the
    lever arm so that its column is in metres like the translation's). -> (Δ (k,), rank)."""
    k = len(g)
    D = np.ones(k)
    if k >= 4:  # (yaw, x, y, z, per-frame yaws...): the yaw columns scaled by the lever arm
        D[0] = lever
        D[4:] = lever
    Hn = H / (D[:, None] * D[None, :])
    gn = g / D
    tr = np.trace(Hn)
    if not np.isfinite(tr) or tr <= 0:
        return np.zeros(k), 0
    lam, V = np.linalg.eigh(Hn)
    good = lam >= min_eigen * tr
    inv = np.where(good, 1.0 / np.where(good, lam, 1.0), 0.0)
    step = -(V @ (inv * (V.T @ gn)))
    return step / D, int(good.sum())


@dataclass(frozen=True)
class Alignment:
    """The solver's result for the key frame's state."""

    yaw: float
    p: np.ndarray  #: (3,)
    iterations: int
    rank: int  #: well-conditioned directions of the last step (4 = fully constrained)
    frame_yaw: np.ndarray | None = None  #: (F,) per-frame yaw offsets (rad), key frame 0
    tilt: np.ndarray | None = None  #: (2,) the key frame's roll/pitch correction (rad) about world x, y


def align(pts: WindowPoints, surf: MapSurface, yaw0: float, p0: np.ndarray, cfg: DepthRefineConfig,
          workers: int = 1) -> Alignment:
    """4-DoF Gauss-Newton ICP over the ``cfg.thresholds`` schedule from (p0, yaw0); with
    ``cfg.frame_yaw``, every other frame also gets its own yaw offset about its camera centre
    (the odometry's yaw errors, ~0.5-1.5° over a window, would otherwise bias the key frame's
    yaw), held near 0 by a prior; then, with ``cfg.structure_translation``, the translation
    again from structure matches only (coarse object hulls bias it; yaws kept)."""
    yaw, p = float(yaw0), np.asarray(p0, np.float64).copy()
    F = len(pts.frames)
    fy = np.zeros(F)
    free = [i for i in range(F) if i != pts.key_slot] if cfg.frame_yaw else []
    col = {f: 4 + i for i, f in enumerate(free)}
    tcol = 4 + len(free) if (cfg.key_tilt and pts.key_slot >= 0) else None
    tilt = np.zeros(2)
    iters, rank = 0, 0
    lever = max(float(np.sqrt(np.mean(np.sum(pts.local[:, :2] ** 2, axis=1)))) if len(pts.local) else 1.0, 0.5)
    for thr in cfg.thresholds:
        for _ in range(cfg.iterations):
            res = residuals(pts, surf, yaw, p, thr, cfg, workers, fy, tilt)
            m = res.matched
            if m.sum() < 10:
                break
            r, n, q = res.r[m], res.normal[m], res.q[m]
            v = q - p
            w = gm_weight(r, thr / 3.0) * np.where(res.structure[m], 1.0, cfg.object_weight)
            if cfg.dead_zone_jacobian:
                w = np.where(r == 0.0, 0.0, w)  # inside the band the residual is flat: no curvature
            J = np.zeros((len(r), 4 + len(free) + (2 if tcol else 0)))
            J[:, 0] = -n[:, 0] * v[:, 1] + n[:, 1] * v[:, 0]
            J[:, 1:4] = n
            if free:
                c = (rot_z(yaw) @ pts.centres.T).T + p  # frame centres in the map
                sl = pts.slot[m]
                vc = q - c[sl]
                jf = -n[:, 0] * vc[:, 1] + n[:, 1] * vc[:, 0]
                for f, k in col.items():
                    J[sl == f, k] = jf[sl == f]
            if tcol:  # key frame's points turned about world x and y through its centre p
                kk = pts.slot[m] == pts.key_slot
                J[kk, tcol] = -n[kk, 1] * v[kk, 2] + n[kk, 2] * v[kk, 1]
                J[kk, tcol + 1] = n[kk, 0] * v[kk, 2] - n[kk, 2] * v[kk, 0]
            Jw = J * w[:, None]
            H, g = Jw.T @ J, Jw.T @ r
            for f, k in col.items():  # prior: a frame's yaw offset costs a share of its own information
                lam = cfg.frame_yaw_prior * H[k, k] + 1e-9
                H[k, k] += lam
                g[k] += lam * fy[f]
            step, rank = _solve(H, g, lever, cfg.min_eigen)
            yaw = float(wrap_angle(yaw + step[0]))
            p = p + step[1:4]
            for f, k in col.items():
                fy[f] += step[k]
            if tcol:
                tilt = tilt + step[tcol:tcol + 2]
            iters += 1
            if np.max(np.abs(np.r_[step[0], step[4:]])) * lever < 1e-4 and np.linalg.norm(step[1:4]) < 1e-4:
                break
    if cfg.structure_translation:
        thr = cfg.thresholds[-1]
        for _ in range(cfg.iterations):
            res = residuals(pts, surf, yaw, p, thr, cfg, workers, fy, tilt)
            m = res.structure & res.matched
            if m.sum() < 10:
                break
            r, n = res.r[m], res.normal[m]
            w = gm_weight(r, thr / 3.0)
            if cfg.dead_zone_jacobian:
                w = np.where(r == 0.0, 0.0, w)
            Jw = n * w[:, None]
            step, _ = _solve(Jw.T @ n, Jw.T @ r, 1.0, cfg.min_eigen)
            p = p + step
            iters += 1
            if np.linalg.norm(step) < 1e-4:
                break
    return Alignment(yaw=yaw, p=p, iterations=iters, rank=min(rank, 4), frame_yaw=fy,
                     tilt=tilt if tcol else None)


# ------------------------------------------------------------------------------------------
# Acceptance and the window-level entry point


@dataclass(frozen=True)
class PoseQuality:
    """How well the window's depth fits the map at one key state (final threshold)."""

    cost: float  #: mean Geman-McClure cost in [0, 1] (unmatched points cost 1)
    inliers: float  #: share of points with |r| < inlier_threshold
    rms: float  #: RMS residual (m) of the inliers
    frame_cost: tuple  #: mean cost per used frame


def inlier_mask(r: np.ndarray, cfg: DepthRefineConfig) -> np.ndarray:
    """(N,) bool: matched and |r| < ``cfg.inlier_threshold`` (r (N,) band residuals, nan = unmatched)."""
    return np.isfinite(r) & (np.abs(np.nan_to_num(r, nan=np.inf)) < cfg.inlier_threshold)


def quality(pts: WindowPoints, surf: MapSurface, yaw: float, p: np.ndarray, cfg: DepthRefineConfig,
            workers: int = 1, frame_yaw: np.ndarray | None = None, tilt: np.ndarray | None = None) -> PoseQuality:
    thr = cfg.thresholds[-1]
    res = residuals(pts, surf, yaw, p, thr, cfg, workers, frame_yaw, tilt)
    c = gm_cost(res.r, thr / 3.0)
    inl = inlier_mask(res.r, cfg)
    fc = tuple(float(c[pts.frame == j].mean()) for j in pts.frames)
    rms = float(np.sqrt(np.mean(res.r[inl] ** 2))) if inl.any() else float("nan")
    return PoseQuality(cost=float(c.mean()) if len(c) else 1.0,
                       inliers=float(inl.mean()) if len(c) else 0.0, rms=rms, frame_cost=fc)


@dataclass(frozen=True, eq=False)
class DepthRefineSummary:
    """Outcome of the depth refinement (set on the ``refine`` snapshot)."""

    world_from_cam: np.ndarray  #: (4, 4) pose of the last frame after this stage (the input if refused)
    start_pose: np.ndarray  #: (4, 4) the pose this stage started from
    accepted: bool
    reason: str
    cost_before: float  #: robust cost (mean Geman-McClure, 0..1) at the start pose
    cost_after: float  #: at the solver's pose (also when refused)
    inliers_before: float  #: share of points within ``inlier_threshold`` of the map
    inliers_after: float
    rms_before: float  #: RMS residual (m) of the inliers
    rms_after: float
    delta_yaw_deg: float  #: the solver's correction (also when refused)
    delta_m: float
    frames_improved: float  #: share of the used frames whose cost went down
    semantic_before: float  #: mean semantic score over the window's frames (observation model)
    semantic_after: float
    points: int
    frames: tuple  #: window indices whose depth was used
    iterations: int
    rank: int
    seconds: float
    solver_pose: np.ndarray | None = None  #: (4, 4) the solver's pose (= world_from_cam when accepted); None: it did not run

    def as_dict(self) -> dict:
        """JSON-friendly fields (poses as lists)."""
        return {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else
                    list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def accept(before: PoseQuality, after: PoseQuality, dyaw_deg: float, dt: float,
           sem_before: float | None, sem_after: float | None, cfg: DepthRefineConfig) -> tuple[bool, str]:
    """The acceptance rule (module docstring): -> (accepted, reason)."""
    improved = np.mean([a < b for a, b in zip(after.frame_cost, before.frame_cost)]) if before.frame_cost else 0.0
    if abs(dyaw_deg) > cfg.max_yaw_deg:
        return False, f"yaw correction {dyaw_deg:+.2f}° > {cfg.max_yaw_deg}°"
    if dt > cfg.max_translation_m:
        return False, f"correction {dt:.3f} m > {cfg.max_translation_m} m"
    if after.inliers < cfg.min_inliers:
        return False, f"inlier share {after.inliers:.2f} < {cfg.min_inliers}"
    if after.inliers < before.inliers:
        return False, f"inlier share fell ({before.inliers:.2f} -> {after.inliers:.2f})"
    if after.cost > (1.0 - cfg.min_cost_drop) * before.cost:
        return False, f"cost {before.cost:.3f} -> {after.cost:.3f} (< {cfg.min_cost_drop:.0%} lower)"
    if improved < cfg.min_frames_improved:
        return False, f"{improved:.0%} of frames improved < {cfg.min_frames_improved:.0%}"
    if sem_before is not None and sem_after is not None and sem_after < sem_before - cfg.semantic_tolerance:
        return False, f"semantic score fell ({sem_before:.3f} -> {sem_after:.3f})"
    return True, "accepted"


def refine_depth_window(loc, start_pose: np.ndarray) -> DepthRefineSummary:
    """Refine the last frame's ``start_pose`` (4, 4) with the window's depth (module docstring).
    Pure: reads the localizer's window, map and caches; returns a frozen summary."""
    t0 = time.perf_counter()
    cfg = loc.config.depth_refine
    win = loc.window
    L = len(win)
    key = L - 1
    T0 = np.asarray(start_pose, float)
    p0, yaw0, tilt = state_from_pose(T0)
    frames = refine_frames(L, cfg)
    nan = float("nan")

    def summary(T, accepted, reason, qb=None, qa=None, dyaw=nan, dt=nan, sb=nan, sa=nan, pts=None,
                al=None, improved=nan, solved=None):
        return DepthRefineSummary(
            world_from_cam=np.asarray(T, float), start_pose=T0, accepted=accepted, reason=reason,
            cost_before=qb.cost if qb else nan, cost_after=qa.cost if qa else nan,
            inliers_before=qb.inliers if qb else nan, inliers_after=qa.inliers if qa else nan,
            rms_before=qb.rms if qb else nan, rms_after=qa.rms if qa else nan,
            delta_yaw_deg=dyaw, delta_m=dt, frames_improved=improved, semantic_before=sb, semantic_after=sa,
            points=0 if pts is None else len(pts.local), frames=() if pts is None else pts.frames,
            iterations=0 if al is None else al.iterations, rank=0 if al is None else al.rank,
            seconds=time.perf_counter() - t0, solver_pose=None if solved is None else np.asarray(solved, float))

    if win.depth_intrinsics is None or all(win.frames[j].depth is None for j in frames):
        return summary(T0, False, "no query depth")
    surf = map_surface(loc.scene, cfg.map_spacing)
    pts = window_points(win, key, frames, cfg)
    if len(pts.local) < cfg.min_points:
        return summary(T0, False, f"too few depth points ({len(pts.local)} < {cfg.min_points})", pts=pts)
    workers = loc.caster.threads
    al = align(pts, surf, yaw0, p0, cfg, workers)
    qb = quality(pts, surf, yaw0, p0, cfg, workers)
    qa = quality(pts, surf, al.yaw, al.p, cfg, workers, al.frame_yaw, al.tilt)
    dyaw = math.degrees(float(wrap_angle(al.yaw - yaw0)))
    dt = float(np.linalg.norm(al.p - p0))
    improved = float(np.mean([a < b for a, b in zip(qa.frame_cost, qb.frame_cost)]))
    T1 = pose_from_state(al.p[None], [al.yaw], tilt)[0].astype(float)
    if al.tilt is not None:  # the key frame's gravity corrected too
        T1[:3, :3] = tilt_rotation(al.tilt) @ T1[:3, :3]
    sb = sa = nan
    ok, reason = accept(qb, qa, dyaw, dt, None, None, cfg)
    if ok and cfg.semantic_check:
        rnd = loc.n_rounds - 1
        sb, sa = window_semantic(loc, [T0, T1], rnd)
        ok, reason = accept(qb, qa, dyaw, dt, sb, sa, cfg)
    return summary(T1 if ok else T0, ok, reason, qb, qa, dyaw, dt, sb, sa, pts, al, improved, solved=T1)


def refine_frames(n_frames: int, cfg: DepthRefineConfig) -> list[int]:
    """Window indices whose depth the refinement stacks: the last ``cfg.frames`` (0 = all)."""
    return list(range(max(0, n_frames - cfg.frames), n_frames)) if cfg.frames > 0 else list(range(n_frames))


# ------------------------------------------------------------------------------------------
# The points at one pose, for drawing (the explorer's refine view)

DRAW_POINTS = 3000
"""Points :func:`point_residuals` keeps by default (evenly thinned): enough to see the fit."""


@dataclass(frozen=True, eq=False)
class PointResiduals:
    """The window's depth points placed at one pose of its last frame, with their residuals."""

    points: np.ndarray  #: (n, 3) float32 map points, n <= max_points
    residual: np.ndarray  #: (n,) float32 band residual (m) at the final gate; nan where unmatched
    inlier: np.ndarray  #: (n,) bool: |residual| < inlier_threshold
    structure: np.ndarray  #: (n,) bool: matched to floor / wall / ceiling
    frame: np.ndarray  #: (n,) int32 window index of each point's frame
    total: int  #: the window's points before thinning (the summary's ``points``)
    inliers: float  #: inlier share of all ``total`` points (the summary's inliers_before at its start pose)
    gate: float  #: the final distance gate (m); a matched point has |residual| <= gate


def point_residuals(window, scene: SceneGraph, key_pose: np.ndarray, cfg: DepthRefineConfig,
                    max_points: int = DRAW_POINTS, workers: int = 1) -> PointResiduals:
    """The points the refinement aligns (the same frames, extraction and odometry chaining),
    placed with the last frame at ``key_pose`` (4, 4), and their band residuals at the final
    gate, as :func:`quality` scores them; thinned evenly to ``max_points`` after scoring. Roll
    and pitch come from the odometry, as in the solver (the ``frame_yaw`` / ``key_tilt``
    options' extra unknowns are not applied). Pure; the map's samples are cached."""
    T = np.asarray(key_pose, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"key_pose must be a finite (4, 4) pose, got shape {T.shape}")
    if int(max_points) < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    L = len(window)
    frames = refine_frames(L, cfg)
    if L == 0 or window.depth_intrinsics is None or all(window.frames[j].depth is None for j in frames):
        raise ValueError("no query depth in the window's last frames: nothing to place")
    pts = window_points(window, L - 1, frames, cfg)
    p, yaw, _ = state_from_pose(T)
    thr = cfg.thresholds[-1]
    res = residuals(pts, map_surface(scene, cfg.map_spacing), yaw, p, thr, cfg, workers)
    inl = inlier_mask(res.r, cfg)
    n = len(res.r)
    sel = np.arange(n) if n <= max_points else np.linspace(0, n - 1, int(max_points)).round().astype(np.int64)
    return PointResiduals(points=res.q[sel].astype(np.float32), residual=res.r[sel].astype(np.float32),
                          inlier=inl[sel], structure=res.structure[sel], frame=pts.frame[sel], total=n,
                          inliers=float(inl.mean()) if n else 0.0, gate=float(thr))
