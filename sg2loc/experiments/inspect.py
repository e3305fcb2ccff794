"""Why did a pose score what it scored? One pose against one query frame, term by term.

:func:`inspect_pose` ray-casts the coarse map from a single ``world_from_cam`` pose at the
ray bundle of a round and returns what the observation model compares with the query: the
rendered patch labels, the rendered Z-depth and colour at the rays, and the per-term scores
(semantic, depth, SSIM colour, the weighted sum and the log-likelihood), computed with the
public functions of :mod:`sg2loc.core.observation` (the same code the filter scores particles
with). It works for any pose: a particle, the MLE, or the ground truth, so one can see why GT
scored lower than a wrong winner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sg2loc.core.observation import Scores, score_poses


@dataclass(frozen=True, eq=False)
class PoseInspection:
    """The observation model's view of one pose at one frame (all arrays are copies)."""

    frame: int
    round: int
    stride: int
    labels: np.ndarray  #: (patch_rows, patch_cols) rendered instance ids (0 = none / mixed)
    predicted: np.ndarray  #: (patch_rows, patch_cols) the encoder's instance ids for the query
    agree: int  #: patches whose rendered label equals the (valid) prediction
    valid: int  #: patches with a valid prediction
    depth: np.ndarray  #: (rows, cols) float32 rendered Z-depth (m) at the rays, nan on a miss
    query_depth: np.ndarray | None  #: (rows, cols) float32 query Z-depth at the rays, nan = none
    rgb: np.ndarray  #: (rows, cols, 3) float32 rendered colour in [0, 1] at the rays
    query_rgb: np.ndarray  #: (rows, cols, C) float32 query colour area-averaged to the ray cells
    semantic: float
    depth_score: float | None  #: None when the term is off or the frame has no depth
    rgb_score: float | None  #: None when the term is off
    combined: float  #: λ-weighted sum of the terms
    s_max: float
    log_likelihood: float

    def as_dict(self) -> dict:
        """The scalar part, JSON-ready."""
        f = lambda v: None if v is None else float(v)  # noqa: E731
        return {"frame": self.frame, "round": self.round, "stride": self.stride,
                "semantic": f(self.semantic), "depth": f(self.depth_score), "rgb": f(self.rgb_score),
                "combined": f(self.combined), "s_max": f(self.s_max),
                "log_likelihood": f(self.log_likelihood), "agree": int(self.agree), "valid": int(self.valid)}


def inspect_pose(localizer, world_from_cam: np.ndarray, frame: int, round_: int) -> PoseInspection:
    """Score one pose (4, 4) against query frame ``frame`` at round ``round_``'s ray bundle.

    ``localizer`` is a :class:`sg2loc.core.localizer.Localizer` (its scene, window, encoder and
    config). The scores equal those the filter gives a particle at that pose (same functions).
    """
    loc = localizer
    cfg = loc.config.observation
    T = np.asarray(world_from_cam, np.float32).reshape(1, 4, 4)
    obs = loc.observation(int(frame), int(round_))
    b = obs.bundle
    scores: Scores
    scores, labels = score_poses(loc.caster, T, obs, cfg, loc.n_objects, keep_labels=True)
    hits = loc.caster.cast(T, b, rgb=True)
    ids = loc.scene.instance_ids
    lab = labels[0]
    lab_ids = np.where(lab >= 0, ids[np.maximum(lab, 0)], 0).reshape(b.patch_rows, b.patch_cols)
    pred_ids = np.where(obs.pred >= 0, ids[np.maximum(obs.pred, 0)], 0).reshape(b.patch_rows, b.patch_cols)
    valid = obs.pred >= 0
    agree = int(((lab == obs.pred) & valid & (lab >= 0)).sum())
    rng = hits.range[0]
    z = np.where(np.isfinite(rng), rng * b.z_factor, np.nan).astype(np.float32).reshape(b.rows, b.cols)
    qd = None if obs.depth is None else np.asarray(obs.depth, np.float32).reshape(b.rows, b.cols).copy()
    rgb = np.asarray(hits.rgb[0], np.float32).reshape(b.rows, b.cols, 3).copy()

    def one(a):
        return None if a is None else float(a[0])

    return PoseInspection(
        frame=int(frame), round=int(round_), stride=int(b.stride), labels=lab_ids, predicted=pred_ids,
        agree=agree, valid=int(valid.sum()), depth=z, query_depth=qd, rgb=rgb,
        query_rgb=np.asarray(obs.rgb, np.float32).copy(), semantic=float(scores.semantic[0]),
        depth_score=one(scores.depth), rgb_score=one(scores.rgb), combined=float(scores.combined[0]),
        s_max=float(scores.s_max), log_likelihood=float(scores.log_likelihood[0]))


def likelihood_rank(log_likelihood: float, particle_log_likelihoods: np.ndarray | None) -> tuple[int, int] | None:
    """(rank, N): 1 + the number of particles whose log-likelihood beats ``log_likelihood``.
    None when the particles' scores are unknown (a snapshot that is not an update)."""
    if particle_log_likelihoods is None:
        return None
    a = np.asarray(particle_log_likelihoods, float)
    return int((a > log_likelihood).sum()) + 1, int(len(a))
