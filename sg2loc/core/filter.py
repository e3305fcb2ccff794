"""The particle set and the filter's pure steps: init, predict, update, KLD resampling, modes.

Every function takes explicit inputs and an explicit ``np.random.Generator`` and returns new
arrays; nothing is mutated in place, so states can be kept, rewound and re-run.
Weights are carried as normalised log-weights (a Gaussian with σ = 0.2 on a score range of 4
underflows float64 in linear space).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp as _scipy_logsumexp

from .config import MAX_PARTICLES, InitConfig, MotionConfig, ResampleConfig
from .geometry import oplus, wrap_angle
from .scene import STRUCTURE_LABELS, SceneGraph


def logsumexp(a: np.ndarray) -> float:
    """log Σ exp(a) of a 1-D float64 array: scipy.special.logsumexp's arithmetic (the maxima
    taken out of the sum, log1p of the rest over their count), so the value is the same bit for
    bit (tests/test_filter.py), without its array-API dispatch (0.18 -> 0.03 ms a call at
    1000 particles; an update and its two snapshots make three calls). Non-finite maxima (all -inf,
    nan, +inf) go to scipy."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        return float(_scipy_logsumexp(a))
    amax = a.max()
    if not np.isfinite(amax):
        return float(_scipy_logsumexp(a))
    top = a == amax
    m = np.sum(top, dtype=np.float64)
    s = np.sum(np.exp(np.where(top, -np.inf, a) - amax))
    if s != 0:
        s = s / m
    return float(np.log1p(s) + np.log(m) + amax)


@dataclass(frozen=True, eq=False)
class ParticleSet:
    """N weighted 4-DoF particles."""

    xyz: np.ndarray  #: (N, 3) float64 positions (m, map frame)
    yaw: np.ndarray  #: (N,) float64 heading (rad) in [-pi, pi)
    log_w: np.ndarray  #: (N,) float64 normalised log-weights (logsumexp = 0)

    def __post_init__(self):
        for a in (self.xyz, self.yaw, self.log_w):
            a.setflags(write=False)

    def __len__(self) -> int:
        return len(self.yaw)

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.log_w)

    @property
    def ess(self) -> float:
        """Effective sample size 1 / Σ w²."""
        return float(1.0 / np.exp(logsumexp(2.0 * self.log_w)))

    @property
    def entropy(self) -> float:
        """Weight entropy -Σ w log w (nats)."""
        w = self.weights
        return float(-(w * self.log_w).sum())

    @property
    def mle_index(self) -> int:
        """Index of the highest-weight particle (the reference's and our MLE)."""
        return int(np.argmax(self.log_w))


def uniform(xyz: np.ndarray, yaw: np.ndarray) -> ParticleSet:
    n = len(yaw)
    return ParticleSet(np.asarray(xyz, float), np.asarray(wrap_angle(yaw), float),
                       np.full(n, -np.log(max(n, 1))))


