"""Build the shipped sample scenes: maps (coarse scene graphs) and rendered query sequences.

    build_samples(out_dir, seed=0)

writes the native layout (sg2loc/io/datasets/native.py) for the scenes in layouts.SCENE_NAMES.
Deterministic: every random draw comes from a Generator seeded by (seed, scene, sequence, frame,
stream), frames are rendered independently (in threads) and written in order, encoders are
deterministic, so two builds with the same seed are byte-identical.

Last step (:func:`ship_learned_encoders`): the learned patch encoder of every map the scenes'
queries are localised against, trained from the map alone (single-threaded, seeded, float16
weights in a fixed-timestamp zip) and stored next to it, ``<scene>/map/encoders/``
(docs/scene-format.md), so the explorer and ``--encoder learned`` start without training.
"""
from __future__ import annotations

import json
import shutil
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from sg2loc.io.datasets.native import write_pose_file
from sg2loc.core.geometry import Intrinsics
from sg2loc.sim.object_embeddings import EMBED_DIM
from sg2loc.sim.odometry import simulate_odometry
from sg2loc.core.scene import SceneGraph, SceneObject, compute_edges
from sg2loc.sim.vocabulary import semantic_class
from . import coarse as C
from . import embeddings as E
from . import layouts as LY
from . import sensors, trajectories as TR
from .model import DetailedModel, build_detailed_model, transform_model
from .render import Renderer

GENERATOR_VERSION = "1.0"
RGB_INTRINSICS = Intrinsics(fx=500.0, fy=500.0, cx=319.5, cy=179.5, width=640, height=360)
DEPTH_SIZE = (256, 144)
JPEG_QUALITY = 88
N_SEQUENCES, N_FRAMES = 3, 32


def _key(name: str) -> int:
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def frame_id(k: int) -> str:
    return f"{k:06d}"


def scene_graph_from_model(model: DetailedModel, coarse: dict[int, C.CoarseObject], emb: dict[int, np.ndarray],
                           name: str, frame_from_layout: np.ndarray, seed: int) -> SceneGraph:
    """The map: one SceneObject per placed map object, in placement order."""
    spec = model.spec
    objects = []
    for p in spec.placements:
        if p.instance_id <= 0:
            continue
        c = coarse[p.instance_id]
        attrs = {"color_name": p.color_name, "kind": p.kind}
        if p.twin_of:
            attrs["twin_of"] = int(p.twin_of)
        objects.append(SceneObject(instance_id=int(p.instance_id), label=p.label,
                                   semantic_class=semantic_class(p.label), embedding=emb[p.instance_id],
                                   vertices=c.vertices, faces=c.faces, colors=c.colors, attributes=attrs))
    corners = np.array([[0, 0, 0, 1], [spec.sx, 0, 0, 1], [0, spec.sy, 0, 1], [spec.sx, spec.sy, 0, 1]], float)
    fc = corners @ frame_from_layout.T
    floor_z = float(fc[0, 2])
    bmin = np.array([fc[:, 0].min(), fc[:, 1].min(), floor_z])
    bmax = np.array([fc[:, 0].max(), fc[:, 1].max(), floor_z + spec.height])
    meta = {"generator": "sg2loc.synth", "generator_version": GENERATOR_VERSION, "seed": int(seed),
            "room_size": [spec.sx, spec.sy, spec.height], "rescan_of": spec.rescan_of,
            "synthetic": True, "embedding_dim": EMBED_DIM}
    if spec.rescan_of:
        meta["reference_from_scan"] = [[round(float(x), 9) for x in row] for row in spec.reference_from_scan]
    return SceneGraph(name=name, objects=objects, edges=compute_edges(objects), floor_z=floor_z,
                      bounds_min=np.round(bmin, 6), bounds_max=np.round(bmax, 6), meta=meta)


