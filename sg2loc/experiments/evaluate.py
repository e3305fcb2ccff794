"""Batch evaluation over a native benchmark (the shipped sample scenes by default).

Query/map pairing is cross-temporal where a rescan exists: a rescan's queries are localised
against the original's map and the original's queries against the rescan's map (with the
stored reference_from_scan alignment bringing GT into the map frame); other scenes use their
own coarse map (their queries still come from a separate detailed model).
Sequences are the non-overlapping windows of length L of every query sequence, scored at the
last frame as in the paper (Table 1).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from sg2loc.io.atomic import atomic_open, atomic_path, write_text
from sg2loc.core.config import DEFAULT_PRESET, LocalizerConfig, with_overrides
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.learned.choice import EncoderFactory, encoder_title
from sg2loc.core.geometry import pose_errors
from sg2loc.core.localizer import Localizer
from .metrics import markdown_table, summarize
from sg2loc.io.datasets.pairing import Pairing, pairings
from .windows import make_window, window_encoder, window_starts

_NO_REFINE = {"refine.enabled": False, "depth_refine.enabled": False}
ABLATIONS = {
    "semantic": {"observation.lambda_depth": 0.0, "observation.lambda_rgb": 0.0, **_NO_REFINE},
    "semantic+depth": {"observation.lambda_rgb": 0.0, **_NO_REFINE},
    "semantic+depth+rgb": dict(_NO_REFINE),
    "+PnP": {"refine.enabled": True, "depth_refine.enabled": False},
    "+depth refine": {"refine.enabled": False, "depth_refine.enabled": True},
    "+both": {"refine.enabled": True, "depth_refine.enabled": True},
    "full": {},
}
REFINE_VARIANTS = {"+PnP": "PnP", "+depth refine": "DepthRefine", "+both": "Both"}
"""Ablation rows that change only the refinement stages, and their CSV column prefixes: they
are computed from the full run's filter state (the stages draw no random numbers from the
filter), so they cost a refinement each, not a run."""


@dataclass(frozen=True)
class WindowTask:
    """One evaluation unit: a window of a query sequence against its map (picklable)."""

    pairing: Pairing
    seq: str
    start: int
    length: int
    refine_variants: tuple[str, ...] = ()  #: REFINE_VARIANTS names to add to the row


def run_window(root: SampleRoot, task: WindowTask, cfg: LocalizerConfig, encoder=None, scene=None) -> dict:
    """Localize one window -> its per-sequence CSV row (a pure function of its inputs and the
    seed, so every engine gives the same numbers). ``encoder``: a PatchEncoder or an
    EncoderFactory; None: each map's learned encoder (``window_encoder``). ``scene``: the map,
    if already loaded."""
    pr, seq, start, L = task.pairing, task.seq, task.start, task.length
    scene = scene if scene is not None else root.scene_graph(pr.map_scene)
    enc = window_encoder(encoder)
    win = make_window(root, pr, seq, start, L)
    if isinstance(enc, EncoderFactory):  # per map (e.g. the learned encoder), loaded once per process
        enc = enc.for_window(root, pr, cfg, scene, win)
    t0 = time.perf_counter()
    loc = Localizer(scene, win, enc, cfg)
    filtered = None  # the state after the last update: the refinement variants start there
    for done in loc.run(seed=cfg.seed):
        if done.phase == "update" and done.state.next_phase in ("refine", "done"):
            filtered = done.state
    dt = time.perf_counter() - t0
    gt = win.gt(L - 1)
    pe, re = pose_errors(done.mle_pose, gt)
    st = done.state
    coarse = st.round_mles[-1]
    cpe, cre = pose_errors(coarse, gt)
    row = {
        "ScanID": f"{pr.query_scene}/{seq}", "MapID": pr.map_scene,
        "FrameID": win.frames[-1].frame_id, "Start": start, "Length": L,
        "RotationError": re, "PositionError": pe,
        "CoarseRotationError": cre, "CoarsePositionError": cpe,
        "Refined": bool(st.refine.accepted) if st.refine else False,
        "Seconds": dt, "MeanParticles": float(np.mean(st.round_particles)),
        **{f"MLEPose_{i}": float(v) for i, v in enumerate(np.asarray(done.mle_pose).ravel())},
        **refine_columns(st),
        **{f"FilterPose_{i}": float(v) for i, v in enumerate(np.asarray(coarse).ravel())},
    }
    for name in task.refine_variants:
        row.update(_refine_variant(loc, cfg, filtered, st, name, gt))
    return row


def refine_columns(st) -> dict:
    """CSV columns of the refinement decisions of a finished state (PnP and depth)."""
    d = st.depth_refine
    out = {"PnPReason": st.refine.reason if st.refine else "off",
           "DepthRefined": bool(d.accepted) if d else False, "DepthReason": d.reason if d else "off"}
    keys = {"CostBefore": "cost_before", "CostAfter": "cost_after", "InliersBefore": "inliers_before",
            "InliersAfter": "inliers_after", "RmsBefore": "rms_before", "RmsAfter": "rms_after",
            "YawDeg": "delta_yaw_deg", "ShiftM": "delta_m", "SemanticBefore": "semantic_before",
            "SemanticAfter": "semantic_after", "Seconds": "seconds"}
    out.update({f"Depth{k}": (float(getattr(d, v)) if d else float("nan")) for k, v in keys.items()})
    return out


def _refine_variant(loc: Localizer, cfg: LocalizerConfig, filtered, st, name: str, gt) -> dict:
    """Columns ``<prefix>_PositionError`` ... of a REFINE_VARIANTS row for this window: the
    variant's stages from the filter state, reusing the full run's result where it is the same
    computation (the same stages, or the variant's one stage was the full run's first)."""
    prefix = REFINE_VARIANTS[name]
    vcfg = with_overrides(cfg, ABLATIONS[name])
    t0 = time.perf_counter()
    pnp_on, depth_on = vcfg.refine.enabled, vcfg.depth_refine.enabled
    first = "depth" if cfg.depth_refine.order == "before_pnp" else "pnp"
    if not cfg.depth_refine.enabled:
        first = "pnp"
    if not cfg.refine.enabled:
        first = "depth"
    if filtered is None or (vcfg.refine == cfg.refine and vcfg.depth_refine == cfg.depth_refine):
        pose, pnp, depth = st.final_pose, st.refine, st.depth_refine
    elif pnp_on and not depth_on and first == "pnp" and st.refine is not None:
        pose, pnp, depth = st.refine.world_from_cam, st.refine, None
    elif depth_on and not pnp_on and first == "depth" and st.depth_refine is not None:
        pose, pnp, depth = st.depth_refine.world_from_cam, None, st.depth_refine
    else:
        pnp, depth, pose = loc.refine_with(filtered, vcfg)
    pe, re = pose_errors(pose, gt)
    return {f"{prefix}_PositionError": pe, f"{prefix}_RotationError": re,
            f"{prefix}_PnPAccepted": bool(pnp.accepted) if pnp else False,
            f"{prefix}_DepthAccepted": bool(depth.accepted) if depth else False,
            f"{prefix}_Seconds": time.perf_counter() - t0}


def run_benchmark(root: SampleRoot, cfg: LocalizerConfig, lengths: list[int], out_dir: Path,
                  scenes: list[str] | None = None, ablation: bool = False, preset_name: str = DEFAULT_PRESET,
                  max_sequences: int | None = None,
                  progress: Callable[[str], None] | None = None,
                  ablation_lengths: list[int] | None = None, ablation_windows: int | None = None,
                  windows_per_sequence: int | None = None, encoder=None, engine=None,
                  resume: bool = False) -> dict:
    """Run every variant x length x window; write results.json, CSVs, a table and a CDF plot.

    ``encoder``: a fixed PatchEncoder for every window (e.g. stored SceneGraphLoc features,
    :func:`sg2loc.io.datasets.sgloc.native_encoder`), or an
    :class:`~sg2loc.learned.choice.EncoderFactory` giving each window its map's encoder (the
    learned one: ``LearnedEncoderFactory``, trained here before the windows run if need be;
    the oracle: ``SimulatedEncoderFactory``); default: each map's learned encoder. ``engine``: where the windows run (sg2loc/experiments/engine.py: LocalEngine with a
    process pool, RayEngine); default: one after another in this process. ``resume``: reuse
    the windows an interrupted run with the same configuration already wrote to
    ``out_dir/progress.jsonl`` (checked against ``out_dir/run.json``) instead of recomputing them.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    encoder = window_encoder(encoder)
    encoder_name = getattr(encoder, "name", type(encoder).__name__)
    factory = encoder if isinstance(encoder, EncoderFactory) else None
    # a factory's encoders are made available here (trained once if need be), before any worker starts
    encoders_used = factory.prepare(root, pairings(root, scenes), cfg) if factory else None
    run_info = {"config": cfg.to_dict(), "preset": preset_name, "encoder": encoder_name,
                "encoder_config": factory.describe().get("config") if factory else None}
    run_info = json.loads(json.dumps(run_info, default=list))  # as it reads back from disk
    reused = _previous_windows(out_dir, run_info) if resume else {}
    if not resume:
        (out_dir / "progress.jsonl").unlink(missing_ok=True)  # this run's windows only
    write_text(out_dir / "run.json", json.dumps(run_info, indent=2) + "\n")
    variants, lengths_for = _variants(ablation, lengths, ablation_lengths)
    results: dict = {"preset": preset_name, "lengths": {}, "ablation": {}, "ablation_windows": ablation_windows,
                     "encoder": encoder_name, "encoder_title": encoder_title(encoder_name),
                     "upper_bound": encoder_name == "simulated", "patch_grid": list(cfg.patch_grid)}
    if factory:  # the encoder's config and, for the learned one, every map's cache key and file
        results["encoder_config"] = run_info["encoder_config"]
        if encoders_used:
            results["encoders"] = encoders_used
    per_seq_rows: dict[str, list] = {}
    cdf: dict[str, tuple] = {}
    # Windows the ablation table compares on: the first K; K = 0 runs no extra filter, so the
    # full run's own rows (full, +rgb, and the refinement rows, free) compare over all windows.
    cmp_k = ablation_windows or None
    abl_full: dict = {}
    abl_coarse: dict = {}
    for vname, ov in variants.items():
        vcfg = with_overrides(cfg, ov)
        per_len, per_len_coarse = {}, {}
        for L in lengths_for[vname]:
            extra = tuple(REFINE_VARIANTS) if (ablation and vname == "full") else ()
            tasks = window_tasks(root, scenes, L, windows_per_sequence, extra)[:max_sequences]
            if vname != "full" and ablation_windows is not None:
                tasks = tasks[:ablation_windows]  # ablation rows on the first K windows only
            rows = _run_rows(root, vcfg, vname, tasks, reused, out_dir, encoder, engine, progress)
            per_len[str(L)], per_len_coarse[str(L)] = _summaries(rows, L)
            if vname == "full" and ablation_windows is not None:
                # the ablation table compares every row on the same windows
                abl_full[str(L)], abl_coarse[str(L)] = _summaries(rows[:cmp_k], L)
            per_seq_rows[f"{vname}_L{L}"] = rows
            cdf[f"{vname} L={L}"] = (np.array([r["PositionError"] for r in rows]),
                                     np.array([r["RotationError"] for r in rows]))
            if ablation and vname == "full" and L in lengths_for["semantic"]:
                for name, prefix in REFINE_VARIANTS.items():
                    vrows = [_variant_row(r, prefix) for r in rows if f"{prefix}_PositionError" in r]
                    per_seq_rows[f"{prefix}_L{L}"] = vrows
                    results["ablation"].setdefault(name, {})[str(L)] = _summaries(vrows[:cmp_k], L)[0]
        if vname == "full":
            results["lengths"] = per_len
            if ablation_windows is None:
                abl_full, abl_coarse = per_len, per_len_coarse
        if ablation:
            if vname == "full":
                keep = set(map(str, lengths_for["semantic"]))
                results["ablation"]["semantic+depth+rgb"] = {k: v for k, v in abl_coarse.items() if k in keep}
                results["ablation"]["full"] = {k: v for k, v in abl_full.items() if k in keep} \
                    if ablation_windows is not None else per_len
            else:
                results["ablation"][vname] = per_len
    _write_outputs(out_dir, results, per_seq_rows, cdf, lengths, preset_name, ablation)
    return results


