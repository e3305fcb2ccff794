import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402

from sg2loc.scene import SceneGraph, SceneObject, compute_edges  # noqa: E402


def _obj(iid, label, cls, mesh, color, emb):
    return SceneObject(instance_id=iid, label=label, semantic_class=cls, embedding=emb,
                       vertices=mesh.vertices.astype(np.float32), faces=mesh.faces.astype(np.int32),
                       colors=np.tile(np.asarray(color, np.uint8), (len(mesh.vertices), 1)))


def make_tiny_scene(seed: int = 0) -> SceneGraph:
    """A 4 x 3 x 2.6 m room (floor, ceiling, 4 walls) with a table, a chair, a cabinet."""
    rng = np.random.default_rng(seed)
    D = 16
    protos = rng.normal(size=(8, D))

    def emb(c):
        e = protos[c] + 0.3 * rng.normal(size=D)
        return (e / np.linalg.norm(e)).astype(np.float32)

    objs = []
    floor = trimesh.creation.box((4, 3, 0.02)); floor.apply_translation((2, 1.5, -0.01))
    ceil = trimesh.creation.box((4, 3, 0.02)); ceil.apply_translation((2, 1.5, 2.61))
    objs.append(_obj(1, "floor", 2, floor.subdivide(), (120, 100, 80), emb(0)))
    objs.append(_obj(2, "ceiling", 22, ceil, (230, 230, 230), emb(1)))
    walls = [((4, 0.02, 2.6), (2, -0.01, 1.3)), ((4, 0.02, 2.6), (2, 3.01, 1.3)),
             ((0.02, 3, 2.6), (-0.01, 1.5, 1.3)), ((0.02, 3, 2.6), (4.01, 1.5, 1.3))]
    for k, (ext, c) in enumerate(walls):
        w = trimesh.creation.box(ext); w.apply_translation(c)
        objs.append(_obj(3 + k, "wall", 1, w, (200, 190 - 20 * k, 170), emb(2)))
    table = trimesh.creation.box((1.2, 0.8, 0.75)); table.apply_translation((2.5, 1.5, 0.375))
    chair = trimesh.creation.box((0.45, 0.45, 0.9)); chair.apply_translation((1.6, 1.5, 0.45))
    cab = trimesh.creation.box((0.5, 1.0, 1.8)); cab.apply_translation((3.7, 0.6, 0.9))
    objs.append(_obj(10, "table", 7, table, (150, 90, 40), emb(3)))
    objs.append(_obj(11, "chair", 5, chair, (40, 60, 160), emb(4)))
    objs.append(_obj(12, "cabinet", 3, cab, (90, 160, 90), emb(5)))
    return SceneGraph(name="tiny", objects=objs, edges=compute_edges(objs), floor_z=0.0,
                      bounds_min=np.array([0.0, 0.0, 0.0]), bounds_max=np.array([4.0, 3.0, 2.6]),
                      meta={})


@pytest.fixture(scope="session")
def tiny_scene() -> SceneGraph:
    return make_tiny_scene()
