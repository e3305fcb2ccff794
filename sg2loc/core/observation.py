"""The observation model: semantic, depth and SSIM colour scores and the combined likelihood.

Query-side work (similarity table, depth and colour sampled at the rays) is done once per
frame and stride in :func:`prepare_frame`; :func:`score_poses` then casts the coarse map from
every particle in chunks and scores each chunk on the caster's thread pool.

Scores (paper Sec. 3.3-3.4):
- semantic s   = (1/P) Σ_p (1 + cos(ê_p, e_pred(p))) · [pred(p) == raycast(p)]  in [0, 2]
- depth   s_d  = 1 - mean_r |Z_render(r) - Z_query(r)|  over rays with valid query depth
  ("reference" mode: 2 (1 - min(mean clip(|.|, cap), cap) / cap), in [0, 2])
- colour  s_i  = rgb_scale · clip(SSIM(render, query), 0, 1), misses excluded
- L = exp(-(s_max - (λ0 s + λ1 s_d + λ2 s_i))² / 2σ²), kept as a log-likelihood.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from . import kernels
from .config import ObservationConfig
from .encoders import PatchEmbeddings
from .geometry import Intrinsics, RayBundle
from .raycast import RayCaster, patch_labels

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


@dataclass(frozen=True, eq=False)
class FrameObservation:
    """Query-side quantities of one frame at one ray bundle."""

    bundle: RayBundle
    sims: np.ndarray  #: (P, O) float32 cosine similarity patch x map object
    pred: np.ndarray  #: (P,) int32 top-1 object index, -1 where the encoder saw nothing
    pred_sim: np.ndarray  #: (P,) float32 1 + top-1 cosine, 0 where invalid
    valid: np.ndarray  #: (P,) bool
    depth: np.ndarray | None  #: (R,) float32 query Z-depth at each ray, nan = no valid depth
    rgb: np.ndarray  #: (rows, cols, C) float32 query colour area-averaged to the ray cells
    ssim_gray: bool
    ssim_window: int = 7
    rgb_mean: np.ndarray | None = None  #: (rows-2h, cols-2h, C) box mean of the query (valid region)
    rgb_var: np.ndarray | None = None  #: same shape: corrected box variance of the query

    @functools.cached_property
    def depth_support(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(ray indices (S,) int64, query Z-depth (S,), z-factor (S,)) of the rays with valid
        query depth, once per frame and stride; None without query depth."""
        if self.depth is None:
            return None
        idx = np.flatnonzero(np.isfinite(self.depth))
        return idx, self.depth[idx], self.bundle.z_factor[idx]

    @functools.cached_property
    def kernel_inputs(self) -> dict:
        """The query side as the compiled kernels take it (sg2loc/core/kernels.py), once per
        frame and stride: C-contiguous, writable arrays of fixed dtypes (numba compiles one
        machine-code version per argument type, so every call must pass the same types)."""
        b = self.bundle

        def arr(a, dt):
            return np.array(a, dtype=dt, order="C", copy=True)

        out = {"patch_order": arr(b.patch_order, np.int64),
               "patch_start": arr(np.concatenate([[0], np.cumsum(b.patch_counts)]), np.int64),
               "pred": arr(self.pred, np.int32), "pred_sim": arr(self.pred_sim, np.float32),
               "sims": arr(self.sims, np.float32), "valid": arr(self.valid, np.bool_),
               "rgb": arr(self.rgb, np.float32)}
        if self.depth_support is not None:
            idx, qd, zf = self.depth_support
            out.update(depth_idx=arr(idx, np.int64), depth_q=arr(qd, np.float32), depth_zf=arr(zf, np.float32))
        return out

    def box_moments(self, window: int) -> tuple[np.ndarray, np.ndarray]:
        """The query's SSIM box mean and corrected variance (rows-2h, cols-2h, C) at ``window``:
        the precomputed ones when the window matches, else computed as :func:`ssim_score` does."""
        if self.rgb_mean is not None and self.ssim_window == window:
            return self.rgb_mean, self.rgb_var
        y = self.rgb
        my = _box(y[None], window)[0]
        syy = (_box((y * y)[None], window)[0] - my * my) * (window * window / (window * window - 1.0))
        return my, syy


