"""Hand-held camera trajectories through the free space of a room.

A person walks between random waypoints along clearance-aware shortest paths (smoothed), holding
the camera at head height: varying speed, a heading that mostly follows the path but pans and
looks into the room, a few degrees of pitch and roll. Everything is a deterministic function of
the model and an explicit Generator.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from sg2loc.core.geometry import pose_from_state, tilt_matrix
from .model import DetailedModel

CELL = 0.05               # occupancy grid resolution (m)
MIN_CLEARANCE = 0.35      # camera to any surface (m), checked in 3D
PATH_CLEARANCE = 0.42     # planar camera clearance from tall obstacles the walking path keeps (m)
BODY_CLEARANCE = 0.27     # planar clearance from low obstacles (shoulder room) (m)
HEIGHT_RANGE = (1.42, 1.88)
IGNORE_LABELS = ("floor", "ceiling", "rug", "wall")  # walls are the grid border; rugs are walkable
OVERHEAD_Z = 2.1          # parts entirely above this (pendant lamps) do not block walking


@dataclass
class Trajectory:
    world_from_cam: np.ndarray   # (T, 4, 4) float32
    xyz: np.ndarray              # (T, 3) float64
    yaw: np.ndarray              # (T,) heading of the optical axis (rad)
    pitch: np.ndarray            # (T,) rad, positive looks up
    roll: np.ndarray             # (T,) rad


@dataclass
class FreeSpace:
    origin: np.ndarray           # (2,) world xy of cell (0, 0) centre
    clearance: np.ndarray        # (H, W) float32 metres to the nearest obstacle footprint or wall
    cell: float = CELL

    def to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world xy -> (N, 2) fractional (row, col)."""
        q = (np.asarray(xy, float) - self.origin) / self.cell
        return np.stack([q[:, 1], q[:, 0]], 1)

    def to_world(self, rc: np.ndarray) -> np.ndarray:
        rc = np.asarray(rc, float)
        return np.stack([rc[:, 1], rc[:, 0]], 1) * self.cell + self.origin

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        rc = self.to_cell(xy)
        return ndimage.map_coordinates(self.clearance, rc.T, order=1, mode="constant", cval=0.0)


def free_space(model: DetailedModel) -> FreeSpace:
    """Planar clearance map for walking with a camera at head height.

    Two footprints: everything below OVERHEAD_Z (the body must not bump into it, shoulder room
    BODY_CLEARANCE) and everything reaching up to near camera height (the camera must keep
    PATH_CLEARANCE). The map holds min(low + PATH_CLEARANCE - BODY_CLEARANCE, high), so one
    threshold (PATH_CLEARANCE) tests both. Walls count as high obstacles.
    """
    spec = model.spec
    W = int(np.ceil(spec.sx / CELL))
    H = int(np.ceil(spec.sy / CELL))
    low = np.zeros((H + 2, W + 2), np.uint8)   # one ring of border cells = the walls
    low[0, :] = low[-1, :] = 1
    low[:, 0] = low[:, -1] = 1
    high = low.copy()
    origin = np.array([-CELL / 2, -CELL / 2])  # cell (1, 1) centre at (CELL/2, CELL/2)
    for o in model.objects:
        if o.placement.label in IGNORE_LABELS:
            continue
        for p in o.parts:
            v = p.mesh.vertices
            if v[:, 2].min() > OVERHEAD_Z:
                continue
            hull = cv2.convexHull(((v[:, :2] - origin) / CELL * 16).astype(np.int32))
            cv2.fillConvexPoly(low, hull, 1, lineType=cv2.LINE_8, shift=4)
            if v[:, 2].max() > HEIGHT_RANGE[0] - MIN_CLEARANCE:
                cv2.fillConvexPoly(high, hull, 1, lineType=cv2.LINE_8, shift=4)
    c_low = ndimage.distance_transform_edt(low == 0) * CELL
    c_high = ndimage.distance_transform_edt(high == 0) * CELL
    clearance = np.minimum(c_low + (PATH_CLEARANCE - BODY_CLEARANCE), c_high).astype(np.float32)
    return FreeSpace(origin, clearance)


