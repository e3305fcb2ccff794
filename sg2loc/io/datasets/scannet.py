"""ScanNet -> native scenes and query sequences (``sg2loc import scannet``).

Inputs (docs/datasets.md), found by name anywhere below the given folder, so both the
official layout (``scans/<id>/...``) and collections such as ``../shared/realdata/
scannet_scene0000`` (mesh, labels, frames and alignment in sibling repositories) work:

- mesh ``<id>_vh_clean_2.ply`` (binary PLY, metres, +z up);
- instances: ``v2`` = per-vertex arrays ``<id>_ins_label_all.npy`` (0 = none) and
  ``<id>_sem_label_all.npy`` (nyu40 ids), or ``aggregation`` = ``<id>.aggregation.json`` +
  ``<id>_vh_clean_2.0.010000.segs.json`` with raw labels mapped to nyu40 through
  ``scannet(v2)-labels.combined.tsv``;
- frames: the SensReader export (``color/<i>.jpg`` 1296x968, ``depth/<i>.png`` uint16 mm
  640x480, ``pose/<i>.txt``, ``intrinsic/intrinsic_{color,depth}.txt``, ``extrinsic_*``) or
  mmdetection3d's ``posed_images/<id>/`` (``NNNNN.{jpg,png,txt}`` + ``intrinsic.txt``);
  frames whose pose is invalid (``-inf``) are skipped with a warning;
- optional ScanNet-SG ``<id>/topology_map.json`` (object names, "next to" edges);
- a rescan map (``--map-scan``): its mesh + labels, or its vertices only (``<id>_vert_all.npy``,
  no faces: objects become convex-hull pieces), aligned with ``rescan_alignment_icp.json``,
  ``db_to_query_transforms.txt`` or an explicit 4x4 file.

Output: one native scene per scan (the query scan with its sequences, the rescan with
``meta.rescan_of``/``reference_from_scan``), so ``sg2loc eval`` localises the query frames
against the rescan's map. Instance ids of a ScanNet rescan are its own; they are matched to
the query scan's objects (class + overlap after alignment), because the simulated encoder and
the evaluation need ids that are stable across scans (as 3RScan's are).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from sg2loc.core.geometry import Intrinsics, invert
from sg2loc.sim.object_embeddings import EMBED_DIM, scanned_object_embedding
from . import importers as I
from .importers import DatasetError, ObjectPart
from .native import read_rgb, read_uint16

SCAN_RE = re.compile(r"(scene\d{4}_\d{2})")
NATIVE_COLOR = (1296, 968)
FALLBACK_COLOR_K = (1170.187988, 1170.187988, 647.75, 483.75)  #: reference fallback (fx < 1000 quirk)
DEFAULT_RGB_SIZE = (648, 484)  #: the reference's ScanNet working resolution (cfg.data.img)
PRUNE_DIRS = {"color", "depth", "pose", "instance-filt", "label-filt", "instance", "label", ".git"}


@dataclass
class ScanNetFiles:
    """The files of one ScanNet scan, wherever they lie."""

    scan_id: str
    mesh: Path | None = None
    labels_ply: Path | None = None
    segs: Path | None = None
    aggregation: Path | None = None
    ins: Path | None = None
    sem: Path | None = None
    verts: Path | None = None
    tsv: Path | None = None
    topology: Path | None = None
    meta_txt: Path | None = None
    frames_dir: Path | None = None
    frames_layout: str | None = None  #: "export" | "posed_images"
    alignment_json: Path | None = None
    db_to_query: Path | None = None
    axis_align: Path | None = None

    def describe(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items()}


def _walk(root: Path, max_depth: int = 10) -> list[Path]:
    out = []
    root = Path(root)
    for dirpath, dirnames, filenames in os.walk(root):
        depth = len(Path(dirpath).relative_to(root).parts)
        dirnames[:] = sorted(d for d in dirnames if d not in PRUNE_DIRS and depth < max_depth)
        out.extend(Path(dirpath) / f for f in filenames)
        # frame folders of the SensReader export: note them without listing thousands of files
        if "color" in os.listdir(dirpath) and "pose" in os.listdir(dirpath):
            out.append(Path(dirpath) / "color")
    return out


def find_scans(root: Path) -> list[str]:
    """Scan ids that have a mesh, vertices or frames below ``root``."""
    ids = set()
    for p in _walk(root):
        m = SCAN_RE.match(p.name)
        if m and (p.name.endswith("_vh_clean_2.ply") or p.name.endswith("_vert_all.npy")
                  or p.name.endswith("_ins_label_all.npy")):
            ids.add(m.group(1))
        if p.name == "color" and SCAN_RE.fullmatch(p.parent.name):
            ids.add(p.parent.name)
    return sorted(ids)


def find_files(root: str | Path, scan_id: str | None = None, frames: str | Path | None = None) -> ScanNetFiles:
    """Locate the files of ``scan_id`` (default: the one scan with a mesh) below ``root``."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder")
    files = _walk(root)
    if scan_id is None:
        meshes = sorted({SCAN_RE.match(p.name).group(1) for p in files
                         if SCAN_RE.match(p.name) and p.name.endswith("_vh_clean_2.ply")})
        if SCAN_RE.fullmatch(root.name) and root.name in meshes:
            scan_id = root.name
        elif len(meshes) == 1:
            scan_id = meshes[0]
        elif meshes:
            raise DatasetError(f"{root}: several scans ({', '.join(meshes)}); pick one with --scan")
        else:
            raise DatasetError(f"{root}: no ScanNet mesh (*_vh_clean_2.ply) found")
    by_name: dict[str, list[Path]] = {}
    for p in files:
        by_name.setdefault(p.name, []).append(p)

    def one(*names):
        for n in names:
            if n in by_name:
                return sorted(by_name[n], key=lambda q: (len(q.parts), str(q)))[0]
        return None

    X = scan_id
    f = ScanNetFiles(scan_id=X)
    f.mesh = one(f"{X}_vh_clean_2.ply")
    f.labels_ply = one(f"{X}_vh_clean_2.labels.ply")
    f.segs = one(f"{X}_vh_clean_2.0.010000.segs.json")
    f.aggregation = one(f"{X}.aggregation.json", f"{X}_vh_clean.aggregation.json")
    f.ins = one(f"{X}_ins_label_all.npy", f"{X}_ins_label.npy")
    f.sem = one(f"{X}_sem_label_all.npy", f"{X}_sem_label.npy")
    f.verts = one(f"{X}_vert_all.npy", f"{X}_vert.npy")
    f.tsv = one("scannetv2-labels.combined.tsv", "scannet-labels.combined.tsv")
    topo = [p for p in by_name.get("topology_map.json", []) if p.parent.name == X]
    f.topology = topo[0] if topo else None
    f.meta_txt = one(f"{X}.txt")
    f.alignment_json = one("rescan_alignment_icp.json")
    f.db_to_query = one("db_to_query_transforms.txt")
    f.axis_align = one(f"{X}_axis_align_and_boxes.json")
    if frames is not None:
        d = Path(frames)
        if not d.is_dir():
            raise DatasetError(f"{d}: no such frames folder")
        f.frames_dir, f.frames_layout = d, _frames_layout(d)
        if f.frames_layout is None:
            raise DatasetError(f"{d}: neither a SensReader export (color/ pose/) nor posed images "
                               "(NNNNN.jpg/.txt + intrinsic.txt)")
    else:
        cands = [p.parent for p in files if p.name == "color" and (p.parent.name == X or p.parent == root)]
        cands += [p.parent for p in by_name.get("intrinsic.txt", []) if p.parent.name == X]
        for d in sorted(set(cands), key=lambda q: len(q.parts)):
            lay = _frames_layout(d)
            if lay:
                f.frames_dir, f.frames_layout = d, lay
                break
    return f


