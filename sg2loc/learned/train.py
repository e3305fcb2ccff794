"""Input preprocessing (the same for renders and photos), augmentation and the training loop.

Render-to-photo gap (docs/learned-encoder.md): both sides are resampled to the network input,
blurred alike and gray-world normalised; renders get heavy photometric augmentation
(per-object colour shifts, random shading and texture, white balance, exposure, contrast,
saturation, gamma, blur, noise, JPEG) and depth augmentation (distance-dependent noise,
millimetre quantisation, blob and edge holes).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy.special import ndtri

from .config import LearnedEncoderConfig
from .model import PatchNet
from .views import TrainingViews, patch_labels

DEPTH_SCALE = 0.25  #: depth channel = Z (m) x this


# ------------------------------------------------------------------------------------------
# Preprocessing (renders and photos)


def in_channels(cfg: LearnedEncoderConfig) -> int:
    return 5 if cfg.use_depth else 3


def prepare_input(rgb: np.ndarray, depth: np.ndarray | None, cfg: LearnedEncoderConfig) -> np.ndarray:
    """rgb (H, W, 3) uint8 and Z-depth (H, W) float32 (0 = invalid) or None, at input size
    -> (C, H, W) float32: gray-world RGB (- 0.5), then depth x DEPTH_SCALE and its validity."""
    x = rgb.astype(np.float32) * (1.0 / 255.0)
    if cfg.input_blur > 0:
        x = cv2.GaussianBlur(x, (0, 0), cfg.input_blur)
    mean = x.reshape(-1, 3).mean(0)
    x = np.clip(x * (0.5 / np.maximum(mean, 0.02)), 0.0, 3.0) - 0.5
    chans = [x.transpose(2, 0, 1)]
    if cfg.use_depth:
        d = np.zeros(rgb.shape[:2], np.float32) if depth is None else np.asarray(depth, np.float32)
        valid = d > 1e-3
        dc = relative_depth(d, valid) if cfg.depth_input == "relative" else np.where(valid, d, 0.0) * DEPTH_SCALE
        chans += [dc[None], valid[None].astype(np.float32)]
    return np.ascontiguousarray(np.concatenate(chans, 0), dtype=np.float32)


def relative_depth(d: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W) Z-depth and its validity -> (H, W) float32: 2 (log d - log of the valid depths'
    Gaussian mean around it, sigma a quarter of the width), clipped to +-1, 0 where invalid.
    Scale-free and local: a cabinet in front of a wall reads the same from any distance."""
    logd = np.where(valid, np.log(np.maximum(d, 1e-3)), 0.0).astype(np.float32)
    w = valid.astype(np.float32)
    sig = 0.25 * d.shape[1]
    num = cv2.GaussianBlur(logd, (0, 0), sig, borderType=cv2.BORDER_REFLECT)
    den = cv2.GaussianBlur(w, (0, 0), sig, borderType=cv2.BORDER_REFLECT)
    rel = np.clip(2.0 * (logd - num / np.maximum(den, 1e-3)), -1.0, 1.0)
    return np.where(valid & (den > 1e-3), rel, 0.0).astype(np.float32)


# ------------------------------------------------------------------------------------------
# Augmentation


def _lowfreq(rng: np.random.Generator, n: int, shape: tuple[int, int], cells: tuple[int, int]) -> np.ndarray:
    """(n, H, W) float32 smooth random fields (unit-variance cells, bicubic)."""
    g = rng.normal(size=(cells[1], cells[0], n)).astype(np.float32)
    out = cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.moveaxis(out.reshape(shape[0], shape[1], n), 2, 0)


def _u(rng: np.random.Generator, lo: float, hi: float, n: int, *tail: int) -> np.ndarray:
    return rng.uniform(lo, hi, (n, *tail)).astype(np.float32)


