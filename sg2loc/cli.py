"""The `sg2loc` command: scenes, render, samples build, localize, eval, serve."""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # before numpy: no nested BLAS pools (docs/performance.md)

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


class UserError(Exception):
    """An error the user can fix; printed as one line, no traceback."""


def _scene_folder(args) -> None:
    """Let --scene name a folder: a scene folder (<dir>/map/graph.json) sets --root to its
    parent and the scene to its name; a dataset folder (e.g. from `sg2loc import`) becomes the
    root, with its first scene."""
    scene = getattr(args, "scene", None)
    if not scene or not Path(scene).is_dir():
        return
    p = Path(scene).resolve()
    if (p / "map" / "graph.json").is_file():
        args.root, args.scene = str(p.parent), p.name
        return
    scenes = sorted(d.name for d in p.iterdir() if (d / "map" / "graph.json").is_file())
    if not scenes:
        raise UserError(f"{scene}: neither a scene folder nor a folder of scenes")
    args.root, args.scene = str(p), scenes[0]


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def _write_output(path: Path, data: bytes) -> None:
    """Write an output file atomically (sg2loc.atomic); an unwritable path is a UserError."""
    from .atomic import write_bytes

    try:
        write_bytes(path, data)
    except OSError as e:
        raise UserError(f"{path}: cannot write ({e.strerror or e})") from None


def _root(args):
    from .datasets.native import SampleRoot, default_root

    return SampleRoot(getattr(args, "root_dataset", None) or args.root or os.environ.get("SG2LOC_SCENES")
                      or default_root())


def cmd_scenes(args) -> int:
    from .scene import SceneGraph

    root = _root(args)
    rows = []
    for name, info in root.scenes.items():
        sg = root.scene_graph(name)
        frames = sum(len(root.sequence(name, s)) for s in info.sequences)
        rows.append({"name": name, "objects": len(sg.objects), "sequences": len(info.sequences),
                     "frames": frames, "map_vertices": sg.n_vertices,
                     "storage_bytes": SceneGraph.storage_bytes(root.root / name / "map"),
                     "rescan_of": info.rescan_of, "sequence_names": list(info.sequences)})
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'scene':<16}{'objects':>8}{'seqs':>6}{'frames':>8}{'map verts':>11}{'storage':>11}  rescan of")
    for r in rows:
        print(f"{r['name']:<16}{r['objects']:>8}{r['sequences']:>6}{r['frames']:>8}{r['map_vertices']:>11}"
              f"{r['storage_bytes'] / 1e6:>9.2f}MB  {r['rescan_of'] or '-'}")
    return 0


def cmd_render(args) -> int:
    import cv2

    from .visualize import side_by_side

    _scene_folder(args)
    root = _root(args)
    sg = root.scene_graph(args.scene)
    seq = root.sequence(args.scene, args.sequence)
    f = seq.frame(args.frame)
    if f.world_from_cam_gt is None:
        raise UserError(f"{args.scene}/{args.sequence} has no ground-truth poses to render at")
    if args.map:
        from .windows import pairings

        pr = [p for p in pairings(root, [args.scene])][0]
        sg = root.scene_graph(pr.map_scene)
        T = pr.map_from_query @ f.world_from_cam_gt
    else:
        T = f.world_from_cam_gt
    img = side_by_side(f, sg, T, seq.intrinsics)
    out = Path(args.out)
    ok, png = cv2.imencode(out.suffix or ".png", img[:, :, ::-1]) if out.suffix.lower() in _IMAGE_SUFFIXES \
        else (False, None)
    if not ok:
        raise UserError(f"{out}: cannot write an image with suffix {out.suffix!r} (use .png or .jpg)")
    _write_output(out, png.tobytes())
    print(f"wrote {out} ({img.shape[1]}x{img.shape[0]}): map {sg.name} at the GT pose of "
          f"{args.scene}/{args.sequence} frame {args.frame}")
    return 0


