"""The compiled scoring kernels (sg2loc/core/kernels.py) against the numpy reference.

Tolerance: none. Patch labels, semantic, depth and SSIM scores must be bit-identical: the
kernels sum in float32 in numpy's pairwise order, divide and clip as numpy promotes, and
compute SSIM's box sums in float64 as OpenCV's blur does for float32 images (sums of a few
float32 values are exact in float64, so their order does not matter) before the same
float32 formula. A difference could only come from OpenCV's running sums rounding (values
some 2^29 apart in one column of a chunk); none occurs on the renders and random images here.
"""
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sg2loc.core import kernels
from sg2loc.core.config import ConfigError, ObservationConfig, preset, with_overrides
from sg2loc.core.encoders import PatchEmbeddings
from sg2loc.core.geometry import Intrinsics, pose_from_state, ray_bundle, tilt_matrix
from sg2loc.core.observation import FrameObservation, prepare_frame, score_poses
from sg2loc.core.raycast import patch_labels

K = Intrinsics(300, 300, 159.5, 89.5, 320, 180)

pytestmark = pytest.mark.skipif(not kernels.load(), reason="numba not importable")


def _random_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(0.3, 3.7, n), rng.uniform(0.3, 2.7, n), rng.uniform(0.8, 2.0, n)])
    return pose_from_state(xyz, rng.uniform(-np.pi, np.pi, n), tilt_matrix(rng.uniform(-0.3, 0.1), 0.0))


def _frame(scene, stride: int, cfg: ObservationConfig, seed: int = 0) -> FrameObservation:
    """The query side of a frame rendered from the first of _random_poses(1, seed), with
    its ground-truth labels as the encoder's patches and depth."""
    full = ray_bundle(K, 1, (16, 9))
    T = _random_poses(1, seed)
    h = scene.caster.cast(T, full)
    rgb = (h.rgb[0].reshape(K.height, K.width, 3) * 255).astype(np.uint8)
    lab = patch_labels(h.mesh_index, full, len(scene.objects))[0]
    depth = np.where(np.isfinite(h.range[0]), h.range[0] * full.z_factor, 0).reshape(K.height, K.width)
    emb = PatchEmbeddings(embeddings=scene.embeddings[np.maximum(lab, 0)], valid=lab >= 0, grid=(16, 9))
    return prepare_frame(emb, scene.embeddings, ray_bundle(K, stride, (16, 9)), rgb, depth.astype(np.float32),
                         K, cfg)


def _both(scene, T, obs, cfg):
    n_obj = len(scene.objects)
    ref, lab_ref = score_poses(scene.caster, T, obs, ObservationConfig(**{**cfg.__dict__, "kernels": "numpy"}),
                               n_obj, keep_labels=True)
    got, lab_got = score_poses(scene.caster, T, obs, ObservationConfig(**{**cfg.__dict__, "kernels": "numba"}),
                               n_obj, keep_labels=True)
    return ref, lab_ref, got, lab_got


def _assert_agree(ref, lab_ref, got, lab_got):
    assert np.array_equal(lab_got, lab_ref)
    assert np.array_equal(got.semantic, ref.semantic)
    if ref.depth is not None:
        assert np.array_equal(got.depth, ref.depth)
    if ref.rgb is not None:
        assert np.array_equal(got.rgb, ref.rgb)
    assert np.array_equal(got.log_likelihood, ref.log_likelihood)


@pytest.mark.parametrize("stride", [20, 10, 4])  # 4, 16 and 100 rays a patch: pairwise and histogram votes
@pytest.mark.parametrize("variant", ["paper", "reference", "gray_full_distribution"])
def test_real_chunks_agree_with_numpy(tiny_scene, stride, variant):
    cfg = ObservationConfig()
    if variant == "reference":
        cfg = ObservationConfig(depth_mode="reference", rgb_scale=2.0, patch_min_fraction=0.3)
    elif variant == "gray_full_distribution":
        cfg = ObservationConfig(ssim_gray=True, semantic_top1=False, ssim_window=5, patch_min_fraction=0.75)
    obs = _frame(tiny_scene, stride, cfg)
    T = _random_poses(60 if stride > 4 else 12, 1)
    ref, lab_ref, got, lab_got = _both(tiny_scene, T, obs, cfg)
    _assert_agree(ref, lab_ref, got, lab_got)
    assert np.ptp(ref.semantic) > 0.1 and np.ptp(ref.rgb) > 0.05 and np.ptp(ref.depth) > 0.1  # poses differ


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), stride=st.sampled_from([40, 20, 16, 8]),
       n_labels=st.integers(1, 6), miss=st.floats(0.0, 0.9), frac=st.sampled_from([0.25, 0.5, 0.6, 1.0]))
