"""The `sg2loc` command, one module a command group (scenes, localize, evaluate, encoder,
importing); commands of higher layers (the explorer's `serve`) join through the
"sg2loc.commands" entry point."""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # before numpy: no nested BLAS pools (docs/performance.md)

import argparse  # noqa: E402
import sys  # noqa: E402

from . import encoder, evaluate, localize, scenes  # noqa: E402
from .common import UserError  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sg2loc", description="SG2Loc: sequential visual localization on 3D scene graphs")
    p.add_argument("--root", help="scene folder (default: the shipped sample_scenes/, or $SG2LOC_SCENES)")
    sub = p.add_subparsers(dest="cmd", required=True)
    for group in (scenes, localize, evaluate, encoder):
        group.add_parsers(sub)
    from .importing import add_import_parser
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
    from sg2loc.core.config import ConfigError
    from sg2loc.core.scene import SceneFormatError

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


__all__ = ["UserError", "build_parser", "main"]
