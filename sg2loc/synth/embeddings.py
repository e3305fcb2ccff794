"""The sample scenes' object embeddings (the scheme: sg2loc/sim/object_embeddings.py).

Rescans keep an object's embedding up to small noise; the symmetric room's twins share theirs up
to even smaller noise (that is what makes the room ambiguous).
"""
from __future__ import annotations

import numpy as np

from sg2loc.sim.object_embeddings import RESCAN_COS, TWIN_COS, object_embedding, perturb, unit_vector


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
            e = perturb(e, TWIN_COS, unit_vector(seed, "perturb", spec.name, "twin", p.instance_id))
        if spec.rescan_of:
            e = perturb(e, RESCAN_COS, unit_vector(seed, "perturb", spec.name, "rescan", p.instance_id))
        out[p.instance_id] = (e / np.linalg.norm(e)).astype(np.float32)
    return out
