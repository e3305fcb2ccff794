"""Large environments: several scenes merged side by side into one map (paper appendix).

The paper merges every 3 ScanNet rooms into one environment, initialises particles across all
of it and lets the filter find the right room; it reports R^t@1 (the fraction of windows whose
final pose lies in the right room) and the pose accuracy, next to the two-stage alternative
(sequential scene retrieval first, then SG2Loc in the retrieved room).

:func:`merge_scenes` translates room r by ``merged_from_room[r]`` (rooms in a row along +x,
``gap`` metres apart, floors at the first room's height), offsets its instance ids by
``r * id_stride`` (so ids stay unique; ``attributes["room_instance_id"]`` keeps the room's own) and
records each object's room. A query window of room r gets ``map_from_query = merged_from_room[r]
@ map_from_query`` (its GT shifted accordingly). Its encoder (:func:`room_blind_encoder`) is
never told the room: patches aim at the objects as the query's own scan shows them and
similarity to every map object decides, so rooms that look alike can be confused
(docs/scale.md).
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from dataclasses import dataclass

import numpy as np

from sg2loc.core.config import LocalizerConfig
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig
from sg2loc.core.geometry import pose_errors
from sg2loc.core.localizer import Localizer, QueryWindow
from .metrics import summarize
from sg2loc.learned.choice import DEFAULT_ENCODER, encoder_title
from .retrieval import VIEW_NOISE, QueryEncoder, QuerySequence, RetrievalDatabase, ranking
from .shared_encoder import LearnedQueryEncoder, SharedLearnedEncoder
from sg2loc.core.scene import Edge, SceneGraph, SceneObject
from sg2loc.io.datasets.pairing import Pairing, pairings
from .windows import make_window, window_starts


@dataclass(frozen=True, eq=False)
class MergedEnvironment:
    """One map made of several rooms, and where each room went."""

    graph: SceneGraph  #: the merged scene graph (merged frame)
    rooms: tuple[str, ...]  #: (R,) names of the merged scenes, in order
    merged_from_room: np.ndarray  #: (R, 4, 4) float64 rigid transform of each room
    id_stride: int  #: room r's instance ids are offset by r * id_stride
    room_of_object: np.ndarray  #: (O,) int32 room index of every object of ``graph``
    room_min: np.ndarray  #: (R, 3) free-space box of each room (merged frame)
    room_max: np.ndarray  #: (R, 3)

    def room_index(self, name: str) -> int:
        if name not in self.rooms:
            raise ValueError(f"{name!r} is not part of the merged environment ({', '.join(self.rooms)})")
        return self.rooms.index(name)

    def room_at(self, xy: np.ndarray) -> int:
        """The room whose floor box holds the point (x, y), else the nearest one."""
        p = np.asarray(xy, float)[:2]
        d = np.maximum(np.maximum(self.room_min[:, :2] - p, p - self.room_max[:, :2]), 0.0)
        return int(np.argmin(np.hypot(d[:, 0], d[:, 1])))

    def room_graph(self, r: int) -> SceneGraph:
        """Room r alone, in the merged frame and with its merged ids (the second stage's map)."""
        objs = [o for o, k in zip(self.graph.objects, self.room_of_object) if k == r]
        ids = {o.instance_id for o in objs}
        edges = [e for e in self.graph.edges if e.source in ids and e.target in ids]
        return SceneGraph(name=f"{self.graph.name}[{self.rooms[r]}]", objects=objs, edges=edges,
                          floor_z=self.graph.floor_z, bounds_min=self.room_min[r].copy(),
                          bounds_max=self.room_max[r].copy(), meta={"room_of": self.graph.name})

    def window(self, root: SampleRoot, pairing: Pairing, seq: str, start: int, length: int) -> QueryWindow:
        """A query window of the room ``pairing.map_scene``, its GT in the merged frame."""
        r = self.room_index(pairing.map_scene)
        win = make_window(root, pairing, seq, start, length)
        return dataclasses.replace(win, map_from_query=self.merged_from_room[r] @ pairing.map_from_query)


def merge_scenes(graphs: list[SceneGraph], gap: float = 1.0, name: str | None = None) -> MergedEnvironment:
    """Rooms side by side along +x, ``gap`` metres apart (see the module docstring)."""
    if len(graphs) < 2:
        raise ValueError("merging needs at least two scenes")
    names = [g.name for g in graphs]
    if len(set(names)) != len(names):
        raise ValueError(f"a scene appears twice in the merge: {names}")
    max_id = max(int(g.instance_ids.max()) for g in graphs)
    stride = int(10 ** len(str(max_id)))
    z0 = float(graphs[0].floor_z)
    x = 0.0
    objects, edges, T_all, rmin, rmax, room_of = [], [], [], [], [], []
    for r, g in enumerate(graphs):
        t = np.array([x - g.bounds_min[0], -g.bounds_min[1], z0 - g.floor_z])
        T = np.eye(4)
        T[:3, 3] = t
        T_all.append(T)
        rmin.append(np.asarray(g.bounds_min, float) + t)
        rmax.append(np.asarray(g.bounds_max, float) + t)
        off = r * stride
        for o in g.objects:
            objects.append(SceneObject(
                instance_id=int(o.instance_id) + off, label=o.label, semantic_class=o.semantic_class,
                embedding=o.embedding, vertices=(o.vertices.astype(np.float64) + t).astype(np.float32),
                faces=o.faces, colors=o.colors,
                attributes={**o.attributes, "room": g.name, "room_instance_id": int(o.instance_id)}))
            room_of.append(r)
        edges += [Edge(e.source + off, e.target + off, e.relation) for e in g.edges]
        x = float(rmax[-1][0]) + gap
    rmin, rmax = np.array(rmin), np.array(rmax)
    meta = {"merged_from": names, "merged_from_room": [T.tolist() for T in T_all], "id_stride": stride,
            "synthetic": all(g.meta.get("synthetic", False) for g in graphs)}
    graph = SceneGraph(name=name or "+".join(names), objects=objects, edges=edges, floor_z=z0,
                       bounds_min=rmin.min(0), bounds_max=rmax.max(0), meta=meta)
    return MergedEnvironment(graph, tuple(names), np.array(T_all), stride, np.array(room_of, np.int32), rmin, rmax)


def room_blind_encoder(graph: SceneGraph, seen: SceneGraph, grid: tuple[int, int],
                       config: SimulatedEncoderConfig) -> SimulatedEncoder:
    """The simulated encoder of a query against a merged map ``graph`` (or one of its rooms).

    It knows which object each patch shows (``seen``: the query scan's own scene graph, with
    the frame's ids), not which room holds it: a correct patch aims at that object's embedding
    as the query's scan has it, wrong patches at same-class objects of any room, and the
    localizer's similarity to every map object decides (docs/scale.md)."""
    return SimulatedEncoder(graph, tuple(grid), config, seen=seen, match_ids=False)


def _tie_rng(seed: int, key: str) -> np.random.Generator:
    """Seeded per query: retrieval ties go to a random room, not the first one listed."""
    return np.random.default_rng([seed, zlib.crc32(key.encode()), 81])


# ------------------------------------------------------------------------------------------
# The experiment


def evaluate_merged(root: SampleRoot, cfg: LocalizerConfig, query_scenes: list[str], length: int, *,
                    windows_per_sequence: int | None = 1, gap: float = 1.0, view_noise: float = VIEW_NOISE,
                    encoder: str = DEFAULT_ENCODER, encoder_cfg: SimulatedEncoderConfig | None = None,
                    learned_config=None, cache_dir=None, train_progress=None,
                    max_windows: int | None = None, progress=None) -> dict:
    """SG2Loc over the merged environment vs retrieval (1 frame / the window) and the two-stage
    pipeline (sequential retrieval, then SG2Loc in the retrieved room), on the same windows:
    the first ``windows_per_sequence`` windows of every query sequence (at most ``max_windows``).

    ``encoder`` "learned" (default): one encoder trained from the merged map alone
    (shared_encoder.py) embeds every query frame, for retrieval, the merged map and the room
    alike; "simulated": the oracle (``room_blind_encoder``, ``encoder_cfg``; retrieval's
    ``QueryEncoder`` with ``view_noise``), an upper bound."""
    if encoder not in ("learned", "simulated"):
        raise ValueError(f"merged: encoder must be learned or simulated, got {encoder!r}")
    prs = pairings(root, query_scenes)
    maps = [p.map_scene for p in prs]
    env = merge_scenes([root.scene_graph(m) for m in maps], gap=gap)
    enc_cfg = encoder_cfg or SimulatedEncoderConfig(seed=cfg.seed)
    grid = tuple(cfg.patch_grid)
    db = RetrievalDatabase.from_graphs({m: root.scene_graph(m) for m in maps})
    room_graphs = [env.room_graph(r) for r in range(len(maps))]
    shared = None
    if encoder == "learned":
        shared = SharedLearnedEncoder(env.graph, len(maps), grid, learned_config, cache_dir, train_progress)
        qenc = LearnedQueryEncoder(shared)
    else:
        qenc = QueryEncoder(grid, enc_cfg, view_noise)
    rows = []
    for pr in prs:
        if shared is None:
            seen = root.scene_graph(pr.query_scene)
            merged_enc = room_blind_encoder(env.graph, seen, grid, enc_cfg)
            room_encs = [room_blind_encoder(g, seen, grid, enc_cfg) for g in room_graphs]
        for seq in root.scenes[pr.query_scene].sequences:
            if shared is not None:  # one embedding space: one encoder for the merged map and every room
                merged_enc = shared.for_camera(root.sequence(pr.query_scene, seq).intrinsics)
                room_encs = [merged_enc] * len(room_graphs)
            n = len(root.sequence(pr.query_scene, seq))
            for start in window_starts(n, length, windows_per_sequence):
                if max_windows is not None and len(rows) >= max_windows:
                    break
                win = env.window(root, pr, seq, start, length)
                gt = win.gt(length - 1)
                q = QuerySequence(root, pr.query_scene, seq, pr.map_scene)
                patches = [qenc.encode(q, k) for k in range(start, start + length)]
                tie = _tie_rng(cfg.seed, f"{pr.query_scene}/{seq}/{start}/{length}")
                sgl1 = int(ranking(db.frame_scores(patches[0]), tie)[0])
                seq_sgl = int(ranking(db.sequence_scores(patches), tie)[0])
                t0 = time.perf_counter()
                done = Localizer(env.graph, win, merged_enc, cfg).localize(seed=cfg.seed)
                t_merged = time.perf_counter() - t0
                pe, re = pose_errors(done.mle_pose, gt)
                found = env.room_at(np.asarray(done.mle_pose)[:2, 3])
                # two-stage: SG2Loc in the retrieved room (a wrong room gives whatever pose it gives)
                t0 = time.perf_counter()
                done2 = Localizer(room_graphs[seq_sgl], win, room_encs[seq_sgl], cfg).localize(seed=cfg.seed)
                t_two = time.perf_counter() - t0
                pe2, re2 = pose_errors(done2.mle_pose, gt)
                rows.append({"query": f"{pr.query_scene}/{seq}", "start": start, "room": pr.map_scene,
                             "sgl_room": maps[sgl1], "seq_sgl_room": maps[seq_sgl], "sg2loc_room": maps[found],
                             "sg2loc_pos_m": pe, "sg2loc_rot_deg": re, "two_stage_pos_m": pe2,
                             "two_stage_rot_deg": re2, "sg2loc_seconds": t_merged, "two_stage_seconds": t_two})
                if progress:
                    progress(f"{pr.query_scene}/{seq}@{start}: merged -> {maps[found]} {pe:.2f} m {re:.1f}° "
                             f"({t_merged:.0f} s); seq-SGL -> {maps[seq_sgl]}, two-stage {pe2:.2f} m {re2:.1f}°")
    def acc(key):
        return float(np.mean([x[key] == x["room"] for x in rows])) if rows else float("nan")
    merged = summarize([x["sg2loc_pos_m"] for x in rows], [x["sg2loc_rot_deg"] for x in rows])
    two = summarize([x["two_stage_pos_m"] for x in rows], [x["two_stage_rot_deg"] for x in rows])
    return {"rooms": list(maps), "query_scenes": list(query_scenes), "length": length,
            "encoder": encoder, "encoder_title": encoder_title(encoder), "upper_bound": encoder == "simulated",
            **({"encoder_source": shared.describe()} if shared is not None else {"view_noise": view_noise}),
            "windows": len(rows), "merged_objects": len(env.graph.objects),
            "merged_bounds": [env.graph.bounds_min.tolist(), env.graph.bounds_max.tolist()],
            "methods": {
                "SGL (1 frame)": {"rt1": acc("sgl_room")},
                f"Seq. SGL ({length} frames)": {"rt1": acc("seq_sgl_room")},
                "SG2Loc (merged map)": {"rt1": acc("sg2loc_room"), **merged,
                                        "seconds_per_window": float(np.mean([x["sg2loc_seconds"] for x in rows]))},
                "Seq. SGL + SG2Loc (two-stage)": {"rt1": acc("seq_sgl_room"), **two,
                                                  "seconds_per_window": float(np.mean([x["two_stage_seconds"] for x in rows]))},
            },
            "rows": rows}


def merged_table(res: dict) -> str:
    """The paper's large-environment table layout (plus R@0.25m,2° and seconds per window),
    under a line naming the encoder (the oracle's rows as the upper bound they are)."""
    kind = res.get("encoder", "simulated")
    lines = [f"Encoder: {encoder_title(kind)}" + ("; an upper bound, not localization from images." if
                                                 kind == "simulated" else "."), "","| method | R^t@1 | mean pos (m) | mean rot (°) | med pos (m) | med rot (°) | R@10cm,5° | "
             "R@25cm,10° | R@0.25m,2° | s / window |", "|" + "---|" * 10]
    for name, m in res["methods"].items():
        if "recall" not in m:
            lines.append(f"| {name} | {m['rt1']:.3f} | – | – | – | – | – | – | – | – |")
            continue
        r = m["recall"]
        lines.append(f"| {name} | {m['rt1']:.3f} | {m['mean_pos_m']:.2f} | {m['mean_rot_deg']:.2f} | "
                     f"{m['median_pos_m']:.2f} | {m['median_rot_deg']:.2f} | {r['0.1m,5deg']:.2f} | "
                     f"{r['0.25m,10deg']:.2f} | {r['0.25m,2deg']:.2f} | {m['seconds_per_window']:.1f} |")
    return "\n".join(lines) + "\n"
