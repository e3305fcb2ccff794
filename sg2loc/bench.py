"""The performance harness behind ``sg2loc bench`` (library side; docs/performance.md).

Everything is measured in one process, after a warm-up, as the median of repeated runs:

- ``raw_cast_s``: Embree casting exactly the rays of one update (the same poses, bundle,
  particle chunks and threads as the update), rays generated beforehand: the floor;
- ``update_s``: one full filter update: poses, ray generation, cast, label lookup and patch
  vote, semantic / depth / SSIM scores, likelihood, weight update and KLD resampling;
- ``ratio = update_s / raw_cast_s`` and the per-stage breakdown (thread-seconds).

On a machine shared with other jobs absolute seconds move; the ratio is what compares.
Benchmarks are not tests: nothing here asserts on time.
"""

from __future__ import annotations

import os
import resource
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from .config import LocalizerConfig, preset
from .datasets.native import SampleRoot
from .encoders import SimulatedEncoder, SimulatedEncoderConfig
from .filter import ParticleSet, init_box, init_uniform, kld_resample, update
from .geometry import pose_from_state, ray_bundle, state_from_pose
from .observation import prepare_frame, score_poses, score_poses_cascade
from .raycast import RayCaster
from .scene import SceneGraph

PAPER_GPU_S_PER_FRAME = 2.9  #: the paper's reported time per frame on a GPU (~2500 particles)


