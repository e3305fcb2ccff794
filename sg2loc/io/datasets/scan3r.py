"""3RScan (+ 3DSSG, + SceneGraphLoc features) -> native scenes (``sg2loc import 3rscan``).

Inputs (docs/datasets.md), for a root ``<root>/scenes/<scan>/`` + ``<root>/files/``
or a single scan folder (metadata from ``--meta`` or ``<scan>/../../files``):

- ``labels.instances.annotated.v2.ply`` (ASCII: xyz, label colours, objectId, globalId, NYU40,
  Eigen13, RIO27; faces): the map geometry and instance ids (stable across rescans);
- ``mesh.refined.v2.obj`` + ``mesh.refined.mtl`` + ``mesh.refined_0.png``: same vertices and
  faces, real colours (the ply's colours are the label colours); or ``low.obj`` (decimated,
  ids transferred by a 3-NN vote) with ``--mesh low``;
- ``sequence/_info.txt`` (colour K at 960x540, depth K at 224x172), ``frame-XXXXXX.color.jpg``
  (landscape storage of portrait content: gravity along camera x, kept as stored),
  ``.depth.pgm`` (uint16 mm, own intrinsics), ``.pose.txt`` (camera-to-world, non-finite
  poses skipped with a warning);
- ``files/3RScan.json`` (rescan -> reference transforms, **column-major**), ``objects.json``
  (labels, nyu40), ``relationships.json`` (edges);
- optionally SceneGraphLoc ``Features2D`` / ``patch_anno`` / ``Features3D`` (``--features``).

Each scan becomes a native scene with its own sequence(s) and map in its own frame; a rescan
has ``meta.rescan_of`` = its reference and ``meta.reference_from_scan`` = the 3RScan.json
transform, so ``sg2loc eval`` localises each scan's frames against the other's map.
"""

from __future__ import annotations

import json
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from sg2loc.core.geometry import Intrinsics
from sg2loc.sim.object_embeddings import EMBED_DIM, scanned_object_embedding
from . import importers as I
from .importers import DatasetError, ObjectPart
from .native import read_rgb, read_uint16

ANNOTATED = "labels.instances.annotated.v2.ply"
REFINED = "mesh.refined.v2.obj"
LOW = "low.obj"


# ------------------------------------------------------------------------------------------
# Metadata files


def read_info(path: str | Path) -> dict[str, str]:
    """``_info.txt``: ``key = value`` lines."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    out = {}
    for ln in path.read_text(errors="replace").splitlines():
        if "=" in ln:
            k, v = ln.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def info_intrinsics(info: dict, kind: str = "color") -> Intrinsics:
    """``m_calibration{Color,Depth}Intrinsic`` (16 numbers, row-major 4x4: fx [0], cx [2],
    fy [5], cy [6]) at ``m_{color,depth}Width/Height``."""
    key = {"color": "m_calibrationColorIntrinsic", "depth": "m_calibrationDepthIntrinsic"}[kind]
    wk, hk = {"color": ("m_colorWidth", "m_colorHeight"), "depth": ("m_depthWidth", "m_depthHeight")}[kind]
    try:
        k = [float(x) for x in info[key].split()]
        w, h = int(info[wk]), int(info[hk])
    except (KeyError, ValueError) as e:
        raise DatasetError(f"_info.txt: missing or bad {e}") from None
    if len(k) != 16:
        raise DatasetError(f"_info.txt: {key} has {len(k)} numbers, expected 16")
    return Intrinsics(fx=k[0], fy=k[5], cx=k[2], cy=k[6], width=w, height=h)


def read_rescan_transforms(path: str | Path) -> dict[str, dict]:
    """``3RScan.json`` -> {scan id: {"reference": ref id, "reference_from_scan": (4, 4) or None,
    "rescans": [ids] (references only), "type": str}}.

    The 16 transform numbers are **column-major** (Eigen) and map rescan -> reference:
    ``T = np.array(t).reshape(4, 4).T``. A missing transform (test scenes) gives None.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: unreadable ({e})") from None
    if not isinstance(data, list):
        raise DatasetError(f"{path}: expected a list of scenes")
    out: dict[str, dict] = {}
    for ent in data:
        ref = ent["reference"]
        rescans = []
        for s in ent.get("scans", []):
            sid = s["reference"]
            T = None
            if "transform" in s and s["transform"] is not None:
                t = np.asarray(s["transform"], np.float64)
                if t.size != 16:
                    raise DatasetError(f"{path}: transform of {sid} has {t.size} numbers")
                T = t.reshape(4, 4).T
            out[sid] = {"reference": ref, "reference_from_scan": T, "rescans": [], "type": ent.get("type")}
            rescans.append(sid)
        out[ref] = {"reference": None, "reference_from_scan": np.eye(4), "rescans": rescans, "type": ent.get("type")}
    return out


