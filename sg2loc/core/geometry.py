"""Poses, gravity/tilt, the 4-DoF particle state and per-stride ray bundles.

Conventions (docs/conventions.md): metres, world +z up (gravity = -z), OpenCV camera
(x right, y down, z forward), poses named by direction (`world_from_cam`).

A particle is (x, y, z, yaw). Its rotation is ``R = Rz(yaw) @ tilt`` where ``tilt`` is the
world_from_cam rotation of a camera with yaw 0 (optical axis heading along world +x) that
carries the frame's pitch and roll. The tilt is derived from the gravity direction *in the
camera frame* only, so it never leaks the ground-truth heading (docs/reference.md, B5).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

#: world_from_cam rotation of a level camera looking along world +x (columns: cam x, y, z).
LEVEL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in OpenCV convention (pixel centres at integer coordinates)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        # Bad calibration is caught here, once, with the field named (readers add the file).
        for k in ("fx", "fy", "cx", "cy"):
            if not math.isfinite(getattr(self, k)):
                raise ValueError(f"intrinsics: {k} must be finite, got {getattr(self, k)!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics: focal lengths must be > 0, got fx={self.fx:g} fy={self.fy:g}")
        if not (self.width >= 1 and self.height >= 1):
            raise ValueError(f"intrinsics: image size must be >= 1 x 1, got {self.width} x {self.height}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera resampled to ``width x height`` (pixel-centre correct)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        """From {"fx", "fy", "cx", "cy", "width", "height"}; a missing or non-numeric field, or
        an invalid value, raises ValueError naming the field."""
        if not isinstance(d, dict):
            raise ValueError(f"intrinsics: expected an object with fx, fy, cx, cy, width, height, got {type(d).__name__}")
        vals = {}
        for k, typ in (("fx", float), ("fy", float), ("cx", float), ("cy", float), ("width", int), ("height", int)):
            if k not in d:
                raise ValueError(f"intrinsics: {k} is missing")
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (
                    typ is int and not (isinstance(v, int) or v.is_integer())):
                raise ValueError(f"intrinsics: {k} must be {'an integer' if typ is int else 'a number'}, got {v!r}")
            vals[k] = typ(v)
        return cls(**vals)


# --------------------------------------------------------------------------------------------
# Rotations, yaw and tilt


def rot_z(yaw: np.ndarray | float) -> np.ndarray:
    """Rotation(s) about world +z. ``yaw`` (N,) -> (N, 3, 3); scalar -> (3, 3)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def tilt_matrix(pitch: float, roll: float) -> np.ndarray:
    """world_from_cam rotation (3, 3) of a yaw-0 camera pitched up by ``pitch`` (rad, positive
    looks up) and rolled by ``roll`` (rad, about the optical axis, positive = clockwise in the
    image)."""
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    # Pitch up = rotation about the camera x axis by -pitch (camera y points down).
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]], dtype=np.float64)
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]], dtype=np.float64)
    return LEVEL @ rx @ rz


def gravity_in_camera(world_from_cam: np.ndarray) -> np.ndarray:
    """Unit gravity direction in the camera frame, g_c = R^T (0, 0, -1). (..., 4, 4) -> (..., 3)."""
    R = np.asarray(world_from_cam)[..., :3, :3]
    return -R[..., 2, :]


def tilt_from_gravity(g_cam: np.ndarray) -> np.ndarray:
    """The yaw-0 world_from_cam rotation (3, 3) whose gravity in the camera frame is ``g_cam``.

    World axes expressed in camera coordinates: up = -g, x = the optical axis projected onto
    the horizontal plane (camera -y if looking straight up or down), y = up x x.
    """
    g = np.asarray(g_cam, dtype=np.float64)
    g = g / np.linalg.norm(g)
    up = -g
    fwd = np.array([0.0, 0.0, 1.0])
    h = fwd - fwd.dot(up) * up
    if np.linalg.norm(h) < 1e-6:  # optical axis vertical: fall back to the image's up axis
        alt = np.array([0.0, -1.0, 0.0])
        h = alt - alt.dot(up) * up
    ex = h / np.linalg.norm(h)
    ey = np.cross(up, ex)
    cam_from_world = np.stack([ex, ey, up], axis=1)  # columns = world axes in camera coords
    return cam_from_world.T


