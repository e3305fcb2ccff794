"""Ground-truth label images: :class:`LabelProjector` ray-casts the labelled mesh (majority label
per face) at every pixel of a frame from its GT pose (the per-pixel counterpart of ScanNet's
``gt_patch_anno``).
"""

from __future__ import annotations

import numpy as np

from sg2loc.core.geometry import Intrinsics, ray_bundle
from sg2loc.core.raycast import Mesh, RayCaster
from .mesh_ops import face_majority


class LabelProjector:
    """Per-pixel instance ids of the labelled mesh seen from a pose (0 = unlabelled/none).

    One Embree geometry per label (faces get the label of at least two of their vertices), so
    unlabelled surfaces still occlude. This is the per-pixel counterpart of ScanNet's
    ``gt_patch_anno`` / 3RScan's ``gt_projection/obj_id`` (computed without JPEG loss;
    docs/reference.md). The simulated encoder derives its patch labels from these images.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, vertex_ids: np.ndarray, threads: int = 2):
        fl = face_majority(np.asarray(faces, np.int64), np.asarray(vertex_ids))
        self.labels = np.unique(fl)
        V = np.asarray(vertices, np.float32)
        meshes = []
        for lab in self.labels:
            f = np.asarray(faces, np.int64)[fl == lab]
            used, inv = np.unique(f.ravel(), return_inverse=True)
            meshes.append(Mesh(V[used], inv.reshape(-1, 3).astype(np.int32), np.zeros((len(used), 3), np.uint8)))
        self.caster = RayCaster(meshes, threads=threads)

    def render(self, world_from_cam: np.ndarray, intr: Intrinsics) -> np.ndarray:
        """(N, 4, 4) or (4, 4) poses -> (N, H, W) or (H, W) int32 label images."""
        T = np.asarray(world_from_cam, np.float32)
        single = T.ndim == 2
        T = T.reshape(-1, 4, 4)
        b = ray_bundle(intr, 1, (1, 1))
        hits = self.caster.cast(T, b, rgb=False)
        lab = np.where(hits.mesh_index >= 0, self.labels[np.maximum(hits.mesh_index, 0)], 0)
        out = lab.reshape(len(T), intr.height, intr.width).astype(np.int32)
        return out[0] if single else out

    def close(self):
        self.caster.close()
