"""Object embeddings with the structure of SceneGraphLoc's (D = 400): same-class objects are close
(two chairs: cosine ~0.8-0.86), different classes nearly orthogonal (|cos| ~0.05), related classes
(chair ~ sofa) slightly similar, same colour a little closer.

    e = normalise(a * class + b * supercategory + c * colour + d * instance),  a^2+b^2+c^2+d^2 = 1

Each component is a seeded random unit vector (random vectors in 400-D are nearly orthogonal).
Rescans keep an object's embedding up to small noise; the symmetric room's twins share theirs up
to even smaller noise (that is what makes the room ambiguous).
"""
from __future__ import annotations

import zlib

import numpy as np

from .classes import supercategory

EMBED_DIM = 400
W_CLASS, W_SUPER, W_COLOR, W_INSTANCE = 0.74, 0.06, 0.06, 0.14   # squared weights
RESCAN_COS = 0.97       # a persisting object's embedding in a rescan
TWIN_COS = 0.985        # symmetric-room twins


def _key(*parts) -> int:
    return zlib.crc32("|".join(str(p) for p in parts).encode()) & 0x7FFFFFFF


def _unit(seed: int, *tag) -> np.ndarray:
    v = np.random.default_rng([seed, _key(*tag)]).standard_normal(EMBED_DIM)
    return v / np.linalg.norm(v)


def _perturb(e: np.ndarray, cos: float, seed: int, *tag) -> np.ndarray:
    """A unit vector at cosine ~cos from unit vector e."""
    n = _unit(seed, "perturb", *tag)
    n = n - n.dot(e) * e
    n /= np.linalg.norm(n)
    return cos * e + np.sqrt(1 - cos * cos) * n


def object_embedding(label: str, color_name: str, instance_key: str, seed: int) -> np.ndarray:
    """(D,) float32 unit embedding. instance_key identifies the physical object (e.g. "studio/17")."""
    e = (np.sqrt(W_CLASS) * _unit(seed, "class", label)
         + np.sqrt(W_SUPER) * _unit(seed, "super", supercategory(label))
         + np.sqrt(W_COLOR) * _unit(seed, "color", color_name or "none")
         + np.sqrt(W_INSTANCE) * _unit(seed, "instance", instance_key))
    return (e / np.linalg.norm(e)).astype(np.float32)


def scene_embeddings(spec, seed: int) -> dict[int, np.ndarray]:
    """Embeddings of all map objects of a layout, by instance id."""
    base_scene = spec.rescan_of or spec.name
    out: dict[int, np.ndarray] = {}
    for p in spec.placements:
        if p.instance_id <= 0:
            continue
        src = p.twin_of or p.instance_id
        e = object_embedding(p.label, p.color_name, f"{base_scene}/{src}", seed).astype(np.float64)
        if p.twin_of:
            e = _perturb(e, TWIN_COS, seed, spec.name, "twin", p.instance_id)
        if spec.rescan_of:
            e = _perturb(e, RESCAN_COS, seed, spec.name, "rescan", p.instance_id)
        out[p.instance_id] = (e / np.linalg.norm(e)).astype(np.float32)
    return out
