"""Simulated object embeddings with the structure of SceneGraphLoc's (D = 400), for maps that
carry no real ones: the sample scenes (synth/) and imported scans (datasets/).

Same-class objects are close (two chairs: cosine ~0.8-0.86), different classes nearly orthogonal
(|cos| ~0.05), related classes (chair ~ sofa) slightly similar, same colour a little closer:

    e = normalise(a * class + b * supercategory + c * colour + d * instance),  a^2+b^2+c^2+d^2 = 1

Each component is a seeded random unit vector (random vectors in 400-D are nearly orthogonal).
An object re-observed in a rescan keeps its embedding up to small noise (cosine RESCAN_COS);
the symmetric sample room's twins share theirs up to even smaller noise (TWIN_COS).
"""
from __future__ import annotations

import zlib

import numpy as np

from .vocabulary import nyu40_supercategory, supercategory

EMBED_DIM = 400
W_CLASS, W_SUPER, W_COLOR, W_INSTANCE = 0.74, 0.06, 0.06, 0.14   # squared weights
RESCAN_COS = 0.97       # a persisting object's embedding in a rescan
TWIN_COS = 0.985        # symmetric-room twins


def _key(*parts) -> int:
    return zlib.crc32("|".join(str(p) for p in parts).encode()) & 0x7FFFFFFF


def unit_vector(seed: int, *tag) -> np.ndarray:
    """(D,) float64 seeded random unit vector, one per (seed, tag)."""
    v = np.random.default_rng([seed, _key(*tag)]).standard_normal(EMBED_DIM)
    return v / np.linalg.norm(v)


def perturb(e: np.ndarray, cos: float, direction: np.ndarray) -> np.ndarray:
    """A vector at cosine ``cos`` from unit vector ``e``, towards the part of the unit vector
    ``direction`` orthogonal to ``e``. (D,) float64."""
    n = direction - direction.dot(e) * e
    n /= np.linalg.norm(n)
    return cos * e + np.sqrt(1 - cos * cos) * n


def _components(seed: int, label: str, supercat: str, color_name: str, instance_key: str) -> np.ndarray:
    """The weighted sum of the four components, not normalised. (D,) float64."""
    return (np.sqrt(W_CLASS) * unit_vector(seed, "class", label)
            + np.sqrt(W_SUPER) * unit_vector(seed, "super", supercat)
            + np.sqrt(W_COLOR) * unit_vector(seed, "color", color_name)
            + np.sqrt(W_INSTANCE) * unit_vector(seed, "instance", instance_key))


def object_embedding(label: str, color_name: str, instance_key: str, seed: int) -> np.ndarray:
    """(D,) float32 unit embedding of a sample-scene object (vocabulary.CLASS_TABLE labels).
    instance_key identifies the physical object (e.g. "studio/17")."""
    e = _components(seed, label, supercategory(label), color_name or "none", instance_key)
    return (e / np.linalg.norm(e)).astype(np.float32)


def scanned_object_embedding(label: str, instance_key: str, seed: int,
                             rescan_key: str | None = None) -> np.ndarray:
    """(D,) float32 unit embedding of an imported object (NYU40 label, no colour name).

    ``rescan_key`` (a rescan's name) perturbs the vector to cosine ~RESCAN_COS, as an object
    re-observed in another scan."""
    e = _components(seed, label, nyu40_supercategory(label), "none", instance_key)
    e /= np.linalg.norm(e)
    if rescan_key is not None:
        e = perturb(e, RESCAN_COS, unit_vector(seed, "rescan", rescan_key, instance_key))
    return (e / np.linalg.norm(e)).astype(np.float32)
