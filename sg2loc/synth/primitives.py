"""Geometric primitives for procedural furniture: boxes (optionally rounded), cylinders, ellipsoids,
surfaces of revolution and subdivided planes, each tagged with a material and a base colour.

A `Part` lives in its object's frame (metres, z up, origin at the centre of the object's footprint on
the floor, front facing +y). `tex_from_object` maps object coordinates into the primitive's own
frame, reordered so axis 0 is the longest extent and axis 2 the thinnest: textures use it for grain
direction and in-plane patterns.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from .materials import COLORS


@dataclass
class Part:
    mesh: trimesh.Trimesh
    material: str
    color: tuple[float, float, float]
    tex_from_object: np.ndarray = field(default_factory=lambda: np.eye(4))
    # 'coarse' = False: detail that a scan-derived coarse mesh would not resolve (e.g. a thin cord)
    coarse: bool = True

    def transformed(self, T: np.ndarray) -> "Part":
        """The part moved by object-frame transform T (4, 4); the texture sticks to the surface."""
        m = self.mesh.copy()
        m.apply_transform(T)
        return Part(m, self.material, self.color, self.tex_from_object @ np.linalg.inv(T), self.coarse)


def _color(c) -> tuple[float, float, float]:
    if isinstance(c, str):
        return COLORS[c]
    return tuple(float(x) for x in c)


def rz(yaw: float) -> np.ndarray:
    """(4, 4) rotation about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def translate(xyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def _tex_frame(extents: np.ndarray, center_T: np.ndarray) -> np.ndarray:
    """object -> texture frame: inverse placement, then axes ordered longest .. thinnest."""
    order = np.argsort(-np.asarray(extents), kind="stable")
    P = np.zeros((4, 4))
    P[3, 3] = 1
    for new, old in enumerate(order):
        P[new, old] = 1
    return P @ np.linalg.inv(center_T)


def _axis_samples(half: float, r: float, step: float = 0.06, n_round: int = 4) -> np.ndarray:
    """Grid coordinates along one axis: dense in the rounding bands, sparse inside."""
    inner = half - r
    band = inner + r * np.sin(np.linspace(0, np.pi / 2, n_round + 1))[1:]
    n_in = max(1, int(np.ceil(2 * inner / step)))
    mid = np.linspace(-inner, inner, n_in + 1)
    return np.unique(np.round(np.concatenate([-band[::-1], mid, band]), 9))


def _grid_face(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A, B = np.meshgrid(a, b, indexing="xy")
    idx = np.arange(A.size).reshape(A.shape)
    q0, q1, q2, q3 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3), np.stack([q0, q2, q3], -1).reshape(-1, 3)])
    return np.stack([A.ravel(), B.ravel()], 1), f


def _rounded_box(size: np.ndarray, r: float) -> trimesh.Trimesh:
    """Box with rounded edges and corners: a box grid, dense near the edges, projected onto the
    rounded-box surface (inner box grown by r)."""
    h = size / 2
    ax = [_axis_samples(h[i], r) for i in range(3)]
    verts, faces, off = [], [], 0
    for n in range(3):
        i, j = [k for k in range(3) if k != n]
        uv, f = _grid_face(ax[i], ax[j])
        for sgn in (-1.0, 1.0):
            v = np.zeros((len(uv), 3))
            v[:, i], v[:, j], v[:, n] = uv[:, 0], uv[:, 1], sgn * h[n]
            ff = f if (sgn > 0) == ((n == 1) == False) else f[:, ::-1]
            verts.append(v)
            faces.append(ff + off)
            off += len(v)
    m = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=True)
    m.fix_normals()
    v = m.vertices
    inner = h - r
    q = np.clip(v, -inner, inner)
    d = v - q
    nrm = np.linalg.norm(d, axis=1, keepdims=True)
    return trimesh.Trimesh(q + r * d / np.maximum(nrm, 1e-12), m.faces, process=False)


