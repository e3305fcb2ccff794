"""Shared helpers of the dataset importers (ScanNet, 3RScan): file readers, coarse per-object
meshes, ground-truth label images, depth registration, query sequences and the native writer.

Everything an importer produces is the native layout of docs/scene-format.md, so the CLI, the
API and the explorer work on imported data unchanged. What is *not* real data is marked in the
metadata: object embeddings (class + instance prototypes, as for the sample scenes, unless real
SceneGraphLoc features are imported) and odometry (ground-truth relative motion plus simulated
drift; real RGB-D scans ship no VIO).

Main pieces:

- :func:`read_ply` (ASCII and binary PLY, any vertex properties, triangle/polygon faces),
  :func:`read_obj` (Wavefront OBJ with UVs, its mtl texture) and :func:`texture_vertex_colors`.
- :func:`split_by_instance` (faces whose three vertices share an instance id, re-indexed: the
  per-object meshes of README step 4), :func:`simplify_mesh` (quadric decimation), and
  :func:`hull_pieces` (a coarse mesh from an object's *point set*: convex hulls of overlapping
  grid cells, so an L-shaped wall stays L-shaped).
- :class:`LabelProjector`: ray-casts the labelled mesh (majority label per face) at every pixel
  of a frame from its GT pose (the per-pixel counterpart of ScanNet's ``gt_patch_anno``).
- :func:`register_depth`: depth image in its own camera -> Z-depth in the colour camera's
  optical centre (reference bug 9.4); the library then samples it with its own intrinsics.
- :func:`split_sequences`: a time-ordered frame list -> runs of consecutive frames with
  moderate gaps.
- :func:`write_dataset`: scenes + sequences -> native folders and ``index.json``.
"""

from __future__ import annotations

import json
import re
import shutil
import warnings
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

from ..geometry import Intrinsics, invert, ray_bundle
from ..scene import SceneFormatError, SceneGraph, SceneObject

IMPORTER_VERSION = "1.0"
EMBED_DIM = 400  #: SceneGraphLoc's object embedding size (as sg2loc.synth.embeddings)
RESCAN_COS = 0.97  #: cosine between an object's embedding in two scans (as the samples)
JPEG_QUALITY = 92


class DatasetError(SceneFormatError):
    """An input folder or file is missing or malformed (one-line message)."""


# ------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class PlyElement:
    name: str
    count: int
    props: list  #: [(name, dtype str)] scalars or [(name, (count dtype, item dtype))] lists


@dataclass
class PlyData:
    """A parsed PLY: ``vertex`` structured array, ``faces`` (F, 3) int64 (triangulated) or None,
    ``elements`` every element's structured array (list properties as object arrays),
    ``format`` and the header ``comments``."""

    vertex: np.ndarray
    faces: np.ndarray | None
    elements: dict
    format: str
    comments: list

    @property
    def xyz(self) -> np.ndarray:
        v = self.vertex
        return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)

    def colors(self) -> np.ndarray | None:
        names = self.vertex.dtype.names
        if not all(c in names for c in ("red", "green", "blue")):
            return None
        v = self.vertex
        return np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)


def _parse_ply_header(f, path) -> tuple[str, list, list, int]:
    magic = f.readline().strip()
    if magic != b"ply":
        raise DatasetError(f"{path}: not a PLY file")
    fmt, elements, comments = None, [], []
    while True:
        line = f.readline()
        if not line:
            raise DatasetError(f"{path}: PLY header has no end_header")
        t = line.decode("ascii", "replace").split()
        if not t:
            continue
        if t[0] == "format":
            fmt = t[1]
        elif t[0] in ("comment", "obj_info"):
            comments.append(" ".join(t[1:]))
        elif t[0] == "element":
            elements.append(PlyElement(t[1], int(t[2]), []))
        elif t[0] == "property":
            if not elements:
                raise DatasetError(f"{path}: PLY property before any element")
            if t[1] == "list":
                elements[-1].props.append((t[4], (_PLY_TYPES[t[2]], _PLY_TYPES[t[3]])))
            else:
                elements[-1].props.append((t[2], _PLY_TYPES[t[1]]))
        elif t[0] == "end_header":
            break
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DatasetError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, comments, f.tell()


def _triangulate(polys: list) -> np.ndarray:
    tris = []
    for p in polys:
        p = np.asarray(p, np.int64)
        for k in range(1, len(p) - 1):
            tris.append((p[0], p[k], p[k + 1]))
    return np.asarray(tris, np.int64).reshape(-1, 3)


