"""Depth registration: a depth image in its own camera -> Z-depth in the colour camera's optical
centre (docs/reference.md); the library then samples it with its own intrinsics.
"""

from __future__ import annotations

import numpy as np

from sg2loc.core.geometry import Intrinsics


def register_depth(depth: np.ndarray, K_depth: Intrinsics, K_target: Intrinsics,
                   target_from_depth: np.ndarray | None = None, metres_per_unit: float = 0.001) -> np.ndarray:
    """Re-project a Z-depth image (``metres_per_unit``: 0.001 for mm; 0 = invalid) from the depth camera into a camera
    with intrinsics ``K_target`` whose pose relative to the depth camera is
    ``target_from_depth`` (4, 4; None = same optical centre and axes).

    Forward warp with a z-buffer (the nearest surface wins), so the output is Z-depth *in the
    target camera*; with identical cameras the input is returned unchanged. Stored with
    ``K_target`` as the depth intrinsics, the library samples it correctly (docs/reference.md, B4:
    never resize depth straight to the colour size when the cameras differ).
    """
    d = np.asarray(depth)
    same_K = (K_depth == K_target)
    if same_K and (target_from_depth is None or np.allclose(target_from_depth, np.eye(4), atol=1e-9)):
        return d.copy()
    T = np.eye(4) if target_from_depth is None else np.asarray(target_from_depth, np.float64)
    H, W = d.shape
    vv, uu = np.nonzero(d > 0)
    z = d[vv, uu].astype(np.float64) * metres_per_unit
    x = (uu - K_depth.cx) / K_depth.fx * z
    y = (vv - K_depth.cy) / K_depth.fy * z
    p = np.stack([x, y, z], 1) @ T[:3, :3].T + T[:3, 3]
    ok = p[:, 2] > 1e-6
    p = p[ok]
    u = np.round(K_target.fx * p[:, 0] / p[:, 2] + K_target.cx).astype(np.int64)
    v = np.round(K_target.fy * p[:, 1] / p[:, 2] + K_target.cy).astype(np.int64)
    inside = (u >= 0) & (u < K_target.width) & (v >= 0) & (v < K_target.height)
    u, v, zt = u[inside], v[inside], p[inside, 2] / metres_per_unit
    out = np.full(K_target.width * K_target.height, np.inf)
    np.minimum.at(out, v * K_target.width + u, zt)
    out = out.reshape(K_target.height, K_target.width)
    out[~np.isfinite(out)] = 0
    if np.issubdtype(d.dtype, np.integer):
        return np.clip(np.round(out), 0, np.iinfo(d.dtype).max).astype(d.dtype)
    return out.astype(d.dtype)
