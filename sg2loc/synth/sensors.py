"""Sensor models: a Kinect-like depth camera and the colour camera's imaging pipeline (blur,
vignetting, noise, auto-exposure, tone curve, sRGB). The drifting odometry is sg2loc/sim/odometry.py."""
from __future__ import annotations

import cv2
import numpy as np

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
