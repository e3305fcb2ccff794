"""The detailed model of a room: every part of every object (map objects and clutter) as its own
ray-casting mesh in the world frame, with material, texture frame and baked ambient occlusion.

This is what query images are rendered from. The coarse map (coarse.py) is derived from it.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import trimesh
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from sg2loc.core.raycast import Mesh
from . import furniture as F
from .layouts import Placement, RoomSpec
from .materials import MATERIAL_INDEX
from .primitives import Part, rz, translate

DETAIL_EDGE = 0.12      # max triangle edge of the detailed meshes (m): AO and depth detail live here
AO_RAYS = 6             # hemisphere samples per face (x2 sides; vertices average ~6 faces) for the baked ambient occlusion
AO_DISTANCE = 0.6       # occluders farther than this do not darken (m)
NO_SHADOW_MATERIALS = ("glass",)  # light "comes through" windows: panes never block shadow rays


@dataclass
class DetailedObject:
    placement: Placement
    world_from_object: np.ndarray   # (4, 4)
    parts: list[Part]               # world frame; part.tex_from_object is tex_from_world here


@dataclass
class DetailedModel:
    spec: RoomSpec
    objects: list[DetailedObject]
    meshes: list[Mesh]              # one per part; colors = round(255 * sqrt(albedo * AO)) (gamma-2 code)
    part_object: np.ndarray         # (P,) int32 index into objects
    part_instance: np.ndarray       # (P,) int32 instance id, 0 = clutter
    part_material: np.ndarray       # (P,) int32 index into materials.MATERIALS
    part_seed: np.ndarray           # (P,) int64 texture seed
    part_tex_from_world: np.ndarray  # (P, 3, 4) float32

    @property
    def n_parts(self) -> int:
        return len(self.meshes)

    def instance_lut(self) -> np.ndarray:
        """(P + 1,) int32: mesh index + 1 -> instance id (index 0 = miss -> 0)."""
        return np.concatenate([[0], self.part_instance]).astype(np.int32)


def object_transform(p: Placement) -> np.ndarray:
    return translate((p.x, p.y, p.z)) @ rz(p.yaw)


def _stable_seed(*keys) -> int:
    return zlib.crc32(repr(keys).encode()) & 0x7FFFFFFF


def _subdivide(m: trimesh.Trimesh, edge: float) -> trimesh.Trimesh:
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=edge, max_iter=10)
    return trimesh.Trimesh(v, f, process=False)


def _bake_ao(meshes: list[trimesh.Trimesh], materials: list[str], seed: int) -> list[np.ndarray]:
    """Per-vertex ambient occlusion in [0, 1] (1 = open), from cosine-weighted hemisphere rays cast at
    face centroids and averaged onto vertices. Gives contact shadows and dark corners that a coarse,
    unlit map does not have."""
    scene = rtcs.EmbreeScene()
    for m in meshes:
        TriangleMesh(scene, m.vertices.astype(np.float32), m.faces.astype(np.int32))
    rng = np.random.default_rng([seed, 17])
    u1 = rng.random(AO_RAYS)
    u2 = rng.random(AO_RAYS)
    r = np.sqrt(u1)
    local = np.stack([r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2), np.sqrt(1 - u1)], 1)  # (K, 3)
    out = []
    for m, mat in zip(meshes, materials):
        c = m.triangles_center
        n = m.face_normals
        # consistent orthonormal frame per face
        a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        t0 = np.cross(n, a)
        t0 /= np.linalg.norm(t0, axis=1, keepdims=True)
        b0 = np.cross(n, t0)
        # a random spin per face decorrelates the few samples between neighbouring faces
        spin = rng.uniform(0, 2 * np.pi, (len(c), 1))
        t = np.cos(spin) * t0 + np.sin(spin) * b0
        b = np.cross(n, t)
        occ = np.zeros(len(c))
        for sgn in (1.0, -1.0):  # both sides: our primitives are not all consistently oriented
            nn = n * sgn
            d = (local[None, :, 0:1] * t[:, None] + local[None, :, 1:2] * (b[:, None] * sgn)
                 + local[None, :, 2:3] * nn[:, None])
            o = np.repeat(c + nn * 2e-3, AO_RAYS, axis=0).astype(np.float32)
            dd = d.reshape(-1, 3).astype(np.float32)
            res = scene.run(o, dd, dists=np.full(len(o), AO_DISTANCE, np.float32), output=1)
            hit = res["geomID"] >= 0
            w = np.where(hit, 1.0 - res["tfar"] / AO_DISTANCE, 0.0)  # near occluders darken more
            occ_s = w.reshape(len(c), AO_RAYS).mean(1)
            occ = occ_s if sgn > 0 else np.minimum(occ, occ_s)  # the open side is the visible side
        face_ao = 1.0 - occ
        vao = np.zeros(len(m.vertices))
        cnt = np.zeros(len(m.vertices))
        area = m.area_faces
        for k in range(3):
            np.add.at(vao, m.faces[:, k], face_ao * area)
            np.add.at(cnt, m.faces[:, k], area)
        out.append(vao / np.maximum(cnt, 1e-12))
    return out


def build_detailed_model(spec: RoomSpec, edge: float = DETAIL_EDGE) -> DetailedModel:
    objects: list[DetailedObject] = []
    tri: list[trimesh.Trimesh] = []
    mats: list[str] = []
    colors: list[np.ndarray] = []
    p_obj, p_inst, p_mat, p_seed, p_tex = [], [], [], [], []
    for oi, pl in enumerate(spec.placements):
        T = object_transform(pl)
        parts = [p.transformed(T) for p in F.build(pl.kind, pl.params)]
        objects.append(DetailedObject(pl, T, parts))
        key = pl.twin_of or pl.instance_id or -(oi + 1)  # twins share texture seeds: exact copies
        for pi, part in enumerate(parts):
            # small parts get finer edges, so every object is far denser than its coarse map mesh
            m = _subdivide(part.mesh, min(edge, max(0.02, float(part.mesh.extents.max()) / 6)))
            tri.append(m)
            mats.append(part.material)
            colors.append(np.broadcast_to(np.asarray(part.color, np.float64), (len(m.vertices), 3)))
            p_obj.append(oi)
            p_inst.append(pl.instance_id)
            p_mat.append(MATERIAL_INDEX[part.material])
            p_seed.append(_stable_seed(spec.texture_seed, key, pi) % 100_000)
            p_tex.append(part.tex_from_object[:3, :4])
    ao = _bake_ao(tri, mats, spec.texture_seed)
    meshes = []
    for m, col, a, mat in zip(tri, colors, ao, mats):
        a_eff = 0.3 + 0.7 * a
        if mat.startswith("lampshade") or mat == "glass":
            a_eff = np.ones_like(a)
        lin = np.clip(col * a_eff[:, None], 0, 1)
        meshes.append(Mesh(m.vertices.astype(np.float32), m.faces.astype(np.int32),
                           np.round(255 * np.sqrt(lin)).astype(np.uint8)))
    return DetailedModel(spec, objects, meshes, np.array(p_obj, np.int32), np.array(p_inst, np.int32),
                         np.array(p_mat, np.int32), np.array(p_seed, np.int64),
                         np.array(p_tex, np.float32))


def transform_model(model: DetailedModel, T: np.ndarray) -> DetailedModel:
    """The same model expressed in another frame: new_from_old = T (4, 4), rigid."""
    T = np.asarray(T, np.float64)
    Tinv = np.linalg.inv(T)
    meshes = [Mesh((m.vertices.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32), m.faces, m.colors)
              for m in model.meshes]
    tex = np.einsum("pij,jk->pik", np.concatenate(
        [model.part_tex_from_world, np.tile([[[0, 0, 0, 1]]], (model.n_parts, 1, 1))], 1).astype(np.float64),
        Tinv)[:, :3, :].astype(np.float32)
    objs = []
    for o in model.objects:
        parts = []
        for p in o.parts:
            mm = p.mesh.copy()
            mm.apply_transform(T)
            parts.append(Part(mm, p.material, p.color, p.tex_from_object @ Tinv, p.coarse))
        objs.append(DetailedObject(o.placement, T @ o.world_from_object, parts))
    return DetailedModel(model.spec, objs, meshes, model.part_object, model.part_instance, model.part_material,
                         model.part_seed, tex)
