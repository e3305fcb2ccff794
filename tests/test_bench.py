"""The performance harness runs and writes its schema (never asserts on speed), and the fast
paths of the hot loop give the same values as the plain formulas they replace."""

import json
import math

import numpy as np
import pytest

from sg2loc.cli import main
from sg2loc.core.config import ConfigError, preset, with_overrides
from sg2loc.core.geometry import Intrinsics, pose_from_state, ray_bundle, tilt_matrix
from sg2loc.core.observation import (SSIM_C1, SSIM_C2, _box, prepare_frame, score_poses, score_poses_cascade,
                                ssim_score, ssim_score_torch)
from sg2loc.core import raycast
from sg2loc.core.raycast import MISS, RayCaster, patch_labels

K = Intrinsics(300, 300, 159.5, 89.5, 320, 180)


def _finite_pos(v):
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


def test_bench_quick_json_schema(tmp_path, capsys):
    out, png = tmp_path / "bench.json", tmp_path / "scaling.png"
    assert main(["bench", "--quick", "--quiet", "--json", str(out), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "raw_cast_s" in printed and "2500@20" in printed
    res = json.loads(out.read_text())
    assert set(res["configs"]) == {"2500@20", "800@8", "800@4"}
    for c in res["configs"].values():
        for k in ("raw_cast_s", "update_s", "ratio"):
            assert _finite_pos(c[k]), (k, c[k])
        assert c["rays"] == c["particles"] * ray_bundle(Intrinsics(1, 1, 0, 0, 640, 360), c["stride"]).n_rays
        assert {"prepare", "raycast", "semantic", "depth", "ssim", "update_phase", "resample_phase"} <= set(c["stages_thread_s"])
    # The paper's setup next to ours, and our schedule at the paper's image size (2.25x the rays).
    pc = res["paper_comparison"]
    assert pc["paper"]["s_per_frame"] == 2.9 and pc["paper"]["image"] == [960, 540] and pc["paper"]["patch_grid"] == [16, 9]
    ours, big = pc["ours"], pc["ours_at_paper_image"]
    assert ours["image"] == [640, 360] and big["image"] == [960, 540] and ours["patch_grid"] == big["patch_grid"] == [16, 9]
    assert ours["particles"] == big["particles"] == [c["particles"] for c in res["configs"].values()]
    assert ours["schedule_s"] == pytest.approx(res["schedule_20_8_4_s"])
    for c in big["configs"].values():
        assert c["rays"] == c["particles"] * ray_bundle(Intrinsics(1, 1, 0, 0, 960, 540), c["stride"]).n_rays
    assert big["rays_per_particle"] == [1296, 8040, 32400]
    assert _finite_pos(big["schedule_s"]) and _finite_pos(big["schedule_2500_every_stride_s"])
    assert _finite_pos(res["encode_s"]) and ours["localize_particles_per_update"]
    lr = res["learned"]  # the default encoder: encoding a frame (shipped weights) and training a map
    assert lr["map"] == "studio" and lr["weights"] == "shipped" and lr["networks"] == 2
    assert _finite_pos(lr["encode_ms_per_frame"]) and lr["encode_frames"] >= 8
    assert lr["train_preset"] == "tiny" and lr["train_s"] >= lr["train_steps_s"] > 0
    assert res["localize"]["encoder"] == "learned" and "learned encoder of studio" in printed
    from sg2loc.core.observation import CASCADE_MIN_KEEP

    for c in res["cascade"].values():  # the cascade's raw cast is its own rays (all fine below 64 particles)
        full = c["particles"] * c["rays_per_particle"]
        assert 0 < c["rays"] < full if c["particles"] > CASCADE_MIN_KEEP else c["rays"] == full
    assert _finite_pos(res["ssim_chunk_ms"]["numpy"]) and _finite_pos(res["ssim_chunk_ms"]["torch_cpu"])
    for k in ("teaching_updates_per_s", "localize_L10_s", "peak_mem_mb", "schedule_20_8_4_s",
              "schedule_20_8_4_cascade_s", "initial_update_s"):
        assert _finite_pos(res[k]), (k, res[k])
    loc = res["localize"]  # the PnP refinement is timed apart from the last round's filter steps
    assert _finite_pos(loc["refine_seconds"]) and isinstance(loc["refine_accepted"], bool)
    assert sum(loc["round_seconds"].values()) + loc["refine_seconds"] <= loc["seconds"] + 1e-6
    from sg2loc.io.datasets.native import SampleRoot, default_root
    from sg2loc.core.scene import SceneGraph

    root = SampleRoot(default_root())
    assert set(res["mapping_s"]) == set(root.scenes) == set(res["storage_bytes"])
    for name, b in res["storage_bytes"].items():
        assert isinstance(b, int) and b == SceneGraph.storage_bytes(root.root / name / "map")
        assert _finite_pos(res["mapping_s"][name])
    assert [r["particles"] for r in res["scaling"]["particles"]] == sorted(r["particles"] for r in res["scaling"]["particles"])
    assert all(_finite_pos(r["update_s"]) for r in res["scaling"]["particles"] + res["scaling"]["stride"])
    assert res["quick"] is True
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---- the bench times the localizer's own update (no copy of it) -----------------------------

@pytest.fixture(scope="module")
def studio_bench():
    from sg2loc.experiments.bench import Bench
    from sg2loc.io.datasets.native import SampleRoot, default_root

    return Bench(SampleRoot(default_root()), "studio")


def _spy_steps(monkeypatch, delay_update: float = 0.0) -> list:
    """Record the phase of every Localizer.step (sleeping ``delay_update`` s in update phases)."""
    import time

    from sg2loc.core.localizer import Localizer

    phases, real = [], Localizer.step

    def step(self, state):
        phases.append(state.next_phase)
        if state.next_phase == "update" and delay_update:
            time.sleep(delay_update)
        return real(self, state)

    monkeypatch.setattr(Localizer, "step", step)
    return phases


def test_bench_update_is_localizer_step_with_fresh_preparation(studio_bench, monkeypatch):
    import sg2loc.core.localizer as L
    from sg2loc.experiments.bench import measure_config

    phases = _spy_steps(monkeypatch)
    prepared, real_prepare = [], L.prepare_frame

    def prepare(emb, object_embeddings, bundle, *a, **k):
        prepared.append(bundle.stride)
        return real_prepare(emb, object_embeddings, bundle, *a, **k)

    monkeypatch.setattr(L, "prepare_frame", prepare)
    measure_config(studio_bench, 40, 8, "local", 2)
    # One untimed update records the raw cast's rays; then the warm-up and 2 timed repeats,
    # each an update and a resample step.
    assert phases == ["update"] + ["update", "resample"] * 3
    # Every update prepared the frame itself: no observation reused between repeats.
    assert prepared == [8] * 4


def test_bench_ratio_is_update_over_raw(studio_bench, monkeypatch):
    """A delay inside Localizer.step lands in update_s and not in raw_cast_s."""
    from sg2loc.experiments.bench import measure_config

    _spy_steps(monkeypatch, delay_update=0.5)
    res = measure_config(studio_bench, 60, 20, "global", 1)
    assert res["update_s"] >= 0.5 and res["raw_cast_s"] < 0.5  # 35k rays: milliseconds
    assert res["ratio"] == pytest.approx(res["update_s"] / res["raw_cast_s"]) and res["ratio"] > 1


def test_bench_raw_cast_is_the_updates_rays_on_its_threads(studio_bench, monkeypatch):
    import threading

    from sg2loc.experiments.bench import Bench, measure_config

    phases = _spy_steps(monkeypatch)
    upd, raw = [], []  # (thread name, rays, ray origins)
    real_chunk, real_trace, real_raw = RayCaster.cast_chunk, RayCaster.trace, Bench.raw_cast
    timing_raw = threading.Event()  # set while the raw callable runs (on the pool's threads)

    def cast_chunk(self, world_from_cam, bundle, **kw):
        T = np.asarray(world_from_cam, np.float32).reshape(-1, 4, 4)
        upd.append((threading.current_thread().name, len(T) * bundle.n_rays, T[:, :3, 3].copy()))
        return real_chunk(self, world_from_cam, bundle, **kw)

    def trace(self, orig, dirs, per_origin=1, **kw):  # what the raw cast runs: the Embree call alone
        if timing_raw.is_set():
            raw.append((threading.current_thread().name, len(dirs), np.unique(orig, axis=0)))
        return real_trace(self, orig, dirs, per_origin, **kw)

    def raw_cast(self, *a, **kw):
        fn, rays = real_raw(self, *a, **kw)

        def timed():
            timing_raw.set()
            try:
                fn()
            finally:
                timing_raw.clear()
        return timed, rays

    monkeypatch.setattr(RayCaster, "cast_chunk", cast_chunk)
    monkeypatch.setattr(RayCaster, "trace", trace)
    monkeypatch.setattr(Bench, "raw_cast", raw_cast)
    res = measure_config(studio_bench, 150, 20, "global", 2)  # 150 particles: 3 chunks of <= 57
    n_updates, n_raw = phases.count("update"), 1 + 2  # warm-up + repeats
    assert res["rays"] == 150 * 576
    assert sum(r for _, r, _ in upd) == n_updates * res["rays"] > 0
    assert sum(r for _, r, _ in raw) == n_raw * res["rays"]
    # The same poses ...
    want = np.unique(np.concatenate([o for *_, o in upd]), axis=0)
    assert np.array_equal(np.unique(np.concatenate([o for *_, o in raw]), axis=0), want)
    # ... on the caster's worker threads, as the update casts.
    pool = {name.rsplit("_", 1)[0] for name, *_ in upd}
    assert len(pool) == 1 and "MainThread" not in pool
    assert {name.rsplit("_", 1)[0] for name, *_ in raw} == pool


@pytest.mark.parametrize("term,stage", [("lambda_depth", "depth"), ("lambda_rgb", "ssim")])
def test_bench_stages_follow_the_config(studio_bench, term, stage):
    """A term switched off leaves its stage empty: the bench runs the configured update."""
    from sg2loc.experiments.bench import measure_config

    on = measure_config(studio_bench, 40, 8, "local", 1)["stages_thread_s"]
    off = measure_config(studio_bench, 40, 8, "local", 1,
                         cfg=with_overrides(preset("paper"), {f"observation.{term}": "0"}))["stages_thread_s"]
    assert on[stage] > 0 and on["prepare"] > 0
    assert off.get(stage, 0.0) == 0.0 and off["raycast"] > 0 and off["semantic"] > 0


@pytest.mark.parametrize("argv,msg", [(["bench", "--scene", "nowhere", "--quick"], "unknown scene"),
                                      (["bench", "--quick", "--repeats", "0"], "--repeats"),
                                      (["bench", "--quick", "--json", "{tmp}"], "--json"),
                                      (["bench", "--quick", "--plot", "{tmp}/f/x.png"], "--plot")])
def test_bench_bad_input_is_one_line(argv, msg, capsys, tmp_path):
    (tmp_path / "f").write_text("a file, not a folder")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and "\n" not in err


# ---- fast paths == plain formulas ------------------------------------------------------------

def _plain_patch_labels(mesh_index, bundle, n_labels, min_fraction):
    """The histogram vote (the original implementation)."""
    N, R = mesh_index.shape
    P, Kb = bundle.n_patches, n_labels + 1
    lab = np.where(mesh_index < 0, n_labels, mesh_index).astype(np.int64)
    keys = (np.arange(N)[:, None] * P + bundle.patch_index[None, :]) * Kb + lab
    hist = np.bincount(keys.ravel(), minlength=N * P * Kb).reshape(N, P, Kb)
    hist[:, :, n_labels] = 0
    best = hist.argmax(2)
    count = np.take_along_axis(hist, best[..., None], 2)[..., 0]
    return np.where((count >= min_fraction * bundle.patch_counts) & (count > 0), best, MISS)


@pytest.mark.parametrize("stride", [10, 20, 40, 8])
@pytest.mark.parametrize("min_fraction", [0.5, 0.25, 1.0])
def test_pairwise_vote_equals_histogram(stride, min_fraction):
    b = ray_bundle(K, stride, (16, 9))
    rng = np.random.default_rng(stride)
    # Few labels so ties, mixed patches and all-miss patches all occur.
    m = rng.integers(-1, 4, (30, b.n_rays)).astype(np.int32)
    m[0] = MISS
    got = patch_labels(m, b, 5, min_fraction)
    assert np.array_equal(got, _plain_patch_labels(m, b, 5, min_fraction))
    assert got.dtype == np.int32


def test_histogram_vote_int64_keys_agree(monkeypatch):
    b = ray_bundle(K, 12, (16, 9))  # uneven patches: the histogram path
    m = np.random.default_rng(5).integers(-1, 6, (7, b.n_rays)).astype(np.int32)
    want = patch_labels(m, b, 6, 0.5)
    monkeypatch.setattr(raycast, "KEY32_LIMIT", 0)  # as if the bins did not fit int32
    assert np.array_equal(patch_labels(m, b, 6, 0.5), want)
    assert np.array_equal(want, _plain_patch_labels(m, b, 6, 0.5))


def test_pairwise_path_is_taken_and_bundle_grouping():
    b = ray_bundle(K, 20, (16, 9))  # 16 x 9 rays: one per patch; stride 10: 2 x 2 per patch
    assert b.rays_per_patch == 1 and 0 < ray_bundle(K, 10, (16, 9)).rays_per_patch <= raycast.PAIRWISE_MAX_RAYS
    assert ray_bundle(K, 12, (16, 9)).rays_per_patch == 0  # uneven patches: the histogram
    p = b.patch_index[b.patch_order]
    assert np.all(np.diff(p) >= 0)
    b10 = ray_bundle(K, 10, (16, 9))
    slots = b10.patch_index[b10.slot_order].reshape(b10.rays_per_patch, b10.n_patches)
    assert np.array_equal(slots, np.broadcast_to(np.arange(b10.n_patches), slots.shape))
    assert sorted(b10.slot_order) == list(range(b10.n_rays))  # every ray once
    assert ray_bundle(K, 12, (16, 9)).slot_order is None


def test_flat_colour_lookup_equals_barycentric_blend(tiny_scene):
    meshes = [o.mesh() for o in tiny_scene.objects]
    flat = RayCaster(meshes)
    bary = RayCaster(meshes)
    assert flat.flat_colors is not None and flat.flat_colors.shape == (len(meshes) + 1, 3)
    bary.flat_colors = None  # force the (prim, u, v) blend
    rng = np.random.default_rng(1)
    xyz = np.column_stack([rng.uniform(0.4, 3.6, 40), rng.uniform(0.4, 2.6, 40), rng.uniform(1.3, 4.0, 40)])
    T = pose_from_state(xyz, rng.uniform(-np.pi, np.pi, 40), tilt_matrix(-0.2, 0.05))  # some above the room: misses
    b = ray_bundle(K, 10)
    h1, h2 = flat.cast(T, b), bary.cast(T, b)
    assert (h1.mesh_index == MISS).any()
    assert np.array_equal(h1.mesh_index, h2.mesh_index) and np.array_equal(h1.range, h2.range)
    assert np.array_equal(h1.rgb, h2.rgb)
    assert np.all(h1.rgb[h1.mesh_index == MISS] == 0) and np.all(np.isinf(h1.range[h1.mesh_index == MISS]))


def test_update_chunk_bounds_rays(tiny_scene):
    c = tiny_scene.caster
    assert c.update_chunk(576) * 576 <= 2 * c.chunk_rays_target
    assert c.update_chunk(10 ** 7) == 1
    assert 1 <= c.update_chunk(1) <= c.chunk


def _plain_ssim(x, hit, y, w):
    corr = w * w / (w * w - 1.0)
    my = _box(y[None], w)
    syy = (_box((y * y)[None], w) - my * my) * corr
    mx = _box(x, w)
    sxx = (_box(x * x, w) - mx * mx) * corr
    sxy = (_box(x * y[None], w) - mx * my) * corr
    s = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2))
    s = s.mean(-1)
    full = _box(hit.astype(np.float32)[..., None], w)[..., 0] > 1 - 1e-4
    n = full.sum((1, 2))
    return np.clip(np.where(n > 0, (s * full).sum((1, 2)) / np.maximum(n, 1), 0.0), 0.0, 1.0)  # score in [0, 1]


