"""How well a pose of the window's last frame explains the query's semantic labels.

Both final refinements (PnP, sg2loc/core/refine.py; depth, sg2loc/core/depth_refine.py) accept
a corrected pose only if the window, carried from it through the odometry, scores at least as
well under the localizer's own semantic term (paper Sec. 3.3) as from the filter's pose (up to
a tolerance): a correction that moves the map's objects away from where the encoder sees them
is a wrong basin, however good its geometric fit.
"""

from __future__ import annotations

import numpy as np

from .geometry import oplus, pose_from_state, state_from_pose
from .observation import semantic_score
from .raycast import patch_labels


def frame_poses(window, key_pose: np.ndarray, frames) -> np.ndarray:
    """(len(frames), 4, 4) poses of window frames carried from the key (last) frame's pose by
    the odometry, each with its own tilt (as the PnP stage carries them)."""
    L = len(window)
    xyz, yaw, _ = state_from_pose(key_pose)
    out = []
    for j in frames:
        if j == L - 1:
            out.append(np.asarray(key_pose, float))
            continue
        xj, yj = oplus(xyz[None], np.array([yaw]), window.motion_between(L - 1, j))
        out.append(pose_from_state(xj, yj, window.tilt(j))[0].astype(float))
    return np.stack(out)


def semantic_of(loc, poses: np.ndarray, frames, round_: int) -> np.ndarray:
    """Semantic score (the localizer's observation model on round ``round_``'s rays) of each
    pose (n, 4, 4) of ``frames`` (n,) -> (n,). Labels only: no colour or depth."""
    obs = [loc.observation(j, round_) for j in frames]
    b = obs[0].bundle
    hits = loc.caster.cast(np.asarray(poses, np.float32), b, rgb=False)
    lab = patch_labels(hits.mesh_index, b, loc.n_objects, loc.config.observation.patch_min_fraction)
    top1 = loc.config.observation.semantic_top1
    return np.array([semantic_score(lab[i:i + 1], o, top1)[0] for i, o in enumerate(obs)])


def window_semantic(loc, key_poses, round_: int) -> tuple[float, ...]:
    """Mean semantic score over all L frames of the window, one value per last-frame pose in
    ``key_poses`` (k of (4, 4)), the frames carried from it by the odometry; one cast for all."""
    win = loc.window
    L = len(win)
    poses = np.concatenate([frame_poses(win, T, range(L)) for T in key_poses])
    sem = semantic_of(loc, poses, list(range(L)) * len(key_poses), round_)
    return tuple(float(sem[i * L:(i + 1) * L].mean()) for i in range(len(key_poses)))