def read_objects(path: str | Path) -> dict[str, dict[int, dict]]:
    """3DSSG ``objects.json`` -> {scan: {id: record}} (numeric fields are strings in the file)."""
    d = json.loads(Path(path).read_text())
    return {s["scan"]: {int(o["id"]): o for o in s.get("objects", [])} for s in d.get("scans", [])}


def read_semseg(path: str | Path) -> dict[int, dict]:
    """3RScan ``semseg.v2.json`` -> {objectId: {"label": ..., "obb": ...}} (a label source when
    objects.json lacks the scan; it has no nyu40 ids, which then come from the ply)."""
    d = json.loads(Path(path).read_text())
    return {int(g.get("objectId", g.get("id"))): {"label": g.get("label"), "obb": g.get("obb")}
            for g in d.get("segGroups", [])}


def read_relationships(path: str | Path) -> dict[str, list[tuple[int, int, str]]]:
    """3DSSG ``relationships.json`` -> {scan: [(subject id, object id, predicate name)]}."""
    d = json.loads(Path(path).read_text())
    return {s["scan"]: [(int(r[0]), int(r[1]), str(r[3])) for r in s.get("relationships", [])]
            for s in d.get("scans", [])}


# ------------------------------------------------------------------------------------------
# Layout


@dataclass
class Layout:
    scans_dir: Path  #: folder holding <scan>/ folders
    meta_dir: Path | None  #: folder with 3RScan.json, objects.json, ...
    scans: list  #: requested reference or single scans


def resolve_layout(path: str | Path, scans: list[str] | None = None, meta: str | Path | None = None) -> Layout:
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: no such folder")
    if (path / "scenes").is_dir():
        scans_dir = path / "scenes"
        meta_dir = Path(meta) if meta else (path / "files" if (path / "files").is_dir() else None)
        found = sorted(p.name for p in scans_dir.iterdir() if (p / "sequence").is_dir() or (p / ANNOTATED).is_file())
        todo = list(scans) if scans else found
    elif (path / "sequence").is_dir() or (path / ANNOTATED).is_file():
        scans_dir = path.parent
        guess = path.parent.parent / "files"
        meta_dir = Path(meta) if meta else (guess if guess.is_dir() else None)
        todo = list(scans) if scans else [path.name]
    else:
        raise DatasetError(f"{path}: neither a 3RScan root (scenes/) nor a scan folder (sequence/, {ANNOTATED})")
    if meta_dir is not None and not meta_dir.is_dir():
        raise DatasetError(f"{meta_dir}: no such metadata folder")
    return Layout(scans_dir, meta_dir, todo)


# ------------------------------------------------------------------------------------------
# Geometry and labels


@dataclass
class ScanGeometry:
    xyz: np.ndarray  #: (V, 3) the scan's own frame
    faces: np.ndarray
    colors: np.ndarray  #: (V, 3) uint8 appearance (or label colours, see colour_source)
    instance: np.ndarray  #: (V,) int64 objectId (0 = unannotated)
    nyu40: np.ndarray  #: (V,) int64
    color_source: str
    mesh_source: str