def _render_sequence(renderer: Renderer, poses: np.ndarray, seed: int, skey: int, seq: int, workers: int):
    """All frames of one sequence -> (list of jpg bytes, list of depth png bytes, list of label png bytes)."""
    n = len(poses)
    H, W = renderer.rgb_intr.height, renderer.rgb_intr.width

    def stage1(k):
        rng = np.random.default_rng([seed, skey, seq, k, 1])
        rad, mi = renderer.radiance(np.asarray(poses[k], np.float32))
        depth = renderer.render_depth(poses[k], rng)
        return rad.reshape(H, W, 3), renderer.instance_lut[mi + 1].reshape(H, W), depth

    with ThreadPoolExecutor(workers) as ex:
        s1 = list(ex.map(stage1, range(n)))
        exps, e = [], None
        for rad, _, _ in s1:          # auto-exposure is sequential: it follows the previous frame
            e = sensors.auto_exposure(rad, e)
            exps.append(e)

        def stage2(k):
            rng = np.random.default_rng([seed, skey, seq, k, 2])
            rgb = sensors.camera_image(s1[k][0], exps[k], renderer.model.spec.white_balance, rng)
            ok1, jpg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            ok2, dpng = cv2.imencode(".png", s1[k][2], [cv2.IMWRITE_PNG_COMPRESSION, 9])
            lab = s1[k][1]
            lab = lab.astype(np.uint8) if lab.max() < 256 else lab.astype(np.uint16)
            ok3, lpng = cv2.imencode(".png", lab, [cv2.IMWRITE_PNG_COMPRESSION, 9])
            assert ok1 and ok2 and ok3
            return jpg.tobytes(), dpng.tobytes(), lpng.tobytes()

        return list(ex.map(stage2, range(n)))


def build_scene(name: str, out_dir: str | Path, seed: int = 0, *, n_sequences: int = N_SEQUENCES,
                n_frames: int = N_FRAMES, workers: int = 2, log: Callable[[str], None] | None = None,
                only: tuple[int, ...] | None = None) -> dict:
    """Build one scene into out_dir/<name>/ (map + sequences). Returns stats (timings, counts).

    ``only``: write just these sequence indices (all ``n_sequences`` are still planned, in order,
    so each starts far from the earlier ones): with ``n_sequences=5, only=(3, 4)`` the same map
    gets two sequences the shipped scenes do not have (the tuning set, docs/learned-encoder.md).
    """
    t0 = time.perf_counter()
    log = log or (lambda s: None)
    out = Path(out_dir) / name
    if out.exists():
        shutil.rmtree(out)
    skey = _key(name)
    spec = LY.make_layout(name, seed)
    model_l = build_detailed_model(spec)
    # trajectories are planned in the layout frame, then everything moves to the scene's own frame
    fs = TR.free_space(model_l)
    tree = TR.surface_tree(model_l, seed=seed)
    vscene = TR.view_scene(model_l)
    trajs, starts = [], []
    for s in range(n_sequences):
        rng = np.random.default_rng([seed, skey, s, 0])
        tr = TR.plan_trajectory(model_l, fs, tree, rng, n_frames, starts, scene=vscene)
        starts.append(tr.xyz[0, :2])
        trajs.append(tr)
    frame_from_layout = np.eye(4)
    if spec.rescan_of:
        frame_from_layout = np.linalg.inv(spec.reference_from_scan)
    model = transform_model(model_l, frame_from_layout) if spec.rescan_of else model_l
    t_model = time.perf_counter()
    coarse = C.coarse_map(model, seed)
    emb = E.scene_embeddings(spec, seed)
    graph = scene_graph_from_model(model, coarse, emb, name, frame_from_layout, seed)
    graph.save(out / "map")
    t_map = time.perf_counter()
    depth_intr = RGB_INTRINSICS.scaled(*DEPTH_SIZE)
    renderer = Renderer(model, RGB_INTRINSICS, depth_intr)
    seq_names = []
    for s, tr in enumerate(trajs):
        if only is not None and s not in only:
            continue
        sname = f"seq{s}"
        seq_names.append(sname)
        sdir = out / "sequences" / sname
        for sub in ("rgb", "depth", "labels"):
            (sdir / sub).mkdir(parents=True, exist_ok=True)
        poses = np.einsum("ij,njk->nik", frame_from_layout, tr.world_from_cam.astype(np.float64))
        odo = simulate_odometry(poses, np.random.default_rng([seed, skey, s, 3]))
        ids = [frame_id(k) for k in range(len(poses))]
        write_pose_file(sdir / "poses_gt.txt", ids, poses)
        write_pose_file(sdir / "odometry.txt", ids, odo)
        (sdir / "intrinsics.json").write_text(json.dumps(
            {"rgb": RGB_INTRINSICS.to_dict(), "depth": depth_intr.to_dict(), "depth_scale": 1000.0}, indent=1) + "\n")
        for fid, (jpg, dpng, lpng) in zip(ids, _render_sequence(renderer, poses, seed, skey, s, workers)):
            (sdir / "rgb" / f"{fid}.jpg").write_bytes(jpg)
            (sdir / "depth" / f"{fid}.png").write_bytes(dpng)
            (sdir / "labels" / f"{fid}.png").write_bytes(lpng)
        log(f"  {name}/{sname}: {len(poses)} frames")
    t_end = time.perf_counter()
    stats = {"name": name, "rescan_of": spec.rescan_of, "sequences": seq_names,
             "n_objects": len(graph.objects), "n_clutter": sum(p.instance_id == 0 for p in spec.placements),
             "map_vertices": graph.n_vertices, "detailed_triangles": int(sum(len(m.faces) for m in model.meshes)),
             "seconds": {"model": t_model - t0, "map": t_map - t_model, "render": t_end - t_map, "total": t_end - t0}}
    log(f"{name}: {stats['n_objects']} objects, {stats['map_vertices']} map vertices, {t_end - t0:.1f} s")
    return stats


