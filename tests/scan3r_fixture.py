"""A tiny synthetic 3RScan reference + rescan with the exact layouts of the public 3RScan
release (docs/datasets.md): ASCII annotated ply (11 properties), textured refined OBJ,
``_info.txt`` with single spaces, 960x540 landscape frames of portrait content (gravity along
camera x), 224x172 PGM depth with its own K, a nan pose, a column-major 3RScan.json transform
(90° yaw + translation), 3DSSG objects.json (all strings) and relationships.json.

Built by :func:`make_3rscan`; used by the 3RScan and SceneGraphLoc importer tests."""

import json

import cv2
import numpy as np
import trimesh

from sg2loc.io.datasets import importers as I
from sg2loc.io.datasets import scan3r as R3
from sg2loc.core.geometry import Intrinsics, invert, ray_bundle
from sg2loc.core.raycast import Mesh, RayCaster

REF = "0988ea72-eb32-2e61-8344-99e2283c2728"
RES = "9766cbe5-6321-2e2f-8040-4e5b7a5d8ba1"
INFO = """m_versionNumber = 4
m_sensorName = tangoDevice (calibrated)
m_colorWidth = 960
m_colorHeight = 540
m_depthWidth = 224
m_depthHeight = 172
m_depthShift = 1000
m_calibrationColorIntrinsic = 877.5 0 479.75 0 0 877.5 269.75 0 0 0 1 0 0 0 0 1
m_calibrationColorExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1
m_calibrationDepthIntrinsic = 204.75 0 111.558 0 0 279.5 85.5793 0 0 0 1 0 0 0 0 1
m_calibrationDepthExtrinsic = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1
m_frames.size = {n}
"""
COLOR_K = Intrinsics(877.5, 877.5, 479.75, 269.75, 960, 540)
DEPTH_K = Intrinsics(204.75, 279.5, 111.558, 85.5793, 224, 172)
# rescan -> reference (p_ref = T p_res): 90 deg yaw + translation, stored column-major
T_RR = np.array([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

# (objectId, globalId, label, nyu40, label colour (ply), appearance colour, extents, centre)
OBJ = [
    (1, 188, "floor", 2, (174, 199, 232), (140, 110, 80), (4.0, 3.5, 0.02), (2.0, 1.75, -0.01)),
    (2, 1, "wall", 1, (152, 223, 138), (210, 205, 190), (4.0, 0.02, 2.6), (2.0, -0.01, 1.3)),
    (3, 1, "wall", 1, (31, 119, 180), (200, 210, 190), (4.0, 0.02, 2.6), (2.0, 3.51, 1.3)),
    (4, 1, "wall", 1, (255, 187, 120), (190, 200, 210), (0.02, 3.5, 2.6), (-0.01, 1.75, 1.3)),
    (5, 1, "wall", 1, (188, 189, 34), (215, 200, 200), (0.02, 3.5, 2.6), (4.01, 1.75, 1.3)),
    (6, 5, "chair", 5, (140, 86, 75), (40, 60, 160), (0.45, 0.45, 0.9), (1.5, 2.5, 0.45)),
    (7, 7, "table", 7, (255, 152, 150), (150, 90, 40), (1.2, 0.8, 0.75), (2.6, 2.2, 0.375)),
    (8, 200, "plant", 40, (214, 39, 40), (30, 140, 40), (0.3, 0.3, 1.0), (3.6, 0.4, 0.5)),
]


def geometry(move_chair=0.0):
    V, F, ids, vt = [], [], [], []
    off = 0
    for oid, gid, lab, nyu, lc, ac, ext, cen in OBJ:
        m = trimesh.creation.box(ext)
        m.apply_translation(np.add(cen, (move_chair, 0, 0)) if lab == "chair" else cen)
        v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.2)
        if lab == "floor":  # 1-2 cm of z-jitter, as real scans
            v = v + np.random.default_rng(2).normal(0, 0.005, v.shape) * [0, 0, 1]
        V.append(v)
        F.append(f + off)
        ids.append(np.full(len(v), oid))
        off += len(v)
    return np.concatenate(V), np.concatenate(F), np.concatenate(ids)


def texture():
    """64x64 atlas: object k's appearance colour in an 8x8 block."""
    tex = np.zeros((64, 64, 3), np.uint8)
    for k, o in enumerate(OBJ):
        r, c = divmod(k, 8)
        tex[r * 8:(r + 1) * 8, c * 8:(c + 1) * 8] = o[5]
    return tex


def uv_of(ids):
    """UV per vertex: the centre of its object's block (v flipped: pixel row = (1 - v)(H - 1))."""
    k = np.array([[o[0] for o in OBJ].index(i) for i in ids])
    r, c = np.divmod(k, 8)
    u = (c * 8 + 4) / 63.0
    v = 1.0 - (r * 8 + 4) / 63.0
    return np.column_stack([u, v])


def write_annotated_ply(path, V, F, ids):
    info = {o[0]: o for o in OBJ}
    lines = ["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x", "property float y",
             "property float z", "property uchar red", "property uchar green", "property uchar blue",
             "property ushort objectId", "property ushort globalId", "property uchar NYU40",
             "property uchar Eigen13", "property uchar RIO27", f"element face {len(F)}",
             "property list uchar int vertex_indices", "end_header"]
    for p, i in zip(V, ids):
        o = info[int(i)]
        lines.append(f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {o[4][0]} {o[4][1]} {o[4][2]} {i} {o[1]} {o[3]} 5 2")
    lines += [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


def write_refined_obj(d, V, F, ids, name="mesh.refined.v2.obj", mtl="mesh.refined.mtl", tex="mesh.refined_0.png"):
    uv = uv_of(ids)
    out = [f"mtllib {mtl}"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    out += [f"vt {u:.6f} {v:.6f}" for u, v in uv] + ["usemtl mesh"]
    out += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in F]
    (d / name).write_text("\n".join(out) + "\n")
    (d / mtl).write_text(f"newmtl mesh\nKa 1 1 1\nKd 1 1 1\nmap_Kd {tex}\n")
    cv2.imwrite(str(d / tex), texture()[:, :, ::-1])


def portrait_pose(x, y, z, yaw, pitch=0.0):
    """Camera held in portrait: camera x = world down (gravity along camera +x), optical axis
    horizontal at heading ``yaw`` (pitched by ``pitch``), y = z cross x."""
    fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    down = np.array([0.0, 0.0, -1.0])
    xa = down - down.dot(fwd) * fwd
    xa /= np.linalg.norm(xa)
    ya = np.cross(fwd, xa)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([xa, ya, fwd])
    T[:3, 3] = (x, y, z)
    return T


def appearance(ids):
    info = {o[0]: o for o in OBJ}
    return np.array([info[int(i)][5] for i in ids], np.uint8)


def cast(V, F, C, T, intr):
    c = RayCaster([Mesh(V.astype(np.float32), F.astype(np.int32), C)], threads=1)
    b = ray_bundle(intr, 1, (1, 1))
    h = c.cast(T.astype(np.float32), b, rgb=True)
    c.close()
    z = np.where(np.isfinite(h.range[0]), h.range[0] * b.z_factor, 0).reshape(intr.height, intr.width)
    rgb = (np.clip(h.rgb[0], 0, 1) * 255).astype(np.uint8).reshape(intr.height, intr.width, 3)
    return rgb, z


def write_sequence(d, V, F, ids, P, nan_frame=None):
    seq = d / "sequence"
    seq.mkdir(parents=True)
    (seq / "_info.txt").write_text(INFO.format(n=len(P)))
    C = appearance(ids)
    for k, T in enumerate(P):
        rgb, _ = cast(V, F, C, T, COLOR_K.scaled(240, 135))
        cv2.imwrite(str(seq / f"frame-{k:06d}.color.jpg"), cv2.resize(rgb, (960, 540))[:, :, ::-1])
        _, z = cast(V, F, C, T, DEPTH_K)
        cv2.imwrite(str(seq / f"frame-{k:06d}.depth.pgm"), np.round(z * 1000).astype(np.uint16))
        M = np.full((4, 4), np.nan) if k == nan_frame else T
        np.savetxt(seq / f"frame-{k:06d}.pose.txt", M, fmt="%.6f")


def ref_poses(n=7):
    return [portrait_pose(0.8 + 0.12 * k, 1.0 + 0.05 * k, 1.45, 0.5 + 0.05 * k, -0.15) for k in range(n)]


def make_3rscan(root, n=7):
    """root/scenes/{REF,RES}/ + root/files/{3RScan.json, objects.json, relationships.json}."""
    V, F, ids = geometry()
    ref = root / "scenes" / REF
    ref.mkdir(parents=True)
    write_annotated_ply(ref / R3.ANNOTATED, V, F, ids)
    write_refined_obj(ref, V, F, ids)
    write_sequence(ref, V, F, ids, ref_poses(n), nan_frame=4)
    # rescan: the chair moved by 0.25 m, everything in the rescan's own frame
    V2, F2, ids2 = geometry(move_chair=0.25)
    V2r = I.transform_points(invert(T_RR), V2)
    res = root / "scenes" / RES
    res.mkdir(parents=True)
    write_annotated_ply(res / R3.ANNOTATED, V2r, F2, ids2)
    write_refined_obj(res, V2r, F2, ids2)
    P2 = [invert(T_RR) @ portrait_pose(2.8 - 0.1 * k, 1.2 + 0.08 * k, 1.5, 2.6, -0.1) for k in range(n)]
    write_sequence(res, V2r, F2, ids2, P2)
    files = root / "files"
    files.mkdir()
    (files / "3RScan.json").write_text(json.dumps([{
        "reference": REF, "type": "validation", "ambiguity": [],
        "scans": [{"reference": RES, "transform": T_RR.T.ravel().tolist(),  # column-major
                   "rigid": [], "nonrigid": [], "removed": []}]}]))
    objs = [{"id": str(o[0]), "global_id": str(o[1]), "label": o[2], "nyu40": str(o[3]), "eigen13": "5",
             "rio27": "2", "ply_color": "#%02x%02x%02x" % o[4], "affordances": [], "attributes": {}} for o in OBJ]
    (files / "objects.json").write_text(json.dumps({"scans": [{"scan": REF, "objects": objs},
                                                              {"scan": RES, "objects": objs}]}))
    (files / "relationships.json").write_text(json.dumps({"scans": [
        {"scan": REF, "relationships": [[6, 1, 15, "standing on"], [8, 5, 14, "attached to"]]}]}))
    return root
