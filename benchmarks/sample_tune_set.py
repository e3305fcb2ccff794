"""Render the sample scenes' tuning set: the shipped maps (same seed, byte-identical) with two
query sequences the benchmark never uses (seq3, seq4: planned after seq0-2, so they start far
from them). Choices of the learned encoder and of its settings are made on these, never on
the reported seq0-seq2 (docs/learned-encoder.md).

    python benchmarks/sample_tune_set.py OUT_DIR [SCENE ...] [--sequences 3,4]   # ~2-3 min per scene, 2 cores
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sg2loc.synth import build as B  # noqa: E402
from sg2loc.synth import layouts as LY  # noqa: E402

TUNE_SEQUENCES = (3, 4)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("scenes", nargs="*", help=f"default: all ({', '.join(LY.SCENE_NAMES)})")
    ap.add_argument("--seed", type=int, default=0, help="the shipped scenes' seed (0): the same maps")
    ap.add_argument("--sequences", default=",".join(map(str, TUNE_SEQUENCES)),
                    help="query sequence indices to render (default 3,4; must be > 2: 0-2 are the benchmark's)")
    args = ap.parse_args(argv)
    names = args.scenes or list(LY.SCENE_NAMES)
    bad = [n for n in names if n not in LY.SCENE_NAMES]
    if bad:
        print(f"error: unknown scene {bad[0]!r} (have {', '.join(LY.SCENE_NAMES)})", file=sys.stderr)
        return 2
    try:
        seqs = tuple(sorted({int(x) for x in args.sequences.split(",") if x.strip()}))
    except ValueError:
        seqs = ()
    if not seqs or min(seqs) < 3:
        print(f"error: --sequences {args.sequences!r}: indices > 2 (0-2 are the benchmark's)", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    index_path = args.out / "index.json"
    entries = {e["name"]: e for e in json.loads(index_path.read_text())["scenes"]} if index_path.is_file() else {}
    for name in names:
        st = B.build_scene(name, args.out, args.seed, n_sequences=max(seqs) + 1, only=seqs,
                           log=print)
        entries[name] = {"name": name, "rescan_of": st["rescan_of"], "sequences": st["sequences"]}
    index = {"scenes": [entries[n] for n in LY.SCENE_NAMES if n in entries],
             "generator": {"name": "sg2loc.synth", "seed": args.seed, "version": B.GENERATOR_VERSION,
                           "tuning_set": True}}
    index_path.write_text(json.dumps(index, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