def ship_learned_encoders(out_dir: str | Path, scenes: tuple[str, ...] | None = None, config=None,
                          log: Callable[[str], None] | None = None, progress=None) -> list[dict]:
    """Train (or keep) the learned encoder of every map the queries of ``scenes`` (default:
    all) are localised against, for their camera and the localizer's default patch grid, and
    store it in ``<map scene>/map/encoders/`` (an ensemble: every member's file); other
    weights files there are removed.

    An up-to-date shipped file is kept; one already in the cache (same key) is copied.
    ``config``: a LearnedEncoderConfig (default: sg2loc.learned's). ``progress(map, stage,
    done, total)``. -> one record per encoder (sg2loc.learned.choice.LearnedSource).
    """
    from sg2loc.core.config import LocalizerConfig
    from sg2loc.io.datasets.native import SampleRoot
    from sg2loc.learned.choice import learned_encoder, locate_learned, shipped_dir
    from sg2loc.io.datasets.pairing import pairings
    from ..learned import LearnedEncoderConfig
    from ..learned.encoder import cache_path, members_with_progress

    log = log or (lambda s: None)
    cfg = (config or LearnedEncoderConfig()).validate()
    root = SampleRoot(out_dir)
    grid = tuple(LocalizerConfig().patch_grid)
    keep: dict[Path, set] = {}
    out, done = [], set()
    for pr in pairings(root, list(scenes) if scenes else None):
        for seq in root.scenes[pr.query_scene].sequences:
            cam = root.sequence(pr.query_scene, seq).intrinsics
            if (pr.map_scene, cam) in done:
                continue
            done.add((pr.map_scene, cam))
            sg = root.scene_graph(pr.map_scene)
            folder = shipped_dir(root.root / pr.map_scene / "map")
            cb = None if progress is None else (lambda st, d, t, m=pr.map_scene: progress(m, st, d, t))
            for member, member_cb in members_with_progress(cfg, cb):  # an ensemble ships each member
                key, path, source = locate_learned(sg, folder.parent, grid, cam, member)
                target = cache_path(folder, sg, key)
                if source == "cache":
                    target.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(path, target)
                elif source == "trained":
                    enc, _ = learned_encoder(sg, None, grid, cam, member, cache_dir=folder, progress=member_cb)
                    acc = enc.report.held_out_accuracy
                    log(f"  learned encoder for map {pr.map_scene} (seed {member.seed}): held-out render "
                        f"accuracy {acc:.1%}, {enc.report.seconds:.0f} s")
                keep.setdefault(folder, set()).add(target.name)
                out.append({"map": pr.map_scene, "key": key, "seed": member.seed, "path": str(target),
                            "was": source})
    for folder, names in keep.items():
        for stale in folder.glob("*.npz"):
            if stale.name not in names:
                stale.unlink()
    return out


def build_samples(out_dir: str | Path, seed: int = 0, *, scenes: tuple[str, ...] | None = None,
                  n_sequences: int = N_SEQUENCES, n_frames: int = N_FRAMES, workers: int = 2,
                  log: Callable[[str], None] | None = None, encoders: bool = True, encoder_config=None,
                  encoder_progress=None) -> None:
    """Build the sample scenes into out_dir (index.json + one folder per scene).

    Existing folders of the scenes being built are replaced; nothing else in out_dir is touched.
    ``encoders``: then ship the maps' learned encoders (:func:`ship_learned_encoders` with
    ``encoder_config``; minutes per map on a CPU).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = tuple(scenes) if scenes else LY.SCENE_NAMES
    entries = []
    for name in names:
        st = build_scene(name, out, seed, n_sequences=n_sequences, n_frames=n_frames, workers=workers, log=log)
        entries.append({"name": name, "rescan_of": st["rescan_of"], "sequences": st["sequences"]})
    index = {"scenes": entries, "generator": {"name": "sg2loc.synth", "seed": int(seed),
                                              "version": GENERATOR_VERSION}}
    (out / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    if encoders:
        ship_learned_encoders(out, names, encoder_config, log=log, progress=encoder_progress)
