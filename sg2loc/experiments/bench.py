"""The performance harness behind ``sg2loc bench`` (library side; docs/performance.md).

Everything is measured in one process, after a warm-up, as the median of repeated runs:

- ``update_s``: one full filter update through the localizer itself (``Localizer.step`` on an
  ``update`` state, then on the ``resample`` state it returns), on a fresh localizer each
  time, so every timed update also pays the frame's preparation (``prepare_frame``; the
  encoder's outputs are reused as over a window's rounds, and timed apart as ``encode_s``):
  poses, ray generation, cast, label lookup and patch vote, semantic / depth / SSIM scores,
  likelihood, weight update, snapshot and KLD resampling. There is no copy of the update here;
- ``raw_cast_s``: Embree casting exactly the rays of that update (the poses and bundles it
  cast, recorded from an untimed ``Localizer.step``, in its chunks, on the caster's threads),
  rays generated beforehand: the floor;
- ``ratio = update_s / raw_cast_s`` and the per-stage breakdown the step's snapshot carries.

``compare_kernels`` (``sg2loc bench --kernels compare``) measures the schedule and the teaching
preset with the numpy reference and the compiled kernels (``observation.kernels``) back to back.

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

from sg2loc.core.config import LocalizerConfig, preset
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.core.filter import ParticleSet, init_box, init_uniform
from sg2loc.core.geometry import Intrinsics, RayBundle, pose_from_state, state_from_pose
from sg2loc.core.localizer import FilterState, Localizer, QueryWindow
from sg2loc.core.raycast import RayCaster
from sg2loc.core.scene import SceneGraph

PAPER_GPU_S_PER_FRAME = 2.9  #: the paper's reported time per frame on a GPU (Table "runtime", 3RScan)

#: The paper's timing setup, as far as it states it, stated next to ours in the results
#: (docs/performance.md, "The paper's 2.9 s").
PAPER_SETUP = {
    "s_per_frame": PAPER_GPU_S_PER_FRAME,
    "pnp_s": 4.2,
    "what": "average per-frame integration of a localization on 3RScan (state transitions, "
            "per-image embeddings, ray casting from all particles, resampling); PnP apart, once",
    "device": "GPU (model not stated), ray casting of all particles in parallel",
    "dataset": "3RScan",
    "image": [960, 540],
    "image_note": "3RScan colour frames as stored (docs/datasets.md); the paper gives no size",
    "patch_grid": [16, 9],
    "particles": "roughly 2500 on 3RScan (3200 on ScanNet)",
    "strides": [20, 8, 4],
}
PAPER_IMAGE = (960, 540)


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


class _RecordingCaster:
    """A RayCaster that records the (poses (n, 4, 4), bundle) of every ``cast_chunk``: the
    rays an update casts, whatever its chunks or cascade. Everything else is the caster's."""

    def __init__(self, caster: RayCaster):
        self._caster = caster
        self.chunks: list[tuple[np.ndarray, RayBundle]] = []

    def __getattr__(self, name):
        return getattr(self._caster, name)

    def cast_chunk(self, world_from_cam, bundle, **kw):
        self.chunks.append((np.asarray(world_from_cam, np.float32).reshape(-1, 4, 4).copy(), bundle))
        return self._caster.cast_chunk(world_from_cam, bundle, **kw)


