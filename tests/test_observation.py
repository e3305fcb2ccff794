import numpy as np
import pytest

from sg2loc.core.config import ObservationConfig
from sg2loc.core.encoders import PatchEmbeddings
from sg2loc.core.geometry import Intrinsics, ray_bundle
from sg2loc.core.observation import (FrameObservation, combine, depth_score, prepare_frame, s_max_of,
                                sample_depth, semantic_score, ssim_score)

K = Intrinsics(100, 100, 31.5, 15.5, 64, 32)


def _obs(bundle, pred, pred_sim, depth=None, rgb=None, valid=None, sims=None):
    P = len(pred)
    return FrameObservation(bundle=bundle, sims=sims if sims is not None else np.zeros((P, 3), np.float32),
                            pred=np.asarray(pred, np.int32), pred_sim=np.asarray(pred_sim, np.float32),
                            valid=np.ones(P, bool) if valid is None else valid, depth=depth,
                            rgb=rgb if rgb is not None else np.zeros((bundle.rows, bundle.cols, 3), np.float32),
                            ssim_gray=False)


def test_semantic_score_hand_computed():
    b = ray_bundle(K, 8, (4, 1))
    obs = _obs(b, pred=[0, 1, 2, -1], pred_sim=[1.9, 1.5, 1.2, 0.0])
    labels = np.array([[0, 1, 2, -1],    # three matches: (1.9 + 1.5 + 1.2) / 4
                       [0, 2, -1, 2],    # one match: 1.9 / 4
                       [-1, -1, -1, -1]])
    s = semantic_score(labels, obs)
    assert s == pytest.approx([4.6 / 4, 1.9 / 4, 0.0])
    assert s.max() <= 2.0


def test_semantic_full_distribution_variant():
    b = ray_bundle(K, 8, (2, 1))
    sims = np.array([[0.9, 0.1], [0.2, 0.5]], np.float32)
    obs = _obs(b, pred=[0, 1], pred_sim=[1.9, 1.5], sims=sims)
    s = semantic_score(np.array([[1, 1]]), obs, top1=False)
    assert s == pytest.approx([(1.1 + 1.5) / 2])


def test_depth_score_modes():
    b = ray_bundle(K, 16, (1, 1))  # 4 x 2 rays
    qd = np.array([1.0, 2.0, np.nan, 1.5, 1.0, 1.0, 1.0, 1.0], np.float32)
    obs = _obs(b, [0], [1.0], depth=qd)
    zf = b.z_factor
    z = np.array([1.1, 2.0, 5.0, 1.5, 1.0, 1.0, 1.0, np.inf])  # render Z; last ray misses
    ranges = (z / zf)[None, :].astype(np.float32)
    paper = depth_score(ranges, obs, ObservationConfig())
    # errors on supported rays: 0.1, 0, 0, 0, 0, 0, miss -> cap 0.5 => mean 0.6 / 7
    assert paper[0] == pytest.approx(1 - 0.6 / 7, abs=1e-5)
    ref = depth_score(ranges, obs, ObservationConfig(depth_mode="reference"))
    assert ref[0] == pytest.approx(2 * (1 - (0.6 / 7) / 0.5), abs=1e-5)
    far = depth_score(ranges + 3.0, obs, ObservationConfig())
    assert far[0] < 0  # the paper's score is unbounded below


def test_sample_depth_uses_depth_intrinsics():
    """Regression for docs/reference.md, B4: depth at another resolution is sampled where the ray is."""
    rgbK = Intrinsics(100, 100, 63.5, 31.5, 128, 64)
    dK = rgbK.scaled(32, 16)
    yy, xx = np.mgrid[0:16, 0:32]
    depth = (1.0 + xx * 0.1).astype(np.float32)  # depth grows to the right
    depth[0:4, 0:4] = 0  # a hole
    b = ray_bundle(rgbK, 16, (1, 1))
    qd = sample_depth(depth, dK, b)
    u_d = dK.fx * b.dirs_cam[:, 0] / b.dirs_cam[:, 2] + dK.cx
    ok = np.isfinite(qd)
    assert np.allclose(qd[ok], 1.0 + 0.1 * u_d[ok], atol=0.06)
    assert not np.isfinite(qd[0])  # the ray over the hole has no depth


def test_ssim_identical_and_constant():
    b = ray_bundle(Intrinsics(100, 100, 15.5, 15.5, 32, 32), 2, (1, 1))  # 16 x 16 rays
    rng = np.random.default_rng(0)
    q = rng.random((16, 16, 3)).astype(np.float32)
    obs = _obs(b, [0], [1.0], rgb=q)
    hit = np.ones((1, 16, 16), bool)
    assert ssim_score(q[None], hit, obs, 7)[0] == pytest.approx(1.0, abs=1e-4)
    a, c = 0.3, 0.6
    obs_c = _obs(b, [0], [1.0], rgb=np.full((16, 16, 3), c, np.float32))
    s = ssim_score(np.full((1, 16, 16, 3), a, np.float32), hit, obs_c, 7)[0]
    C1 = 0.01 ** 2
    assert s == pytest.approx((2 * a * c + C1) / (a * a + c * c + C1), abs=1e-4)
    # Misses are excluded: a render that is right where it hits scores 1 whatever its misses.
    miss = hit.copy()
    miss[0, :, :8] = False
    render = q[None].copy()
    render[0, :, :8] = 0
    assert ssim_score(render, miss, obs, 7)[0] == pytest.approx(1.0, abs=1e-4)
    assert ssim_score(render, np.zeros_like(hit), obs, 7)[0] == 0.0


def test_combined_likelihood_paper():
    cfg = ObservationConfig()
    assert s_max_of(cfg, has_depth=True) == 4.0
    assert s_max_of(cfg, has_depth=False) == 3.0
    s, ll, smax = combine(np.array([2.0, 1.0]), np.array([1.0, 0.5]), np.array([1.0, 0.5]), cfg)
    assert smax == 4.0 and s.tolist() == [4.0, 2.0]
    assert ll == pytest.approx([0.0, -(2.0 ** 2) / (2 * 0.2 ** 2)])
    ref = ObservationConfig(sigma=0.6, s_max=6.0, depth_mode="reference", rgb_scale=2.0)
    s, ll, smax = combine(np.array([2.0]), np.array([2.0]), np.array([2.5]), ref)
    assert smax == 6.0 and s[0] == 6.0  # clipped to s_max
    off = ObservationConfig(lambda_depth=0.0, lambda_rgb=0.0)
    assert s_max_of(off, True) == 2.0


def test_prepare_frame_rejects_grid_mismatch():
    b = ray_bundle(K, 8, (4, 2))
    emb = PatchEmbeddings(np.eye(4, 3, dtype=np.float32), np.ones(4, bool), (4, 1))
    with pytest.raises(ValueError, match="patch grids differ"):
        prepare_frame(emb, np.eye(3, dtype=np.float32), b, np.zeros((32, 64, 3), np.uint8), None, None,
                      ObservationConfig())


def test_unit_rgb_table_matches_division():
    """The uint8 table gives exactly float32(v) / 255 (bit for bit), on a strided crop too;
    other dtypes take the division."""
    from sg2loc.core.observation import unit_rgb

    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    img[0, :3] = [[0, 0, 0], [255, 255, 255], [1, 128, 254]]
    for a in (img, img[2:30, 5:41], np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, 2)):
        got = unit_rgb(a)
        want = np.asarray(a, np.float32) / 255.0
        assert got.dtype == np.float32 and got.shape == a.shape
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    f = img.astype(np.float64)
    assert np.array_equal(unit_rgb(f), np.asarray(f, np.float32) / 255.0)