def _frames_layout(d: Path) -> str | None:
    if (d / "color").is_dir() and (d / "pose").is_dir():
        return "export"
    if (d / "intrinsic.txt").is_file() and any(d.glob("*.jpg")):
        return "posed_images"
    return None


# ------------------------------------------------------------------------------------------
# Labels


@dataclass
class Labelled:
    """Per-vertex labels of one scan."""

    xyz: np.ndarray  #: (V, 3) float64, the scan's frame
    colors: np.ndarray  #: (V, 3) uint8
    faces: np.ndarray | None  #: (F, 3) or None (point set only)
    instance: np.ndarray  #: (V,) int64, 0 = none
    classes: dict  #: instance id -> (nyu40 id, label name, raw name or None)
    source: str  #: description for meta.labels


def _majority(values: np.ndarray, groups: np.ndarray) -> dict[int, int]:
    out = {}
    order = np.argsort(groups, kind="stable")
    g, v = groups[order], values[order]
    bounds = np.flatnonzero(np.diff(g)) + 1
    for gv, vv in zip(np.split(g, bounds), np.split(v, bounds)):
        if len(gv) and gv[0] > 0:
            u, c = np.unique(vv, return_counts=True)
            out[int(gv[0])] = int(u[np.argmax(c)])
    return out


