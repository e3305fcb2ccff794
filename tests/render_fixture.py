"""Query frames rendered from a scene graph itself (for unit/integration tests of the filter
machinery only; the honest benchmark uses sample_scenes/, whose queries come from a separate
detailed model)."""

import numpy as np

from sg2loc.io.datasets.native import Frame
from sg2loc.core.geometry import Intrinsics, pose_from_state, ray_bundle, tilt_matrix
from sg2loc.core.localizer import QueryWindow

INTR = Intrinsics(160.0, 160.0, 159.5, 89.5, 320, 180)


def render_frames(scene, xyz, yaw, tilt=None, odom_drift=0.0, seed=0):
    tilt = tilt_matrix(-0.08, 0.02) if tilt is None else tilt
    T = pose_from_state(np.asarray(xyz, float), np.asarray(yaw, float), tilt).astype(np.float64)
    b = ray_bundle(INTR, 1, (16, 9))
    hits = scene.caster.cast(T.astype(np.float32), b, rgb=True)
    ids = scene.instance_ids
    rng = np.random.default_rng(seed)
    frames = []
    # Odometry in its own frame (rotated and shifted) with a slow drift: only relative motion matters.
    G = pose_from_state([[10.0, -4.0, 0.0]], [1.1], np.eye(3))[0].astype(np.float64)
    for i, Ti in enumerate(T):
        rgb = (np.clip(hits.rgb[i], 0, 1) * 255).astype(np.uint8).reshape(180, 320, 3)
        z = (hits.range[i] * b.z_factor).reshape(180, 320)
        depth = np.where(np.isfinite(z), z, 0).astype(np.float32)
        lab = np.where(hits.mesh_index[i] >= 0, ids[np.maximum(hits.mesh_index[i], 0)], 0).reshape(180, 320)
        O = G @ Ti
        O[:3, 3] += odom_drift * i * rng.normal(size=3) * np.array([1, 1, 0])
        frames.append(Frame(frame_id=f"{i:06d}", rgb=rgb, depth=depth, labels=lab.astype(np.int32),
                            world_from_cam_gt=Ti, odom_from_cam=O))
    return frames


def tiny_window(scene, n=4):
    xs = np.linspace(0.8, 1.4, n)
    xyz = np.column_stack([xs, np.linspace(1.0, 1.6, n), np.full(n, 1.6)])
    yaw = np.linspace(-0.2, 0.3, n)
    frames = render_frames(scene, xyz, yaw)
    return QueryWindow(frames=tuple(frames), keys=tuple(f"tiny/s/{f.frame_id}" for f in frames),
                       intrinsics=INTR, depth_intrinsics=INTR)


def write_native_root(scene, root, n=6):
    """Write the tiny scene and one rendered sequence in the native layout (for CLI tests)."""
    import json
    from pathlib import Path

    import cv2

    from sg2loc.io.datasets.native import write_pose_file

    root = Path(root)
    scene.save(root / scene.name / "map")
    seq = root / scene.name / "sequences" / "seq0"
    for d in ("rgb", "depth", "labels"):
        (seq / d).mkdir(parents=True, exist_ok=True)
    xs = np.linspace(0.8, 1.5, n)
    frames = render_frames(scene, np.column_stack([xs, np.linspace(1.0, 1.7, n), np.full(n, 1.6)]),
                           np.linspace(-0.2, 0.3, n))
    (seq / "intrinsics.json").write_text(json.dumps({"rgb": INTR.to_dict(), "depth": INTR.to_dict(), "depth_scale": 1000.0}))
    ids = [f.frame_id for f in frames]
    write_pose_file(seq / "poses_gt.txt", ids, np.stack([f.world_from_cam_gt for f in frames]))
    write_pose_file(seq / "odometry.txt", ids, np.stack([f.odom_from_cam for f in frames]))
    for f in frames:
        cv2.imwrite(str(seq / "rgb" / f"{f.frame_id}.jpg"), f.rgb[:, :, ::-1])
        cv2.imwrite(str(seq / "depth" / f"{f.frame_id}.png"), np.round(f.depth * 1000).astype(np.uint16))
        cv2.imwrite(str(seq / "labels" / f"{f.frame_id}.png"), f.labels.astype(np.uint8))
    return root


def assert_same_snapshots(a, b):
    """Two localizer runs' snapshot lists agree exactly: phase, round, frame and particle
    count of every step, the MLE pose, the displayed scores and the weights."""
    assert len(a) == len(b) and sum(s.phase == "update" for s in a) >= 3
    for sa, sb in zip(a, b):
        assert (sa.phase, sa.round, sa.frame, sa.n_particles) == (sb.phase, sb.round, sb.frame, sb.n_particles)
        if sa.mle_pose is not None:
            assert np.array_equal(sb.mle_pose, sa.mle_pose)
        if sa.score_semantic is not None:
            assert np.array_equal(sb.score_semantic, sa.score_semantic)
            assert np.array_equal(sb.score_rgb, sa.score_rgb) and np.array_equal(sb.weight, sa.weight)


def write_sequence(seq, frames, labels=None) -> None:
    """Write ``frames`` as a native sequence folder ``seq`` (intrinsics INTR, GT poses,
    odometry, JPEG RGB, 16-bit depth in mm and label PNGs); ``labels(frame)`` -> the label
    image to store (default: the frame's own)."""
    import json

    import cv2

    from sg2loc.io.datasets.native import write_pose_file

    for sub in ("rgb", "depth", "labels"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    (seq / "intrinsics.json").write_text(json.dumps(
        {"rgb": INTR.to_dict(), "depth": INTR.to_dict(), "depth_scale": 1000.0}))
    ids = [f.frame_id for f in frames]
    write_pose_file(seq / "poses_gt.txt", ids, np.stack([f.world_from_cam_gt for f in frames]))
    write_pose_file(seq / "odometry.txt", ids, np.stack([f.odom_from_cam for f in frames]))
    for f in frames:
        lab = f.labels if labels is None else labels(f)
        cv2.imwrite(str(seq / "rgb" / f"{f.frame_id}.jpg"), f.rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(seq / "depth" / f"{f.frame_id}.png"), np.round(f.depth * 1000).astype(np.uint16))
        cv2.imwrite(str(seq / "labels" / f"{f.frame_id}.png"), lab.astype(np.uint16))
