"""LearnedEncoder: a PatchEncoder trained per map from the map alone, and its cache.

The encoder reads only ``frame.rgb`` and ``frame.depth`` (never labels, poses or odometry).
Per patch the network gives probabilities over the map's objects and "none"; the embedding is
the probability-weighted map object embedding (or the top object's, ``embedding_mode="top"``),
so the paper's semantic score (cosine, top-1 rule) is used unchanged. Patches whose most
probable class is "none", or whose top object probability is below ``min_confidence``, are
invalid.

Cache: ``<cache_dir>/<map name>-<key>.npz`` with float16 weights and a JSON record; the key
hashes the map's content (meshes, colours, ids, embeddings, bounds), the patch grid, the
training camera, the config and the recipe's code version (recipe.py), so any change retrains.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from sg2loc.io.atomic import atomic_path
from sg2loc.core.encoders import PatchEmbeddings
from sg2loc.core.geometry import Intrinsics
from sg2loc.core.scene import SceneGraph, _savez_deterministic
from .config import LearnedEncoderConfig
from .model import PatchNet
from .recipe import recipe_id
from .train import build_net, patch_accuracy, prepare_input, torch_threads, train_net
from .views import make_views, resize_depth, resize_rgb, training_camera

#: Bump when the network, preprocessing or file layout changes: old cache files are ignored.
FORMAT_VERSION = 1

#: progress(stage, done, total): stage "render" (views rendered) or "train" (steps done); an
#: ensemble's member i of K reports "render i/K" and "train i/K" (member_progress).
Progress = Callable[[str, int, int], None]


def member_progress(progress: Progress | None, i: int, k: int) -> Progress | None:
    """``progress`` for member ``i`` (0-based) of an ensemble of ``k``: stages get " i+1/k"."""
    if progress is None or k == 1:
        return progress
    return lambda stage, done, total: progress(f"{stage} {i + 1}/{k}", done, total)


def members_with_progress(cfg: LearnedEncoderConfig, progress: Progress | None) -> list[tuple]:
    """[(member config, its progress)] for each network of ``cfg``'s ensemble: what every
    lookup (train, cache, shipped) builds one by one before ``LearnedEncoder.ensemble_of``."""
    ms = cfg.members()
    return [(m, member_progress(progress, i, len(ms))) for i, m in enumerate(ms)]


def default_cache_dir() -> Path:
    """$SG2LOC_CACHE_DIR/learned_encoders, else ~/.cache/sg2loc/learned_encoders."""
    root = os.environ.get("SG2LOC_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "sg2loc") / "learned_encoders"


def map_content_hash(scene: SceneGraph) -> str:
    """sha256 over everything of the map the encoder learns from (hex)."""
    h = hashlib.sha256()
    h.update(json.dumps([scene.floor_z, list(map(float, scene.bounds_min)), list(map(float, scene.bounds_max))]).encode())
    for o in scene.objects:
        h.update(f"{o.instance_id}|{o.label}|".encode())
        for a in (o.vertices.astype(np.float32), o.faces.astype(np.int32), o.colors.astype(np.uint8),
                  o.embedding.astype(np.float32)):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def cache_key(scene: SceneGraph, grid: tuple[int, int], cfg: LearnedEncoderConfig, camera: Intrinsics) -> str:
    rec = {"v": FORMAT_VERSION, "map": map_content_hash(scene), "grid": list(grid), "config": cfg.weights_dict(),
           "camera": camera.to_dict()}
    recipe = recipe_id()
    if recipe != "1":  # version 1's keys are as before the recipe was part of them (shipped files)
        rec["recipe"] = recipe
    return hashlib.sha256(json.dumps(rec, sort_keys=True).encode()).hexdigest()[:20]


def cache_path(cache_dir: Path, scene: SceneGraph, key: str) -> Path:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", scene.name)[:60] or "map"
    return Path(cache_dir) / f"{safe}-{key}.npz"


def _check_grid(grid) -> tuple[int, int]:
    try:
        g = tuple(int(v) for v in grid)
    except (TypeError, ValueError):
        g = ()
    if len(g) != 2 or min(g) < 1 or max(g) > 512:
        raise ValueError(f"patch grid must be (cols, rows) with 1 <= each <= 512, got {grid!r}")
    return g


@dataclass(frozen=True, eq=False)
class TrainReport:
    """What training (or loading) did: timings and held-out render accuracy."""

    loaded: bool  #: True when the weights came from the cache
    seconds: float  #: wall time of load_or_train
    render_seconds: float
    train_seconds: float
    held_out_accuracy: float  #: top-1 over objects on held-out renders (as trained; nan if none)
    path: Path | None  #: the cache file (None when not cached)


class LearnedEncoder:
    """A trained per-map patch encoder (see module docstring). ``camera``: the pinhole the
    training views were rendered with, at network input size."""

    def __init__(self, scene: SceneGraph, grid: tuple[int, int], net: PatchNet, cfg: LearnedEncoderConfig,
                 camera: Intrinsics, report: TrainReport | None = None):
        self.scene = scene
        self.grid = tuple(grid)
        self.nets = [net.eval()]  #: the networks whose softmax is averaged (ensemble_of: several)
        self.net_configs = [cfg]  #: each network's own (training) config: its input (depth or not)
        self.member_reports: list[TrainReport] = []  #: an ensemble's members' reports (ensemble_of)
        self.config = cfg
        self.camera = camera
        self.input_size = (camera.width, camera.height)
        self.report = report
        self.n_objects = len(scene.objects)
        E = scene.embeddings
        self._emb = (E / np.maximum(np.linalg.norm(E, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        self._gram = self._emb @ self._emb.T  #: (O, O) cosines between map objects

    @property
    def net(self) -> PatchNet:
        """The first (for one network: the only) network."""
        return self.nets[0]

    # ---- encoding ------------------------------------------------------------------------
    def _input(self, frame, key: str, cfg: LearnedEncoderConfig | None = None) -> np.ndarray:
        """The network input of ``frame`` for a network trained with ``cfg`` (default: this
        encoder's config): (C, H, W) float32."""
        cfg = cfg or self.config
        rgb = getattr(frame, "rgb", None)
        if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            desc = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
            raise ValueError(f"{key}: the learned encoder needs an (H, W, 3) uint8 RGB image, got {desc}")
        H, W = rgb.shape[:2]
        cw, ch = self.input_size
        if abs((W / H) / (cw / ch) - 1.0) > 0.08:
            raise ValueError(f"{key}: image aspect {W}x{H} differs from the encoder's training camera "
                             f"({cw}x{ch}); retrain with this camera")
        depth = None
        if cfg.use_depth and getattr(frame, "depth", None) is not None:
            d = np.asarray(frame.depth)
            if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
                raise ValueError(f"{key}: depth must be an (h, w) float array in metres, got {d.dtype} {d.shape}")
            depth = resize_depth(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0), self.input_size)
        return prepare_input(resize_rgb(rgb, self.input_size), depth, cfg)

    def probabilities(self, frame, key: str = "frame") -> np.ndarray:
        """(P, O + 1) float32 softmax over the map's objects and "none" (last), row-major."""
        inputs: dict = {}  # members whose configs differ only in the seed share one input
        with torch_threads(self.config.encode_threads), torch.no_grad():
            p = None
            for net, cfg in zip(self.nets, self.net_configs):
                kind = replace(cfg, seed=0)
                if kind not in inputs:
                    inputs[kind] = torch.from_numpy(self._input(frame, key, cfg))[None]
                q = torch.softmax(net(inputs[kind])[0], 0)
                p = q if p is None else p + q
            p = p / len(self.nets)  # exact for one network (x / 1)
        p = p.reshape(p.shape[0], -1).T
        return np.ascontiguousarray(p.numpy(), dtype=np.float32)

    @classmethod
    def ensemble_of(cls, members: list["LearnedEncoder"], config: LearnedEncoderConfig,
                    seconds: float = 0.0) -> "LearnedEncoder":
        """One encoder averaging the softmax outputs of ``members`` (``config.ensemble`` of
        them, all for one map, grid and training camera). Its report: loaded if every member
        was, the members' render and train seconds summed, their mean held-out accuracy, the
        first member's file (``member_reports`` has each)."""
        first = members[0]
        for m in members[1:]:
            if m.scene is not first.scene and map_content_hash(m.scene) != map_content_hash(first.scene):
                raise ValueError("ensemble members were trained for different maps")
            if m.grid != first.grid or m.input_size != first.input_size:
                raise ValueError("ensemble members have different patch grids or input sizes")
        enc = cls(first.scene, first.grid, first.net, config, first.camera)
        enc.nets = [m.net for m in members]
        enc.net_configs = [m.config for m in members]
        reps = [m.report for m in members]
        enc.member_reports = reps
        if all(r is not None for r in reps):
            enc.report = TrainReport(all(r.loaded for r in reps), seconds or sum(r.seconds for r in reps),
                                     sum(r.render_seconds for r in reps), sum(r.train_seconds for r in reps),
                                     float(np.mean([r.held_out_accuracy for r in reps])), reps[0].path)
        return enc

    def encode(self, frame, key: str) -> PatchEmbeddings:
        prob = self.probabilities(frame, key)
        O = self.n_objects
        po = prob[:, :O]
        top = po.argmax(1).astype(np.int32)
        conf = po[np.arange(len(top)), top]
        valid = (prob.argmax(1) < O) & (conf >= self.config.min_confidence)
        e = np.zeros((len(top), self._emb.shape[1]), np.float32)
        v = np.flatnonzero(valid)
        if self.config.embedding_mode == "top":
            e[v] = self._emb[top[v]]
        elif len(v):
            # The mix m = p E has |m|^2 = p G p^T and cosines m E^T / |m| = p G / |m| with the
            # Gram matrix G = E E^T, so the check below needs no (P, D) x (D, O) product.
            pv = po[v]
            pg = pv @ self._gram
            norm = np.sqrt(np.maximum((pg * pv).sum(1), 1e-24))
            e[v] = (pv @ self._emb) / norm[:, None]
            # Correlated map embeddings could move the mix's nearest object off the top one:
            # those patches take the top object's embedding, so top-1 is what the net says.
            off = pg.argmax(1) != top[v]
            e[v[off]] = self._emb[top[v[off]]]
        return PatchEmbeddings(embeddings=e, valid=valid, grid=self.grid,
                               pred_index=np.where(valid, top, -1).astype(np.int32),
                               confidence=conf.astype(np.float32))

    # ---- storage -------------------------------------------------------------------------
    def save(self, path: Path, key: str) -> None:
        if len(self.nets) > 1:
            raise ValueError("an ensemble is stored as its members' files (one per seed), not as one file")
        sd = self.net.state_dict()
        arrays = {f"w/{k}": (v.numpy().astype(np.float16) if v.is_floating_point() else v.numpy())
                  for k, v in sd.items()}
        meta = {"format": "sg2loc-learned-encoder", "version": FORMAT_VERSION, "key": key,
                "map": self.scene.name, "map_hash": map_content_hash(self.scene), "grid": list(self.grid),
                "n_objects": self.n_objects, "config": self.config.stable_dict(), "camera": self.camera.to_dict(),
                "held_out_accuracy": None if self.report is None else self.report.held_out_accuracy}
        if recipe_id() != "1":  # version 1's records are as before (the shipped files, byte for byte)
            meta["recipe"] = recipe_id()
        arrays["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8)
        with atomic_path(path) as tmp:
            _savez_deterministic(Path(tmp), **arrays)

    @classmethod
    def load(cls, path: Path, scene: SceneGraph, config: LearnedEncoderConfig | None = None) -> "LearnedEncoder":
        """Read a cache file for ``scene``; a file for another map or version is a one-line error.
        ``config``: its output fields (``OUTPUT_FIELDS``) replace the stored ones."""
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                weights = {k[2:]: z[k] for k in z.files if k.startswith("w/")}
        except Exception as exc:  # noqa: BLE001 - truncated, not an npz, no meta, bad JSON
            raise ValueError(f"{path}: not a learned encoder file ({type(exc).__name__})") from None
        if meta.get("format") != "sg2loc-learned-encoder" or meta.get("version") != FORMAT_VERSION:
            raise ValueError(f"{path}: not a learned encoder file of version {FORMAT_VERSION}")
        if meta.get("map_hash") != map_content_hash(scene):
            raise ValueError(f"{path}: trained for another map (or the map {scene.name!r} changed)")
        cfg = LearnedEncoderConfig.from_record(meta["config"])
        if config is not None:
            cfg = cfg.with_output_of(config)
        camera = Intrinsics.from_dict(meta["camera"])
        grid = tuple(meta["grid"])
        net = build_net(len(scene.objects), grid, (camera.width, camera.height), cfg)
        sd = {k: torch.from_numpy(np.asarray(v, np.float32 if v.dtype == np.float16 else v.dtype))
              for k, v in weights.items()}
        net.load_state_dict(sd)
        acc = meta.get("held_out_accuracy")
        report = TrainReport(True, 0.0, 0.0, 0.0, float("nan") if acc is None else float(acc), Path(path))
        return cls(scene, grid, net, cfg, camera, report)


class EncoderByScene:
    """One PatchEncoder for a benchmark over several maps: frames are dispatched by their
    key's query scene ("scene/seq/frame", as evaluate.make_window names them) to that
    scene's encoder (the one trained on the map its queries are localised against)."""

    def __init__(self, encoders: dict):
        self.encoders = dict(encoders)
        grids = {tuple(e.grid) for e in self.encoders.values()}
        if len(grids) > 1:
            raise ValueError(f"encoders have different patch grids {sorted(grids)}")
        self.grid = grids.pop() if grids else None

    def encode(self, frame, key: str) -> PatchEmbeddings:
        scene = key.split("/", 1)[0]
        if scene not in self.encoders:
            raise KeyError(f"{key}: no learned encoder for query scene {scene!r} "
                           f"(have {', '.join(self.encoders) or 'none'})")
        return self.encoders[scene].encode(frame, key)


def _round_to_half(net: PatchNet) -> None:
    """Weights as the cache stores them (float16), so a fresh and a loaded encoder agree."""
    with torch.no_grad():
        for v in net.state_dict().values():
            if v.is_floating_point():
                v.copy_(v.half().float())


def train_encoder(scene: SceneGraph, grid: tuple[int, int], cfg: LearnedEncoderConfig | None = None,
                  camera: Intrinsics | None = None, progress: Progress | None = None) -> LearnedEncoder:
    """Render training views of ``scene`` and train an encoder (no cache)."""
    cfg = (cfg or LearnedEncoderConfig()).validate()
    if cfg.ensemble > 1:
        t0 = time.perf_counter()
        members = [train_encoder(scene, grid, m, camera, mp) for m, mp in members_with_progress(cfg, progress)]
        return LearnedEncoder.ensemble_of(members, cfg, time.perf_counter() - t0)
    grid = _check_grid(grid)
    if not scene.objects:
        raise ValueError(f"scene {scene.name!r} has no objects to learn")
    t0 = time.perf_counter()
    intr = training_camera(grid, cfg, camera)
    rng = np.random.default_rng([cfg.seed, 1])
    with torch_threads(cfg.threads):
        views = make_views(scene, cfg.n_views + cfg.n_holdout, intr, grid, cfg, rng, progress)
        t1 = time.perf_counter()
        train, held = views.subset(np.arange(cfg.n_views)), views.subset(np.arange(cfg.n_views, len(views)))
        net, stats = train_net(train, held, len(scene.objects), grid, cfg, progress)
        _round_to_half(net)
        acc = patch_accuracy(net, held, len(scene.objects), cfg, grid)
    report = TrainReport(loaded=False, seconds=time.perf_counter() - t0, render_seconds=t1 - t0,
                         train_seconds=stats["train_seconds"], held_out_accuracy=acc, path=None)
    return LearnedEncoder(scene, grid, net, cfg, intr, report)
