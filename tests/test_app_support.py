"""Shared helpers for the explorer tests (app/, API, browser): a tiny native scene root on disk.

The root holds the tiny room of conftest.py as a map (``tiny``) and one query sequence rendered
from that map (render_fixture.py), written in the native layout so ``SampleRoot`` reads it as it
reads ``sample_scenes/``. No tests live here.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import make_tiny_scene
from render_fixture import INTR, render_frames
from sg2loc.datasets.native import write_pose_file


def build_tiny_root(root: Path, n_frames: int = 6) -> Path:
    """Write scene ``tiny`` (map + sequence ``walk`` of ``n_frames``) under ``root``."""
    root = Path(root)
    scene = make_tiny_scene()
    scene.save(root / "tiny" / "map")
    xs = np.linspace(0.8, 1.5, n_frames)
    xyz = np.column_stack([xs, np.linspace(1.0, 1.7, n_frames), np.full(n_frames, 1.6)])
    yaw = np.linspace(-0.2, 0.4, n_frames)
    frames = render_frames(scene, xyz, yaw)
    seq = root / "tiny" / "sequences" / "walk"
    for sub in ("rgb", "depth", "labels"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    (seq / "intrinsics.json").write_text(json.dumps(
        {"rgb": INTR.to_dict(), "depth": INTR.to_dict(), "depth_scale": 1000.0}))
    ids = [f.frame_id for f in frames]
    write_pose_file(seq / "poses_gt.txt", ids, np.stack([f.world_from_cam_gt for f in frames]))
    write_pose_file(seq / "odometry.txt", ids, np.stack([f.odom_from_cam for f in frames]))
    for f in frames:
        cv2.imwrite(str(seq / "rgb" / f"{f.frame_id}.jpg"), f.rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(seq / "depth" / f"{f.frame_id}.png"), np.round(f.depth * 1000).astype(np.uint16))
        cv2.imwrite(str(seq / "labels" / f"{f.frame_id}.png"), f.labels.astype(np.uint16))
    return root


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    return build_tiny_root(tmp_path_factory.mktemp("scenes"))
