"""Patch top-1 accuracy of the learned per-map encoder on real / detailed query frames.

Each target map gets an encoder trained from the map alone (sg2loc.learned.load_or_train);
every query frame of its paired scenes is encoded from RGB (+ depth) only, and the frame's
GT instance labels (``labels/*.png``, used here only to score) give each patch's true object
by the ray casts' rule (majority covering >= 0.5 of the patch).

Metrics over the patches whose true object is in the map ("labelled"):
  top1       the most probable map object is the true one (validity ignored)
  recall     top1 and the patch is valid (what the semantic score can use)
  precision  of the valid patches (all of them), the share whose object is right
  coverage   valid patches / all patches

``--ceiling`` adds ``map_at_gt``: the map itself ray cast at each frame's ground-truth pose,
scored like top1 -- what an encoder that had learned the map perfectly would reach.

Targets (--target): scannet (the same-scan map /tmp/sg_scannet), scannet_rescan (the
rescan map /tmp/sg_scannet_rescan; its matched instances carry the query scan's ids),
samples (sample_scenes/, cross-temporal pairings as sg2loc eval; ``--dataset DIR`` scores
another folder of the same maps instead, e.g. the tuning set of benchmarks/sample_tune_set.py).
ScanNet sequence
``--tune-seq`` (default seq00) is set aside for tuning and reported apart.

    python benchmarks/learned_encoder_accuracy.py --target scannet --out benchmarks/results/x.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sg2loc.io.datasets.native import SampleRoot  # noqa: E402
from sg2loc.core.encoders import patch_majority  # noqa: E402
from sg2loc.experiments.evaluate import pairings  # noqa: E402
from sg2loc.learned import LearnedEncoderConfig, load_or_train  # noqa: E402

TARGETS = {
    "scannet": ("/tmp/sg_scannet", None),
    "scannet_rescan": ("/tmp/sg_scannet_rescan", None),
    "samples": (str(ROOT / "sample_scenes"), (16, 9)),
}


def gt_patches(labels: np.ndarray, grid, index_of_id: dict) -> np.ndarray:
    """(P,) map object index of each patch's true object, -1 when none / mixed / not in the map."""
    ids, share = patch_majority(labels, grid)
    idx = np.array([index_of_id.get(int(i), -1) for i in ids], np.int64)
    return np.where((ids > 0) & (share >= 0.5), idx, -1)


def score_frames(enc, frames, grid, index_of_id) -> dict:
    c = {"labelled": 0, "top1": 0, "recall": 0, "valid": 0, "valid_correct": 0, "patches": 0}
    times = []
    for key, f in frames:
        gt = gt_patches(f.labels, grid, index_of_id)
        t = time.perf_counter()
        prob = enc.probabilities(f, key)
        out = enc.encode(f, key)
        times.append(time.perf_counter() - t)
        top = prob[:, :enc.n_objects].argmax(1)
        lab = gt >= 0
        c["labelled"] += int(lab.sum())
        c["top1"] += int((lab & (top == gt)).sum())
        c["recall"] += int((lab & out.valid & (top == gt)).sum())
        c["valid"] += int(out.valid.sum())
        c["valid_correct"] += int((out.valid & (top == gt)).sum())
        c["patches"] += len(gt)
    n = max(c["labelled"], 1)
    return {"frames": len(frames), "labelled_patches": c["labelled"], "top1": c["top1"] / n,
            "recall": c["recall"] / n, "precision": c["valid_correct"] / max(c["valid"], 1),
            "coverage": c["valid"] / max(c["patches"], 1),
            # encode() alone, per frame (probabilities() is run twice above: halve)
            "encode_ms_median": float(np.median(times)) * 1e3 / 2, "encode_ms_mean": float(np.mean(times)) * 1e3 / 2}


def map_ceiling(sg, frames, grid, map_from_query: np.ndarray, camera) -> dict:
    """The ceiling of any encoder trained from the map: the map ray cast at each frame's GT
    pose (brought into the map's frame), its patch labels by the ray casts' rule, scored
    against the frame's true patch objects like top1 (views.render_views, the training
    renders' own code)."""
    from sg2loc.learned.views import render_views

    hit = total = 0
    for a in range(0, len(frames), 16):
        chunk = [f for _, f in frames[a:a + 16]]
        poses = np.stack([map_from_query @ f.world_from_cam_gt for f in chunk]).astype(np.float32)
        views, _ = render_views(sg, poses, camera, grid)
        for f, lab in zip(chunk, views.labels):
            gt = gt_patches(f.labels, grid, sg.index_of_id)
            m = gt >= 0
            total += int(m.sum())
            hit += int((lab[m] == gt[m]).sum())
    return {"frames": len(frames), "labelled_patches": total, "map_at_gt_top1": hit / max(total, 1)}


