"""Small text formats of the datasets: 4x4 matrices and pose checks, ScanNet's label table.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .common import DatasetError


def read_matrix(path: str | Path, shape=(4, 4)) -> np.ndarray:
    """A whitespace-separated matrix file (e.g. ScanNet ``pose/<i>.txt``, 3RScan ``pose.txt``).
    Non-finite values are kept (callers check with :func:`pose_is_valid`)."""
    path = Path(path)
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not a matrix file ({e})") from None
    n = int(np.prod(shape))
    if vals.size < n:
        raise DatasetError(f"{path}: expected {n} numbers, found {vals.size}")
    return vals[:n].reshape(shape)


def pose_is_valid(T: np.ndarray, tol: float = 1e-2) -> bool:
    """Finite, rotation block orthonormal with det +1, last row (0, 0, 0, 1). ScanNet marks
    frames without tracking with ``-inf`` (reference: ``isPoseValid``, whose orthogonality check
    is broken; docs/reference.md, B15)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=tol) or abs(np.linalg.det(R) - 1.0) > tol:
        return False
    return bool(np.allclose(T[3], [0, 0, 0, 1], atol=1e-6))


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """The nearest rigid transform (text poses carry ~1e-6 rounding)."""
    T = np.array(T, np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    T[3] = (0, 0, 0, 1)
    return T


def read_label_tsv(path: str | Path) -> dict[str, tuple[int, str]]:
    """ScanNet ``scannet(v2)-labels.combined.tsv``: raw category -> (nyu40 id, nyu40 class).

    v1 files name the raw column ``category``, v2 files ``raw_category``; both are indexed.
    """
    path = Path(path)
    lines = path.read_text(errors="replace").splitlines()
    if not lines:
        raise DatasetError(f"{path}: empty label table")
    head = lines[0].split("\t")
    try:
        i_nyu, i_cls = head.index("nyu40id"), head.index("nyu40class")
    except ValueError:
        raise DatasetError(f"{path}: no nyu40id/nyu40class columns") from None
    keys = [head.index(k) for k in ("raw_category", "category") if k in head]
    out: dict[str, tuple[int, str]] = {}
    for ln in lines[1:]:
        t = ln.split("\t")
        if len(t) <= max(i_nyu, i_cls):
            continue
        try:
            nid = int(t[i_nyu])
        except ValueError:
            continue
        for k in keys:
            if k < len(t) and t[k] and t[k] not in out:
                out[t[k]] = (nid, t[i_cls])
    return out
