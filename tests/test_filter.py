import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from sg2loc.core.config import InitConfig, MotionConfig, ResampleConfig
from sg2loc.core.filter import (ParticleSet, init_uniform, kld_count, kld_resample, mode_mean, predict,
                           stratified_indices, top_modes, uniform, update)


@pytest.mark.parametrize("k,n", [(50, 352), (100, 643), (500, 2814), (1000, 5443), (2000, 10625)])
def test_kld_count_matches_fox(k, n):
    assert kld_count(k, 0.1, 1.96) == n


def test_kld_formula_by_hand():
    k, eps, z = 10, 0.05, 2.326
    a = 2 / (9 * 9)
    assert kld_count(k, eps, z) == int(np.ceil(9 / 0.1 * (1 - a + np.sqrt(a) * z) ** 3))
    assert kld_count(1, eps, z) == 1


@given(w=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=40), n=st.integers(1, 500), seed=st.integers(0, 99))
@settings(max_examples=150, deadline=None)
def test_stratified_counts_are_near_expectation(w, n, seed):
    w = np.asarray(w) + 1e-3
    idx = stratified_indices(w, n, np.random.default_rng(seed))
    counts = np.bincount(idx, minlength=len(w))
    expect = n * w / w.sum()
    assert counts.sum() == n
    # Stratified (unlike multinomial) keeps every count within 2 of its expectation.
    assert np.all(np.abs(counts - expect) < 2.0)


def test_kld_resample_concentrated_vs_spread():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 10, (5000, 3))
    yaw = rng.uniform(-np.pi, np.pi, 5000)
    spread = uniform(xyz, yaw)
    cfg = ResampleConfig()
    out, info = kld_resample(spread, cfg, rng)
    assert info.n_after == cfg.max_particles  # thousands of bins occupied -> clamp at max
    lw = np.full(5000, -1e9)
    lw[:3] = np.log(1 / 3)
    conc = ParticleSet(xyz, yaw, lw)
    out, info = kld_resample(conc, cfg, rng)
    assert info.k_bins <= 3 and info.n_after == cfg.min_particles
    assert set(np.unique(out.xyz[:, 0])) <= set(xyz[:3, 0])
    assert np.allclose(out.weights, 1 / len(out))


def test_kld_counts_bins_of_drawn_samples_not_of_all_particles():
    """Regression for docs/reference.md, B9: near-zero-weight particles do not inflate k."""
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 20, (20000, 3))
    lw = np.full(20000, -700.0)
    lw[0] = 0.0
    ps = ParticleSet(xyz, rng.uniform(-3, 3, 20000), lw - np.log(np.exp(lw).sum()))
    _, info = kld_resample(ps, ResampleConfig(), rng)
    assert info.k_bins == 1 and info.n_after == 500


def test_update_multiplies_previous_weights():
    ps = ParticleSet(np.zeros((3, 3)), np.zeros(3), np.log(np.array([0.5, 0.25, 0.25])))
    out = update(ps, np.log(np.array([1.0, 2.0, 2.0])))
    assert np.allclose(out.weights, [0.5, 0.25, 0.25] * np.array([1, 2, 2]) / 1.5)
    dead = update(ps, np.full(3, -np.inf))
    assert np.allclose(dead.weights, 1 / 3)


def test_predict_noise_statistics():
    rng = np.random.default_rng(0)
    n = 20000
    ps = uniform(np.zeros((n, 3)), np.zeros(n))
    out = predict(ps, np.array([1.0, 0.0, 0.0, 0.1]), MotionConfig(), rng)
    assert out.xyz[:, 0].mean() == pytest.approx(1.0, abs=0.005)
    assert out.xyz[:, 0].std() == pytest.approx(0.05, rel=0.05)
    assert out.yaw.mean() == pytest.approx(0.1, abs=0.005)
    assert out.yaw.std() == pytest.approx(0.05, rel=0.05)


def test_init_uniform_density_heights_and_free_space(tiny_scene):
    rng = np.random.default_rng(0)
    cfg = InitConfig(drop_inside_objects=False)
    ps = init_uniform(tiny_scene, cfg, rng)
    cells = 20 * 15  # 4 x 3 m at 0.2 m
    assert len(ps) == cells * 4 * 3
    assert set(np.round(ps.xyz[:, 2], 6)) == {1.5, 1.6, 1.7, 1.8}
    assert ps.yaw.min() >= -np.pi and ps.yaw.max() < np.pi
    free = init_uniform(tiny_scene, InitConfig(), rng)
    assert len(free) < len(ps)  # the 1.8 m cabinet takes its cells away
    cab = [o for o in tiny_scene.objects if o.label == "cabinet"][0]
    lo, hi = cab.aabb
    inside = np.all((free.xyz >= lo) & (free.xyz <= hi), axis=1)
    assert not inside.any()