def run_target(name: str, cfg: LearnedEncoderConfig, cache_dir: Path, tune_seq: str, tune_only: bool,
               maps: list[str] | None = None, dataset: str | None = None, ceiling: bool = False) -> dict:
    root_dir, grid_default = TARGETS[name]
    root_dir = dataset or root_dir
    root = SampleRoot(root_dir)
    grid = grid_default or root.patch_grid_hint() or (16, 9)
    out = {"target": name, "dataset": str(root_dir), "grid": list(grid), "maps": {}}
    by_map: dict[str, list] = {}
    map_from = {}
    for pr in pairings(root):
        if root.scenes[pr.query_scene].sequences:
            by_map.setdefault(pr.map_scene, []).append(pr.query_scene)
            map_from[pr.query_scene] = pr.map_from_query
    for map_name, queries in by_map.items():
        if maps and map_name not in maps:
            continue
        sg = root.scene_graph(map_name)
        cam = root.sequence(queries[0], root.scenes[queries[0]].sequences[0]).intrinsics
        seen = []
        enc = load_or_train(sg, grid, cfg, cache_dir, progress=_progress(map_name), camera=cam)
        r = enc.report
        res = {"queries": queries, "loaded_from_cache": r.loaded, "seconds": r.seconds,
               "render_seconds": r.render_seconds, "train_seconds": r.train_seconds,
               "held_out_render_top1": r.held_out_accuracy, "cache_file": str(r.path),
               "cache_bytes": r.path.stat().st_size if r.path else None}
        t = time.perf_counter()
        enc2 = load_or_train(sg, grid, cfg, cache_dir, camera=cam)
        res["reload_seconds"] = time.perf_counter() - t
        assert enc2.report.loaded
        eval_frames, tune_frames = [], []
        for q in queries:
            for s in root.scenes[q].sequences:
                seq = root.sequence(q, s)
                if seq.intrinsics != cam:
                    raise SystemExit(f"{q}/{s}: another camera than {queries[0]}'s; train one encoder per camera")
                fr = [(f"{q}/{s}/{seq.frame_ids[k]}", seq.frame(k)) for k in range(len(seq))]
                (tune_frames if (name.startswith("scannet") and s == tune_seq) else eval_frames).extend(fr)
                seen.append(f"{q}/{s}")
        if tune_frames:
            res["tuning_sequence"] = {"name": tune_seq, **score_frames(enc, tune_frames, grid, sg.index_of_id)}
        if not tune_only:
            res["eval"] = score_frames(enc, eval_frames, grid, sg.index_of_id)
        if ceiling:
            if len(queries) != 1:
                raise SystemExit(f"--ceiling needs one query scene per map ({map_name}: {', '.join(queries)})")
            T = np.asarray(map_from[queries[0]], float)
            for part, fr in (("tuning_sequence", tune_frames), ("eval", eval_frames)):
                if fr and part in res:
                    res[part]["map_at_gt"] = map_ceiling(sg, fr, grid, T, cam)
        res["sequences"] = seen
        out["maps"][map_name] = res
        print(json.dumps({map_name: {k: v for k, v in res.items() if k not in ("sequences",)}}, indent=1), flush=True)
    return out


def _progress(name):
    last = [0.0]

    def cb(stage, done, total):
        now = time.perf_counter()
        if now - last[0] > 20 or done == total:
            last[0] = now
            print(f"  {name}: {stage} {done}/{total}", flush=True)
    return cb


def _parse_set(cfg: LearnedEncoderConfig, items: list[str]) -> LearnedEncoderConfig:
    d = cfg.to_dict()
    for kv in items:
        k, v = kv.split("=", 1)
        if k not in d:
            raise SystemExit(f"unknown config field {k!r}")
        cur = d[k]
        if isinstance(cur, bool):
            d[k] = v.lower() in ("1", "true", "yes")
        elif isinstance(cur, list):
            d[k] = [float(x) for x in v.split(",")]
        else:
            d[k] = type(cur)(v)
    return LearnedEncoderConfig.from_dict(d)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--target", action="append", choices=list(TARGETS), required=True)
    ap.add_argument("--set", action="append", default=[], help="config override key=value")
    ap.add_argument("--cache-dir", default="/tmp/sg2loc_learned_cache")
    ap.add_argument("--tune-seq", default="seq00", help="ScanNet sequence set aside for tuning")
    ap.add_argument("--tune-only", action="store_true", help="score only the set-aside sequence")
    ap.add_argument("--maps", nargs="*", help="only these maps (default: every map of the target)")
    ap.add_argument("--dataset", help="score this folder instead of the target's own (one --target)")
    ap.add_argument("--out", help="write the results JSON here")
    ap.add_argument("--ceiling", action="store_true",
                    help="also score the map itself ray cast at each frame's GT pose (what a perfect encoder of the map gives)")
    args = ap.parse_args()
    if args.dataset and len(args.target) != 1:
        raise SystemExit("--dataset needs exactly one --target")
    cfg = _parse_set(LearnedEncoderConfig(), args.set).validate()
    t0 = time.perf_counter()
    res = {"config": cfg.to_dict(), "overrides": args.set, "targets": []}
    res["uptime_before"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    for t in args.target:
        res["targets"].append(run_target(t, cfg, Path(args.cache_dir), args.tune_seq, args.tune_only, args.maps,
                                             args.dataset, args.ceiling))
    res["uptime_after"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    res["total_seconds"] = time.perf_counter() - t0
    res["cpu_count"] = os.cpu_count()
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
