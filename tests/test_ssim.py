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


# ------------------------------------------------------------------------------------------
# An independent reference: scikit-image's structural_similarity computes the same formula.
# Matching settings: a box window (gaussian_weights=False) of 7, the sample-variance correction
# w²/(w²-1) (use_sample_covariance=True), C1 = (0.01 R)², C2 = (0.03 R)² with R = data_range = 1,
# the valid region (skimage filters with reflection, so its border windows, pad = 3, are cropped
# here, as it crops them itself for its mean), the channel mean; computed in float64. On top of
# its map, ours leaves out the windows that hold a miss and clips the mean to [0, 1]; the
# reference does that with scipy's minimum filter, its own way.

WIN = 7
TOL = 1e-6  # float32 rounding: the largest difference measured is 9e-8 (values near 0.5 - 1)


def _skimage_score(render: np.ndarray, hit: np.ndarray, query: np.ndarray, **settings) -> np.ndarray:
    from scipy.ndimage import minimum_filter
    from skimage.metrics import structural_similarity

    kw = dict(win_size=WIN, data_range=1.0, gaussian_weights=False, use_sample_covariance=True, K1=0.01, K2=0.03)
    kw.update(settings)
    h = WIN // 2
    out = []
    for x, m in zip(render, hit):
        _, smap = structural_similarity(x.astype(np.float64), query.astype(np.float64), channel_axis=-1,
                                        full=True, **kw)
        smap = smap[h:-h, h:-h].mean(-1)
        no_miss = minimum_filter(m.astype(np.uint8), size=WIN, mode="constant", cval=0)[h:-h, h:-h] > 0
        out.append(np.clip(smap[no_miss].mean(), 0.0, 1.0) if no_miss.any() else 0.0)
    return np.array(out)


@pytest.fixture(scope="module")
def against_skimage():
    """A random query (18 x 32, RGB; the ray grid of a 320 x 180 camera at stride 10) and nine
    renders: the query under noise of different strengths (SSIM from about 0.5 to 1), with
    scattered misses, and one with no window free of misses (score 0)."""
    pytest.importorskip("skimage")
    rng = np.random.default_rng(7)
    b = ray_bundle(Intrinsics(300, 300, 159.5, 89.5, 320, 180), 10, (16, 9))
    q = rng.random((b.rows, b.cols, 3)).astype(np.float32)
    n = 9
    noise = rng.normal(0, 1, (n, 1, 1, 1)) * rng.normal(0, 0.3, (n, b.rows, b.cols, 3))
    render = np.clip(q[None] + noise, 0, 1).astype(np.float32)
    hit = rng.random((n, b.rows, b.cols)) > 0.01
    hit[-1, :, ::WIN - 1] = False  # every window of the last render holds a miss
    obs = FrameObservation(bundle=b, sims=np.zeros((b.n_patches, 1), np.float32),
                           pred=np.zeros(b.n_patches, np.int32), pred_sim=np.ones(b.n_patches, np.float32),
                           valid=np.ones(b.n_patches, bool), depth=None, rgb=q, ssim_gray=False)
    ref = _skimage_score(render, hit, q)
    assert np.ptp(ref[:-1]) > 0.3 and ref[:-1].min() > 0.2 and ref[-1] == 0.0  # the test means something
    return obs, render, hit, ref


def test_numpy_ssim_matches_skimage(against_skimage):
    obs, render, hit, ref = against_skimage
    assert np.abs(ssim_score(render, hit, obs, WIN) - ref).max() < TOL


def test_torch_ssim_matches_skimage(against_skimage):
    obs, render, hit, ref = against_skimage
    assert np.abs(ssim_score_torch(render, hit, obs, WIN, device="cpu") - ref).max() < TOL


def test_numba_ssim_matches_skimage(against_skimage):
    from sg2loc.core import kernels
    from sg2loc.core.observation import _box

    if not kernels.load():
        pytest.skip("numba not importable")
    obs, render, hit, ref = against_skimage
    n, rows, cols, C = render.shape
    my = _box(obs.rgb[None], WIN)[0]
    syy = (_box((obs.rgb * obs.rgb)[None], WIN)[0] - my * my) * (WIN * WIN / (WIN * WIN - 1.0))
    mesh = np.where(hit, 0, -1).reshape(n, rows * cols).astype(np.int32)
    got = np.empty(n, np.float32)
    kernels.ssim_scores(mesh, np.zeros((1, C), np.float32), render.reshape(n, rows * cols, C), False, rows, cols,
                        np.ascontiguousarray(obs.rgb), np.ascontiguousarray(np.moveaxis(my, -1, 0)),
                        np.ascontiguousarray(np.moveaxis(syy, -1, 0)), WIN, got)
    assert np.abs(got - ref).max() < TOL


@pytest.mark.parametrize("changed", [dict(use_sample_covariance=False), dict(K2=0.031), dict(K1=0.1),
                                     dict(gaussian_weights=True, sigma=1.5)])
def test_the_skimage_check_can_fail(against_skimage, changed):
    """Each setting matters: with one changed, the reference moves by far more than TOL."""
    obs, render, hit, ref = against_skimage
    other = _skimage_score(render, hit, obs.rgb, **changed)
    assert np.abs(other - ssim_score(render, hit, obs, WIN)).max() > 20 * TOL