def load_geometry(scan_dir: Path, mesh: str = "auto") -> ScanGeometry:
    """The annotated ply's ids on the chosen geometry (see module docstring)."""
    ann = scan_dir / ANNOTATED
    ply = I.read_ply(ann)
    names = ply.vertex.dtype.names
    for req in ("objectId",):
        if req not in names:
            raise DatasetError(f"{ann}: no {req} vertex property")
    xyz, faces = ply.xyz, ply.faces
    if faces is None:
        raise DatasetError(f"{ann}: no faces")
    inst = ply.vertex["objectId"].astype(np.int64)
    nyu = ply.vertex["NYU40"].astype(np.int64) if "NYU40" in names else np.zeros(len(xyz), np.int64)
    col = ply.colors()
    csrc = f"{ANNOTATED} vertex colours (3RScan label colours, not appearance)"
    msrc = ANNOTATED
    if mesh == "low":
        low = scan_dir / LOW
        obj = I.read_obj(low)
        from scipy.spatial import cKDTree

        # ids by a 3-NN vote within 1.5 x the mean edge length (nearest otherwise), as the reference
        e = obj.vertices[obj.faces]
        mean_edge = float(np.mean(np.linalg.norm(e[:, 0] - e[:, 1], axis=1))) if len(e) else 0.05
        d, nn = cKDTree(xyz).query(obj.vertices, k=3)
        ids3 = inst[nn]
        ok = d <= 1.5 * mean_edge
        vote = np.where(ok, ids3, -1)
        new = ids3[:, 0].copy()
        for r in range(len(new)):
            v = vote[r][vote[r] >= 0]
            if len(v):
                u, c = np.unique(v, return_counts=True)
                new[r] = u[np.argmax(c)]
        exact = d[:, 0] < 1e-6  # the same vertex in both meshes: take its id (no vote)
        new[exact] = ids3[exact, 0]
        nyu = nyu[nn[:, 0]]
        inst = new
        xyz, faces = obj.vertices, obj.faces
        col = I.texture_vertex_colors(obj)
        csrc = f"{LOW} texture" if col is not None else "none"
        msrc = f"{LOW} (ids by 3-NN vote from {ANNOTATED})"
        if col is None:
            col = np.full((len(xyz), 3), 160, np.uint8)
    elif mesh in ("auto", "refined", "ply"):
        ref = scan_dir / REFINED
        if mesh == "refined" and not ref.is_file():
            raise DatasetError(f"{ref}: missing (--mesh refined)")
        if mesh != "ply" and ref.is_file():
            obj = I.read_obj(ref)
            if len(obj.vertices) != len(xyz):
                warnings.warn(f"{ref}: {len(obj.vertices)} vertices but {ANNOTATED} has {len(xyz)}; "
                              "colours from the ply")
            else:
                tc = I.texture_vertex_colors(obj)
                if tc is not None:
                    col, csrc = tc, f"{REFINED} texture ({obj.texture.name if obj.texture else 'vertex colours'})"
    else:
        raise DatasetError(f"unknown --mesh {mesh!r}")
    if col is None:
        col = np.full((len(xyz), 3), 160, np.uint8)
    return ScanGeometry(xyz, faces, col, inst, nyu, csrc, msrc)


def object_classes(geom: ScanGeometry, objects: dict[int, dict] | None) -> dict[int, tuple[int, str, str | None]]:
    """id -> (nyu40, label, raw label). nyu40 from objects.json (else the ply's majority);
    the label is the nyu40 name, catch-alls (other*) take the raw 3RScan label."""
    out = {}
    ids = np.unique(geom.instance[geom.instance > 0])
    for i in ids:
        rec = (objects or {}).get(int(i))
        raw = rec.get("label") if rec else None
        nid = 0
        if rec and str(rec.get("nyu40", "")).strip().isdigit():
            nid = int(rec["nyu40"])
        if nid == 0:
            v = geom.nyu40[geom.instance == i]
            v = v[v > 0]
            nid = int(np.bincount(v).argmax()) if len(v) else 0
        name = I.nyu40_name(nid)
        if (name in I.NYU40_CATCH_ALL or name == "unknown") and raw:
            name = raw
        if raw and raw.lower() in ("floor", "wall", "ceiling"):
            name = raw.lower()
        out[int(i)] = (nid, name, raw)
    return out


