"""Scene graphs: the map. Objects with coarse meshes, colours and embeddings, plus edges.

On-disk format (docs/scene-format.md): one folder per scene with
``graph.json`` (objects' metadata, edges, floor, bounds, meta), ``meshes.npz`` (all coarse
meshes concatenated, with per-object offsets) and ``embeddings.npz`` (instance ids + float32
embeddings, indexed by id so no ordering can misalign them; docs/reference.md, B7).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .raycast import Mesh, RayCaster

FORMAT_VERSION = 1
FILES = ("graph.json", "meshes.npz", "embeddings.npz")
STRUCTURE_LABELS = frozenset({"floor", "wall", "ceiling"})


class SceneFormatError(ValueError):
    """A scene folder is missing or malformed."""


@dataclass
class SceneObject:
    """One object node of the scene graph."""

    instance_id: int  #: >= 1, stable across rescans of the same room
    label: str  #: class name, e.g. "chair"
    semantic_class: int  #: integer class id
    embedding: np.ndarray  #: (D,) float32, L2-normalised
    vertices: np.ndarray  #: (V, 3) float32 coarse mesh
    faces: np.ndarray  #: (F, 3) int32
    colors: np.ndarray  #: (V, 3) uint8 flat colours
    attributes: dict = field(default_factory=dict)

    @property
    def centroid(self) -> np.ndarray:
        return self.vertices.mean(axis=0)

    @property
    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def mesh(self) -> Mesh:
        return Mesh(self.vertices, self.faces, self.colors)


@dataclass(frozen=True)
class Edge:
    """A directed relation between two objects (instance ids)."""

    source: int
    target: int
    relation: str


@dataclass
class SceneGraph:
    """A 3D scene graph as the localizer needs it."""

    name: str
    objects: list[SceneObject]
    edges: list[Edge]
    floor_z: float
    bounds_min: np.ndarray  #: (3,) free-space region: floor xy extent, z from floor to ceiling
    bounds_max: np.ndarray  #: (3,)
    meta: dict = field(default_factory=dict)

    # ---- lookups ------------------------------------------------------------------------
    @cached_property
    def instance_ids(self) -> np.ndarray:
        """(O,) int32 instance id of each object index."""
        return np.array([o.instance_id for o in self.objects], dtype=np.int32)

    @cached_property
    def index_of_id(self) -> dict[int, int]:
        return {int(i): k for k, i in enumerate(self.instance_ids)}

    @cached_property
    def embeddings(self) -> np.ndarray:
        """(O, D) float32 object embeddings in object-index order."""
        return np.stack([o.embedding for o in self.objects]).astype(np.float32)

    @cached_property
    def caster(self) -> RayCaster:
        """The Embree caster over the coarse meshes (geomID = object index)."""
        return RayCaster([o.mesh() for o in self.objects])

    @property
    def n_vertices(self) -> int:
        return int(sum(len(o.vertices) for o in self.objects))

    @property
    def n_faces(self) -> int:
        return int(sum(len(o.faces) for o in self.objects))

    def labels(self) -> list[str]:
        return [o.label for o in self.objects]

    # ---- storage ------------------------------------------------------------------------
    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        objs = []
        for o in self.objects:
            objs.append({"instance_id": int(o.instance_id), "label": o.label,
                         "semantic_class": int(o.semantic_class), "n_vertices": len(o.vertices),
                         "n_faces": len(o.faces), "attributes": o.attributes})
        graph = {
            "format": "sg2loc-scene", "version": FORMAT_VERSION, "name": self.name,
            "floor_z": float(self.floor_z),
            "bounds_min": [float(x) for x in self.bounds_min],
            "bounds_max": [float(x) for x in self.bounds_max],
            "objects": objs,
            "edges": [{"source": e.source, "target": e.target, "relation": e.relation}
                      for e in self.edges],
            "meta": self.meta,
        }
        (folder / "graph.json").write_text(json.dumps(graph, indent=1, sort_keys=False) + "\n")
        V = np.concatenate([o.vertices for o in self.objects]).astype(np.float32)
        F = np.concatenate([o.faces for o in self.objects]).astype(np.int32)
        C = np.concatenate([o.colors for o in self.objects]).astype(np.uint8)
        voff = np.cumsum([0] + [len(o.vertices) for o in self.objects]).astype(np.int64)
        foff = np.cumsum([0] + [len(o.faces) for o in self.objects]).astype(np.int64)
        _savez_deterministic(folder / "meshes.npz", vertices=V, faces=F, colors=C,
                             vertex_offsets=voff, face_offsets=foff)
        _savez_deterministic(folder / "embeddings.npz", instance_ids=self.instance_ids,
                             embeddings=self.embeddings)

    @classmethod
    def load(cls, folder: str | Path) -> "SceneGraph":
        """Read a scene folder; anything missing, truncated or inconsistent raises a one-line
        SceneFormatError that names the file and the field."""
        folder = Path(folder)
        for f in FILES:
            if not (folder / f).is_file():
                raise SceneFormatError(f"{folder}: not a scene folder ({f} is missing)")
        gpath = folder / "graph.json"
        try:
            g = json.loads(gpath.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise SceneFormatError(f"{gpath}: not readable JSON ({_first_line(exc)})") from None
        m = _read_npz(folder / "meshes.npz", ("vertices", "faces", "colors", "vertex_offsets", "face_offsets"))
        e = _read_npz(folder / "embeddings.npz", ("instance_ids", "embeddings"))
        if not isinstance(g, dict) or g.get("format") != "sg2loc-scene":
            raise SceneFormatError(f"{gpath}: not an sg2loc scene graph")
        objs_json, edges_json = _field(g, gpath, "objects", list), _field(g, gpath, "edges", list)
        V, F, C, voff, foff = (m[k] for k in ("vertices", "faces", "colors", "vertex_offsets", "face_offsets"))
        _check_mesh_arrays(folder / "meshes.npz", V, F, C, voff, foff, len(objs_json))
        ids_e, E = e["instance_ids"], e["embeddings"]
        epath = folder / "embeddings.npz"
        if ids_e.ndim != 1 or E.ndim != 2 or len(ids_e) != len(E) or E.shape[1] < 1:
            raise SceneFormatError(f"{epath}: expected instance_ids (O,) and embeddings (O, D), got "
                                   f"{ids_e.shape} and {E.shape}")
        if not np.issubdtype(ids_e.dtype, np.integer) or not np.all(np.isfinite(E)):
            raise SceneFormatError(f"{epath}: instance_ids must be integers and embeddings finite")
        emb = dict(zip(ids_e.tolist(), E))
        objects = []
        seen: set[int] = set()
        for k, o in enumerate(objs_json):
            where = f"{gpath}: objects[{k}]"
            if not isinstance(o, dict):
                raise SceneFormatError(f"{where} is not an object")
            iid = _int(o, "instance_id", where)
            if iid < 1:
                raise SceneFormatError(f"{where}.instance_id must be >= 1, got {iid}")
            if iid in seen:
                raise SceneFormatError(f"{where}.instance_id {iid} is a duplicate id")
            seen.add(iid)
            label = o.get("label")
            if not isinstance(label, str) or not label:
                raise SceneFormatError(f"{where}.label must be a non-empty string")
            if iid not in emb:
                raise SceneFormatError(f"{folder}: no embedding for object {iid}")
            nf = int(foff[k + 1] - foff[k])
            nv = int(voff[k + 1] - voff[k])
            if nf == 0 or nv < 3:
                raise SceneFormatError(f"{folder / 'meshes.npz'}: object {iid} ({label}) has no faces")
            faces = F[foff[k]:foff[k + 1]]
            if faces.min() < 0 or faces.max() >= nv:
                raise SceneFormatError(f"{folder / 'meshes.npz'}: object {iid} ({label}) has face indices "
                                       f"outside its {nv} vertices")
            objects.append(SceneObject(
                instance_id=iid, label=label, semantic_class=_int(o, "semantic_class", where),
                embedding=np.asarray(emb[iid], np.float32),
                vertices=V[voff[k]:voff[k + 1]], faces=faces,
                colors=C[voff[k]:voff[k + 1]], attributes=o.get("attributes", {}) or {}))
        edges = []
        for k, ed in enumerate(edges_json):
            where = f"{gpath}: edges[{k}]"
            if not isinstance(ed, dict) or not isinstance(ed.get("relation"), str):
                raise SceneFormatError(f"{where} must be {{source, target, relation}}")
            src, dst = _int(ed, "source", where), _int(ed, "target", where)
            for end_, v in (("source", src), ("target", dst)):
                if v not in seen:
                    raise SceneFormatError(f"{where}.{end_} names unknown object {v}")
            edges.append(Edge(src, dst, ed["relation"]))
        name = g.get("name")
        if not isinstance(name, str) or not name:
            raise SceneFormatError(f"{gpath}: name must be a non-empty string")
        floor_z = _finite(g, "floor_z", gpath)
        lo, hi = _vec3(g, "bounds_min", gpath), _vec3(g, "bounds_max", gpath)
        if not np.all(hi > lo):
            raise SceneFormatError(f"{gpath}: bounds_max must exceed bounds_min on every axis "
                                   f"(got {lo.tolist()} .. {hi.tolist()})")
        if float(np.max(hi - lo)) > MAX_EXTENT_M:
            raise SceneFormatError(f"{gpath}: bounds span {float(np.max(hi - lo)):g} m; a scene may span at "
                                   f"most {MAX_EXTENT_M:g} m")
        meta = g.get("meta", {})
        if not isinstance(meta, dict):
            raise SceneFormatError(f"{gpath}: meta must be an object")
        return cls(name=name, objects=objects, edges=edges, floor_z=floor_z, bounds_min=lo, bounds_max=hi,
                   meta=meta)

    @staticmethod
    def storage_bytes(folder: str | Path) -> int:
        """Bytes on disk the localizer needs for this map (graph, meshes, embeddings)."""
        return int(sum((Path(folder) / f).stat().st_size for f in FILES))


MAX_EXTENT_M = 1000.0  #: the largest scene extent (m) a map may declare (bounds_max - bounds_min)


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0] or type(exc).__name__


def _read_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named arrays of an .npz, read now; empty, truncated or corrupt files and missing
    keys are one-line SceneFormatErrors."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not hasattr(z, "files"):
                raise SceneFormatError(f"{path}: not an .npz archive")
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise SceneFormatError(f"{path}: array {missing[0]!r} is missing")
            return {k: np.asarray(z[k]) for k in keys}
    except SceneFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - EOFError, BadZipFile, zlib.error, ValueError, ...
        raise SceneFormatError(f"{path}: unreadable scene file ({type(exc).__name__}: {_first_line(exc)})") from None


def _check_mesh_arrays(path: Path, V, F, C, voff, foff, n_objects: int) -> None:
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise SceneFormatError(f"{path}: vertices and faces must be (V, 3) and (F, 3), got {V.shape} and {F.shape}")
    if C.shape != V.shape:
        raise SceneFormatError(f"{path}: colors must be (V, 3) like vertices, got {C.shape} for {V.shape}")
    if not np.issubdtype(V.dtype, np.floating) or not np.all(np.isfinite(V)):
        raise SceneFormatError(f"{path}: vertices must be finite floats")
    if not np.issubdtype(F.dtype, np.integer):
        raise SceneFormatError(f"{path}: faces must be integers, got {F.dtype}")
    for name, off, total in (("vertex_offsets", voff, len(V)), ("face_offsets", foff, len(F))):
        if off.shape != (n_objects + 1,):
            raise SceneFormatError(f"{path}: {name} must have one entry per object plus one "
                                   f"({n_objects + 1}), got shape {off.shape}")
        if off[0] != 0 or off[-1] != total or np.any(np.diff(off) < 0):
            raise SceneFormatError(f"{path}: {name} must rise from 0 to {total}")


def _field(d: dict, path: Path, key: str, typ: type):
    if not isinstance(d.get(key), typ):
        raise SceneFormatError(f"{path}: {key} must be a {typ.__name__}")
    return d[key]


def _int(d: dict, key: str, where: str) -> int:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer():
        raise SceneFormatError(f"{where}.{key} must be an integer, got {v!r}")
    return int(v)


def _finite(d: dict, key: str, where: Path) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise SceneFormatError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def _vec3(d: dict, key: str, where: Path) -> np.ndarray:
    v = d.get(key)
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise SceneFormatError(f"{where}: {key} must be three finite numbers, got {v!r}")
    return a


def _savez_deterministic(path: Path, **arrays) -> None:
    """np.savez_compressed, but byte-identical across runs (fixed zip timestamps)."""
    import io
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def compute_edges(objects: list[SceneObject], near: float = 0.5, support_gap: float = 0.08) -> list[Edge]:
    """Spatial relations from the meshes' bounding boxes.

    - "standing on": A's bottom is within ``support_gap`` of B's top and their footprints
      overlap (B below A); structural floor counts as support.
    - "next to": footprints (xy boxes) within ``near`` metres, neither standing on the other.
    - "same class": same label (non-structural objects only).
    Walls and ceiling take part in no relation except objects standing on the floor.
    """
    edges: list[Edge] = []
    boxes = [o.aabb for o in objects]
    for i, a in enumerate(objects):
        if a.label in STRUCTURE_LABELS:
            continue
        amin, amax = boxes[i]
        for j, b in enumerate(objects):
            if i == j or b.label in ("wall", "ceiling"):
                continue
            bmin, bmax = boxes[j]
            overlap_xy = np.all(np.minimum(amax[:2], bmax[:2]) - np.maximum(amin[:2], bmin[:2]) > 0)
            if overlap_xy and abs(amin[2] - bmax[2]) < support_gap and bmax[2] <= amax[2]:
                edges.append(Edge(a.instance_id, b.instance_id, "standing on"))
                continue
            if b.label in STRUCTURE_LABELS:
                continue
            gap = np.maximum(np.maximum(amin[:2] - bmax[:2], bmin[:2] - amax[:2]), 0.0)
            if j > i and float(np.hypot(*gap)) < near:
                edges.append(Edge(a.instance_id, b.instance_id, "next to"))
            if j > i and a.label == b.label:
                edges.append(Edge(a.instance_id, b.instance_id, "same class"))
    return edges