def _object_boxes(scene: SceneGraph, clearance: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for o in scene.objects:
        if o.label in STRUCTURE_LABELS:
            continue
        a, b = o.aabb
        lo.append(a - clearance)
        hi.append(b + clearance)
    return np.asarray(lo).reshape(-1, 3), np.asarray(hi).reshape(-1, 3)


def inside_objects(scene: SceneGraph, xyz: np.ndarray, clearance: float) -> np.ndarray:
    """(N,) bool: position inside the bounding box (grown by ``clearance``) of a furniture object."""
    lo, hi = _object_boxes(scene, clearance)
    if len(lo) == 0:
        return np.zeros(len(xyz), bool)
    out = np.zeros(len(xyz), bool)
    for a in range(0, len(xyz), 4096):  # bounded (chunk x objects x 3) temporaries
        p = xyz[a:a + 4096, None, :]
        out[a:a + 4096] = np.any(np.all((p >= lo[None]) & (p <= hi[None]), axis=2), axis=1)
    return out


def above_geometry(scene: SceneGraph, xyz: np.ndarray) -> np.ndarray:
    """(N,) bool: a ray cast straight down from the position hits the map (inside the room)."""
    down = np.repeat(np.array([[0.0, 0.0, -1.0]], np.float32), len(xyz), axis=0)
    return scene.caster.any_hit(xyz, down)


def init_uniform(scene: SceneGraph, cfg: InitConfig, rng: np.random.Generator) -> ParticleSet:
    """Paper Sec. 3.1: cells of ``cell_size`` over the floor region, at each camera height,
    ``samples_per_cell`` poses uniform in the cell, yaw uniform in [-pi, pi)."""
    lo, hi = scene.bounds_min, scene.bounds_max
    nx = max(1, int(np.ceil((hi[0] - lo[0]) / cfg.cell_size - 1e-9)))
    ny = max(1, int(np.ceil((hi[1] - lo[1]) / cfg.cell_size - 1e-9)))
    if nx * ny * len(cfg.heights) * cfg.samples_per_cell > MAX_PARTICLES:  # refuse before allocating
        raise ValueError(f"the initial grid would hold {nx * ny * len(cfg.heights) * cfg.samples_per_cell} "
                         f"particles (more than {MAX_PARTICLES}); raise init.cell_size or lower init.samples_per_cell")
    cx, cy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cells = np.stack([cx.ravel(), cy.ravel()], 1).astype(float)
    H, S = len(cfg.heights), cfg.samples_per_cell
    n = len(cells) * H * S
    base = np.repeat(cells, H * S, axis=0)
    xy = lo[:2] + (base + rng.random((n, 2))) * cfg.cell_size
    xy = np.minimum(xy, hi[:2])
    z = scene.floor_z + np.tile(np.repeat(np.asarray(cfg.heights, float), S), len(cells))
    xyz = np.column_stack([xy, z])
    yaw = rng.uniform(-np.pi, np.pi, n)
    if cfg.drop_inside_objects:
        keep = ~inside_objects(scene, xyz, cfg.clearance)
        xyz, yaw = xyz[keep], yaw[keep]
    if cfg.drop_outside_floor and len(yaw):
        keep = above_geometry(scene, xyz)
        xyz, yaw = xyz[keep], yaw[keep]
    if len(yaw) == 0:
        raise ValueError(f"scene {scene.name!r}: no free space for initial particles")
    return uniform(xyz, yaw)


def init_box(centres: np.ndarray, yaws: np.ndarray, counts: np.ndarray, box: float,
             yaw_sigma: float, rng: np.random.Generator, lo: np.ndarray | None = None,
             hi: np.ndarray | None = None) -> ParticleSet:
    """Re-initialise ``counts[k]`` particles uniform in a cube of edge ``box`` around each
    centre (M, 3) with yaw ~ N(yaws[k], yaw_sigma²); positions clipped to [lo, hi]."""
    idx = np.repeat(np.arange(len(counts)), counts)
    n = len(idx)
    xyz = centres[idx] + rng.uniform(-box / 2, box / 2, (n, 3))
    if lo is not None:
        xyz = np.clip(xyz, lo, hi)
    yaw = yaws[idx] + rng.normal(0.0, yaw_sigma, n)
    return uniform(xyz, yaw)


def init_box_in_scene(scene: SceneGraph, centres: np.ndarray, yaws: np.ndarray, counts: np.ndarray,
                      box: float, yaw_sigma: float, rng: np.random.Generator) -> ParticleSet:
    """:func:`init_box` with positions clipped to the scene's free space (floor to
    ``bounds_max``): the localizer's re-initialisation and the explorer's pose estimate."""
    return init_box(centres, yaws, counts, box, yaw_sigma, rng,
                    lo=np.array([*scene.bounds_min[:2], scene.floor_z]), hi=np.asarray(scene.bounds_max, float))


def predict(ps: ParticleSet, motion: np.ndarray, cfg: MotionConfig, rng: np.random.Generator) -> ParticleSet:
    """Paper Sec. 3.2: s' = s ⊕ (t + ω), ω ~ N(0, diag(σ_t², σ_t², σ_t², σ_r²)), per particle."""
    n = len(ps)
    noise = np.column_stack([rng.normal(0.0, cfg.sigma_trans, (n, 3)), rng.normal(0.0, cfg.sigma_rot, n)])
    xyz, yaw = oplus(ps.xyz, ps.yaw, np.asarray(motion, float)[None, :] + noise)
    return ParticleSet(xyz, yaw, ps.log_w.copy())


def update(ps: ParticleSet, log_likelihood: np.ndarray) -> ParticleSet:
    """w' ∝ w · L, normalised (paper Sec. 3.3). All -inf falls back to uniform."""
    lw = ps.log_w + np.asarray(log_likelihood, float)
    z = logsumexp(lw)
    if not np.isfinite(z):
        lw = np.full(len(ps), -np.log(len(ps)))
    else:
        lw = lw - z
    return ParticleSet(ps.xyz, ps.yaw, lw)


def kld_count(k: int, epsilon: float, z: float) -> int:
    """Fox (2001) KLD bound: n = (k-1)/(2ε) · (1 - 2/(9(k-1)) + sqrt(2/(9(k-1))) z)³.

    The paper prints the formula without the (k-1) factor; Fox's bound has it (docs/reference.md, D10).
    """
    if k <= 1:
        return 1
    a = 2.0 / (9.0 * (k - 1))
    return int(np.ceil((k - 1) / (2.0 * epsilon) * (1.0 - a + np.sqrt(a) * z) ** 3))


def bin_keys(xyz: np.ndarray, yaw: np.ndarray, cfg: ResampleConfig) -> np.ndarray:
    """(N,) int64 histogram-bin key of each particle (x, y, z, yaw bins)."""
    b = np.column_stack([np.floor(xyz / cfg.bin_xyz), np.floor((yaw + np.pi) / cfg.bin_yaw)]).astype(np.int64)
    b -= b.min(0)
    span = b.max(0) + 1
    return ((b[:, 0] * span[1] + b[:, 1]) * span[2] + b[:, 2]) * span[3] + b[:, 3]


def stratified_indices(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Stratified resampling: one uniform draw in each of n equal strata of the CDF."""
    c = np.cumsum(weights)
    c /= c[-1]
    u = (np.arange(n) + rng.random(n)) / n
    return np.minimum(np.searchsorted(c, u, side="right"), len(weights) - 1)


@dataclass(frozen=True)
class ResampleInfo:
    n_before: int
    n_after: int
    k_bins: int  #: occupied KLD bins among the drawn samples
    n_required: int  #: KLD bound before clamping


def kld_resample(ps: ParticleSet, cfg: ResampleConfig, rng: np.random.Generator) -> tuple[ParticleSet, ResampleInfo]:
    """KLD-sampling (Fox 2001) for the count, then stratified resampling to draw it.

    As in Fox, the bins are counted over the samples *as they are drawn* (not over the
    weighted pre-resampling set; docs/reference.md, B9): samples are drawn i.i.d. from the weights
    until their number reaches the bound for the bins they occupy. The count is then drawn
    again by stratified resampling (paper Sec. 3.5), which has lower variance.
    """
    w = ps.weights
    if not cfg.adaptive:
        n = cfg.fixed_particles
        k = int(len(np.unique(bin_keys(ps.xyz, ps.yaw, cfg))))
        need = n
    else:
        m = cfg.max_particles
        draw = rng.choice(len(w), size=m, p=w / w.sum())
        keys = bin_keys(ps.xyz[draw], ps.yaw[draw], cfg)
        _, first = np.unique(keys, return_index=True)
        new_bin = np.zeros(m, bool)
        new_bin[first] = True
        k_at = np.cumsum(new_bin)  # bins occupied after drawing 1..m samples
        kk = np.arange(1, m + 1)
        a = 2.0 / (9.0 * np.maximum(k_at - 1, 1))
        bound = np.where(k_at > 1, np.ceil((k_at - 1) / (2 * cfg.epsilon) * (1 - a + np.sqrt(a) * cfg.z_quantile) ** 3), 1)
        done = np.flatnonzero(kk >= np.maximum(bound, cfg.min_particles))
        n = int(kk[done[0]]) if len(done) else m
        k = int(k_at[n - 1])
        need = kld_count(k, cfg.epsilon, cfg.z_quantile)
        n = int(np.clip(n, cfg.min_particles, cfg.max_particles))
    idx = stratified_indices(w, n, rng)
    out = uniform(ps.xyz[idx], ps.yaw[idx])
    return out, ResampleInfo(n_before=len(ps), n_after=n, k_bins=k, n_required=need)


def inject(ps: ParticleSet, scene: SceneGraph, count: int, heights: tuple[float, ...],
           rng: np.random.Generator) -> ParticleSet:
    """Append ``count`` global random particles (reference preset only); weights uniform."""
    lo, hi = scene.bounds_min, scene.bounds_max
    xy = rng.uniform(lo[:2], hi[:2], (count, 2))
    z = scene.floor_z + rng.choice(np.asarray(heights, float), count)
    xyz = np.vstack([ps.xyz, np.column_stack([xy, z])])
    yaw = np.concatenate([ps.yaw, rng.uniform(-np.pi, np.pi, count)])
    return uniform(xyz, yaw)


def near_pose(xyz: np.ndarray, yaw: np.ndarray, c_xyz: np.ndarray, c_yaw: float, sep: float,
              yaw_sep: float) -> np.ndarray:
    """(N,) bool: states (N, 3), (N,) within ``sep`` m and ``yaw_sep`` rad of (c_xyz, c_yaw)
    (the mode clustering rule, rounds.mode_separation / mode_yaw_separation)."""
    return (np.linalg.norm(xyz - c_xyz, axis=1) < sep) & (np.abs(wrap_angle(yaw - c_yaw)) < yaw_sep)


def top_modes(ps: ParticleSet, k: int, sep: float, yaw_sep: float) -> list[tuple[int, float]]:
    """Greedy modes: repeatedly take the heaviest remaining particle and remove the particles
    within ``sep`` m and ``yaw_sep`` rad of it. -> [(particle index, mode mass)], ≤ k."""
    w = ps.weights.copy()
    out = []
    for _ in range(k):
        i = int(np.argmax(w))
        if w[i] <= 0:
            break
        near = near_pose(ps.xyz, ps.yaw, ps.xyz[i], ps.yaw[i], sep, yaw_sep)
        out.append((i, float(w[near].sum())))
        w[near] = 0.0
    return out


def mode_mean(ps: ParticleSet, radius: float, yaw_radius: float) -> tuple[np.ndarray, float, int]:
    """The weighted mean state of the MLE's mode: the particles within ``radius`` (m, 3D) and
    ``yaw_radius`` (rad) of the highest-weight one. -> (xyz (3,), yaw, particles averaged).
    Yaw is averaged as offsets from the MLE's, so the mean never wraps the wrong way."""
    m = ps.mle_index
    d_yaw = wrap_angle(ps.yaw - ps.yaw[m])
    near = (np.linalg.norm(ps.xyz - ps.xyz[m], axis=1) <= radius) & (np.abs(d_yaw) <= yaw_radius)
    w = np.exp(ps.log_w[near] - ps.log_w[near].max())
    w /= w.sum()
    xyz = (w[:, None] * ps.xyz[near]).sum(0)
    return xyz, float(wrap_angle(ps.yaw[m] + (w * d_yaw[near]).sum())), int(near.sum())
