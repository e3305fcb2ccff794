"""Sanity previews: a query frame next to the coarse map rendered at its ground-truth pose.

    sheet = side_by_side(root, "studio_rescan", "seq0", [0, 15, 31])
    cv2.imwrite("check.png", sheet[:, :, ::-1])

Rows: query RGB | map flat colours | query labels vs map ids (agreement in grey, mismatch in red)
| sensor depth vs map depth (|difference| as colour). For a rescan the map is the original scan's
and the pose is brought over with map_from_query, so moved objects show up as disagreement.
"""
from __future__ import annotations

import cv2
import numpy as np

from sg2loc.io.datasets.native import SampleRoot
from .render import render_map_view


def _colorize_ids(ids: np.ndarray) -> np.ndarray:
    h = (ids.astype(np.uint32) * 2654435761) >> 8
    c = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], -1).astype(np.uint8)
    c[ids == 0] = 0
    return c


def side_by_side(root, scene: str, seq: str, frames: list[int]) -> np.ndarray:
    """(rows * H, 4 * W, 3) uint8 RGB contact sheet."""
    sr = SampleRoot(root)
    map_name, map_from_query = sr.map_for(scene)
    graph = sr.scene_graph(map_name)
    s = sr.sequence(scene, seq)
    intr = s.intrinsics
    rows = []
    for k in frames:
        f = s.frame(k)
        pose = map_from_query @ f.world_from_cam_gt
        mrgb, mz, mids = render_map_view(graph.caster, graph.instance_ids, pose, intr)
        agree = (mids == f.labels) | (f.labels == 0)
        lab = _colorize_ids(f.labels) // 2 + _colorize_ids(mids) // 2
        lab[~agree] = (255, 0, 0)
        d = cv2.resize(f.depth, (intr.width, intr.height), interpolation=cv2.INTER_NEAREST)
        diff = np.where(d > 0, np.abs(d - mz), 0)
        dv = cv2.applyColorMap((np.clip(diff / 0.2, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[:, :, ::-1]
        dv[d == 0] = (0, 80, 0)
        rows.append(np.hstack([f.rgb, mrgb, lab, dv]))
    return np.vstack(rows)
