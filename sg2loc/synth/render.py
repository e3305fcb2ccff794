"""Rendering of query frames from the detailed model (RGB, sensor depth, instance labels), and of
map views from the coarse scene graph (for sanity previews).

Shading: textured albedo (per-pixel procedural texture x baked AO) lit by a sky-like ambient term
and the room's point lights with ray-cast shadows and Blinn-Phong highlights; emissive window
glass and lamp shades. The flat, unlit coarse map cannot reproduce any of that, on purpose.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from sg2loc.core.geometry import Intrinsics, ray_bundle
from sg2loc.core.raycast import RayCaster
from . import materials as MAT
from . import sensors
from .model import NO_SHADOW_MATERIALS, DetailedModel

_EMISSIVE = np.array([m.emissive for m in MAT.MATERIALS], np.float32)
_SPEC = np.array([m.specular for m in MAT.MATERIALS], np.float32)
_SHINE = np.array([m.shininess for m in MAT.MATERIALS], np.float32)
_DROPOUT = np.array([m.depth_dropout for m in MAT.MATERIALS], np.float32)


@dataclass
class FrameRender:
    rgb: np.ndarray         # (H, W, 3) uint8 RGB
    depth_mm: np.ndarray    # (h, w) uint16, 0 = invalid
    labels: np.ndarray      # (H, W) int32 instance ids, 0 = no map object
    exposure: float


class Renderer:
    """Renders one room's detailed model. Thread-safe per call (casts on the calling thread)."""

    def __init__(self, model: DetailedModel, rgb_intr: Intrinsics, depth_intr: Intrinsics):
        self.model = model
        self.caster = RayCaster(model.meshes, threads=1)
        self.rgb_bundle = ray_bundle(rgb_intr, 1)
        self.depth_bundle = ray_bundle(depth_intr, 1)
        self.rgb_intr, self.depth_intr = rgb_intr, depth_intr
        # occlusion-only scene for shadow rays: everything but window panes
        self._occ = rtcs.EmbreeScene()
        no_shadow = {MAT.MATERIAL_INDEX[m] for m in NO_SHADOW_MATERIALS}
        for m, mat in zip(model.meshes, model.part_material):
            if int(mat) in no_shadow:
                continue
            TriangleMesh(self._occ, m.vertices, m.faces)
        self._occ.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32))
        self.instance_lut = model.instance_lut()

    # ------------------------------------------------------------------------------------
    def radiance(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear radiance (R, 3) and mesh index (R,) for the RGB bundle from pose (4, 4)."""
        model, spec = self.model, self.model.spec
        hits = self.caster.cast_chunk(pose[None], self.rgb_bundle, rgb=True, normals=True)
        mi = hits.mesh_index[0]
        hit = mi >= 0
        R = pose[:3, :3].astype(np.float32)
        o = pose[:3, 3].astype(np.float32)
        dc = self.rgb_bundle.dirs_cam
        # world ray directions, component-wise ((N,3) @ (3,3) matmul is slow in numpy)
        dx = dc[:, 0] * R[0, 0] + dc[:, 1] * R[0, 1] + dc[:, 2] * R[0, 2]
        dy = dc[:, 0] * R[1, 0] + dc[:, 1] * R[1, 1] + dc[:, 2] * R[1, 2]
        dz = dc[:, 0] * R[2, 0] + dc[:, 1] * R[2, 1] + dc[:, 2] * R[2, 2]
        rr = np.where(hit, hits.range[0], 0.0).astype(np.float32)
        px, py, pz = o[0] + dx * rr, o[1] + dy * rr, o[2] + dz * rr
        p = np.stack([px, py, pz], 1)
        n = hits.normal[0]
        nx, ny, nz = (np.ascontiguousarray(n[:, i]) for i in range(3))
        base = hits.rgb[0] ** 2  # vertex colours are sqrt-encoded (albedo x AO)
        # texture coordinates: group pixels by part (one 3x4 transform each), then by material
        order = np.argsort(mi, kind="stable")
        mis = mi[order]
        bounds = np.flatnonzero(np.diff(mis)) + 1
        starts = np.concatenate([[0], bounds])
        stops = np.concatenate([bounds, [len(mis)]])
        loc = np.empty_like(p)
        for a, b in zip(starts, stops):
            k = mis[a]
            if k < 0:
                continue
            idx = order[a:b]
            M = model.part_tex_from_world[k]
            q = p[idx]
            loc[idx] = q @ M[:, :3].T + M[:, 3]
        mat = np.where(hit, model.part_material[np.maximum(mi, 0)], -1)
        alb = np.zeros_like(base)
        for k in np.unique(mat[hit]):
            sel = np.nonzero(mat == k)[0]
            alb[sel] = MAT.albedo(MAT.MATERIALS[k].name, loc[sel], p[sel], base[sel], model.part_seed[mi[sel]])
        # lighting: 1-D component arrays (reductions over a length-3 axis are slow in numpy)
        amb = np.asarray(spec.ambient, np.float32)
        a0 = 0.75 + 0.25 * np.abs(nz) + 0.15 * nz
        Er, Eg, Eb = a0 * amb[0], a0 * amb[1], a0 * amb[2]
        m0 = np.maximum(mat, 0)
        ks = _SPEC[m0] * hit
        g = np.nonzero(ks > 0)[0]           # glossy pixels get highlights
        ks_g, sh_g = ks[g], _SHINE[m0[g]]
        Sr = np.zeros(len(g), np.float32)
        Sg, Sb = Sr.copy(), Sr.copy()
        eps = np.float32(2e-3)
        origin = np.stack([px + nx * eps, py + ny * eps, pz + nz * eps], 1)
        for L in spec.lights:
            lp = np.asarray(L.position, np.float32)
            lx, ly, lz = lp[0] - px, lp[1] - py, lp[2] - pz
            dist2 = lx * lx + ly * ly + lz * lz
            inv = np.reciprocal(np.sqrt(np.maximum(dist2, np.float32(1e-12))))
            lx *= inv
            ly *= inv
            lz *= inv
            ndl = nx * lx + ny * ly + nz * lz
            np.maximum(ndl, 0.0, out=ndl)
            ndl *= hit
            if L.shadows:
                cand = np.nonzero(ndl)[0]
                if len(cand):
                    dirs = np.stack([lx[cand], ly[cand], lz[cand]], 1)
                    far = (np.sqrt(dist2[cand]) - np.float32(0.08)).astype(np.float32)
                    res = self._occ.run(origin[cand], dirs, dists=far, query="OCCLUDED")
                    ndl[cand[res >= 0]] = 0.0  # OCCLUDED answers geomID >= 0 when blocked
            w = ndl / (dist2 + np.float32(L.radius ** 2 + 0.05))
            if L.direction is not None:  # window-like: light leaves into the room, not along the wall
                dv = np.asarray(L.direction, np.float32)
                dv = dv / np.linalg.norm(dv)
                w *= np.maximum(-(lx * dv[0] + ly * dv[1] + lz * dv[2]), 0.0) * np.float32(1.6)
            c = np.asarray(L.color, np.float32)
            Er += w * c[0]
            Eg += w * c[1]
            Eb += w * c[2]
            if len(g):
                hx, hy, hz = lx[g] - dx[g], ly[g] - dy[g], lz[g] - dz[g]
                hn = np.reciprocal(np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), np.float32(1e-6)))
                ndh = np.maximum((nx[g] * hx + ny[g] * hy + nz[g] * hz) * hn, 0.0)
                s_ = w[g] * ks_g * ndh ** sh_g
                Sr += s_ * c[0]
                Sg += s_ * c[1]
                Sb += s_ * c[2]
        rad = alb * np.stack([Er, Eg, Eb], 1)
        if len(g):
            rad[g] += np.stack([Sr, Sg, Sb], 1)
        em = _EMISSIVE[m0] * hit
        e = np.nonzero(em > 0)[0]
        rad[e] = alb[e] * em[e, None]
        rad[~hit] = 0.0
        return rad.astype(np.float32), mi

    def render(self, pose: np.ndarray, rng: np.random.Generator, exposure: float | None = None) -> FrameRender:
        """One query frame. pose: world_from_cam (4, 4). exposure: previous frame's (auto-exposure)."""
        pose = np.asarray(pose, np.float32)
        H, W = self.rgb_intr.height, self.rgb_intr.width
        rad, mi = self.radiance(pose)
        labels = self.instance_lut[mi + 1].reshape(H, W)
        rad = rad.reshape(H, W, 3)
        exp = sensors.auto_exposure(rad, exposure)
        rgb = sensors.camera_image(rad, exp, self.model.spec.white_balance, rng)
        depth = self.render_depth(pose, rng)
        return FrameRender(rgb, depth, labels, exp)

    def render_depth(self, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        b = self.depth_bundle
        hits = self.caster.cast_chunk(np.asarray(pose, np.float32)[None], b, rgb=False, normals=True)
        mi = hits.mesh_index[0]
        z = hits.range[0] * b.z_factor
        R = np.asarray(pose, np.float32)[:3, :3]
        d = b.dirs_cam @ R.T
        cos = np.abs(np.sum(hits.normal[0] * d, 1))
        drop = np.where(mi >= 0, _DROPOUT[self.model.part_material[np.maximum(mi, 0)]], 1.0)
        h, w = self.depth_intr.height, self.depth_intr.width
        return sensors.sensor_depth(z.reshape(h, w), cos.reshape(h, w), drop.reshape(h, w), rng)

    def ideal_depth(self, pose: np.ndarray) -> np.ndarray:
        """Noise-free Z-depth (h, w) float32 metres at the depth intrinsics (inf on a miss)."""
        b = self.depth_bundle
        hits = self.caster.cast_chunk(np.asarray(pose, np.float32)[None], b, rgb=False)
        return (hits.range[0] * b.z_factor).reshape(self.depth_intr.height, self.depth_intr.width)


def render_map_view(caster: RayCaster, instance_ids: np.ndarray, pose: np.ndarray, intr: Intrinsics
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat-colour RGB (H, W, 3) uint8, Z-depth (H, W) float32 and instance ids (H, W) int32 of a
    coarse map (RayCaster over SceneGraph objects; instance_ids (O,) per mesh) at pose."""
    b = ray_bundle(intr, 1)
    hits = caster.cast_chunk(np.asarray(pose, np.float32)[None], b, rgb=True)
    mi = hits.mesh_index[0]
    rgb = np.clip(np.round(hits.rgb[0] * 255), 0, 255).astype(np.uint8).reshape(intr.height, intr.width, 3)
    z = (hits.range[0] * b.z_factor).reshape(intr.height, intr.width)
    ids = np.where(mi >= 0, np.asarray(instance_ids)[np.maximum(mi, 0)], 0).reshape(intr.height, intr.width)
    return rgb, z, ids.astype(np.int32)