def load_labels(files: ScanNetFiles, mode: str = "auto", geometry: str = "auto") -> Labelled:
    """Per-vertex instances and classes of a scan.

    ``mode``: "v2" (per-vertex arrays), "aggregation" (segGroups + segs + tsv), "auto" (v2
    when the arrays exist). ``geometry``: "mesh" (``_vh_clean_2.ply``), "points"
    (``_vert_all.npy``: vertices only, in the scan's *axis-aligned* frame), "auto" (mesh
    when it exists).
    """
    X = files.scan_id
    if mode == "auto":
        mode = "v2" if files.ins is not None and files.sem is not None else "aggregation"
    if geometry == "auto":
        geometry = "mesh" if files.mesh is not None else "points"
    if geometry == "mesh":
        if files.mesh is None:
            raise DatasetError(f"{X}: no {X}_vh_clean_2.ply found")
        ply = I.read_ply(files.mesh)
        xyz, faces = ply.xyz, ply.faces
        col = ply.colors()
        col = col if col is not None else np.full((len(xyz), 3), 160, np.uint8)
        gsrc = f"{files.mesh.name}"
    else:
        if files.verts is None:
            raise DatasetError(f"{X}: no mesh and no {X}_vert_all.npy found")
        va = np.load(files.verts)
        xyz, faces = va[:, :3].astype(np.float64), None
        col = np.clip(np.round(va[:, 3:6]), 0, 255).astype(np.uint8) if va.shape[1] >= 6 \
            else np.full((len(va), 3), 160, np.uint8)
        gsrc = f"{files.verts.name} (vertices only, axis-aligned frame)"
    names = _sg_names(files)
    if mode == "v2":
        if files.ins is None or files.sem is None:
            raise DatasetError(f"{X}: --labels v2 needs {X}_ins_label_all.npy and {X}_sem_label_all.npy")
        ins = np.load(files.ins).astype(np.int64)
        sem = np.load(files.sem).astype(np.int64)
        if len(ins) != len(xyz) or len(sem) != len(xyz):
            raise DatasetError(f"{X}: {len(ins)} instance labels for {len(xyz)} vertices")
        maj = _majority(sem, ins)
        classes = {}
        for iid, nid in maj.items():
            raw = names.get(iid)
            classes[iid] = (nid, _label(nid, raw), raw)
        src = (f"v2: per-vertex instance ids ({files.ins.name}, 0 = none) and nyu40 classes "
               f"({files.sem.name}, majority per instance)")
    elif mode == "aggregation":
        if files.aggregation is None or files.segs is None:
            raise DatasetError(f"{X}: --labels aggregation needs {X}.aggregation.json and "
                               f"{X}_vh_clean_2.0.010000.segs.json")
        if geometry != "mesh":
            raise DatasetError(f"{X}: aggregation labels index the mesh's segments; the mesh is missing")
        agg = json.loads(files.aggregation.read_text())
        seg = np.asarray(json.loads(files.segs.read_text())["segIndices"], np.int64)
        if len(seg) != len(xyz):
            raise DatasetError(f"{X}: segs.json has {len(seg)} entries for {len(xyz)} vertices")
        tsv = I.read_label_tsv(files.tsv) if files.tsv is not None else {}
        seg_to_obj = {}
        classes = {}
        for g in agg.get("segGroups", []):
            iid = int(g.get("objectId", g.get("id"))) + 1
            raw = str(g.get("label", ""))
            nid, ncls = tsv.get(raw, (0, None))
            if nid == 0:
                nid, ncls = _nyu_from_name(raw)
            classes[iid] = (nid, _label(nid, raw) if ncls else raw or "unknown", raw)
            for s in g.get("segments", []):
                seg_to_obj.setdefault(int(s), iid)
        lut_keys = np.array(sorted(seg_to_obj), np.int64)
        lut_vals = np.array([seg_to_obj[k] for k in lut_keys], np.int64)
        pos = np.searchsorted(lut_keys, seg)
        pos = np.clip(pos, 0, max(len(lut_keys) - 1, 0))
        ins = np.where((len(lut_keys) > 0) & (lut_keys[pos] == seg), lut_vals[pos], 0) if len(lut_keys) \
            else np.zeros(len(seg), np.int64)
        src = (f"aggregation: {files.aggregation.name} ({agg.get('appId', '?')}) segGroups over "
               f"{files.segs.name}; instance id = objectId + 1; raw labels -> nyu40 via "
               f"{files.tsv.name if files.tsv else 'built-in names'}")
    else:
        raise DatasetError(f"unknown label mode {mode!r} (v2, aggregation or auto)")
    return Labelled(xyz=xyz, colors=col, faces=faces, instance=ins, classes=classes, source=src + f"; geometry {gsrc}")


def _label(nyu40: int, raw: str | None) -> str:
    """nyu40 class name; catch-all classes (other*) take the object's raw name when known."""
    name = I.nyu40_name(nyu40)
    if (name in I.NYU40_CATCH_ALL or name == "unknown") and raw:
        return raw
    return name