def augment_rgb(rgb: np.ndarray, ids: np.ndarray, normals: np.ndarray, n_objects: int,
                rng: np.random.Generator, p: float) -> np.ndarray:
    """Renders (B, H, W, 3) uint8 -> photo-like (B, H, W, 3) uint8 (strength p in [0, 1]).

    Vectorised over the batch (per-view parameters broadcast); blur and JPEG per view."""
    if p <= 0:
        return rgb
    B, H, W = rgb.shape[:3]
    x = rgb.astype(np.float32) * (1.0 / 255.0)
    miss = ids < 0
    if miss.any():  # holes in the mesh: something unknown is there in a photo
        fill = _u(rng, 0.1, 0.9, B, 1, 1, 3) + 0.1 * _lowfreq(rng, B, (H, W), (16, 12))[..., None]
        x = np.where(miss[..., None], fill, x)
    gains = (1.0 + 0.12 * p * rng.normal(size=(B, n_objects + 1, 3))).astype(np.float32)
    x *= gains[np.arange(B)[:, None, None], np.where(miss, n_objects, ids)]
    # Random directional shading of the (unshaded) vertex colours, on 70 % of the views.
    light = rng.normal(size=(B, 3)).astype(np.float32)
    light /= np.linalg.norm(light, axis=1, keepdims=True) * 127.0
    a = _u(rng, 0, 0.5 * p, B) * (rng.random(B) < 0.7)
    lam = np.abs(np.einsum("bhwc,bc->bhw", normals.astype(np.float32), light))
    x *= (1.0 - a[:, None, None] + a[:, None, None] * lam)[..., None]
    tex = _lowfreq(rng, B, (H, W), (int(rng.integers(3, 12)), int(rng.integers(3, 9))))
    x *= np.exp(_u(rng, 0, 0.15 * p, B, 1, 1) * tex)[..., None]
    x *= (1.0 + p * _u(rng, -0.2, 0.2, B, 1, 1, 3)) * (1.0 + p * _u(rng, -0.4, 0.4, B, 1, 1, 1))
    gray = x.mean(3, keepdims=True)
    x = gray + (1.0 + p * _u(rng, -0.3, 0.3, B, 1, 1, 1)) * (x - gray)
    m = x.mean((1, 2, 3), keepdims=True)
    x = m + (1.0 + p * _u(rng, -0.3, 0.3, B, 1, 1, 1)) * (x - m)
    gamma = np.exp(p * _u(rng, np.log(0.7), np.log(1.5), B))
    x += rng.standard_normal(x.shape, dtype=np.float32) * (_u(rng, 1, 5, B, 1, 1, 1) / 255.0 * p)
    out = np.empty((B, H, W, 3), np.uint8)
    blur, motion, jpeg = rng.random(B) < 0.5, rng.random(B) < 0.2, rng.random(B) < 0.5 * p
    sig, ks, ang, q = _u(rng, 0.3, 0.3 + 1.2 * p, B), rng.integers(2, 5, B), _u(rng, 0, np.pi, B), rng.integers(30, 96, B)
    for i in range(B):
        xi = x[i]
        if blur[i]:
            xi = cv2.GaussianBlur(xi, (0, 0), float(sig[i]))
        if motion[i]:
            k = int(ks[i])
            ker = np.zeros((2 * k + 1, 2 * k + 1), np.float32)
            for t in np.linspace(-k, k, 4 * k + 1):
                ker[int(round(k + t * np.sin(ang[i]))), int(round(k + t * np.cos(ang[i])))] = 1.0
            xi = cv2.filter2D(xi, -1, ker / ker.sum())
        o = np.clip(xi * 255 + 0.5, 0, 255).astype(np.uint8)
        o = cv2.LUT(o, np.clip(255 * (np.arange(256) / 255.0) ** gamma[i] + 0.5, 0, 255).astype(np.uint8))
        if jpeg[i]:
            ok, buf = cv2.imencode(".jpg", o, [cv2.IMWRITE_JPEG_QUALITY, int(q[i])])
            if ok:
                o = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).reshape(o.shape)
        out[i] = o
    return out