@pytest.mark.parametrize("C,w", [(3, 7), (1, 7), (1, 3)])
def test_ssim_equals_plain_formula(C, w):
    rng = np.random.default_rng(C + w)
    x = rng.random((6, 18, 32, C)).astype(np.float32)
    y = rng.random((18, 32, C)).astype(np.float32)
    hit = rng.random((6, 18, 32)) > 0.03
    hit[1] = False  # no full window: 0
    b = ray_bundle(Intrinsics(30, 30, 15.5, 8.5, 32, 18), 1, (4, 2))
    from sg2loc.core.observation import FrameObservation

    obs = FrameObservation(bundle=b, sims=np.zeros((8, 1), np.float32), pred=np.zeros(8, np.int32),
                           pred_sim=np.zeros(8, np.float32), valid=np.ones(8, bool), depth=None, rgb=y,
                           ssim_gray=C == 1, ssim_window=w)
    got = ssim_score(x, hit, obs, w)
    want = _plain_ssim(x, hit, y, w)
    assert got[1] == 0.0
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    # The torch backend (here on the CPU) agrees up to float rounding.
    import torch

    t = ssim_score_torch(x, hit, obs, w, torch.device("cpu"))
    assert t[1] == 0.0
    np.testing.assert_allclose(t, want, rtol=0, atol=5e-5)


