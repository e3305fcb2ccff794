"""Frozen, documented configuration of the localizer, and named presets.

Every field says where its value comes from: the paper (sg2loc-icml2026.tex Sec. 3), the
authors' code ("reference", docs/reference.md), or "not specified by the paper" (then the
``paper`` preset takes the authors' value).

Presets: ``paper`` (the method as published, default), ``refined`` (``paper`` plus the depth
refinement after the rounds, ``depth_refine``, which the paper does not have), ``reference`` (the authors' code
choices, without their bugs), ``teaching`` (fast and small, for the explorer), ``ci`` (tiny).
Override any field with dotted keys: ``with_overrides(cfg, {"observation.sigma": 0.3})``.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, get_type_hints


@dataclass(frozen=True)
class InitConfig:
    cell_size: float = 0.2
    """Grid cell size (m) of the uniform initial particle set. Paper Sec. 3.1: 0.2 m."""
    heights: tuple[float, ...] = (1.5, 1.6, 1.7, 1.8)
    """Camera heights above the floor (m). Paper Sec. 3.1."""
    samples_per_cell: int = 3
    """Poses sampled per (cell, height). Paper Sec. 3.1: three."""
    drop_inside_objects: bool = True
    """Drop samples inside furniture (object boxes grown by ``clearance``); docs/reference.md, B10.
    Not specified by the paper."""
    clearance: float = 0.1
    """Margin (m) around object boxes for ``drop_inside_objects``. Not specified by the paper."""
    drop_outside_floor: bool = True
    """Drop samples with no map geometry straight below them (outside the room: the bounding
    box of a rotated or non-convex room covers more than its floor; docs/reference.md, B10).
    Not specified by the paper."""


@dataclass(frozen=True)
class MotionConfig:
    sigma_trans: float = 0.05
    """Std. dev. (m) of the Gaussian added to each translation component of the ego-motion.
    Paper Sec. 3.2."""
    sigma_rot: float = 0.05
    """Std. dev. (rad) of the Gaussian added to the yaw increment. Paper Sec. 3.2."""


@dataclass(frozen=True)
class ObservationConfig:
    lambda_semantic: float = 1.0
    """Weight of the semantic score s in [0, 2]. Paper Sec. 3.4: 1."""
    lambda_depth: float = 1.0
    """Weight of the depth score. Paper Sec. 3.4: 1. 0 disables the term."""
    lambda_rgb: float = 1.0
    """Weight of the SSIM colour score. Paper Sec. 3.4: 1. 0 disables the term."""
    sigma: float = 0.2
    """Std. dev. of the Gaussian likelihood on (s_max - weighted score). Paper Sec. 3.3: 0.2
    (stated for the semantic-only likelihood; the combined case restates no value)."""
    s_max: float | None = None
    """Centre of the likelihood. None = the maximum the weighted sum of the enabled terms can
    attain (paper Sec. 3.4): 2 λ0 + 1 λ1 + 1 λ2 with the paper's term ranges."""
    depth_mode: str = "paper"
    """"paper": s_d = 1 - mean |D_p - D_I| (m), unbounded below. "reference": the code's
    2 (1 - min(e, cap) / cap) with per-ray errors clipped at ``depth_cap``, in [0, 2]."""
    depth_cap: float = 0.5
    """Per-ray depth error clip (m) in "reference" mode; also the error a ray that misses the
    map counts in "paper" mode (the paper says nothing about misses)."""
    rgb_scale: float = 1.0
    """The colour score is rgb_scale * SSIM. Paper: 1 (SSIM in [0, 1]); reference code: 2."""
    ssim_window: int = 7
    """SSIM box window (rays). Not specified by the paper; reference: 7x7 box, valid region."""
    ssim_gray: bool = False
    """SSIM on luminance instead of the mean over RGB channels (3x cheaper). Reference: RGB."""
    patch_min_fraction: float = 0.5
    """A patch takes its most frequent ray-cast object only if that object covers at least
    this fraction of the patch's rays, else it is "mixed" and never matches. Not specified
    by the paper; reference: 1/2."""
    semantic_top1: bool = True
    """Paper Sec. 3.3: a patch counts (with its cosine + 1) only where the encoder's top-1
    object equals the ray-cast object. False: use S[patch, ray-cast object] for every patch
    labelled with an object (a "full-distribution" variant)."""
    backend: str = "numpy"
    """Scoring kernels (similarity table, SSIM): "numpy" (numpy + OpenCV; the fastest on
    CPU, measured by `sg2loc bench`) or "torch" (torch, on CUDA when available, else on
    the CPU; 20x slower than numpy on a 2-core CPU). Same values up to float32 rounding
    (SSIM within ~3e-4 on flat renders, where the box variances cancel). Not a paper setting."""
    kernels: str = "numba"
    """Per-chunk scoring (patch vote, semantic, depth, SSIM): "numba" (compiled kernels that
    release the GIL, so both caster threads score at once; sg2loc/core/kernels.py) or "numpy"
    (the reference). Labels, semantic and depth scores are bit-identical, SSIM equal to float32
    rounding (docs/performance.md). "numba" falls back to "numpy" with one warning when numba
    is not importable; with ``backend = "torch"`` the SSIM stays torch's. Not a paper setting."""