def yaw_of(world_from_cam: np.ndarray) -> np.ndarray | float:
    """Heading of the optical axis: atan2 of its horizontal projection (0 = +x). (..., 4, 4)."""
    R = np.asarray(world_from_cam)[..., :3, :3]
    fwd = R[..., :, 2]
    # For a camera looking straight up/down the heading of its image-up axis is used.
    up_axis = -R[..., :, 1]
    horiz = np.hypot(fwd[..., 0], fwd[..., 1])
    use = np.where(horiz[..., None] > 1e-6, fwd, np.sign(fwd[..., 2:3]) * -up_axis)
    out = np.arctan2(use[..., 1], use[..., 0])
    return float(out) if np.ndim(out) == 0 else out


def rotation_from_yaw_tilt(yaw: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) @ tilt.  yaw (N,), tilt (3, 3) -> (N, 3, 3) float64."""
    return rot_z(np.asarray(yaw, dtype=np.float64)) @ np.asarray(tilt, dtype=np.float64)


def pose_from_state(xyz: np.ndarray, yaw: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """world_from_cam poses (N, 4, 4) float32 from positions (N, 3), yaws (N,) and one tilt."""
    xyz = np.atleast_2d(np.asarray(xyz, dtype=np.float64))
    yaw = np.atleast_1d(np.asarray(yaw, dtype=np.float64))
    T = np.zeros((len(yaw), 4, 4), dtype=np.float32)
    T[:, :3, :3] = rotation_from_yaw_tilt(yaw, tilt)
    T[:, :3, 3] = xyz
    T[:, 3, 3] = 1.0
    return T


def state_from_pose(world_from_cam: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """(xyz (3,), yaw, tilt (3, 3)) of one pose, with tilt from its gravity direction."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    tilt = tilt_from_gravity(gravity_in_camera(T))
    # yaw is the rotation about z that maps the tilt onto the pose: Rz(yaw) = R tilt^T.
    M = T[:3, :3] @ tilt.T
    yaw = math.atan2(M[1, 0], M[0, 0])
    return T[:3, 3].copy(), yaw, tilt


def relative_motion(a_from_cam0: np.ndarray, a_from_cam1: np.ndarray) -> np.ndarray:
    """4-DoF motion (dx, dy, dz, dyaw) from pose 0 to pose 1, both in a gravity-aligned frame.

    The translation is expressed in the heading frame of pose 0 (rotated by -yaw0 about z),
    so it can be applied to any particle with :func:`oplus`. Pitch/roll are not part of it.
    """
    p0, y0, _ = state_from_pose(a_from_cam0)
    p1, y1, _ = state_from_pose(a_from_cam1)
    d = rot_z(-y0) @ (p1 - p0)
    return np.array([d[0], d[1], d[2], float(wrap_angle(y1 - y0))])


