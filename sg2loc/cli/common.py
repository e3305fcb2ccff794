"""What every command group shares: the one-line UserError, scene/root lookup, run configs,
atomic output files, progress bars, the common options."""

from __future__ import annotations

import os
import sys
from pathlib import Path


class UserError(Exception):
    """An error the user can fix; printed as one line, no traceback."""


def scene_folder(args) -> None:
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


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def write_output(path: Path, data: bytes) -> None:
    """Write an output file atomically (sg2loc.io.atomic); an unwritable path is a UserError."""
    from sg2loc.io.atomic import write_bytes

    try:
        write_bytes(path, data)
    except OSError as e:
        raise UserError(f"{path}: cannot write ({e.strerror or e})") from None


def root_of(args):
    from sg2loc.io.datasets.native import SampleRoot, default_root

    return SampleRoot(getattr(args, "root_dataset", None) or args.root or os.environ.get("SG2LOC_SCENES")
                      or default_root())


def run_config(args):
    from sg2loc.core.config import parse_set_args, preset, with_overrides
    from sg2loc.learned.choice import split_learned_overrides

    cfg = preset(args.preset)
    over, learned = split_learned_overrides(parse_set_args(args.set))
    if learned and getattr(args, "encoder", None) != "learned":
        raise UserError(f"--set learned.{next(iter(learned))}: learned encoder settings need --encoder learned")
    if args.seed is not None:
        over["seed"] = str(args.seed)
    return with_overrides(cfg, over)


def grid_of_dataset(cfg, args, root, scenes):
    """``cfg`` with the dataset's patch-grid hint (e.g. ScanNet's 32x24 DINOv2 tokens) unless
    --set patch_grid was given -> (config, a note to print or None)."""
    from sg2loc.core.config import with_overrides

    if any(kv.split("=", 1)[0].strip() == "patch_grid" for kv in args.set or []):
        return cfg, None
    hint = root.patch_grid_hint(scenes)
    if hint is None:
        return cfg, None
    return (with_overrides(cfg, {"patch_grid": f"{hint[0]},{hint[1]}"}),
            f"patch grid {hint[0]}x{hint[1]} (the dataset's import hint; override with --set patch_grid=C,R)")


def learned_config_of(args, bare_keys: bool = False):
    """The learned encoder config of --encoder-preset and --set learned.KEY=VALUE (bare
    KEY=VALUE too for train-encoder, whose --set only sets the encoder)."""
    from sg2loc.core.config import parse_set_args
    from sg2loc.learned.choice import learned_config, split_learned_overrides

    over = parse_set_args(args.set)
    _, learned = split_learned_overrides(over) if not bare_keys else ({}, over)
    return learned_config(args.encoder_preset, learned)


def train_progress(quiet: bool):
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
            kind, _, member = stage.partition(" ")  # "train 2/2": an ensemble's second network
            what = ("rendering training views", "view") if kind == "render" else ("training", "step")
            net = f" (network {member})" if member else ""
            bars[key] = tqdm(total=total, desc=f"learned encoder {map_name}{net}: {what[0]}", unit=what[1],
                             file=sys.stderr, leave=True)
        b = bars[key]
        b.update(max(0, done - b.n))
        if done >= total:
            b.close()

    return cb


def describe_learned(src) -> str:
    acc = "-" if src.held_out_accuracy is None else f"{src.held_out_accuracy:.1%}"
    how = {"shipped": "loaded the shipped", "cache": "loaded the cached", "trained": "trained a"}[src.source]
    return (f"{how} learned encoder for map {src.map} in {src.seconds:.2f} s (held-out render accuracy {acc}): "
            f"{src.path}")


def add_run_options(sp) -> None:
    """--preset, --set KEY=VALUE and --seed."""
    from sg2loc.core.config import DEFAULT_PRESET, PRESETS

    sp.add_argument("--preset", default=DEFAULT_PRESET,
                    help=f"localizer preset ({', '.join(PRESETS)}; default {DEFAULT_PRESET}: the one measured "
                         "best with the learned encoder, docs/results.md)")
    sp.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config field (repeatable); learned.FIELD=V sets the learned encoder's")
    sp.add_argument("--seed", type=int)


def add_encoder_option(sp, kinds: tuple[str, ...]) -> None:
    """--encoder, defaulting to the learned encoder (localization from pixels); the simulated
    one is named as the oracle it is."""
    from sg2loc.learned.choice import DEFAULT_ENCODER, ORACLE

    what = {"learned": "learned: each map's encoder trained from the map alone, reading only the query's "
                       "RGB (shipped, cached, or trained first; the default)",
            "simulated": f"simulated: an {ORACLE}, an upper bound for teaching and comparison",
            "precomputed": "precomputed: the features.npz stored by `sg2loc import --features`"}
    sp.add_argument("--encoder", choices=kinds, default=DEFAULT_ENCODER,
                    help="patch embeddings. " + "; ".join(what[k] for k in kinds))


def oracle_notice(kind: str, root, scenes, quiet: bool = False) -> None:
    """Say on stderr, once, that the oracle runs (not with ``quiet``); a warning line when a
    scene is real data (always)."""
    from sg2loc.learned.choice import ORACLE, oracle_warning

    if kind != "simulated":
        return
    warned = False
    for s in scenes or list(root.scenes):
        try:
            meta = root.scene_graph(s).meta
        except Exception:  # noqa: BLE001 - the command reports unreadable maps itself
            continue
        line = oracle_warning(kind, meta)
        if line:
            print(line, file=sys.stderr)
            warned = True
            break
    if not warned and not quiet:
        print(f"encoder: simulated, an {ORACLE}: the results are an upper bound", file=sys.stderr)


def add_learned_options(sp) -> None:
    """--encoder-preset."""
    sp.add_argument("--encoder-preset", default="default", metavar="NAME",
                    help="learned encoder config preset: default (two networks, softmax averaged), single (one "
                         "of them: half the time), or tiny (seconds; tests)")
