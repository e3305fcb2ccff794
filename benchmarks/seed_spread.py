"""One table over several `sg2loc eval` runs of the same windows (e.g. the learned encoder
trained with different seeds, and the oracle): per run R@0.25m,2°, R@0.25m,5°, R@0.25m,
median m / °, the missed windows; then the mean and spread (max - min) of the runs named as
seeds.

    python benchmarks/seed_spread.py --seed 0=OUT0 --seed 2=OUT2 --seed 4=OUT4 [--other oracle=OUTO] \
        [--length 10] [--variant full] [--json spread.json]
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np


def run_rows(out: Path, length: int, variant: str) -> list[dict]:
    with open(out / f"sequence_poses_and_errors_{variant}_L{length}.csv") as f:
        return list(csv.DictReader(f))


def summary(rows: list[dict]) -> dict:
    pe = np.array([float(r["PositionError"]) for r in rows])
    re = np.array([float(r["RotationError"]) for r in rows])
    miss = [f"{r['ScanID'].split('/')[-1]}@{r['Start']} ({float(r['PositionError']):.2f} m, {float(r['RotationError']):.2f}°)"
            for r, p, q in zip(rows, pe, re) if not (p < 0.25 and q < 2.0)]
    return {"windows": len(rows), "R@0.25m,2deg": float(np.mean((pe < 0.25) & (re < 2.0))),
            "R@0.25m,5deg": float(np.mean((pe < 0.25) & (re < 5.0))), "R@0.25m": float(np.mean(pe < 0.25)),
            "median_m": float(np.median(pe)), "median_deg": float(np.median(re)), "misses": miss}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", action="append", default=[], metavar="NAME=OUT", help="a seed's eval folder")
    ap.add_argument("--other", action="append", default=[], metavar="NAME=OUT", help="a run shown beside (oracle)")
    ap.add_argument("--length", type=int, default=10)
    ap.add_argument("--variant", default="full")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    runs = {}
    for kind, items in (("seed", a.seed), ("other", a.other)):
        for item in items:
            name, out = item.split("=", 1)
            runs[name] = {"kind": kind, **summary(run_rows(Path(out), a.length, a.variant))}
    print("| run | windows | R@0.25m,2° | R@0.25m,5° | R@0.25m | median m / ° | misses (R@0.25m,2°) |")
    print("|---|---|---|---|---|---|---|")
    for name, s in runs.items():
        print(f"| {name} | {s['windows']} | {s['R@0.25m,2deg']:.2f} | {s['R@0.25m,5deg']:.2f} | {s['R@0.25m']:.2f} | "
              f"{s['median_m']:.3f} / {s['median_deg']:.2f} | {'; '.join(s['misses']) or '–'} |")
    seeds = [s for s in runs.values() if s["kind"] == "seed"]
    if seeds:
        agg = {}
        for k in ("R@0.25m,2deg", "R@0.25m,5deg", "R@0.25m"):
            v = np.array([s[k] for s in seeds])
            agg[k] = {"mean": float(v.mean()), "spread": float(v.max() - v.min())}
        print(f"| mean of {len(seeds)} seeds (spread) | | " + " | ".join(
            f"{agg[k]['mean']:.2f} ({agg[k]['spread']:.2f})" for k in ("R@0.25m,2deg", "R@0.25m,5deg", "R@0.25m")) + " | | |")
        runs["_seeds"] = agg
    if a.json:
        a.json.write_text(json.dumps(runs, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
