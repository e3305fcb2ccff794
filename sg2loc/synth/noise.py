"""Deterministic, vectorised hash noise (value noise + fBm) for procedural textures.

Pure functions of position and an integer seed: no RNG state, so a texture looks the same from
every viewpoint and in every build.
"""
from __future__ import annotations

import numpy as np

_M1, _M2, _M3, _M4 = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F), np.uint32(0x9E3779B9)


def hash_uint(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int | np.ndarray = 0) -> np.ndarray:
    """Integer lattice hash -> uint32. Inputs are integer arrays of one broadcastable shape."""
    with np.errstate(over="ignore"):
        h = (np.asarray(ix).astype(np.int64).astype(np.uint32) * _M1
             ^ np.asarray(iy).astype(np.int64).astype(np.uint32) * _M2
             ^ np.asarray(iz).astype(np.int64).astype(np.uint32) * _M3
             ^ (np.asarray(seed).astype(np.int64).astype(np.uint32) + np.uint32(1)) * _M4)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
        h *= np.uint32(0x297A2D39)
        h ^= h >> np.uint32(15)
    return h


def hash01(ix, iy, iz, seed=0) -> np.ndarray:
    """Lattice hash mapped to float32 in [0, 1)."""
    return (hash_uint(ix, iy, iz, seed) >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _mix(h: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        h = h ^ (h >> np.uint32(15))
        h = h * np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
        h *= np.uint32(0x297A2D39)
        h ^= h >> np.uint32(15)
    return h


def value_noise(p: np.ndarray, freq: float | np.ndarray, seed: int | np.ndarray = 0) -> np.ndarray:
    """Smooth 3-D value noise in [0, 1]. p: (M, 3) metres; freq: cycles per metre (scalar or (3,))."""
    q = np.asarray(p, np.float32) * np.asarray(freq, np.float32)
    i0 = np.floor(q)
    f = q - i0
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: no visible lattice creases
    i0 = i0.astype(np.int64).astype(np.uint32)
    with np.errstate(over="ignore"):
        # per-axis lattice terms once; each corner then only needs the final mix
        hx = (i0[:, 0] * _M1, (i0[:, 0] + np.uint32(1)) * _M1)
        hy = (i0[:, 1] * _M2, (i0[:, 1] + np.uint32(1)) * _M2)
        hz = (i0[:, 2] * _M3, (i0[:, 2] + np.uint32(1)) * _M3)
        hs = (np.asarray(seed).astype(np.int64).astype(np.uint32) + np.uint32(1)) * _M4
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    scale = np.float32(1.0 / (1 << 24))
    out = np.zeros(len(q), np.float32)
    for dx in (0, 1):
        wx = fx if dx else 1.0 - fx
        for dy in (0, 1):
            wxy = wx * (fy if dy else 1.0 - fy)
            hxy = hx[dx] ^ hy[dy] ^ hs
            for dz in (0, 1):
                wz = fz if dz else 1.0 - fz
                v = (_mix(hxy ^ hz[dz]) >> np.uint32(8)).astype(np.float32) * scale
                out += wxy * wz * v
    return out


def fbm(p: np.ndarray, freq: float, octaves: int = 4, seed: int = 0, gain: float = 0.5) -> np.ndarray:
    """Fractal sum of value noise, normalised to roughly [0, 1] with mean ~0.5. p: (M, 3)."""
    total = np.zeros(len(p), np.float32)
    amp, norm, f = 1.0, 0.0, float(freq)
    for o in range(octaves):
        total += np.float32(amp) * value_noise(p, f, seed + 7919 * o)
        norm += amp
        amp *= gain
        f *= 2.03  # not exactly 2: avoids octaves sharing lattice points
    return total / np.float32(norm)