@dataclass(frozen=True, eq=False)
class Scores:
    """Per-particle score terms (N,) float32; absent terms are None."""

    semantic: np.ndarray
    depth: np.ndarray | None
    rgb: np.ndarray | None
    combined: np.ndarray
    log_likelihood: np.ndarray
    s_max: float


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 1) luminance (BT.601)."""
    return (rgb[..., :1] * 0.299 + rgb[..., 1:2] * 0.587 + rgb[..., 2:3] * 0.114).astype(np.float32)


# uint8 -> float32 in [0, 1] by table: the same values as ``np.float32(v) / 255.0`` (the table is
# that expression), at a tenth of the cost (3.5 ms -> 0.3 ms a 640 x 360 frame, once per frame
# and stride: about a tenth of a teaching update).
_UNIT_LUT = np.arange(256, dtype=np.float32) / 255.0


def unit_rgb(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) image -> float32 in [0, 1] (uint8 / 255; other dtypes as float32 / 255)."""
    rgb = np.asarray(rgb)
    if rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] <= 4:
        return cv2.LUT(np.ascontiguousarray(rgb), _UNIT_LUT)
    return np.asarray(rgb, np.float32) / 255.0


def _cell_average(img: np.ndarray, bundle: RayBundle) -> np.ndarray:
    """Area-average an image (H', W', C) onto the bundle's cell grid (rows, cols, C).

    The cells (centred, margins split evenly) are mapped to the image by scale, so the query
    may have another resolution than the one the bundle was made for.
    """
    H, W = img.shape[:2]
    sx, sy = W / bundle.width, H / bundle.height
    x0 = (bundle.width - bundle.cols * bundle.stride) / 2 * sx
    y0 = (bundle.height - bundle.rows * bundle.stride) / 2 * sy
    x1, y1 = x0 + bundle.cols * bundle.stride * sx, y0 + bundle.rows * bundle.stride * sy
    i0, j0 = int(round(y0)), int(round(x0))
    i1, j1 = max(i0 + 1, int(round(y1))), max(j0 + 1, int(round(x1)))
    crop = np.ascontiguousarray(img[i0:i1, j0:j1], dtype=np.float32)
    out = cv2.resize(crop, (bundle.cols, bundle.rows), interpolation=cv2.INTER_AREA)
    return out.reshape(bundle.rows, bundle.cols, -1)


def sample_depth(depth: np.ndarray, depth_intr: Intrinsics, bundle: RayBundle) -> np.ndarray:
    """Query Z-depth (R,) at each ray, hole-aware box average over the ray's cell footprint.

    The ray direction is projected with the *depth* intrinsics (registered depth, shared
    optical centre), so a depth image of another size or K is sampled at the right place
    (docs/reference.md, B4). Invalid (0) pixels are excluded; rays whose footprint is less than
    half valid get nan.
    """
    d = np.asarray(depth, np.float32)
    valid = (d > 1e-3).astype(np.float32)
    H, W = d.shape
    dirs = bundle.dirs_cam
    u = depth_intr.fx * dirs[:, 0] / dirs[:, 2] + depth_intr.cx
    v = depth_intr.fy * dirs[:, 1] / dirs[:, 2] + depth_intr.cy
    half_u = max(0.5, bundle.stride * depth_intr.width / bundle.width / 2)
    half_v = max(0.5, bundle.stride * depth_intr.height / bundle.height / 2)
    # Integral images (H+1, W+1): the sum over rows [a, b) is S[b] - S[a].
    Sd = cv2.integral(d * valid, sdepth=cv2.CV_64F)
    Sv = cv2.integral(valid, sdepth=cv2.CV_64F)
    # Pixel i is in the box when its centre lies in [u - half, u + half): indices [a, b).
    a_u = np.clip(np.ceil(u - half_u), 0, W - 1).astype(np.int64)
    b_u = np.clip(np.ceil(u + half_u), a_u + 1, W).astype(np.int64)
    a_v = np.clip(np.ceil(v - half_v), 0, H - 1).astype(np.int64)
    b_v = np.clip(np.ceil(v + half_v), a_v + 1, H).astype(np.int64)

    def box(S):
        return S[b_v, b_u] - S[a_v, b_u] - S[b_v, a_u] + S[a_v, a_u]

    area = np.maximum((b_u - a_u) * (b_v - a_v), 1)
    nv = box(Sv)
    mean = box(Sd) / np.maximum(nv, 1e-9)
    out = np.where(nv / area >= 0.5, mean, np.nan).astype(np.float32)
    return out


