"""Scene thumbnails for the landing page: the coarse map seen from above one corner, without
the ceiling, lightly shaded by surface normal. Ray-cast with the library's Embree caster."""

from __future__ import annotations

import cv2
import numpy as np

from sg2loc.core.geometry import Intrinsics, ray_bundle
from sg2loc.core.raycast import RayCaster
from sg2loc.core.scene import SceneGraph

from .viewer.common import look_at


def thumbnail(graph: SceneGraph, width: int = 360, height: int = 240) -> np.ndarray:
    """(H, W, 3) uint8 RGB overview render of a map."""
    objs = [o for o in graph.objects if o.label != "ceiling" and len(o.faces)]
    if not objs:
        return np.full((height, width, 3), 230, np.uint8)
    caster = RayCaster([o.mesh() for o in objs], threads=1)
    lo = np.array([*graph.bounds_min[:2], graph.floor_z], float)
    hi = np.asarray(graph.bounds_max, float)
    c = (lo + hi) / 2
    ext = np.maximum(hi - lo, 1.0)
    f = 0.9 * width
    intr = Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)
    # Far enough that the room fits the (horizontal, then vertical) field of view.
    dist = 0.92 * max(ext[0] * f / width, ext[1] * f / height * 1.25) + ext[2]
    eye = c + np.array([0.0, -0.45 * dist, 0.95 * dist])
    T = look_at(eye, np.array([c[0], c[1], lo[2]]))
    b = ray_bundle(intr, 1, (1, 1))
    h = caster.cast(T[None].astype(np.float32), b, rgb=True, normals=True)
    caster.close()
    rgb = h.rgb[0].reshape(height, width, 3)
    n = h.normal[0].reshape(height, width, 3)
    light = np.array([0.3, -0.5, 0.8])
    light /= np.linalg.norm(light)
    shade = 0.55 + 0.45 * np.clip(np.abs(n @ light), 0, 1)
    img = np.clip(rgb * shade[..., None], 0, 1)
    miss = (h.mesh_index[0] < 0).reshape(height, width)
    img[miss] = 0.96
    out = (img * 255).astype(np.uint8)
    return cv2.GaussianBlur(out, (3, 3), 0.6)


def png_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()
