"""Pictures for people: instance colours, depth colour maps, and the `render` side-by-side."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

from sg2loc.core.geometry import ray_bundle
from sg2loc.core.scene import SceneGraph


def instance_color(instance_id: int) -> tuple[int, int, int]:
    """A stable, well-spread RGB colour per instance id (0 = black: no object)."""
    if instance_id <= 0:
        return (0, 0, 0)
    h = (instance_id * 0.618033988749895) % 1.0
    s = 0.55 + 0.35 * ((instance_id * 7) % 3) / 2
    v = 0.95 - 0.25 * ((instance_id * 5) % 2)
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return int(r * 255), int(g * 255), int(b * 255)


def label_image(ids: np.ndarray) -> np.ndarray:
    """(H, W) instance ids -> (H, W, 3) uint8 RGB."""
    ids = np.asarray(ids)
    u, inv = np.unique(ids, return_inverse=True)
    lut = np.array([instance_color(int(i)) for i in u], np.uint8)
    return lut[inv].reshape(*ids.shape, 3)


def depth_image(depth: np.ndarray, max_depth: float = 6.0) -> np.ndarray:
    """(H, W) metres (0 = invalid) -> (H, W, 3) uint8 RGB (turbo), invalid black."""
    d = np.nan_to_num(np.asarray(depth, np.float32), nan=0.0, posinf=0.0)
    v = np.clip(d / max_depth * 255, 0, 255).astype(np.uint8)
    col = cv2.applyColorMap(v, cv2.COLORMAP_TURBO)[:, :, ::-1]
    col[d <= 0] = 0
    return np.ascontiguousarray(col)


def render_map(scene: SceneGraph, world_from_cam: np.ndarray, intr) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coarse map at a pose: (rgb (H, W, 3) uint8, instance ids (H, W), Z-depth (H, W) m)."""
    b = ray_bundle(intr, 1, (1, 1))
    h = scene.caster.cast(np.asarray(world_from_cam, np.float32)[None], b, rgb=True)
    rgb = (np.clip(h.rgb[0], 0, 1) * 255).astype(np.uint8).reshape(intr.height, intr.width, 3)
    ids = np.where(h.mesh_index[0] >= 0, scene.instance_ids[np.maximum(h.mesh_index[0], 0)], 0)
    z = np.where(np.isfinite(h.range[0]), h.range[0] * b.z_factor, 0.0)
    return rgb, ids.reshape(intr.height, intr.width), z.reshape(intr.height, intr.width)


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    out = np.ascontiguousarray(img.copy())
    cv2.rectangle(out, (0, 0), (min(out.shape[1], 9 * len(text) + 10), 22), (0, 0, 0), -1)
    cv2.putText(out, text, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def side_by_side(frame, scene: SceneGraph, world_from_cam_map: np.ndarray, intr, pose_label: str = "GT") -> np.ndarray:
    """2 x 3 panel: query RGB, query depth, GT labels / map RGB, map labels, RGB-map overlay."""
    H, W = frame.rgb.shape[:2]
    depth = frame.depth if frame.depth is not None else np.zeros((H, W), np.float32)
    depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
    gt = label_image(frame.labels) if frame.labels is not None else np.zeros((H, W, 3), np.uint8)
    mrgb, mids, mz = render_map(scene, world_from_cam_map, intr)
    edges = cv2.Canny(cv2.cvtColor(label_image(mids), cv2.COLOR_RGB2GRAY), 10, 40) > 0
    overlay = frame.rgb.copy()
    overlay[edges] = (255, 255, 0)
    top = np.hstack([_caption(frame.rgb, "query RGB"), _caption(depth_image(depth), "query depth"),
                     _caption(gt, "GT instance labels")])
    bottom = np.hstack([_caption(mrgb, f"coarse map RGB @ {pose_label}"),
                        _caption(label_image(mids), f"coarse map labels @ {pose_label}"),
                        _caption(overlay, "query + map label edges")])
    return np.vstack([top, bottom])