def cmd_samples_build(args) -> int:
    from .synth.build import build_samples

    t0 = time.perf_counter()
    if args.rooms is not None:
        from .datasets.native import default_root
        from .synth.variants import build_variants

        if args.out is None or Path(args.out).resolve() == default_root().resolve():
            raise UserError("generated rooms go to their own folder: sg2loc samples build --rooms N --out DIR "
                            "(never into sample_scenes/)")
        build_variants(Path(args.out), args.rooms, seed=args.seed)
        print(f"built {args.rooms} generated rooms (map + rescan with queries each) into {args.out} "
              f"in {time.perf_counter() - t0:.1f} s")
        return 0
    out = args.out or str(Path(__file__).resolve().parents[1] / "sample_scenes")
    build_samples(Path(out), seed=args.seed, encoders=not args.no_encoders,
                  encoder_progress=_train_progress(False), log=lambda m: print(m, file=sys.stderr, flush=True))
    print(f"built sample scenes into {out} in {time.perf_counter() - t0:.1f} s"
          + ("" if args.no_encoders else ", with their maps' learned encoders (map/encoders/)"))
    return 0


def cmd_retrieve(args) -> int:
    from .retrieval import database_from_roots, evaluate_retrieval, open_roots, retrieval_table

    db, queries = database_from_roots(open_roots(args.db))
    print(f"database: {len(db)} scenes, {len(queries)} query sequences, "
          f"{db.storage_bytes / 1e6:.2f} MB of object embeddings", file=sys.stderr)
    res = evaluate_retrieval(db, queries, args.lengths, args.candidates, seed=args.seed,
                             view_noise=args.view_noise, view_correlation=args.view_correlation,
                             progress=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)))
    print(retrieval_table(res, args.lengths), end="")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


def cmd_merged(args) -> int:
    from .merge import evaluate_merged, merged_table

    cfg = _config(args)
    root = _root(args)
    for s in args.scenes:
        root._check(s)
    if len(args.scenes) < 2:
        raise UserError("--scenes: merging needs at least two scenes")
    res = evaluate_merged(root, cfg, args.scenes, args.length, windows_per_sequence=args.windows_per_sequence,
                          gap=args.gap, view_noise=args.view_noise,
                          progress=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)))
    res["preset"] = args.preset
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "merged.json").write_text(json.dumps(res, indent=1) + "\n")
    table = merged_table(res)
    (out / "table.md").write_text(table)
    print(table, end="")
    print(f"wrote {out}/merged.json and table.md ({res['windows']} windows of {args.length} frames, "
          f"rooms {', '.join(res['rooms'])}, preset {args.preset})")
    return 0


def _config(args):
    from .config import parse_set_args, preset, with_overrides
    from .encoder_choice import split_learned_overrides

    cfg = preset(args.preset)
    over, learned = split_learned_overrides(parse_set_args(args.set))
    if learned and getattr(args, "encoder", None) != "learned":
        raise UserError(f"--set learned.{next(iter(learned))}: learned encoder settings need --encoder learned")
    if args.seed is not None:
        over["seed"] = str(args.seed)
    return with_overrides(cfg, over)


def _learned_config(args, bare_keys: bool = False):
    """The learned encoder config of --encoder-preset and --set learned.KEY=VALUE (bare
    KEY=VALUE too for train-encoder, whose --set only sets the encoder)."""
    from .config import parse_set_args
    from .encoder_choice import learned_config, split_learned_overrides

    over = parse_set_args(args.set)
    _, learned = split_learned_overrides(over) if not bare_keys else ({}, over)
    return learned_config(args.encoder_preset, learned)


def _train_progress(quiet: bool):
    """progress(map, stage, done, total) as one tqdm bar per map and stage on stderr."""
    if quiet:
        return None
    from tqdm import tqdm

    bars: dict = {}

    def cb(map_name: str, stage: str, done: int, total: int) -> None:
        key = (map_name, stage)
        if key not in bars:
            for b in bars.values():
                b.close()
            bars.clear()
            what = ("rendering training views", "view") if stage == "render" else ("training", "step")
            bars[key] = tqdm(total=total, desc=f"learned encoder {map_name}: {what[0]}", unit=what[1],
                             file=sys.stderr, leave=True)
        b = bars[key]
        b.update(max(0, done - b.n))
        if done >= total:
            b.close()

    return cb


def _describe_learned(src) -> str:
    acc = "-" if src.held_out_accuracy is None else f"{src.held_out_accuracy:.1%}"
    how = {"shipped": "loaded the shipped", "cache": "loaded the cached", "trained": "trained a"}[src.source]
    return (f"{how} learned encoder for map {src.map} in {src.seconds:.2f} s (held-out render accuracy {acc}): "
            f"{src.path}")


