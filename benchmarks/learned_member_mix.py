"""Patch top-1 of learned-encoder networks and of their softmax averages, on a ScanNet import.

Each ``--member NAME:k=v,...`` is one network (a single-network ``LearnedEncoderConfig`` with
those fields; loaded from the cache or trained from the map alone). Each ``--combo A+B+...``
averages the members' softmax outputs, as ``ensemble`` does. Scored like
``learned_encoder_accuracy.py``: top-1 over the patches whose GT object (the frame's labels,
used only to score) is a map object; the tuning sequence (seq00) apart from the others.

``--eval`` also scores seq01-seq12; leave it off while choosing (tuning data only).
``--depth-probe NAME`` scores that (depth-input) member on seq00 with the frame's depth, the
map's depth at the GT pose, no depth (zeros), and the map's colours at the GT pose with the
frame's depth: which input the network's mistakes come from.

    python benchmarks/learned_member_mix.py --dataset /tmp/sg_scannet_rescan \\
        --member rgb0:seed=0 --member rgbd0:seed=0,use_depth=true --combo rgb0+rgbd0 --out X.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from learned_encoder_accuracy import _parse_set, _progress, gt_patches  # noqa: E402
from sg2loc.experiments.evaluate import pairings  # noqa: E402
from sg2loc.io.datasets.native import SampleRoot  # noqa: E402
from sg2loc.learned import LearnedEncoderConfig, load_or_train  # noqa: E402
from sg2loc.learned.views import render_views  # noqa: E402


def top1(prob: np.ndarray, gt: np.ndarray, n_objects: int) -> float:
    """prob (F, P, O + 1), gt (F, P) map index or -1 -> top-1 over the labelled patches."""
    lab = gt >= 0
    return float(((prob[:, :, :n_objects].argmax(2) == gt) & lab).sum() / max(lab.sum(), 1))


def depth_probe(enc, seq_frames, sg, grid, cam, map_from_query) -> dict:
    hits = {"frame_depth": 0, "map_depth_at_gt": 0, "no_depth": 0, "map_rgb_at_gt": 0}
    total = 0
    for key, f in seq_frames:
        gt = gt_patches(f.labels, grid, sg.index_of_id)
        lab = gt >= 0
        v, _ = render_views(sg, (map_from_query @ f.world_from_cam_gt).astype(np.float32)[None], cam, grid)
        inputs = {"frame_depth": f, "map_depth_at_gt": dataclasses.replace(f, depth=v.depth[0]),
                  "no_depth": dataclasses.replace(f, depth=np.zeros_like(f.depth)),
                  "map_rgb_at_gt": dataclasses.replace(f, rgb=v.rgb[0])}
        for name, fr in inputs.items():
            top = enc.probabilities(fr, key)[:, :enc.n_objects].argmax(1)
            hits[name] += int(((top == gt) & lab).sum())
        total += int(lab.sum())
    return {k: v / max(total, 1) for k, v in hits.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True, help="a ScanNet import (sg2loc import scannet)")
    ap.add_argument("--member", action="append", required=True, help="NAME:field=value,... (one network)")
    ap.add_argument("--combo", action="append", default=[], help="NAME+NAME+...: softmax averaged")
    ap.add_argument("--cache-dir", default="/tmp/sg2loc_learned_cache")
    ap.add_argument("--tune-seq", default="seq00")
    ap.add_argument("--eval", action="store_true", help="also score every other sequence")
    ap.add_argument("--depth-probe", action="append", default=[], metavar="NAME")
    ap.add_argument("--out")
    args = ap.parse_args()

    root = SampleRoot(args.dataset)
    grid = root.patch_grid_hint()
    pr = next(p for p in pairings(root) if root.scenes[p.query_scene].sequences)
    sg, q = root.scene_graph(pr.map_scene), pr.query_scene
    cam = root.sequence(q, root.scenes[q].sequences[0]).intrinsics
    parts = {"tune": [], "eval": []}
    for s in root.scenes[q].sequences:
        seq = root.sequence(q, s)
        if s == args.tune_seq or args.eval:
            parts["tune" if s == args.tune_seq else "eval"] += [(f"{q}/{s}/{seq.frame_ids[k]}", seq.frame(k))
                                                               for k in range(len(seq))]
    gt = {p: np.stack([gt_patches(f.labels, grid, sg.index_of_id) for _, f in fr]) for p, fr in parts.items() if fr}
    res = {"dataset": args.dataset, "map": pr.map_scene, "grid": list(grid), "members": {}, "combos": {},
           "uptime_before": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()}
    probs, encs = {}, {}
    for spec in args.member:
        name, _, sets = spec.partition(":")
        cfg = _parse_set(LearnedEncoderConfig(ensemble=1), [s for s in sets.split(",") if s]).validate()
        enc = load_or_train(sg, grid, cfg, Path(args.cache_dir), progress=_progress(name), camera=cam)
        encs[name] = enc
        r = enc.report
        res["members"][name] = {"set": sets, "loaded": r.loaded, "seconds": r.seconds,
                                "held_out_render_top1": r.held_out_accuracy, "cache_file": str(r.path)}
        probs[name] = {p: np.stack([enc.probabilities(f, k) for k, f in fr]) for p, fr in parts.items() if fr}
    n_obj = len(sg.objects)
    for c in [*encs, *args.combo]:
        names = c.split("+")
        unknown = [n for n in names if n not in probs]
        if unknown:
            raise SystemExit(f"--combo {c}: no member {unknown[0]!r}")
        res["combos"][c] = {f"{'seq00' if p == 'tune' else 'eval'}_top1":
                            top1(sum(probs[n][p] for n in names) / len(names), gt[p], n_obj) for p in gt}
    T = np.asarray(pr.map_from_query, float)
    for name in args.depth_probe:
        if name not in encs or not encs[name].config.use_depth:
            raise SystemExit(f"--depth-probe {name}: not a member with use_depth")
        res.setdefault("depth_probe", {})[name] = depth_probe(encs[name], parts["tune"], sg, grid, cam, T)
    res["uptime_after"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