def test_random_labels_bit_identical(seed, stride, n_labels, miss, frac):
    """Random ray labels (many ties and mixed patches) at strides with equal (pairwise vote)
    and unequal patch sizes (histogram vote)."""
    rng = np.random.default_rng(seed)
    b = ray_bundle(K, stride, (16, 9))
    n = int(rng.integers(1, 12))
    mesh = rng.integers(0, n_labels, (n, b.n_rays)).astype(np.int32)
    mesh[rng.random(mesh.shape) < miss] = -1
    ref = patch_labels(mesh, b, n_labels, frac)
    P = b.n_patches
    pred = rng.integers(-1, n_labels, P).astype(np.int32)
    pred_sim = np.where(pred >= 0, 1 + rng.random(P), 0).astype(np.float32)
    sims = rng.uniform(-1, 1, (P, n_labels)).astype(np.float32)
    valid = pred >= 0
    obs = FrameObservation(bundle=b, sims=sims, pred=pred, pred_sim=pred_sim, valid=valid, depth=None,
                           rgb=np.zeros((b.rows, b.cols, 3), np.float32), ssim_gray=False)
    from sg2loc.core.observation import semantic_score

    kin = obs.kernel_inputs
    for top1 in (True, False):
        lab = np.empty((n, P), np.int32)
        sem = np.empty(n, np.float32)
        kernels.labels_semantic(mesh, kin["patch_order"], kin["patch_start"], n_labels, frac, kin["pred"],
                                kin["pred_sim"], kin["sims"], kin["valid"], top1, lab, sem)
        assert np.array_equal(lab, ref)
        assert np.array_equal(sem, semantic_score(ref, obs, top1))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), n=st.sampled_from([1, 7, 8, 129, 144, 1000, 14400, 33333]))
def test_pairwise_sum_is_numpys(seed, n):
    a = (np.random.default_rng(seed).standard_normal(n) * 10 ** np.random.default_rng(seed + 1).uniform(-3, 3, n))
    a = a.astype(np.float32)
    assert kernels._reduce_sum(a, 0, n) == a.sum()
    assert np.float32(np.float64(kernels._reduce_sum(a, 0, n)) / n) == a.mean()