def augment_depth(depth: np.ndarray, rng: np.random.Generator, q: float) -> np.ndarray:
    """Sensor-like Z-depth (B, H, W) (0 = invalid) from renders' exact ones (strength q)."""
    if q <= 0:
        return depth
    B, H, W = depth.shape
    d = depth.astype(np.float32)
    valid = d > 0
    # Kinect-like: sigma_z = 1.2 mm + 1.9 mm (z - 0.4)^2, plus a 1 % scale error per view.
    sig = (0.0012 + 0.0019 * np.square(np.maximum(d - 0.4, 0.0))) * q
    d = d * (1.0 + 0.01 * q * rng.normal(size=(B, 1, 1))).astype(np.float32) \
        + sig * rng.standard_normal(d.shape, dtype=np.float32)
    d = np.round(d * 1000.0) * np.float32(1e-3)
    # Blob holes on a random 0-20 % of each view: a smooth field below its normal quantile.
    holes = _lowfreq(rng, B, (H, W), (int(rng.integers(6, 16)), int(rng.integers(5, 12))))
    holes -= holes.mean((1, 2), keepdims=True)
    holes /= np.maximum(holes.std((1, 2), keepdims=True), 1e-6)
    valid &= holes > ndtri(np.clip(_u(rng, 0.0, 0.2 * q, B, 1, 1), 1e-6, 0.5))
    gy, gx = np.gradient(depth, axis=(1, 2))
    valid &= ~((np.hypot(gx, gy) > 0.08) & (rng.random(d.shape) < 0.5 * q))
    valid &= d < _u(rng, 4.5, 9.0, B, 1, 1)
    valid &= (rng.random(B) >= 0.03 * q)[:, None, None]  # now and then no depth at all
    return np.where(valid, d, 0.0).astype(np.float32)


def paste_occluders(ids: np.ndarray, labels: np.ndarray, rng: np.random.Generator, share: float,
                    grid: tuple[int, int], n_objects: int) -> tuple[np.ndarray, np.ndarray]:
    """Mark 1-3 random ellipses / rotated boxes as "unknown" on a ``share`` of the views:
    ids (B, H, W) -> -1 there (augment_rgb then fills them like mesh holes), labels (B, P)
    recomputed by the ray casts' rule, so patches they cover are "none".

    What the map's renders never show and queries do: unmapped clutter, moved or added
    objects, people. Returns new arrays (the inputs are the training views' own)."""
    B, H, W = ids.shape
    pick = np.flatnonzero(rng.random(B) < share)
    if not len(pick):
        return ids, labels
    ids, labels = ids.copy(), labels.copy()
    for i in pick:
        mask = np.zeros((H, W), np.uint8)
        for _ in range(int(rng.integers(1, 4))):
            c = (int(rng.integers(0, W)), int(rng.integers(0, H)))
            ax = (max(1, int(W * rng.uniform(0.05, 0.25))), max(1, int(H * rng.uniform(0.05, 0.3))))
            ang = float(rng.uniform(0, 180))
            if rng.random() < 0.5:
                cv2.ellipse(mask, c, ax, ang, 0, 360, 1, -1)
            else:
                box = cv2.boxPoints(((float(c[0]), float(c[1])), (2.0 * ax[0], 2.0 * ax[1]), ang))
                cv2.fillPoly(mask, [np.round(box).astype(np.int32)], 1)
        ids[i][mask > 0] = -1
        labels[i] = patch_labels(ids[i], grid, n_objects)
    return ids, labels


def make_batch(views: TrainingViews, idx: np.ndarray, n_objects: int, cfg: LearnedEncoderConfig,
               rng: np.random.Generator, grid: tuple[int, int], augment: bool = True):
    """-> (x (B, C, H, W) float32 tensor, y (B, rows, cols) int64 tensor)."""
    cols, rows = grid
    rgb, d = views.rgb[idx], views.depth[idx]
    ids, labels = views.ids[idx], views.labels[idx]
    if augment and cfg.occluders > 0:
        ids, labels = paste_occluders(ids, labels, rng, cfg.occluders, grid, n_objects)
    lab = labels.reshape(len(idx), rows, cols)
    if augment:
        rgb = augment_rgb(rgb, ids, views.normals[idx], n_objects, rng, cfg.photometric)
        d = augment_depth(d, rng, cfg.depth_noise) if cfg.use_depth else d
        if cfg.hflip:
            flip = rng.random(len(idx)) < 0.5
            rgb = np.where(flip[:, None, None, None], rgb[:, :, ::-1], rgb)
            d = np.where(flip[:, None, None], d[:, :, ::-1], d)
            lab = np.where(flip[:, None, None], lab[:, :, ::-1], lab)
    xs = [prepare_input(rgb[i], d[i], cfg) for i in range(len(idx))]
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.ascontiguousarray(lab, dtype=np.int64))


