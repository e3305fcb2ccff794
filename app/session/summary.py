"""JSON-ready views of snapshots: the scalar summary and the encoder's per-patch confidence."""

from __future__ import annotations

from typing import Any

import numpy as np

from sg2loc.core.localizer import Snapshot


def _f(x) -> float | None:
    return None if x is None else float(x)


def _pose(T) -> list | None:
    return None if T is None else np.asarray(T, float).round(6).tolist()


def snapshot_summary(s: Snapshot, encoder: dict | None = None) -> dict:
    """The scalar part of a snapshot, JSON-ready; ``encoder``: what produced it (encoder_info:
    kind, title, the learned weights' map and key), None when not known."""
    return {
        "encoder": encoder,
        "step": int(s.step), "round": int(s.round), "n_rounds": int(s.n_rounds), "frame": int(s.frame),
        "phase": s.phase, "stride": int(s.stride), "n_particles": int(s.n_particles),
        "ess": float(s.ess), "entropy": float(s.entropy),
        "mle_pose": _pose(s.mle_pose), "gt_pose": _pose(s.gt_pose),
        "pos_error": _f(s.pos_error), "rot_error": _f(s.rot_error),
        "kld_bins": None if s.kld_bins is None else int(s.kld_bins),
        "timings": {k: float(v) for k, v in s.timings.items()},
    }


def encoder_label(info: dict | None) -> str:
    """A snapshot's encoder in words: its title and, for the learned one, its networks and the
    start of its key ("learned (from pixels), 2 networks, key 1a2b3c4d+…"); "unknown" if None."""
    if not info:
        return "encoder unknown"
    out = info.get("title") or info.get("kind", "?")
    n = info.get("networks")
    if n and int(n) > 1:
        out += f", {int(n)} networks"
    if info.get("key"):
        k = str(info["key"])
        out += f", key {k[:8]}" + ("+…" if "+" in k else "")
    return out


def encoders_label(session: Any, snaps: list) -> str:
    """The encoders that produced ``snaps`` in order, each once ("A → B" after a swap)."""
    seen: list[str] = []
    for sn in snaps:
        lab = encoder_label(session.snapshot_encoder(sn))
        if not seen or seen[-1] != lab:
            seen.append(lab)
    return " → ".join(seen) if seen else encoder_label(session.current_encoder())


def predicted_confidence(session: Any, snap: Snapshot) -> np.ndarray | None:
    """(rows, cols) float32: the encoder's top object probability per patch of ``snap``'s frame
    (the learned encoder reports it), or None when the encoder has none or the snapshot's
    predicted labels came from another encoder than the current one (swapped since).
    ``session``: a Session (only its current ``loc`` is read)."""
    if snap.predicted_labels is None or snap.frame < 0:
        return None
    loc = session.loc
    try:
        emb = loc.embeddings(int(snap.frame))
    except Exception:  # noqa: BLE001 - a teleported or re-opened window: nothing to show
        return None
    if emb.confidence is None or emb.pred_index is None:
        return None
    pred = np.asarray(snap.predicted_labels)
    ids = loc.scene.instance_ids
    mine = np.where(emb.pred_index >= 0, ids[np.maximum(emb.pred_index, 0)], 0)
    if mine.size != pred.size or not np.array_equal(mine.reshape(pred.shape), pred):
        return None
    return np.where(emb.pred_index >= 0, emb.confidence, 0.0).astype(np.float32).reshape(pred.shape)
