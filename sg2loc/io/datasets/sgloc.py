"""SceneGraphLoc (VLSG) precomputed files, read as the SG2Loc reference reads them, feeding
:class:`sg2loc.core.encoders.PrecomputedEncoder` (docs/datasets.md).

| file (under the ``files/`` folder) | content |
|---|---|
| 3RScan ``Features2D/DinoV2_16_9_scan/<scan>.pkl`` | ``{"000123": (144, D) or (16, 9, D)}``, token order row-major over the image **turned 90° clockwise** (16 rows x 9 cols) |
| ScanNet ``features_2D/dinov2_24_32_s24/<scan>/<i>.npy`` | ``(768, D)``, row-major 24 x 32, natural orientation |
| 3RScan ``patch_anno/patch_anno_16_9/<scan>.pkl`` | ``{"000123": int32 (9, 16)}``, **landscape** (image) layout, 0 = none |
| ScanNet ``gt_patch_anno/patch_anno_24_32_s24/<scan>.pkl`` | ``{"0": uint64 (24, 32)}`` |
| ``Features3D/obj_dinov2_top10_l3/<scan>.pkl`` | ``{"obj_visual_emb": {id: {frame: (D,)}}, "obj_image_votes_topK": {id: [frame, ...]}}`` (numpy-int keys) |

Every array is converted to *image layout* (row-major over (cols, rows), row 0 = top of the
stored image) exactly once, by :func:`sg2loc.core.encoders.to_image_layout`, so features,
annotations and similarities can never be indexed in different orders (docs/reference.md, B1).

Object embeddings. SG2Loc compares patch embeddings with SceneGraphLoc *object encoder*
outputs (400-D, trained jointly with the patch head); the checkpoints cannot be used here.
Two stand-ins live in the feature space of the stored patches:

- ``patch-mean`` (:func:`object_embeddings_from_patches`): the mean patch feature over the
  patches annotated with the object (same space as the query patches; recommended);
- ``features3d`` (:func:`object_embeddings_from_features3d`): the mean of the object's
  Features3D CLS vectors over its top-k frames (a different DINOv2 facet than the patch
  value features: only comparable after SceneGraphLoc's projection heads).

Native storage: ``<scene>/sequences/<seq>/features.npz`` with ``frame_ids`` (N,) str,
``features`` (N, P, D) float32 **already in image layout**, ``grid`` (cols, rows) and
``layout`` = "image" (:func:`write_native_features`, :func:`native_encoder`).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from sg2loc.core.encoders import PrecomputedEncoder, to_image_layout
from .importers import DatasetError, native_frame_id

#: dataset -> (patch grid (cols, rows) of the *landscape* image, stored feature layout,
#:            2-D feature file shape, annotation shape (rows, cols))
LAYOUTS = {
    "3rscan": {"grid": (16, 9), "layout": "rot90cw", "feature_shape": (16, 9), "anno_shape": (9, 16)},
    "scannet": {"grid": (32, 24), "layout": "image", "feature_shape": (24, 32), "anno_shape": (24, 32)},
}

PATHS = {
    "3rscan": {"features": "Features2D/DinoV2_16_9_scan/{scan}.pkl",
               "anno": "patch_anno/patch_anno_16_9/{scan}.pkl",
               "features3d": "Features3D/obj_dinov2_top10_l3/{scan}.pkl"},
    "scannet": {"features": "features_2D/dinov2_24_32_s24/{scan}",
                "anno": "gt_patch_anno/patch_anno_24_32_s24/{scan}.pkl",
                "features3d": "Features3D/obj_dinov2_top10_l3/{scan}.pkl"},
}


def _check(dataset: str) -> dict:
    if dataset not in LAYOUTS:
        raise DatasetError(f"unknown dataset {dataset!r} (3rscan or scannet)")
    return LAYOUTS[dataset]


def _load_pickle(path: Path):
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except (pickle.UnpicklingError, EOFError, ModuleNotFoundError, AttributeError) as e:
        # ModuleNotFoundError "numpy._core": written with numpy >= 2, read with numpy < 2
        raise DatasetError(f"{path}: unreadable pickle ({e})") from None


def _flat_features(a: np.ndarray, dataset: str, where: str) -> np.ndarray:
    """(P, D) in the *stored* layout from (P, D) or the 2-D (r, c, D) form."""
    L = _check(dataset)
    a = np.asarray(a, np.float32)
    r, c = L["feature_shape"]
    if a.ndim == 3:
        if a.shape[:2] != (r, c):
            raise DatasetError(f"{where}: feature grid {a.shape[:2]}, expected {(r, c)}")
        a = a.reshape(r * c, -1)
    if a.ndim != 2 or a.shape[0] != r * c:
        raise DatasetError(f"{where}: features of shape {a.shape}, expected ({r * c}, D)")
    return a


def load_patch_features(files_dir: str | Path, scan: str, dataset: str) -> dict[str, np.ndarray]:
    """Stored patch features of one scan: {source frame id: (P, D) float32, stored layout}."""
    files_dir = Path(files_dir)
    p = files_dir / PATHS[dataset]["features"].format(scan=scan)
    if dataset == "3rscan":
        d = _load_pickle(p)
        if not isinstance(d, dict):
            raise DatasetError(f"{p}: expected a dict frame -> features")
        return {str(k): _flat_features(v, dataset, f"{p}[{k}]") for k, v in d.items()}
    if not p.is_dir():
        raise DatasetError(f"{p}: no such folder")
    out = {}
    for f in sorted(p.glob("*.npy"), key=lambda q: int(q.stem) if q.stem.isdigit() else q.stem):
        out[f.stem] = _flat_features(np.load(f), dataset, str(f))
    return out


def to_image(features: np.ndarray, dataset: str) -> np.ndarray:
    """Stored (P, D) -> image layout (P, D) (the one place the 3RScan rotation is undone)."""
    L = _check(dataset)
    return to_image_layout(features, L["grid"], L["layout"])


def load_patch_anno(files_dir: str | Path, scan: str, dataset: str) -> dict[str, np.ndarray]:
    """Patch annotations {source frame id: (rows, cols) int64}, image (landscape) layout."""
    L = _check(dataset)
    p = Path(files_dir) / PATHS[dataset]["anno"].format(scan=scan)
    d = _load_pickle(p)
    out = {}
    for k, v in d.items():
        a = np.asarray(v)
        if a.shape == L["anno_shape"][::-1] and dataset == "3rscan":
            raise DatasetError(f"{p}[{k}]: annotation is {a.shape}; 3RScan annotations are stored "
                               f"landscape {L['anno_shape']} (was it rotated already?)")
        if a.shape != L["anno_shape"]:
            raise DatasetError(f"{p}[{k}]: annotation shape {a.shape}, expected {L['anno_shape']}")
        out[str(k)] = a.astype(np.int64)
    return out


def annotated_fraction(anno: np.ndarray) -> float:
    """Share of patches with an object (the reference keeps ScanNet frames with > 0.7)."""
    return float((np.asarray(anno) != 0).mean())


def load_features3d(files_dir: str | Path, scan: str, dataset: str = "3rscan") -> tuple[dict, dict]:
    """Features3D: ({object id: {frame: (D,) float32}}, {object id: [frames, top-k first]}),
    with Python int keys (the pickles use np.int32 / np.uint64)."""
    p = Path(files_dir) / PATHS[dataset]["features3d"].format(scan=scan)
    d = _load_pickle(p)
    try:
        emb = {int(k): {str(f): np.asarray(v, np.float32).ravel() for f, v in fr.items()}
               for k, fr in d["obj_visual_emb"].items()}
        votes = {int(k): [str(f) for f in v] for k, v in d.get("obj_image_votes_topK", {}).items()}
    except (KeyError, AttributeError, TypeError) as e:
        raise DatasetError(f"{p}: not a Features3D pickle ({e})") from None
    return emb, votes


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return (v / n).astype(np.float32) if n > 0 else v.astype(np.float32)


def object_embeddings_from_features3d(emb: dict, votes: dict, object_ids, dim: int | None = None) -> dict[int, np.ndarray]:
    """Per object: the unit mean of its visual embeddings over its top-k frames; objects the
    file lacks get a zero vector (as the reference)."""
    D = dim or next((len(v) for fr in emb.values() for v in fr.values()), 1536)
    out = {}
    for i in object_ids:
        fr = emb.get(int(i), {})
        keys = [f for f in votes.get(int(i), list(fr)) if f in fr] or list(fr)
        out[int(i)] = _unit(np.mean([fr[f] for f in keys], axis=0)) if keys else np.zeros(D, np.float32)
    return out


def object_embeddings_from_patches(features: dict, annos: dict, dataset: str, object_ids,
                                   min_patches: int = 1) -> dict[int, np.ndarray]:
    """Per object: the unit mean of the (image-layout) patch features annotated with it, over
    all frames that have both features and an annotation (zero vector if never seen)."""
    acc: dict[int, np.ndarray] = {}
    cnt: dict[int, int] = {}
    D = None
    for f, feat in features.items():
        if f not in annos:
            continue
        img = to_image(feat, dataset)
        D = img.shape[1]
        a = annos[f].ravel()
        for i in np.unique(a[a > 0]):
            m = a == i
            acc[int(i)] = acc.get(int(i), 0) + img[m].sum(0)
            cnt[int(i)] = cnt.get(int(i), 0) + int(m.sum())
    D = D or 1536
    return {int(i): (_unit(acc[int(i)]) if cnt.get(int(i), 0) >= min_patches else np.zeros(D, np.float32))
            for i in object_ids}


# ------------------------------------------------------------------------------------------
# Native storage and the encoder


def write_native_features(seq_dir: str | Path, features: dict[str, np.ndarray], dataset: str) -> Path:
    """``features.npz`` for one native sequence from {native frame id: stored-layout (P, D)}."""
    L = _check(dataset)
    ids = sorted(features)
    arr = np.stack([to_image(features[i], dataset) for i in ids]).astype(np.float32)
    path = Path(seq_dir) / "features.npz"
    np.savez(path, frame_ids=np.array(ids, dtype="<U16"), features=arr,
             grid=np.array(L["grid"], np.int32), layout=np.array("image"), dataset=np.array(dataset))
    return path


def read_native_features(seq_dir: str | Path) -> tuple[dict[str, np.ndarray], tuple[int, int]]:
    path = Path(seq_dir) / "features.npz"
    if not path.is_file():
        raise DatasetError(f"{path}: no stored features for this sequence")
    with np.load(path) as z:
        if str(z["layout"]) != "image":
            raise DatasetError(f"{path}: layout {z['layout']} (native features are stored in image layout)")
        feats = dict(zip([str(s) for s in z["frame_ids"]], z["features"]))
        grid = tuple(int(x) for x in z["grid"])
    return feats, grid


def native_encoder(root: str | Path, scenes: list[str] | None = None) -> PrecomputedEncoder:
    """A PrecomputedEncoder over every ``features.npz`` of a native dataset, keyed like the
    localizer's windows: ``"<scene>/<seq>/<frame_id>"``."""
    root = Path(root)
    feats, grid = {}, None
    for d in sorted(root.glob("*/sequences/*/features.npz")):
        seq_dir = d.parent
        scene = seq_dir.parent.parent.name
        if scenes and scene not in scenes:
            continue
        f, g = read_native_features(seq_dir)
        if grid is not None and g != grid:
            raise DatasetError(f"{d}: patch grid {g} differs from {grid}")
        grid = g
        feats.update({f"{scene}/{seq_dir.name}/{k}": v for k, v in f.items()})
    if grid is None:
        raise DatasetError(f"{root}: no features.npz in any sequence")
    return PrecomputedEncoder(feats, grid, layout="image")


def encoder_from_files(files_dir: str | Path, scan: str, dataset: str, scene: str, seq: str,
                       frame_map: dict[str, str] | None = None) -> PrecomputedEncoder:
    """A PrecomputedEncoder straight from the SceneGraphLoc files (no import), keyed
    ``"<scene>/<seq>/<native frame id>"``; ``frame_map`` maps source -> native frame ids
    (default: the zero-padded frame number)."""
    L = _check(dataset)
    feats = load_patch_features(files_dir, scan, dataset)
    keyed = {f"{scene}/{seq}/{(frame_map or {}).get(k, native_frame_id(k))}": v for k, v in feats.items()}
    return PrecomputedEncoder(keyed, L["grid"], layout=L["layout"])
