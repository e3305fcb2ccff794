"""Mesh file readers: :func:`read_ply` (ASCII and binary PLY, any vertex properties,
triangle/polygon faces), :func:`read_obj` (Wavefront OBJ with UVs, its mtl texture) and
:func:`texture_vertex_colors`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .common import DatasetError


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