def test_cascade_keeps_fine_scores_for_the_best(tiny_scene):
    from sg2loc.core.encoders import PatchEmbeddings

    cfg = preset("paper").observation
    rng = np.random.default_rng(3)
    n = 150
    xyz = np.column_stack([rng.uniform(0.5, 3.5, n), rng.uniform(0.5, 2.5, n), np.full(n, 1.5)])
    T = pose_from_state(xyz, rng.uniform(-np.pi, np.pi, n), tilt_matrix(-0.1, 0.0))
    caster = tiny_scene.caster
    O = len(tiny_scene.objects)
    fine_b, coarse_b = ray_bundle(K, 5, (16, 9)), ray_bundle(K, 20, (16, 9))
    # The query: the map rendered from pose 0 (so scores vary), its labels as embeddings.
    h = caster.cast(T[:1], ray_bundle(K, 1, (16, 9)))
    rgb = (h.rgb[0].reshape(180, 320, 3) * 255).astype(np.uint8)
    depth = (h.range[0] * ray_bundle(K, 1, (16, 9)).z_factor).reshape(180, 320).astype(np.float32)
    lab = patch_labels(h.mesh_index, ray_bundle(K, 1, (16, 9)), O)[0]
    emb = PatchEmbeddings(embeddings=tiny_scene.embeddings[np.maximum(lab, 0)], valid=lab >= 0, grid=(16, 9))
    obs_f = prepare_frame(emb, tiny_scene.embeddings, fine_b, rgb, depth, K, cfg)
    obs_c = prepare_frame(emb, tiny_scene.embeddings, coarse_b, rgb, depth, K, cfg)
    full_f, _ = score_poses(caster, T, obs_f, cfg, O)
    full_c, _ = score_poses(caster, T, obs_c, cfg, O)
    # keep = 1: exactly the fine scores.
    all_ = score_poses_cascade(caster, T, obs_f, obs_c, cfg, O, 1.0)
    assert np.array_equal(all_.log_likelihood, full_f.log_likelihood)
    # keep = 0.5: the best half by coarse likelihood get fine scores, the rest coarse ones.
    half = score_poses_cascade(caster, T, obs_f, obs_c, cfg, O, 0.5)
    k = 75
    best = np.sort(np.argsort(-full_c.log_likelihood, kind="stable")[:k])
    fine_mask = np.zeros(n, bool)
    fine_mask[best] = True
    for term in ("semantic", "depth", "rgb"):
        got, f, c = getattr(half, term), getattr(full_f, term), getattr(full_c, term)
        assert np.array_equal(got[fine_mask], f[fine_mask]) and np.array_equal(got[~fine_mask], c[~fine_mask])
    # The best particle (pose 0 is the query's pose) is among the re-scored.
    assert fine_mask[0] and int(np.argmax(half.log_likelihood)) == 0

    # mass: the fewest best (at least 64) holding that share of the coarse posterior get fine
    # scores, the rest a log-likelihood CASCADE_DROP below the lowest of them.
    from sg2loc.core.observation import CASCADE_DROP

    assert np.array_equal(score_poses_cascade(caster, T, obs_f, obs_c, cfg, O, 0.25, mass=1.0).log_likelihood,
                          full_f.log_likelihood)
    log_w = rng.normal(0, 0.5, n)
    tim: dict = {}
    got = score_poses_cascade(caster, T, obs_f, obs_c, cfg, O, 0.25, log_w, timings=tim, mass=0.9)
    prio = full_c.log_likelihood + log_w
    order = np.argsort(-prio, kind="stable")
    p = np.exp(prio[order] - prio[order].max())
    share = np.cumsum(p) / p.sum()
    k = max(64, int(np.argmax(share >= 0.9)) + 1)
    assert tim["cascade_rescored"] == k < n
    kept = np.zeros(n, bool)
    kept[order[:k]] = True
    assert np.array_equal(got.semantic[kept], full_f.semantic[kept])
    assert np.array_equal(got.log_likelihood[kept], full_f.log_likelihood[kept])
    assert np.all(got.log_likelihood[~kept] == full_f.log_likelihood[kept].min() - CASCADE_DROP)
    assert int(np.argmax(got.log_likelihood + log_w)) in set(order[:k])


