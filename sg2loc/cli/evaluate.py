"""`sg2loc eval`, `merged`, `retrieve` and `bench`: the experiments (sg2loc.experiments)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from .common import UserError, add_encoder_option, add_learned_options, grid_of_dataset, oracle_notice, add_run_options, learned_config_of, root_of, run_config, train_progress


def cmd_eval(args) -> int:
    from sg2loc.core.config import with_overrides
    from sg2loc.core.encoders import SimulatedEncoderConfig
    from sg2loc.experiments.evaluate import run_benchmark
    from sg2loc.experiments.windows import SimulatedEncoderFactory

    cfg = run_config(args)
    root = root_of(args)
    for s in args.scenes or []:
        root._check(s)
    grid_given = any(kv.split("=", 1)[0].strip() == "patch_grid" for kv in args.set or [])
    encoder = SimulatedEncoderFactory(SimulatedEncoderConfig(seed=cfg.seed)) if args.encoder == "simulated" else None
    if args.encoder == "precomputed":
        from sg2loc.io.datasets.sgloc import native_encoder

        encoder = native_encoder(root.root, args.scenes)
        if grid_given and tuple(cfg.patch_grid) != tuple(encoder.grid):
            raise UserError(f"--set patch_grid={cfg.patch_grid[0]},{cfg.patch_grid[1]} does not match the stored "
                            f"features' grid {encoder.grid[0]}x{encoder.grid[1]}")
        cfg = with_overrides(cfg, {"patch_grid": f"{encoder.grid[0]},{encoder.grid[1]}"})
    else:
        cfg, note = grid_of_dataset(cfg, args, root, args.scenes)
        if note:
            print(note, file=sys.stderr)
        oracle_notice(args.encoder, root, args.scenes, args.quiet)
    if args.encoder == "learned":
        from sg2loc.learned.choice import LearnedEncoderFactory
        from sg2loc.io.datasets.pairing import pairings

        # one encoder per map of the pairings: trained here (progress bars) unless shipped or
        # cached; the windows, on any engine, load the weights from disk
        encoder = LearnedEncoderFactory(learned_config_of(args))
        for src in encoder.prepare(root, pairings(root, args.scenes), cfg, train_progress(args.quiet)):
            if not args.quiet:
                print(f"learned encoder for map {src['map']}: {src['source']} ({src['seconds']:.2f} s, key "
                      f"{src['key']}) {src['path']}", file=sys.stderr)

    def progress(msg):
        print(msg, file=sys.stderr, flush=True)

    from sg2loc.experiments.engine import make_engine

    t0 = time.perf_counter()
    with make_engine(args.engine, args.workers, args.address) as engine:
        run_benchmark(root, cfg, args.lengths, Path(args.out), scenes=args.scenes, ablation=args.ablation,
                      preset_name=args.preset,
                      max_sequences=args.max_sequences, progress=None if args.quiet else progress,
                      ablation_lengths=args.ablation_lengths, ablation_windows=args.ablation_windows, windows_per_sequence=args.windows_per_sequence,
                      encoder=encoder, engine=engine, resume=args.resume)
    print((Path(args.out) / "table.md").read_text())
    print(f"wrote {args.out}/results.json, table.md, error_cdf.png and per-sequence CSVs "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0


def cmd_merged(args) -> int:
    from sg2loc.experiments.merge import evaluate_merged, merged_table

    cfg = run_config(args)
    root = root_of(args)
    for s in args.scenes:
        root._check(s)
    if len(args.scenes) < 2:
        raise UserError("--scenes: merging needs at least two scenes")
    oracle_notice(args.encoder, root, args.scenes, args.quiet)
    bars = train_progress(args.quiet)
    res = evaluate_merged(root, cfg, args.scenes, args.length, windows_per_sequence=args.windows_per_sequence,
                          gap=args.gap, view_noise=args.view_noise, encoder=args.encoder,
                          learned_config=learned_config_of(args) if args.encoder == "learned" else None,
                          train_progress=None if bars is None else (lambda st, d, t: bars("merged map", st, d, t)),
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


def cmd_retrieve(args) -> int:
    from sg2loc.experiments.retrieval import database_from_roots, evaluate_retrieval, open_roots, retrieval_table

    from sg2loc.core.config import parse_set_args

    bad = [k for k in parse_set_args(args.set) if not k.startswith("learned.")]
    if bad:
        raise UserError(f"--set {bad[0]}: retrieve takes learned encoder settings only (learned.KEY=VALUE)")
    if args.set and args.encoder != "learned":
        raise UserError("--set learned.*: learned encoder settings need --encoder learned")
    roots = open_roots(args.db)
    db, queries = database_from_roots(roots)
    print(f"database: {len(db)} scenes, {len(queries)} query sequences, "
          f"{db.storage_bytes / 1e6:.2f} MB of object embeddings", file=sys.stderr)
    encoder = None
    if args.encoder == "learned":
        from sg2loc.experiments.merge import merge_scenes
        from sg2loc.experiments.retrieval import QUERY_GRID, reference_graphs
        from sg2loc.experiments.shared_encoder import LearnedQueryEncoder, SharedLearnedEncoder

        graphs = list(reference_graphs(roots).values())
        union = merge_scenes(graphs, name=f"retrieval_db_{len(graphs)}").graph if len(graphs) > 1 else graphs[0]
        bars = train_progress(args.quiet)
        encoder = LearnedQueryEncoder(SharedLearnedEncoder(
            union, len(graphs), QUERY_GRID, learned_config_of(args),
            progress=None if bars is None else (lambda st, d, t: bars(union.name, st, d, t))))
    elif not args.quiet:
        from sg2loc.learned.choice import ORACLE

        print(f"encoder: simulated, an {ORACLE}: the results are an upper bound", file=sys.stderr)
    res = evaluate_retrieval(db, queries, args.lengths, args.candidates, seed=args.seed, encoder=encoder,
                             view_noise=args.view_noise, view_correlation=args.view_correlation,
                             progress=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)))
    print(retrieval_table(res, args.lengths), end="")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


def cmd_bench(args) -> int:
    from sg2loc.experiments.bench import format_table, run_bench

    root = root_of(args)
    root._check(args.scene)
    if args.repeats is not None and args.repeats < 1:
        raise UserError("--repeats must be >= 1")
    if args.runs < 1:
        raise UserError("--runs must be >= 1")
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

    if args.kernels == "compare":
        from sg2loc.experiments.bench import compare_kernels, format_kernels_table

        res = compare_kernels(root, args.scene, quick=args.quick, repeats=args.repeats, runs=args.runs,
                              progress=None if args.quiet else progress)
        print(format_kernels_table(res))
    else:
        res = run_bench(root, args.scene, quick=args.quick, repeats=args.repeats, plot=args.plot,
                        progress=None if args.quiet else progress, kernels=args.kernels)
        print(format_table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.plot:
        print(f"wrote {args.plot}")
    return 0


def add_parsers(sub) -> None:
    """Register eval, merged, retrieve, bench on the `sg2loc` subparsers."""
    s = sub.add_parser("eval", help="evaluate over the benchmark")
    s.add_argument("--dataset", dest="root_dataset", help="a native dataset folder (e.g. made by `sg2loc import`); same as --root")
    s.add_argument("--scenes", nargs="*")
    s.add_argument("--lengths", type=int, nargs="+", default=[5, 10, 25])
    s.add_argument("--ablation", action="store_true", help="add the paper's Table 6 rows (semantic, +depth, +depth+RGB) and the refinement rows +PnP, +depth refine, +both")
    s.add_argument("--ablation-lengths", type=int, nargs="+", help="run the ablation rows only at these lengths")
    s.add_argument("--ablation-windows", type=int, metavar="K",
                   help="run the ablation rows on the first K windows of each length only (the full row uses all); "
                        "0: no extra filter run, the table compares the full run's own rows (+rgb, +PnP, "
                        "+depth refine, +both, full) over all windows")
    add_encoder_option(s, ("learned", "simulated", "precomputed"))
    add_learned_options(s)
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
    add_run_options(s)
    s.set_defaults(fn=cmd_eval)

    s = sub.add_parser("merged", help="localize in several rooms merged into one map vs retrieval + SG2Loc (docs/scale.md)")
    s.add_argument("--scenes", nargs="+", default=["studio_rescan", "office", "symmetric"],
                   help="query scenes; their maps (cross-temporal pairing) are merged side by side")
    s.add_argument("--length", type=int, default=10)
    s.add_argument("--windows-per-sequence", type=int, default=1)
    s.add_argument("--gap", type=float, default=1.0, help="metres between neighbouring rooms")
    s.add_argument("--view-noise", type=float, default=5.0,
                   help="the oracle's retrieval view noise (see `retrieve`; --encoder simulated only)")
    s.add_argument("--out", required=True)
    s.add_argument("--quiet", action="store_true")
    add_encoder_option(s, ("learned", "simulated"))
    add_learned_options(s)
    add_run_options(s)
    s.set_defaults(fn=cmd_merged)

    s = sub.add_parser("retrieve", help="sequential scene retrieval over a database of scenes (paper Table 4)")
    s.add_argument("--db", nargs="+", required=True, metavar="DIR",
                   help="native dataset folders; their reference scenes form the database")
    s.add_argument("--lengths", type=int, nargs="+", default=[1, 5, 10, 25])
    s.add_argument("--candidates", type=int, nargs="+", default=[10, 50])
    s.add_argument("--seed", type=int, default=0)
    add_encoder_option(s, ("learned", "simulated"))
    add_learned_options(s)
    s.add_argument("--set", action="append", metavar="learned.KEY=VALUE",
                   help="override a learned encoder config field (repeatable)")
    s.add_argument("--view-noise", type=float, default=5.0,
                   help="the oracle's per-view object noise (docs/scale.md; --encoder simulated only); 0 = the plain "
                        "simulated encoder")
    s.add_argument("--view-correlation", type=float, default=0.5,
                   help="share of the oracle's view noise that persists over a sequence")
    s.add_argument("--json", help="write the results as JSON")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_retrieve)

    s = sub.add_parser("bench", help="performance harness: raw Embree cast vs full update, scaling (docs/performance.md)")
    s.add_argument("--scene", default="studio", help="the map the configurations run on (default studio)")
    s.add_argument("--json", help="write the results as JSON")
    s.add_argument("--plot", help="write the scaling plot (PNG)")
    s.add_argument("--quick", action="store_true", help="scaled-down particle counts (a smoke run, seconds)")
    s.add_argument("--repeats", type=int, help="timed repeats per measurement (median; default 5, quick 2)")
    s.add_argument("--kernels", choices=["numba", "numpy", "compare"],
                   help="observation.kernels for every configuration (default: the presets'); 'compare': "
                        "only the schedule, teaching and L=10 with numpy and numba interleaved (docs/performance.md)")
    s.add_argument("--runs", type=int, default=3, help="interleaved rounds of --kernels compare (default 3)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_bench)
