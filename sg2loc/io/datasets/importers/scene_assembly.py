"""Scene graph assembly from per-object parts (floor height, free-space box, edges) and the
native map and ``index.json`` writers.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path
from typing import Iterable

import numpy as np

from sg2loc.core.scene import Edge, SceneGraph, SceneObject, compute_edges
from .common import DatasetError
from .mesh_ops import ObjectPart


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
