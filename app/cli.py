"""`sg2loc serve`: registered into the library's CLI through the ``sg2loc.commands`` entry
point, so the library never imports the app (imports point downwards only)."""

from __future__ import annotations


def add_parser(subparsers) -> None:
    s = subparsers.add_parser("serve", help="start the web explorer")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--scene", help="default scene: a name, a scene folder, or a folder of scenes (e.g. from `sg2loc import`)")
    s.add_argument("--token", default=None,
                   help="shared secret every request must carry (?token=, a cookie, or 'Authorization: Bearer'); "
                        "default $SG2LOC_TOKEN; set it whenever --host is not 127.0.0.1 (docs/deployment.md)")
    s.add_argument("--max-sessions", type=int, default=4, help="sessions open at once, viewer and API (default 4)")
    s.add_argument("--idle-timeout", type=float, default=900.0,
                   help="close API sessions idle this many seconds (default 900; 0 = never)")
    s.add_argument("--max-workers", type=int, default=None,
                   help="filter steps running at once over all sessions (default min(4, CPUs))")
    s.add_argument("--encoder-preset", default="default", metavar="NAME",
                   help="config preset of the learned encoder the encoder picker trains when a map has none "
                        "shipped or cached: default (two networks averaged), single (one: half the time), "
                        "or tiny (seconds)")
    s.set_defaults(fn=cmd_serve)


def cmd_serve(args) -> int:
    from sg2loc.cli.common import scene_folder

    from .server import serve

    scene_folder(args)
    import os
    import sys

    from sg2loc.learned.choice import learned_config

    from .session import LearnedOptions

    try:
        # the default: no torch import at start-up (it comes with the first learned encoder)
        lcfg = None if args.encoder_preset == "default" else learned_config(args.encoder_preset)
    except ValueError as e:
        print(f"sg2loc: error: {e}", file=sys.stderr)
        return 2
    return serve(host=args.host, port=args.port, scene=args.scene, root=args.root,
                 token=args.token or os.environ.get("SG2LOC_TOKEN") or None, max_sessions=args.max_sessions,
                 idle_timeout_s=args.idle_timeout, max_workers=args.max_workers, learned=LearnedOptions(lcfg))


def add_replay_parser(subparsers) -> None:
    """`sg2loc replay FILE`: the explorer with a recording opened (nothing is re-run)."""
    s = subparsers.add_parser("replay", help="open a recording in the web explorer (no re-run)")
    s.add_argument("file", help="a recording (viewer 'Save recording', GET /api/sessions/{id}/recording, "
                                "or `sg2loc localize --record`)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.set_defaults(fn=cmd_replay)


def cmd_replay(args) -> int:
    import os
    import sys
    from pathlib import Path

    from .server import serve

    if not Path(args.file).is_file():
        print(f"sg2loc: error: {args.file}: no such recording file", file=sys.stderr)
        return 2
    return serve(host=args.host, port=args.port, root=args.root, recording=args.file,
                 token=os.environ.get("SG2LOC_TOKEN") or None)
