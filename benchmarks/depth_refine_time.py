"""Time and convergence of the depth refinement (sg2loc/core/depth_refine.py), per window.

For the first L-frame window of every query sequence of a dataset, the stage runs from the
window's ground-truth last pose offset by 0.15 m and 3° of yaw (the filter's typical last
error on coarse maps; the perturbation test's offset; ``--shift 0 --yaw 0`` is the null test:
how far the stage moves a perfect pose, i.e. the map's and the ground truth's bias), once with each solver variant, the
variants interleaved per window so that load hits both alike. Reported per window and
variant: wall seconds, CPU seconds of the process (both threads; the KD-tree queries use
the caster's threads), solver iterations, the decision and the pose error after.

    python benchmarks/depth_refine_time.py --dataset sample_scenes --json benchmarks/results/x.json
    python benchmarks/depth_refine_time.py --dataset /path/to/scannet_import --set patch_grid=32,24

Variants: ``dead_zone`` (the default solver: in-band points add no curvature) and ``damped``
(``depth_refine.dead_zone_jacobian=False``, the solver before). Not a test: speed lives here.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sg2loc.core.config import parse_set_args, preset, with_overrides  # noqa: E402
from sg2loc.core.depth_refine import refine_depth_window  # noqa: E402
from sg2loc.core.encoders import SimulatedEncoder  # noqa: E402
from sg2loc.core.geometry import pose_errors, pose_from_state, state_from_pose  # noqa: E402
from sg2loc.core.localizer import Localizer  # noqa: E402
from sg2loc.experiments.windows import make_window, pairings  # noqa: E402
from sg2loc.io.datasets.native import SampleRoot  # noqa: E402

VARIANTS = {"dead_zone": {}, "damped": {"depth_refine.dead_zone_jacobian": False}}


def offset_pose(T: np.ndarray, shift_m: float = 0.15, yaw_deg: float = 3.0) -> np.ndarray:
    """(4, 4) ``T`` moved by ``shift_m`` along the horizontal diagonal and turned by ``yaw_deg``."""
    p, y, tilt = state_from_pose(T)
    d = shift_m / np.sqrt(2.0)
    return pose_from_state((p + np.array([d, -d, 0.0]))[None], [y + np.radians(yaw_deg)], tilt)[0].astype(float)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default=str(ROOT / "sample_scenes"))
    ap.add_argument("--length", type=int, default=10)
    ap.add_argument("--max-windows", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=2, help="runs per window and variant (first run warms caches)")
    ap.add_argument("--shift", type=float, default=0.15, help="start offset (m) from the GT last pose")
    ap.add_argument("--yaw", type=float, default=3.0, help="start yaw offset (deg); --shift 0 --yaw 0: the null test")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    root = SampleRoot(a.dataset)
    base = with_overrides(preset("refined"), {"refine.enabled": False, **parse_set_args(a.set)})
    rows = []
    t_start = time.time()
    load0 = os.getloadavg()
    for pr in pairings(root):
        sg = root.scene_graph(pr.map_scene)
        for seq in root.scenes[pr.query_scene].sequences:
            if a.max_windows is not None and len(rows) >= a.max_windows * len(a.variants):
                break
            if len(root.sequence(pr.query_scene, seq)) < a.length:
                continue  # as sg2loc eval: a sequence shorter than the window has none
            win = make_window(root, pr, seq, 0, a.length)
            start = offset_pose(win.gt(len(win) - 1), a.shift, a.yaw)
            locs = {v: Localizer(sg, win, SimulatedEncoder(sg, tuple(base.patch_grid)), with_overrides(base, o))
                    for v, o in VARIANTS.items() if v in a.variants}
            for rep in range(a.repeats):
                for v in (a.variants if rep % 2 == 0 else a.variants[::-1]):
                    w0, c0 = time.perf_counter(), time.process_time()
                    s = refine_depth_window(locs[v], start)
                    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
                    if rep == 0 and a.repeats > 1:
                        continue  # the first run builds the map surface and warms the caster
                    pe, re = pose_errors(s.solver_pose if s.solver_pose is not None else s.world_from_cam,
                                         win.gt(len(win) - 1))
                    rows.append(dict(window=f"{pr.query_scene}/{seq}@0", variant=v, wall_s=wall, cpu_s=cpu,
                                     iterations=s.iterations, accepted=bool(s.accepted), reason=s.reason,
                                     solver_pos_err_m=float(pe), solver_rot_err_deg=float(re),
                                     points=s.points, load=os.getloadavg()[0]))
                    r = rows[-1]
                    print(f"{r['window']:28s} {v:9s} wall {wall:.3f} s cpu {cpu:.3f} s it {s.iterations:3d} "
                          f"solver {pe:.3f} m {re:.2f}° {s.reason}", flush=True)
    summary = {}
    for v in a.variants:
        rv = [r for r in rows if r["variant"] == v]
        if rv:
            summary[v] = {k: statistics.median(r[k] for r in rv)
                          for k in ("wall_s", "cpu_s", "iterations", "solver_pos_err_m", "solver_rot_err_deg")}
            summary[v]["windows"] = len(rv)
    print(json.dumps(summary, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps({"dataset": a.dataset, "length": a.length, "sets": a.set, "shift_m": a.shift, "yaw_deg": a.yaw,
                                            "started": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t_start)),
                                            "load_before": load0, "load_after": os.getloadavg(),
                                            "summary": summary, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    from sg2loc.core.config import ConfigError

    try:
        raise SystemExit(main())
    except (ConfigError, ValueError) as e:  # bad --set, --dataset (SceneFormatError) or window: one line
        raise SystemExit(f"depth_refine_time: error: {e}")
