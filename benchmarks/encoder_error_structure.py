"""The structure of patch-encoder errors: learned encoder on real frames vs the simulated one.

Descriptive only (docs/learned-encoder.md, "Structured simulated errors"): it sets the
structured simulated mode's parameters from the learned encoder's errors; no localization
result is computed or tuned here.

Per target map, over the patches whose true object is in the map (majority >= 0.5 of the
patch, as benchmarks/learned_encoder_accuracy.py scores them), "wrong" = the encoder's top
map object (learned: most probable; simulated: most similar map embedding) is not the true one:

  error            marginal error rate
  nb_wrong_given_wrong   P(4-neighbour wrong | patch wrong), over labelled neighbour pairs
  nb_wrong_given_right   P(4-neighbour wrong | patch right)
  same_wrong_label P(a wrong patch's wrong 4-neighbour has the same wrong object)
  obj_mode_share   per (frame, object) with >= 4 patches and >= 1 wrong: share of its patches
                   given its most common wrong object (mean)
  obj_err_bimodal  of the wrong patches, the share inside objects with >= 50 % of patches wrong
  to_same_class    of the wrong patches, share predicting another object of the true class
  to_similar3      of the wrong patches, share predicting one of the true object's 3 most
                   similar map embeddings (cosine)
  cos_right / cos_wrong_lookalike / cos_wrong_other   mean cosine of the output embedding to
                   the predicted object (what the semantic score sees), for right patches,
                   wrong-to-same-class-or-similar3, and other wrong ones
  conf_*           the same split of the learned encoder's top probability (learned only)

    python benchmarks/encoder_error_structure.py --out benchmarks/results/encoder_error_structure.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sg2loc.io.datasets.native import SampleRoot  # noqa: E402
from sg2loc.core.encoders import SimulatedEncoder, SimulatedEncoderConfig, patch_majority  # noqa: E402
from sg2loc.learned import LearnedEncoder, LearnedEncoderConfig, load_or_train  # noqa: E402

# ScanNet: a cheaper encoder than benchmarks/learned_encoder_accuracy.py's (a loaded machine);
# samples: the config of the cached sample encoders (pass their files with --weights).
SCANNET_CFG = dict(n_views=400, input_width=128, width=48, steps=300, photometric=1.0)
SAMPLES_CFG = dict(steps=600)
TARGETS = {  # name -> (root, grid, map, query scene, learned config overrides)
    "scannet": ("/tmp/sg_scannet", (32, 24), "scene0000_00", "scene0000_00", SCANNET_CFG),
    "office": (str(ROOT / "sample_scenes"), (16, 9), "office", "office", SAMPLES_CFG),
    "studio": (str(ROOT / "sample_scenes"), (16, 9), "studio_rescan", "studio", SAMPLES_CFG),
}


class Stats:
    """Accumulates the error-structure counts of module docstring over frames."""

    def __init__(self, scene):
        E = scene.embeddings / np.linalg.norm(scene.embeddings, axis=1, keepdims=True)
        self.E = E
        lab = np.array(scene.labels())
        self.same_class = (lab[:, None] == lab[None, :]) & ~np.eye(len(lab), dtype=bool)
        S = E @ E.T
        np.fill_diagonal(S, -np.inf)
        self.similar3 = np.zeros_like(self.same_class)
        top = np.argsort(-S, axis=1)[:, :3]
        np.put_along_axis(self.similar3, top, True, axis=1)
        self.c = {k: 0.0 for k in ("lab", "wrong", "pairs_w", "pairs_ww", "pairs_r", "pairs_rw", "ww_same",
                                   "wrong_bimodal", "to_same", "to_sim3")}
        self.mode_shares: list[float] = []
        self.cos = {"right": [], "wrong_lookalike": [], "wrong_other": []}
        self.conf = {"right": [], "wrong_lookalike": [], "wrong_other": []}

    def add(self, gt: np.ndarray, pred: np.ndarray, emb: np.ndarray, grid, conf: np.ndarray | None = None):
        """gt, pred: (P,) map index (-1 none); emb: (P, D) output embeddings."""
        cols, rows = grid
        lab = gt >= 0
        wrong = lab & (pred != gt)
        c = self.c
        c["lab"] += lab.sum()
        c["wrong"] += wrong.sum()
        G, W, L, Pr = (a.reshape(rows, cols) for a in (gt, wrong, lab, pred))
        for a, b in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
            both = L[a] & L[b]
            for x, y, px, py in ((W[a], W[b], Pr[a], Pr[b]), (W[b], W[a], Pr[b], Pr[a])):
                c["pairs_w"] += (both & x).sum()
                c["pairs_ww"] += (both & x & y).sum()
                c["ww_same"] += (both & x & y & (px == py)).sum()
                c["pairs_r"] += (both & ~x).sum()
                c["pairs_rw"] += (both & ~x & y).sum()
        for o in np.unique(gt[lab]):
            m = gt == o
            w = wrong & m
            n, nw = m.sum(), w.sum()
            if nw and nw >= 0.5 * n:
                c["wrong_bimodal"] += nw
            if n >= 4 and nw:
                self.mode_shares.append(np.bincount(np.maximum(pred[w], 0)).max() / n)
        wi = np.flatnonzero(wrong)
        pw = np.maximum(pred[wi], 0)
        valid_pred = pred[wi] >= 0
        same = valid_pred & self.same_class[gt[wi], pw]
        sim = valid_pred & self.similar3[gt[wi], pw]
        c["to_same"] += same.sum()
        c["to_sim3"] += sim.sum()
        cs = np.where(pred >= 0, np.einsum("pd,pd->p", emb, self.E[np.maximum(pred, 0)]), 0.0)
        right = lab & ~wrong & (pred >= 0)
        look = np.zeros(len(gt), bool)
        look[wi[same | sim]] = True
        other = wrong & ~look & (pred >= 0)
        for k, m in (("right", right), ("wrong_lookalike", look), ("wrong_other", other)):
            self.cos[k].append(cs[m])
            if conf is not None:
                self.conf[k].append(conf[m])

    def result(self) -> dict:
        c = self.c
        nw = max(c["wrong"], 1)
        out = {"labelled_patches": int(c["lab"]), "error": c["wrong"] / max(c["lab"], 1),
               "nb_wrong_given_wrong": c["pairs_ww"] / max(c["pairs_w"], 1),
               "nb_wrong_given_right": c["pairs_rw"] / max(c["pairs_r"], 1),
               "same_wrong_label": c["ww_same"] / max(c["pairs_ww"], 1),
               "obj_mode_share": float(np.mean(self.mode_shares)) if self.mode_shares else float("nan"),
               "obj_err_bimodal": c["wrong_bimodal"] / nw,
               "to_same_class": c["to_same"] / nw, "to_similar3": c["to_sim3"] / nw}
        for name, d in (("cos", self.cos), ("conf", self.conf)):
            for k, v in d.items():
                v = np.concatenate(v) if v else np.zeros(0)
                if len(v):
                    out[f"{name}_{k}"] = float(v.mean())
        return {k: float(v) if not isinstance(v, int) else v for k, v in out.items()}


def gt_index(labels, grid, index_of_id) -> np.ndarray:
    ids, share = patch_majority(labels, grid)
    idx = np.array([index_of_id.get(int(i), -1) for i in ids], np.int64)
    return np.where((ids > 0) & (share >= 0.5), idx, -1)


def run_target(name: str, cache_dir: str, stride: int, sim_configs: dict, weights: str | None = None) -> dict:
    """Learned stats first; each simulated config then runs at the learned top-1 accuracy."""
    root_dir, grid, map_name, qname, overrides = TARGETS[name]
    root = SampleRoot(root_dir)
    sg = root.scene_graph(map_name)
    seqs = [root.sequence(qname, s) for s in root.scenes[qname].sequences]
    if weights:  # a cache file written by an earlier version's key (same network)
        enc = LearnedEncoder.load(Path(weights), sg)
    else:
        enc = load_or_train(sg, grid, LearnedEncoderConfig(**overrides), cache_dir, camera=seqs[0].intrinsics)
    frames = [(f"{qname}/{sname}/{seq.frame_ids[k]}", seq.frame(k))
              for seq, sname in zip(seqs, root.scenes[qname].sequences) for k in range(0, len(seq), stride)]
    learned = Stats(sg)
    gts = []
    for key, f in frames:
        gts.append(gt_index(f.labels, grid, sg.index_of_id))
        out = enc.encode(f, key)
        prob = enc.probabilities(f, key)[:, :enc.n_objects]
        top = prob.argmax(1)
        learned.add(gts[-1], top, out.embeddings, grid, prob[np.arange(len(top)), top])
    res = {"map": map_name, "query": qname, "grid": list(grid), "frames": len(frames), "frame_stride": stride,
           "learned_weights": weights or "load_or_train", "learned_config_overrides": overrides if not weights else None,
           "learned": learned.result()}
    acc = 1.0 - res["learned"]["error"]
    seen = None if qname == map_name else root.scene_graph(qname)
    for sname, cfg in sim_configs.items():
        e = SimulatedEncoder(sg, grid, replace(cfg, accuracy=acc), seen=seen)
        st = Stats(sg)
        for (key, f), gt in zip(frames, gts):
            o = e.encode(f, key)
            pred = np.where(o.valid, (o.embeddings @ st.E.T).argmax(1), -1)
            st.add(gt, pred, o.embeddings, grid)
        res[sname] = {"config": asdict(replace(cfg, accuracy=acc)), **st.result()}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", nargs="*", default=list(TARGETS), choices=list(TARGETS))
    ap.add_argument("--cache-dir", default="/tmp/le/cache")
    ap.add_argument("--stride", type=int, default=2, help="every n-th frame of each sequence")
    ap.add_argument("--weights", action="append", default=[],
                    help="target=cache file: load these learned weights instead of load_or_train")
    ap.add_argument("--sim", action="append", default=[],
                    help="key=value override of both simulated configs (e.g. same_class_share=0.35)")
    ap.add_argument("--out")
    args = ap.parse_args()
    weights = dict(w.split("=", 1) for w in args.weights)
    over = {k: float(v) for k, v in (kv.split("=", 1) for kv in args.sim)}
    sims = {"sim_independent": SimulatedEncoderConfig(**over),
            "sim_structured": SimulatedEncoderConfig(errors="structured", **over)}
    t0 = time.perf_counter()
    res = {"command": " ".join(sys.argv), "targets": []}
    for t in args.targets:
        res["targets"].append(run_target(t, args.cache_dir, args.stride, sims, weights.get(t)))
        print(json.dumps(res["targets"][-1], indent=1), flush=True)
    res["seconds"] = time.perf_counter() - t0
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
