"""Sensor models: a Kinect-like depth camera, a drifting gravity-aligned odometry, and the colour
camera's imaging pipeline (blur, vignetting, noise, auto-exposure, tone curve, sRGB)."""
from __future__ import annotations

import cv2
import numpy as np

from ..geometry import rot_z, tilt_matrix, state_from_pose, wrap_angle

DEPTH_MIN, DEPTH_MAX = 0.4, 6.0
DISPARITY_UNITS = 350.0   # 1/m: structured light measures disparity, so depth steps grow as z^2/350


def depth_sigma(z: np.ndarray) -> np.ndarray:
    """Axial noise std (m) of a structured-light sensor (Khoshelham & Elberink-style fit)."""
    return 0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2


def sensor_depth(z: np.ndarray, cos_incidence: np.ndarray, dropout: np.ndarray, rng: np.random.Generator
                 ) -> np.ndarray:
    """Ideal Z-depth (h, w) metres -> sensor depth (h, w) uint16 millimetres, 0 = invalid.

    Gaussian axial noise with std depth_sigma(z), quantised in disparity like a structured-light
    sensor, then to mm; holes: out of range (< 0.4 m, > 6 m), depth edges, grazing incidence,
    no-return materials, random speckle and blotches.

    cos_incidence: (h, w) |n . ray| (grazing surfaces drop out); dropout: (h, w) per-material
    probability of no return (glass, black screens, chrome).
    """
    z = np.asarray(z, np.float32)
    valid = np.isfinite(z) & (z > DEPTH_MIN) & (z < DEPTH_MAX)
    zz = np.where(valid, z, 0.0).astype(np.float32)
    # depth discontinuities: the projector shadow and mixed pixels eat object edges
    k = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(np.where(valid, zz, 0).astype(np.float32), k)
    zmin = -cv2.dilate(-np.where(valid, zz, 1e3).astype(np.float32), k)
    edge = (zmax - zmin) > 0.05 * np.maximum(zz, 0.5)
    u = rng.random(z.shape, dtype=np.float32)
    drop = (edge & (u < 0.75))
    drop |= rng.random(z.shape, dtype=np.float32) < dropout
    drop |= (cos_incidence < 0.12) & (rng.random(z.shape, dtype=np.float32) < 0.8)
    # speckle holes and a few blotches (dark / specular spots)
    drop |= rng.random(z.shape, dtype=np.float32) < 0.012
    blot = cv2.GaussianBlur(rng.standard_normal(z.shape).astype(np.float32), (0, 0), 3.0)
    drop |= blot > 2.6 * blot.std()
    noisy = zz + rng.standard_normal(z.shape).astype(np.float32) * depth_sigma(zz).astype(np.float32)
    # disparity quantisation (0.7 mm steps at 0.5 m, 11 mm at 2 m, 46 mm at 4 m), then millimetres
    q = np.round(DISPARITY_UNITS / np.maximum(noisy, 0.1)) / DISPARITY_UNITS
    mm = np.round(1000.0 / np.maximum(q, 1e-6))
    mm = np.where(valid & ~drop, mm, 0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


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


# ---------------------------------------------------------------- colour camera pipeline

def srgb_from_linear(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4, dtype=np.float32) - 0.055)


def camera_image(radiance: np.ndarray, exposure: float, white_balance, rng: np.random.Generator) -> np.ndarray:
    """Linear scene radiance (H, W, 3) float32 -> 8-bit sRGB image (H, W, 3) uint8 (RGB order).

    Optics blur (the lens and demosaicing soften every edge, and it anti-aliases the one-sample-
    per-pixel render), vignetting, shot + read noise at sensor level, a soft highlight shoulder.
    """
    H, W, _ = radiance.shape
    img = radiance * np.float32(exposure) * np.asarray(white_balance, np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.75)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    r2 = ((xx - W / 2) / (W / 2)) ** 2 + ((yy - H / 2) / (W / 2)) ** 2
    img *= (1.0 - 0.22 * r2)[..., None]
    shot = np.sqrt(np.maximum(img, 0) * 0.0004)
    img = img + rng.standard_normal(img.shape).astype(np.float32) * (shot + 0.004)
    img = img / (1.0 + 0.18 * np.maximum(img - 0.6, 0))   # highlight shoulder
    out = srgb_from_linear(img)
    return np.clip(np.round(out * 255.0), 0, 255).astype(np.uint8)


def auto_exposure(radiance: np.ndarray, previous: float | None, target: float = 0.28, speed: float = 0.6) -> float:
    """Exposure that maps the frame's mean log luminance to `target`, smoothed over frames."""
    lum = radiance @ np.float32([0.2126, 0.7152, 0.0722])
    key = float(np.exp(np.mean(np.log(np.maximum(lum, 1e-4)))))
    want = target / max(key, 1e-4)
    if previous is None:
        return want
    return float(np.exp((1 - speed) * np.log(previous) + speed * np.log(want)))
