"""Per-object meshes: :func:`split_by_instance` (faces whose three vertices share an instance id,
re-indexed), :func:`simplify_mesh` (quadric decimation), :func:`hull_pieces` (a coarse mesh
from an object's *point set*: convex hulls of overlapping grid cells, so an L-shaped wall
stays L-shaped).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .common import DatasetError


@dataclass
class ObjectPart:
    """One map object before it becomes a SceneObject."""

    instance_id: int
    label: str
    semantic_class: int
    vertices: np.ndarray  #: (V, 3) float32
    faces: np.ndarray  #: (F, 3) int32
    colors: np.ndarray  #: (V, 3) uint8
    attributes: dict = field(default_factory=dict)


def face_majority(faces: np.ndarray, vertex_ids: np.ndarray, none: int = 0) -> np.ndarray:
    """(F,) label per face: the label shared by at least two of its vertices, else ``none``
    (per-face labels instead of the first vertex's; docs/reference.md, B12)."""
    a, b, c = (np.asarray(vertex_ids)[faces[:, k]] for k in range(3))
    return np.where((a == b) | (a == c), a, np.where(b == c, b, none))


def split_by_instance(vertices: np.ndarray, faces: np.ndarray, vertex_ids: np.ndarray,
                      colors: np.ndarray | None = None, min_faces: int = 1) -> dict[int, tuple]:
    """Per-object meshes: the faces whose three vertices share an instance id (> 0), with
    their vertices re-indexed. -> {id: (V (n, 3) float32, F (m, 3) int32, C (n, 3) uint8)}."""
    ids = np.asarray(vertex_ids)
    f = np.asarray(faces, np.int64)
    fa = ids[f[:, 0]]
    same = (fa == ids[f[:, 1]]) & (fa == ids[f[:, 2]]) & (fa > 0)
    out = {}
    col = colors if colors is not None else np.full((len(vertices), 3), 160, np.uint8)
    order = np.argsort(fa[same], kind="stable")
    fs, la = f[same][order], fa[same][order]
    bounds = np.flatnonzero(np.diff(la)) + 1
    for chunk, lab in zip(np.split(fs, bounds), la[np.concatenate([[0], bounds])] if len(la) else []):
        if len(chunk) < min_faces:
            continue
        used, inv = np.unique(chunk.ravel(), return_inverse=True)
        out[int(lab)] = (np.asarray(vertices)[used].astype(np.float32), inv.reshape(-1, 3).astype(np.int32),
                         np.asarray(col)[used].astype(np.uint8))
    return out


def simplify_mesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, ratio: float,
                  min_faces: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadric decimation (fast-simplification) keeping ``ratio`` of the faces; colours are
    carried over from the nearest original vertex."""
    if ratio >= 1.0 or len(faces) <= min_faces:
        return vertices, faces, colors
    import fast_simplification
    from scipy.spatial import cKDTree

    target = max(min_faces, int(round(len(faces) * ratio)))
    reduction = 1.0 - target / len(faces)
    v, f = fast_simplification.simplify(np.asarray(vertices, np.float32), np.asarray(faces, np.int32),
                                        target_reduction=float(np.clip(reduction, 0.0, 0.99)), agg=7.0)
    if len(f) == 0:
        return vertices, faces, colors
    used, inv = np.unique(np.asarray(f).ravel(), return_inverse=True)
    v = np.asarray(v)[used]
    _, nn = cKDTree(np.asarray(vertices, np.float64)).query(v)
    return v.astype(np.float32), inv.reshape(-1, 3).astype(np.int32), np.asarray(colors)[nn].astype(np.uint8)


def check_hull_options(colour_k: int, max_edge: float | None) -> None:
    """``hull_pieces``' colouring options, checked (one-line ``DatasetError``)."""
    if int(colour_k) < 1:
        raise DatasetError(f"hull colour k must be >= 1 (scan points averaged per vertex), got {colour_k}")
    if max_edge is not None and not max_edge > 0:
        raise DatasetError(f"hull max edge must be > 0 m (or none: no subdivision), got {max_edge}")


def hull_pieces(points: np.ndarray, colors: np.ndarray | None = None, cell: float = 0.5,
                margin: float = 0.05, thickness: float = 0.01, min_points: int = 4,
                colour_k: int = 1, max_edge: float | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A coarse closed mesh from an object's point set (no faces known): the convex hulls of
    the points in each cell of a ``cell``-metre grid, every cell grown by ``margin`` so that
    neighbouring pieces overlap (no cracks for rays to slip through).

    A single convex hull would fill the room for an L-shaped wall or a corner counter; pieces
    keep such shapes. Flat pieces are thickened by ``thickness`` along their normal (qhull
    fails on coplanar sets). Hull vertices take the mean colour of their ``colour_k`` nearest
    input points (1: the nearest point's, a single sample at the piece's corner). ``max_edge``
    (m): faces are first subdivided (trimesh) until no edge is longer, so the colour can vary
    within a piece instead of being interpolated across it.
    -> (V (n, 3) float32, F (m, 3) int32, C (n, 3) uint8).
    """
    check_hull_options(colour_k, max_edge)
    from scipy.spatial import ConvexHull, QhullError, cKDTree

    P = np.asarray(points, np.float64)
    C = np.full((len(P), 3), 160, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    if len(P) < min_points:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8)
    lo = P.min(0)
    key = np.floor((P - lo) / cell).astype(np.int64)
    dims = key.max(0) + 1
    tree = cKDTree(P)
    Vs, Fs, Cs, off = [], [], [], 0
    for k in np.unique(key[:, 0] * dims[1] * dims[2] + key[:, 1] * dims[2] + key[:, 2]):
        ix, iy, iz = k // (dims[1] * dims[2]), (k // dims[2]) % dims[1], k % dims[2]
        a = lo + np.array([ix, iy, iz]) * cell - margin
        b = a + cell + 2 * margin
        sel = np.all((P >= a) & (P <= b), axis=1)
        pts = P[sel]
        if len(pts) < min_points:
            continue
        c = pts.mean(0)
        # principal axes: thicken along the smallest one if the set is (nearly) flat
        _, s, vt = np.linalg.svd(pts - c, full_matrices=False)
        if len(s) < 3 or s[-1] / max(np.sqrt(len(pts)), 1) < thickness / 4:
            nrm = vt[-1] if len(vt) == 3 else np.cross(vt[0], vt[1] if len(vt) > 1 else [0, 0, 1])
            pts = np.concatenate([pts + thickness / 2 * nrm, pts - thickness / 2 * nrm])
        try:
            h = ConvexHull(pts)
        except (QhullError, ValueError):
            continue
        used, inv = np.unique(h.simplices.ravel(), return_inverse=True)
        hv = pts[used]
        F = inv.reshape(-1, 3)
        # outward winding: normals point away from the piece's centroid
        cen = hv.mean(0)
        tri = hv[F]
        nr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        flip = np.einsum("ij,ij->i", nr, tri.mean(1) - cen) < 0
        F[flip] = F[flip][:, ::-1]
        if max_edge is not None:
            from trimesh.remesh import subdivide_to_size

            hv, F = subdivide_to_size(hv, F, max_edge=max_edge)
        _, nn = tree.query(hv, k=min(int(colour_k), len(P)))
        col = np.rint(C[nn.reshape(len(hv), -1)].astype(np.float64).mean(1)).astype(np.uint8)  # k = 1: exact
        Vs.append(hv)
        Fs.append(F + off)
        Cs.append(col)
        off += len(hv)
    if not Vs:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8)
    return (np.concatenate(Vs).astype(np.float32), np.concatenate(Fs).astype(np.int32),
            np.concatenate(Cs).astype(np.uint8))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, np.float64)
    return p @ np.asarray(T, np.float64)[:3, :3].T + np.asarray(T, np.float64)[:3, 3]
