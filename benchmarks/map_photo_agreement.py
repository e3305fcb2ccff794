"""How much a map's colours look like the query photos: the map rendered at each frame's
ground-truth pose against the photo, at the learned encoder's input size and normalisation.

Per frame ``sg2loc.experiments.map_photo.photo_difference``: the photo area-resampled to ``--size``
(as ``train.prepare_input`` sees it) and the map cast at the GT pose with the same camera,
both grey-world normalised; the mean absolute difference (0-255 grey levels) over the pixels
the map covers. The GT pose is read here only to measure the map; no encoder uses it.

Used to choose how hull pieces are coloured (importer 1.1; docs/datasets.md, "Hull-piece
colours"), on the set-aside sequence only:

    python benchmarks/map_photo_agreement.py /tmp/sg_scannet_rescan --sequences seq00
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sg2loc  # noqa: E402,F401  (before numpy: thread settings)
import numpy as np  # noqa: E402

from sg2loc.experiments.evaluate import pairings  # noqa: E402
from sg2loc.io.datasets.native import SampleRoot  # noqa: E402
from sg2loc.experiments.map_photo import photo_difference  # noqa: E402


def agreement(dataset: str, sequences: list[str] | None, size: tuple[int, int]) -> dict:
    root = SampleRoot(dataset)
    out = {"dataset": dataset, "size": list(size), "maps": {}}
    for pr in pairings(root):
        q = pr.query_scene
        if not root.scenes[q].sequences:
            continue
        sg = root.scene_graph(pr.map_scene)
        T = np.asarray(pr.map_from_query, np.float64)
        errs, names = [], []
        for s in root.scenes[q].sequences:
            if sequences and s not in sequences:
                continue
            seq = root.sequence(q, s)
            for k in range(len(seq)):
                f = seq.frame(k)
                e = photo_difference(sg, f.rgb, T @ f.world_from_cam_gt, seq.intrinsics, size)
                if np.isfinite(e):
                    errs.append(e)
            names.append(s)
        out["maps"][f"{pr.map_scene} ({q})"] = {
            "sequences": names, "frames": len(errs), "faces": int(sum(len(o.faces) for o in sg.objects)),
            "mean_abs_grey_levels": float(np.mean(errs)) if errs else None,
            "median_abs_grey_levels": float(np.median(errs)) if errs else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", nargs="+", help="native dataset folders (e.g. ScanNet imports)")
    ap.add_argument("--sequences", help="comma-separated sequence names (default: all)")
    ap.add_argument("--size", default="64x48", help="WxH of the comparison (default: ScanNet's encoder input)")
    ap.add_argument("--out", help="write the results JSON here")
    args = ap.parse_args()
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        assert len(size) == 2 and min(size) > 0
    except (ValueError, AssertionError):
        raise SystemExit(f"--size must be WxH, got {args.size!r}") from None
    seqs = args.sequences.split(",") if args.sequences else None
    res = [agreement(d, seqs, size) for d in args.dataset]
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