@dataclass(frozen=True)
class ResampleConfig:
    adaptive: bool = True
    """KLD-sampling (Fox 2001) sets the particle count after each update. Paper Sec. 3.5.
    False keeps ``fixed_particles`` (the paper's "w/o adaptive resampling" ablation)."""
    epsilon: float = 0.1
    """KLD error bound ε. Not specified by the paper; reference: 0.1."""
    z_quantile: float = 1.96
    """z_{1-δ}, the upper standard-normal quantile (1.96 = δ 0.025). Reference: 1.96."""
    bin_xyz: float = 0.2
    """KLD histogram bin size (m) in x, y, z. Reference: 0.2."""
    bin_yaw: float = 0.2
    """KLD histogram bin size (rad) in yaw. Reference: 0.2."""
    min_particles: int = 500
    """Lower clamp of the KLD count. Reference: 500."""
    max_particles: int = 10000
    """Upper clamp of the KLD count. Reference: 10000."""
    fixed_particles: int = 2500
    """Particle count when ``adaptive`` is False (the paper reports ~2500 on 3RScan)."""
    inject_count: int = 0
    """Global random particles appended every ``inject_every`` frames. Paper: none;
    reference: 2000 every 5th frame."""
    inject_every: int = 5
    """Injection period in frames (frame index % inject_every == 0, index > 0)."""
    alpha_slow: float = 0.0
    """Augmented MCL (Thrun et al., Probabilistic Robotics, Table 8.3; ROS AMCL's
    ``recovery_alpha_slow``): decay rate of the slow running average of the mean measurement
    likelihood. 0 (with ``alpha_fast`` 0) turns recovery off, as in the paper. Typical: 0.001."""
    alpha_fast: float = 0.0
    """Augmented MCL: decay rate of the fast running average (typical: 0.1, > ``alpha_slow``).
    Each resample then replaces max(0, 1 - w_fast / w_slow) of the particles by global random
    ones (then both averages restart, as in AMCL). Not in the paper; a teaching option."""


@dataclass(frozen=True)
class RoundConfig:
    strides: tuple[int, ...] = (20, 8, 4)
    """Ray stride (pixels) per coarse-to-fine round. Paper Sec. 3.5: 20 / 8 / 4;
    reference code: 20 / 12 / 20."""
    box_sizes: tuple[float, ...] = (1.6, 0.8)
    """Edge (m) of the cube around the previous round's MLE (brought back to the first frame)
    in which rounds 2, 3, ... are re-initialised. Paper Sec. 3.5: 1.6 and 0.8."""
    yaw_sigmas: tuple[float, ...] = (0.2, 0.1)
    """Yaw std. dev. (rad) around the MLE for those re-initialisations. Not specified by the
    paper; reference: 0.2, 0.1."""
    reinit_count: int | None = None
    """Particles of a re-initialisation. None = the count the previous round ended with (as
    the reference), clamped to the KLD bounds. Not specified by the paper."""
    reinit_modes: int = 1
    """Modes a re-initialisation is centred on. Paper: 1 (the MLE); reference: 8."""
    mode_separation: float = 0.75
    """Mode clustering radius (m) for ``reinit_modes`` > 1. Reference: 0.75."""
    mode_yaw_separation: float = 0.785
    """Mode clustering yaw radius (rad). Reference: 45 degrees."""
    mode_pool: str = "last"
    """Where a multi-mode re-initialisation (``reinit_modes`` > 1) takes its modes from.
    "last": the particles at the round's last frame (by then a round has usually collapsed
    onto one basin, so this is often the MLE alone). "round" (the reference code): after every
    update of a non-final round the greedy modes of the weighted particles are brought back to
    the first frame through the odometry and merged into one list for the round (a mode within
    ``mode_separation`` / ``mode_yaw_separation`` of an entry replaces it only if heavier);
    the ``reinit_modes`` heaviest entries seed the next round, so a basin the round held for a
    while survives its collapse. Not in the paper (one mode)."""
    cascade_stride: int | None = None
    """Cascade (a speed option, not in the paper; None = off, as in every preset): in a round
    whose stride is finer than this, every particle is first scored with the rays of this
    coarser stride, and only the best ``cascade_keep`` fraction (by prior log-weight + coarse
    log-likelihood) is cast and scored again at the round's stride; the rest keep their coarse
    scores (all terms are means over rays, so the scales agree). E.g. 20 cuts the 800-particle
    stride-4 update to ~1/3 (docs/performance.md)."""
    cascade_keep: float = 0.25
    """Fraction of the particles (at least 64, at most all) the cascade re-scores at the fine
    stride."""
    cascade_mass: float | None = None
    """With the cascade: None = re-score the ``cascade_keep`` fraction, the rest keep their
    coarse scores; a share in (0, 1] = re-score the fewest best particles holding that share of
    the coarse posterior (at least 64), and give the rest a negligible weight, so that no
    particle scored only at the coarse stride can become the MLE (docs/performance.md)."""


