"""The native scene/sequence layout (docs/scene-format.md) and its reader.

```
<root>/index.json
<root>/<scene>/map/                      SceneGraph.save
<root>/<scene>/sequences/<seq>/
    intrinsics.json   {"rgb": Intrinsics, "depth": Intrinsics, "depth_scale": 1000.0}
    poses_gt.txt      "<frame_id> m00 ... m33"  world_from_cam (scene frame), row-major
    odometry.txt      "<frame_id> m00 ... m33"  odom_from_cam, drifting but gravity-aligned
    rgb/<id>.jpg  depth/<id>.png (uint16, Z-depth / depth_scale m, 0 = invalid)
    labels/<id>.png   GT instance ids at RGB resolution, 0 = no map object (encoder sim / eval only)
```
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import cv2
import numpy as np

from sg2loc.core.geometry import Intrinsics
from sg2loc.core.scene import SceneFormatError, SceneGraph


@dataclass(frozen=True, eq=False)
class Frame:
    """One query frame. Ground truth fields are for evaluation and the simulated encoder."""

    frame_id: str
    rgb: np.ndarray  #: (H, W, 3) uint8, RGB order
    depth: np.ndarray | None  #: (h, w) float32 metres Z-depth, 0 = invalid
    labels: np.ndarray | None  #: (H, W) int32 GT instance ids, 0 = none
    world_from_cam_gt: np.ndarray | None  #: (4, 4) float64
    odom_from_cam: np.ndarray  #: (4, 4) float64 (its tilt is the gravity estimate)


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file; a missing or unreadable file is a one-line error."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if Path(path).is_file() else None  # no OpenCV warning line
    if bgr is None:
        raise SceneFormatError(f"{path}: missing or unreadable image")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def read_uint16(path: Path, what: str = "depth") -> np.ndarray:
    """A 16-bit PNG (depth in mm, or labels) as stored; anything else is a one-line error."""
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if Path(path).is_file() else None
    if a is None:
        raise SceneFormatError(f"{path}: missing or unreadable {what} image")
    if what == "depth" and a.dtype != np.uint16:
        raise SceneFormatError(f"{path}: depth must be 16-bit (mm), got {a.dtype}")
    if a.ndim != 2:
        raise SceneFormatError(f"{path}: {what} image must have one channel, got shape {a.shape}")
    return a


POSE_TOLERANCE = 1e-3  #: max |R^T R - I| of a stored rotation (files keep 6 decimals)


def check_pose(T: np.ndarray, where: str) -> None:
    """A rigid 4x4 transform or a one-line SceneFormatError: finite, rotation orthonormal with
    det +1 (within POSE_TOLERANCE), last row (0, 0, 0, 1)."""
    if not np.all(np.isfinite(T)):
        raise SceneFormatError(f"{where}: pose has NaN or infinite entries")
    if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-6:
        raise SceneFormatError(f"{where}: pose's last row must be 0 0 0 1, got {' '.join(f'{x:g}' for x in T[3])}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > POSE_TOLERANCE or np.linalg.det(R) < 0:
        raise SceneFormatError(f"{where}: pose rotation is not orthonormal with det +1 "
                               f"(|R^T R - I| = {err:.3g}, det = {np.linalg.det(R):.3g})")


def read_pose_file(path: Path) -> tuple[list[str], np.ndarray]:
    """Lines of "<id> 16 floats" -> (ids, (N, 4, 4) float64); every pose rigid (check_pose),
    ids unique. A missing, unreadable or malformed file is a one-line SceneFormatError."""
    ids, mats = [], []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFormatError(f"{path}: missing or unreadable pose file ({type(e).__name__})") from None
    seen: set[str] = set()
    for n, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 17:
            raise SceneFormatError(f"{path}:{n}: expected an id and 16 numbers, got {len(parts)} fields")
        try:
            T = np.array([float(x) for x in parts[1:]]).reshape(4, 4)
        except ValueError:
            raise SceneFormatError(f"{path}:{n}: not a number in pose line") from None
        check_pose(T, f"{path}:{n}")
        if parts[0] in seen:
            raise SceneFormatError(f"{path}:{n}: frame id {parts[0]!r} appears twice")
        seen.add(parts[0])
        mats.append(T)
        ids.append(parts[0])
    return ids, np.asarray(mats).reshape(-1, 4, 4)


def write_pose_file(path: Path, ids: list[str], poses: np.ndarray) -> None:
    with open(path, "w") as f:
        for i, T in zip(ids, poses):
            f.write(i + " " + " ".join(f"{x:.6f}" for x in np.asarray(T).ravel()) + "\n")


class Sequence:
    """A query sequence on disk; frames are read lazily (and cached)."""

    def __init__(self, folder: str | Path, scene: str):
        self.folder = Path(folder)
        self.scene = scene
        self.name = self.folder.name
        intr_path = self.folder / "intrinsics.json"
        if not intr_path.is_file():
            raise SceneFormatError(f"{self.folder}: not a sequence folder (intrinsics.json missing)")
        try:
            d = json.loads(intr_path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise SceneFormatError(f"{intr_path}: not readable JSON ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
        if not isinstance(d, dict) or "rgb" not in d:
            raise SceneFormatError(f"{intr_path}: expected {{\"rgb\": intrinsics, \"depth\"?: ..., \"depth_scale\"?: ...}}")
        try:
            self.intrinsics = Intrinsics.from_dict(d["rgb"])
            self.depth_intrinsics = Intrinsics.from_dict(d["depth"]) if d.get("depth") else None
        except ValueError as e:
            raise SceneFormatError(f"{intr_path}: {e}") from None
        scale = d.get("depth_scale", 1000.0)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
            raise SceneFormatError(f"{intr_path}: depth_scale must be a number > 0, got {scale!r}")
        self.depth_scale = float(scale)
        self.frame_ids, self.odometry = read_pose_file(self.folder / "odometry.txt")
        if not self.frame_ids:
            raise SceneFormatError(f"{self.folder / 'odometry.txt'}: the sequence has no frames")
        gt = self.folder / "poses_gt.txt"
        self.gt_poses = None
        if gt.is_file():
            gids, poses = read_pose_file(gt)
            if gids != self.frame_ids:
                raise SceneFormatError(f"{self.folder}: poses_gt.txt and odometry.txt list different frames")
            self.gt_poses = poses
        self._cached_frame = lru_cache(maxsize=64)(self._read_frame)

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __repr__(self) -> str:
        return f"Sequence({self.scene}/{self.name}, {len(self)} frames)"

    def frame(self, k: int) -> Frame:
        """Frame k (cached per sequence, so a closed sequence frees its frames)."""
        return self._cached_frame(k)

    def _read_frame(self, k: int) -> Frame:
        if not 0 <= k < len(self):
            raise IndexError(f"{self.scene}/{self.name} has {len(self)} frames; frame {k} does not exist")
        fid = self.frame_ids[k]
        rpath = self.folder / "rgb" / f"{fid}.jpg"
        rgb = read_rgb(rpath)
        K = self.intrinsics
        if rgb.shape[:2] != (K.height, K.width):
            raise SceneFormatError(f"{rpath}: image is {rgb.shape[1]}x{rgb.shape[0]}, intrinsics.json says "
                                   f"{K.width}x{K.height}")
        depth = None
        dpath = self.folder / "depth" / f"{fid}.png"
        if dpath.is_file():
            depth = read_uint16(dpath, "depth").astype(np.float32) / self.depth_scale
            DK = self.depth_intrinsics or K
            if depth.shape != (DK.height, DK.width):
                raise SceneFormatError(f"{dpath}: depth is {depth.shape[1]}x{depth.shape[0]}, its intrinsics say "
                                       f"{DK.width}x{DK.height}")
        labels = None
        lpath = self.folder / "labels" / f"{fid}.png"
        if lpath.is_file():
            labels = read_uint16(lpath, "labels").astype(np.int32)
            if labels.shape != rgb.shape[:2]:
                raise SceneFormatError(f"{lpath}: labels are {labels.shape[1]}x{labels.shape[0]}, the RGB image is "
                                       f"{rgb.shape[1]}x{rgb.shape[0]}")
        for a in (rgb, depth, labels):
            if a is not None:
                a.setflags(write=False)
        return Frame(frame_id=fid, rgb=rgb, depth=depth, labels=labels,
                     world_from_cam_gt=None if self.gt_poses is None else self.gt_poses[k],
                     odom_from_cam=self.odometry[k])


@dataclass(frozen=True)
class SceneInfo:
    name: str
    rescan_of: str | None
    sequences: tuple[str, ...]


class SampleRoot:
    """A folder of native scenes (e.g. the shipped ``sample_scenes/``)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise SceneFormatError(f"{self.root}: no such scene folder")

    @cached_property
    def scenes(self) -> dict[str, SceneInfo]:
        out = {}
        for d in sorted(p for p in self.root.iterdir() if (p / "map" / "graph.json").is_file()):
            seqs = tuple(sorted(p.name for p in (d / "sequences").glob("*") if p.is_dir())) \
                if (d / "sequences").is_dir() else ()
            # A broken graph.json must not hide the other scenes: it is listed, and opening it
            # gives its one-line error (SceneGraph.load).
            try:
                g = json.loads((d / "map" / "graph.json").read_text())
            except (OSError, UnicodeDecodeError, ValueError):
                g = {}
            meta = g.get("meta", {}) if isinstance(g, dict) else {}
            rescan_of = meta.get("rescan_of") if isinstance(meta, dict) else None
            out[d.name] = SceneInfo(d.name, rescan_of if isinstance(rescan_of, str) else None, seqs)
        return out

    @cached_property
    def import_info(self) -> dict[str, dict]:
        """Per scene, what `sg2loc import` recorded in ``index.json`` ("importers"): source,
        labels, odometry, ``patch_grid_hint`` (the dataset's native patch grid), ...; empty for
        folders not made by an importer."""
        index = self.root / "index.json"
        if not index.is_file():
            return {}
        try:
            data = json.loads(index.read_text())
        except (OSError, ValueError) as e:
            raise SceneFormatError(f"{index}: not readable JSON ({e})") from None
        imp = data.get("importers", {}) if isinstance(data, dict) else {}
        return {k: v for k, v in imp.items() if isinstance(v, dict)} if isinstance(imp, dict) else {}

    def patch_grid_hint(self, scenes: list[str] | None = None) -> tuple[int, int] | None:
        """The patch grid (cols, rows) the importer recommends for these scenes (all must
        agree), or None when there is none."""
        hints = {tuple(int(v) for v in self.import_info[s]["patch_grid_hint"])
                 for s in (scenes or self.scenes) if "patch_grid_hint" in self.import_info.get(s, {})}
        if len(hints) > 1:
            raise SceneFormatError(f"{self.root}: scenes recommend different patch grids {sorted(hints)}; "
                                   "pick one with --set patch_grid=C,R")
        return hints.pop() if hints else None

    def _check(self, scene: str) -> SceneInfo:
        # Names are looked up among the folders found under the root, never joined to a path
        # first: "../x", "/etc" or "a/b" can only ever be an unknown scene (no path traversal).
        if not isinstance(scene, str) or scene not in self.scenes:
            known = ", ".join(self.scenes) or "none"
            raise SceneFormatError(f"unknown scene {scene!r} (available: {known})")
        return self.scenes[scene]

    @lru_cache(maxsize=16)
    def scene_graph(self, scene: str) -> SceneGraph:
        self._check(scene)
        return SceneGraph.load(self.root / scene / "map")

    @lru_cache(maxsize=64)
    def sequence(self, scene: str, seq: str) -> Sequence:
        info = self._check(scene)
        if seq not in info.sequences:
            raise SceneFormatError(f"scene {scene!r} has no sequence {seq!r} (available: {', '.join(info.sequences)})")
        return Sequence(self.root / scene / "sequences" / seq, scene)

    def map_for(self, scene: str) -> tuple[str, np.ndarray]:
        """The map a scene's queries are localised against, and map_from_query (4, 4).

        For a rescan this is the original scan (cross-temporal, as the paper evaluates);
        otherwise the scene's own map with the identity.
        """
        info = self._check(scene)
        if info.rescan_of and info.rescan_of in self.scenes:
            meta = self.scene_graph(scene).meta
            T = np.asarray(meta.get("reference_from_scan", np.eye(4)), dtype=np.float64)
            return info.rescan_of, T
        return scene, np.eye(4)


def default_root() -> Path:
    """The shipped sample scenes (``sample_scenes/`` next to the package)."""
    return Path(__file__).resolve().parents[3] / "sample_scenes"