def oplus(xyz: np.ndarray, yaw: np.ndarray, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compose particles with 4-DoF motions (the paper's oplus).

    xyz (N, 3), yaw (N,), motion (4,) or (N, 4) as from :func:`relative_motion`.
    Returns (xyz' (N, 3), yaw' (N,)) with xyz' = xyz + Rz(yaw) d and yaw' = wrap(yaw + dyaw).
    """
    m = np.broadcast_to(np.asarray(motion, dtype=np.float64), (len(yaw), 4))
    c, s = np.cos(yaw), np.sin(yaw)
    dx = c * m[:, 0] - s * m[:, 1]
    dy = s * m[:, 0] + c * m[:, 1]
    out_xyz = np.asarray(xyz, dtype=np.float64) + np.stack([dx, dy, m[:, 2]], axis=1)
    return out_xyz, wrap_angle(np.asarray(yaw, dtype=np.float64) + m[:, 3])


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) between rotations (..., 3, 3)."""
    M = np.swapaxes(R_a, -1, -2) @ R_b
    tr = np.clip((np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(tr))


def pose_errors(world_from_cam_est: np.ndarray, world_from_cam_gt: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation error deg) of one estimate against ground truth."""
    e, g = np.asarray(world_from_cam_est, float), np.asarray(world_from_cam_gt, float)
    return float(np.linalg.norm(e[:3, 3] - g[:3, 3])), float(rotation_error_deg(e[:3, :3], g[:3, :3]))


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


# --------------------------------------------------------------------------------------------
# Ray bundles


@dataclass(frozen=True, eq=False)
class RayBundle:
    """Rays through the centres of the stride cells of a W x H image, and their patches.

    The cell grid (rows x cols = H//s x W//s) is centred in the image, so the margin left by a
    stride that does not divide the image is split evenly. Each ray's patch is chosen from its
    pixel coordinate, so any stride works with any patch grid (docs/reference.md, B2 and B3).
    """

    stride: int
    width: int
    height: int
    rows: int
    cols: int
    patch_cols: int
    patch_rows: int
    dirs_cam: np.ndarray  #: (R, 3) float32 unit directions in the camera frame, row-major
    pixels: np.ndarray  #: (R, 2) float32 (u, v) OpenCV pixel coordinates
    z_factor: np.ndarray  #: (R,) float32, Z-depth = range * z_factor
    patch_index: np.ndarray  #: (R,) int32 row-major patch id (row * patch_cols + col)
    patch_counts: np.ndarray  #: (P,) int32 rays per patch

    @property
    def n_rays(self) -> int:
        return self.rows * self.cols

    @functools.cached_property
    def patch_order(self) -> np.ndarray:
        """(R,) int64 ray indices grouped by patch (stable): ``patch_index[patch_order]`` is sorted."""
        o = np.argsort(self.patch_index, kind="stable").astype(np.int64)
        o.setflags(write=False)
        return o

    @functools.cached_property
    def slot_order(self) -> np.ndarray | None:
        """(R,) int64 ray indices slot-major when all patches have the same count r: the
        first ray of every patch, then the second, ... (``x[:, slot_order].reshape(N, r, P)``
        has the patches on the contiguous last axis); None when the counts differ."""
        r = self.rays_per_patch
        if r == 0:
            return None
        o = np.ascontiguousarray(self.patch_order.reshape(self.n_patches, r).T.ravel())
        o.setflags(write=False)
        return o

    @functools.cached_property
    def rays_per_patch(self) -> int:
        """Rays in every patch when all patches have the same count, else 0."""
        c = self.patch_counts
        return int(c[0]) if len(c) and np.all(c == c[0]) else 0

    @property
    def n_patches(self) -> int:
        return self.patch_cols * self.patch_rows


@functools.lru_cache(maxsize=64)
def ray_bundle(intr: Intrinsics, stride: int, patch_grid: tuple[int, int] = (16, 9)) -> RayBundle:
    """The cached ray bundle for ``intr`` at ``stride``; ``patch_grid`` is (cols, rows)."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    W, H = intr.width, intr.height
    cols, rows = W // stride, H // stride
    if cols < 1 or rows < 1:
        raise ValueError(f"stride {stride} is larger than the {W}x{H} image")
    off_u = (W - cols * stride) / 2.0
    off_v = (H - rows * stride) / 2.0
    # Continuous cell centre c*s + s/2 (+ margin) -> OpenCV coordinate (minus 0.5).
    u = off_u + np.arange(cols) * stride + stride / 2.0 - 0.5
    v = off_v + np.arange(rows) * stride + stride / 2.0 - 0.5
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1)
    d = np.stack([(pix[:, 0] - intr.cx) / intr.fx, (pix[:, 1] - intr.cy) / intr.fy,
                  np.ones(len(pix))], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pc, pr = patch_grid
    pcol = np.clip(np.floor((pix[:, 0] + 0.5) * pc / W), 0, pc - 1).astype(np.int32)
    prow = np.clip(np.floor((pix[:, 1] + 0.5) * pr / H), 0, pr - 1).astype(np.int32)
    pidx = (prow * pc + pcol).astype(np.int32)
    counts = np.bincount(pidx, minlength=pc * pr).astype(np.int32)
    arrays = [pix.astype(np.float32), d.astype(np.float32), d[:, 2].astype(np.float32), pidx, counts]
    for a in arrays:
        a.setflags(write=False)
    return RayBundle(stride=stride, width=W, height=H, rows=rows, cols=cols, patch_cols=pc,
                     patch_rows=pr, pixels=arrays[0], dirs_cam=arrays[1], z_factor=arrays[2],
                     patch_index=arrays[3], patch_counts=arrays[4])
