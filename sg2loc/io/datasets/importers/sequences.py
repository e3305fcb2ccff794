"""Query sequences: :func:`split_sequences` (a time-ordered frame list -> runs of consecutive
frames with moderate gaps), :func:`write_sequence` (one native sequence) and the simulated
odometry of sources that ship none.
"""

from __future__ import annotations

import json
import re
import shutil
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from sg2loc.core.geometry import Intrinsics, invert
from sg2loc.sim.odometry import simulate_odometry
from ..native import write_pose_file
from .common import DatasetError
from .depth_registration import register_depth
from .label_projection import LabelProjector

JPEG_QUALITY = 92


def split_sequences(poses: np.ndarray, max_gap_m: float = 0.6, max_gap_deg: float = 45.0,
                    min_frames: int = 5) -> list[np.ndarray]:
    """Indices of runs of consecutive frames whose steps stay below ``max_gap_m`` and
    ``max_gap_deg`` (a large jump starts a new sequence); runs shorter than ``min_frames``
    are dropped."""
    P = np.asarray(poses, np.float64)
    if len(P) == 0:
        return []
    d = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    R = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    cut = np.flatnonzero((d > max_gap_m) | (ang > max_gap_deg)) + 1
    runs = np.split(np.arange(len(P)), cut)
    return [r for r in runs if len(r) >= min_frames]


@dataclass
class FrameRecord:
    """One source frame: where its data is and its GT pose (query scan frame)."""

    source_id: str  #: the source's frame name ("24", "000123", "00042")
    world_from_cam: np.ndarray  #: (4, 4) GT camera-to-world
    load_rgb: Callable[[], np.ndarray]  #: -> (H, W, 3) uint8 RGB
    load_depth: Callable[[], np.ndarray] | None  #: -> (h, w) uint16 mm (0 = invalid)


@dataclass
class SequenceSpec:
    name: str
    frames: list  #: FrameRecord
    rgb_intrinsics: Intrinsics  #: of the images load_rgb returns
    depth_intrinsics: Intrinsics | None  #: of the images load_depth returns
    depth_from_color: np.ndarray | None = None  #: (4, 4) extrinsic; None = registered
    meta: dict = field(default_factory=dict)


def native_frame_id(source_id: str) -> str:
    """6-digit native frame id of a source frame name (its number, zero padded)."""
    m = re.findall(r"\d+", str(source_id))
    if not m:
        raise DatasetError(f"frame name {source_id!r} has no frame number")
    return f"{int(m[-1]):06d}"


def write_sequence(seq_dir: Path, spec: SequenceSpec, projector: LabelProjector | None,
                   rgb_size: tuple[int, int] | None, odometry: np.ndarray, seed: int,
                   threads: int = 2, log: Callable[[str], None] | None = None) -> dict:
    """Write one native sequence: rgb (resized to ``rgb_size`` if given), registered depth
    with its own intrinsics, GT labels ray-cast at the RGB resolution, poses and odometry.
    Returns stats (label coverage per frame etc.)."""
    if seq_dir.exists():
        shutil.rmtree(seq_dir)
    for sub in ("rgb", "depth", "labels"):
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    intr = spec.rgb_intrinsics
    out_intr = intr if rgb_size is None else intr.scaled(*rgb_size)
    din = spec.depth_intrinsics
    depth_target = None
    if din is not None:
        # Z-depth in the colour camera's optical centre, at the depth image's resolution.
        depth_target = din if spec.depth_from_color is None else intr.scaled(din.width, din.height)
    ids = [native_frame_id(f.source_id) for f in spec.frames]
    if len(set(ids)) != len(ids):
        raise DatasetError(f"{spec.name}: two frames map to the same native id")
    poses = np.stack([f.world_from_cam for f in spec.frames])
    write_pose_file(seq_dir / "poses_gt.txt", ids, poses)
    write_pose_file(seq_dir / "odometry.txt", ids, odometry)
    (seq_dir / "intrinsics.json").write_text(json.dumps(
        {"rgb": out_intr.to_dict(), "depth": None if depth_target is None else depth_target.to_dict(),
         "depth_scale": 1000.0}, indent=1) + "\n")
    target_from_depth = None if spec.depth_from_color is None else invert(spec.depth_from_color)

    def one(k):
        f = spec.frames[k]
        rgb = f.load_rgb()
        if rgb.shape[1] != intr.width or rgb.shape[0] != intr.height:
            raise DatasetError(f"{spec.name}/{f.source_id}: colour image is {rgb.shape[1]}x{rgb.shape[0]}, "
                               f"intrinsics say {intr.width}x{intr.height}")
        if rgb_size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(rgb_size):
            rgb = cv2.resize(rgb, tuple(rgb_size), interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        dpng = None
        if f.load_depth is not None and din is not None:
            d = f.load_depth()
            if d.shape != (din.height, din.width):
                raise DatasetError(f"{spec.name}/{f.source_id}: depth image is {d.shape[1]}x{d.shape[0]}, "
                                   f"depth intrinsics say {din.width}x{din.height}")
            d = register_depth(d.astype(np.uint16), din, depth_target, target_from_depth)
            ok2, dpng = cv2.imencode(".png", d, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        return jpg.tobytes(), None if dpng is None else dpng.tobytes()

    coverage = []
    with ThreadPoolExecutor(max(1, threads)) as ex:
        for a in range(0, len(ids), 8):
            b = min(a + 8, len(ids))
            enc = list(ex.map(one, range(a, b)))
            labs = projector.render(poses[a:b], out_intr) if projector is not None else [None] * (b - a)
            for k, (jpg, dpng), lab in zip(range(a, b), enc, labs):
                (seq_dir / "rgb" / f"{ids[k]}.jpg").write_bytes(jpg)
                if dpng is not None:
                    (seq_dir / "depth" / f"{ids[k]}.png").write_bytes(dpng)
                if lab is not None:
                    lab16 = lab.astype(np.uint8) if lab.max() < 256 else lab.astype(np.uint16)
                    cv2.imwrite(str(seq_dir / "labels" / f"{ids[k]}.png"), lab16)
                    coverage.append(float((lab > 0).mean()))
            if log:
                log(f"  {spec.name}: {b}/{len(ids)} frames")
    source = {"frames": {i: f.source_id for i, f in zip(ids, spec.frames)}, **spec.meta,
              "label_coverage_mean": float(np.mean(coverage)) if coverage else None}
    (seq_dir / "source.json").write_text(json.dumps(source, indent=1) + "\n")
    return {"frames": len(ids), "label_coverage": coverage}


ODOMETRY_NOTE = ("simulated: ground-truth relative motion with VIO-like drift "
                 "(sg2loc.sim.odometry.simulate_odometry: ~2% scale error + random walk, 4 mm/step "
                 "translation noise, 0.8 deg/m yaw drift, 0.3 deg tilt noise); the source has no odometry")


def simulated_odometry(poses: np.ndarray, seed: int, scene: str, seq: str) -> np.ndarray:
    """Gravity-aligned drifting odometry from GT poses (clearly simulated; see ODOMETRY_NOTE)."""
    key = zlib.crc32(f"{scene}/{seq}".encode()) & 0x7FFFFFFF
    return simulate_odometry(np.asarray(poses, np.float64), np.random.default_rng([seed, key, 3]))