def _variants(ablation: bool, lengths: list[int], ablation_lengths: list[int] | None) -> tuple[dict, dict]:
    """-> (variant name -> config overrides, variant name -> its lengths), "full" first.

    "semantic+depth+rgb" is the full run's filter pose before PnP: the refinement runs after
    the filter and draws no random numbers from it, so the same run gives both rows; the
    REFINE_VARIANTS rows are the full run's filter state refined by their stages. "full" runs
    first: an interrupted run still has the headline row in progress.jsonl."""
    variants = {"full": {}}
    if ablation:
        variants.update({k: v for k, v in ABLATIONS.items()
                         if k not in ("semantic+depth+rgb", "full", *REFINE_VARIANTS)})
    if ablation and ablation_lengths:
        return variants, {k: (lengths if k == "full" else [L for L in lengths if L in ablation_lengths])
                          for k in variants}
    return variants, {k: lengths for k in variants}


def window_tasks(root: SampleRoot, scenes: list[str] | None, length: int, windows_per_sequence: int | None,
                 refine_variants: tuple = ()) -> list[WindowTask]:
    """Every evaluation window of ``length`` frames, pairing by pairing and sequence by sequence
    (the first ``windows_per_sequence`` of each sequence, if given), in a fixed order."""
    tasks = []
    for pr in pairings(root, scenes):
        for seq in root.scenes[pr.query_scene].sequences:
            n = len(root.sequence(pr.query_scene, seq))
            tasks += [WindowTask(pr, seq, start, length, refine_variants)
                      for start in window_starts(n, length, windows_per_sequence)]
    return tasks


