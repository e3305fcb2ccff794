"""Mesh file readers: :func:`read_ply` (ASCII and binary PLY, any vertex properties,
triangle/polygon faces; parsed by trimesh), :func:`read_obj` (Wavefront OBJ with UVs, its mtl
texture) and :func:`texture_vertex_colors`.

PLY is trimesh's (``trimesh.exchange.ply.load_ply``, its raw elements keep every vertex
property): the same arrays as the hand-written reader it replaced, bit for bit, on ScanNet's
scene0000_00 ``vh_clean_2.ply`` and ``.labels.ply`` (81,369 vertices, 153,587 faces, binary)
and ASCII files with custom properties and mixed polygons; it is slower (0.27 s against 0.03 s
for the labels file, best of 5, 2026-12-25, a loaded 2-vCPU machine), once per scan in an import
of minutes.

OBJ stays hand-written, for a measured reason: trimesh keeps one UV per vertex. At a UV seam
(a vertex whose faces give it different ``vt``) ``trimesh.load(..., process=False)`` splits the
vertex (a 4-vertex, 2-face test mesh with one seam comes back with 6 vertices), which breaks
the vertex-for-vertex match between 3RScan's refined OBJ and its annotated PLY that scan3r.py
checks, and ``maintain_order=True`` keeps 4 vertices but one UV each, losing the other face
corners' texels that :func:`texture_vertex_colors` averages.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .common import DatasetError


@dataclass
class PlyData:
    """A parsed PLY: ``vertex`` structured array (every vertex property, in the header's
    order), ``faces`` (F, 3) int64 (polygons fanned from their first corner) or None,
    ``elements`` every element's properties as trimesh parsed them ({name: {property:
    array}}), ``format`` and the header ``comments``."""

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


def _ply_header(f, path) -> tuple[str, list]:
    """The format and comments of a PLY header (trimesh reads the rest)."""
    if f.readline().strip() != b"ply":
        raise DatasetError(f"{path}: not a PLY file")
    fmt, comments = None, []
    for line in f:
        t = line.decode("ascii", "replace").split()
        if t and t[0] == "format":
            fmt = t[1]
        elif t and t[0] in ("comment", "obj_info"):
            comments.append(" ".join(t[1:]))
        elif t and t[0] == "end_header":
            break
    else:
        raise DatasetError(f"{path}: PLY header has no end_header")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DatasetError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, comments


def _triangulate(polys) -> np.ndarray:
    tris = []
    for p in polys:
        p = np.asarray(p, np.int64)
        for k in range(1, len(p) - 1):
            tris.append((p[0], p[k], p[k + 1]))
    return np.asarray(tris, np.int64).reshape(-1, 3)


def _columns(data) -> dict:
    # trimesh gives an element's properties as a structured array (binary) or a dict (ASCII)
    if isinstance(data, np.ndarray) and data.dtype.names:
        return {n: data[n] for n in data.dtype.names}
    out = {}
    for n, a in data.items():
        if isinstance(a, np.ndarray) and a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]  # a scalar property read as one column
        out[n] = a
    return out


def read_ply(path: str | Path) -> PlyData:
    """Read an ASCII or binary PLY with any scalar vertex properties and list faces
    (trimesh.exchange.ply parses it; its raw elements keep every property)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    with open(path, "rb") as f:
        fmt, comments = _ply_header(f, path)
        f.seek(0)
        try:
            raw = trimesh.exchange.ply.load_ply(f, fix_texture=False, skip_materials=True)["metadata"]["_ply_raw"]
        except Exception as e:  # noqa: BLE001 - trimesh raises many kinds on a malformed body
            raise DatasetError(f"{path}: unreadable PLY ({type(e).__name__}: {e})") from None
    if "vertex" not in raw:
        raise DatasetError(f"{path}: PLY has no vertex element")
    cols = _columns(raw["vertex"]["data"])
    vertex = np.empty(raw["vertex"]["length"], dtype=[(n, a.dtype.newbyteorder("=")) for n, a in cols.items()])
    for n, a in cols.items():
        if len(a) != len(vertex):
            raise DatasetError(f"{path}: PLY element vertex has {len(a)} of {len(vertex)} rows")
        vertex[n] = a
    faces = None
    if "face" in raw:
        lists = [n for n, t in raw["face"]["properties"].items() if "list" in str(t) or "$LIST" in str(t)]
        fcols = _columns(raw["face"]["data"])
        name = lists[0] if lists else next(iter(fcols), None)
        if name is not None:
            fa = fcols[name]
            if isinstance(fa, np.ndarray) and fa.dtype.names:  # binary: (count, indices) per face
                count, idx = fa[fa.dtype.names[0]], fa[fa.dtype.names[1]]
                fa = idx if np.all(count == idx.shape[1]) else [r[:c] for r, c in zip(idx, count)]
            if isinstance(fa, np.ndarray) and fa.dtype != object and fa.ndim == 2 and fa.shape[1] == 3:
                faces = fa.astype(np.int64)
            else:
                faces = _triangulate(fa)
    return PlyData(vertex=vertex, faces=faces, elements=raw, format=fmt, comments=comments)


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