def prepare_frame(emb: PatchEmbeddings, object_embeddings: np.ndarray, bundle: RayBundle,
                  rgb: np.ndarray, depth: np.ndarray | None, depth_intr: Intrinsics | None,
                  cfg: ObservationConfig) -> FrameObservation:
    """Everything query-side that the per-particle scoring needs, once per frame and bundle."""
    if emb.embeddings.shape[0] != bundle.n_patches:
        raise ValueError(f"encoder gives {emb.embeddings.shape[0]} patches but the bundle has "
                         f"{bundle.n_patches}; patch grids differ")
    if cfg.backend == "torch":
        import torch

        dev = torch_device()
        sims = (torch.as_tensor(emb.embeddings, device=dev) @ torch.as_tensor(object_embeddings, device=dev).T)
        sims = sims.float().cpu().numpy()
    else:
        sims = (emb.embeddings @ object_embeddings.T).astype(np.float32)  # (P, O) once per frame
    pred = np.where(emb.valid, sims.argmax(1), -1).astype(np.int32)
    pred_sim = np.where(emb.valid, 1.0 + sims.max(1), 0.0).astype(np.float32)
    q = _cell_average(unit_rgb(rgb), bundle)
    if cfg.ssim_gray:
        q = to_gray(q)
    qd = None
    if depth is not None and depth_intr is not None and cfg.lambda_depth > 0:
        qd = sample_depth(depth, depth_intr, bundle)
    # The query's SSIM moments are the same for every particle: once per frame.
    my = syy = None
    w = cfg.ssim_window
    if bundle.rows >= w and bundle.cols >= w:
        my = _box(q[None], w)[0]
        syy = (_box((q * q)[None], w)[0] - my * my) * (w * w / (w * w - 1.0))
    return FrameObservation(bundle=bundle, sims=sims, pred=pred, pred_sim=pred_sim,
                            valid=emb.valid, depth=qd, rgb=q, ssim_gray=cfg.ssim_gray,
                            ssim_window=w, rgb_mean=my, rgb_var=syy)


def _box(a: np.ndarray, window: int) -> np.ndarray:
    """Box mean over window x window, valid region. (N, rows, cols, C) -> (N, rows-2h, cols-2h, C).

    The N images are stacked vertically so one cv2.blur call filters them all; the rows next to
    a seam (within h of an image's border) are cropped away, so the result is exact."""
    N, rows, cols = a.shape[:3]
    h = window // 2
    a2 = np.ascontiguousarray(a.reshape(N * rows, cols, -1), dtype=np.float32)
    b = cv2.blur(a2, (window, window), borderType=cv2.BORDER_REFLECT)
    return b.reshape(N, rows, cols, -1)[:, h:rows - h, h:cols - h]


def _full_windows(hit: np.ndarray, window: int) -> np.ndarray:
    """(N, rows, cols) bool -> (N, rows-2h, cols-2h) bool: the window x window box holds no miss.

    A window x window erosion of the stacked uint8 mask (the same as "box mean of the hit mask == 1", at a
    fraction of a float box filter's cost); rows next to a seam are cropped as in _box."""
    N, rows, cols = hit.shape
    h = window // 2
    m = np.ascontiguousarray(hit, dtype=bool).view(np.uint8).reshape(N * rows, cols)
    e = cv2.erode(m, np.ones((window, window), np.uint8), borderType=cv2.BORDER_REFLECT)
    return e.reshape(N, rows, cols)[:, h:rows - h, h:cols - h].astype(bool)


# ------------------------------------------------------------------------------------------
# Terms


def semantic_score(labels: np.ndarray, obs: FrameObservation, top1: bool = True) -> np.ndarray:
    """labels (N, P) ray-cast object index per patch (-1 none/mixed) -> (N,) in [0, 2]."""
    P = labels.shape[1]
    if top1:
        match = (labels == obs.pred[None, :]) & (labels >= 0)
        return (match * obs.pred_sim[None, :]).sum(1).astype(np.float32) / P
    ok = (labels >= 0) & obs.valid[None, :]
    s = 1.0 + obs.sims[np.arange(P)[None, :], np.maximum(labels, 0)]
    return (np.where(ok, s, 0.0).sum(1) / P).astype(np.float32)


