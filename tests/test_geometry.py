import math

import numpy as np
from hypothesis import given, settings, strategies as st

from sg2loc.core.geometry import (
    Intrinsics, gravity_in_camera, invert, oplus, pose_from_state, ray_bundle, relative_motion,
    rotation_error_deg, state_from_pose, tilt_from_gravity, tilt_matrix, wrap_angle, yaw_of,
)

angles = st.floats(-math.pi, math.pi, allow_nan=False)
small = st.floats(-0.35, 0.35, allow_nan=False)
coord = st.floats(-20, 20, allow_nan=False)


@given(yaw=angles, pitch=small, roll=small, x=coord, y=coord, z=coord)
@settings(max_examples=200, deadline=None)
def test_state_pose_round_trip(yaw, pitch, roll, x, y, z):
    tilt = tilt_matrix(pitch, roll)
    T = pose_from_state(np.array([[x, y, z]]), np.array([yaw]), tilt)[0].astype(np.float64)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    xyz, yaw2, tilt2 = state_from_pose(T)
    assert np.allclose(xyz, [x, y, z], atol=1e-4)
    assert abs(wrap_angle(yaw2 - yaw)) < 1e-4
    assert np.allclose(tilt2, tilt, atol=1e-4)


@given(yaw=angles, pitch=small, roll=small)
@settings(max_examples=100, deadline=None)
def test_tilt_depends_on_gravity_only(yaw, pitch, roll):
    """Regression for docs/reference.md, B5: the tilt carries no heading information."""
    tilt = tilt_matrix(pitch, roll)
    T = pose_from_state(np.zeros((1, 3)), np.array([yaw]), tilt)[0]
    g = gravity_in_camera(T)
    assert np.allclose(g, gravity_in_camera(pose_from_state(np.zeros((1, 3)), np.array([0.0]), tilt)[0]), atol=1e-5)
    assert np.allclose(tilt_from_gravity(g), tilt, atol=1e-4)
    assert abs(wrap_angle(yaw_of(T) - yaw)) < 1e-4


@given(yaw0=angles, pitch=small, roll=small, m=st.tuples(coord, coord, st.floats(-1, 1), angles))
@settings(max_examples=200, deadline=None)
def test_oplus_inverts_relative_motion(yaw0, pitch, roll, m):
    tilt = tilt_matrix(pitch, roll)
    xyz0 = np.array([[1.0, -2.0, 1.5]])
    xyz1, yaw1 = oplus(xyz0, np.array([yaw0]), np.array(m))
    T0 = pose_from_state(xyz0, [yaw0], tilt)[0].astype(np.float64)
    T1 = pose_from_state(xyz1, yaw1, tilt)[0].astype(np.float64)
    rel = relative_motion(T0, T1)
    assert np.allclose(rel[:3], m[:3], atol=1e-3)
    assert abs(wrap_angle(rel[3] - m[3])) < 1e-4


@given(a=st.tuples(coord, coord, angles), b=st.tuples(coord, coord, angles), yaw=angles)
@settings(max_examples=100, deadline=None)
def test_oplus_is_frame_independent(a, b, yaw):
    """Motion between two odometry poses applies the same in any rotated/translated frame."""
    tilt = tilt_matrix(0.05, -0.02)
    T0 = pose_from_state([[a[0], a[1], 1.5]], [a[2]], tilt)[0].astype(np.float64)
    T1 = pose_from_state([[b[0], b[1], 1.7]], [b[2]], tilt)[0].astype(np.float64)
    G = np.eye(4); G[:3, :3] = pose_from_state([[0, 0, 0]], [yaw], np.eye(3))[0, :3, :3]; G[:3, 3] = (3, -1, 0.2)
    r0, r1 = relative_motion(T0, T1), relative_motion(G @ T0, G @ T1)
    assert np.allclose(r0[:3], r1[:3], atol=1e-3) and abs(wrap_angle(r0[3] - r1[3])) < 1e-4


def test_yaw_wraps():
    xyz, yaw = oplus(np.zeros((1, 3)), np.array([3.1]), np.array([0, 0, 0, 0.2]))
    assert -math.pi <= yaw[0] < math.pi and abs(yaw[0] - (3.3 - 2 * math.pi)) < 1e-9


def test_invert_and_rotation_error():
    T = pose_from_state([[1, 2, 3]], [0.3], tilt_matrix(0.1, 0.0))[0].astype(np.float64)
    assert np.allclose(invert(T) @ T, np.eye(4), atol=1e-6)
    R2 = pose_from_state([[0, 0, 0]], [0.3 + math.radians(5)], tilt_matrix(0.1, 0.0))[0, :3, :3]
    assert abs(rotation_error_deg(T[:3, :3], R2.astype(float)) - 5.0) < 1e-3


def test_intrinsics_scaling_keeps_pixel_centres():
    K = Intrinsics(500, 500, 319.5, 179.5, 640, 360)
    k2 = K.scaled(320, 180)
    assert (k2.fx, k2.cx, k2.cy) == (250, 159.5, 89.5)
    assert K.scaled(640, 360) == K


@given(stride=st.integers(1, 40), pc=st.integers(1, 32), pr=st.integers(1, 24))
@settings(max_examples=60, deadline=None)
def test_ray_bundle_patches_cover_the_image(stride, pc, pr):
    """Regression for docs/reference.md, B2/B3: each ray's patch comes from its own pixel."""
    K = Intrinsics(500, 480, 323.0, 241.0, 648, 484)
    b = ray_bundle(K, stride, (pc, pr))
    u, v = b.pixels[:, 0], b.pixels[:, 1]
    assert b.n_rays == (648 // stride) * (484 // stride)
    # Rays are centred in the image: symmetric margins.
    assert abs((u.min() + u.max()) / 2 - (648 - 1) / 2) < 1e-3
    assert abs((v.min() + v.max()) / 2 - (484 - 1) / 2) < 1e-3
    pcol = b.patch_index % pc
    prow = b.patch_index // pc
    assert np.all(pcol == np.minimum(((u + 0.5) * pc / 648).astype(int), pc - 1))
    assert np.all(prow == np.minimum(((v + 0.5) * pr / 484).astype(int), pr - 1))
    assert b.patch_counts.sum() == b.n_rays
    assert np.allclose(np.linalg.norm(b.dirs_cam, axis=1), 1, atol=1e-5)
    # The ray through (u, v) projects back to (u, v).
    d = b.dirs_cam.astype(np.float64)
    assert np.allclose(d[:, 0] / d[:, 2] * K.fx + K.cx, u, atol=1e-2)


def test_stride8_patch_assignment_has_no_drift():
    """3RScan stride 8 at 960x540 with 16x9 patches: every patch holds rays of its own 60 px cell."""
    K = Intrinsics(760, 760, 479.5, 269.5, 960, 540)
    b = ray_bundle(K, 8, (16, 9))
    pcol = b.patch_index % 16
    assert np.all(b.pixels[:, 0] >= pcol * 60 - 0.5) and np.all(b.pixels[:, 0] < (pcol + 1) * 60 - 0.5)
    assert b.patch_counts.min() > 0
