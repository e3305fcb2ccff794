"""Scene graphs: the map. Objects with coarse meshes, colours and embeddings, plus edges.

On-disk format (docs/scene-format.md): one folder per scene with
``graph.json`` (objects' metadata, edges, floor, bounds, meta), ``meshes.npz`` (all coarse
meshes concatenated, with per-object offsets) and ``embeddings.npz`` (instance ids + float32
embeddings, indexed by id so no ordering can misalign them; reference bug 9.7).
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
        folder = Path(folder)
        for f in FILES:
            if not (folder / f).is_file():
                raise SceneFormatError(f"{folder}: not a scene folder ({f} is missing)")
        try:
            g = json.loads((folder / "graph.json").read_text())
            with np.load(folder / "meshes.npz") as m:
                V, F, C = m["vertices"], m["faces"], m["colors"]
                voff, foff = m["vertex_offsets"], m["face_offsets"]
            with np.load(folder / "embeddings.npz") as e:
                emb = dict(zip(e["instance_ids"].tolist(), e["embeddings"]))
        except (OSError, ValueError, KeyError) as exc:
            raise SceneFormatError(f"{folder}: unreadable scene ({exc})") from None
        if g.get("format") != "sg2loc-scene":
            raise SceneFormatError(f"{folder}/graph.json: not an sg2loc scene graph")
        objects = []
        for k, o in enumerate(g["objects"]):
            iid = int(o["instance_id"])
            if iid not in emb:
                raise SceneFormatError(f"{folder}: no embedding for object {iid}")
            objects.append(SceneObject(
                instance_id=iid, label=o["label"], semantic_class=int(o["semantic_class"]),
                embedding=np.asarray(emb[iid], np.float32),
                vertices=V[voff[k]:voff[k + 1]], faces=F[foff[k]:foff[k + 1]],
                colors=C[voff[k]:voff[k + 1]], attributes=o.get("attributes", {})))
        edges = [Edge(int(e["source"]), int(e["target"]), e["relation"]) for e in g["edges"]]
        return cls(name=g["name"], objects=objects, edges=edges, floor_z=float(g["floor_z"]),
                   bounds_min=np.asarray(g["bounds_min"], float),
                   bounds_max=np.asarray(g["bounds_max"], float), meta=g.get("meta", {}))

    @staticmethod
    def storage_bytes(folder: str | Path) -> int:
        """Bytes on disk the localizer needs for this map (graph, meshes, embeddings)."""
        return int(sum((Path(folder) / f).stat().st_size for f in FILES))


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