def depth_score(ranges: np.ndarray, obs: FrameObservation, cfg: ObservationConfig) -> np.ndarray:
    """ranges (N, R) ray ranges (inf = miss) -> (N,) depth score (see module docstring)."""
    idx, qd, zf = obs.depth_support
    if len(idx) == 0:
        return np.zeros(len(ranges), np.float32)
    z = (ranges if len(idx) == ranges.shape[1] else np.take(ranges, idx, axis=1)) * zf[None, :]  # range -> Z
    z -= qd[None, :]
    err = np.abs(z, out=z)
    np.copyto(err, np.float32(cfg.depth_cap), where=~np.isfinite(err))  # a miss counts as the cap
    if cfg.depth_mode == "reference":
        e = np.minimum(err, cfg.depth_cap).mean(1)
        return (2.0 * (1.0 - np.minimum(e, cfg.depth_cap) / cfg.depth_cap)).astype(np.float32)
    return (1.0 - err.mean(1)).astype(np.float32)


def ssim_score(render: np.ndarray, hit: np.ndarray, obs: FrameObservation, window: int) -> np.ndarray:
    """Mean SSIM (N,) of renders (N, rows, cols, C) against the query, misses excluded,
    clipped to [0, 1] (paper Sec. 3.4: the colour score lies in [0, 1]; an anti-correlated
    render scores 0, not a negative value).

    Box window, valid region (windows touching a miss or the border are left out), sample
    variance correction w²/(w²-1), C1 = 0.01², C2 = 0.03²; channel mean. Images are stacked
    vertically so one cv2.blur call filters the whole chunk; rows next to a seam are cropped.
    Intermediates are updated in place on contiguous crops (same arithmetic and values as
    the plain formula).
    """
    N, rows, cols, C = render.shape
    if rows < window or cols < window:
        return np.zeros(N, np.float32)
    y = obs.rgb
    if obs.rgb_mean is not None and obs.ssim_window == window:
        my, syy = obs.rgb_mean[None], obs.rgb_var[None]
    else:
        my = _box(y[None], window)
        syy = (_box((y * y)[None], window) - my * my) * (window * window / (window * window - 1.0))
    corr = np.float32(window * window / (window * window - 1.0))
    x = np.asarray(render, np.float32)
    # Contiguous crops: the in-place updates below then run on dense arrays (3-4x faster
    # than on strided views); same operations in the same order as the plain formula.
    mx = np.ascontiguousarray(_box(x, window))
    full = _full_windows(hit, window)
    mxmx = mx * mx
    mxmy = mx * my
    sxx = np.subtract(_box(x * x, window), mxmx)  # reads the crop, writes a dense array
    sxx *= corr
    sxy = np.subtract(_box(x * y[None], window), mxmy)
    sxy *= corr
    # num = (2 mx my + C1)(2 sxy + C2) into mxmy; den = (mx² + my² + C1)(sxx + syy + C2) into mxmx
    mxmy *= 2
    mxmy += SSIM_C1
    sxy *= 2
    sxy += SSIM_C2
    mxmy *= sxy
    mxmx += my * my
    mxmx += SSIM_C1
    sxx += syy
    sxx += SSIM_C2
    mxmx *= sxx
    ssim = np.divide(mxmy, mxmx, out=mxmy)
    if C == 3:  # the channel mean, as np.mean sums 3 values: (s0 + s1) + s2, then / 3
        ssim = (ssim[..., 0] + ssim[..., 1] + ssim[..., 2]) / np.float32(3)
    else:
        ssim = ssim.mean(-1)
    n = full.sum((1, 2))
    mean = np.where(n > 0, (ssim * full).sum((1, 2)) / np.maximum(n, 1), 0.0)
    return np.clip(mean, 0.0, 1.0).astype(np.float32)


