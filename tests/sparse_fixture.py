"""An open, box-level map of the kind sparse importers write: a floor, two partial walls and four
furniture boxes, no ceiling (``make_sparse_scene``), and a native root whose query sequence is
rendered from the complete room around it (all four walls, a ceiling, a shelf the map lacks),
as a real space is seen around its sparse map (``build_sparse_root``)."""
from pathlib import Path

import numpy as np
import trimesh

from conftest import _obj  # the tiny room's object builder
from sg2loc.core.scene import SceneGraph, compute_edges

ROOM = (6.0, 5.0, 2.6)
#: (label, class, extents, centre xy, colour) of the furniture boxes the map keeps.
BOXES = (("table", 7, (1.2, 0.8, 0.75), (2.5, 2.0), (150, 90, 40)),
         ("chair", 5, (0.5, 0.5, 0.9), (4.5, 1.0), (40, 60, 160)),
         ("cabinet", 3, (0.6, 1.2, 1.1), (5.4, 3.8), (90, 160, 90)),
         ("sofa", 9, (2.0, 0.9, 0.45), (1.2, 4.2), (160, 60, 60)))


def _box(ext, centre):
    b = trimesh.creation.box(ext)
    b.apply_translation(centre)
    return b


def make_sparse_scene(seed: int = 0, complete: bool = False) -> SceneGraph:
    """The sparse map (``complete=False``): floor, a 2.5 m and a 1.8 m piece of wall (1.4 m and
    1.0 m high), four boxes; bounds are the floor's, up to the highest wall. ``complete=True``:
    the room the queries are taken in, the map's objects (same ids) plus the rest of the walls,
    a ceiling and a bookshelf."""
    rng = np.random.default_rng(seed)
    protos = rng.normal(size=(12, 16))

    def emb(c):
        e = protos[c] + 0.3 * rng.normal(size=16)
        return (e / np.linalg.norm(e)).astype(np.float32)

    W, D, H = ROOM
    objs = [_obj(1, "floor", 2, _box((W, D, 0.02), (W / 2, D / 2, -0.01)).subdivide().subdivide(), (120, 100, 80), emb(0)),
            _obj(2, "wall", 1, _box((2.5, 0.05, 1.4), (1.5, -0.025, 0.7)), (200, 190, 170), emb(1)),
            _obj(3, "wall", 1, _box((0.05, 1.8, 1.0), (W + 0.025, 3.6, 0.5)), (190, 200, 175), emb(1))]
    for k, (label, cls, ext, (x, y), col) in enumerate(BOXES):
        objs.append(_obj(10 + k, label, cls, _box(ext, (x, y, ext[2] / 2)), col, emb(3 + k)))
    top = 1.4
    if complete:
        rest = [((W, 0.05, H), (W / 2, D + 0.025, H / 2), (205, 195, 180)),
                ((0.05, D, H), (-0.025, D / 2, H / 2), (185, 185, 200)),
                ((0.05, D, H), (W + 0.075, D / 2, H / 2), (195, 205, 185)),
                ((W, 0.05, H), (W / 2, -0.075, H / 2), (210, 200, 190)),
                ((W, D, 0.02), (W / 2, D / 2, H + 0.01), (235, 235, 235)),
                ((1.0, 0.3, 1.8), (4.0, D - 0.15, 0.9), (110, 80, 50))]
        for k, (ext, c, col) in enumerate(rest):
            objs.append(_obj(20 + k, "shelf" if k == 5 else "wall", 4 if k == 5 else 1, _box(ext, c), col, emb(8)))
        top = H
    return SceneGraph(name="sparse", objects=objs, edges=compute_edges(objs), floor_z=0.0,
                      bounds_min=np.array([0.0, 0.0, 0.0]), bounds_max=np.array([W, D, top]),
                      meta={})


def sparse_walk(n: int) -> tuple[np.ndarray, np.ndarray]:
    """n positions (n, 3) and yaws (n,) of a walk through the room's free middle."""
    t = np.linspace(0.0, 1.0, n)
    xyz = np.column_stack([1.6 + 2.0 * t, 3.1 - 0.6 * t, np.full(n, 1.5)])
    return xyz, -0.9 + 1.2 * t


def build_sparse_root(root: Path, n_frames: int = 10) -> Path:
    """Write scene ``sparse`` (the sparse map + sequence ``walk`` rendered in the complete room)
    under ``root`` in the native layout; ground-truth labels name the map's ids (0 elsewhere)."""
    from render_fixture import render_frames, write_sequence

    root = Path(root)
    sparse = make_sparse_scene()
    sparse.save(root / "sparse" / "map")
    frames = render_frames(make_sparse_scene(complete=True), *sparse_walk(n_frames))
    kept = list(set(sparse.instance_ids.tolist()))
    write_sequence(root / "sparse" / "sequences" / "walk", frames,
                   labels=lambda f: np.where(np.isin(f.labels, kept), f.labels, 0))
    return root