def box(size, center, material: str, color, yaw: float = 0.0, round_r: float = 0.0,
        coarse: bool = True) -> Part:
    """Axis-aligned (then yawed) box. size (3,), center (3,) = box centre in object frame.

    round_r > 0 rounds edges and corners: the box is subdivided and every vertex is pulled onto the
    rounded-box surface (inner box + radius), which gives soft cushions and mattresses.
    """
    size = np.asarray(size, float)
    T = translate(center) @ rz(yaw)
    if round_r > 0:
        r = min(round_r, 0.49 * float(size.min()))
        m = _rounded_box(size, r)
    else:
        m = trimesh.creation.box(extents=size)
    m.apply_transform(T)
    return Part(m, material, _color(color), _tex_frame(size, T), coarse)


def cylinder(radius: float, height: float, center, material: str, color, sections: int = 20,
             axis: str = "z", coarse: bool = True) -> Part:
    """Closed cylinder, centre `center`, along object axis `axis`."""
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    R = np.eye(4)
    if axis == "x":
        R = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    elif axis == "y":
        R = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    T = translate(center) @ R
    m.apply_transform(T)
    ext = np.array([2 * radius, 2 * radius, height])
    return Part(m, material, _color(color), _tex_frame(ext, T), coarse)


def ellipsoid(radii, center, material: str, color, subdivisions: int = 3, bumps: float = 0.0,
              seed: int = 0, coarse: bool = True) -> Part:
    """Ellipsoid with optional smooth radial bumps (foliage, pillows)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = m.vertices.copy()
    if bumps > 0:
        from .noise import fbm
        k = fbm(v * 1.0, 2.2, 3, seed).astype(float)
        v = v * (1.0 + bumps * (k[:, None] - 0.5) * 2.0)
    v = v * np.asarray(radii, float) + np.asarray(center, float)
    m = trimesh.Trimesh(v, m.faces, process=False)
    return Part(m, material, _color(color), _tex_frame(2 * np.asarray(radii), translate(center)), coarse)


def revolve(profile, center, material: str, color, sections: int = 24, coarse: bool = True) -> Part:
    """Surface of revolution about z. profile: (K, 2) of (radius, z) from bottom to top."""
    prof = np.asarray(profile, float)
    m = trimesh.creation.revolve(prof, sections=sections)
    T = translate(center)
    m.apply_transform(T)
    rmax = float(prof[:, 0].max())
    ext = np.array([2 * rmax, 2 * rmax, float(np.ptp(prof[:, 1]))])
    return Part(m, material, _color(color), _tex_frame(ext, T), coarse)


def plane(width: float, height: float, T: np.ndarray, material: str, color, cell: float = 0.25) -> Part:
    """A subdivided rectangle in the local x-y plane (normal +z), placed by T (4, 4)."""
    nx = max(1, int(np.ceil(width / cell)))
    ny = max(1, int(np.ceil(height / cell)))
    xs = np.linspace(-width / 2, width / 2, nx + 1)
    ys = np.linspace(-height / 2, height / 2, ny + 1)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = np.arange(v.shape[0]).reshape(ny + 1, nx + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    m = trimesh.Trimesh(v, f, process=False)
    m.apply_transform(T)
    return Part(m, material, _color(color), _tex_frame(np.array([width, height, 0.0]), T))


def folded_sheet(width: float, height: float, fold: float, amp: float, center, material: str, color,
                 coarse: bool = True) -> Part:
    """A vertical sheet with sinusoidal folds (curtain), in the x-z plane, folds along x."""
    nx = max(8, int(width / (fold / 6)))
    nz = max(2, int(height / 0.2))
    xs = np.linspace(-width / 2, width / 2, nx + 1)
    zs = np.linspace(0, height, nz + 1)
    X, Z = np.meshgrid(xs, zs, indexing="xy")
    Y = amp * np.sin(2 * np.pi * X / fold)
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1) + np.asarray(center, float)
    idx = np.arange(v.shape[0]).reshape(nz + 1, nx + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    m = trimesh.Trimesh(v, f, process=False)
    return Part(m, material, _color(color), _tex_frame(np.array([width, 0.0, height]), translate(center)), coarse)