def torch_device():
    """The torch device of the "torch" backend: CUDA when available, else the CPU."""
    import torch

    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def ssim_score_torch(render: np.ndarray, hit: np.ndarray, obs: FrameObservation, window: int,
                     device=None) -> np.ndarray:
    """:func:`ssim_score` in torch (``observation.backend = "torch"``): box means by
    ``avg_pool2d`` (stride 1, no padding = the valid region), the mask by a min-pool of the
    hit mask, the mean clipped to [0, 1]. On ``device`` (default :func:`torch_device`); same
    values up to rounding."""
    import torch
    import torch.nn.functional as F

    N, rows, cols, C = render.shape
    if rows < window or cols < window:
        return np.zeros(N, np.float32)
    dev = device or torch_device()
    x = torch.as_tensor(np.ascontiguousarray(render, np.float32), device=dev).permute(0, 3, 1, 2)
    y = torch.as_tensor(np.ascontiguousarray(obs.rgb, np.float32), device=dev).permute(2, 0, 1)[None]
    corr = window * window / (window * window - 1.0)

    def box(a):
        return F.avg_pool2d(a, window, stride=1)

    my, mx = box(y), box(x)
    syy = (box(y * y) - my * my) * corr
    sxx = (box(x * x) - mx * mx) * corr
    sxy = (box(x * y) - mx * my) * corr
    ssim = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2))
    ssim = ssim.mean(1)
    h = torch.as_tensor(np.ascontiguousarray(hit, np.float32), device=dev)[:, None]
    full = (-F.max_pool2d(-h, window, stride=1))[:, 0] > 0.5  # no miss in the window
    n = full.sum((1, 2))
    s = torch.where(n > 0, (ssim * full).sum((1, 2)) / n.clamp(min=1), torch.zeros_like(n, dtype=ssim.dtype))
    return s.clamp(0.0, 1.0).float().cpu().numpy()


def s_max_of(cfg: ObservationConfig, has_depth: bool) -> float:
    if cfg.s_max is not None:
        return float(cfg.s_max)
    dmax = 2.0 if cfg.depth_mode == "reference" else 1.0
    return (2.0 * cfg.lambda_semantic + (dmax * cfg.lambda_depth if has_depth else 0.0)
            + cfg.rgb_scale * cfg.lambda_rgb)