def _run_rows(root, vcfg, vname: str, tasks: list[WindowTask], reused: dict, out_dir: Path, encoder, engine,
              progress) -> list[dict]:
    """The result rows of ``tasks`` in task order: reused from an interrupted run where it left
    a complete row, else computed by ``engine`` (sg2loc/experiments/engine.py: this process, a
    process pool or Ray) and appended to ``progress.jsonl`` as each arrives."""
    def reuse(t):
        # a reused row lacking a refinement row's columns (run before --ablation) is recomputed
        r = reused.get(_window_key(vname, t))
        ok = r is not None and all(f"{REFINE_VARIANTS[n]}_PositionError" in r for n in t.refine_variants)
        return r if ok else None

    todo = [t for t in tasks if reuse(t) is None]
    computed = iter(engine.map_windows(root, vcfg, todo, encoder) if engine else
                    (run_window(root, t, vcfg, encoder) for t in todo))
    rows = []
    for task in tasks:
        row = reuse(task)
        if row is None:
            row = next(computed)
            with open(out_dir / "progress.jsonl", "a") as fh:  # survives an interrupted run
                fh.write(json.dumps({"variant": vname, **row}) + "\n")
        rows.append(row)
        if progress:
            progress(f"{vname} L={task.length} {task.pairing.query_scene}/{task.seq}@{task.start}: "
                     f"{row['PositionError']:.2f} m {row['RotationError']:.1f}° ({row['Seconds']:.1f} s)")
    return rows