def read_ply(path: str | Path) -> PlyData:
    """Read an ASCII or binary PLY with any scalar vertex properties and list faces."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    with open(path, "rb") as f:
        fmt, elements, comments, start = _parse_ply_header(f, path)
        data = f.read()
    out: dict = {}
    faces = None
    if fmt == "ascii":
        lines = data.decode("ascii", "replace").split("\n")
        pos = 0
        for el in elements:
            block = [ln for ln in lines[pos:pos + el.count]]
            pos += el.count
            if len(block) < el.count:
                raise DatasetError(f"{path}: PLY element {el.name} has {len(block)} of {el.count} rows")
            if all(not isinstance(t, tuple) for _, t in el.props):
                vals = np.array(" ".join(block).split(), dtype=np.float64)
                if vals.size != el.count * len(el.props):
                    raise DatasetError(f"{path}: PLY element {el.name}: expected {len(el.props)} values per row")
                vals = vals.reshape(el.count, len(el.props))
                arr = np.empty(el.count, dtype=[(n, t) for n, t in el.props])
                for k, (n, t) in enumerate(el.props):
                    arr[n] = vals[:, k].astype(t)
                out[el.name] = arr
            else:
                rows = []
                for ln in block:
                    tok = ln.split()
                    row, i = [], 0
                    for n, t in el.props:
                        if isinstance(t, tuple):
                            c = int(tok[i])
                            row.append([int(x) for x in tok[i + 1:i + 1 + c]])
                            i += 1 + c
                        else:
                            row.append(float(tok[i]))
                            i += 1
                    rows.append(row)
                out[el.name] = rows
    else:
        end = "<" if fmt == "binary_little_endian" else ">"
        off = 0
        for el in elements:
            lists = [n for n, t in el.props if isinstance(t, tuple)]
            if not lists:
                dt = np.dtype([(n, end + t) for n, t in el.props])
                arr = np.frombuffer(data, dtype=dt, count=el.count, offset=off)
                off += dt.itemsize * el.count
                out[el.name] = arr.astype(dt.newbyteorder("="))
                continue
            # fast path: one list property whose count is always 3 (triangles)
            fields = []
            for n, t in el.props:
                if isinstance(t, tuple):
                    fields += [(n + "__n", end + t[0]), (n, end + t[1], (3,))]
                else:
                    fields.append((n, end + t))
            dt = np.dtype(fields)
            ok = False
            if len(lists) == 1 and off + dt.itemsize * el.count <= len(data):
                arr = np.frombuffer(data, dtype=dt, count=el.count, offset=off)
                if np.all(arr[lists[0] + "__n"] == 3):
                    ok = True
                    off += dt.itemsize * el.count
                    out[el.name] = arr
            if not ok:  # general path: variable-length lists
                rows = []
                for _ in range(el.count):
                    row = []
                    for n, t in el.props:
                        if isinstance(t, tuple):
                            cdt, idt = np.dtype(end + t[0]), np.dtype(end + t[1])
                            c = int(np.frombuffer(data, cdt, 1, off)[0])
                            off += cdt.itemsize
                            row.append(np.frombuffer(data, idt, c, off).tolist())
                            off += idt.itemsize * c
                        else:
                            sdt = np.dtype(end + t)
                            row.append(float(np.frombuffer(data, sdt, 1, off)[0]))
                            off += sdt.itemsize
                    rows.append(row)
                out[el.name] = rows
    if "vertex" not in out:
        raise DatasetError(f"{path}: PLY has no vertex element")
    if "face" in out:
        fel = next(e for e in elements if e.name == "face")
        fi = [k for k, (n, t) in enumerate(fel.props) if isinstance(t, tuple)]
        if fi:
            name = fel.props[fi[0]][0]
            fa = out["face"]
            if isinstance(fa, np.ndarray):
                faces = np.asarray(fa[name], np.int64).reshape(-1, 3)
            else:
                faces = _triangulate([r[fi[0]] for r in fa])
    return PlyData(vertex=out["vertex"], faces=faces, elements=out, format=fmt, comments=comments)


# ------------------------------------------------------------------------------------------
# OBJ (+ mtl texture)


@dataclass
class ObjMesh:
    vertices: np.ndarray  #: (V, 3) float64
    faces: np.ndarray  #: (F, 3) int64 vertex indices
    uvs: np.ndarray | None  #: (T, 2) float64 texture coordinates
    face_uvs: np.ndarray | None  #: (F, 3) int64 indices into uvs (-1 = none)
    vertex_colors: np.ndarray | None  #: (V, 3) uint8 if the file has "v x y z r g b"
    texture: Path | None  #: map_Kd of the first material, resolved


def read_obj(path: str | Path) -> ObjMesh:
    """Wavefront OBJ: ``v`` (optionally with colours), ``vt``, ``f`` (v, v/vt, v/vt/vn, v//vn;
    polygons are fanned; negative indices are relative), ``mtllib`` -> ``map_Kd``."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    V, VC, VT, F, FT = [], [], [], [], []
    mtllib = None
    with open(path, "r", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                t = line.split()
                V.append([float(x) for x in t[1:4]])
                if len(t) >= 7:
                    VC.append([float(x) for x in t[4:7]])
            elif line.startswith("vt "):
                t = line.split()
                VT.append([float(t[1]), float(t[2]) if len(t) > 2 else 0.0])
            elif line.startswith("f "):
                t = line.split()[1:]
                vi, ti = [], []
                for c in t:
                    p = c.split("/")
                    a = int(p[0])
                    vi.append(a - 1 if a > 0 else len(V) + a)
                    if len(p) > 1 and p[1]:
                        b = int(p[1])
                        ti.append(b - 1 if b > 0 else len(VT) + b)
                    else:
                        ti.append(-1)
                for k in range(1, len(vi) - 1):
                    F.append((vi[0], vi[k], vi[k + 1]))
                    FT.append((ti[0], ti[k], ti[k + 1]))
            elif line.startswith("mtllib "):
                mtllib = line.split(None, 1)[1].strip()
    texture = None
    if mtllib and (path.parent / mtllib).is_file():
        for ln in (path.parent / mtllib).read_text(errors="replace").splitlines():
            t = ln.strip().split(None, 1)
            if len(t) == 2 and t[0] == "map_Kd":
                cand = path.parent / t[1].strip()
                if cand.is_file():
                    texture = cand
                    break
    vc = None
    if VC and len(VC) == len(V):
        vc = np.asarray(VC)
        vc = np.clip(np.round(vc * 255 if vc.max() <= 1.0 else vc), 0, 255).astype(np.uint8)
    ft = np.asarray(FT, np.int64).reshape(-1, 3)
    return ObjMesh(vertices=np.asarray(V, np.float64).reshape(-1, 3), faces=np.asarray(F, np.int64).reshape(-1, 3),
                   uvs=np.asarray(VT, np.float64).reshape(-1, 2) if VT else None,
                   face_uvs=ft if VT and (ft >= 0).any() else None, vertex_colors=vc, texture=texture)


def texture_vertex_colors(mesh: ObjMesh, texture: np.ndarray | None = None) -> np.ndarray | None:
    """(V, 3) uint8 per-vertex colours: the mean texel over the face corners that use a vertex.

    Texel of (u, v): pixel (u (W-1), (1-v) (H-1)), v flipped (as the SG2Loc reference samples
    3RScan's ``mesh.refined_0.png``). ``texture`` is an RGB image; default: the mtl's map_Kd.
    """
    if mesh.face_uvs is None or mesh.uvs is None:
        return mesh.vertex_colors
    if texture is None:
        if mesh.texture is None:
            return mesh.vertex_colors
        bgr = cv2.imread(str(mesh.texture), cv2.IMREAD_COLOR)
        if bgr is None:
            return mesh.vertex_colors
        texture = bgr[:, :, ::-1]
    H, W = texture.shape[:2]
    vi, ti = mesh.faces.ravel(), mesh.face_uvs.ravel()
    ok = ti >= 0
    uv = mesh.uvs[ti[ok]]
    px = np.clip(np.round(uv[:, 0] * (W - 1)), 0, W - 1).astype(np.int64)
    py = np.clip(np.round((1.0 - uv[:, 1]) * (H - 1)), 0, H - 1).astype(np.int64)
    col = texture[py, px].astype(np.float64)
    n = len(mesh.vertices)
    acc = np.zeros((n, 3))
    cnt = np.bincount(vi[ok], minlength=n).astype(np.float64)
    for c in range(3):
        acc[:, c] = np.bincount(vi[ok], weights=col[:, c], minlength=n)
    out = np.where(cnt[:, None] > 0, acc / np.maximum(cnt, 1)[:, None], 128.0)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------
# Small text formats


def read_matrix(path: str | Path, shape=(4, 4)) -> np.ndarray:
    """A whitespace-separated matrix file (e.g. ScanNet ``pose/<i>.txt``, 3RScan ``pose.txt``).
    Non-finite values are kept (callers check with :func:`pose_is_valid`)."""
    path = Path(path)
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not a matrix file ({e})") from None
    n = int(np.prod(shape))
    if vals.size < n:
        raise DatasetError(f"{path}: expected {n} numbers, found {vals.size}")
    return vals[:n].reshape(shape)


def pose_is_valid(T: np.ndarray, tol: float = 1e-2) -> bool:
    """Finite, rotation block orthonormal with det +1, last row (0, 0, 0, 1). ScanNet marks
    frames without tracking with ``-inf`` (reference: ``isPoseValid``, whose orthogonality check
    is broken, bug 9.15)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=tol) or abs(np.linalg.det(R) - 1.0) > tol:
        return False
    return bool(np.allclose(T[3], [0, 0, 0, 1], atol=1e-6))


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """The nearest rigid transform (text poses carry ~1e-6 rounding)."""
    T = np.array(T, np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    T[3] = (0, 0, 0, 1)
    return T


# ------------------------------------------------------------------------------------------
# NYU40


NYU40_NAMES = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror",
    "floor mat", "clothes", "ceiling", "books", "refridgerator", "television", "paper", "towel",
    "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink", "lamp",
    "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)  #: the NYU Depth v2 40-class names, index = nyu40 id - 1 (public class list)
NYU40_CATCH_ALL = frozenset({"otherstructure", "otherfurniture", "otherprop"})


def nyu40_name(i: int) -> str:
    return NYU40_NAMES[i - 1] if 1 <= i <= 40 else "unknown"


def read_label_tsv(path: str | Path) -> dict[str, tuple[int, str]]:
    """ScanNet ``scannet(v2)-labels.combined.tsv``: raw category -> (nyu40 id, nyu40 class).

    v1 files name the raw column ``category``, v2 files ``raw_category``; both are indexed.
    """
    path = Path(path)
    lines = path.read_text(errors="replace").splitlines()
    if not lines:
        raise DatasetError(f"{path}: empty label table")
    head = lines[0].split("\t")
    try:
        i_nyu, i_cls = head.index("nyu40id"), head.index("nyu40class")
    except ValueError:
        raise DatasetError(f"{path}: no nyu40id/nyu40class columns") from None
    keys = [head.index(k) for k in ("raw_category", "category") if k in head]
    out: dict[str, tuple[int, str]] = {}
    for ln in lines[1:]:
        t = ln.split("\t")
        if len(t) <= max(i_nyu, i_cls):
            continue
        try:
            nid = int(t[i_nyu])
        except ValueError:
            continue
        for k in keys:
            if k < len(t) and t[k] and t[k] not in out:
                out[t[k]] = (nid, t[i_cls])
    return out


# ------------------------------------------------------------------------------------------
# Per-object meshes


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
    (per-face labels instead of the first vertex's; reference bug 9.12)."""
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


def hull_pieces(points: np.ndarray, colors: np.ndarray | None = None, cell: float = 0.5,
                margin: float = 0.05, thickness: float = 0.01, min_points: int = 4
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A coarse closed mesh from an object's point set (no faces known): the convex hulls of
    the points in each cell of a ``cell``-metre grid, every cell grown by ``margin`` so that
    neighbouring pieces overlap (no cracks for rays to slip through).

    A single convex hull would fill the room for an L-shaped wall or a corner counter; pieces
    keep such shapes. Flat pieces are thickened by ``thickness`` along their normal (qhull
    fails on coplanar sets). Hull vertices take the colour of the nearest input point.
    -> (V (n, 3) float32, F (m, 3) int32, C (n, 3) uint8).
    """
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
        _, nn = tree.query(hv)
        Vs.append(hv)
        Fs.append(F + off)
        Cs.append(C[nn])
        off += len(hv)
    if not Vs:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8)
    return (np.concatenate(Vs).astype(np.float32), np.concatenate(Fs).astype(np.int32),
            np.concatenate(Cs).astype(np.uint8))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, np.float64)
    return p @ np.asarray(T, np.float64)[:3, :3].T + np.asarray(T, np.float64)[:3, 3]


# ------------------------------------------------------------------------------------------
# Embeddings (class + instance prototypes, as the sample scenes)


def _unit(seed: int, *tag) -> np.ndarray:
    key = zlib.crc32("|".join(str(t) for t in tag).encode()) & 0x7FFFFFFF
    v = np.random.default_rng([seed, key]).standard_normal(EMBED_DIM)
    return v / np.linalg.norm(v)


#: supercategories of NYU40 classes (a learned encoder finds chair ~ sofa related); other
#: labels use the sample scenes' table (sg2loc.synth.classes) or their own name.
NYU40_SUPER = {
    "wall": "structure", "floor": "structure", "ceiling": "structure", "door": "structure",
    "window": "structure", "blinds": "structure", "otherstructure": "structure",
    "cabinet": "storage", "bookshelf": "storage", "shelves": "storage", "dresser": "storage",
    "night stand": "storage", "bed": "soft", "pillow": "soft", "curtain": "soft", "clothes": "soft",
    "towel": "soft", "floor mat": "soft", "shower curtain": "soft", "chair": "seating", "sofa": "seating",
    "table": "surface", "desk": "surface", "counter": "surface", "picture": "wall_decor",
    "mirror": "wall_decor", "whiteboard": "wall_decor", "refridgerator": "appliance",
    "television": "appliance", "toilet": "sanitary", "sink": "sanitary", "bathtub": "sanitary",
    "lamp": "light", "books": "prop", "paper": "prop", "box": "prop", "bag": "prop", "person": "person",
    "otherfurniture": "furniture", "otherprop": "prop",
}


def supercategory(label: str) -> str:
    if label in NYU40_SUPER:
        return NYU40_SUPER[label]
    from ..synth.classes import CLASS_TABLE

    return CLASS_TABLE[label][1] if label in CLASS_TABLE else label


def object_embedding(label: str, instance_key: str, seed: int, rescan_key: str | None = None) -> np.ndarray:
    """(400,) float32 unit embedding from the object's class and identity.

    The scheme of the sample scenes (:mod:`sg2loc.synth.embeddings`, same weights): class
    prototype + supercategory + instance, so two objects of a class have cosine ~0.8 and
    different classes ~0. Real scans carry no SceneGraphLoc embeddings unless they are
    imported (:mod:`sg2loc.datasets.sgloc`), so ``meta.embeddings`` says "simulated".
    ``rescan_key`` (a rescan's name) perturbs the vector to cosine ~0.97, as an object
    re-observed in another scan.
    """
    from ..synth import embeddings as SE

    e = (np.sqrt(SE.W_CLASS) * _unit(seed, "class", label)
         + np.sqrt(SE.W_SUPER) * _unit(seed, "super", supercategory(label))
         + np.sqrt(SE.W_COLOR) * _unit(seed, "color", "none")
         + np.sqrt(SE.W_INSTANCE) * _unit(seed, "instance", instance_key))
    e /= np.linalg.norm(e)
    if rescan_key is not None:
        n = _unit(seed, "rescan", rescan_key, instance_key)
        n -= n.dot(e) * e
        n /= np.linalg.norm(n)
        e = RESCAN_COS * e + np.sqrt(1 - RESCAN_COS ** 2) * n
    return (e / np.linalg.norm(e)).astype(np.float32)


# ------------------------------------------------------------------------------------------
# Scene graph assembly


def floor_and_bounds(parts: list[ObjectPart], floor_labels=("floor",), ceiling_labels=("ceiling",),
                     default_height: float = 2.6) -> tuple[float, np.ndarray, np.ndarray]:
    """Floor height and the free-space box (``SceneGraph.floor_z``, ``bounds_min/max``).

    Floor: the area-weighted median height of the upward-facing faces of the objects labelled
    floor (the walkable surface, also for a floor modelled as a slab); the median floor vertex
    if none faces up; the 1st percentile of all z without a floor object. Box: the floor's xy
    extent (all objects' without a floor), z from the floor to the ceiling's median z (else
    the 99th percentile of all z, at least floor + 2 m; floor + ``default_height`` if lower
    than 1.9 m)."""
    allv = np.concatenate([p.vertices for p in parts if len(p.vertices)])
    fl = [p for p in parts if p.label in floor_labels and len(p.faces)]
    if fl:
        fv = np.concatenate([p.vertices for p in fl])
        # the walkable surface: area-weighted median height of the upward-facing floor faces
        z, w = [], []
        for p in fl:
            t = p.vertices[p.faces].astype(np.float64)
            n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            a = np.linalg.norm(n, axis=1)
            up = n[:, 2] > 0.9 * np.maximum(a, 1e-12)
            z.append(t[up, :, 2].mean(1))
            w.append(a[up])
        z, w = np.concatenate(z), np.concatenate(w)
        if w.sum() > 0:
            o = np.argsort(z)
            floor_z = float(z[o][np.searchsorted(np.cumsum(w[o]), 0.5 * w.sum())])
        else:
            floor_z = float(np.median(fv[:, 2]))
        xy_lo, xy_hi = fv[:, :2].min(0), fv[:, :2].max(0)
    else:
        floor_z = float(np.percentile(allv[:, 2], 1))
        xy_lo, xy_hi = allv[:, :2].min(0), allv[:, :2].max(0)
    ce = [p.vertices for p in parts if p.label in ceiling_labels and len(p.vertices)]
    top = float(np.median(np.concatenate(ce)[:, 2])) if ce else float(np.percentile(allv[:, 2], 99))
    top = max(top, floor_z + 2.0) if not ce else top
    if top - floor_z < 1.9:
        top = floor_z + default_height
    bmin = np.array([xy_lo[0], xy_lo[1], floor_z])
    bmax = np.array([xy_hi[0], xy_hi[1], top])
    return round(floor_z, 6), np.round(bmin, 6), np.round(bmax, 6)


def build_scene_graph(name: str, parts: list[ObjectPart], embeddings: dict[int, np.ndarray],
                      meta: dict, extra_edges: Iterable = ()) -> SceneGraph:
    """SceneGraph from object parts: edges from geometry (``scene.compute_edges``) plus
    ``extra_edges`` (e.g. ScanNet-SG's), floor and free-space bounds from the objects."""
    from ..scene import Edge, compute_edges

    objs = [SceneObject(instance_id=int(p.instance_id), label=p.label, semantic_class=int(p.semantic_class),
                        embedding=np.asarray(embeddings[p.instance_id], np.float32), vertices=p.vertices,
                        faces=p.faces, colors=p.colors, attributes=p.attributes)
            for p in parts if len(p.faces)]
    if not objs:
        raise DatasetError(f"{name}: no object has a mesh")
    edges = compute_edges(objs)
    have = {(e.source, e.target, e.relation) for e in edges}
    ids = {o.instance_id for o in objs}
    for e in extra_edges:
        s, t, r = (e.source, e.target, e.relation) if isinstance(e, Edge) else e
        if s in ids and t in ids and s != t and (s, t, r) not in have:
            edges.append(Edge(int(s), int(t), str(r)))
            have.add((s, t, r))
    floor_z, bmin, bmax = floor_and_bounds(parts)
    return SceneGraph(name=name, objects=objs, edges=edges, floor_z=floor_z, bounds_min=bmin,
                      bounds_max=bmax, meta=meta)


# ------------------------------------------------------------------------------------------
# Ground-truth label images


class LabelProjector:
    """Per-pixel instance ids of the labelled mesh seen from a pose (0 = unlabelled/none).

    One Embree geometry per label (faces get the label of at least two of their vertices), so
    unlabelled surfaces still occlude. This is the per-pixel counterpart of ScanNet's
    ``gt_patch_anno`` / 3RScan's ``gt_projection/obj_id`` (computed without JPEG loss, bug
    6.4.7). The simulated encoder derives its patch labels from these images.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, vertex_ids: np.ndarray, threads: int = 2):
        from ..raycast import Mesh, RayCaster

        fl = face_majority(np.asarray(faces, np.int64), np.asarray(vertex_ids))
        self.labels = np.unique(fl)
        V = np.asarray(vertices, np.float32)
        meshes = []
        for lab in self.labels:
            f = np.asarray(faces, np.int64)[fl == lab]
            used, inv = np.unique(f.ravel(), return_inverse=True)
            meshes.append(Mesh(V[used], inv.reshape(-1, 3).astype(np.int32), np.zeros((len(used), 3), np.uint8)))
        self.caster = RayCaster(meshes, threads=threads)

    def render(self, world_from_cam: np.ndarray, intr: Intrinsics) -> np.ndarray:
        """(N, 4, 4) or (4, 4) poses -> (N, H, W) or (H, W) int32 label images."""
        T = np.asarray(world_from_cam, np.float32)
        single = T.ndim == 2
        T = T.reshape(-1, 4, 4)
        b = ray_bundle(intr, 1, (1, 1))
        hits = self.caster.cast(T, b, rgb=False)
        lab = np.where(hits.mesh_index >= 0, self.labels[np.maximum(hits.mesh_index, 0)], 0)
        out = lab.reshape(len(T), intr.height, intr.width).astype(np.int32)
        return out[0] if single else out

    def close(self):
        self.caster.close()


# ------------------------------------------------------------------------------------------
# Depth registration


def register_depth(depth: np.ndarray, K_depth: Intrinsics, K_target: Intrinsics,
                   target_from_depth: np.ndarray | None = None, metres_per_unit: float = 0.001) -> np.ndarray:
    """Re-project a Z-depth image (``metres_per_unit``: 0.001 for mm; 0 = invalid) from the depth camera into a camera
    with intrinsics ``K_target`` whose pose relative to the depth camera is
    ``target_from_depth`` (4, 4; None = same optical centre and axes).

    Forward warp with a z-buffer (the nearest surface wins), so the output is Z-depth *in the
    target camera*; with identical cameras the input is returned unchanged. Stored with
    ``K_target`` as the depth intrinsics, the library samples it correctly (reference bug 9.4:
    never resize depth straight to the colour size when the cameras differ).
    """
    d = np.asarray(depth)
    same_K = (K_depth == K_target)
    if same_K and (target_from_depth is None or np.allclose(target_from_depth, np.eye(4), atol=1e-9)):
        return d.copy()
    T = np.eye(4) if target_from_depth is None else np.asarray(target_from_depth, np.float64)
    H, W = d.shape
    vv, uu = np.nonzero(d > 0)
    z = d[vv, uu].astype(np.float64) * metres_per_unit
    x = (uu - K_depth.cx) / K_depth.fx * z
    y = (vv - K_depth.cy) / K_depth.fy * z
    p = np.stack([x, y, z], 1) @ T[:3, :3].T + T[:3, 3]
    ok = p[:, 2] > 1e-6
    p = p[ok]
    u = np.round(K_target.fx * p[:, 0] / p[:, 2] + K_target.cx).astype(np.int64)
    v = np.round(K_target.fy * p[:, 1] / p[:, 2] + K_target.cy).astype(np.int64)
    inside = (u >= 0) & (u < K_target.width) & (v >= 0) & (v < K_target.height)
    u, v, zt = u[inside], v[inside], p[inside, 2] / metres_per_unit
    out = np.full(K_target.width * K_target.height, np.inf)
    np.minimum.at(out, v * K_target.width + u, zt)
    out = out.reshape(K_target.height, K_target.width)
    out[~np.isfinite(out)] = 0
    if np.issubdtype(d.dtype, np.integer):
        return np.clip(np.round(out), 0, np.iinfo(d.dtype).max).astype(d.dtype)
    return out.astype(d.dtype)


# ------------------------------------------------------------------------------------------
# Sequences


def split_sequences(poses: np.ndarray, max_gap_m: float = 0.6, max_gap_deg: float = 45.0,
                    min_frames: int = 5) -> list[np.ndarray]:
    """Indices of runs of consecutive frames whose steps stay below ``max_gap_m`` and
    ``max_gap_deg`` (a large jump starts a new sequence); runs shorter than ``min_frames``
    are dropped."""
    P = np.asarray(poses, np.float64)
    if len(P) == 0:
        return []
    d = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    R = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    cut = np.flatnonzero((d > max_gap_m) | (ang > max_gap_deg)) + 1
    runs = np.split(np.arange(len(P)), cut)
    return [r for r in runs if len(r) >= min_frames]


@dataclass
class FrameRecord:
    """One source frame: where its data is and its GT pose (query scan frame)."""

    source_id: str  #: the source's frame name ("24", "000123", "00042")
    world_from_cam: np.ndarray  #: (4, 4) GT camera-to-world
    load_rgb: Callable[[], np.ndarray]  #: -> (H, W, 3) uint8 RGB
    load_depth: Callable[[], np.ndarray] | None  #: -> (h, w) uint16 mm (0 = invalid)


@dataclass
class SequenceSpec:
    name: str
    frames: list  #: FrameRecord
    rgb_intrinsics: Intrinsics  #: of the images load_rgb returns
    depth_intrinsics: Intrinsics | None  #: of the images load_depth returns
    depth_from_color: np.ndarray | None = None  #: (4, 4) extrinsic; None = registered
    meta: dict = field(default_factory=dict)


def native_frame_id(source_id: str) -> str:
    """6-digit native frame id of a source frame name (its number, zero padded)."""
    m = re.findall(r"\d+", str(source_id))
    if not m:
        raise DatasetError(f"frame name {source_id!r} has no frame number")
    return f"{int(m[-1]):06d}"


def write_sequence(seq_dir: Path, spec: SequenceSpec, projector: LabelProjector | None,
                   rgb_size: tuple[int, int] | None, odometry: np.ndarray, seed: int,
                   threads: int = 2, log: Callable[[str], None] | None = None) -> dict:
    """Write one native sequence: rgb (resized to ``rgb_size`` if given), registered depth
    with its own intrinsics, GT labels ray-cast at the RGB resolution, poses and odometry.
    Returns stats (label coverage per frame etc.)."""
    from .native import write_pose_file

    if seq_dir.exists():
        shutil.rmtree(seq_dir)
    for sub in ("rgb", "depth", "labels"):
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    intr = spec.rgb_intrinsics
    out_intr = intr if rgb_size is None else intr.scaled(*rgb_size)
    din = spec.depth_intrinsics
    depth_target = None
    if din is not None:
        # Z-depth in the colour camera's optical centre, at the depth image's resolution.
        depth_target = din if spec.depth_from_color is None else intr.scaled(din.width, din.height)
    ids = [native_frame_id(f.source_id) for f in spec.frames]
    if len(set(ids)) != len(ids):
        raise DatasetError(f"{spec.name}: two frames map to the same native id")
    poses = np.stack([f.world_from_cam for f in spec.frames])
    write_pose_file(seq_dir / "poses_gt.txt", ids, poses)
    write_pose_file(seq_dir / "odometry.txt", ids, odometry)
    (seq_dir / "intrinsics.json").write_text(json.dumps(
        {"rgb": out_intr.to_dict(), "depth": None if depth_target is None else depth_target.to_dict(),
         "depth_scale": 1000.0}, indent=1) + "\n")
    target_from_depth = None if spec.depth_from_color is None else invert(spec.depth_from_color)

    def one(k):
        f = spec.frames[k]
        rgb = f.load_rgb()
        if rgb.shape[1] != intr.width or rgb.shape[0] != intr.height:
            raise DatasetError(f"{spec.name}/{f.source_id}: colour image is {rgb.shape[1]}x{rgb.shape[0]}, "
                               f"intrinsics say {intr.width}x{intr.height}")
        if rgb_size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(rgb_size):
            rgb = cv2.resize(rgb, tuple(rgb_size), interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        dpng = None
        if f.load_depth is not None and din is not None:
            d = f.load_depth()
            if d.shape != (din.height, din.width):
                raise DatasetError(f"{spec.name}/{f.source_id}: depth image is {d.shape[1]}x{d.shape[0]}, "
                                   f"depth intrinsics say {din.width}x{din.height}")
            d = register_depth(d.astype(np.uint16), din, depth_target, target_from_depth)
            ok2, dpng = cv2.imencode(".png", d, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        return jpg.tobytes(), None if dpng is None else dpng.tobytes()

    coverage = []
    with ThreadPoolExecutor(max(1, threads)) as ex:
        for a in range(0, len(ids), 8):
            b = min(a + 8, len(ids))
            enc = list(ex.map(one, range(a, b)))
            labs = projector.render(poses[a:b], out_intr) if projector is not None else [None] * (b - a)
            for k, (jpg, dpng), lab in zip(range(a, b), enc, labs):
                (seq_dir / "rgb" / f"{ids[k]}.jpg").write_bytes(jpg)
                if dpng is not None:
                    (seq_dir / "depth" / f"{ids[k]}.png").write_bytes(dpng)
                if lab is not None:
                    lab16 = lab.astype(np.uint8) if lab.max() < 256 else lab.astype(np.uint16)
                    cv2.imwrite(str(seq_dir / "labels" / f"{ids[k]}.png"), lab16)
                    coverage.append(float((lab > 0).mean()))
            if log:
                log(f"  {spec.name}: {b}/{len(ids)} frames")
    source = {"frames": {i: f.source_id for i, f in zip(ids, spec.frames)}, **spec.meta,
              "label_coverage_mean": float(np.mean(coverage)) if coverage else None}
    (seq_dir / "source.json").write_text(json.dumps(source, indent=1) + "\n")
    return {"frames": len(ids), "label_coverage": coverage}


ODOMETRY_NOTE = ("simulated: ground-truth relative motion with VIO-like drift "
                 "(sg2loc.synth.sensors.simulate_odometry: ~2% scale error + random walk, 4 mm/step "
                 "translation noise, 0.8 deg/m yaw drift, 0.3 deg tilt noise); the source has no odometry")


def simulated_odometry(poses: np.ndarray, seed: int, scene: str, seq: str) -> np.ndarray:
    """Gravity-aligned drifting odometry from GT poses (clearly simulated; see ODOMETRY_NOTE)."""
    from ..synth.sensors import simulate_odometry

    key = zlib.crc32(f"{scene}/{seq}".encode()) & 0x7FFFFFFF
    return simulate_odometry(np.asarray(poses, np.float64), np.random.default_rng([seed, key, 3]))


def update_index(root: Path, entries: list[dict], info: dict) -> None:
    """Merge scene entries into ``root/index.json`` (replacing entries of the same name)."""
    path = root / "index.json"
    idx = {"scenes": []}
    if path.is_file():
        try:
            idx = json.loads(path.read_text())
        except ValueError:
            warnings.warn(f"{path}: unreadable, rewritten")
    names = {e["name"] for e in entries}
    idx["scenes"] = [e for e in idx.get("scenes", []) if e.get("name") not in names] + entries
    imp = idx.setdefault("importers", {})
    for e in entries:
        imp[e["name"]] = info
    path.write_text(json.dumps(idx, indent=1) + "\n")


def write_scene_map(root: Path, scene: SceneGraph) -> Path:
    d = root / scene.name / "map"
    if d.exists():
        shutil.rmtree(d)
    scene.save(d)
    return d


def say(log: Callable[[str], None] | None, msg: str) -> None:
    if log:
        log(msg)