def surface_tree(model: DetailedModel, spacing: float = 0.03, seed: int = 0) -> cKDTree:
    """KD-tree over dense surface samples of the whole detailed model (for 3-D clearance)."""
    rng = np.random.default_rng([seed, 5])
    pts = []
    for m in model.meshes:
        v = m.vertices.astype(np.float64)
        f = m.faces
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        n = np.maximum(1, np.ceil(area / spacing ** 2)).astype(np.int64)
        idx = np.repeat(np.arange(len(f)), n)
        a, b = rng.random((2, len(idx)))
        flip = a + b > 1
        a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
        t = tri[idx]
        pts.append(t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0]))
        pts.append(v)
    return cKDTree(np.concatenate(pts))


def view_scene(model: DetailedModel):
    """Embree scene over the detailed model, for probing how far the camera can see."""
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh
    scene = rtcs.EmbreeScene()
    for m in model.meshes:
        TriangleMesh(scene, m.vertices, m.faces)
    return scene


def _view_depth(scene, xyz: np.ndarray, angles: np.ndarray, cap: float = 4.0) -> np.ndarray:
    """Mean free distance (capped) seen from each position over a fan of rays around each yaw.

    xyz (T, 3), angles (A,) -> (T, A). The fan spans the camera's horizontal field of view at two
    elevations, so a view that stares at a nearby wall scores low.
    """
    offs = np.radians(np.array([-25.0, -12.0, 0.0, 12.0, 25.0]))
    elev = np.radians(np.array([-10.0, 2.0]))
    a = angles[:, None, None] + offs[None, :, None] + 0 * elev[None, None, :]
    e = np.broadcast_to(elev[None, None, :], a.shape)
    d = np.stack([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)], -1).reshape(-1, 3)
    T, K = len(xyz), len(d)
    o = np.repeat(xyz, K, axis=0).astype(np.float32)
    dd = np.tile(d, (T, 1)).astype(np.float32)
    res = scene.run(o, dd, output=1)
    r = np.where(res["geomID"] >= 0, res["tfar"], cap)
    return np.minimum(r, cap).reshape(T, len(angles), -1).mean(-1)


def _grid_graph(mask: np.ndarray, clearance: np.ndarray) -> tuple[sparse.csr_matrix, np.ndarray]:
    """8-connected graph over True cells; edge cost = length * (1 + penalty near obstacles)."""
    H, W = mask.shape
    idx = np.full(mask.shape, -1, np.int64)
    idx[mask] = np.arange(mask.sum())
    pen = 1.0 + 1.5 * np.clip(0.9 - clearance, 0, None) / 0.9
    rows, cols, w = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r0, c0 = np.nonzero(mask[max(0, -dr):H - max(0, dr), max(0, -dc):W - max(0, dc)])
        r0 = r0 + max(0, -dr)
        c0 = c0 + max(0, -dc)
        r1, c1 = r0 + dr, c0 + dc
        ok = (c1 >= 0) & (c1 < W) & mask[r1, np.clip(c1, 0, W - 1)]
        r0, c0, r1, c1 = r0[ok], c0[ok], r1[ok], c1[ok]
        length = np.hypot(dr, dc)
        cost = length * 0.5 * (pen[r0, c0] + pen[r1, c1])
        rows.append(idx[r0, c0])
        cols.append(idx[r1, c1])
        w.append(cost)
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    n = int(mask.sum())
    g = sparse.coo_matrix((np.concatenate([w, w]), (np.concatenate([rows, cols]), np.concatenate([cols, rows]))),
                          shape=(n, n))
    return g.tocsr(), idx


