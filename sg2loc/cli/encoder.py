"""`sg2loc train-encoder`: the learned patch encoder of a map (docs/learned-encoder.md)."""

from __future__ import annotations

import json
from pathlib import Path

from .common import UserError, add_learned_options, learned_config_of, root_of, scene_folder, train_progress, write_output


def cmd_train_encoder(args) -> int:
    from sg2loc.core.config import LocalizerConfig
    from sg2loc.learned.choice import learned_encoder
    from sg2loc.io.datasets.pairing import pairings

    if bool(args.scene) == bool(args.root_dataset):
        raise UserError("train-encoder needs --scene S (its queries' map) or --dataset DIR (every map it uses)")
    if args.scene:
        scene_folder(args)
    root = root_of(args)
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
    lcfg = learned_config_of(args, bare_keys=True)
    progress = train_progress(args.quiet)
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
        write_output(Path(args.json), (json.dumps({"config": lcfg.to_dict(), "encoders": records}, indent=1)
                                        + "\n").encode())
        print(f"wrote {args.json}")
    return 0


def add_parsers(sub) -> None:
    """Register train-encoder on the `sg2loc` subparsers."""
    s = sub.add_parser("train-encoder", help="train (or find) the learned patch encoder of a scene's map, or of "
                                             "every map of a dataset (docs/learned-encoder.md)")
    s.add_argument("--scene", help="a scene name or folder: the map its queries are localised against")
    s.add_argument("--dataset", dest="root_dataset", help="a native dataset folder: every map its queries use")
    s.add_argument("--grid", metavar="COLS,ROWS",
                   help="patch grid (default: the dataset's import hint, else the localizer's 16,9)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a learned encoder config field, e.g. steps=500 (repeatable)")
    add_learned_options(s)
    s.add_argument("--force", action="store_true",
                   help="train again into the cache even when weights exist (a file shipped next to the map "
                        "still comes first in the lookup)")
    s.add_argument("--json", help="write what was trained or found as JSON")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=cmd_train_encoder)