def _nyu_from_name(raw: str) -> tuple[int, str | None]:
    r = raw.strip().lower()
    if r in I.NYU40_NAMES:
        return I.NYU40_NAMES.index(r) + 1, r
    return 0, None


def _sg_names(files: ScanNetFiles) -> dict[int, str]:
    if files.topology is None:
        return {}
    try:
        d = json.loads(files.topology.read_text())
        nodes = d["object_nodes"]["nodes"]
        return {int(k): str(v.get("name", "")) for k, v in nodes.items() if str(k).isdigit()}
    except (ValueError, KeyError, TypeError):
        warnings.warn(f"{files.topology}: unreadable ScanNet-SG topology map, ignored")
        return {}


def topology_edges(path: Path) -> list[tuple[int, int, str]]:
    """ScanNet-SG ``edge_hypotheses.default_hypothesis.edges``: (source, target, description)."""
    d = json.loads(Path(path).read_text())
    edges = d.get("edge_hypotheses", {}).get("default_hypothesis", {}).get("edges", {})
    vals = edges.values() if isinstance(edges, dict) else edges
    out = []
    for e in vals:
        try:
            out.append((int(e["source_id"]), int(e["target_id"]), str(e.get("description", "next to"))))
        except (KeyError, ValueError, TypeError):
            continue
    return out


# ------------------------------------------------------------------------------------------
# Map objects


#: Hull-piece colouring of point-only maps (importer 1.1): faces subdivided to 0.15 m edges and
#: every vertex the mean colour of its 32 nearest scan points. Importer 1.0 coloured each hull
#: vertex with the one nearest point (a corner sample, interpolated across up to ~0.7 m): the
#: map at the GT pose then differed from the photos by 38 grey levels against 30 (docs/datasets.md).
HULL_COLOUR_K = 32
HULL_MAX_EDGE: float | None = 0.15


def object_parts(lab: Labelled, simplify: float = 1.0, hull_cell: float = 0.5,
                 min_points: int = 30, hull_colour_k: int = HULL_COLOUR_K,
                 hull_max_edge: float | None = HULL_MAX_EDGE) -> list[ObjectPart]:
    """Per-object coarse meshes: faces sharing an instance (mesh), or hull pieces (points;
    ``hull_colour_k`` / ``hull_max_edge``: ``hull_pieces``' ``colour_k`` / ``max_edge``)."""
    parts = []
    if lab.faces is not None:
        split = I.split_by_instance(lab.xyz, lab.faces, lab.instance, lab.colors)
        for iid in sorted(split):
            if iid not in lab.classes:
                continue
            V, F, C = split[iid]
            if simplify < 1.0:
                V, F, C = I.simplify_mesh(V, F, C, simplify)
            nid, name, raw = lab.classes[iid]
            parts.append(ObjectPart(iid, name, nid, V, F, C, {"nyu40": nid, "raw_label": raw,
                                                               "source_instance_id": iid}))
    else:
        for iid in sorted(lab.classes):
            m = lab.instance == iid
            if m.sum() < min_points:
                continue
            V, F, C = I.hull_pieces(lab.xyz[m], lab.colors[m], cell=hull_cell, colour_k=hull_colour_k,
                                    max_edge=hull_max_edge)
            if len(F) == 0:
                continue
            nid, name, raw = lab.classes[iid]
            parts.append(ObjectPart(iid, name, nid, V, F, C, {"nyu40": nid, "raw_label": raw,
                                                               "source_instance_id": iid,
                                                               "n_points": int(m.sum())}))
    return parts


