"""Pose errors, recalls and tables (the paper's thresholds and more)."""

from __future__ import annotations

import numpy as np

#: name -> (position threshold m or None, rotation threshold deg or None)
RECALLS = {
    "0.25m,2deg": (0.25, 2.0),
    "0.25m": (0.25, None),
    "2deg": (None, 2.0),
    "0.1m,5deg": (0.10, 5.0),
    "0.25m,5deg": (0.25, 5.0),
    "0.25m,10deg": (0.25, 10.0),
}


def recalls(pos: np.ndarray, rot: np.ndarray) -> dict[str, float]:
    """Fraction of errors under each threshold pair of :data:`RECALLS`."""
    pos, rot = np.asarray(pos, float), np.asarray(rot, float)
    out = {}
    for name, (tp, tr) in RECALLS.items():
        ok = np.ones(len(pos), bool)
        if tp is not None:
            ok &= pos < tp
        if tr is not None:
            ok &= rot < tr
        out[name] = float(ok.mean()) if len(pos) else float("nan")
    return out


def summarize(pos, rot, seconds_per_frame: float | None = None) -> dict:
    """The per-length dict of results.json."""
    pos, rot = np.asarray(pos, float), np.asarray(rot, float)
    return {
        "sequences": int(len(pos)),
        "recall": recalls(pos, rot),
        "median_pos_m": float(np.median(pos)) if len(pos) else float("nan"),
        "median_rot_deg": float(np.median(rot)) if len(rot) else float("nan"),
        "mean_pos_m": float(np.mean(pos)) if len(pos) else float("nan"),
        "mean_rot_deg": float(np.mean(rot)) if len(rot) else float("nan"),
        "sec_per_frame": float(seconds_per_frame) if seconds_per_frame is not None else float("nan"),
    }


def markdown_table(rows: dict[str, dict[str, dict]], lengths: list[int]) -> str:
    """Rows (name -> {"<L>": summary}) in the paper's Table 1 layout plus two more recalls."""
    head1 = "| method | " + " | ".join(f"L={L}: R@0.25m | R@2° | R@0.25m,2° | R@0.25m,5° | med m | med ° | R@10cm,5° | R@25cm,10°"
                                       for L in lengths) + " |"
    ncol = 1 + 8 * len(lengths)
    sep = "|" + "---|" * ncol
    lines = [head1, sep]
    for name, per in rows.items():
        cells = [name]
        for L in lengths:
            s = per.get(str(L))
            if not s or not s["sequences"]:
                cells += ["–"] * 8
                continue
            r = s["recall"]
            cells += [f"{r['0.25m']:.2f}", f"{r['2deg']:.2f}", f"{r['0.25m,2deg']:.2f}", f"{r['0.25m,5deg']:.2f}",
                      f"{s['median_pos_m']:.2f}", f"{s['median_rot_deg']:.2f}",
                      f"{r['0.1m,5deg']:.2f}", f"{r['0.25m,10deg']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
