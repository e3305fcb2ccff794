"""Test-time BatchNorm adaptation of the learned encoder, on tuning data only (a rejected idea).

Every BatchNorm layer normalises with ``(1 - a)`` x its training statistics + ``a`` x the frame's
own per-channel statistics (means and second moments mixed; Schneider et al. 2020, "Improving
robustness against common corruptions by covariate shift adaptation"; AdaBN, Li et al. 2016).
Per frame, so the encoder would stay a function of one frame. Scores the default encoder's
cached members and their average (patch top-1) for a in A on ScanNet seq00 (same-scan and
rescan imports) and on the sample tuning sets (benchmarks/sample_tune_set.py). Result
(2026-12-18, importer 1.0 rescan): every a > 0 loses on the real frames
(docs/learned-encoder.md, "Test-time BatchNorm adaptation").

    SG2LOC_CACHE_DIR=DIR python benchmarks/learned_bn_adapt_probe.py OUT.json \
        /tmp/sg_scannet:seq00 /tmp/sg_scannet_rescan:seq00 TUNE_SET_1 TUNE_SET_2
"""
import sys, json, time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1])); sys.path.insert(0, str(Path(__file__).resolve().parent))
import sg2loc  # noqa: F401  (before numpy: thread settings)
from sg2loc.learned.encoder import default_cache_dir
import torch
from torch import nn
import torch.nn.functional as F
from learned_encoder_accuracy import gt_patches
from sg2loc.experiments.evaluate import pairings
from sg2loc.io.datasets.native import SampleRoot
from sg2loc.learned import LearnedEncoderConfig, load_or_train

A = [0.0, 0.1, 0.25, 0.5, 1.0]
CACHE = default_cache_dir()

class Mix:
    a = 0.0

def bn_forward(self, x):
    a = Mix.a
    if a == 0.0:
        return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
    mu_f = x.mean((0, 2, 3)); m2_f = (x * x).mean((0, 2, 3))
    mu_r = self.running_mean; m2_r = self.running_var + mu_r * mu_r
    mu = (1 - a) * mu_r + a * mu_f
    var = ((1 - a) * m2_r + a * m2_f - mu * mu).clamp_min(0)
    return F.batch_norm(x, mu, var, self.weight, self.bias, False, 0.0, self.eps)

nn.BatchNorm2d.forward = bn_forward

def score(enc, frames, grid, idx):
    out = {}
    gts = [gt_patches(f.labels, grid, idx) for _, f in frames]
    for a in A:
        Mix.a = a
        per_net = [0] * len(enc.nets); ens = 0; tot = 0
        for (k, f), gt in zip(frames, gts):
            lab = gt >= 0
            with torch.no_grad():  # each network its own input (RGB, or RGB + depth)
                qs = [torch.softmax(n(torch.from_numpy(enc._input(f, k, c))[None])[0], 0)
                      for n, c in zip(enc.nets, enc.net_configs)]
            O = enc.n_objects
            for i, q in enumerate(qs):
                top = q.reshape(q.shape[0], -1).T[:, :O].argmax(1).numpy()
                per_net[i] += int(((top == gt) & lab).sum())
            p = sum(qs) / len(qs)
            top = p.reshape(p.shape[0], -1).T[:, :O].argmax(1).numpy()
            ens += int(((top == gt) & lab).sum()); tot += int(lab.sum())
        out[str(a)] = {"ens": ens / tot, "members": [h / tot for h in per_net], "patches": tot}
        print(a, out[str(a)], flush=True)
    return out

def run(dataset, only_seq=None):
    root = SampleRoot(dataset); res = {}
    grid = root.patch_grid_hint() or (16, 9)
    by_map = {}
    for pr in pairings(root):
        if root.scenes[pr.query_scene].sequences:
            by_map.setdefault(pr.map_scene, []).append(pr.query_scene)
    for m, qs in by_map.items():
        sg = root.scene_graph(m)
        cam = root.sequence(qs[0], root.scenes[qs[0]].sequences[0]).intrinsics
        enc = load_or_train(sg, grid, LearnedEncoderConfig(), CACHE, camera=cam)
        assert enc.report.loaded, m
        frames = []
        for q in qs:
            for s in root.scenes[q].sequences:
                if only_seq and s != only_seq:
                    continue
                seq = root.sequence(q, s)
                frames += [(f"{q}/{s}/{seq.frame_ids[k]}", seq.frame(k)) for k in range(len(seq))]
        print(dataset, m, len(frames), flush=True)
        res[m] = score(enc, frames, grid, sg.index_of_id)
    return res

if __name__ == "__main__":
    torch.set_num_threads(2)
    t0 = time.time()
    R = {}
    for spec in sys.argv[2:]:
        ds, _, only = spec.partition(":")
        R[ds] = run(ds, only or None)
    Path(sys.argv[1]).write_text(json.dumps(R, indent=1))
    print(time.time() - t0, "s")
