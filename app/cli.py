"""`sg2loc serve`: registered into the library's CLI through the ``sg2loc.commands`` entry
point, so the library never imports the app (imports point downwards only)."""

from __future__ import annotations


def add_parser(subparsers) -> None:
    s = subparsers.add_parser("serve", help="start the web explorer")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--scene", help="default scene: a name, a scene folder, or a folder of scenes (e.g. from `sg2loc import`)")
    s.set_defaults(fn=cmd_serve)


def cmd_serve(args) -> int:
    from sg2loc.cli import _scene_folder

    from .server import serve

    _scene_folder(args)
    return serve(host=args.host, port=args.port, scene=args.scene, root=args.root)