def test_top_modes():
    xyz = np.array([[0, 0, 0], [0.1, 0, 0], [5, 5, 0], [5.1, 5, 0]], float)
    w = np.log(np.array([0.4, 0.3, 0.2, 0.1]))
    modes = top_modes(ParticleSet(xyz, np.zeros(4), w), 8, 0.75, 0.785)
    assert [i for i, _ in modes] == [0, 2]
    assert [round(m, 6) for _, m in modes] == [0.7, 0.3]


def test_init_drops_samples_outside_the_room(tiny_scene):
    """A rotated/larger bounding box than the floor must not put particles outside the room."""
    import dataclasses
    wide = dataclasses.replace(tiny_scene, bounds_min=np.array([-2.0, -2.0, 0.0]), bounds_max=np.array([6.0, 5.0, 2.6]))
    ps = init_uniform(wide, InitConfig(), np.random.default_rng(0))
    x, y = ps.xyz[:, 0], ps.xyz[:, 1]
    assert x.min() > -0.05 and x.max() < 4.05 and y.min() > -0.05 and y.max() < 3.05  # walls are 2 cm thick
    kept = init_uniform(wide, InitConfig(drop_outside_floor=False), np.random.default_rng(0))
    assert len(kept) > 3 * len(ps)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.floats(-800.0, 50.0), st.sampled_from([-np.inf, -3.0, 0.0])), min_size=1, max_size=60),
       st.integers(0, 3))
def test_logsumexp_is_scipys_bit_for_bit(values, ties):
    """The filter's logsumexp gives scipy.special.logsumexp's value exactly, with ties at the
    maximum (several equal maxima), -inf entries and all -inf; wrong shapes go to scipy."""
    from scipy.special import logsumexp as scipy_lse

    from sg2loc.core.filter import logsumexp

    a = np.array(values + [max(values)] * ties, dtype=np.float64)
    ours, ref = logsumexp(a), float(scipy_lse(a))
    assert (np.isnan(ours) and np.isnan(ref)) or np.float64(ours).tobytes() == np.float64(ref).tobytes()
    # log-weights as the filter holds them (1000 particles, normalised)
    lw = np.random.default_rng(len(values)).normal(0, 30, 1000)
    lw -= scipy_lse(lw)
    assert logsumexp(2.0 * lw) == float(scipy_lse(2.0 * lw))


@settings(max_examples=40, deadline=None)
@given(st.floats(-np.pi, np.pi), st.integers(0, 10_000))
def test_mode_mean_averages_the_mle_mode_only_and_across_the_yaw_seam(yaw0, seed):
    """Particles around the MLE (symmetric offsets, equal weights) average back to it, a
    heavier far mode and far-yawed particles are left out, and a mode straddling +-pi
    averages to the seam, not to 0."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-3, 3, 3)
    off = rng.normal(0, 0.05, (20, 3))
    dy = rng.normal(0, 0.02, 20)
    xyz = np.vstack([c, c + off, c - off, c + [2.0, 0, 0], c + [0.01, 0, 0]])
    yaw = np.concatenate([[yaw0], yaw0 + dy, yaw0 - dy, [yaw0], [yaw0 + 1.0]])
    from sg2loc.core.geometry import wrap_angle
    yaw = wrap_angle(yaw)
    lw = np.concatenate([[np.log(2.0)], np.zeros(40), [np.log(1.9)], [np.log(1.9)]])
    ps = ParticleSet(xyz, yaw, lw - np.log(np.exp(lw).sum()))
    m_xyz, m_yaw, n = mode_mean(ps, 0.5, np.radians(10))
    assert n == 41
    np.testing.assert_allclose(m_xyz, c, atol=1e-9)
    assert abs(wrap_angle(m_yaw - yaw0)) < 1e-9


def test_mode_mean_moves_towards_the_heavier_neighbour():
    ps = ParticleSet(np.array([[0.0, 0, 0], [0.1, 0, 0]]), np.array([0.0, 0.02]),
                     np.log(np.array([0.6, 0.4])))
    xyz, yaw, n = mode_mean(ps, 0.25, np.radians(5))
    assert n == 2 and np.isclose(xyz[0], 0.04) and np.isclose(yaw, 0.008)