def _smooth_series(rng: np.random.Generator, n: int, sigma_frames: float, amp: float) -> np.ndarray:
    """Zero-mean smooth random series (T,) with std ~amp."""
    # normalise by the stationary std (of the whole filtered series), not the slice's: a short
    # slice of a smooth series has a small std and would blow up
    full = ndimage.gaussian_filter1d(rng.normal(size=n + 200), sigma_frames, mode="wrap")
    s = full.std()
    return full[100:100 + n] / s * amp if s > 0 else full[100:100 + n]


def _walk_path(fs: FreeSpace, rng: np.random.Generator, length: float, start_far_from: list | None = None
               ) -> np.ndarray | None:
    """A smoothed walking path (K, 2) of at least `length` metres, sampled every 2 cm."""
    walk = fs.clearance >= PATH_CLEARANCE + 0.02
    lab, n = ndimage.label(walk)
    if n == 0:
        return None
    sizes = ndimage.sum(walk, lab, index=np.arange(1, n + 1))
    mask = lab == (1 + int(np.argmax(sizes)))
    g, idx = _grid_graph(mask, fs.clearance)
    cell_of_node = np.argwhere(idx >= 0)[np.argsort(idx[idx >= 0], kind="stable")]
    cand = np.argwhere(mask & (fs.clearance >= 0.5))
    if len(cand) < 10:
        cand = np.argwhere(mask)
    cand_xy = fs.to_world(cand)
    # start: away from previous sequences' starts, so sequences cover the room
    if start_far_from:
        d = np.min(np.linalg.norm(cand_xy[:, None] - np.asarray(start_far_from)[None], axis=2), axis=1)
        p = np.exp(d / 0.8)
        cur = int(rng.choice(len(cand), p=p / p.sum()))
    else:
        cur = int(rng.integers(len(cand)))
    pts = [cand_xy[cur]]
    total = 0.0
    for _ in range(30):
        d = np.linalg.norm(cand_xy - cand_xy[cur], axis=1)
        ok = np.nonzero((d > 1.3) & (d < 4.5))[0]
        if len(ok) == 0:
            ok = np.nonzero(d > 0.8)[0]
        nxt = int(ok[rng.integers(len(ok))])
        src = idx[tuple(cand[cur])]
        dst = idx[tuple(cand[nxt])]
        _, pred = dijkstra(g, indices=src, return_predecessors=True, min_only=False)
        if pred[dst] < 0 and dst != src:
            continue
        chain = [dst]
        while chain[-1] != src:
            chain.append(pred[chain[-1]])
        chain = chain[::-1][1:]
        seg = cell_of_node[chain]
        seg_xy = fs.to_world(seg)
        total += float(np.sum(np.linalg.norm(np.diff(np.vstack([pts[-1], seg_xy]), axis=0), axis=1)))
        pts.extend(seg_xy)
        cur = nxt
        if total > length + 1.0:
            break
    poly = np.asarray(pts)
    # resample every 2 cm, smooth (people cut corners), keep clearance
    seglen = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seglen)])
    keep = np.concatenate([[True], seglen > 1e-9])
    poly, s = poly[keep], s[keep]
    ss = np.arange(0, s[-1], 0.02)
    res = np.stack([np.interp(ss, s, poly[:, 0]), np.interp(ss, s, poly[:, 1])], 1)
    for sigma in (14.0, 9.0, 5.0, 2.0):
        sm = ndimage.gaussian_filter1d(res, sigma, axis=0, mode="nearest")
        if fs.clearance_at(sm).min() >= PATH_CLEARANCE:
            return sm
    return None