def cmd_localize(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from .encoders import SimulatedEncoder, SimulatedEncoderConfig
    from .windows import make_window, pairings, seen_graph
    from .localizer import Localizer

    cfg = _config(args)
    _scene_folder(args)
    root = _root(args)
    pr = pairings(root, [args.scene])[0]
    if args.own_map:
        pr = type(pr)(args.scene, args.scene, np.eye(4))
    if not args.sequence and not root.scenes[args.scene].sequences:
        raise UserError(f"scene {args.scene!r} has no query sequences ({root.root / args.scene / 'sequences'} is empty)")
    sequence = args.sequence or root.scenes[args.scene].sequences[0]
    seq = root.sequence(args.scene, sequence)
    length = args.length if args.length is not None else max(1, min(10, len(seq) - args.start))
    win = make_window(root, pr, sequence, args.start, length)
    sg = root.scene_graph(pr.map_scene)
    learned_src = None
    if args.encoder == "learned":
        from .encoder_choice import LearnedEncoderFactory

        lcfg = _learned_config(args)
        progress = _train_progress(False)
        enc, learned_src = LearnedEncoderFactory(lcfg).get(
            root, pr.map_scene, cfg.patch_grid, seq.intrinsics, sg,
            progress=(lambda st, d, t: progress(pr.map_scene, st, d, t)))
        print(_describe_learned(learned_src), file=sys.stderr)
    else:
        enc = SimulatedEncoder(sg, tuple(cfg.patch_grid), SimulatedEncoderConfig(seed=cfg.seed), seen=seen_graph(root, pr))
    loc = Localizer(sg, win, enc, cfg)
    print(f"localizing {args.scene}/{sequence} frames {args.start}..{args.start + length - 1} "
          f"against map {pr.map_scene} ({len(sg.objects)} objects), preset {args.preset}, {args.encoder} encoder")
    snaps, stage = [], {}
    bar, cur = None, None
    t0 = time.perf_counter()
    for s in loc.run():
        snaps.append(s)
        for k, v in s.timings.items():
            stage[k] = stage.get(k, 0.0) + v
        if s.phase != "update":
            continue
        if cur != s.round:  # a new round: a new progress bar
            if bar:
                bar.close()
            cur = s.round
            bar = tqdm(total=length, desc=f"round {s.round + 1}/{s.n_rounds} stride {s.stride}",
                       unit="frame", file=sys.stderr, leave=True)
        err = "" if s.pos_error is None else f"{s.pos_error:.2f} m {s.rot_error:.1f}°"
        bar.set_postfix_str(f"N={s.n_particles} ESS={s.ess:.0f} {err}")
        bar.update(1)
    if bar:
        bar.close()
    total = time.perf_counter() - t0
    done = snaps[-1]
    st = done.state
    res = {
        "scene": args.scene, "map": pr.map_scene, "sequence": sequence, "start": args.start,
        "length": length, "preset": args.preset, "seed": cfg.seed, "encoder": args.encoder,
        "encoder_source": None if learned_src is None else {**learned_src.as_dict(), "config": lcfg.to_dict()},
        "final_pose": np.asarray(done.mle_pose).tolist(),
        "position_error_m": done.pos_error, "rotation_error_deg": done.rot_error,
        "coarse_pose": np.asarray(st.round_mles[-1]).tolist(),
        "refine": None if st.refine is None else {
            "accepted": st.refine.accepted, "best_frame": st.refine.best_frame,
            "inliers": st.refine.inliers, "matches": st.refine.matches, "reason": st.refine.reason},
        "depth_refine": None if st.depth_refine is None else {
            k: v for k, v in st.depth_refine.as_dict().items() if k not in ("world_from_cam", "start_pose")},
        "particles_per_update": list(st.round_particles),
        "timings_s": {k: round(v, 4) for k, v in sorted(stage.items())},
        "seconds_total": total, "seconds_per_frame": total / length,
    }
    from .geometry import pose_errors

    if done.gt_pose is not None:
        cpe, cre = pose_errors(st.round_mles[-1], done.gt_pose)
        res["coarse_position_error_m"], res["coarse_rotation_error_deg"] = cpe, cre
    print("final pose (world_from_cam):")
    for row in np.asarray(done.mle_pose):
        print("  " + " ".join(f"{v:+.4f}" for v in row))
    if done.pos_error is not None:
        print(f"error: {done.pos_error:.3f} m, {done.rot_error:.2f}°   (filter before refinement: "
              f"{res['coarse_position_error_m']:.3f} m, {res['coarse_rotation_error_deg']:.2f}°)")
    if st.refine is not None:
        print(f"PnP refinement: {'accepted' if st.refine.accepted else 'not accepted'} — {st.refine.reason}")
    if st.depth_refine is not None:
        d = st.depth_refine
        print(f"depth refinement: {'accepted' if d.accepted else 'not accepted'} — {d.reason}; "
              f"correction {d.delta_m:.3f} m {d.delta_yaw_deg:+.2f}° yaw; cost {d.cost_before:.3f} -> "
              f"{d.cost_after:.3f}, inliers {d.inliers_before:.0%} -> {d.inliers_after:.0%}, RMS "
              f"{d.rms_before * 100:.1f} -> {d.rms_after * 100:.1f} cm, semantic {d.semantic_before:.3f} -> "
              f"{d.semantic_after:.3f} ({d.points} points, frames {d.frames[0] if d.frames else '-'}.."
              f"{d.frames[-1] if d.frames else '-'}, {d.seconds:.2f} s)")
    print("particles per update: " + " ".join(str(n) for n in st.round_particles))
    print("time per stage (s; raycast/semantic/depth/ssim are thread-seconds on "
          f"{loc.caster.threads} threads): " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(stage.items())))
    print(f"total {total:.2f} s, {total / length:.2f} s/frame")
    if args.json:
        _write_output(Path(args.json), (json.dumps(res, indent=1) + "\n").encode())
        print(f"wrote {args.json}")
    if args.record:
        from .recording import write_recording

        try:
            write_recording(args.record, snaps, {"result": res, "config": cfg.to_dict()})
        except OSError as e:
            raise UserError(f"{args.record}: cannot write the recording ({e.strerror or e})") from None
        print(f"recorded {len(snaps)} snapshots to {args.record}")
    return 0


