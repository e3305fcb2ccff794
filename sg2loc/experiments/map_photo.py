"""How much a map looks like the photos taken in it: a ground-truth-pose diagnostic of map
quality (benchmarks/map_photo_agreement.py, tests/test_import_realdata.py), kept out of the
learned encoder's package because it reads a GT pose, which no encoder may.

It renders the map as the learned encoder's training views do (sg2loc.learned.views) and
resamples the photo as the encoder's input (``resize_rgb``), so the two are compared at the
encoder's input size.
"""

from __future__ import annotations

import numpy as np

from sg2loc.core.geometry import Intrinsics
from sg2loc.core.scene import SceneGraph
from sg2loc.learned.views import render_views, resize_rgb


def grey_world(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> float32 (H, W, 3), every channel scaled so its mean is the image's mean grey."""
    x = rgb.astype(np.float32)
    m = x.reshape(-1, 3).mean(0)
    return x / np.maximum(m, 1.0) * m.mean()


def photo_difference(scene: SceneGraph, rgb: np.ndarray, world_from_cam: np.ndarray, camera: Intrinsics,
                     size: tuple[int, int] = (64, 48)) -> float:
    """How unlike a photo the map looks from where it was taken: ``scene`` cast at
    ``world_from_cam`` (map frame, (4, 4)) with ``camera`` resampled to ``size``, against the
    photo ``rgb`` (H, W, 3) uint8 area-resampled alike (the learned encoder's input), both
    grey-world; the mean absolute difference in grey levels (0-255) over the pixels the map
    covers, nan if none. A map-quality measure (benchmarks/map_photo_agreement.py); the pose
    is a ground truth, so no encoder may call it."""
    v, _ = render_views(scene, np.asarray(world_from_cam, np.float32)[None], camera.scaled(*size), (1, 1))
    ok = v.depth[0] > 0
    if not ok.any():
        return float("nan")
    return float(np.abs(grey_world(resize_rgb(rgb, size)) - grey_world(v.rgb[0]))[ok].mean())
