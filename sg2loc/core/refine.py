"""PnP refinement of the filter pose (paper Sec. 3.6).

For each refined frame: render ``n_views`` views of the coarse map (the MLE view and distinct
non-zero yaw pans spread over ±45°, :func:`view_pans`, levelled by the known gravity), match
each with the query image, lift the render keypoints to 3D with the rendered ray ranges (a
ray-mesh intersection per pixel, vectorised), pool the 2D-3D matches of all views and solve
RANSAC PnP with pycolmap. Of the frames whose refined pose is accepted (below), the one with
the most inliers wins; its pose is carried to the last frame with the odometry. No accepted
frame: the filter pose is kept. A PnP pose must also explain the query's semantic labels over
the window about as well as the filter pose (``refine.semantic_check``), else the accepted frame
with the next most inliers is tried.

Matcher: RoMa v2 weights cannot be downloaded here, so OpenCV SIFT with a ratio test stands in
(docs/reference.md, S1). The coarse map has only flat per-vertex colours, so matches are scarce; a refined
pose is accepted only by criteria that do not depend on the image resolution (inlier ratio
and count) and a bound on the correction, else the filter pose is kept (docs/reference.md, B14).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from .config import RefineConfig
from .geometry import Intrinsics, invert, oplus, pose_from_state, ray_bundle, state_from_pose
from .raycast import RayCaster
from .window_semantics import window_semantic


@dataclass(frozen=True, eq=False)
class RefineSummary:
    """Outcome of the PnP refinement (set on the ``refine`` snapshot)."""

    world_from_cam: np.ndarray  #: (4, 4) final pose of the last frame
    accepted: bool
    best_frame: int
    inliers: int
    matches: int
    reason: str
    per_frame: tuple = ()  #: (frame, inliers, matches, accepted) per refined frame
    semantic_before: float = float("nan")  #: window mean semantic score at the filter pose
    semantic_after: float = float("nan")  #: ... at the refined pose considered (nan: check off)


@dataclass(frozen=True)
class FrameRefinement:
    world_from_cam: np.ndarray  #: (4, 4) refined pose (or the initial one if not accepted)
    inliers: int
    matches: int
    accepted: bool
    reason: str


def view_pans(n_views: int, yaw_range_deg: float) -> list[float]:
    """Yaw offsets (deg) of the rendered views: 0 (the MLE view) first, then ``n_views - 1``
    distinct non-zero pans reaching ±yaw_range_deg, evenly spaced on each side (the extra one
    of an odd count on the negative side). Paper Sec. 3.6: the MLE view and five others within
    ±45°, e.g. [0, -45, -30, -15, 22.5, 45]. A pan of 0 would render the MLE view again and
    count its matches twice."""
    if n_views < 1:
        raise ValueError(f"n_views must be >= 1, got {n_views}")
    n = n_views - 1
    neg, pos = (n + 1) // 2, n // 2
    r = float(yaw_range_deg)
    return ([0.0] + [-r * k / neg for k in range(neg, 0, -1)]
            + [r * k / pos for k in range(1, pos + 1)])


def render_view(caster: RayCaster, world_from_cam: np.ndarray, intr: Intrinsics):
    """-> (rgb (H, W, 3) uint8, range (H, W) float32 (inf = miss)) of the coarse map."""
    b = ray_bundle(intr, 1, (1, 1))
    h = caster.cast(world_from_cam[None].astype(np.float32), b, rgb=True)
    rgb = (np.clip(h.rgb[0], 0, 1) * 255).astype(np.uint8).reshape(intr.height, intr.width, 3)
    return rgb, h.range[0].reshape(intr.height, intr.width)


def _sift(max_features: int):
    return cv2.SIFT_create(nfeatures=max_features)


def match_views(query_gray: np.ndarray, render_gray: np.ndarray, cfg: RefineConfig, sift=None,
                query_features=None):
    """SIFT + ratio test. -> (query pts (M, 2), render pts (M, 2)) float64, OpenCV pixels.

    ``query_features``: the query's (keypoints, descriptors) when already computed (one
    query is matched against every rendered view of its frame)."""
    sift = sift or _sift(cfg.max_features)
    kq, dq = query_features if query_features is not None else sift.detectAndCompute(query_gray, None)
    kr, dr = sift.detectAndCompute(render_gray, None)
    if dq is None or dr is None or len(kq) < 2 or len(kr) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dq, dr, k=2)
    good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < cfg.ratio_test * n.distance]
    q = np.array([kq[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2)
    r = np.array([kr[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2)
    return q, r


def lift(points: np.ndarray, rng: np.ndarray, world_from_cam: np.ndarray, intr: Intrinsics):
    """Render keypoints (M, 2) -> world points (M', 3) and a keep mask (M,), by the range of the
    nearest pixel (bilinear would blend across depth edges)."""
    u = np.clip(np.round(points[:, 0]).astype(int), 0, intr.width - 1)
    v = np.clip(np.round(points[:, 1]).astype(int), 0, intr.height - 1)
    r = rng[v, u]
    keep = np.isfinite(r)
    d = np.column_stack([(points[:, 0] - intr.cx) / intr.fx, (points[:, 1] - intr.cy) / intr.fy,
                         np.ones(len(points))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pc = d[keep] * r[keep, None]
    T = np.asarray(world_from_cam, float)
    return pc @ T[:3, :3].T + T[:3, 3], keep


def refine_frame(caster: RayCaster, query_rgb: np.ndarray, intr: Intrinsics,
                 world_from_cam: np.ndarray, cfg: RefineConfig, seed: int = 0) -> FrameRefinement:
    """Refine one frame's pose from rendered views (see module docstring)."""
    T0 = np.asarray(world_from_cam, float)
    scale = cfg.render_scale
    ri = intr if scale == 1.0 else intr.scaled(round(intr.width * scale), round(intr.height * scale))
    q = query_rgb if ri.width == query_rgb.shape[1] else cv2.resize(query_rgb, (ri.width, ri.height), interpolation=cv2.INTER_AREA)
    qg = cv2.cvtColor(np.ascontiguousarray(q), cv2.COLOR_RGB2GRAY)
    xyz, yaw, tilt = state_from_pose(T0)
    pans = view_pans(cfg.n_views, cfg.yaw_range_deg)
    sift = _sift(cfg.max_features)
    query_features = sift.detectAndCompute(qg, None)  # once per frame, not once per view
    p2, p3 = [], []
    for pan in pans:
        Tv = pose_from_state(xyz[None], [yaw + np.radians(pan)], tilt)[0].astype(float)
        rgb, rng = render_view(caster, Tv, ri)
        rq, rr = match_views(qg, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cfg, sift, query_features)
        if len(rq) == 0:
            continue
        w, keep = lift(rr, rng, Tv, ri)
        p2.append(rq[keep])
        p3.append(w)
    n = int(sum(len(a) for a in p2))
    if n < max(6, cfg.min_inliers):
        return FrameRefinement(T0, 0, n, False, f"too few matches ({n})")
    pts2 = np.concatenate(p2) + 0.5  # COLMAP puts pixel centres at +0.5
    pts3 = np.concatenate(p3)
    import pycolmap  # here, not at the top: the localizer imports this module, PnP alone needs it (0.2 s)

    cam = pycolmap.Camera(model="PINHOLE", width=ri.width, height=ri.height,
                          params=[ri.fx, ri.fy, ri.cx + 0.5, ri.cy + 0.5])
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = cfg.max_reproj_error_px * scale
    opts.ransac.random_seed = int(seed)
    res = pycolmap.estimate_and_refine_absolute_pose(pts2, pts3, cam, opts)
    if res is None:
        return FrameRefinement(T0, 0, n, False, "PnP found no pose")
    inl = int(res["num_inliers"])
    cfw = res["cam_from_world"]
    M = np.eye(4)
    M[:3, :4] = cfw.matrix()
    T = invert(M)
    moved = float(np.linalg.norm(T[:3, 3] - T0[:3, 3]))
    if inl < cfg.min_inliers:
        return FrameRefinement(T0, inl, n, False, f"{inl} inliers < {cfg.min_inliers}")
    if inl < cfg.min_inlier_ratio * n:
        return FrameRefinement(T0, inl, n, False, f"inlier ratio {inl / n:.2f} < {cfg.min_inlier_ratio}")
    if moved > cfg.max_correction_m:
        return FrameRefinement(T0, inl, n, False, f"correction {moved:.2f} m > {cfg.max_correction_m} m")
    return FrameRefinement(T, inl, n, True, "accepted")


def refine_window(loc, state):
    """Refine the localizer's final MLE over its window (paper: every frame, MLE carried back
    through the odometry; keep the accepted frame with the most inliers). -> RefineSummary."""
    cfg = loc.config.refine
    win = loc.window
    L = len(win)
    last = np.asarray(state.round_mles[-1], float)
    xyz_l, yaw_l, _ = state_from_pose(last)
    frames = list(range(L)) if cfg.frames == "all" else [L - 1]

    def one(j: int) -> FrameRefinement:
        if j == L - 1:
            Tj = last
        else:
            xj, yj = oplus(xyz_l[None], np.array([yaw_l]), win.motion_between(L - 1, j))
            Tj = pose_from_state(xj, yj, win.tilt(j))[0].astype(float)
        return refine_frame(loc.caster, win.frames[j].rgb, win.intrinsics, Tj, cfg, seed=loc.config.seed + j)

    # Frames are independent (own SIFT, seeded RANSAC): refine them on the caster's number of
    # threads (OpenCV and the Embree renders release the GIL); results are taken in frame order.
    workers = min(len(frames), loc.caster.threads)
    if workers > 1:
        with ThreadPoolExecutor(workers) as pool:
            results = list(pool.map(one, frames))
    else:
        results = [one(j) for j in frames]
    per = [(j, fr.inliers, fr.matches, fr.accepted) for j, fr in zip(frames, results)]
    # Accepted frames, most inliers first (ties: the earlier frame, as before).
    order = sorted((k for k, fr in enumerate(results) if fr.accepted), key=lambda k: -results[k].inliers)
    if not order:
        reasons = "; ".join(f"frame {j}: {m} matches, {i} inliers" for j, i, m, _ in per[-3:])
        return RefineSummary(world_from_cam=last, accepted=False, best_frame=-1, inliers=0,
                             matches=int(sum(p[2] for p in per)), reason=f"kept filter pose ({reasons})",
                             per_frame=tuple(per))
    # Carry the refined pose of frame j to the last frame with the full odometry motion.
    O = [np.asarray(f.odom_from_cam, float) for f in win.frames]
    carried = [results[k].world_from_cam @ invert(O[frames[k]]) @ O[L - 1] for k in order]
    sem_before = sem_after = float("nan")
    chosen = 0
    if cfg.semantic_check:
        sem = window_semantic(loc, [last] + carried, loc.n_rounds - 1)
        sem_before = sem[0]
        ok = [i for i in range(len(carried)) if sem[1 + i] >= sem_before - cfg.semantic_tolerance]
        if not ok:
            best = results[order[0]]
            return RefineSummary(
                world_from_cam=last, accepted=False, best_frame=-1, inliers=0,
                matches=int(sum(p[2] for p in per)), per_frame=tuple(per), semantic_before=sem_before,
                semantic_after=sem[1],
                reason=(f"kept filter pose (PnP of frame {frames[order[0]]}: {best.inliers} inliers, but the "
                        f"semantic score fell {sem_before:.3f} -> {sem[1]:.3f}"
                        + (f"; {len(carried) - 1} other accepted frames too" if len(carried) > 1 else "") + ")"))
        chosen = ok[0]
        sem_after = sem[1 + chosen]
    k = order[chosen]
    fr = results[k]
    reason = fr.reason
    if cfg.semantic_check:
        reason += f" (semantic {sem_before:.3f} -> {sem_after:.3f}"
        reason += f"; {chosen} frame(s) with more inliers lowered it)" if chosen else ")"
    return RefineSummary(world_from_cam=carried[chosen], accepted=True, best_frame=frames[k], inliers=fr.inliers,
                         matches=fr.matches, reason=reason, per_frame=tuple(per),
                         semantic_before=sem_before, semantic_after=sem_after)