def match_instances(query: Labelled, query_from_map: np.ndarray, rescan: Labelled, radius: float = 0.1,
                    min_score: float = 0.25, min_score_any_class: float = 0.6) -> dict[int, int]:
    """Rescan instance id -> query instance id for the same physical object.

    Each rescan vertex (moved into the query frame) votes for the instance of its nearest
    query vertex within ``radius``; score(r, q) = votes / |r| and votes / |q| averaged over
    both directions. One-to-one assignment (Hungarian) over pairs of the same nyu40 class
    scoring >= ``min_score`` (or any class >= ``min_score_any_class``).
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial import cKDTree

    qm = query.instance > 0
    rm = rescan.instance > 0
    if not qm.any() or not rm.any():
        return {}
    qpts = query.xyz[qm]
    qid = query.instance[qm]
    rpts = I.transform_points(query_from_map, rescan.xyz[rm])
    rid = rescan.instance[rm]
    d_rq, nn_rq = cKDTree(qpts).query(rpts, distance_upper_bound=radius)
    d_qr, nn_qr = cKDTree(rpts).query(qpts, distance_upper_bound=radius)
    R = sorted(rescan.classes)
    Q = sorted(query.classes)
    # instance id -> row/column (ids not in the class tables map to a dropped extra slot)
    rlut = np.full(int(max(rid.max(), max(R, default=0))) + 2, len(R), np.int64)
    rlut[np.asarray(R, np.int64)] = np.arange(len(R))
    qlut = np.full(int(max(qid.max(), max(Q, default=0))) + 2, len(Q), np.int64)
    qlut[np.asarray(Q, np.int64)] = np.arange(len(Q))

    def votes(r_idx, q_idx):
        v = np.bincount(r_idx * (len(Q) + 1) + q_idx, minlength=(len(R) + 1) * (len(Q) + 1))
        return v.reshape(len(R) + 1, len(Q) + 1)[:len(R), :len(Q)].astype(float)

    ok = np.isfinite(d_rq)
    votes_r = votes(rlut[rid[ok]], qlut[qid[nn_rq[ok]]])
    ok = np.isfinite(d_qr)
    votes_q = votes(rlut[rid[nn_qr[ok]]], qlut[qid[ok]])
    nr = np.maximum(np.bincount(rlut[rid], minlength=len(R) + 1)[:len(R)], 1).astype(float)
    nq = np.maximum(np.bincount(qlut[qid], minlength=len(Q) + 1)[:len(Q)], 1).astype(float)
    score = 0.5 * (votes_r / nr[:, None] + votes_q / nq[None, :])
    same = np.array([[rescan.classes[r][0] == query.classes[q][0] for q in Q] for r in R])
    allowed = (same & (score >= min_score)) | (score >= min_score_any_class)
    cost = np.where(allowed, -score, 1.0)
    rows, cols = linear_sum_assignment(cost)
    return {R[a]: Q[b] for a, b in zip(rows, cols) if allowed[a, b]}


# ------------------------------------------------------------------------------------------
# Frames


def _read_k(path: Path) -> np.ndarray:
    return I.read_matrix(path, (4, 4))


def _intr(K: np.ndarray, w: int, h: int) -> Intrinsics:
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h))


@dataclass
class FrameList:
    records: list  #: importers.FrameRecord (valid poses only)
    color: Intrinsics
    depth: Intrinsics | None
    depth_from_color: np.ndarray | None
    skipped: list = field(default_factory=list)  #: source ids with invalid poses
    notes: dict = field(default_factory=dict)


def load_frames(files: ScanNetFiles, step: int | None = None, max_frames: int | None = None,
                depth_extrinsics: str = "auto") -> FrameList:
    """Frame records of the scan (GT pose valid), with colour and depth intrinsics.

    ``step``: keep every step-th frame (default 25, the paper's ScanNet protocol, for a
    SensReader export; 1 for posed images, which are already subsampled).
    ``depth_extrinsics``: "auto" (export: ``extrinsic_{color,depth}.txt`` when present; posed
    images: none), "meta" (``<id>.txt`` ``colorToDepthExtrinsics``), "none" (registered).
    """
    if files.frames_dir is None:
        raise DatasetError(f"{files.scan_id}: no frames found (color/ + pose/, or posed images); use --frames")
    d = files.frames_dir
    notes: dict = {"layout": files.frames_layout, "folder": d.name}
    depth_from_color = None
    if files.frames_layout == "export":
        names = sorted((p.stem for p in (d / "color").glob("*.jpg")), key=lambda s: int(s) if s.isdigit() else s)
        step = 25 if step is None else step
        Kc_path = d / "intrinsic" / "intrinsic_color.txt"
        if not Kc_path.is_file():
            raise DatasetError(f"{Kc_path}: missing")
        Kc = _read_k(Kc_path)
        first = read_rgb(d / "color" / f"{names[0]}.jpg") if names else None
        wc, hc = (first.shape[1], first.shape[0]) if first is not None else NATIVE_COLOR
        if Kc[0, 0] < 1000 and wc >= 1200:
            warnings.warn(f"{Kc_path}: fx {Kc[0, 0]:.1f} < 1000 looks like depth intrinsics; "
                          "using the nominal ScanNet colour intrinsics (as the reference)")
            Kc = np.eye(4)
            Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2] = FALLBACK_COLOR_K
            notes["color_intrinsics"] = "fallback (fx < 1000 in intrinsic_color.txt)"
        color = _intr(Kc, wc, hc)
        dpaths = sorted((d / "depth").glob("*.png")) if (d / "depth").is_dir() else []
        depth = None
        if dpaths:
            d0 = read_uint16(dpaths[0])
            Kd_path = d / "intrinsic" / "intrinsic_depth.txt"
            depth = _intr(_read_k(Kd_path), d0.shape[1], d0.shape[0]) if Kd_path.is_file() \
                else color.scaled(d0.shape[1], d0.shape[0])
            notes["depth_intrinsics"] = "intrinsic_depth.txt" if Kd_path.is_file() else "colour K scaled"
        if depth_extrinsics in ("auto", "files"):
            ec, ed = d / "intrinsic" / "extrinsic_color.txt", d / "intrinsic" / "extrinsic_depth.txt"
            if ec.is_file() and ed.is_file():
                # SensorData extrinsics are camera -> device: colour_from_depth = Ec^-1 Ed
                cfd = invert(_read_k(ec)) @ _read_k(ed)
                if not np.allclose(cfd, np.eye(4), atol=1e-6):
                    depth_from_color = invert(cfd)
        pose_of = lambda n: d / "pose" / f"{n}.txt"
        rgb_of = lambda n: d / "color" / f"{n}.jpg"
        depth_of = lambda n: d / "depth" / f"{n}.png"
    else:
        names = sorted(p.stem for p in d.glob("*.jpg"))
        step = 1 if step is None else step
        Kc = _read_k(d / "intrinsic.txt")
        first = read_rgb(d / f"{names[0]}.jpg")
        color = _intr(Kc, first.shape[1], first.shape[0])
        depth = None
        if (d / f"{names[0]}.png").is_file():
            d0 = read_uint16(d / f"{names[0]}.png")
            depth = color.scaled(d0.shape[1], d0.shape[0])
            notes["depth_intrinsics"] = "colour K scaled to the depth size (posed images ship no depth K)"
        pose_of = lambda n: d / f"{n}.txt"
        rgb_of = lambda n: d / f"{n}.jpg"
        depth_of = lambda n: d / f"{n}.png"
    if depth_extrinsics == "meta":
        if files.meta_txt is None:
            raise DatasetError(f"{files.scan_id}: --depth-extrinsics meta needs {files.scan_id}.txt")
        kv = dict(ln.split(" = ", 1) for ln in files.meta_txt.read_text().splitlines() if " = " in ln)
        if "colorToDepthExtrinsics" not in kv:
            raise DatasetError(f"{files.meta_txt}: no colorToDepthExtrinsics")
        depth_from_color = np.array(kv["colorToDepthExtrinsics"].split(), float).reshape(4, 4)
        notes["depth_extrinsics"] = f"{files.meta_txt.name} colorToDepthExtrinsics"
    elif depth_from_color is not None:
        notes["depth_extrinsics"] = "extrinsic_color.txt / extrinsic_depth.txt"
    else:
        notes["depth_extrinsics"] = "none (depth registered to colour)"
    names = names[::max(1, step)]
    if max_frames:
        names = names[:max_frames]
    records, skipped = [], []
    for n in names:
        P = I.read_matrix(pose_of(n))
        if not I.pose_is_valid(P):
            skipped.append(n)
            continue
        records.append(I.FrameRecord(source_id=n, world_from_cam=I.orthonormalize(P),
                                     load_rgb=(lambda p=rgb_of(n): read_rgb(p)),
                                     load_depth=None if depth is None else (lambda p=depth_of(n): read_uint16(p))))
    if skipped:
        warnings.warn(f"{files.scan_id}: skipped {len(skipped)} frame(s) with an invalid (-inf/nan) pose: "
                      + ", ".join(skipped[:10]) + (" ..." if len(skipped) > 10 else ""))
    notes["step"] = step
    return FrameList(records, color, depth, depth_from_color, skipped, notes)


# ------------------------------------------------------------------------------------------
# Rescan alignment


def rescan_transform(files_query: ScanNetFiles, files_map: ScanNetFiles, geometry: str,
                     explicit: Path | None = None) -> tuple[np.ndarray, str]:
    """query_from_map (4, 4) for the map scan's geometry frame, and where it came from.

    ``geometry`` "points": the map's ``_vert_all`` (axis-aligned) frame; "mesh": its scan frame.
    """
    X, Y = files_query.scan_id, files_map.scan_id
    if explicit is not None:
        return I.read_matrix(explicit), f"{explicit} (map -> query, row-major)"
    if files_query.alignment_json is not None:
        d = json.loads(files_query.alignment_json.read_text())
        if Y in d:
            key = f"T_rescanAligned_to_{X}_original"
            if key in d[Y]:
                T = np.asarray(d[Y][key], float)
                if geometry == "mesh":
                    if files_map.axis_align is None:
                        raise DatasetError(f"{Y}: the ICP alignment is for the axis-aligned frame; "
                                           f"need {Y}_axis_align_and_boxes.json for its mesh")
                    A = np.asarray(json.loads(files_map.axis_align.read_text())["axis_align_matrix"], float)
                    T = T @ A.reshape(4, 4)
                return T, f"{files_query.alignment_json.name}[{Y}][{key}] (point-to-point ICP, not ScanNet's)"
    if files_query.db_to_query is not None:
        for ln in files_query.db_to_query.read_text().splitlines():
            t = ln.split()
            if len(t) == 17 and t[0] == Y:
                T = np.array(t[1:], float).reshape(4, 4)
                if geometry == "points":
                    raise DatasetError(f"{Y}: db_to_query_transforms.txt is for the scan frame, "
                                       "but only axis-aligned vertices were found")
                return T, f"{files_query.db_to_query.name} (map -> query, row-major)"
    raise DatasetError(f"no alignment of {Y} to {X} found (rescan_alignment_icp.json, "
                       "db_to_query_transforms.txt); give one with --map-transform")


# ------------------------------------------------------------------------------------------
# The importer


LICENSE_NOTE = ("ScanNet data (ScanNet Terms of Use: non-commercial research and education only; "
                "do not redistribute)")


def import_scannet(src: str | Path, out: str | Path, *, scan: str | None = None, labels: str = "auto",
                   frames: str | Path | None = None, topology: str | Path | None = None,
                   map_scan: str | None = None, map_transform: str | Path | None = None,
                   rgb_size: tuple[int, int] | None = DEFAULT_RGB_SIZE, simplify: float = 1.0,
                   hull_cell: float = 0.5, hull_colour_k: int = HULL_COLOUR_K,
                   hull_max_edge: float | None = HULL_MAX_EDGE,
                   step: int | None = None, max_frames: int | None = None,
                   max_gap_m: float = 0.6, max_gap_deg: float = 45.0, min_frames: int = 5,
                   depth_extrinsics: str = "auto", seed: int = 0, threads: int = 2,
                   log: Callable[[str], None] | None = None) -> dict:
    """Import one ScanNet scan (+ optionally a rescan as its map) into the native dataset ``out``.

    Returns a summary (scenes, sequences, frames, skipped frames, objects, storage).
    """
    src, out = Path(src), Path(out)
    I.check_hull_options(hull_colour_k, hull_max_edge)  # before anything is read
    fq = find_files(src, scan, frames)
    if topology is not None:
        fq.topology = Path(topology)
        if not fq.topology.is_file():
            raise DatasetError(f"{topology}: no such file")
    X = fq.scan_id
    I.say(log, f"{X}: mesh {fq.mesh}, frames {fq.frames_dir} ({fq.frames_layout})")
    lab_q = load_labels(fq, labels, "mesh")
    parts_q = object_parts(lab_q, simplify=simplify)
    emb_q = {p.instance_id: scanned_object_embedding(p.label, f"{X}/{p.instance_id}", seed) for p in parts_q}
    extra = topology_edges(fq.topology) if fq.topology is not None else []
    base_meta = {
        "source": "scannet", "importer_version": I.IMPORTER_VERSION, "real_data": True, "license": LICENSE_NOTE,
        "embeddings": f"simulated: class + instance prototypes (sg2loc.sim.object_embeddings), seed {seed}",
        "embedding_dim": EMBED_DIM, "odometry": I.ODOMETRY_NOTE,
        "label_vocabulary": "nyu40 class names; catch-all nyu40 classes (other*) take the raw/ScanNet-SG name",
        "edges": "geometry (scene.compute_edges)" + (" + ScanNet-SG topology_map.json" if extra else ""),
    }
    meta_q = {**base_meta, "scan_id": X, "labels": lab_q.source, "rescan_of": None,
              "coarse_mesh": "faces of the mesh whose three vertices share an instance id"
                             + (f", quadric-simplified to {simplify:.0%} of the faces" if simplify < 1 else "")}
    sg_q = I.build_scene_graph(X, parts_q, emb_q, meta_q, extra)
    I.write_scene_map(out, sg_q)
    I.say(log, f"{X}: map with {len(sg_q.objects)} objects, {sg_q.n_vertices} vertices")
    # ---- query sequences
    fl = load_frames(fq, step=step, max_frames=max_frames, depth_extrinsics=depth_extrinsics)
    poses = np.stack([r.world_from_cam for r in fl.records]) if fl.records else np.zeros((0, 4, 4))
    runs = I.split_sequences(poses, max_gap_m, max_gap_deg, min_frames)
    proj = I.LabelProjector(lab_q.xyz, lab_q.faces, lab_q.instance, threads=threads)
    seq_names, n_frames, coverage = [], 0, []
    seq_root = out / X / "sequences"
    if seq_root.exists():
        import shutil

        shutil.rmtree(seq_root)
    for k, run in enumerate(runs):
        name = f"seq{k:02d}"
        spec = I.SequenceSpec(name=name, frames=[fl.records[i] for i in run], rgb_intrinsics=fl.color,
                              depth_intrinsics=fl.depth, depth_from_color=fl.depth_from_color,
                              meta={"source": "scannet", "scan_id": X, "odometry": I.ODOMETRY_NOTE,
                                    "odometry_simulated": True, "gt_poses": "ScanNet camera-to-world poses",
                                    "labels": "GT instance ids ray-cast from the labelled mesh at the GT pose "
                                              "(majority label per face; 0 = none)",
                                    "frames_source": fl.notes, "license": LICENSE_NOTE})
        odo = I.simulated_odometry(poses[run], seed, X, name)
        st = I.write_sequence(seq_root / name, spec, proj, rgb_size, odo, seed, threads=threads, log=None)
        coverage += st["label_coverage"]
        n_frames += st["frames"]
        seq_names.append(name)
        I.say(log, f"{X}/{name}: {st['frames']} frames")
    proj.close()
    entries = [{"name": X, "rescan_of": None, "sequences": seq_names}]
    summary = {"scenes": [X], "sequences": {X: seq_names}, "frames": n_frames, "frames_available": len(fl.records),
               "skipped_invalid_pose": fl.skipped, "objects": {X: len(sg_q.objects)},
               "label_coverage_mean": float(np.mean(coverage)) if coverage else None,
               "storage_bytes": {X: sg_q.storage_bytes(out / X / "map")}}
    # ---- the rescan map
    if map_scan is not None:
        fm = find_files(src, map_scan)
        geom = "mesh" if fm.mesh is not None else "points"
        lab_m = load_labels(fm, labels, geom)
        T, tsrc = rescan_transform(fq, fm, geom, Path(map_transform) if map_transform else None)
        match = match_instances(lab_q, T, lab_m)
        parts_m = object_parts(lab_m, simplify=simplify, hull_cell=hull_cell, hull_colour_k=hull_colour_k,
                               hull_max_edge=hull_max_edge)
        new_id = max(list(lab_q.classes) + list(lab_m.classes) + [0]) + 1000
        emb_m, kept = {}, []
        for p in parts_m:
            src_id = p.instance_id
            if src_id in match:
                q = match[src_id]
                p.instance_id = q
                p.label = sg_q.objects[sg_q.index_of_id[q]].label if q in sg_q.index_of_id else p.label
                emb_m[q] = scanned_object_embedding(p.label, f"{X}/{q}", seed, rescan_key=fm.scan_id)
            else:
                p.instance_id = new_id + src_id
                emb_m[p.instance_id] = scanned_object_embedding(p.label, f"{fm.scan_id}/{src_id}", seed)
            p.attributes["matched_to_query_instance"] = match.get(src_id)
            kept.append(p)
        meta_m = {**base_meta, "scan_id": fm.scan_id, "labels": lab_m.source, "rescan_of": X,
                  "reference_from_scan": [[round(float(x), 9) for x in row] for row in T],
                  "alignment": tsrc,
                  "coarse_mesh": ("faces of the mesh whose three vertices share an instance id" if geom == "mesh"
                                  else f"point sets only: convex hulls of {hull_cell} m grid cells per object "
                                       "(cells grown 5 cm so pieces overlap; flat pieces thickened 1 cm)"
                                       + (f"; faces subdivided to edges <= {hull_max_edge} m" if hull_max_edge else "")
                                       + ("; each vertex the colour of the nearest scan point" if hull_colour_k == 1
                                          else f"; each vertex the mean colour of its {hull_colour_k} nearest "
                                               "scan points")),
                  "frame": "the scan's own frame" if geom == "mesh" else "the scan's axis-aligned frame (vert_all)",
                  "instance_matching": (f"rescan instances matched to {X}'s by class + overlap after alignment: "
                                        f"{len(match)} of {len(parts_m)} matched; unmatched get id {new_id} + own id"),
                  "edges": "geometry (scene.compute_edges)"}
        sg_m = I.build_scene_graph(fm.scan_id, kept, emb_m, meta_m)
        I.write_scene_map(out, sg_m)
        entries.append({"name": fm.scan_id, "rescan_of": X, "sequences": []})
        summary["scenes"].append(fm.scan_id)
        summary["objects"][fm.scan_id] = len(sg_m.objects)
        summary["matched_instances"] = len(match)
        summary["storage_bytes"][fm.scan_id] = sg_m.storage_bytes(out / fm.scan_id / "map")
        I.say(log, f"{fm.scan_id}: map with {len(sg_m.objects)} objects ({len(match)} matched to {X}), "
                   f"{sg_m.n_vertices} vertices; aligned by {tsrc}")
    I.update_index(out, entries, {"importer": "sg2loc.io.datasets.scannet", "version": I.IMPORTER_VERSION,
                                  "source": str(src), "labels": labels, "odometry": "simulated",
                                  "seed": seed, "patch_grid_hint": [32, 24]})
    return summary