# ------------------------------------------------------------------------------------------
# Training


@contextlib.contextmanager
def torch_threads(n: int):
    """Run with ``n`` torch threads, restoring the previous count afterwards."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def build_net(n_objects: int, grid: tuple[int, int], input_wh: tuple[int, int],
              cfg: LearnedEncoderConfig) -> PatchNet:
    s = input_wh[0] // grid[0]
    stem = 2 if s == 2 else 4
    net = PatchNet(in_channels(cfg), n_objects + 1, width=cfg.width, emb_dim=cfg.emb_dim, pool=s // stem,
                   global_context=cfg.global_context, logit_scale=cfg.logit_scale, stem_stride=stem,
                   spatial_context=cfg.spatial_context)
    return net.to(memory_format=torch.channels_last)


def patch_accuracy(net: PatchNet, views: TrainingViews, n_objects: int, cfg: LearnedEncoderConfig,
                   grid: tuple[int, int]) -> float:
    """Top-1 over the map's objects on the labelled patches of (un-augmented) views."""
    if len(views) == 0:
        return float("nan")
    net.eval()
    correct = total = 0
    with torch.no_grad():
        for a in range(0, len(views), 32):
            x, y = make_batch(views, np.arange(a, min(a + 32, len(views))), n_objects, cfg, None, grid,
                              augment=False)
            pred = net(x)[:, :n_objects].argmax(1)
            lab = y < n_objects
            correct += int(((pred == y) & lab).sum())
            total += int(lab.sum())
    return correct / max(total, 1)


class _Prefetch:
    """Makes ``n`` batches in order on one background thread (augmentation in numpy/OpenCV
    overlaps the network step; one producer keeps the random stream, hence the batches,
    deterministic)."""

    def __init__(self, make, n: int, depth: int = 3):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self.seconds = 0.0
        self._stop = threading.Event()

        def run():
            try:
                for _ in range(n):
                    t = time.perf_counter()
                    item = make()
                    self.seconds += time.perf_counter() - t
                    while not self._stop.is_set():
                        try:
                            self._q.put(item, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    if self._stop.is_set():
                        return
            except BaseException as exc:  # noqa: BLE001 - re-raised on the training thread
                self._q.put(exc)

        self._thread = threading.Thread(target=run, daemon=True, name="sg2loc-augment")
        self._thread.start()

    def next(self):
        item = self._q.get()
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def train_net(train: TrainingViews, held_out: TrainingViews, n_objects: int, grid: tuple[int, int],
              cfg: LearnedEncoderConfig, progress=None) -> tuple[PatchNet, dict]:
    """Train a PatchNet on the views -> (net in eval mode, stats)."""
    H, W = train.rgb.shape[1:3]
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 2])
    net = build_net(n_objects, grid, (W, H), cfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    # One-cycle (a quarter warm-up); runs too short for a warm-up phase keep the peak rate.
    sched = (torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.25)
             if cfg.steps >= 12 else torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0))
    t0 = time.perf_counter()
    losses = []
    net.train()
    batches = _Prefetch(lambda: make_batch(train, rng.integers(0, len(train), cfg.batch_size), n_objects,
                                           cfg, rng, grid), cfg.steps)
    try:
        for step in range(cfg.steps):
            x, y = batches.next()
            loss = F.cross_entropy(net(x), y, label_smoothing=cfg.label_smoothing)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
            if progress and (step % 10 == 9 or step == cfg.steps - 1):
                progress("train", step + 1, cfg.steps)
    finally:
        batches.close()
    net.eval()
    stats = {"train_seconds": time.perf_counter() - t0, "augment_seconds": batches.seconds,
             "final_loss": float(np.mean(losses[-20:])), "n_train_views": len(train),
             "n_held_out_views": len(held_out)}
    return net, stats