def test_cascade_config_is_off_in_presets_and_validated():
    for name in ("paper", "reference", "teaching", "ci"):
        assert preset(name).rounds.cascade_stride is None
    cfg = with_overrides(preset("paper"), {"rounds.cascade_stride": "20", "rounds.cascade_keep": "0.3"})
    assert cfg.rounds.cascade_stride == 20 and cfg.rounds.cascade_keep == 0.3
    with pytest.raises(ConfigError, match="cascade_keep"):
        with_overrides(preset("paper"), {"rounds.cascade_keep": "0"})
    assert preset("paper").rounds.cascade_mass is None
    assert with_overrides(preset("paper"), {"rounds.cascade_mass": "0.999"}).rounds.cascade_mass == 0.999
    with pytest.raises(ConfigError, match="cascade_mass"):
        with_overrides(preset("paper"), {"rounds.cascade_mass": "1.5"})


def test_torch_backend_scores_match_numpy(tiny_scene):
    cfg = preset("paper").observation
    tcfg = with_overrides(preset("paper"), {"observation.backend": "torch"}).observation
    rng = np.random.default_rng(5)
    n = 40
    xyz = np.column_stack([rng.uniform(0.5, 3.5, n), rng.uniform(0.5, 2.5, n), np.full(n, 1.5)])
    T = pose_from_state(xyz, rng.uniform(-np.pi, np.pi, n), tilt_matrix(-0.1, 0.0))
    from sg2loc.core.encoders import PatchEmbeddings

    b = ray_bundle(K, 10, (16, 9))
    h = tiny_scene.caster.cast(T[:1], ray_bundle(K, 1, (16, 9)))
    rgb = (h.rgb[0].reshape(180, 320, 3) * 255).astype(np.uint8)
    lab = patch_labels(h.mesh_index, ray_bundle(K, 1, (16, 9)), len(tiny_scene.objects))[0]
    emb = PatchEmbeddings(embeddings=tiny_scene.embeddings[np.maximum(lab, 0)], valid=lab >= 0, grid=(16, 9))
    on = prepare_frame(emb, tiny_scene.embeddings, b, rgb, None, None, cfg)
    ot = prepare_frame(emb, tiny_scene.embeddings, b, rgb, None, None, tcfg)
    np.testing.assert_allclose(ot.sims, on.sims, atol=1e-5)
    sn, _ = score_poses(tiny_scene.caster, T, on, cfg, len(tiny_scene.objects))
    st, _ = score_poses(tiny_scene.caster, T, ot, tcfg, len(tiny_scene.objects))
    assert np.array_equal(sn.semantic, st.semantic)
    # float32 variances of flat renders cancel: the two summation orders differ by ~1e-4
    np.testing.assert_allclose(st.rgb, sn.rgb, atol=5e-4)
    assert np.ptp(sn.rgb) > 0.05  # the poses do differ in SSIM
    with pytest.raises(ConfigError, match="backend"):
        with_overrides(preset("paper"), {"observation.backend": "jax"})


