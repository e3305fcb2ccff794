"""`sg2loc scenes`, `render` and `samples build`: the scenes on disk."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from .common import IMAGE_SUFFIXES, UserError, root_of, scene_folder, train_progress, write_output


def cmd_scenes(args) -> int:
    from sg2loc.core.scene import SceneGraph

    root = root_of(args)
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

    from sg2loc.io.visualize import side_by_side

    scene_folder(args)
    root = root_of(args)
    sg = root.scene_graph(args.scene)
    seq = root.sequence(args.scene, args.sequence)
    f = seq.frame(args.frame)
    if f.world_from_cam_gt is None:
        raise UserError(f"{args.scene}/{args.sequence} has no ground-truth poses to render at")
    if args.map:
        from sg2loc.io.datasets.pairing import pairings

        pr = [p for p in pairings(root, [args.scene])][0]
        sg = root.scene_graph(pr.map_scene)
        T = pr.map_from_query @ f.world_from_cam_gt
    else:
        T = f.world_from_cam_gt
    img = side_by_side(f, sg, T, seq.intrinsics)
    out = Path(args.out)
    ok, png = cv2.imencode(out.suffix or ".png", img[:, :, ::-1]) if out.suffix.lower() in IMAGE_SUFFIXES \
        else (False, None)
    if not ok:
        raise UserError(f"{out}: cannot write an image with suffix {out.suffix!r} (use .png or .jpg)")
    write_output(out, png.tobytes())
    print(f"wrote {out} ({img.shape[1]}x{img.shape[0]}): map {sg.name} at the GT pose of "
          f"{args.scene}/{args.sequence} frame {args.frame}")
    return 0


def cmd_samples_build(args) -> int:
    from sg2loc.synth.build import build_samples

    t0 = time.perf_counter()
    if args.rooms is not None:
        from sg2loc.io.datasets.native import default_root
        from sg2loc.synth.variants import build_variants

        if args.out is None or Path(args.out).resolve() == default_root().resolve():
            raise UserError("generated rooms go to their own folder: sg2loc samples build --rooms N --out DIR "
                            "(never into sample_scenes/)")
        build_variants(Path(args.out), args.rooms, seed=args.seed)
        print(f"built {args.rooms} generated rooms (map + rescan with queries each) into {args.out} "
              f"in {time.perf_counter() - t0:.1f} s")
        return 0
    out = args.out or str(Path(__file__).resolve().parents[2] / "sample_scenes")
    build_samples(Path(out), seed=args.seed, encoders=not args.no_encoders,
                  encoder_progress=train_progress(False), log=lambda m: print(m, file=sys.stderr, flush=True))
    print(f"built sample scenes into {out} in {time.perf_counter() - t0:.1f} s"
          + ("" if args.no_encoders else ", with their maps' learned encoders (map/encoders/)"))
    return 0


def add_parsers(sub) -> None:
    """Register scenes, render, samples on the `sg2loc` subparsers."""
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