def combine(sem: np.ndarray, dep: np.ndarray | None, rgb: np.ndarray | None,
            cfg: ObservationConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """-> (weighted score (N,), log-likelihood (N,), s_max)."""
    s = cfg.lambda_semantic * sem.astype(np.float64)
    if dep is not None and cfg.lambda_depth > 0:
        s = s + cfg.lambda_depth * dep
    if rgb is not None and cfg.lambda_rgb > 0:
        s = s + cfg.lambda_rgb * rgb
    smax = s_max_of(cfg, dep is not None)
    if cfg.depth_mode == "reference":
        s = np.clip(s, 0.0, smax)  # the reference clips the sum to [0, s_max]
    loglik = -((smax - s) ** 2) / (2.0 * cfg.sigma ** 2)
    return s.astype(np.float32), loglik, smax


# ------------------------------------------------------------------------------------------
# Per-particle scoring


def score_poses(caster: RayCaster, world_from_cam: np.ndarray, obs: FrameObservation,
                cfg: ObservationConfig, n_objects: int, chunk: int | None = None,
                keep_labels: bool = False, timings: dict | None = None) -> tuple[Scores, np.ndarray | None]:
    """Ray-cast every pose (N, 4, 4) and score it. -> (Scores, patch labels (N, P) or None).

    Poses are cast and scored in chunks (``chunk`` particles, default
    ``caster.update_chunk(rays)``: about 33k rays, so the working set stays in cache at any
    stride) on the caster's threads. On a flat-coloured map (``caster.flat_colors``) the
    render is a lookup of the hit object's colour (or luminance) table.

    ``timings`` (if given) receives the thread-seconds spent per stage ("raycast", "semantic",
    "depth", "ssim", summed over the worker threads) and the wall time ("score_wall").
    """
    import threading
    import time

    t_wall = time.perf_counter()
    stage = {"raycast": 0.0, "semantic": 0.0, "depth": 0.0, "ssim": 0.0}
    lock = threading.Lock()
    T = np.asarray(world_from_cam, np.float32)
    N = len(T)
    b = obs.bundle
    use_rgb = cfg.lambda_rgb > 0
    use_depth = obs.depth is not None and cfg.lambda_depth > 0
    sem = np.zeros(N, np.float32)
    dep = np.zeros(N, np.float32) if use_depth else None
    col = np.zeros(N, np.float32) if use_rgb else None
    labels_out = np.zeros((N, b.n_patches), np.int32) if keep_labels else None
    table = caster.flat_colors
    if table is not None and obs.ssim_gray:
        table = to_gray(table)  # per object: the same values as to_gray of the gathered render
    cast_rgb = use_rgb and table is None
    compiled = kernels.resolve(cfg.kernels) == "numba"
    # The compiled SSIM unless torch's is asked for; only when every term is compiled does
    # scoring release the GIL, so both threads may score at once.
    compiled_ssim = compiled and cfg.backend != "torch"
    kin = obs.kernel_inputs if compiled else None
    if compiled:
        kernels.warm_up()  # a no-op once done (or loaded from the cache: docs/performance.md)
    if chunk is None:
        chunk = caster.update_chunk(b.n_rays)

    def add(name: str, t0: float) -> float:
        now = time.perf_counter()
        with lock:
            stage[name] += now - t0
        return now

    def cast(a: int, e: int):
        t0 = time.perf_counter()
        hits = caster.cast_chunk(T[a:e], b, rgb=cast_rgb)
        add("raycast", t0)
        return hits

    if compiled_ssim and use_rgb and b.rows >= cfg.ssim_window and b.cols >= cfg.ssim_window:
        my, syy = obs.box_moments(cfg.ssim_window)
        # channel-major (C, rows-2h, cols-2h): the kernel walks contiguous rows of one channel
        k_my, k_syy = (np.array(np.moveaxis(m, -1, 0), np.float32, order="C") for m in (my, syy))
        C = k_my.shape[0]
        k_table = np.array(table, np.float32, order="C") if table is not None else np.zeros((1, C), np.float32)
        k_no_render = np.zeros((1, 1, C), np.float32)  # the render argument when the table is used
    depth_cap32 = np.float32(cfg.depth_cap)

    def score_compiled(a: int, e: int, hits) -> None:
        t = [time.perf_counter()]

        def lap(name):
            t[0] = add(name, t[0])

        mesh = _kernel_array(hits.mesh_index, np.int32)
        lab = labels_out[a:e] if labels_out is not None else np.empty((e - a, b.n_patches), np.int32)
        kernels.labels_semantic(mesh, kin["patch_order"], kin["patch_start"], n_objects,
                                float(cfg.patch_min_fraction), kin["pred"], kin["pred_sim"], kin["sims"],
                                kin["valid"], bool(cfg.semantic_top1), lab, sem[a:e])
        lap("semantic")
        if dep is not None:
            if len(kin["depth_idx"]) == 0:
                dep[a:e] = 0.0
            else:
                kernels.depth_scores(_kernel_array(hits.range, np.float32), kin["depth_idx"], kin["depth_q"],
                                     kin["depth_zf"], depth_cap32, cfg.depth_mode == "reference", dep[a:e])
            lap("depth")
        if col is not None:
            if not compiled_ssim:
                col[a:e] = cfg.rgb_scale * _ssim_numpy(a, e, hits)
            elif b.rows < cfg.ssim_window or b.cols < cfg.ssim_window:
                col[a:e] = 0.0
            else:
                render = (k_no_render if table is not None
                          else _kernel_array(_render_of(a, e, hits).reshape(e - a, b.n_rays, C), np.float32))
                kernels.ssim_scores(mesh, k_table, render, table is not None, b.rows, b.cols, kin["rgb"],
                                    k_my, k_syy, int(cfg.ssim_window), col[a:e])
                if cfg.rgb_scale != 1.0:
                    col[a:e] *= np.float32(cfg.rgb_scale)  # as rgb_scale * ssim: float32 product
            lap("ssim")

    def _render_of(a: int, e: int, hits) -> np.ndarray:
        if table is not None:
            return np.take(table, hits.mesh_index, axis=0, mode="wrap").reshape(e - a, b.rows, b.cols, -1)
        img = hits.rgb.reshape(e - a, b.rows, b.cols, 3)
        return to_gray(img) if obs.ssim_gray else img

    def _ssim_numpy(a: int, e: int, hits) -> np.ndarray:
        img = _render_of(a, e, hits)
        hit = (hits.mesh_index >= 0).reshape(e - a, b.rows, b.cols)
        ssim = ssim_score_torch if cfg.backend == "torch" else ssim_score
        return ssim(img, hit, obs, cfg.ssim_window)

    def score(a: int, e: int, hits) -> None:
        t = [time.perf_counter()]

        def lap(name):
            t[0] = add(name, t[0])

        lab = patch_labels(hits.mesh_index, b, n_objects, cfg.patch_min_fraction)
        sem[a:e] = semantic_score(lab, obs, cfg.semantic_top1)
        if labels_out is not None:
            labels_out[a:e] = lab
        lap("semantic")
        if dep is not None:
            dep[a:e] = depth_score(hits.range, obs, cfg)
            lap("depth")
        if col is not None:
            col[a:e] = cfg.rgb_scale * _ssim_numpy(a, e, hits)
            lap("ssim")

    if compiled:
        caster.cast_and_score(cast, score_compiled, N, chunk, concurrent=compiled_ssim or not use_rgb)
    else:
        caster.cast_and_score(cast, score, N, chunk)
    if timings is not None:
        timings.update(stage)
        timings["score_wall"] = time.perf_counter() - t_wall
    combined, loglik, smax = combine(sem, dep, col, cfg)
    return Scores(semantic=sem, depth=dep, rgb=col, combined=combined, log_likelihood=loglik,
                  s_max=smax), labels_out


def _kernel_array(a: np.ndarray, dtype) -> np.ndarray:
    """``a`` as the kernels take it: C-contiguous, writable, of ``dtype`` (a copy only when
    needed; a read-only array would make numba compile another version)."""
    if a.dtype == dtype and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=dtype, order="C", copy=True)