@dataclass(frozen=True)
class RefineConfig:
    enabled: bool = True
    """Run the final PnP refinement. Paper Sec. 3.6."""
    n_views: int = 6
    """Rendered views per frame: the MLE view and n_views - 1 yaw pans. Paper: 6."""
    yaw_range_deg: float = 45.0
    """The pans are spread evenly over ±yaw_range_deg around the MLE. Paper: ±45°."""
    render_scale: float = 1.0
    """Render and match at this fraction of the query resolution."""
    max_features: int = 2000
    """SIFT keypoints per image (RoMa v2 weights cannot be downloaded; docs/reference.md, S1)."""
    ratio_test: float = 0.8
    """Lowe ratio for matching."""
    max_reproj_error_px: float = 8.0
    """RANSAC threshold (px at the query resolution). Reference: 16 px at RoMa resolution."""
    min_inliers: int = 30
    """Minimum absolute inliers for a refined pose to be accepted."""
    min_inlier_ratio: float = 0.3
    """Minimum inlier fraction of the matches; resolution independent (docs/reference.md, B14)."""
    max_correction_m: float = 0.75
    """A refined pose further than this from the filter pose is rejected as a wrong match."""
    frames: str = "all"
    """"all": refine every frame (MLE back-propagated through odometry) and keep the one with
    the most inliers, as the paper; "last": only the last frame."""
    semantic_check: bool = True
    """Acceptance (not in the paper): the window's mean semantic score (the observation model,
    last round's rays, every frame carried from the pose by the odometry) at the PnP pose must
    not fall below the filter pose's by more than ``semantic_tolerance``; else the accepted
    frame with the next most inliers is tried (sg2loc/core/window_semantics.py)."""
    semantic_tolerance: float = 0.01
    """Allowed drop of that mean semantic score (range 0..2); the depth refinement's value
    (``depth_refine.semantic_tolerance``), not tuned for PnP."""


