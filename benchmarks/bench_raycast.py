"""Per-scene map statistics and caster throughput: objects, map vertices, storage, Embree build
time, rays/s on 2500 free-space poses x stride 20 (the first-round update), and the full update
(cast + labels + semantic + depth + SSIM). Speed lives here, not in tests.

    python benchmarks/bench_raycast.py [--root sample_scenes] [--poses 2500] [--repeats 5]
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from sg2loc.core.config import InitConfig, ObservationConfig  # noqa: E402
from sg2loc.io.datasets.native import SampleRoot, default_root  # noqa: E402
from sg2loc.core.encoders import SimulatedEncoder  # noqa: E402
from sg2loc.core.filter import init_uniform  # noqa: E402
from sg2loc.core.geometry import pose_from_state, ray_bundle, tilt_matrix  # noqa: E402
from sg2loc.core.observation import prepare_frame, score_poses  # noqa: E402
from sg2loc.core.raycast import RayCaster  # noqa: E402
from sg2loc.core.scene import SceneGraph  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=str(default_root()))
    ap.add_argument("--poses", type=int, default=2500)
    ap.add_argument("--stride", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json")
    a = ap.parse_args()
    root = SampleRoot(a.root)
    rows = []
    for name in root.scenes:
        sg = root.scene_graph(name)
        seq = root.sequence(name, root.scenes[name].sequences[0])
        builds = []
        for _ in range(3):
            c = RayCaster([o.mesh() for o in sg.objects])
            builds.append(c.build_seconds)
            c.close()
        caster = sg.caster
        rng = np.random.default_rng(0)
        ps = init_uniform(sg, InitConfig(), rng)
        pick = rng.choice(len(ps), a.poses, replace=len(ps) < a.poses)
        T = pose_from_state(ps.xyz[pick], ps.yaw[pick], tilt_matrix(-0.1, 0.02))
        b = ray_bundle(seq.intrinsics, a.stride, (16, 9))
        caster.cast(T[:64], b)  # warm up
        ts = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            caster.cast(T, b, rgb=False)
            ts.append(time.perf_counter() - t)
        f = seq.frame(0)
        cfg = ObservationConfig()
        obs = prepare_frame(SimulatedEncoder(sg).encode(f, "bench"), sg.embeddings, b, f.rgb, f.depth,
                            seq.depth_intrinsics, cfg)
        us, stages = [], {}
        for _ in range(a.repeats):
            tim = {}
            t = time.perf_counter()
            score_poses(caster, T, obs, cfg, len(sg.objects), timings=tim)
            us.append(time.perf_counter() - t)
            for k, v in tim.items():
                stages.setdefault(k, []).append(v)
        rays = a.poses * b.n_rays
        rows.append({
            "scene": name, "objects": len(sg.objects), "map_vertices": sg.n_vertices,
            "map_triangles": sg.n_faces,
            "storage_bytes": SceneGraph.storage_bytes(root.root / name / "map"),
            "embree_build_ms": 1000 * float(np.median(builds)),
            "rays": rays, "cast_s": float(np.median(ts)), "mrays_per_s": rays / float(np.median(ts)) / 1e6,
            "update_s": float(np.median(us)),
            "stages_thread_s": {k: round(float(np.median(v)), 4) for k, v in stages.items()},
            "threads": caster.threads,
        })
    print(f"{'scene':<15}{'objects':>8}{'map verts':>10}{'storage':>10}{'build':>9}{'Mrays/s':>9}{'cast s':>8}{'update s':>9}")
    for r in rows:
        print(f"{r['scene']:<15}{r['objects']:>8}{r['map_vertices']:>10}{r['storage_bytes'] / 1e6:>8.2f}MB"
              f"{r['embree_build_ms']:>7.1f}ms{r['mrays_per_s']:>9.2f}{r['cast_s']:>8.3f}{r['update_s']:>9.3f}")
    print(f"({a.poses} poses x stride {a.stride} = {rows[0]['rays'] / a.poses:.0f} rays each, "
          f"{rows[0]['threads']} threads, median of {a.repeats}; update = cast + labels + semantic + depth + RGB SSIM)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
