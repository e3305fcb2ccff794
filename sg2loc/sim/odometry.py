"""Simulated odometry: a drifting, gravity-aligned VIO-like motion estimate from GT poses.

The sample scenes' query sequences and imported scans alike (real RGB-D scans ship no VIO), so
the localizer's odometry input behaves the same on both.
"""
from __future__ import annotations

import numpy as np

from sg2loc.core.geometry import rot_z, state_from_pose, tilt_matrix, wrap_angle


def simulate_odometry(world_from_cam: np.ndarray, rng: np.random.Generator, *, scale_err: float = 0.02,
                      scale_walk: float = 0.004, trans_noise: float = 0.004, yaw_drift_deg_per_m: float = 0.8,
                      yaw_noise_deg: float = 0.15, tilt_noise_deg: float = 0.3) -> np.ndarray:
    """odom_from_cam (T, 4, 4) float64 of a VIO-like odometry: gravity-aligned, starts at the
    origin with heading 0, integrates the true 4-DoF motion with a scale error (a per-sequence bias
    plus a random walk), per-step translation noise and a yaw drift proportional to distance;
    its tilt is the true tilt plus ~tilt_noise_deg of noise.
    """
    T = np.asarray(world_from_cam, np.float64)
    n = len(T)
    states = [state_from_pose(t) for t in T]
    xyz = np.array([s[0] for s in states])
    yaw = np.array([s[1] for s in states])
    scale = 1.0 + rng.normal(0, scale_err)
    yaw_bias = np.radians(yaw_drift_deg_per_m) * rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.25)
    out = np.zeros((n, 4, 4))
    p = np.zeros(3)
    h = 0.0
    for k in range(n):
        if k > 0:
            d = rot_z(-yaw[k - 1]) @ (xyz[k] - xyz[k - 1])
            dist = float(np.linalg.norm(d[:2]))
            scale += rng.normal(0, scale_walk)
            d_od = d * scale + rng.normal(0, trans_noise, 3) * np.array([1, 1, 0.5])
            dyaw = float(wrap_angle(yaw[k] - yaw[k - 1]))
            dyaw_od = dyaw + yaw_bias * dist + np.radians(rng.normal(0, yaw_noise_deg))
            p = p + rot_z(h) @ d_od
            h = h + dyaw_od
        # tilt: true gravity direction with a little estimation noise
        _, _, tilt = states[k]
        dp, dr = np.radians(rng.normal(0, tilt_noise_deg, 2))
        noise = tilt_matrix(float(dp), float(dr)) @ tilt_matrix(0.0, 0.0).T
        R = rot_z(h) @ (noise @ tilt)
        out[k, :3, :3] = R
        out[k, :3, 3] = p
        out[k, 3, 3] = 1.0
    return out