@pytest.mark.parametrize("channels", [1, 3])
def test_random_images_ssim_and_depth(channels):
    """Random renders (the per-ray colour path, no flat-colour table; values skewed towards 0
    over several binades) with misses, and random depths with misses, both depth modes."""
    from sg2loc.core.observation import _box, depth_score, ssim_score

    rng = np.random.default_rng(3 + channels)
    b = ray_bundle(K, 10, (16, 9))
    n, R, C = 9, b.n_rays, channels
    mesh = rng.integers(-1, 4, (n, R)).astype(np.int32)
    mesh[:, : R // 2] = np.maximum(mesh[:, : R // 2], 0)  # whole windows without a miss
    render = (rng.random((n, R, C)) ** rng.uniform(1, 6, (n, 1, 1))).astype(np.float32)
    q = rng.random((b.rows, b.cols, C)).astype(np.float32)
    qd = np.where(rng.random(R) < 0.2, np.nan, rng.uniform(0.5, 4, R)).astype(np.float32)
    my = _box(q[None], 7)[0]
    syy = (_box((q * q)[None], 7)[0] - my * my) * (49 / 48.0)
    obs = FrameObservation(bundle=b, sims=np.zeros((b.n_patches, 4), np.float32), pred=np.zeros(b.n_patches, np.int32),
                           pred_sim=np.ones(b.n_patches, np.float32), valid=np.ones(b.n_patches, bool), depth=qd,
                           rgb=q, ssim_gray=C == 1, ssim_window=7, rgb_mean=my, rgb_var=syy)
    ref = ssim_score(render.reshape(n, b.rows, b.cols, C), (mesh >= 0).reshape(n, b.rows, b.cols), obs, 7)
    got = np.empty(n, np.float32)
    kin = obs.kernel_inputs
    kernels.ssim_scores(mesh, np.zeros((1, C), np.float32), render, False, b.rows, b.cols, kin["rgb"],
                        np.ascontiguousarray(np.moveaxis(my, -1, 0)), np.ascontiguousarray(np.moveaxis(syy, -1, 0)),
                        7, got)
    assert np.array_equal(got, ref) and np.ptp(ref) > 0
    ranges = rng.uniform(0.3, 5, (n, R)).astype(np.float32)
    ranges[rng.random((n, R)) < 0.1] = np.inf
    for mode in ("paper", "reference"):
        cfg = ObservationConfig(depth_mode=mode)
        out = np.empty(n, np.float32)
        kernels.depth_scores(ranges, kin["depth_idx"], kin["depth_q"], kin["depth_zf"], np.float32(cfg.depth_cap),
                             mode == "reference", out)
        assert np.array_equal(out, depth_score(ranges, obs, cfg))


def test_localizer_snapshots_same_with_both_kernels(tiny_scene):
    """The tiny window under the ci preset (depth, SSIM, three rounds): every snapshot's
    particle count, MLE pose, displayed scores and weights identical with numba and numpy kernels."""
    from render_fixture import assert_same_snapshots, tiny_window
    from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
    from sg2loc.core.localizer import Localizer

    win = tiny_window(tiny_scene)
    enc = SimulatedEncoder(tiny_scene, (16, 9), SimulatedEncoderConfig(accuracy=0.8))
    runs = {}
    for kind in ("numpy", "numba"):
        cfg = with_overrides(preset("ci"), {"observation.kernels": kind, "refine.enabled": "false"})
        runs[kind] = list(Localizer(tiny_scene, win, enc, cfg).run(seed=1))
    a, b = runs["numpy"], runs["numba"]
    assert_same_snapshots(a, b)


def test_fallback_without_numba(monkeypatch, tiny_scene):
    """numba made unavailable: "numba" scores with numpy, with one warning, the same values."""
    monkeypatch.setattr(kernels, "_state", {})

    def no_numba():
        raise ImportError("No module named 'numba' (test)")

    monkeypatch.setattr(kernels, "_import_numba", no_numba)
    cfg = ObservationConfig()
    obs = _frame(tiny_scene, 20, cfg)
    T = _random_poses(20, 2)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s1, _ = score_poses(tiny_scene.caster, T, obs, cfg, len(tiny_scene.objects))
        s2, _ = score_poses(tiny_scene.caster, T, obs, cfg, len(tiny_scene.objects))
    msgs = [str(x.message) for x in w if "numba is not importable" in str(x.message)]
    assert len(msgs) == 1
    ref, _ = score_poses(tiny_scene.caster, T, obs, ObservationConfig(kernels="numpy"), len(tiny_scene.objects))
    assert np.array_equal(s1.rgb, ref.rgb) and np.array_equal(s2.semantic, ref.semantic)


def test_fallback_when_numba_cannot_be_imported():
    """The real import path: a process where ``import numba`` fails still scores."""
    from conftest import run_without_numba

    run_without_numba("import warnings\n"
                      "from sg2loc.core import kernels\n"
                      "assert not kernels.load()\n"
                      "with warnings.catch_warnings(record=True) as w:\n"
                      "    warnings.simplefilter('always')\n"
                      "    assert kernels.resolve('numba') == 'numpy'\n"
                      "assert any('numba is not importable' in str(x.message) for x in w)\n"
                      "print('ok')\n")


def test_kernels_config_validated():
    assert preset("paper").observation.kernels == "numba"
    with pytest.raises(ConfigError, match="kernels"):
        with_overrides(preset("paper"), {"observation.kernels": "cython"})
    with pytest.raises(ValueError, match="kernels"):
        kernels.resolve("cython")


def test_warm_up_compiles_every_kernel():
    kernels.warm_up()
    for name in ("labels_semantic", "depth_scores", "ssim_scores"):
        assert getattr(kernels, name).signatures, name


def test_bench_compares_both_kernels_in_one_run(tiny_root):
    """`sg2loc bench --kernels compare` (compare_kernels): every configuration measured with
    both kernels in each round, with the load average beside it; no assertion on speed."""
    from sg2loc.experiments.bench import KERNEL_KINDS, compare_kernels, format_kernels_table
    from sg2loc.io.datasets.native import SampleRoot

    res = compare_kernels(SampleRoot(tiny_root), "tiny", quick=True, repeats=1, runs=2, localize=False)
    assert len(res["runs"]) == 2
    for run in res["runs"]:
        for kind in KERNEL_KINDS:
            assert set(run[kind]) == {"2500@20", "800@8", "800@4", "teaching"}
            for m in run[kind].values():
                assert m["ratio"] > 0 and np.isfinite(m["ratio_cpu"]) and m["load_avg_1min"] >= 0
    for kind in KERNEL_KINDS:
        assert len(res["summary"][kind]["800@4"]["ratio"]) == 2
        assert len(res["summary"][kind]["teaching_updates_per_s"]) == 2
    assert "numba" in format_kernels_table(res)
