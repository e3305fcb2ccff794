"""The colour score is SSIM clipped to [0, 1], as the paper defines it (docs/architecture.md,
observation.py): an anti-correlated render scores 0, not a negative value, in both backends."""

import numpy as np
import pytest

from sg2loc.core.geometry import Intrinsics, ray_bundle
from sg2loc.core.observation import FrameObservation, ssim_score, ssim_score_torch


def _obs(rgb: np.ndarray) -> FrameObservation:
    rows, cols = rgb.shape[:2]
    b = ray_bundle(Intrinsics(100, 100, cols - 0.5, rows - 0.5, 2 * cols, 2 * rows), 2, (1, 1))
    return FrameObservation(bundle=b, sims=np.zeros((1, 1), np.float32), pred=np.zeros(1, np.int32),
                            pred_sim=np.ones(1, np.float32), valid=np.ones(1, bool), depth=None,
                            rgb=rgb, ssim_gray=False)


@pytest.fixture(scope="module")
def inverted():
    """A random query and its photographic negative (raw mean SSIM -0.975)."""
    q = np.random.default_rng(0).random((16, 16, 3)).astype(np.float32)
    return _obs(q), (1.0 - q)[None], np.ones((1, 16, 16), bool)


def test_negative_ssim_scores_zero(inverted):
    obs, render, hit = inverted
    assert ssim_score(render, hit, obs, 7)[0] == 0.0


def test_negative_ssim_scores_zero_torch(inverted):
    obs, render, hit = inverted
    assert ssim_score_torch(render, hit, obs, 7, device="cpu")[0] == 0.0


def test_clip_keeps_a_positive_score(inverted):
    """Only the negative side is cut: a noisy render keeps its SSIM in (0, 1)."""
    obs, _, hit = inverted
    noise = np.random.default_rng(1).normal(0, 0.2, obs.rgb.shape).astype(np.float32)
    noisy = (obs.rgb + noise)[None]
    s_np = ssim_score(noisy, hit, obs, 7)[0]
    s_t = ssim_score_torch(noisy, hit, obs, 7, device="cpu")[0]
    assert 0.0 < s_np < 1.0 and s_t == pytest.approx(s_np, abs=1e-4)