CASCADE_MIN_KEEP = 64  #: the cascade re-scores at least this many particles at the fine stride
#: With ``rounds.cascade_mass``: how far (in log-likelihood) below the lowest re-scored particle
#: the particles left at the coarse stride are put (a weight ratio of e^-50 ~ 2e-22).
CASCADE_DROP = 50.0


def score_poses_cascade(caster: RayCaster, world_from_cam: np.ndarray, obs: FrameObservation,
                        coarse: FrameObservation, cfg: ObservationConfig, n_objects: int, keep: float,
                        log_w: np.ndarray | None = None, timings: dict | None = None,
                        mass: float | None = None) -> Scores:
    """Coarse-to-fine scoring of one update (``rounds.cascade_stride``, off in the paper preset).

    Every pose (N, 4, 4) is scored with the ``coarse`` observation's rays; the best
    ``keep`` fraction (at least CASCADE_MIN_KEEP) by prior log-weight ``log_w`` (N,) + coarse
    log-likelihood is cast and scored again with ``obs``'s (finer) rays, and the others keep
    their coarse terms. With ``mass`` (``rounds.cascade_mass``) the best are instead the fewest
    holding that share of the coarse posterior (at least CASCADE_MIN_KEEP), and the others get
    a log-likelihood CASCADE_DROP below the lowest re-scored one: a negligible weight, so no
    particle scored only at the coarse stride can become the MLE. -> Scores over all N,
    combined as in :func:`score_poses`. ``timings`` gets the stage thread-seconds of both
    passes, summed.
    """
    T = np.asarray(world_from_cam, np.float32)
    N = len(T)
    k = int(min(N, max(CASCADE_MIN_KEEP, int(np.ceil(keep * N)))))
    if (k >= N and mass is None) or N <= CASCADE_MIN_KEEP or (mass is not None and mass >= 1.0):
        # every particle would be re-scored: the coarse pass buys nothing
        return score_poses(caster, T, obs, cfg, n_objects, timings=timings)[0]
    tc: dict = {}
    sc, _ = score_poses(caster, T, coarse, cfg, n_objects, timings=tc)
    tf: dict = {}
    prio = sc.log_likelihood + (0.0 if log_w is None else np.asarray(log_w, float))
    if mass is None:
        sel = np.sort(np.argpartition(-prio, k - 1)[:k])
    else:
        order = np.argsort(-prio, kind="stable")
        p = np.exp(prio[order] - prio[order[0]])
        k = int(np.searchsorted(np.cumsum(p) / p.sum(), mass) + 1)
        sel = np.sort(order[:min(N, max(CASCADE_MIN_KEEP, k))])
    fine, _ = score_poses(caster, T[sel], obs, cfg, n_objects, timings=tf)
    terms = []
    for a, b in ((sc.semantic, fine.semantic), (sc.depth, fine.depth), (sc.rgb, fine.rgb)):
        if a is not None:
            a = a.copy()
            a[sel] = b
        terms.append(a)
    sem, dep, col = terms
    if timings is not None:
        for d in (tc, tf):
            for name, v in d.items():
                timings[name] = timings.get(name, 0.0) + v
        timings["cascade_rescored"] = float(len(sel))
    combined, loglik, smax = combine(sem, dep, col, cfg)
    if mass is not None and len(sel) < N:
        rest = np.ones(N, bool)
        rest[sel] = False
        loglik[rest] = loglik[sel].min() - CASCADE_DROP
    return Scores(semantic=sem, depth=dep, rgb=col, combined=combined, log_likelihood=loglik, s_max=smax)