def _write_outputs(out_dir: Path, results: dict, per_seq_rows: dict, cdf: dict, lengths: list[int],
                   preset_name: str, ablation: bool) -> None:
    """results.json, one CSV per variant and length, table.md and error_cdf.png."""
    write_text(out_dir / "results.json", json.dumps(results, indent=2) + "\n")
    for key, rows in per_seq_rows.items():
        if rows:
            with atomic_open(out_dir / f"sequence_poses_and_errors_{key}.csv", "w", newline="") as f:
                # rows resumed from an older progress file may lack the MLE pose columns
                w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)), restval="")
                w.writeheader()
                w.writerows(rows)
    table_rows = {f"SG2Loc ({preset_name})": results["lengths"]}
    if ablation:
        table_rows = {name: results["ablation"][name] for name in ABLATIONS if name in results["ablation"]}
    kind = results["encoder"]
    head = f"Encoder: {encoder_title(kind)}" + (
        "; every number below is an upper bound, not localization from images.\n\n" if results["upper_bound"]
        else ".\n\n")
    write_text(out_dir / "table.md", head + markdown_table(table_rows, lengths))
    plot_cdfs(cdf, out_dir / "error_cdf.png")


def _variant_row(row: dict, prefix: str) -> dict:
    """A REFINE_VARIANTS row (its CSV and summary) from the full run's row."""
    out = {k: row[k] for k in ("ScanID", "MapID", "FrameID", "Start", "Length", "CoarseRotationError",
                               "CoarsePositionError", "Seconds", "MeanParticles")}
    out.update(PositionError=row[f"{prefix}_PositionError"], RotationError=row[f"{prefix}_RotationError"],
               Refined=row[f"{prefix}_PnPAccepted"], DepthRefined=row[f"{prefix}_DepthAccepted"],
               RefineSeconds=row[f"{prefix}_Seconds"])
    return out