def _median_time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> tuple[float, float]:
    """(median wall seconds, median process CPU seconds) of ``fn`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    ts, cs = [], []
    for _ in range(repeats):
        c, t = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return float(np.median(ts)), float(np.median(cs))


class Bench:
    """One scene's benchmark fixture: map, first query frame, its GT, observations per stride."""

    def __init__(self, root: SampleRoot, scene: str, cfg: LocalizerConfig | None = None, seed: int = 0):
        self.root = root
        self.scene = scene
        self.sg = root.scene_graph(scene)
        self.seq = root.sequence(scene, root.scenes[scene].sequences[0])
        self.frame = self.seq.frame(0)
        self.cfg = cfg or preset("paper")
        self.caster = self.sg.caster
        self.n_objects = len(self.sg.objects)
        gt = self.frame.world_from_cam_gt
        if gt is None:
            raise ValueError(f"{scene}: the first sequence has no ground truth to place particles near")
        self.gt_xyz, self.gt_yaw, self.tilt = state_from_pose(gt)
        enc = SimulatedEncoder(self.sg, tuple(self.cfg.patch_grid), SimulatedEncoderConfig(seed=seed))
        self.emb = enc.encode(self.frame, f"{scene}/bench/0")
        self._obs: dict = {}
        self.seed = seed

    def bundle(self, stride: int | None, cfg: LocalizerConfig | None = None):
        cfg = cfg or self.cfg
        intr, grid = self.seq.intrinsics, tuple(cfg.patch_grid)
        if stride is None:  # patch-centre rays (teaching)
            stride = min(intr.width // grid[0], intr.height // grid[1])
        return ray_bundle(intr, int(stride), grid)

    def observation(self, stride: int | None, cfg: LocalizerConfig | None = None):
        cfg = cfg or self.cfg
        b = self.bundle(stride, cfg)
        key = (b.stride, cfg.observation)
        if key not in self._obs:
            self._obs[key] = prepare_frame(self.emb, self.sg.embeddings, b, self.frame.rgb, self.frame.depth,
                                           self.seq.depth_intrinsics, cfg.observation)
        return self._obs[key]

    def particles(self, n: int, where: str = "global", box: float = 1.6, init_cfg=None) -> ParticleSet:
        """n particles: "global" = drawn from the round-1 free-space grid (all of it if n is
        None), "local" = a cube of edge ``box`` around the GT (a later round)."""
        rng = np.random.default_rng(self.seed + 1)
        if where == "local":
            return init_box(self.gt_xyz[None], np.array([self.gt_yaw]), np.array([n]), box, 0.2, rng)
        ps = init_uniform(self.sg, init_cfg or self.cfg.init, rng)
        if n is None:
            return ps
        pick = rng.choice(len(ps), n, replace=len(ps) < n)
        return ParticleSet(ps.xyz[pick], ps.yaw[pick], np.full(n, -np.log(n)))

    # ---------------------------------------------------------------------------------------
    def filter_update(self, ps: ParticleSet, stride: int | None, cfg: LocalizerConfig | None = None,
                      rng: np.random.Generator | None = None, timings: dict | None = None) -> ParticleSet:
        """One full filter update as the localizer runs it (update + resample phases), with
        the cascade when ``cfg.rounds.cascade_stride`` is coarser than ``stride``."""
        cfg = cfg or self.cfg
        obs = self.observation(stride, cfg)
        rng = rng or np.random.default_rng(self.seed)
        rc = cfg.rounds
        t0 = time.perf_counter()
        T = pose_from_state(ps.xyz, ps.yaw, self.tilt)
        t1 = time.perf_counter()
        if rc.cascade_stride is not None and obs.bundle.stride < rc.cascade_stride:
            scores = score_poses_cascade(self.caster, T, obs, self.observation(rc.cascade_stride, cfg),
                                         cfg.observation, self.n_objects, rc.cascade_keep, ps.log_w,
                                         timings=timings)
        else:
            scores, _ = score_poses(self.caster, T, obs, cfg.observation, self.n_objects, timings=timings)
        t2 = time.perf_counter()
        new = update(ps, scores.log_likelihood)
        t3 = time.perf_counter()
        out, _ = kld_resample(new, cfg.resample, rng)
        t4 = time.perf_counter()
        if timings is not None:
            timings["poses"] = t1 - t0
            timings["weights"] = t3 - t2
            timings["resample"] = t4 - t3
        return out

    def raw_cast(self, ps: ParticleSet, stride: int | None, chunk: int | None = None,
                 cfg: LocalizerConfig | None = None) -> Callable[[], None]:
        """A callable that casts exactly the update's rays, in its chunks, on its threads,
        with the rays generated beforehand (nothing but Embree inside)."""
        cfg = cfg or self.cfg
        b = self.bundle(stride, cfg)
        T = pose_from_state(ps.xyz, ps.yaw, self.tilt)
        c = self.caster
        chunk = chunk or c.update_chunk(b.n_rays)
        spans = [(a, min(a + chunk, len(T))) for a in range(0, len(T), chunk)]
        rays = [c.chunk_rays(T[a:e], b) for a, e in spans]
        scene = c.embree_scene

        def work(a, e):
            o, d = rays[a // chunk]
            scene.run(o, d, output=1)

        return lambda: c.map_chunks(work, len(T), chunk)


def measure_config(bench: Bench, n: int, stride: int, where: str, repeats: int,
                   cfg: LocalizerConfig | None = None, box: float = 1.6) -> dict:
    """raw_cast_s, update_s, ratio and the per-stage breakdown of n particles at stride."""
    cfg = cfg or bench.cfg
    ps = bench.particles(n, where, box)
    b = bench.bundle(stride, cfg)
    raw_fn = bench.raw_cast(ps, stride, cfg=cfg)
    stages: dict[str, list] = {}

    def upd():
        tim: dict = {}
        bench.filter_update(ps, stride, cfg, timings=tim)
        for k, v in tim.items():
            stages.setdefault(k, []).append(v)

    # Interleave raw and full repeats so background load hits both alike.
    raw_fn(), upd()
    stages.clear()
    raws, ups, raws_cpu, ups_cpu = [], [], [], []
    for _ in range(repeats):
        for fn, wall, cpu in ((raw_fn, raws, raws_cpu), (upd, ups, ups_cpu)):
            c, t = time.process_time(), time.perf_counter()
            fn()
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    raw, up = float(np.median(raws)), float(np.median(ups))
    rays = n * b.n_rays
    # CPU seconds of the whole process (all threads): less sensitive to other jobs than wall
    # time, so ratio_cpu is the better overhead figure on a shared machine.
    raw_cpu, up_cpu = float(np.median(raws_cpu)), float(np.median(ups_cpu))
    return {"particles": n, "stride": b.stride, "rays": rays, "raw_cast_s": raw, "update_s": up,
            "ratio": up / raw, "raw_cast_cpu_s": raw_cpu, "update_cpu_s": up_cpu,
            "ratio_cpu": up_cpu / max(raw_cpu, 1e-9),
            "mrays_per_s_raw": rays / raw / 1e6, "mrays_per_s_update": rays / up / 1e6,
            "stages_thread_s": {k: float(np.median(v)) for k, v in stages.items()},
            "threads": bench.caster.threads, "repeats": repeats}


def localize_seconds(root: SampleRoot, scene: str, length: int, cfg: LocalizerConfig) -> dict:
    """One full localization (all rounds, PnP included) on the scene's first sequence, timed."""
    from .evaluate import make_window, pairings
    from .localizer import Localizer

    pr = pairings(root, [scene])[0]
    sequence = root.scenes[scene].sequences[0]
    length = min(length, len(root.sequence(scene, sequence)))
    win = make_window(root, pr, sequence, 0, length)
    sg = root.scene_graph(pr.map_scene)
    enc = SimulatedEncoder(sg, tuple(cfg.patch_grid), SimulatedEncoderConfig(seed=cfg.seed))
    loc = Localizer(sg, win, enc, cfg)
    per_round: dict[int, float] = {}
    refine_s = 0.0
    t0 = time.perf_counter()
    snap = None
    for snap in loc.run():
        if snap.phase in ("refine", "done"):  # PnP is not part of the last round's filter time
            refine_s += snap.timings.get("total", 0.0)
        else:
            per_round[snap.round] = per_round.get(snap.round, 0.0) + snap.timings.get("total", 0.0)
    total = time.perf_counter() - t0
    return {"scene": scene, "map": pr.map_scene, "length": length, "seconds": total,
            "s_per_frame": total / length, "position_error_m": snap.pos_error,
            "rotation_error_deg": snap.rot_error,
            "round_seconds": {str(cfg.rounds.strides[r] if r < len(cfg.rounds.strides) else r): v
                              for r, v in sorted(per_round.items())},
            "refine_seconds": refine_s if cfg.refine.enabled else None,
            "refine_accepted": bool(snap.refine.accepted) if snap.refine is not None else None}


def mapping_seconds(root: SampleRoot, scene: str, repeats: int) -> dict:
    """Loading the scene graph from disk and building its Embree caster (fresh each time)."""
    folder = root.root / scene / "map"

    def build():
        sg = SceneGraph.load(folder)
        c = RayCaster([o.mesh() for o in sg.objects])
        c.close()
        return c.build_seconds

    builds = []
    med, _ = _median_time(lambda: builds.append(build()), repeats)
    return {"mapping_s": med, "embree_build_s": float(np.median(builds)),
            "storage_bytes": SceneGraph.storage_bytes(folder)}


def ssim_backends_ms(bench: Bench, stride: int = 20, repeats: int = 5) -> dict:
    """Milliseconds of one update chunk's SSIM (the numpy/OpenCV kernel against the torch
    backend on the CPU, and on CUDA when there is one), best of ``repeats``."""
    from .observation import ssim_score, ssim_score_torch

    b = bench.bundle(stride)
    n = bench.caster.update_chunk(b.n_rays)
    ps = bench.particles(n, "global")
    h = bench.caster.cast_chunk(pose_from_state(ps.xyz, ps.yaw, bench.tilt), b)
    img = h.rgb.reshape(n, b.rows, b.cols, 3)
    hit = (h.mesh_index >= 0).reshape(n, b.rows, b.cols)
    obs = bench.observation(stride)

    def best(fn):
        fn()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return 1000 * min(ts)

    out = {"particles": n, "stride": stride, "numpy": best(lambda: ssim_score(img, hit, obs, 7))}
    try:
        import torch
    except ImportError:  # torch is a dependency, but the harness should not need it
        return out
    out["torch_cpu"] = best(lambda: ssim_score_torch(img, hit, obs, 7, torch.device("cpu")))
    if torch.cuda.is_available():
        out["torch_cuda"] = best(lambda: ssim_score_torch(img, hit, obs, 7, torch.device("cuda")))
    return out


def peak_mem_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_bench(root: SampleRoot, scene: str = "studio", quick: bool = False, repeats: int | None = None,
              plot: str | Path | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """The whole harness; returns the JSON-able result (see docs/performance.md for keys)."""
    say = progress or (lambda m: None)
    rep = repeats or (2 if quick else 5)
    cfg = preset("paper")
    bench = Bench(root, scene, cfg)
    t_all = time.perf_counter()
    # Quick mode: the same code paths on fewer particles (the numbers are then not the
    # paper's configurations; "quick": true says so).
    scale = 0.08 if quick else 1.0

    def np_(n):
        return max(16, int(round(n * scale)))

    configs = {}
    for key, n, s, where, box in (("2500@20", 2500, 20, "global", 1.6), ("800@8", 800, 8, "local", 1.6),
                                  ("800@4", 800, 4, "local", 0.8)):
        say(f"config {key}")
        r = rep if s != 4 else max(2, rep - 2)
        configs[key] = measure_config(bench, np_(n), s, where, r, box=box)
    sched = sum(configs[k]["update_s"] for k in ("2500@20", "800@8", "800@4"))
    # The cascade (rounds.cascade_stride = 20, off in the paper preset): fine rays only for the
    # best quarter of the particles after a stride-20 pass. raw_cast_s is the full update's.
    ccfg = replace(cfg, rounds=replace(cfg.rounds, cascade_stride=20, cascade_keep=0.25))
    cascade = {}
    for key, n, s, box in (("800@8", 800, 8, 1.6), ("800@4", 800, 4, 0.8)):
        say(f"cascade {key}")
        ps = bench.particles(np_(n), "local", box)
        t, _ = _median_time(lambda: bench.filter_update(ps, s, ccfg), rep if s != 4 else max(2, rep - 2))
        cascade[key] = {"update_s": t, "speedup": configs[key]["update_s"] / t,
                        "cascade_stride": 20, "cascade_keep": 0.25}
    sched_c = configs["2500@20"]["update_s"] + sum(c["update_s"] for c in cascade.values())

    say("teaching preset")
    tcfg = preset("teaching")
    tb = Bench(root, scene, tcfg)
    teach = measure_config(tb, np_(1000), None, "global", rep, cfg=tcfg)

    say("initial global update")
    ps0 = bench.particles(None, "global")
    if quick:
        ps0 = ParticleSet(ps0.xyz[: np_(len(ps0))], ps0.yaw[: np_(len(ps0))],
                          np.full(np_(len(ps0)), -np.log(np_(len(ps0)))))
    init_s, _ = _median_time(lambda: bench.filter_update(ps0, 20), max(1, rep // 2))

    say("localization")
    if quick:
        lcfg = replace(preset("ci"), refine=replace(preset("ci").refine, enabled=True))
        loc = localize_seconds(root, _query_scene(root, scene), 2, lcfg)
    else:
        loc = localize_seconds(root, _query_scene(root, scene), 10, cfg)

    say("mapping")
    maps = {name: mapping_seconds(root, name, 1 if quick else 3) for name in root.scenes}

    say("SSIM backends")
    ssim_ms = ssim_backends_ms(bench, repeats=rep)

    say("scaling")
    parts = [500, 1000, 2500, 5000, 10000] if not quick else [50, 100, 200]
    strides = [20, 16, 12, 8, 6, 4] if not quick else [20, 12]
    n_stride = 800 if not quick else 40
    scaling_p = []
    for n in parts:
        ps = bench.particles(n, "global")
        t, c = _median_time(lambda: bench.filter_update(ps, 20), max(2, rep - 2))
        scaling_p.append({"particles": n, "stride": 20, "rays": n * bench.bundle(20).n_rays, "update_s": t,
                          "update_cpu_s": c})
    scaling_s = []
    psl = bench.particles(n_stride, "local", 0.8)
    for s in strides:
        t, c = _median_time(lambda: bench.filter_update(psl, s), 1 if s <= 6 else max(2, rep - 2))
        scaling_s.append({"particles": n_stride, "stride": s, "rays": n_stride * bench.bundle(s).n_rays,
                          "update_s": t, "update_cpu_s": c})
    out = {
        "configs": configs,
        "teaching_updates_per_s": 1.0 / teach["update_s"],
        "teaching": teach,
        "initial_update_s": init_s, "initial_particles": len(ps0),
        "localize_L10_s": loc["seconds"],
        "localize": loc,
        "schedule_20_8_4_s": sched, "paper_gpu_s_per_frame": PAPER_GPU_S_PER_FRAME,
        "cascade": cascade, "schedule_20_8_4_cascade_s": sched_c,
        "mapping_s": {k: v["mapping_s"] for k, v in maps.items()},
        "embree_build_s": {k: v["embree_build_s"] for k, v in maps.items()},
        "storage_bytes": {k: v["storage_bytes"] for k, v in maps.items()},
        "scaling": {"particles": scaling_p, "stride": scaling_s},
        "ssim_chunk_ms": ssim_ms,
        "peak_mem_mb": peak_mem_mb(),
        "scene": scene, "quick": quick, "threads": bench.caster.threads, "repeats": rep,
        "cpu_count": os.cpu_count(), "load_avg": list(os.getloadavg()),
        "bench_seconds": time.perf_counter() - t_all,
    }
    if plot:
        scaling_plot(out, plot)
        out["plot"] = str(plot)
    return out


def _query_scene(root: SampleRoot, scene: str) -> str:
    """The rescan of ``scene`` if there is one (the paper's cross-temporal setting), else it."""
    for name, info in root.scenes.items():
        if info.rescan_of == scene:
            return name
    return scene


def scaling_plot(res: dict, path: str | Path) -> None:
    """Update time (wall and CPU) against rays per update (particles x rays), with the
    least-squares line through the origin: linear cost shows as points on the line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    n_p = res["scaling"]["stride"][0]["particles"] if res["scaling"]["stride"] else 0
    for a, key, lab in ((ax[0], "particles", "particles (stride 20)"), (ax[1], "stride", f"stride ({n_p} particles)")):
        rows = res["scaling"][key]
        x = np.array([r["rays"] for r in rows], float) / 1e6
        for field, style, name in (("update_s", "o-", "wall s"), ("update_cpu_s", "s:", "CPU s (all threads)")):
            y = np.array([r.get(field, np.nan) for r in rows], float)
            if not np.isfinite(y).all():
                continue
            line, = a.plot(x, y, style, label=f"update, {name}")
            k = float((x * y).sum() / (x * x).sum())  # least squares through the origin
            xx = np.linspace(0, x.max() * 1.05, 50)
            a.plot(xx, k * xx, "--", color=line.get_color(), alpha=0.5, label=f"through 0: {k:.3f} s / Mray")
        y0 = [r["update_s"] for r in rows]
        for r, xi, yi in zip(rows, x, y0):
            a.annotate(str(r[key]), (xi, yi), textcoords="offset points", xytext=(5, 5), fontsize=8)
        a.set_xlim(left=0)
        a.set_ylim(bottom=0)
        a.set_xlabel("rays per update (M)")
        a.set_ylabel("seconds per update")
        a.set_title(f"update vs {lab}")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"sg2loc bench: scene {res['scene']}, {res['threads']} threads, load avg "
                 f"{res['load_avg'][0]:.1f}", fontsize=9)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(res: dict) -> str:
    """The human-readable table of a :func:`run_bench` result."""
    lines = [f"scene {res['scene']}, {res['threads']} threads, median of {res['repeats']}"
             f"{' (QUICK: scaled-down particle counts)' if res['quick'] else ''}, load avg "
             f"{res['load_avg'][0]:.2f}", "",
             f"{'config':<10}{'rays':>10}{'raw_cast_s':>12}{'update_s':>10}{'ratio':>7}{'ratio_cpu':>10}"
             f"{'Mrays/s':>9}   stages (thread-s)"]
    for k, c in list(res["configs"].items()) + [("teaching", res["teaching"])]:
        st = ", ".join(f"{n} {v:.3f}" for n, v in c["stages_thread_s"].items() if n != "score_wall")
        lines.append(f"{k:<10}{c['rays']:>10}{c['raw_cast_s']:>12.4f}{c['update_s']:>10.4f}{c['ratio']:>7.2f}"
                     f"{c.get('ratio_cpu', float('nan')):>10.2f}{c['mrays_per_s_raw']:>9.2f}   {st}")
    t = res["teaching"]
    lines += ["", f"schedule 20/8/4 (one update each): {res['schedule_20_8_4_s']:.2f} s per frame "
                  f"(paper, GPU: {res['paper_gpu_s_per_frame']} s)"]
    if "cascade" in res:
        lines += [f"  with the cascade (stride-20 pass, best 25 % re-cast): "
                  f"{res['schedule_20_8_4_cascade_s']:.2f} s per frame; "
                  + ", ".join(f"{k}: {v['update_s']:.3f} s ({v['speedup']:.1f}x)" for k, v in res["cascade"].items())]
    lines += [
              f"teaching @ {t['particles']}: {res['teaching_updates_per_s']:.1f} updates/s "
              f"(update {t['update_s']:.4f} s, raw cast {t['raw_cast_s']:.4f} s, ratio {t['ratio']:.2f})",
              f"initial global update ({res['initial_particles']} particles @ 20): {res['initial_update_s']:.3f} s",
              f"localize L={res['localize']['length']} incl. PnP ({res['localize']['scene']} vs "
              f"{res['localize']['map']}): {res['localize_L10_s']:.2f} s "
              f"({res['localize']['s_per_frame']:.2f} s/frame; per round: "
              + ", ".join(f"stride {k} {v:.1f} s" for k, v in res["localize"]["round_seconds"].items())
              + (f", PnP {res['localize']['refine_seconds']:.1f} s" if res["localize"].get("refine_seconds") is not None else "")
              + ")",
              "", f"{'scene':<16}{'mapping_s':>10}{'embree_s':>10}{'storage':>12}"]
    for k in res["mapping_s"]:
        lines.append(f"{k:<16}{res['mapping_s'][k]:>10.3f}{res['embree_build_s'][k]:>10.3f}"
                     f"{res['storage_bytes'][k] / 1e6:>10.2f}MB")
    lines += ["", "scaling (update_s): particles @ stride 20: "
              + ", ".join(f"{r['particles']}: {r['update_s']:.3f}" for r in res["scaling"]["particles"]),
              f"                    stride @ {res['scaling']['stride'][0]['particles']} particles: "
              + ", ".join(f"s{r['stride']}: {r['update_s']:.3f}" for r in res["scaling"]["stride"]),
              "SSIM of one chunk (" + f"{res['ssim_chunk_ms']['particles']} particles @ {res['ssim_chunk_ms']['stride']}): "
              + ", ".join(f"{k} {v:.2f} ms" for k, v in res["ssim_chunk_ms"].items() if k not in ("particles", "stride")),
              f"peak memory {res['peak_mem_mb']:.0f} MB, harness {res['bench_seconds']:.0f} s"]
    return "\n".join(lines)