# ------------------------------------------------------------------------------------------
# Frames


def frame_ids(seq_dir: Path) -> list[str]:
    """``frame-XXXXXX.color.jpg`` -> "XXXXXX", sorted (as the reference's glob)."""
    return sorted(p.name.split(".")[0].split("-")[-1] for p in seq_dir.glob("frame-*.color.jpg"))


def load_frames(scan_dir: Path, step: int = 1, max_frames: int | None = None):
    """(records, colour K, depth K or None, skipped ids) of ``<scan>/sequence``."""
    seq = scan_dir / "sequence"
    if not seq.is_dir():
        raise DatasetError(f"{seq}: no sequence folder (unzip sequence.zip there)")
    info = read_info(seq / "_info.txt")
    color = info_intrinsics(info, "color")
    depth = info_intrinsics(info, "depth") if "m_calibrationDepthIntrinsic" in info else None
    shift = float(info.get("m_depthShift", 1000))
    if abs(shift - 1000) > 1e-6:
        warnings.warn(f"{seq}/_info.txt: m_depthShift {shift} (mm assumed, as the reference)")
    ids = frame_ids(seq)[::max(1, step)]
    if max_frames:
        ids = ids[:max_frames]
    recs, skipped = [], []
    for i in ids:
        pp = seq / f"frame-{i}.pose.txt"
        P = I.read_matrix(pp) if pp.is_file() else np.full((4, 4), np.nan)
        if not I.pose_is_valid(P):
            skipped.append(i)
            continue
        dp = seq / f"frame-{i}.depth.pgm"
        recs.append(I.FrameRecord(source_id=i, world_from_cam=I.orthonormalize(P),
                                  load_rgb=(lambda p=seq / f"frame-{i}.color.jpg": read_rgb(p)),
                                  load_depth=(lambda p=dp: read_uint16(p)) if (depth is not None and dp.is_file()) else None))
    if skipped:
        warnings.warn(f"{scan_dir.name}: skipped {len(skipped)} frame(s) with an invalid (inf/nan) pose: "
                      + ", ".join(skipped[:10]) + (" ..." if len(skipped) > 10 else ""))
    return recs, color, depth, skipped


# ------------------------------------------------------------------------------------------
# The importer


LICENSE_NOTE = "3RScan / 3DSSG data (research licence of the dataset terms; do not redistribute)"


def own_map_scans(todo: list[str], transforms: dict) -> list[str]:
    """The scans of ``todo`` whose queries would be localised against their own map: those
    imported with neither their reference nor one of their rescans (``pairing.pairings`` pairs
    a rescan with its reference and a reference with a rescan)."""
    paired: set[str] = set()
    for s in todo:
        tr = transforms.get(s)
        if tr and tr["reference"] in todo and tr["reference_from_scan"] is not None:
            paired |= {s, tr["reference"]}
    return [s for s in todo if s not in paired]