def _summaries(rows: list[dict], L: int) -> tuple[dict, dict]:
    """The summary of the final poses and of the filter poses before PnP ("coarse") of rows."""
    secs = sum(r["Seconds"] for r in rows) / max(len(rows) * L, 1)
    mp = float(np.mean([r["MeanParticles"] for r in rows])) if rows else float("nan")
    summary = summarize([r["PositionError"] for r in rows], [r["RotationError"] for r in rows], secs)
    summary["mean_particles"] = mp
    summary["refined_fraction"] = float(np.mean([r["Refined"] for r in rows])) if rows else float("nan")
    summary["depth_refined_fraction"] = float(np.mean([bool(r.get("DepthRefined", False)) for r in rows])) \
        if rows else float("nan")
    coarse = {**summarize([r["CoarsePositionError"] for r in rows], [r["CoarseRotationError"] for r in rows], secs),
              "mean_particles": mp}
    return summary, coarse


def _window_key(variant: str, task: WindowTask) -> tuple:
    return (variant, task.pairing.map_scene, f"{task.pairing.query_scene}/{task.seq}", task.start, task.length)


def _previous_windows(out_dir: Path, run_info: dict) -> dict[tuple, dict]:
    """Rows an interrupted run wrote to progress.jsonl, keyed like :func:`_window_key`."""
    prev = out_dir / "run.json"
    if prev.is_file():
        try:
            old = json.loads(prev.read_text())
        except ValueError:
            raise ValueError(f"{prev}: unreadable; cannot resume (run without --resume)") from None
        changed = sorted(k for k in set(old) | set(run_info) if old.get(k) != run_info.get(k))
        if changed:
            raise ValueError(f"{out_dir}: the previous run used a different {', '.join(changed)}; "
                             "cannot resume (use another --out or run without --resume)")
    out: dict[tuple, dict] = {}
    path = out_dir / "progress.jsonl"
    if not path.is_file():
        return out
    text = path.read_text()
    if text and not text.endswith("\n"):  # the interrupted write: start the next row on its own line
        with open(path, "a") as fh:
            fh.write("\n")
    for line in text.splitlines():
        try:
            r = json.loads(line)
            key = (r.pop("variant"), r["MapID"], r["ScanID"], int(r["Start"]), int(r["Length"]))
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short by the interruption
        out[key] = r
    return out


def plot_cdfs(cdf: dict[str, tuple], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name, (pos, rot) in cdf.items():
        if len(pos) == 0:
            continue
        for a, v in ((ax[0], pos), (ax[1], rot)):
            s = np.sort(v)
            a.plot(s, np.arange(1, len(s) + 1) / len(s), label=name)
    ax[0].set(xscale="log", xlabel="position error (m)", ylabel="fraction of sequences", xlim=(0.01, 10))
    ax[1].set(xscale="log", xlabel="rotation error (deg)", xlim=(0.1, 180))
    for a, t in ((ax[0], 0.25), (ax[1], 2.0)):
        a.axvline(t, color="gray", ls="--", lw=0.8)
        a.grid(alpha=0.3)
    ax[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)
