"""Levers on the learned encoder's last degrees, judged on tuning windows only: the semantic
score's rule (top-1, the paper's, against the full similarity of the ray-cast object) and the
final estimate (the MLE particle against the weighted mean of its mode), each before and after
the preset's refinement (depth refinement then PnP for ``refined``).

    python benchmarks/final_estimate_probe.py --root TUNE_ROOT [--root SCANNET_ROOT --max-sequences 1] \
        --out probe.json [--windows-per-sequence 1] [--set KEY=VALUE ...]

One filter run per window and semantic rule; the estimates and their refinements come from the
same finished state (the refinement draws no random numbers from the filter). Use data set
aside for tuning (the sample tuning set of benchmarks/sample_tune_set.py, ScanNet seq00), never
the reported windows.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sg2loc.core.config import DEFAULT_PRESET, preset, with_overrides  # noqa: E402
from sg2loc.core.filter import mode_mean  # noqa: E402
from sg2loc.core.geometry import pose_errors, pose_from_state  # noqa: E402
from sg2loc.core.localizer import Localizer  # noqa: E402
from sg2loc.experiments.evaluate import window_tasks  # noqa: E402
from sg2loc.experiments.windows import make_window, window_encoder  # noqa: E402
from sg2loc.io.datasets.native import SampleRoot  # noqa: E402
from sg2loc.learned.choice import EncoderFactory  # noqa: E402


def _errs(pose, gt) -> list[float]:
    pe, re = pose_errors(pose, gt)
    return [float(pe), float(re)]


def probe_window(root, task, cfg, encoder) -> dict:
    pr = task.pairing
    scene = root.scene_graph(pr.map_scene)
    win = make_window(root, pr, task.seq, task.start, task.length)
    enc = encoder.for_window(root, pr, cfg, scene, win) if isinstance(encoder, EncoderFactory) else encoder
    out = {"window": f"{pr.query_scene}/{task.seq}@{task.start}", "map": pr.map_scene}
    gt = win.gt(task.length - 1)
    for rule in (True, False):
        rcfg = with_overrides(cfg, {"observation.semantic_top1": rule})
        loc = Localizer(scene, win, enc, rcfg)
        t0 = time.perf_counter()
        filtered = None
        for snap in loc.run(seed=rcfg.seed):
            if snap.phase == "update" and snap.state.next_phase in ("refine", "done"):
                filtered = snap.state
        secs = time.perf_counter() - t0
        ps, k = filtered.particles, task.length - 1
        tilt = win.tilt(k)
        ests = {"mle": np.asarray(filtered.round_mles[-1], float)}
        for name, (r, y) in {"mode_mean_0.25m_5deg": (0.25, 5.0), "mode_mean_0.5m_10deg": (0.5, 10.0)}.items():
            xyz, yaw, _ = mode_mean(ps, r, np.radians(y))
            ests[name] = pose_from_state(xyz[None], np.array([yaw]), tilt)[0].astype(float)
        res = {"seconds": secs}
        for name, pose in ests.items():
            st = replace(filtered, round_mles=filtered.round_mles[:-1] + (pose,))
            _, _, refined = loc.refine_with(st, rcfg)
            res[name] = {"filter": _errs(pose, gt), "refined": _errs(refined, gt)}
        out["top1" if rule else "full"] = res
        print(out["window"], "top1" if rule else "full",
              {n: (round(v["filter"][1], 2), round(v["refined"][1], 2)) for n, v in res.items() if n != "seconds"},
              flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", action="append", required=True, type=Path)
    ap.add_argument("--max-sequences", type=int, action="append",
                    help="per --root (in order; missing: all)")
    ap.add_argument("--windows-per-sequence", type=int, default=1)
    ap.add_argument("--length", type=int, default=10)
    ap.add_argument("--preset", default=DEFAULT_PRESET)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    cfg = with_overrides(preset(a.preset), dict(s.split("=", 1) for s in a.set))
    rows = []
    caps = a.max_sequences or []
    for i, r in enumerate(a.root):
        root = SampleRoot(r)
        cap = caps[i] if i < len(caps) else None
        hint = root.patch_grid_hint(None)  # as `sg2loc eval` does (ScanNet: 32x24)
        rcfg = cfg if hint is None else with_overrides(cfg, {"patch_grid": f"{hint[0]},{hint[1]}"})
        tasks = window_tasks(root, None, a.length, a.windows_per_sequence)
        if cap is not None:  # the first ``cap`` sequences of each query scene
            seqs = {s: root.scenes[s].sequences[:cap] for s in root.scenes}
            tasks = [t for t in tasks if t.seq in seqs[t.pairing.query_scene]]
        enc = window_encoder(None)
        for t in tasks:
            rows.append(probe_window(root, t, rcfg, enc))
            a.out.write_text(json.dumps({"preset": a.preset, "set": a.set, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