@dataclass(frozen=True)
class DepthRefineConfig:
    """Depth refinement after the rounds: the window's query depth aligned to the coarse map by
    4-DoF point-to-plane ICP (sg2loc/core/depth_refine.py; docs/architecture.md). Not in the paper."""

    enabled: bool = False
    """Run the depth refinement (needs query depth; without it the stage reports and keeps
    the pose). Off in ``paper`` (the method as published), on in ``refined``."""
    order: str = "before_pnp"
    """"before_pnp": depth refinement first, PnP (when ``refine.enabled``) starts from its pose;
    "after_pnp": PnP first. PnP alone or depth alone: disable the other stage."""
    frames: int = 5
    """The last ``frames`` frames of the window whose depth is stacked through the odometry
    (0 = all)."""
    points_per_frame: int = 1000
    """Depth points per frame (a pixel grid, then evenly thinned)."""
    min_depth: float = 0.3
    """Nearest valid query depth (m)."""
    max_depth: float = 5.0
    """Farthest valid query depth (m); Kinect-class noise grows with the square of the range."""
    edge_jump: float = 0.05
    """A point is dropped when a grid neighbour's depth differs by more than this fraction of its
    depth (depth edges give mixed pixels and wrong normals)."""
    min_incidence: float = 0.2
    """Drop points whose surface normal makes |cos| < this with the viewing ray (grazing)."""
    map_spacing: float = 0.04
    """Metres between the map's surface samples (the residual is point-to-plane along the face
    normal, so this limits the association only)."""
    thresholds: tuple[float, ...] = (0.20, 0.10, 0.05)
    """Coarse-to-fine distance gates (m) on the band residual; the robust scale is a third."""
    iterations: int = 10
    """Gauss-Newton iterations per threshold (fewer when the step vanishes)."""
    normal_gate_deg: float = 30.0
    """Largest angle between a query normal and the matched map normal."""
    surface_band: float = 0.01
    """Residual band ±(m) around every map surface that costs nothing (depth noise, flatness of
    coarse structure)."""
    object_band: float = 0.10
    """Object surfaces: points up to this far *behind* them (m) cost nothing as well (coarse
    hulls are grown outwards; a non-convex object lies inside its hull)."""
    object_weight: float = 1.0
    """Weight of object matches relative to structure matches in the 4-DoF stage."""
    frame_yaw: bool = False
    """Give every frame but the last its own yaw offset about its camera centre (the odometry's
    yaw drift), held near 0 by ``frame_yaw_prior``; only the last frame's pose is kept."""
    frame_yaw_prior: float = 0.1
    """Weight of the prior on those offsets, as a share of the frame's own yaw information."""
    key_tilt: bool = False
    """Also correct the last frame's roll and pitch (its gravity estimate from the odometry is
    ~0.3° off per axis), from its own points: a 6-DoF last frame."""
    structure_translation: bool = True
    """After the 4-DoF stage, solve the translation again from structure matches only (yaw
    kept): coarse object hulls bias translation, walls and floor do not."""
    dead_zone_jacobian: bool = True
    """Points inside their band (residual exactly 0, a flat stretch of the cost) add no
    curvature to the normal equations. They only damped the steps before (convergence ratio
    ~0.9 per iteration, far from converged after ``iterations``); the stationary point is the
    same, it is reached in a few iterations. False: the old solver."""
    min_eigen: float = 0.01
    """An eigen-direction of the normal equations (trace-normalised, yaw scaled by the lever
    arm) below this share is degenerate: no update along it (the filter's value is kept)."""
    min_points: int = 500
    """Fewest depth points for a refinement."""
    inlier_threshold: float = 0.03
    """|residual| (m) below which a point is an inlier (Kinect-class noise is 1-4 cm)."""
    max_yaw_deg: float = 5.0
    """Acceptance: largest yaw correction (degrees)."""
    max_translation_m: float = 0.25
    """Acceptance: largest translation correction (m)."""
    min_inliers: float = 0.3
    """Acceptance: smallest inlier share at the refined pose."""
    min_cost_drop: float = 0.05
    """Acceptance: the robust cost must fall by at least this fraction."""
    min_frames_improved: float = 0.6
    """Acceptance: share of the used frames whose own cost must fall."""
    semantic_check: bool = True
    """Acceptance: the window's mean semantic score (the observation model, last round's rays)
    at the refined pose must not fall below the filter pose's by more than ``semantic_tolerance``."""
    semantic_tolerance: float = 0.01
    """Allowed drop of that mean semantic score (range 0..2): the filter's pose is the best of
    thousands of particles by this very score, so a correct pose a few cm away often scores a
    little lower (0.008 on a set-aside ScanNet window)."""