def plan_trajectory(model: DetailedModel, fs: FreeSpace, tree: cKDTree, rng: np.random.Generator,
                    n_frames: int = 32, start_far_from: list | None = None, max_tries: int = 40,
                    scene=None) -> Trajectory:
    """A hand-held trajectory of n_frames poses (world frame of the model).

    scene: a `view_scene(model)` (built here if not given) used to keep the camera from staring
    at a wall half a metre away: the heading is pulled toward directions with some depth.
    """
    scene = scene if scene is not None else view_scene(model)
    cand = np.radians(np.arange(0, 360, 10.0))
    spec = model.spec
    centre = np.array([spec.sx / 2, spec.sy / 2])
    for _ in range(max_tries):
        # speed: 0.1 .. 0.3 m per frame, smoothly varying
        step = np.clip(0.19 + _smooth_series(rng, n_frames - 1, 3.0, 0.055), 0.1, 0.3)
        need = float(step.sum())
        path = _walk_path(fs, rng, need, start_far_from)
        if path is None:
            continue
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        s = np.concatenate([[0], np.cumsum(seg)])
        if s[-1] < need + 0.3:
            continue
        off = float(rng.uniform(0, min(0.3, s[-1] - need)))
        sk = off + np.concatenate([[0], np.cumsum(step)])
        xy = np.stack([np.interp(sk, s, path[:, 0]), np.interp(sk, s, path[:, 1])], 1)
        ahead = np.stack([np.interp(sk + 0.25, s, path[:, 0]), np.interp(sk + 0.25, s, path[:, 1])], 1)
        behind = np.stack([np.interp(sk - 0.25, s, path[:, 0]), np.interp(sk - 0.25, s, path[:, 1])], 1)
        tangent = ahead - behind
        heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
        # look where you go, but look into the room and pan around
        to_c = centre - xy
        look_c = np.arctan2(to_c[:, 1], to_c[:, 0])
        bias = np.angle(np.exp(1j * (look_c - heading)))
        pan = _smooth_series(rng, n_frames, 2.5, np.radians(22))
        nominal = heading + 0.35 * bias + pan
        h0 = float(rng.uniform(1.5, 1.74))
        depth = _view_depth(scene, np.column_stack([xy, np.full(n_frames, h0)]), cand)  # (T, A)
        dev = np.angle(np.exp(1j * (cand[None, :] - nominal[:, None])))
        score = depth - 1.4 * (1.0 - np.cos(dev))
        best = np.argmax(score, axis=1)
        yaw = nominal + dev[np.arange(n_frames), best]
        yaw = ndimage.gaussian_filter1d(np.unwrap(yaw), 1.2, mode="nearest")
        dyaw = np.diff(yaw)
        lim = np.radians(18)
        yaw = np.concatenate([[yaw[0]], yaw[0] + np.cumsum(np.clip(dyaw, -lim, lim))])
        seen = _view_depth(scene, np.column_stack([xy, np.full(n_frames, h0)]), yaw)
        seen = seen[np.arange(n_frames), np.arange(n_frames)]
        if np.mean(seen < 1.3) > 0.2:
            continue
        z = h0 + 0.025 * np.sin(2 * np.pi * sk / 0.75 + rng.uniform(0, 6.28)) + _smooth_series(rng, n_frames, 5, 0.04)
        z = np.clip(z, *HEIGHT_RANGE)  # layouts put the floor at z = 0
        pitch = np.radians(-5.0 + _smooth_series(rng, n_frames, 3.0, 3.5))
        pitch = np.clip(pitch, np.radians(-16), np.radians(8))
        roll = np.clip(np.radians(_smooth_series(rng, n_frames, 3.0, 1.8)), np.radians(-5), np.radians(5))
        xyz = np.column_stack([xy, z])
        d, _ = tree.query(xyz)
        if d.min() < MIN_CLEARANCE + 0.02:  # sample spacing margin
            continue
        poses = np.stack([pose_from_state(xyz[k], yaw[k], tilt_matrix(float(pitch[k]), float(roll[k])))[0]
                          for k in range(n_frames)])
        return Trajectory(poses, xyz, np.angle(np.exp(1j * yaw)), pitch, roll)
    raise RuntimeError(f"{spec.name}: no valid trajectory found in {max_tries} tries")