class Bench:
    """One scene's benchmark fixture: the map and the first two frames of its first sequence
    as a query window (an update of frame 0 is followed by its resample; the last frame's is
    not). ``intrinsics``: cast with another camera (e.g. the paper's image size) than the
    sequence's; the query images are resampled to it by ``prepare_frame``."""

    def __init__(self, root: SampleRoot, scene: str, cfg: LocalizerConfig | None = None, seed: int = 0,
                 intrinsics: Intrinsics | None = None):
        self.root = root
        self.scene = scene
        self.sg = root.scene_graph(scene)
        seq_name = root.scenes[scene].sequences[0]
        self.seq = root.sequence(scene, seq_name)
        if len(self.seq) < 2:
            raise ValueError(f"{scene}/{seq_name}: the bench needs a sequence of at least 2 frames")
        frames = (self.seq.frame(0), self.seq.frame(1))
        self.frame = frames[0]
        self.cfg = cfg or preset("paper")
        self.caster = self.sg.caster
        self.n_objects = len(self.sg.objects)
        gt = self.frame.world_from_cam_gt
        if gt is None:
            raise ValueError(f"{scene}: the first sequence has no ground truth to place particles near")
        self.gt_xyz, self.gt_yaw, _ = state_from_pose(gt)
        self.intrinsics = intrinsics or self.seq.intrinsics
        self.window = QueryWindow(frames=frames, keys=tuple(f"{scene}/{seq_name}/{f.frame_id}" for f in frames),
                                  intrinsics=self.intrinsics, depth_intrinsics=self.seq.depth_intrinsics)
        self.tilt = self.window.tilt(0)  # the localizer's tilt of frame 0 (from odometry gravity)
        self._base: dict[tuple, Localizer] = {}  # per patch grid: holds the encoder's outputs
        self.seed = seed

    def round_of(self, stride: int | None, cfg: LocalizerConfig | None = None) -> tuple[LocalizerConfig, int]:
        """(config, round) whose update casts at ``stride``: the round of ``cfg`` with that
        stride, else ``cfg`` with that one stride (the scaling strides). Patch-centre rays
        (teaching) and ``stride=None``: round 0."""
        cfg = cfg or self.cfg
        strides = tuple(int(s) for s in cfg.rounds.strides)
        if cfg.patch_centre_rays or stride is None:
            return cfg, 0
        if int(stride) in strides:
            return cfg, strides.index(int(stride))
        return replace(cfg, rounds=replace(cfg.rounds, strides=(int(stride),))), 0

    def localizer(self, cfg: LocalizerConfig | None = None) -> Localizer:
        """A fresh localizer on the window: no observation of the frame is prepared yet
        (``prepare_frame`` runs again), the encoder's outputs are reused (``with_config``), as
        the localizer reuses them over the rounds of a window (timed apart: ``encode_s``)."""
        cfg = cfg or self.cfg
        grid = tuple(cfg.patch_grid)
        if grid not in self._base:
            enc = SimulatedEncoder(self.sg, grid, SimulatedEncoderConfig(seed=self.seed))
            self._base[grid] = Localizer(self.sg, self.window, enc, cfg)
        return self._base[grid].with_config(cfg)

    def encode_seconds(self, repeats: int) -> float:
        """Median seconds of the (simulated) encoder on frame 0: the per-frame cost that
        ``update_s`` leaves out (a real encoder is a network; the paper's runs on the GPU)."""
        loc = self.localizer()
        return _median_time(lambda: loc.encoder.encode(self.window.frames[0], self.window.keys[0]), repeats)[0]

    def bundle(self, stride: int | None, cfg: LocalizerConfig | None = None) -> RayBundle:
        """The bundle the localizer casts at ``stride`` (patch centres for ``None`` / teaching)."""
        rcfg, r = self.round_of(stride, cfg)
        return self.localizer(rcfg).bundle(r)

    def update_state(self, ps: ParticleSet, round_: int) -> FilterState:
        """The filter state just before round ``round_``'s update of frame 0 with particles ``ps``."""
        rng = np.random.default_rng(self.seed)
        return FilterState(round=round_, frame=0, next_phase="update", particles=ps,
                           rng_state=rng.bit_generator.state)

    def particles(self, n: int | None, where: str = "global", box: float = 1.6, init_cfg=None) -> ParticleSet:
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
                      timings: dict | None = None) -> ParticleSet:
        """One full filter update as the localizer runs it: ``Localizer.step`` on the update
        state (which prepares the frame, casts, scores and weights; the cascade when
        ``cfg.rounds.cascade_stride`` is coarser than ``stride``), then on the resample state it
        returns. A fresh localizer each call: the frame's ``prepare_frame`` is paid every time.

        ``timings`` (if given) receives the update snapshot's stages ("prepare" wall s;
        "raycast", "semantic", "depth", "ssim" thread-s; "score_wall"), "update_phase" and
        "resample_phase" (each step's own wall time) and "snapshots" (the wall time of the two
        steps outside their phases: the display copies and the MLE / GT label renders)."""
        rcfg, r = self.round_of(stride, cfg)
        loc = self.localizer(rcfg)
        t0 = time.perf_counter()
        st, up = loc.step(self.update_state(ps, r))
        st, rs = loc.step(st)
        t2 = time.perf_counter()
        if (up.phase, rs.phase) != ("update", "resample"):
            raise RuntimeError(f"bench: expected an update and a resample step, got {up.phase} and {rs.phase}")
        if timings is not None:
            timings.update({k: v for k, v in up.timings.items() if k != "total"})
            timings["update_phase"] = up.timings["total"]
            timings["resample_phase"] = rs.timings["total"]
            timings["snapshots"] = (t2 - t0) - up.timings["total"] - rs.timings["total"]
        return st.particles

    def raw_cast(self, ps: ParticleSet, stride: int | None,
                 cfg: LocalizerConfig | None = None) -> tuple[Callable[[], None], int]:
        """(a callable that casts exactly the rays of one update of ``ps`` at ``stride``, their
        count). The poses and bundles are those the update casts, recorded from one untimed
        ``Localizer.step``; the callable casts them in the update's chunks on the caster's
        threads with the rays generated beforehand (nothing but Embree inside)."""
        rcfg, r = self.round_of(stride, cfg)
        loc = self.localizer(rcfg)
        rec = _RecordingCaster(self.caster)
        loc.caster = rec
        loc.step(self.update_state(ps, r))
        if not rec.chunks:
            raise RuntimeError("bench: the update cast nothing through Localizer.caster; cannot record its rays")
        c = self.caster
        rays = [c.chunk_rays(T, b) for T, b in rec.chunks]

        def work(a: int, e: int) -> None:
            for i in range(a, e):
                o, d = rays[i]
                c.trace(o, d, len(d) // len(o))  # the Embree call of RayCaster._trace

        return (lambda: c.map_chunks(work, len(rays), 1)), int(sum(len(d) for _, d in rays))


def measure_config(bench: Bench, n: int, stride: int | None, where: str, repeats: int,
                   cfg: LocalizerConfig | None = None, box: float = 1.6) -> dict:
    """raw_cast_s, update_s, ratio and the per-stage breakdown of n particles at stride."""
    cfg = cfg or bench.cfg
    ps = bench.particles(n, where, box)
    b = bench.bundle(stride, cfg)
    raw_fn, rays = bench.raw_cast(ps, stride, cfg)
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
    # CPU seconds of the whole process (all threads): less sensitive to other jobs than wall
    # time, so ratio_cpu is the better overhead figure on a shared machine.
    raw_cpu, up_cpu = float(np.median(raws_cpu)), float(np.median(ups_cpu))
    return {"particles": n, "stride": b.stride, "rays_per_particle": b.n_rays, "rays": rays,
            "raw_cast_s": raw, "update_s": up,
            "ratio": up / raw, "raw_cast_cpu_s": raw_cpu, "update_cpu_s": up_cpu,
            "ratio_cpu": up_cpu / max(raw_cpu, 1e-9),
            "mrays_per_s_raw": rays / raw / 1e6, "mrays_per_s_update": rays / up / 1e6,
            "stages_thread_s": {k: float(np.median(v)) for k, v in stages.items()},
            "threads": bench.caster.threads, "repeats": repeats}


def learned_seconds(root: SampleRoot, scene: str, grid, repeats: int, quick: bool,
                    progress: Callable[[str], None] | None = None) -> dict:
    """The learned encoder (the default) of ``scene``'s queries' map: encoding one query frame
    (median over the first sequence's frames, ``repeats`` passes; the weights shipped or
    cached, loaded before timing) and training it from scratch into a throw-away cache (the
    default recipe; ``quick``: the ``tiny`` preset, seconds, and says so)."""
    import tempfile

    from sg2loc.learned.choice import LearnedEncoderFactory, learned_config, learned_encoder

    from sg2loc.io.datasets.pairing import pairings

    qscene = _query_scene(root, scene)
    pr = pairings(root, [qscene])[0]
    seq = root.sequence(qscene, root.scenes[qscene].sequences[0])
    sg = root.scene_graph(pr.map_scene)
    enc, src = LearnedEncoderFactory().get(root, pr.map_scene, grid, seq.intrinsics, sg)
    frames = [seq.frame(k) for k in range(min(len(seq), 8))]
    enc.encode(frames[0], "warm-up")
    times = []
    for r in range(repeats):
        for k, f in enumerate(frames):
            t0 = time.perf_counter()
            enc.encode(f, f"bench/{r}/{k}")
            times.append(time.perf_counter() - t0)
    preset_name = "tiny" if quick else "default"
    if progress:
        progress(f"training the learned encoder of {pr.map_scene} ({preset_name} recipe)")
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        trained, _ = learned_encoder(sg, None, grid, seq.intrinsics, learned_config(preset_name), cache_dir=d)
        train_s = time.perf_counter() - t0
    rep = trained.report
    return {"map": pr.map_scene, "weights": src.source, "networks": src.networks,
            "encode_ms_per_frame": 1e3 * float(np.median(times)), "encode_frames": len(times),
            "train_preset": preset_name, "train_s": train_s, "train_render_s": rep.render_seconds,
            "train_steps_s": rep.train_seconds}


def localize_seconds(root: SampleRoot, scene: str, length: int, cfg: LocalizerConfig) -> dict:
    """One full localization (all rounds, PnP included) on the scene's first sequence, timed,
    with the default encoder (the map's learned one; its encoding is part of the time)."""
    from sg2loc.learned.choice import LearnedEncoderFactory

    from sg2loc.io.datasets.pairing import pairings

    from .windows import make_window

    pr = pairings(root, [scene])[0]
    sequence = root.scenes[scene].sequences[0]
    length = min(length, len(root.sequence(scene, sequence)))
    win = make_window(root, pr, sequence, 0, length)
    sg = root.scene_graph(pr.map_scene)
    enc = LearnedEncoderFactory().for_window(root, pr, cfg, sg, win)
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
    return {"scene": scene, "map": pr.map_scene, "length": length, "encoder": "learned", "seconds": total,
            "s_per_frame": total / length, "position_error_m": snap.pos_error,
            "rotation_error_deg": snap.rot_error,
            "round_seconds": {str(cfg.rounds.strides[r] if r < len(cfg.rounds.strides) else r): v
                              for r, v in sorted(per_round.items())},
            "refine_seconds": refine_s if cfg.refine.enabled else None,
            "filter_s_per_frame": sum(per_round.values()) / length,
            "particles_per_update": [int(n) for n in snap.state.round_particles],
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
    """Milliseconds of one update chunk's SSIM (the numpy/OpenCV kernel against the compiled
    one, ``observation.kernels = "numba"``, and the torch backend on the CPU, and on CUDA when
    there is one), best of ``repeats``."""
    from sg2loc.core.observation import ssim_score, ssim_score_torch

    rcfg, r = bench.round_of(stride)
    loc = bench.localizer(rcfg)
    b = loc.bundle(r)
    obs = loc.observation(0, r)
    n = bench.caster.update_chunk(b.n_rays)
    ps = bench.particles(n, "global")
    h = bench.caster.cast_chunk(pose_from_state(ps.xyz, ps.yaw, bench.tilt), b)
    img = h.rgb.reshape(n, b.rows, b.cols, 3)
    hit = (h.mesh_index >= 0).reshape(n, b.rows, b.cols)

    def best(fn):
        fn()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return 1000 * min(ts)

    out = {"particles": n, "stride": stride, "numpy": best(lambda: ssim_score(img, hit, obs, 7))}
    from sg2loc.core import kernels

    if kernels.load():  # the compiled kernel on the same render (not the flat-colour lookup)
        kernels.warm_up()
        C = img.shape[-1]
        my, syy = (np.array(np.moveaxis(m, -1, 0), np.float32, order="C") for m in obs.box_moments(7))
        mesh = np.ascontiguousarray(h.mesh_index, np.int32)
        render = np.ascontiguousarray(img.reshape(n, b.n_rays, C), np.float32)
        res = np.empty(n, np.float32)
        out["numba"] = best(lambda: kernels.ssim_scores(mesh, np.zeros((1, C), np.float32), render, False,
                                                        b.rows, b.cols, obs.kernel_inputs["rgb"], my, syy, 7, res))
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


#: The paper's per-frame schedule as the bench times it: (key, particles, stride, where, box).
SCHEDULE = (("2500@20", 2500, 20, "global", 1.6), ("800@8", 800, 8, "local", 1.6), ("800@4", 800, 4, "local", 0.8))


def _schedule(bench: Bench, np_: Callable[[int], int], rep: int, say, label: str = "",
              cfg: LocalizerConfig | None = None) -> dict:
    """measure_config of every SCHEDULE entry (fewer repeats at stride 4)."""
    out = {}
    for key, n, s, where, box in SCHEDULE:
        say(f"{label}{key}")
        out[key] = measure_config(bench, np_(n), s, where, rep if s != 4 else max(2, rep - 2), cfg=cfg, box=box)
    return out


def _setup(bench: Bench, configs: dict, cfg: LocalizerConfig) -> dict:
    """Image, patch grid, particles, strides and rays per particle of a measured schedule."""
    K = bench.intrinsics
    return {"scene": bench.scene, "image": [K.width, K.height],
            "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
            "patch_grid": list(cfg.patch_grid),
            "particles": [c["particles"] for c in configs.values()],
            "strides": [c["stride"] for c in configs.values()],
            "rays_per_particle": [c["rays_per_particle"] for c in configs.values()],
            "schedule_s": sum(c["update_s"] for c in configs.values()),
            "schedule_raw_cast_s": sum(c["raw_cast_s"] for c in configs.values())}


def run_bench(root: SampleRoot, scene: str = "studio", quick: bool = False, repeats: int | None = None,
              plot: str | Path | None = None, progress: Callable[[str], None] | None = None,
              kernels: str | None = None) -> dict:
    """The whole harness; returns the JSON-able result (see docs/performance.md for keys).
    ``kernels``: every configuration with ``observation.kernels`` set to it (None: the presets')."""
    say = progress or (lambda m: None)
    rep = repeats or (2 if quick else 5)
    cfg = preset("paper") if kernels is None else with_kernels(preset("paper"), kernels)
    bench = Bench(root, scene, cfg)
    t_all = time.perf_counter()
    # Quick mode: the same code paths on fewer particles (the numbers are then not the
    # paper's configurations; "quick": true says so).
    scale = 0.08 if quick else 1.0

    def np_(n):
        return max(16, int(round(n * scale)))

    configs = _schedule(bench, np_, rep, say, "config ")
    sched = sum(configs[k]["update_s"] for k in ("2500@20", "800@8", "800@4"))
    # The cascade (rounds.cascade_stride = 20, off in the paper preset): fine rays only for the
    # best quarter of the particles after a stride-20 pass; its raw cast is its own rays.
    ccfg = replace(cfg, rounds=replace(cfg.rounds, cascade_stride=20, cascade_keep=0.25))
    cascade = {}
    for key, n, s, where, box in SCHEDULE[1:]:
        say(f"cascade {key}")
        c = measure_config(bench, np_(n), s, where, rep if s != 4 else max(2, rep - 2), cfg=ccfg, box=box)
        cascade[key] = {**c, "speedup": configs[key]["update_s"] / c["update_s"],
                        "cascade_stride": 20, "cascade_keep": 0.25}
    sched_c = configs["2500@20"]["update_s"] + sum(c["update_s"] for c in cascade.values())

    # The same schedule at the paper's image size (3RScan 960 x 540, 16 x 9 patches): the
    # sample camera's intrinsics scaled, so every stride casts 2.25x the rays.
    pbench = Bench(root, scene, cfg, intrinsics=bench.intrinsics.scaled(*PAPER_IMAGE))
    paper_configs = _schedule(pbench, np_, max(2, rep - 2), say, f"{PAPER_IMAGE[0]}x{PAPER_IMAGE[1]} ")
    # The paper's "roughly 2500 particles" in every round (update only: the bound if the later
    # rounds kept them all; ours re-initialise with what KLD kept).
    say(f"{PAPER_IMAGE[0]}x{PAPER_IMAGE[1]} 2500 at every stride")
    all2500 = {}
    for key, n, s, where, box in SCHEDULE[1:]:
        ps = pbench.particles(np_(2500), where, box)
        all2500[f"{np_(2500)}@{s}"], _ = _median_time(lambda: pbench.filter_update(ps, s), 1, warmup=0)

    encode_s = bench.encode_seconds(rep)

    say("teaching preset")
    tcfg = preset("teaching") if kernels is None else with_kernels(preset("teaching"), kernels)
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
        lcfg = lcfg if kernels is None else with_kernels(lcfg, kernels)
        loc = localize_seconds(root, _query_scene(root, scene), 2, lcfg)
    else:
        loc = localize_seconds(root, _query_scene(root, scene), 10, cfg)

    say("learned encoder")
    learned = learned_seconds(root, scene, tuple(cfg.patch_grid), max(1, rep // 2), quick, say)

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

    ours = _setup(bench, configs, cfg)
    ours.update({"device": f"CPU, {bench.caster.threads} threads", "schedule_cascade_s": sched_c,
                 "encode_s": encode_s,
                 "localize_length": loc["length"], "localize_preset": "ci" if quick else "paper",
                 "localize_filter_s_per_frame": loc["filter_s_per_frame"],
                 "localize_particles_per_update": loc["particles_per_update"],
                 "localize_pnp_s": loc["refine_seconds"]})
    at_paper = _setup(pbench, paper_configs, cfg)
    at_paper.update({"device": ours["device"], "configs": paper_configs,
                     "update_s_2500_every_stride": all2500,
                     "schedule_2500_every_stride_s": paper_configs["2500@20"]["update_s"] + sum(all2500.values())})
    out = {
        "configs": configs,
        "teaching_updates_per_s": 1.0 / teach["update_s"],
        "teaching": teach,
        "initial_update_s": init_s, "initial_particles": len(ps0), "encode_s": encode_s,
        "learned": learned,
        "localize_L10_s": loc["seconds"],
        "localize": loc,
        "schedule_20_8_4_s": sched, "paper_gpu_s_per_frame": PAPER_GPU_S_PER_FRAME,
        "cascade": cascade, "schedule_20_8_4_cascade_s": sched_c,
        "paper_comparison": {"paper": PAPER_SETUP, "ours": ours, "ours_at_paper_image": at_paper},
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


def with_kernels(cfg: LocalizerConfig, kernels: str) -> LocalizerConfig:
    """``cfg`` with ``observation.kernels = kernels`` ("numba" or "numpy")."""
    from sg2loc.core.config import validate

    out = replace(cfg, observation=replace(cfg.observation, kernels=kernels))
    validate(out)
    return out


KERNEL_KINDS = ("numpy", "numba")


def compare_kernels(root: SampleRoot, scene: str = "studio", quick: bool = False, repeats: int | None = None,
                    runs: int = 3, localize: bool = True, progress: Callable[[str], None] | None = None,
                    first_run: int = 0) -> dict:
    """The numpy reference against the compiled kernels (``observation.kernels``) in one
    process: ``runs`` rounds, each measuring every SCHEDULE configuration and the teaching
    preset with both kernels back to back (the order alternating from round to round, so
    drifting background load hits both alike), and, unless ``localize`` is False, one L=10
    paper-preset localization with each. Every measurement carries the load average at its
    start (``first_run``: the index of the first round, for a series split over processes).
    -> {"runs": [{kind: {config: measure_config result, "teaching": ..., "localize": ...}}],
    "summary": {kind: {config: {"ratio": [...], "ratio_cpu": [...], "update_s": [...]}, ...}}, ...}."""
    from sg2loc.core import kernels as K

    say = progress or (lambda m: None)
    rep = repeats or (2 if quick else 5)
    scale = 0.08 if quick else 1.0

    def np_(n):
        return max(16, int(round(n * scale)))

    t_load = time.perf_counter()
    warm_s = K.warm_up()  # compile, or load from the cache (docs/performance.md)
    warm_s = warm_s or (time.perf_counter() - t_load)
    cfg = preset("paper")
    tcfg = preset("teaching")
    bench = Bench(root, scene, cfg)
    tb = Bench(root, scene, tcfg)
    qscene = _query_scene(root, scene)
    out_runs = []
    summary: dict = {k: {} for k in KERNEL_KINDS}
    t_all = time.perf_counter()
    for r in range(runs):
        order = KERNEL_KINDS if (r + first_run) % 2 == 0 else KERNEL_KINDS[::-1]
        one: dict = {k: {} for k in KERNEL_KINDS}
        keys = [(key, n, st, where, box, bench, cfg) for key, n, st, where, box in SCHEDULE]
        keys.append(("teaching", 1000, None, "global", 1.6, tb, tcfg))
        for key, n, st, where, box, b, c in keys:
            for kind in order:
                say(f"run {r + 1}/{runs} {key} {kind}")
                load = os.getloadavg()[0]
                m = measure_config(b, np_(n), st, where, rep if st != 4 else max(2, rep - 2),
                                   cfg=with_kernels(c, kind), box=box)
                m["load_avg_1min"] = load
                one[kind][key] = m
                s = summary[kind].setdefault(key, {"ratio": [], "ratio_cpu": [], "update_s": [], "raw_cast_s": []})
                for f in s:
                    s[f].append(m[f])
        if localize:
            for kind in order:
                say(f"run {r + 1}/{runs} localization L=10 {kind}")
                load = os.getloadavg()[0]
                lc = with_kernels(cfg, kind) if not quick else with_kernels(
                    replace(preset("ci"), refine=replace(preset("ci").refine, enabled=True)), kind)
                loc = localize_seconds(root, qscene, 2 if quick else 10, lc)
                loc["load_avg_1min"] = load
                one[kind]["localize"] = loc
                summary[kind].setdefault("localize_s", []).append(loc["seconds"])
        for kind in KERNEL_KINDS:
            summary[kind].setdefault("teaching_updates_per_s", []).append(1.0 / one[kind]["teaching"]["update_s"])
        out_runs.append(one)
    return {"runs": out_runs, "summary": summary, "warm_up_s": warm_s, "scene": scene, "quick": quick,
            "repeats": rep, "threads": bench.caster.threads, "cpu_count": os.cpu_count(),
            "load_avg_end": list(os.getloadavg()), "bench_seconds": time.perf_counter() - t_all}


def format_kernels_table(res: dict) -> str:
    """The human-readable table of a :func:`compare_kernels` result."""
    s = res["summary"]
    runs = len(res["runs"])
    lines = [f"scene {res['scene']}, {res['threads']} threads, median of {res['repeats']}, {runs} interleaved runs"
             f"{' (QUICK)' if res['quick'] else ''}; kernels warm-up {res['warm_up_s']:.2f} s; load avg at the end "
             f"{res['load_avg_end'][0]:.2f}", "",
             f"{'config':<10}{'kernels':>8}  {'ratio, runs':<24}{'ratio_cpu, runs':<24}{'update_s, runs':<30}load"]
    keys = [k for k in s["numpy"] if isinstance(s["numpy"][k], dict)]
    for key in keys:
        for kind in KERNEL_KINDS:
            d = s[kind][key]
            loads = [r[kind][key]["load_avg_1min"] for r in res["runs"]]
            lines.append(f"{key:<10}{kind:>8}  {' / '.join(f'{v:.2f}' for v in d['ratio']):<24}"
                         f"{' / '.join(f'{v:.2f}' for v in d['ratio_cpu']):<24}"
                         f"{' / '.join(f'{v:.3f}' for v in d['update_s']):<30}"
                         f"{min(loads):.1f}-{max(loads):.1f}")
    for kind in KERNEL_KINDS:
        lines.append(f"teaching updates/s ({kind}): "
                     + " / ".join(f"{v:.1f}" for v in s[kind]["teaching_updates_per_s"]))
    for kind in KERNEL_KINDS:
        if "localize_s" in s[kind]:
            errs = [(r[kind]["localize"]["position_error_m"], r[kind]["localize"]["rotation_error_deg"]) for r in res["runs"]]
            lines.append(f"localization ({kind}): " + " / ".join(f"{v:.2f} s" for v in s[kind]["localize_s"])
                         + "; errors " + ", ".join(f"{e[0] * 100:.2f} cm {e[1]:.3f} deg" for e in errs))
    return "\n".join(lines)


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
    pc = res.get("paper_comparison", {})
    big = pc.get("ours_at_paper_image", {})
    size = "x".join(map(str, big.get("image", [])))
    rows = list(res["configs"].items()) + [("teaching", res["teaching"])]
    rows += [(f"c{k}", v) for k, v in res.get("cascade", {}).items()]  # c = with the cascade
    rows += [(f"{k} {size}", v) for k, v in big.get("configs", {}).items()]
    for k, c in rows:
        st = ", ".join(f"{n} {v:.3f}" for n, v in c["stages_thread_s"].items() if n != "score_wall")
        lines.append(f"{k:<10}{c['rays']:>10}{c['raw_cast_s']:>12.4f}{c['update_s']:>10.4f}{c['ratio']:>7.2f}"
                     f"{c.get('ratio_cpu', float('nan')):>10.2f}{c['mrays_per_s_raw']:>9.2f}   {st}")
    t = res["teaching"]
    lines += ["", f"schedule 20/8/4 (one update each): {res['schedule_20_8_4_s']:.2f} s per frame "
                  f"(paper, GPU: {res['paper_gpu_s_per_frame']} s)"]
    if pc:
        p, o = pc["paper"], pc["ours"]

        def setup(d):
            return (f"{d['image'][0]}x{d['image'][1]}, {d['patch_grid'][0]}x{d['patch_grid'][1]} patches, "
                    f"particles {'/'.join(map(str, d['particles']))} at strides {'/'.join(map(str, d['strides']))}")

        lines += [f"  paper: {p['s_per_frame']} s per frame on a GPU, PnP {p['pnp_s']} s once ({p['dataset']} "
                  f"{p['image'][0]}x{p['image'][1]}, {p['patch_grid'][0]}x{p['patch_grid'][1]} patches, "
                  f"{p['particles']})",
                  f"  ours ({o['device']}, {o['scene']} {setup(o)}): {o['schedule_s']:.2f} s; the L={o['localize_length']} "
                  f"{o['localize_preset']} localization's filter: {o['localize_filter_s_per_frame']:.2f} s per frame "
                  f"(particles per update {min(o['localize_particles_per_update'])}-{max(o['localize_particles_per_update'])})",
                  f"  ours at the paper's image size ({setup(big)}): {big['schedule_s']:.2f} s per frame; "
                  f"with {big['particles'][0]} particles at every stride {big['schedule_2500_every_stride_s']:.2f} s"]
    if "cascade" in res:
        lines += [f"  with the cascade (stride-20 pass, best 25 % re-cast): "
                  f"{res['schedule_20_8_4_cascade_s']:.2f} s per frame; "
                  + ", ".join(f"{k}: {v['update_s']:.3f} s ({v['speedup']:.1f}x)" for k, v in res["cascade"].items())]
    lines += [
              f"teaching @ {t['particles']}: {res['teaching_updates_per_s']:.1f} updates/s "
              f"(update {t['update_s']:.4f} s, raw cast {t['raw_cast_s']:.4f} s, ratio {t['ratio']:.2f})",
              f"initial global update ({res['initial_particles']} particles @ 20): {res['initial_update_s']:.3f} s",
              f"oracle encoder (simulated, reads the frame's GT labels) on one frame, outside update_s: "
              f"{res['encode_s'] * 1000:.1f} ms",
              *([] if "learned" not in res else [
                  f"learned encoder of {res['learned']['map']} ({res['learned']['networks']} networks, "
                  f"{res['learned']['weights']}): {res['learned']['encode_ms_per_frame']:.1f} ms per frame; training "
                  f"it ({res['learned']['train_preset']} recipe): {res['learned']['train_s']:.1f} s (render "
                  f"{res['learned']['train_render_s']:.1f} s, steps {res['learned']['train_steps_s']:.1f} s)"]),
              f"localize L={res['localize']['length']} with the learned encoder, incl. PnP ({res['localize']['scene']} vs "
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