@dataclass(frozen=True)
class LocalizerConfig:
    init: InitConfig = field(default_factory=InitConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    resample: ResampleConfig = field(default_factory=ResampleConfig)
    rounds: RoundConfig = field(default_factory=RoundConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    depth_refine: DepthRefineConfig = field(default_factory=DepthRefineConfig)
    """Depth refinement after the rounds (before or after PnP; not in the paper)."""
    patch_grid: tuple[int, int] = (16, 9)
    """Patch grid (columns, rows) of the image encoder. Paper: 16 x 9 on 3RScan, 32 x 24 on
    ScanNet."""
    patch_centre_rays: bool = False
    """Cast exactly one ray per patch centre instead of the stride grid (teaching preset)."""
    display_cap: int = 5000
    """Particles copied into each snapshot for display (highest weights first)."""
    seed: int = 0
    """Seed of the run's np.random.Generator."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def _paper() -> LocalizerConfig:
    return LocalizerConfig()


def _refined() -> LocalizerConfig:
    # The paper's method plus the depth refinement after the rounds (before PnP): the default
    # (DEFAULT_PRESET), chosen with the learned encoder on the sample tuning set, where it tied
    # paper and multimode on recall with the lowest median error (docs/results.md).
    return LocalizerConfig(depth_refine=DepthRefineConfig(enabled=True))


def _multimode() -> LocalizerConfig:
    # The paper's method, re-initialising rounds 2 and 3 around up to 8 modes pooled over the
    # round (the authors' code, D8 of docs/reference.md) instead of the MLE alone: a basin the
    # round held for a while survives its collapse. Chosen for the learned encoder on the
    # sample tuning set (docs/learned-encoder.md), whose confident regional mistakes collapse
    # round 1 onto look-alike places.
    return LocalizerConfig(rounds=RoundConfig(reinit_modes=8, mode_pool="round"))


def _reference() -> LocalizerConfig:
    return LocalizerConfig(
        init=InitConfig(cell_size=0.1, samples_per_cell=4, drop_inside_objects=False,
                        drop_outside_floor=False),
        observation=ObservationConfig(sigma=0.6, s_max=6.0, depth_mode="reference", rgb_scale=2.0),
        resample=ResampleConfig(inject_count=2000, inject_every=5),
        rounds=RoundConfig(strides=(20, 12, 20), reinit_modes=8, mode_pool="round"),
        depth_refine=DepthRefineConfig(enabled=False),  # not in the authors' code
    )


def _teaching() -> LocalizerConfig:
    # One ray per patch centre, one camera height, <= 1000 particles: steps are interactive.
    return LocalizerConfig(
        init=InitConfig(cell_size=0.4, heights=(1.6,), samples_per_cell=3),
        observation=ObservationConfig(ssim_gray=True, ssim_window=3),
        patch_centre_rays=True,
        resample=ResampleConfig(min_particles=200, max_particles=1000),
        rounds=RoundConfig(strides=(20, 12), box_sizes=(1.2,), yaw_sigmas=(0.2,)),
        refine=RefineConfig(frames="last", n_views=3),
        depth_refine=DepthRefineConfig(enabled=False),  # the explorer's own stage comes later
        display_cap=1000,
    )


def _ci() -> LocalizerConfig:
    return LocalizerConfig(
        init=InitConfig(cell_size=0.3, heights=(1.6,), samples_per_cell=2),
        observation=ObservationConfig(ssim_gray=True),
        resample=ResampleConfig(min_particles=150, max_particles=600),
        rounds=RoundConfig(strides=(20, 10), box_sizes=(1.2,), yaw_sigmas=(0.2,)),
        refine=RefineConfig(frames="last", n_views=3),
        depth_refine=DepthRefineConfig(enabled=False),
        display_cap=600,
    )


PRESETS = {"paper": _paper, "refined": _refined, "multimode": _multimode, "reference": _reference,
           "teaching": _teaching, "ci": _ci}


DEFAULT_PRESET = "refined"
"""The preset every command, REST session and the explorer picks when none is named: the one
measured best with the learned encoder (the default encoder) on the tuning sets, never on the
reported windows (docs/results.md, "The default preset")."""


class ConfigError(ValueError):
    """A preset name or an override is invalid."""


MAX_PARTICLES = 200_000
"""Hard cap on any particle count a config may ask for (KLD bounds, fixed count, injections,
re-initialisations, the initial grid, display copies): about 10x the paper's largest sets, and
the bound that keeps one session's memory finite (a step holds particles x rays per chunk)."""
MIN_CELL_SIZE = 0.02
"""Smallest ``init.cell_size`` (m): finer grids only multiply particles without new poses."""
MAX_ROUNDS = 8
"""Most coarse-to-fine rounds (``rounds.strides`` entries)."""
MAX_STRIDE = 4096
"""Largest ray stride (pixels); a stride must also fit the query image (checked per window)."""


def preset(name: str) -> LocalizerConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return PRESETS[name]()


def coerce_setting(value: Any, typ: Any, key: str) -> Any:
    """One setting's value (text from ``--set`` / the REST API, or a JSON value) as its field's
    type ``typ``: bool (1/true/yes/on, 0/false/no/off; only for a bool), int, float, str,
    ``X | None`` ("none"), non-empty tuples ("20,8", "[20, 8]" or "(20, 8)"). Numbers are JSON
    or Python literals (``.5``, ``1e-3``); an int may be written ``12.0``; a float must be
    finite. The one coercer of the library: the localizer's dotted overrides
    (:func:`with_overrides`) and the learned encoder's (sg2loc.learned.choice.learned_config)
    both go through it. -> the value, or a one-line ConfigError naming ``key``."""
    try:
        return _coerce(value, typ)
    except (ValueError, TypeError, OverflowError):
        raise ConfigError(f"bad value {value!r} for {key} (expected {getattr(typ, '__name__', typ)})") from None


def _coerce(value: Any, typ: Any) -> Any:
    if getattr(typ, "__origin__", None) is tuple:
        if isinstance(value, str):
            text = value.strip()
            text = text[1:-1] if text[:1] + text[-1:] in ("[]", "()") else text
            value = [_number(part) for part in text.split(",")] if text.strip() else []
        items = value if isinstance(value, (list, tuple)) else [value]
        if not items:
            raise ValueError("empty")
        return tuple(_coerce(v, typ.__args__[0]) for v in items)
    if isinstance(value, str):
        text = value.strip()
        if typ is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if text.lower() == "none" and "None" in str(typ):
            return None
        if typ is str:
            return text
        value = _number(text)
    if value is None:
        if "None" in str(typ):
            return None
        raise ValueError("None")
    if typ is str:
        return str(value)
    if typ is bool:
        if not isinstance(value, bool):
            raise ValueError(value)
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(value)  # a number field takes a number, not true/false or a list
    if typ is int or (typ is not float and "int" in str(typ) and "float" not in str(typ)):
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(value)
        return int(value)
    v = float(value)
    if v != v or v in (float("inf"), float("-inf")):
        raise ValueError(v)
    return v


def _number(text: str) -> Any:
    # JSON first (what the REST API and the docs write), then a Python float literal (".5").
    try:
        return json.loads(text.strip())
    except json.JSONDecodeError:
        return float(text)


def with_overrides(cfg: LocalizerConfig, overrides: dict[str, Any] | None) -> LocalizerConfig:
    """A copy of ``cfg`` with dotted-key overrides, e.g. {"rounds.strides": "20,8"}."""
    for key, value in (overrides or {}).items():
        cfg = _set(cfg, key.split("."), value, key)
    validate(cfg)
    return cfg


def _set(obj: Any, path: list[str], value: Any, key: str) -> Any:
    names = {f.name for f in fields(obj)}
    if path[0] not in names:
        raise ConfigError(f"unknown setting {key!r} (known here: {', '.join(sorted(names))})")
    hints = get_type_hints(type(obj))
    cur = getattr(obj, path[0])
    if len(path) == 1:
        if is_dataclass(cur):
            raise ConfigError(f"{key!r} is a group; set one of its fields, e.g. {key}.{fields(cur)[0].name}")
        return replace(obj, **{path[0]: coerce_setting(value, hints[path[0]], key)})
    if not is_dataclass(cur):
        raise ConfigError(f"{key!r}: {path[0]} has no sub-settings")
    return replace(obj, **{path[0]: _set(cur, path[1:], value, key)})


def validate(cfg: LocalizerConfig) -> None:
    o, r, rs, i = cfg.observation, cfg.rounds, cfg.resample, cfg.init
    checks = [
        (o.sigma > 0, "observation.sigma must be > 0"),
        (min(o.lambda_semantic, o.lambda_depth, o.lambda_rgb) >= 0, "score weights must be >= 0"),
        (o.lambda_semantic + o.lambda_depth + o.lambda_rgb > 0, "at least one score weight must be > 0"),
        (o.depth_mode in ("paper", "reference"), "observation.depth_mode must be 'paper' or 'reference'"),
        (o.ssim_window >= 3 and o.ssim_window % 2 == 1, "observation.ssim_window must be odd and >= 3"),
        (0 < o.patch_min_fraction <= 1, "observation.patch_min_fraction must be in (0, 1]"),
        (o.backend in ("numpy", "torch"), "observation.backend must be 'numpy' or 'torch'"),
        (o.kernels in ("numba", "numpy"), "observation.kernels must be 'numba' or 'numpy'"),
        (len(r.strides) >= 1 and all(s >= 1 for s in r.strides), "rounds.strides must be >= 1"),
        (len(r.box_sizes) >= len(r.strides) - 1, "rounds.box_sizes needs one size per round after the first"),
        (len(r.yaw_sigmas) >= len(r.strides) - 1, "rounds.yaw_sigmas needs one value per round after the first"),
        (all(b > 0 for b in r.box_sizes), "rounds.box_sizes must be > 0"),
        (r.reinit_modes >= 1, "rounds.reinit_modes must be >= 1"),
        (r.mode_pool in ("last", "round"), f"rounds.mode_pool must be 'last' or 'round', got {r.mode_pool!r}"),
        (r.cascade_stride is None or r.cascade_stride >= 1, "rounds.cascade_stride must be None or >= 1"),
        (0 < r.cascade_keep <= 1, "rounds.cascade_keep must be in (0, 1]"),
        (r.cascade_mass is None or 0 < r.cascade_mass <= 1, "rounds.cascade_mass must be None or in (0, 1]"),
        (1 <= rs.min_particles <= rs.max_particles, "resample: need 1 <= min_particles <= max_particles"),
        (0 < rs.epsilon < 1, "resample.epsilon must be in (0, 1)"),
        (rs.bin_xyz > 0 and rs.bin_yaw > 0, "resample bin sizes must be > 0"),
        (rs.fixed_particles >= 1, "resample.fixed_particles must be >= 1"),
        (0 <= rs.alpha_slow < 1 and 0 <= rs.alpha_fast < 1, "resample.alpha_slow/alpha_fast must be in [0, 1)"),
        (rs.alpha_fast == 0 or rs.alpha_fast > rs.alpha_slow, "resample.alpha_fast must be > alpha_slow (augmented MCL)"),
        (i.cell_size > 0 and i.samples_per_cell >= 1 and len(i.heights) >= 1, "init: bad grid"),
        (cfg.motion.sigma_trans >= 0 and cfg.motion.sigma_rot >= 0, "motion noise must be >= 0"),
        (len(cfg.patch_grid) == 2 and min(cfg.patch_grid) >= 1, "patch_grid must be (cols, rows) >= 1"),
        (cfg.refine.n_views >= 1, "refine.n_views must be >= 1"),
        (cfg.refine.frames in ("all", "last"), "refine.frames must be 'all' or 'last'"),
        (cfg.refine.semantic_tolerance >= 0, "refine.semantic_tolerance must be >= 0"),
    ]
    P = MAX_PARTICLES
    checks += [
        (rs.max_particles <= P, f"resample.max_particles must be <= {P} (MAX_PARTICLES)"),
        (rs.fixed_particles <= P, f"resample.fixed_particles must be <= {P} (MAX_PARTICLES)"),
        (0 <= rs.inject_count <= P, f"resample.inject_count must be in 0..{P}"),
        (rs.inject_every >= 1, "resample.inject_every must be >= 1"),
        (r.reinit_count is None or 1 <= r.reinit_count <= P, f"rounds.reinit_count must be None or in 1..{P}"),
        (1 <= cfg.display_cap <= P, f"display_cap must be in 1..{P}"),
        (i.cell_size >= MIN_CELL_SIZE, f"init.cell_size must be >= {MIN_CELL_SIZE} m"),
        (i.samples_per_cell <= 1000 and len(i.heights) <= 64, "init: at most 1000 samples per cell and 64 heights"),
        (i.clearance >= 0, "init.clearance must be >= 0"),
        (len(r.strides) <= MAX_ROUNDS, f"rounds.strides: at most {MAX_ROUNDS} rounds"),
        (all(s <= MAX_STRIDE for s in r.strides), f"rounds.strides must be <= {MAX_STRIDE} pixels"),
        (all(y >= 0 for y in r.yaw_sigmas), "rounds.yaw_sigmas must be >= 0"),
        (r.reinit_modes <= 64, "rounds.reinit_modes must be <= 64"),
        (max(cfg.patch_grid) <= 512, "patch_grid must be at most 512 x 512"),
        (o.ssim_window <= 63, "observation.ssim_window must be <= 63"),
        (o.depth_cap > 0 and o.rgb_scale >= 0, "observation.depth_cap must be > 0 and rgb_scale >= 0"),
        (cfg.refine.n_views <= 64 and 1 <= cfg.refine.max_features <= 100_000,
         "refine: n_views must be <= 64 and max_features in 1..100000"),
        (cfg.refine.render_scale > 0 and cfg.refine.render_scale <= 4, "refine.render_scale must be in (0, 4]"),
        *_depth_refine_checks(cfg.depth_refine),
        (0 <= cfg.seed < 2 ** 32, "seed must be in [0, 2^32)"),
    ]
    bad = _non_finite(cfg)
    if bad:
        raise ConfigError(f"{bad} must be a finite number")
    for ok, msg in checks:
        if not ok:
            raise ConfigError(msg)


def _depth_refine_checks(d: DepthRefineConfig) -> list:
    return [
        (d.order in ("before_pnp", "after_pnp"), "depth_refine.order must be 'before_pnp' or 'after_pnp'"),
        (0 <= d.frames <= 1000, "depth_refine.frames must be in 0..1000"),
        (1 <= d.points_per_frame <= 100_000, "depth_refine.points_per_frame must be in 1..100000"),
        (0 <= d.min_depth < d.max_depth, "depth_refine: need 0 <= min_depth < max_depth"),
        (d.edge_jump > 0 and 0 <= d.min_incidence < 1, "depth_refine: edge_jump must be > 0 and min_incidence in [0, 1)"),
        (d.map_spacing >= 0.005, "depth_refine.map_spacing must be >= 0.005 m"),
        (1 <= len(d.thresholds) <= 8 and all(t > 0 for t in d.thresholds), "depth_refine.thresholds: 1..8 values > 0"),
        (1 <= d.iterations <= 100, "depth_refine.iterations must be in 1..100"),
        (0 < d.normal_gate_deg <= 90, "depth_refine.normal_gate_deg must be in (0, 90]"),
        (d.surface_band >= 0 and d.object_band >= 0 and d.object_weight >= 0,
         "depth_refine: bands and object_weight must be >= 0"),
        (0 < d.min_eigen < 1, "depth_refine.min_eigen must be in (0, 1)"),
        (d.min_points >= 10 and d.inlier_threshold > 0, "depth_refine: min_points >= 10, inlier_threshold > 0"),
        (d.max_yaw_deg >= 0 and d.max_translation_m >= 0, "depth_refine: correction bounds must be >= 0"),
        (0 <= d.min_inliers <= 1 and 0 <= d.min_cost_drop < 1 and 0 <= d.min_frames_improved <= 1,
         "depth_refine: min_inliers and min_frames_improved in [0, 1], min_cost_drop in [0, 1)"),
        (d.semantic_tolerance >= 0, "depth_refine.semantic_tolerance must be >= 0"),
        (d.frame_yaw_prior >= 0, "depth_refine.frame_yaw_prior must be >= 0"),
    ]


def _non_finite(cfg: Any, prefix: str = "") -> str | None:
    """The dotted name of the first NaN or infinite float in a config, else None."""
    import math

    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if is_dataclass(v):
            bad = _non_finite(v, f"{prefix}{f.name}.")
            if bad:
                return bad
            continue
        for x in (v if isinstance(v, tuple) else (v,)):
            if isinstance(x, float) and not math.isfinite(x):
                return f"{prefix}{f.name}"
    return None


def parse_set_args(items: list[str] | None) -> dict[str, str]:
    """["a.b=1", ...] -> {"a.b": "1"} (CLI --set)."""
    out = {}
    for it in items or []:
        if "=" not in it:
            raise ConfigError(f"--set expects key=value, got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = v
    return out


_FIELD_DOCS: dict[str, str] | None = None
_FIELD_DOCS_LOCK = threading.Lock()


def field_docs() -> dict[str, str]:
    """Dotted field name -> its documentation (from the attribute docstrings in this file).

    Parsed once under a lock: CPython 3.11's ``ast.parse`` is not safe to run in several
    threads at once ("AST constructor recursion depth mismatch"), and every explorer viewer
    asks for the docs while others are being built."""
    global _FIELD_DOCS
    with _FIELD_DOCS_LOCK:
        if _FIELD_DOCS is None:
            _FIELD_DOCS = _parse_field_docs()
        return dict(_FIELD_DOCS)


def _parse_field_docs() -> dict[str, str]:
    import ast
    import inspect
    import sys

    src = ast.parse(inspect.getsource(sys.modules[__name__]))
    docs: dict[str, dict[str, str]] = {}
    for node in src.body:
        if isinstance(node, ast.ClassDef):
            d = {}
            body = node.body
            for a, b in zip(body, body[1:]):
                if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(getattr(b, "value", None), ast.Constant):
                    d[a.target.id] = " ".join(str(b.value.value).split())
            docs[node.name] = d
    out = {}
    groups = {"init": "InitConfig", "motion": "MotionConfig", "observation": "ObservationConfig",
              "resample": "ResampleConfig", "rounds": "RoundConfig", "refine": "RefineConfig",
              "depth_refine": "DepthRefineConfig"}
    for g, cls in groups.items():
        for k, v in docs.get(cls, {}).items():
            out[f"{g}.{k}"] = v
    for k, v in docs.get("LocalizerConfig", {}).items():
        out[k] = v
    return out