def test_localize_with_cascade_end_to_end(tiny_scene, tmp_path, monkeypatch):
    """The localizer takes the cascade path exactly in its finer round, and still localizes."""
    import sg2loc.core.localizer as L
    from render_fixture import write_native_root

    root = write_native_root(tiny_scene, tmp_path / "scenes")
    calls = []
    real = L.score_poses_cascade

    def spy(caster, T, obs, coarse, *a, **k):
        calls.append((obs.bundle.stride, coarse.bundle.stride, len(T)))
        return real(caster, T, obs, coarse, *a, **k)

    monkeypatch.setattr(L, "score_poses_cascade", spy)
    js = tmp_path / "c.json"
    assert main(["--root", str(root), "localize", "--scene", "tiny", "--sequence", "seq0", "--length", "4",
                 "--preset", "ci", "--set", "refine.enabled=false", "--set", "rounds.cascade_stride=20",
                 "--set", "rounds.cascade_keep=0.3", "--json", str(js), "--encoder", "simulated"]) == 0
    res = json.loads(js.read_text())
    # ci: strides (20, 10); only the 4 updates of the stride-10 round are cascaded.
    assert [c[:2] for c in calls] == [(10, 20)] * 4
    assert [c[2] for c in calls] == res["particles_per_update"][4:]
    assert res["position_error_m"] < 0.15  # measured 0.092 m (ci preset, JPEG renders of the map)