def cmd_eval(args) -> int:
    from .config import with_overrides
    from .encoders import SimulatedEncoderConfig
    from .evaluate import run_benchmark

    cfg = _config(args)
    root = _root(args)
    for s in args.scenes or []:
        root._check(s)
    grid_given = any(kv.split("=", 1)[0].strip() == "patch_grid" for kv in args.set or [])
    encoder = None
    if args.encoder == "precomputed":
        from .datasets.sgloc import native_encoder

        encoder = native_encoder(root.root, args.scenes)
        if grid_given and tuple(cfg.patch_grid) != tuple(encoder.grid):
            raise UserError(f"--set patch_grid={cfg.patch_grid[0]},{cfg.patch_grid[1]} does not match the stored "
                            f"features' grid {encoder.grid[0]}x{encoder.grid[1]}")
        cfg = with_overrides(cfg, {"patch_grid": f"{encoder.grid[0]},{encoder.grid[1]}"})
    elif not grid_given and (hint := root.patch_grid_hint(args.scenes)) is not None:
        # An imported dataset's native patch grid (e.g. ScanNet's 32x24 DINOv2 tokens).
        cfg = with_overrides(cfg, {"patch_grid": f"{hint[0]},{hint[1]}"})
        print(f"patch grid {hint[0]}x{hint[1]} (the dataset's import hint; override with --set patch_grid=C,R)",
              file=sys.stderr)
    if args.encoder == "learned":
        from .encoder_choice import LearnedEncoderFactory
        from .windows import pairings

        # one encoder per map of the pairings: trained here (progress bars) unless shipped or
        # cached; the windows, on any engine, load the weights from disk
        encoder = LearnedEncoderFactory(_learned_config(args))
        for src in encoder.prepare(root, pairings(root, args.scenes), cfg, _train_progress(args.quiet)):
            if not args.quiet:
                print(f"learned encoder for map {src['map']}: {src['source']} ({src['seconds']:.2f} s, key "
                      f"{src['key']}) {src['path']}", file=sys.stderr)

    def progress(msg):
        print(msg, file=sys.stderr, flush=True)

    from .engine import make_engine

    t0 = time.perf_counter()
    with make_engine(args.engine, args.workers, args.address) as engine:
        run_benchmark(root, cfg, args.lengths, Path(args.out), scenes=args.scenes, ablation=args.ablation,
                      preset_name=args.preset, encoder_cfg=SimulatedEncoderConfig(seed=cfg.seed),
                      max_sequences=args.max_sequences, progress=None if args.quiet else progress,
                      ablation_lengths=args.ablation_lengths, ablation_windows=args.ablation_windows, windows_per_sequence=args.windows_per_sequence,
                      encoder=encoder, engine=engine, resume=args.resume)
    print((Path(args.out) / "table.md").read_text())
    print(f"wrote {args.out}/results.json, table.md, error_cdf.png and per-sequence CSVs "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


def cmd_train_encoder(args) -> int:
    from .config import LocalizerConfig
    from .encoder_choice import learned_encoder
    from .windows import pairings

    if bool(args.scene) == bool(args.root_dataset):
        raise UserError("train-encoder needs --scene S (its queries' map) or --dataset DIR (every map it uses)")
    if args.scene:
        _scene_folder(args)
    root = _root(args)
    scenes = [args.scene] if args.scene else None
    if args.grid:
        try:
            grid = tuple(int(v) for v in args.grid.split(","))
        except ValueError:
            grid = ()
        if len(grid) != 2 or min(grid) < 1:
            raise UserError(f"--grid must be COLS,ROWS (positive integers), got {args.grid!r}")
    else:
        grid = root.patch_grid_hint(scenes) or tuple(LocalizerConfig().patch_grid)
    lcfg = _learned_config(args, bare_keys=True)
    progress = _train_progress(args.quiet)
    records = []
    done = set()
    for pr in pairings(root, scenes):
        seqs = root.scenes[pr.query_scene].sequences
        if not seqs:
            if scenes is None:  # a map-only scene of the dataset (e.g. a rescan): nothing queries it
                continue
            raise UserError(f"scene {pr.query_scene!r} has no query sequences: the encoder needs their camera")
        for seq in seqs:
            cam = root.sequence(pr.query_scene, seq).intrinsics
            key = (pr.map_scene, tuple(sorted(cam.to_dict().items())))
            if key in done:
                continue
            done.add(key)
            sg = root.scene_graph(pr.map_scene)
            cb = None if progress is None else (lambda st, d, t, m=pr.map_scene: progress(m, st, d, t))
            _, src = learned_encoder(sg, root.root / pr.map_scene / "map", grid, cam, lcfg, progress=cb,
                                     force=args.force)
            acc = "-" if src.held_out_accuracy is None else f"{src.held_out_accuracy:.1%}"
            how = {"shipped": "loaded (shipped with the map)", "cache": "loaded from the cache",
                   "trained": "trained"}[src.source]
            print(f"map {src.map} (queries of {pr.query_scene}, grid {grid[0]}x{grid[1]}, camera "
                  f"{cam.width}x{cam.height}): {how} in {src.seconds:.2f} s, held-out render accuracy {acc}")
            print(f"  {src.path}")
            records.append({**src.as_dict(), "query_scene": pr.query_scene, "grid": list(grid),
                            "camera": cam.to_dict()})
    if args.json:
        _write_output(Path(args.json), (json.dumps({"config": lcfg.to_dict(), "encoders": records}, indent=1)
                                        + "\n").encode())
        print(f"wrote {args.json}")
    return 0


def cmd_bench(args) -> int:
    from .bench import format_table, run_bench

    root = _root(args)
    root._check(args.scene)
    if args.repeats is not None and args.repeats < 1:
        raise UserError("--repeats must be >= 1")
    for opt, path in (("--json", args.json), ("--plot", args.plot)):
        if path:  # fail now, not after minutes of measuring
            parent = Path(path).resolve().parent
            try:
                parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise UserError(f"{opt} {path}: cannot create {parent} ({e.strerror})") from None
            if Path(path).is_dir() or not os.access(parent, os.W_OK):
                raise UserError(f"{opt} {path}: not a writable file path")

    def progress(msg):
        print(f"bench: {msg}", file=sys.stderr, flush=True)

    res = run_bench(root, args.scene, quick=args.quick, repeats=args.repeats, plot=args.plot,
                    progress=None if args.quiet else progress)
    print(format_table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.plot:
        print(f"wrote {args.plot}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sg2loc", description="SG2Loc: sequential visual localization on 3D scene graphs")
    p.add_argument("--root", help="scene folder (default: the shipped sample_scenes/, or $SG2LOC_SCENES)")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("scenes", help="list the available scenes")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_scenes)

    s = sub.add_parser("render", help="query vs coarse map at the GT pose, side by side (PNG)")
    s.add_argument("--scene", required=True)
    s.add_argument("--sequence", required=True)
    s.add_argument("--frame", type=int, default=0)
    s.add_argument("--out", required=True)
    s.add_argument("--map", action="store_true", help="render the map the scene is evaluated against (cross-temporal)")
    s.set_defaults(fn=cmd_render)

    s = sub.add_parser("samples", help="sample scenes")
    ss = s.add_subparsers(dest="samples_cmd", required=True)
    b = ss.add_parser("build", help="regenerate the sample scenes (deterministic)")
    b.add_argument("--out", help="output folder (default: the shipped sample_scenes/; required with --rooms)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--rooms", type=int, help="instead: N procedurally generated rooms for scene retrieval "
                                             "(docs/scale.md), into --out")
    b.add_argument("--no-encoders", action="store_true",
                   help="skip the last step, training the maps' learned encoders (minutes per map)")
    b.set_defaults(fn=cmd_samples_build)

    s = sub.add_parser("retrieve", help="sequential scene retrieval over a database of scenes (paper Table 4)")
    s.add_argument("--db", nargs="+", required=True, metavar="DIR",
                   help="native dataset folders; their reference scenes form the database")
    s.add_argument("--lengths", type=int, nargs="+", default=[1, 5, 10, 25])
    s.add_argument("--candidates", type=int, nargs="+", default=[10, 50])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--view-noise", type=float, default=5.0,
                   help="simulated encoder's per-view object noise (docs/scale.md); 0 = the plain simulated encoder")
    s.add_argument("--view-correlation", type=float, default=0.5,
                   help="share of the view noise that persists over a sequence")
    s.add_argument("--json", help="write the results as JSON")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_retrieve)

    def common(sp):
        sp.add_argument("--preset", default="paper")
        sp.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config field (repeatable); learned.FIELD=V sets the learned encoder's")
        sp.add_argument("--seed", type=int)

    def learned_opts(sp):
        sp.add_argument("--encoder-preset", default="default", metavar="NAME",
                        help="learned encoder config preset: default, or tiny (seconds; tests)")

    s = sub.add_parser("localize", help="localize one sequence window")
    s.add_argument("--scene", required=True, help="a scene name, a scene folder, or a folder of scenes")
    s.add_argument("--sequence")
    s.add_argument("--start", type=int, default=0)
    s.add_argument("--length", type=int)
    s.add_argument("--own-map", action="store_true",
                   help="localize against the scene's own map instead of the cross-temporal one")
    s.add_argument("--record", help="write the snapshots to this file")
    s.add_argument("--json", help="write the result as JSON")
    s.add_argument("--encoder", choices=("simulated", "learned"), default="simulated",
                   help="patch embeddings: simulated from GT labels, or the map's learned encoder "
                        "(shipped, cached, or trained now: docs/learned-encoder.md)")
    learned_opts(s)
    common(s)
    s.set_defaults(fn=cmd_localize)

    s = sub.add_parser("eval", help="evaluate over the benchmark")
    s.add_argument("--dataset", dest="root_dataset", help="a native dataset folder (e.g. made by `sg2loc import`); same as --root")
    s.add_argument("--scenes", nargs="*")
    s.add_argument("--lengths", type=int, nargs="+", default=[5, 10, 25])
    s.add_argument("--ablation", action="store_true", help="add the paper's Table 6 rows (semantic, +depth, +depth+RGB) and the refinement rows +PnP, +depth refine, +both")
    s.add_argument("--ablation-lengths", type=int, nargs="+", help="run the ablation rows only at these lengths")
    s.add_argument("--ablation-windows", type=int, metavar="K",
                   help="run the ablation rows on the first K windows of each length only (the full row uses all)")
    s.add_argument("--encoder", choices=("simulated", "learned", "precomputed"), default="simulated",
                   help="patch embeddings: simulated from GT labels, each map's learned encoder (shipped, cached, "
                        "or trained first), or the features.npz stored by `sg2loc import --features`")
    learned_opts(s)
    s.add_argument("--resume", action="store_true",
                   help="reuse the windows an interrupted run with the same settings left in OUT/progress.jsonl")
    s.add_argument("--max-sequences", type=int, help="cap per length (quick checks)")
    s.add_argument("--windows-per-sequence", type=int, help="only the first K windows of every query sequence (a subset spread over all scenes)")
    s.add_argument("--out", required=True)
    s.add_argument("--quiet", action="store_true")
    s.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="run the windows here (local, --workers processes) or as Ray tasks (docs/scale.md)")
    s.add_argument("--workers", type=int, default=1, help="local worker processes (ray: CPUs of the local Ray)")
    s.add_argument("--address", help="Ray cluster to join (e.g. auto); default: start a local Ray")
    common(s)
    s.set_defaults(fn=cmd_eval)

    s = sub.add_parser("train-encoder", help="train (or find) the learned patch encoder of a scene's map, or of "
                                             "every map of a dataset (docs/learned-encoder.md)")
    s.add_argument("--scene", help="a scene name or folder: the map its queries are localised against")
    s.add_argument("--dataset", dest="root_dataset", help="a native dataset folder: every map its queries use")
    s.add_argument("--grid", metavar="COLS,ROWS",
                   help="patch grid (default: the dataset's import hint, else the localizer's 16,9)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a learned encoder config field, e.g. steps=500 (repeatable)")
    learned_opts(s)
    s.add_argument("--force", action="store_true",
                   help="train again into the cache even when weights exist (a file shipped next to the map "
                        "still comes first in the lookup)")
    s.add_argument("--json", help="write what was trained or found as JSON")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=cmd_train_encoder)

    s = sub.add_parser("merged", help="localize in several rooms merged into one map vs retrieval + SG2Loc (docs/scale.md)")
    s.add_argument("--scenes", nargs="+", default=["studio_rescan", "office", "symmetric"],
                   help="query scenes; their maps (cross-temporal pairing) are merged side by side")
    s.add_argument("--length", type=int, default=10)
    s.add_argument("--windows-per-sequence", type=int, default=1)
    s.add_argument("--gap", type=float, default=1.0, help="metres between neighbouring rooms")
    s.add_argument("--view-noise", type=float, default=5.0, help="retrieval encoder's view noise (see `retrieve`)")
    s.add_argument("--out", required=True)
    s.add_argument("--quiet", action="store_true")
    common(s)
    s.set_defaults(fn=cmd_merged)

    s = sub.add_parser("bench", help="performance harness: raw Embree cast vs full update, scaling (docs/performance.md)")
    s.add_argument("--scene", default="studio", help="the map the configurations run on (default studio)")
    s.add_argument("--json", help="write the results as JSON")
    s.add_argument("--plot", help="write the scaling plot (PNG)")
    s.add_argument("--quick", action="store_true", help="scaled-down particle counts (a smoke run, seconds)")
    s.add_argument("--repeats", type=int, help="timed repeats per measurement (median; default 5, quick 2)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_bench)

    from .cli_import import add_import_parser
    add_import_parser(sub)
    # Commands of higher layers (the explorer's `serve`) register themselves through the
    # "sg2loc.commands" entry point: the library never imports them.
    from importlib.metadata import entry_points

    for ep in entry_points(group="sg2loc.commands"):
        try:
            ep.load()(sub)
        except Exception as e:  # a broken plugin must not take the CLI down
            print(f"sg2loc: warning: command plugin {ep.name!r} not available ({e})", file=sys.stderr)
    return p


def main(argv: list[str] | None = None) -> int:
    from .config import ConfigError
    from .scene import SceneFormatError

    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args) or 0)
    except (UserError, ConfigError, SceneFormatError, FileNotFoundError, IndexError, ValueError) as e:
        if os.environ.get("SG2LOC_DEBUG"):
            raise
        print(f"sg2loc: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sg2loc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
