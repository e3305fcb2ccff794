"""Coarse-to-fine SG2Loc localization as a steppable state machine emitting frozen snapshots.

``Localizer.step(state) -> (state', snapshot)`` is a pure function of the explicit state (its
particles, its phase and the serialised state of its ``np.random.Generator``): calling it
twice on the same state gives the same result, so any snapshot's state can be resumed, also
with another config (``Localizer(..., config=changed).step(snapshot.state)``).

Phases of round r over a window of L frames (paper Sec. 3.5, Fig. 3):
``init`` (round 0: uniform over the floor; round r > 0: ``reinit`` in a cube around the previous
round's MLE brought back to the first frame through the odometry), then for each frame k:
``predict`` (k > 0, odometry motion + noise), ``update`` (frame 0 is scored too; docs/reference.md,
B8) and ``resample`` (KLD, not after the last frame, whose weights give the round's MLE).
After the last round: ``refine`` (the depth refinement and PnP, in ``depth_refine.order``; each
stage is optional) and ``done``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Iterator

import numpy as np

from . import kernels
from .config import LocalizerConfig
from .depth_refine import DepthRefineSummary, refine_depth_window
from .encoders import PatchEmbeddings, PatchEncoder
from .filter import (ParticleSet, ResampleInfo, init_box_in_scene, init_uniform, inject, kld_resample,
                     logsumexp, near_pose, predict, top_modes, update)
from .geometry import (Intrinsics, RayBundle, gravity_in_camera, oplus, pose_errors,
                       pose_from_state, ray_bundle, relative_motion, tilt_from_gravity)
from .observation import FrameObservation, Scores, prepare_frame, score_poses, score_poses_cascade
from .raycast import patch_labels
from .refine import RefineSummary, refine_window
from .scene import SceneGraph

PHASES = ("init", "reinit", "predict", "update", "resample", "refine", "done")
_PHASE_STEPS = {phase: f"_step_{phase}" for phase in PHASES}  #: phase -> the Localizer method running it


@dataclass(frozen=True, eq=False)
class QueryWindow:
    """The frames of one query sequence window, as the localizer may use them.

    GT poses are only for snapshots and evaluation; the filter reads odometry and gravity.
    """

    frames: tuple  #: Frame objects (datasets.native.Frame)
    keys: tuple[str, ...]  #: encoder keys, e.g. "scene/seq/000012"
    intrinsics: Intrinsics
    depth_intrinsics: Intrinsics | None
    map_from_query: np.ndarray = field(default_factory=lambda: np.eye(4))  #: (4, 4) GT -> map frame

    def __len__(self) -> int:
        return len(self.frames)

    def motion(self, k: int) -> np.ndarray:
        """4-DoF odometry motion (4,) from frame k-1 to frame k."""
        return relative_motion(self.frames[k - 1].odom_from_cam, self.frames[k].odom_from_cam)

    def motion_between(self, a: int, b: int) -> np.ndarray:
        return relative_motion(self.frames[a].odom_from_cam, self.frames[b].odom_from_cam)

    def tilt(self, k: int) -> np.ndarray:
        """(3, 3) tilt of frame k from the gravity direction in its camera frame (odometry/IMU)."""
        return tilt_from_gravity(gravity_in_camera(self.frames[k].odom_from_cam))

    def gt(self, k: int) -> np.ndarray | None:
        T = self.frames[k].world_from_cam_gt
        return None if T is None else self.map_from_query @ T


@dataclass(frozen=True, eq=False)
class FilterState:
    """Everything the next step depends on. Immutable: steps return new states."""

    round: int
    frame: int  #: window index of the current frame (-1 before the first update)
    next_phase: str
    particles: ParticleSet | None
    rng_state: dict
    step_index: int = 0
    round_mles: tuple = ()  #: (4, 4) MLE at the last frame of each finished round
    frame_mles: tuple = ()  #: (round, frame, (4, 4)) MLE after every update
    last_scores: Scores | None = None  #: scores of the last update (aligned with particles)
    last_resample: ResampleInfo | None = None
    refine: RefineSummary | None = None
    final_pose: np.ndarray | None = None
    depth_refine: DepthRefineSummary | None = None  #: the depth refinement's outcome
    round_particles: tuple = ()  #: particle count per update (all rounds)
    w_slow: float = 0.0  #: augmented MCL: slow average of the mean measurement likelihood
    w_fast: float = 0.0  #: augmented MCL: fast average
    injected: int = 0  #: random particles injected by the last resample (augmented MCL or inject_count)
    round_modes: tuple = ()  #: (xyz (3,) at frame 0, yaw at frame 0, mass) modes of this round so far (mode_pool "round")
    round_seeds: tuple = ()  #: (centre (3,) at frame 0, yaw, mass, particles) of each mode this round was re-initialised around, heaviest first

    @property
    def done(self) -> bool:
        return self.next_phase == "done" and self.final_pose is not None


@dataclass(frozen=True, eq=False)
class Snapshot:
    """What one phase did, for the CLI, API and viewer (display copies, capped)."""

    step: int
    round: int
    n_rounds: int
    frame: int
    phase: str
    stride: int
    n_particles: int
    ess: float
    entropy: float
    xyz: np.ndarray  #: (M, 3) float32 displayed particles (highest weight first), M <= cap
    yaw: np.ndarray  #: (M,) float32
    weight: np.ndarray  #: (M,) float32 normalised weights of the displayed particles
    score_semantic: np.ndarray | None  #: (M,) per-term scores of the displayed particles
    score_depth: np.ndarray | None
    score_rgb: np.ndarray | None
    mle_pose: np.ndarray | None  #: (4, 4) world_from_cam of the MLE at this frame
    gt_pose: np.ndarray | None
    pos_error: float | None
    rot_error: float | None
    kld_bins: int | None
    predicted_labels: np.ndarray | None  #: (rows, cols) instance ids predicted by the encoder
    rendered_labels_mle: np.ndarray | None  #: (rows, cols) instance ids ray-cast at the MLE
    rendered_labels_gt: np.ndarray | None
    box: tuple | None  #: (centre (3,), edge) of the round's search cube, when re-initialised
    timings: dict  #: seconds per stage of this step
    state: FilterState = field(repr=False)
    refine: RefineSummary | None = None
    depth_refine: DepthRefineSummary | None = None

    @property
    def done(self) -> bool:
        return self.phase == "done"


def check_strides(config: LocalizerConfig, intrinsics: Intrinsics) -> None:
    """One-line ValueError when a round's stride (or the cascade's) leaves no ray on the image,
    so a bad config is refused when it is given, not at the first update of that round."""
    if config.patch_centre_rays:
        return
    strides = list(config.rounds.strides)
    if config.rounds.cascade_stride is not None:
        strides.append(config.rounds.cascade_stride)
    for s in strides:
        if intrinsics.width // int(s) < 1 or intrinsics.height // int(s) < 1:
            raise ValueError(f"rounds.strides: stride {s} is larger than the "
                             f"{intrinsics.width}x{intrinsics.height} image")


class Localizer:
    """SG2Loc over one query window against one map."""

    def __init__(self, scene: SceneGraph, window: QueryWindow, encoder: PatchEncoder,
                 config: LocalizerConfig | None = None):
        if len(window) < 1:
            raise ValueError("a query window needs at least one frame")
        self.scene = scene
        self.window = window
        self.config = config or LocalizerConfig()
        check_strides(self.config, window.intrinsics)
        self.encoder = encoder
        self._emb: dict[int, PatchEmbeddings] = {}
        self._obs: dict[tuple[int, int], FrameObservation] = {}
        self.n_objects = len(scene.objects)
        self.caster = scene.caster
        if self.config.observation.kernels == "numba":  # compile / load while the frame is prepared
            kernels.warm_up_in_background()

    # ---- configuration-dependent caches ---------------------------------------------------
    @property
    def n_rounds(self) -> int:
        return len(self.config.rounds.strides)

    def with_config(self, config: LocalizerConfig) -> "Localizer":
        """A localizer on the same data with another config (encoder outputs are reused)."""
        other = Localizer(self.scene, self.window, self.encoder, config)
        if tuple(config.patch_grid) == tuple(self.config.patch_grid):
            other._emb = self._emb
        return other

    def bundle(self, round_: int) -> RayBundle:
        intr, grid = self.window.intrinsics, tuple(self.config.patch_grid)
        if self.config.patch_centre_rays:
            cols, rows = grid
            return ray_bundle(intr, min(intr.width // cols, intr.height // rows), grid)
        return ray_bundle(intr, int(self.config.rounds.strides[round_]), grid)

    def embeddings(self, k: int) -> PatchEmbeddings:
        if k not in self._emb:
            self._emb[k] = self.encoder.encode(self.window.frames[k], self.window.keys[k])
        return self._emb[k]

    def observation(self, k: int, round_: int) -> FrameObservation:
        return self._observation(k, self.bundle(round_))

    def observation_at(self, k: int, stride: int) -> FrameObservation:
        """Frame k's observation at a given stride (the cascade's coarse pass)."""
        return self._observation(k, ray_bundle(self.window.intrinsics, int(stride), tuple(self.config.patch_grid)))

    def _observation(self, k: int, b: RayBundle) -> FrameObservation:
        key = (k, b.stride)
        if key not in self._obs:
            f = self.window.frames[k]
            self._obs[key] = prepare_frame(self.embeddings(k), self.scene.embeddings, b, f.rgb,
                                           f.depth, self.window.depth_intrinsics, self.config.observation)
        return self._obs[key]

    # ---- running ------------------------------------------------------------------------
    def initial_state(self, seed: int | None = None) -> FilterState:
        rng = np.random.default_rng(self.config.seed if seed is None else seed)
        return FilterState(round=0, frame=-1, next_phase="init", particles=None,
                           rng_state=rng.bit_generator.state)

    def run(self, seed: int | None = None, state: FilterState | None = None) -> Iterator[Snapshot]:
        """Yield a snapshot per phase until done."""
        state = state or self.initial_state(seed)
        while True:
            state, snap = self.step(state)
            yield snap
            if snap.done:
                return

    def localize(self, seed: int | None = None) -> Snapshot:
        """Run to the end; the ``done`` snapshot."""
        snap = None
        for snap in self.run(seed):
            pass
        return snap

    def step(self, state: FilterState) -> tuple[FilterState, Snapshot]:
        """Run the next phase of ``state``. Pure: ``state`` is not modified."""
        phase = state.next_phase
        if phase not in _PHASE_STEPS:
            raise ValueError(f"unknown phase {phase!r}")
        rng = np.random.default_rng()
        rng.bit_generator.state = state.rng_state
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        new, scores, box = getattr(self, _PHASE_STEPS[phase])(state, rng, timings)
        timings["total"] = time.perf_counter() - t0
        new = replace(new, rng_state=rng.bit_generator.state, step_index=state.step_index + 1)
        return new, self._snapshot(new, phase, scores, box, timings)

    # ---- one function a phase: (state, rng, timings) -> (state', scores | None, search box | None)
    def _step_done(self, state: FilterState, rng: np.random.Generator, timings: dict):
        return state, None, None

    def _step_init(self, state: FilterState, rng: np.random.Generator, timings: dict):
        return self._start_round(state, init_uniform(self.scene, self.config.init, rng)), None, None

    def _step_reinit(self, state: FilterState, rng: np.random.Generator, timings: dict):
        ps, box, seeds = self._reinit(state, rng)
        return replace(self._start_round(state, ps), round_seeds=seeds), None, box

    def _start_round(self, state: FilterState, ps: ParticleSet) -> FilterState:
        return replace(state, frame=0, particles=ps, next_phase="update", last_scores=None,
                       last_resample=None, w_slow=0.0, w_fast=0.0, injected=0, round_modes=(), round_seeds=())

    def _step_predict(self, state: FilterState, rng: np.random.Generator, timings: dict):
        k = state.frame + 1
        ps = predict(state.particles, self.window.motion(k), self.config.motion, rng)
        return replace(state, frame=k, particles=ps, next_phase="update", last_scores=None), None, None

    def _step_update(self, state: FilterState, rng: np.random.Generator, timings: dict):
        cfg = self.config
        r, k = state.round, state.frame
        scores = self._score(state, timings)
        ps = update(state.particles, scores.log_likelihood)
        mle = self._poses_of(ps, [ps.mle_index], k)[0]
        nxt = self._phase_after_update(r, k)
        new = replace(state, particles=ps, next_phase=nxt, last_scores=scores,
                      frame_mles=state.frame_mles + ((r, k, mle),),
                      round_particles=state.round_particles + (len(ps),))
        if cfg.resample.alpha_slow > 0 or cfg.resample.alpha_fast > 0:
            new = replace(new, **self._recovery_averages(state, scores.log_likelihood))
        if self._pools_modes and r + 1 < self.n_rounds:
            new = replace(new, round_modes=self._pooled_modes(state.round_modes, ps, k))
        if k == len(self.window) - 1:  # the round ends: its MLE is that of the last frame
            new = replace(new, round_mles=state.round_mles + (mle,))
            if nxt == "reinit":
                new = replace(new, round=r + 1)
            elif nxt == "done":
                new = replace(new, final_pose=mle)
        return new, scores, None

    def _score(self, state: FilterState, timings: dict) -> Scores:
        """The observation scores of the particles at the current frame (timed in ``timings``)."""
        t0 = time.perf_counter()
        cfg, k = self.config, state.frame
        obs = self.observation(k, state.round)
        timings["prepare"] = time.perf_counter() - t0
        T = self._poses(state.particles, k)
        rc = cfg.rounds
        if rc.cascade_stride is not None and obs.bundle.stride < rc.cascade_stride:  # speed option
            return score_poses_cascade(self.caster, T, obs, self.observation_at(k, rc.cascade_stride),
                                       cfg.observation, self.n_objects, rc.cascade_keep,
                                       state.particles.log_w, timings=timings, mass=rc.cascade_mass)
        scores, _ = score_poses(self.caster, T, obs, cfg.observation, self.n_objects, timings=timings)
        return scores

    def _phase_after_update(self, r: int, k: int) -> str:
        if k < len(self.window) - 1:
            return "resample"
        if r + 1 < self.n_rounds:
            return "reinit"
        return "refine" if self.config.refine.enabled or self.config.depth_refine.enabled else "done"

    def _step_resample(self, state: FilterState, rng: np.random.Generator, timings: dict):
        rs = self.config.resample
        ps, info = kld_resample(state.particles, rs, rng)
        injected = 0
        k = state.frame
        if rs.inject_count > 0 and rs.inject_every > 0 and k > 0 and k % rs.inject_every == 0:
            ps = inject(ps, self.scene, rs.inject_count, self.config.init.heights, rng)
            injected += rs.inject_count
        ps, n_recovery, w_slow, w_fast = self._recovery_injection(state, ps, rng)
        new = replace(state, particles=ps, next_phase="predict", last_resample=info, last_scores=None,
                      w_slow=w_slow, w_fast=w_fast, injected=injected + n_recovery)
        return new, None, None

    def _recovery_injection(self, state: FilterState, ps: ParticleSet, rng: np.random.Generator):
        """Augmented MCL: inject max(0, 1 - w_fast / w_slow) of the particles at random (capped
        by resample.max_particles). -> (particles, injected count, w_slow, w_fast)."""
        rs = self.config.resample
        w_slow, w_fast = state.w_slow, state.w_fast
        if (rs.alpha_slow > 0 or rs.alpha_fast > 0) and w_slow > 0:
            n_rand = int(round(max(0.0, 1.0 - w_fast / w_slow) * len(ps)))
            n_rand = min(n_rand, max(rs.max_particles - len(ps), 0))
            if n_rand > 0:
                ps = inject(ps, self.scene, n_rand, self.config.init.heights, rng)
                return ps, n_rand, 0.0, 0.0  # as ROS AMCL: restart the averages after a recovery
        return ps, 0, w_slow, w_fast

    def _step_refine(self, state: FilterState, rng: np.random.Generator, timings: dict):
        pnp, depth, pose = self._refine(state)
        if depth is not None:
            timings["depth_refine"] = depth.seconds
        return replace(state, refine=pnp, depth_refine=depth, final_pose=pose, next_phase="done"), None, None

    def with_particles(self, state: FilterState, particles: ParticleSet, phase: str = "reinit",
                       box=None) -> tuple[FilterState, Snapshot]:
        """(state', snapshot) with the particle set replaced at the current frame (kidnap,
        global re-initialisation, a user's pose estimate); the next phase scores them there.
        Pure: ``state`` is not modified. Only during a round (not once it has ended). The
        round's pooled modes and seeds are dropped: they came from the particles replaced."""
        if state.next_phase in ("reinit", "refine", "done") or state.particles is None:
            raise ValueError(f"cannot replace the particles before a {state.next_phase!r} phase "
                             "(only during a round)")
        new = replace(state, frame=max(state.frame, 0), particles=particles, next_phase="update",
                      last_scores=None, last_resample=None, w_slow=0.0, w_fast=0.0, injected=0,
                      round_modes=(), round_seeds=(), step_index=state.step_index + 1)
        return new, self._snapshot(new, phase, None, box, {"total": 0.0})

    # ---- helpers ------------------------------------------------------------------------
    def _recovery_averages(self, state: FilterState, log_likelihood: np.ndarray) -> dict:
        """Augmented MCL: w_avg = Σ w_i L_i (the weighted mean measurement likelihood, the
        prior weights w_i), then w_slow += α_slow (w_avg - w_slow), w_fast likewise (the first
        update after a restart starts both at w_avg, as ROS AMCL)."""
        rs = self.config.resample
        w_avg = float(np.exp(logsumexp(state.particles.log_w + np.asarray(log_likelihood, float))))
        if state.w_slow <= 0.0:
            return {"w_slow": w_avg, "w_fast": w_avg}
        return {"w_slow": state.w_slow + rs.alpha_slow * (w_avg - state.w_slow),
                "w_fast": state.w_fast + rs.alpha_fast * (w_avg - state.w_fast)}

    def _poses_of(self, ps: ParticleSet, idx, k: int) -> np.ndarray:
        idx = np.asarray(idx)
        return pose_from_state(ps.xyz[idx], ps.yaw[idx], self.window.tilt(k))

    def _poses(self, ps: ParticleSet, k: int) -> np.ndarray:
        return pose_from_state(ps.xyz, ps.yaw, self.window.tilt(k))

    def back_to_first(self, xyz: np.ndarray, yaw: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Bring states at frame k back to frame 0 through the odometry (no GT)."""
        if k == 0:
            return np.asarray(xyz, float), np.asarray(yaw, float)
        return oplus(np.atleast_2d(xyz), np.atleast_1d(yaw), self.window.motion_between(k, 0))

    def _reinit(self, state: FilterState, rng: np.random.Generator):
        cfg, rc = self.config, self.config.rounds
        r = state.round
        prev = state.particles
        L = len(self.window)
        edge = float(rc.box_sizes[r - 1])
        ysig = float(rc.yaw_sigmas[r - 1])
        n = rc.reinit_count if rc.reinit_count is not None else len(prev)
        n = int(np.clip(n, cfg.resample.min_particles, cfg.resample.max_particles))
        if self._pools_modes and state.round_modes:
            pool = sorted(state.round_modes, key=lambda m: -m[2])[:rc.reinit_modes]
            xyz0 = np.array([m[0] for m in pool], float)
            yaw0 = np.array([m[1] for m in pool], float)
            mass = np.array([m[2] for m in pool], float)
        else:
            modes = top_modes(prev, rc.reinit_modes, rc.mode_separation, rc.mode_yaw_separation)
            idx = np.array([i for i, _ in modes])
            mass = np.array([m for _, m in modes])
            xyz0, yaw0 = self.back_to_first(prev.xyz[idx], prev.yaw[idx], L - 1)
        mass = mass / mass.sum()
        if len(mass) > 1:
            floor = n // (4 * len(mass))
            counts = np.maximum(floor, np.round(mass * n)).astype(int)
        else:
            counts = np.array([n])
        counts[0] += n - counts.sum()  # the heaviest mode absorbs the rounding
        counts = np.maximum(counts, 0)
        ps = init_box_in_scene(self.scene, xyz0, yaw0, counts, edge, ysig, rng)
        seeds = tuple((np.asarray(p, float).copy(), float(y), float(m), int(c))
                      for p, y, m, c in zip(xyz0, yaw0, mass, counts))
        return ps, (xyz0[0].copy(), edge), seeds

    def _pooled_modes(self, pool: tuple, ps: ParticleSet, k: int) -> tuple:
        """The round's mode list with the greedy modes of ``ps`` (frame k) merged in, each
        brought back to frame 0: a mode within the clustering radii of an entry replaces it
        only if heavier, else it is dropped; a mode near none is appended (the reference
        code's pass-wide list)."""
        rc = self.config.rounds
        modes = top_modes(ps, rc.reinit_modes, rc.mode_separation, rc.mode_yaw_separation)
        idx = np.array([i for i, _ in modes])
        xyz0, yaw0 = self.back_to_first(ps.xyz[idx], ps.yaw[idx], k)
        out = list(pool)
        for (_, mass), p, y in zip(modes, xyz0, yaw0):
            near = np.flatnonzero(near_pose(np.array([q for q, _, _ in out]).reshape(-1, 3),
                                            np.array([qy for _, qy, _ in out]), p, y,
                                            rc.mode_separation, rc.mode_yaw_separation))
            if not len(near):
                out.append((p.copy(), float(y), float(mass)))
            elif mass > out[near[0]][2]:
                out[near[0]] = (p.copy(), float(y), float(mass))
        return tuple(out)

    @property
    def _pools_modes(self) -> bool:
        """Whether non-final rounds pool their modes (rounds.mode_pool "round", > 1 mode)."""
        rc = self.config.rounds
        return rc.reinit_modes > 1 and rc.mode_pool == "round"

    def _refine(self, state: FilterState) -> tuple[RefineSummary | None, DepthRefineSummary | None, np.ndarray]:
        """The enabled refinement stages in ``depth_refine.order``, each from the pose the one
        before gave. -> (PnP summary, depth summary, final pose of the last frame)."""
        cfg = self.config
        pose = np.asarray(state.round_mles[-1], float)
        pnp = depth = None
        stages = ["depth", "pnp"] if cfg.depth_refine.order == "before_pnp" else ["pnp", "depth"]
        for stage in stages:
            if stage == "depth" and cfg.depth_refine.enabled:
                depth = refine_depth_window(self, pose)
                pose = depth.world_from_cam
            elif stage == "pnp" and cfg.refine.enabled:
                # PnP refines "the last round's MLE": hand it the pose so far in that slot
                pnp = refine_window(self, replace(state, round_mles=state.round_mles[:-1] + (pose,)))
                pose = pnp.world_from_cam
        return pnp, depth, pose

    def refine_with(self, state: FilterState, config: LocalizerConfig
                    ) -> tuple[RefineSummary | None, DepthRefineSummary | None, np.ndarray]:
        """The refine phase of ``state`` (its rounds finished) under ``config``'s refinement
        settings, e.g. an ablation's; the rounds are not re-run. Encoder outputs and query
        observations are shared when ``config`` scores as this one does. Pure."""
        if not state.round_mles:
            raise ValueError("refine_with needs a state whose rounds are finished")
        other = self.with_config(config)
        if config.observation == self.config.observation and other._emb is self._emb:
            other._obs = self._obs
        return other._refine(state)

    def _snapshot(self, st: FilterState, phase: str, scores: Scores | None, box, timings) -> Snapshot:
        cfg = self.config
        ps = st.particles
        k = max(st.frame, 0)
        rround = min(st.round, self.n_rounds - 1)
        if phase == "update" and st.frame == len(self.window) - 1 and st.next_phase == "reinit":
            rround = st.round - 1  # the update that closed a round belongs to it
        b = self.bundle(rround)
        order = np.argsort(-ps.log_w)[: cfg.display_cap] if ps is not None else np.zeros(0, int)
        w = ps.weights[order] if ps is not None else np.zeros(0)
        gt = self.window.gt(k)
        mle = None
        if phase in ("refine", "done") and st.final_pose is not None:
            mle = np.asarray(st.final_pose, float)
        elif ps is not None:
            mle = self._poses_of(ps, [ps.mle_index], k)[0].astype(float)
        pe = re = None
        if mle is not None and gt is not None:
            pe, re = pose_errors(mle, gt)
        # Patch labels (instance ids) of the query prediction and ray-cast at the MLE and GT.
        obs = self.observation(k, rround)
        ids = self.scene.instance_ids
        rows, cols = b.patch_rows, b.patch_cols
        pred = np.where(obs.pred >= 0, ids[np.maximum(obs.pred, 0)], 0).reshape(rows, cols)
        rend_mle = rend_gt = None
        poses = [p for p in (mle, gt) if p is not None]
        if poses:
            hits = self.caster.cast(np.stack(poses), b, rgb=False)
            lab = patch_labels(hits.mesh_index, b, self.n_objects, cfg.observation.patch_min_fraction)
            lab = np.where(lab >= 0, ids[np.maximum(lab, 0)], 0).reshape(len(poses), rows, cols)
            j = 0
            if mle is not None:
                rend_mle, j = lab[0], 1
            if gt is not None:
                rend_gt = lab[j]

        def sel(a):
            return None if a is None else np.asarray(a)[order].astype(np.float32)

        sc = scores
        return Snapshot(
            step=st.step_index, round=rround, n_rounds=self.n_rounds, frame=k, phase=phase,
            stride=b.stride, n_particles=0 if ps is None else len(ps),
            ess=0.0 if ps is None else ps.ess, entropy=0.0 if ps is None else ps.entropy,
            xyz=np.zeros((0, 3), np.float32) if ps is None else ps.xyz[order].astype(np.float32),
            yaw=np.zeros(0, np.float32) if ps is None else ps.yaw[order].astype(np.float32),
            weight=w.astype(np.float32),
            score_semantic=sel(sc.semantic) if sc else None, score_depth=sel(sc.depth) if sc else None,
            score_rgb=sel(sc.rgb) if sc else None,
            mle_pose=mle, gt_pose=gt, pos_error=pe, rot_error=re,
            kld_bins=st.last_resample.k_bins if (phase == "resample" and st.last_resample) else None,
            predicted_labels=pred, rendered_labels_mle=rend_mle, rendered_labels_gt=rend_gt,
            box=box, timings=timings, state=st, refine=st.refine, depth_refine=st.depth_refine)
