"""``sg2loc import scannet|3rscan``: convert a dataset into native scenes + sequences.

Wired into ``sg2loc/cli/__init__.py`` with ``add_import_parser(sub)``.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
import warnings
from pathlib import Path


def _size(s: str) -> tuple[int, int] | None:
    if s.lower() in ("native", "none", "keep"):
        return None
    try:
        w, h = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise ValueError(f"--rgb-size: expected WxH (e.g. 648x484) or 'native', got {s!r}") from None
    if w < 16 or h < 16:
        raise ValueError(f"--rgb-size {s}: too small")
    return (w, h)


def _log(args):
    if getattr(args, "quiet", False):
        return None
    return lambda m: print(m, file=sys.stderr, flush=True)


def _report(args, summary: dict, t0: float) -> int:
    from sg2loc.core.scene import SceneGraph

    out = Path(args.out)
    print(f"imported into {out} in {time.perf_counter() - t0:.0f} s")
    for s in summary["scenes"]:
        seqs = summary.get("sequences", {}).get(s, [])
        mb = SceneGraph.storage_bytes(out / s / "map") / 1e6
        print(f"  {s}: {summary['objects'][s]} objects, map {mb:.2f} MB, {len(seqs)} sequences"
              + (f" ({', '.join(seqs)})" if seqs else ""))
    if summary.get("frames") is not None:
        print(f"  frames written: {summary['frames']}"
              + (f" (of {summary['frames_available']} with a valid pose)" if "frames_available" in summary else ""))
    skipped = summary.get("skipped_invalid_pose") or []
    if skipped:
        print(f"  skipped (invalid pose): {len(skipped)}")
    if summary.get("matched_instances") is not None:
        print(f"  rescan instances matched to the query scan: {summary['matched_instances']}")
    print("  odometry is SIMULATED (GT relative motion + drift); embeddings are simulated unless features were imported")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1, default=str) + "\n")
    return 0


@contextlib.contextmanager
def _warnings_to_stderr():
    """Importer warnings (skipped frames, invalid poses) as one "warning: ..." line each."""
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = lambda m, *a, **k: print(f"warning: {m}", file=sys.stderr)
        yield


def cmd_import_scannet(args) -> int:
    from sg2loc.io.datasets.scannet import import_scannet

    t0 = time.perf_counter()
    with _warnings_to_stderr():
        summary = import_scannet(
            args.scan_dir, args.out, scan=args.scan, labels=args.labels, frames=args.frames,
            topology=args.topology, map_scan=args.map_scan, map_transform=args.map_transform,
            rgb_size=_size(args.rgb_size), simplify=args.simplify, hull_cell=args.hull_cell,
            hull_colour_k=args.hull_colour_k, hull_max_edge=args.hull_max_edge or None,
            step=args.frame_step, max_frames=args.max_frames, max_gap_m=args.max_gap_m,
            max_gap_deg=args.max_gap_deg, min_frames=args.min_frames,
            depth_extrinsics=args.depth_extrinsics, seed=args.seed, threads=args.threads, log=_log(args))
    return _report(args, summary, t0)


def cmd_import_3rscan(args) -> int:
    from sg2loc.io.datasets.scan3r import import_3rscan

    t0 = time.perf_counter()
    with _warnings_to_stderr():
        summary = import_3rscan(
            args.scan_dir, args.out, scans=args.scan, meta=args.meta, rescans=not args.no_rescans,
            mesh=args.mesh, features=args.features, object_embeddings=args.object_embeddings,
            rgb_size=_size(args.rgb_size), simplify=args.simplify, step=args.frame_step,
            max_frames=args.max_frames, max_gap_m=args.max_gap_m, max_gap_deg=args.max_gap_deg,
            min_frames=args.min_frames, seed=args.seed, threads=args.threads, log=_log(args))
    return _report(args, summary, t0)


def _common(p, rgb_default: str):
    p.add_argument("--out", required=True, help="native dataset folder to write (scenes are added/replaced)")
    p.add_argument("--rgb-size", default=rgb_default, help=f"stored colour size WxH or 'native' (default {rgb_default})")
    p.add_argument("--simplify", type=float, default=1.0, help="keep this fraction of each object's faces (quadric decimation)")
    p.add_argument("--frame-step", type=int, help="keep every N-th frame")
    p.add_argument("--max-frames", type=int, help="import at most N frames (after the step)")
    p.add_argument("--max-gap-m", type=float, default=0.6, help="start a new sequence after a step longer than this (m)")
    p.add_argument("--max-gap-deg", type=float, default=45.0, help="... or a rotation larger than this (deg)")
    p.add_argument("--min-frames", type=int, default=5, help="drop sequences shorter than this")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated odometry and embeddings")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", help="write the import summary as JSON")
    p.add_argument("--quiet", action="store_true")


def add_import_parser(subparsers) -> None:
    """Add ``import`` with ``scannet`` and ``3rscan`` sub-commands (each sets ``fn``)."""
    s = subparsers.add_parser("import", help="convert ScanNet / 3RScan data into native scenes")
    ss = s.add_subparsers(dest="import_cmd", required=True)

    p = ss.add_parser("scannet", help="a ScanNet scan (official export or a collection like realdata/scannet_scene0000)")
    p.add_argument("scan_dir", help="folder holding the scan's files (searched by name)")
    p.add_argument("--scan", help="scan id (default: the one scan with a *_vh_clean_2.ply)")
    p.add_argument("--labels", choices=("auto", "v2", "aggregation"), default="auto",
                   help="v2: per-vertex instance/nyu40 arrays; aggregation: segGroups + segs.json (default: v2 if present)")
    p.add_argument("--frames", help="frames folder (SensReader export or posed_images/<scan>); default: found below scan_dir")
    p.add_argument("--topology", help="ScanNet-SG topology_map.json (default: found below scan_dir)")
    p.add_argument("--map-scan", help="also import this rescan as the map the query frames are localised against")
    p.add_argument("--map-transform", help="4x4 text file, map(rescan) -> query frame (default: found alignment)")
    p.add_argument("--hull-cell", type=float, default=0.5, help="grid cell (m) of the convex-hull pieces of point-only maps")
    p.add_argument("--hull-colour-k", type=int, default=32,
                   help="hull vertices take the mean colour of their k nearest scan points (1: the nearest one's, importer 1.0)")
    p.add_argument("--hull-max-edge", type=float, default=0.15,
                   help="subdivide hull faces to edges of at most this (m) before colouring (0: no, importer 1.0)")
    p.add_argument("--depth-extrinsics", choices=("auto", "meta", "none"), default="auto",
                   help="depth->colour registration: export extrinsic files (auto), <scan>.txt colorToDepthExtrinsics (meta), none")
    _common(p, "648x484")
    p.set_defaults(fn=cmd_import_scannet)

    p = ss.add_parser("3rscan", help="3RScan scans (+ 3DSSG objects/relationships, + SceneGraphLoc features)")
    p.add_argument("scan_dir", help="a 3RScan root (scenes/ + files/) or one scan folder (scenes/<id>)")
    p.add_argument("--scan", nargs="*", help="reference scan ids to import (default: the given scan / all with sequences)")
    p.add_argument("--meta", help="folder with 3RScan.json, objects.json, relationships.json (default: <root>/files)")
    p.add_argument("--no-rescans", action="store_true", help="do not import the rescans listed in 3RScan.json")
    p.add_argument("--mesh", choices=("auto", "ply", "refined", "low"), default="auto",
                   help="map geometry: annotated ply (colours from the textured refined mesh when present), low.obj")
    p.add_argument("--features", help="SceneGraphLoc files/ folder (Features2D, patch_anno, Features3D) to import")
    p.add_argument("--object-embeddings", choices=("simulated", "features3d", "patch-mean"), default="simulated",
                   help="object embeddings: simulated (class+instance), Features3D means, or patch-feature means "
                        "(these two need the rescan/reference imported alongside: a scan's own frames never build "
                        "the map its queries are scored on)")
    _common(p, "native")
    p.set_defaults(fn=cmd_import_3rscan)