def import_3rscan(src: str | Path, out: str | Path, *, scans: list[str] | None = None,
                  meta: str | Path | None = None, rescans: bool = True, mesh: str = "auto",
                  features: str | Path | None = None, object_embeddings: str = "simulated",
                  rgb_size: tuple[int, int] | None = None, simplify: float = 1.0, step: int | None = None,
                  max_frames: int | None = None, max_gap_m: float = 0.6, max_gap_deg: float = 45.0,
                  min_frames: int = 5, seed: int = 0, threads: int = 2,
                  log: Callable[[str], None] | None = None) -> dict:
    """Import 3RScan scans (each reference + its rescans present on disk) into ``out``."""
    from . import sgloc

    out = Path(out)
    lay = resolve_layout(src, scans, meta)
    md = lay.meta_dir
    transforms = read_rescan_transforms(md / "3RScan.json") if md and (md / "3RScan.json").is_file() else {}
    objects = read_objects(md / "objects.json") if md and (md / "objects.json").is_file() else {}
    rels = read_relationships(md / "relationships.json") if md and (md / "relationships.json").is_file() else {}
    if object_embeddings != "simulated" and features is None:
        raise DatasetError(f"--object-embeddings {object_embeddings} needs --features")
    # which scans: each requested scan, plus the rescans of references (when on disk)
    todo: list[str] = []
    for s in lay.scans:
        if s not in todo:
            todo.append(s)
        if rescans and s in transforms:
            for r in transforms[s]["rescans"]:
                if (lay.scans_dir / r).is_dir() and r not in todo:
                    todo.append(r)
    if object_embeddings != "simulated":
        # patch-mean / features3d average this scan's own frames, which are also its queries:
        # scored against that map, a query would be matched with itself (docs/datasets.md).
        alone = own_map_scans(todo, transforms)
        if alone:
            raise DatasetError(f"{alone[0]}: --object-embeddings {object_embeddings} builds the map from the scan's "
                               "own frames, which are also its queries, and no rescan/reference is imported with it "
                               "to evaluate them against instead; import it with its rescans or use simulated")
    summary = {"scenes": [], "sequences": {}, "objects": {}, "frames": 0, "skipped_invalid_pose": [],
               "storage_bytes": {}}
    entries = []
    for scan in todo:
        sd = lay.scans_dir / scan
        if not sd.is_dir():
            raise DatasetError(f"{sd}: no such scan folder")
        tr = transforms.get(scan)
        ref = tr["reference"] if tr and tr["reference"] and tr["reference"] in todo else None
        T = tr["reference_from_scan"] if ref else None
        if ref and T is None:
            warnings.warn(f"{scan}: 3RScan.json has no transform to {ref}; imported as its own scene")
            ref = None
        geom = load_geometry(sd, mesh)
        if scan not in objects and (sd / "semseg.v2.json").is_file():
            objects[scan] = read_semseg(sd / "semseg.v2.json")
        cls = object_classes(geom, objects.get(scan))
        split = I.split_by_instance(geom.xyz, geom.faces, geom.instance, geom.colors)
        parts = []
        for iid in sorted(split):
            V, F, C = split[iid]
            if simplify < 1.0:
                V, F, C = I.simplify_mesh(V, F, C, simplify)
            nid, name, raw = cls.get(iid, (0, "unknown", None))
            rec = (objects.get(scan) or {}).get(iid, {})
            attrs = {"nyu40": nid, "raw_label": raw, "source_instance_id": iid}
            for k in ("global_id", "ply_color", "affordances", "attributes"):
                if k in rec:
                    attrs[k] = rec[k]
            parts.append(ObjectPart(iid, name, nid, V, F, C, attrs))
        base = ref or scan
        emb = {p.instance_id: scanned_object_embedding(p.label, f"{base}/{p.instance_id}", seed,
                                                 rescan_key=scan if ref else None) for p in parts}
        emb_src = f"simulated: class + instance prototypes (sg2loc.sim.object_embeddings), seed {seed}"
        recs, color, depth, skipped = load_frames(sd, step or 1, max_frames)
        feats = None
        if features is not None:
            try:
                feats = sgloc.load_patch_features(features, scan, "3rscan")
            except DatasetError as e:
                warnings.warn(f"{scan}: no SceneGraphLoc patch features ({e})")
            if object_embeddings == "features3d":
                e3, votes = sgloc.load_features3d(features, scan, "3rscan")
                emb = sgloc.object_embeddings_from_features3d(e3, votes, [p.instance_id for p in parts])
                emb_src = "SceneGraphLoc Features3D: unit mean of obj_visual_emb over the top-k frames"
            elif object_embeddings == "patch-mean":
                if feats is None:
                    raise DatasetError(f"{scan}: --object-embeddings patch-mean needs this scan's patch features")
                annos = sgloc.load_patch_anno(features, scan, "3rscan")
                emb = sgloc.object_embeddings_from_patches(feats, annos, "3rscan", [p.instance_id for p in parts])
                emb_src = "SceneGraphLoc patch features: unit mean over the patches annotated with the object"
        meta_s = {"source": "3rscan", "importer_version": I.IMPORTER_VERSION, "scan_id": scan, "real_data": True,
                  "license": LICENSE_NOTE, "rescan_of": ref, "scan_type": tr["type"] if tr else None,
                  "labels": f"{ANNOTATED} objectId (stable across rescans); names: objects.json label/nyu40",
                  "label_vocabulary": "nyu40 class names; catch-all nyu40 classes (other*) take the 3RScan label",
                  "coarse_mesh": f"{geom.mesh_source}: faces whose three vertices share an objectId"
                                 + (f", simplified to {simplify:.0%}" if simplify < 1 else ""),
                  "colors": geom.color_source, "embeddings": emb_src,
                  "embedding_dim": int(len(next(iter(emb.values())))) if emb else EMBED_DIM,
                  "odometry": I.ODOMETRY_NOTE, "gravity": "camera x axis (portrait content, landscape storage)",
                  "edges": "geometry (scene.compute_edges)" + (" + 3DSSG relationships.json" if scan in rels else "")}
        if ref:
            meta_s["reference_from_scan"] = [[round(float(x), 9) for x in row] for row in T]
            meta_s["alignment"] = "3RScan.json scans[].transform (column-major, rescan -> reference, metres)"
        sg = I.build_scene_graph(scan, parts, emb, meta_s, rels.get(scan, []))
        I.write_scene_map(out, sg)
        # sequences
        seq_root = out / scan / "sequences"
        if seq_root.exists():
            shutil.rmtree(seq_root)
        proj = I.LabelProjector(geom.xyz, geom.faces, geom.instance, threads=threads)
        poses = np.stack([r.world_from_cam for r in recs]) if recs else np.zeros((0, 4, 4))
        names = []
        for k, run in enumerate(I.split_sequences(poses, max_gap_m, max_gap_deg, min_frames)):
            name = f"seq{k:02d}"
            spec = I.SequenceSpec(name, [recs[i] for i in run], color, depth, None,
                                  meta={"source": "3rscan", "scan_id": scan, "odometry": I.ODOMETRY_NOTE,
                                        "odometry_simulated": True, "license": LICENSE_NOTE,
                                        "labels": f"GT objectIds ray-cast from {ANNOTATED} at the GT pose",
                                        "orientation": "stored landscape (960x540); content portrait; "
                                                       "gravity along camera x"})
            st = I.write_sequence(seq_root / name, spec, proj, rgb_size, I.simulated_odometry(poses[run], seed, scan, name),
                                  seed, threads=threads)
            if feats is not None:
                have = {r.source_id: I.native_frame_id(r.source_id) for r in spec.frames}
                fsel = {have[s]: v for s, v in feats.items() if s in have}
                missing = [s for s in have if s not in feats]
                if missing:
                    warnings.warn(f"{scan}/{name}: {len(missing)} frame(s) without patch features")
                if fsel:
                    sgloc.write_native_features(seq_root / name, fsel, "3rscan")
            names.append(name)
            summary["frames"] += st["frames"]
        proj.close()
        summary["scenes"].append(scan)
        summary["sequences"][scan] = names
        summary["objects"][scan] = len(sg.objects)
        summary["skipped_invalid_pose"] += [f"{scan}/{s}" for s in skipped]
        summary["storage_bytes"][scan] = sg.storage_bytes(out / scan / "map")
        entries.append({"name": scan, "rescan_of": ref, "sequences": names})
        I.say(log, f"{scan}: {len(sg.objects)} objects, {len(names)} sequences"
                   + (f", rescan of {ref}" if ref else ""))
    I.update_index(out, entries, {"importer": "sg2loc.io.datasets.scan3r", "version": I.IMPORTER_VERSION,
                                  "source": str(src), "odometry": "simulated", "seed": seed,
                                  "patch_grid_hint": [16, 9]})
    return summary
