"""Particle inspector: one pose (a particle by weight rank, the MLE, GT, or the round's best
single-frame likelihood) next to the query, term by term, with its weight and likelihood rank.

The scoring runs on the session's worker (:func:`inspect_snapshot`, via ``session.submit``)
with :func:`sg2loc.experiments.inspect.inspect_pose`: the same functions the filter scores particles with,
under the session's current parameters.
**Depth refine from this particle** runs the depth refinement from the chosen pose
(app/viewer/depth_refine.py).
"""

from __future__ import annotations

import numpy as np

from sg2loc.core.geometry import pose_from_state, pose_errors
from sg2loc.experiments.inspect import inspect_pose, likelihood_rank
from sg2loc.core.observation import score_poses
from sg2loc.io.visualize import depth_image

from .common import patch_grid_image, upscale_nearest
from .images import PANEL_WIDTH, blank

CHOICES = ("MLE", "GT", "best of round", "particle")
RESCORE_CAP = 3000  #: particles re-scored for the likelihood rank when a snapshot has no scores


def particle_log_likelihoods(session, snap) -> tuple[np.ndarray, str]:
    """Log-likelihoods of the snapshot's particles at its frame, and where they come from."""
    st = snap.state
    if snap.phase == "update" and st.last_scores is not None and st.particles is not None:
        order = np.argsort(-st.particles.log_w)[: len(snap.xyz)]
        return np.asarray(st.last_scores.log_likelihood, float)[order], "this update's scores"
    m = min(len(snap.xyz), RESCORE_CAP)
    if m == 0:
        return np.zeros(0), "no particles"
    loc = session.loc
    T = pose_from_state(np.asarray(snap.xyz[:m], float), np.asarray(snap.yaw[:m], float),
                        session.window.tilt(int(snap.frame)))
    sc, _ = score_poses(loc.caster, T, loc.observation(int(snap.frame), int(snap.round)), loc.config.observation,
                        loc.n_objects)
    return np.asarray(sc.log_likelihood, float), f"re-scored ({m} heaviest particles)"


PICK_TOLERANCE_RAD = 0.02  #: a click picks a particle within ~1.1° of the click ray (~15 px at 900 px, 50° fov)


def pick_particle(snap, origin, direction, tolerance: float = PICK_TOLERANCE_RAD,
                  point_size: float = 0.0) -> int | None:
    """Index (weight rank - 1) of the displayed particle a click ray hits, or None.

    ``origin`` and ``direction`` are the click ray (world), as viser's scene click gives them.
    A particle is hit when the angle between the ray and the direction to it is within
    ``tolerance`` rad (a screen-size tolerance: the same number of pixels near and far) or
    within its drawn radius (``point_size`` / 2 m). Of the hits, the one nearest to the ray in
    angle wins; among near-equal ones (within 20 %), the heaviest. Particles behind the camera
    are never hit.
    """
    if snap is None or len(snap.xyz) == 0:
        return None
    o, d = np.asarray(origin, float).reshape(3), np.asarray(direction, float).reshape(3)
    d = d / max(np.linalg.norm(d), 1e-12)
    p = np.asarray(snap.xyz, float) - o
    t = p @ d
    perp = np.linalg.norm(p - t[:, None] * d[None], axis=1)
    ang = np.arctan2(perp, np.maximum(t, 1e-9))
    tol = np.maximum(tolerance, np.arctan2(point_size / 2, np.maximum(t, 1e-9)))
    hit = (t > 0) & (ang <= tol)
    if not hit.any():
        return None
    best = ang[hit].min()
    near = np.flatnonzero(hit & (ang <= best * 1.2 + 1e-4))
    return int(near.min())  # the snapshot's particles are sorted heaviest first


def select_pose(session, snap, which: str, rank: int = 1, ll: np.ndarray | None = None):
    """The inspector's choice in ``snap``: (world_from_cam (4, 4), weight rank or None, title).
    ``ll``: the shown particles' log-likelihoods, for "best of round" (computed when None).
    One-line ValueError for an unknown choice or a pose the snapshot does not have."""
    if which not in CHOICES:
        raise ValueError(f"unknown pose {which!r} (choose from {', '.join(CHOICES)})")
    tilt = session.window.tilt(int(snap.frame))
    pose, weight_rank, title = None, None, which
    if which == "MLE":
        pose, weight_rank = snap.mle_pose, 1
    elif which == "GT":
        pose = snap.gt_pose
    elif which == "best of round":
        if ll is None:
            ll, _ = particle_log_likelihoods(session, snap)
        if len(ll):
            i = int(np.argmax(ll))
            pose = pose_from_state(snap.xyz[i:i + 1].astype(float), snap.yaw[i:i + 1].astype(float), tilt)[0]
            weight_rank, title = i + 1, f"best likelihood (particle of weight rank {i + 1})"
    else:
        i = int(np.clip(rank, 1, max(len(snap.xyz), 1))) - 1
        if len(snap.xyz):
            pose = pose_from_state(snap.xyz[i:i + 1].astype(float), snap.yaw[i:i + 1].astype(float), tilt)[0]
            weight_rank, title = i + 1, f"particle of weight rank {i + 1}"
    if pose is None:
        raise ValueError(f"this snapshot has no {which} pose")
    return np.asarray(pose, float), weight_rank, title


def inspect_snapshot(session, snap, which: str, rank: int = 1) -> dict:
    """Worker-thread work: the chosen pose's inspection, the MLE's and GT's, and the ranks."""
    if which not in CHOICES:
        raise ValueError(f"unknown pose {which!r} (choose from {', '.join(CHOICES)})")
    loc, k, r = session.loc, int(snap.frame), int(snap.round)
    ll, ll_src = particle_log_likelihoods(session, snap)
    pose, weight_rank, title = select_pose(session, snap, which, rank, ll)
    out = {"which": which, "rank": int(rank), "title": title, "frame": k, "round": r, "phase": snap.phase,
           "step": int(snap.step),
           "ll_source": ll_src, "n": int(snap.n_particles), "shown": int(len(snap.xyz))}
    main = inspect_pose(loc, pose, k, r)
    rows = {"selected": (main, weight_rank, pose)}
    if which != "MLE" and snap.mle_pose is not None:
        rows["MLE"] = (inspect_pose(loc, snap.mle_pose, k, r), 1, snap.mle_pose)
    if which != "GT" and snap.gt_pose is not None:
        rows["GT"] = (inspect_pose(loc, snap.gt_pose, k, r), None, snap.gt_pose)
    table = {}
    for name, (ins, wr, T) in rows.items():
        d = ins.as_dict()
        lr = likelihood_rank(ins.log_likelihood, ll) if len(ll) else None
        d.update(weight_rank=wr, likelihood_rank=None if lr is None else lr[0], of=None if lr is None else lr[1])
        if snap.gt_pose is not None:
            pe, re = pose_errors(np.asarray(T, float), snap.gt_pose)
            d.update(pos_error=float(pe), rot_error=float(re))
        table[name] = d
    out["table"] = table
    out["inspection"] = main
    out["pose"] = np.asarray(pose, float)
    return out


def _fmt(v, f="{:.3f}") -> str:
    return "–" if v is None else f.format(v)


TERMS = (("semantic", "observation.lambda_semantic", "lambda_semantic"),
         ("depth", "observation.lambda_depth", "lambda_depth"), ("rgb", "observation.lambda_rgb", "lambda_rgb"))


def deciding_term(res: dict, lambdas: dict[str, float] | None = None) -> str:
    """Which term made the selected pose score differently from the MLE (or, for the MLE, from
    GT): the largest λ-weighted difference. One markdown line ("" when there is nothing to compare)."""
    t = res["table"]
    lam = lambdas or {}
    a = t["selected"]

    def diffs(ref):
        b = t[ref]
        return {key: lam.get(name, 1.0) * (a[key] - b[key]) for key, _, name in TERMS
                if a.get(key) is not None and b.get(key) is not None}

    ref, parts = None, {}
    for cand in ("MLE", "GT"):  # the MLE, unless the selected pose is the MLE itself
        if cand in t:
            ref, parts = cand, diffs(cand)
            if any(abs(v) > 1e-9 for v in parts.values()):
                break
    if not parts or all(abs(v) <= 1e-9 for v in parts.values()):
        return ""  # the same scores as every reference: nothing decided between them
    b = t[ref]
    key = max(parts, key=lambda k: abs(parts[k]))
    ds = (a["combined"] or 0.0) - (b["combined"] or 0.0)
    word = "higher" if parts[key] > 0 else "lower"
    return (f"**decided by {key}**: its λ-weighted score is {abs(parts[key]):.3f} {word} than the {ref}'s "
            f"(the weighted sum s differs by {ds:+.3f}; the likelihood grows with s)")


def table_markdown(res: dict, lambdas: dict[str, float] | None = None) -> str:
    cols = list(res["table"])
    head = {"selected": res["title"]}
    lines = [f"**{res['title']}** · step {res['step']} ({res['phase']}), frame {res['frame'] + 1}, "
             f"round {res['round'] + 1}  ",
             "| | " + " | ".join(head.get(c, c) for c in cols) + " |",
             "|---|" + "---|" * len(cols)]
    keys = (("semantic (0–2) ↑", "semantic", "{:.3f}"), ("depth ↑", "depth", "{:.3f}"),
            ("RGB (SSIM) ↑", "rgb", "{:.3f}"),
            ("weighted sum s ↑", "combined", "{:.3f}"), ("log-likelihood ↑", "log_likelihood", "{:.2f}"),
            ("labels agreeing ↑", None, None), ("weight rank ↓", "weight_rank", "{:d}"),
            ("likelihood rank ↓", None, None), ("error to GT ↓", None, None))
    for label, key, f in keys:
        vals = []
        for c in cols:
            d = res["table"][c]
            if label.startswith("labels agreeing"):
                vals.append(f"{d['agree']}/{d['valid']}")
            elif label.startswith("likelihood rank"):
                vals.append("–" if d["likelihood_rank"] is None else f"{d['likelihood_rank']} of {d['of']}")
            elif label.startswith("error to GT"):
                vals.append("–" if "pos_error" not in d else f"{d['pos_error']:.2f} m / {d['rot_error']:.0f}°")
            else:
                vals.append(_fmt(d[key], f))
        lines.append(f"| {label} | " + " | ".join(vals) + " |")
    lines.append(f"\n{deciding_term(res, lambdas)}")
    lines.append(f"\n<small>↑ better is higher, ↓ better is lower. s_max {res['table'][cols[0]]['s_max']:.2f}; likelihood ranks among the "
                 f"{res['shown']} shown particles ({res['ll_source']}); scored with the current parameters</small>")
    return "\n".join(lines)


def pair(a: np.ndarray, b: np.ndarray, width: int = PANEL_WIDTH) -> np.ndarray:
    """Two small images side by side, upscaled (nearest) to ``width`` px in all."""
    half = width // 2 - 2
    ims = [upscale_nearest(np.ascontiguousarray(x), half) for x in (a, b)]
    h = max(i.shape[0] for i in ims)
    ims = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0)), constant_values=255) for i in ims]
    gap = np.full((h, 4, 3), 255, np.uint8)
    return np.ascontiguousarray(np.hstack([ims[0], gap, ims[1]]))


def images_of(ins, labels: dict[int, str] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(colour pair, depth pair, labels pair) images: query left, rendered right."""
    q = np.asarray(ins.query_rgb, float)
    if q.shape[-1] == 1:
        q = np.repeat(q, 3, axis=-1)
    to8 = lambda a: (np.clip(np.nan_to_num(a), 0, 1) * 255).astype(np.uint8)  # noqa: E731
    rgb = pair(to8(q), to8(ins.rgb))
    qd = ins.query_depth if ins.query_depth is not None else np.zeros_like(ins.depth)
    dep = pair(depth_image(qd), depth_image(ins.depth))
    pred = patch_grid_image(ins.predicted, PANEL_WIDTH // 2 - 2, labels=labels)  # labels: structure muted
    lab = np.hstack([pred, np.full((pred.shape[0], 4, 3), 255, np.uint8),
                     patch_grid_image(ins.labels, PANEL_WIDTH // 2 - 2, labels=labels)])
    return rgb, dep, np.ascontiguousarray(lab)


class InspectorView:
    """GUI of the inspector (built in the current GUI container: a tab of the image panel)."""

    def __init__(self, viewer):
        self.viewer = viewer
        g = viewer.target.gui
        self.which = g.add_dropdown("inspect", options=CHOICES, initial_value="MLE",
                                    hint="Which pose to score against the query (or click a particle in 3D)")
        self.rank = g.add_number("particle (weight rank)", 1, min=1, step=1,
                                 hint="1 = the heaviest particle; used when 'inspect' is 'particle'")
        self.btn = g.add_button("Inspect", icon=viser_icon())
        self.btn_depth = g.add_button(
            "Depth refine from this particle", icon=viser_icon(),
            hint="Run the depth refinement (preset refined) from the pose chosen above, carried to the window's "
                 "last frame by the odometry; draws its depth points before and after in the 3D view")
        self.md = g.add_markdown("Choose a pose and press **Inspect**, or click a particle in the 3D view.")
        self.img_rgb = g.add_image(blank(), label="colour at the rays: query | rendered", format="png")
        self.img_depth = g.add_image(blank(), label="depth: query | rendered (turbo, 0–6 m)", format="png")
        self.img_labels = g.add_image(blank(), label="patch labels: predicted | rendered", format="png")
        self.last: dict | None = None
        self._busy = False  #: a scoring is queued on the worker
        self.btn.on_click(lambda ev: self.request())
        self.btn_depth.on_click(lambda ev: self.request_depth())

    def request(self, which: str | None = None, rank: int | None = None) -> None:
        """Inspect the viewer's displayed snapshot (runs on the session worker)."""
        v = self.viewer
        if which is not None:
            self.which.value = which
        if rank is not None:
            self.rank.value = int(rank)
        snap = v.displayed()
        if snap is None:
            return
        w, rk = self.which.value, int(self.rank.value)
        self.md.content = f"scoring the {w} pose…"
        self._busy = True
        try:
            fut = v.session.submit(lambda: inspect_snapshot(v.session, snap, w, rk))
        except Exception as e:  # noqa: BLE001 - a closed session
            self._busy = False
            v.notify("Inspector", str(e), error=True)
            return

        def done(f):
            exc = f.exception()
            if exc is not None:
                self._busy = False
                self.md.content = f"**cannot inspect:** {exc}"
                return
            try:
                self.show(f.result())
            finally:
                self._busy = False
            shown = v.displayed()
            if shown is not None and int(shown.step) != int(f.result()["step"]):
                self.follow(shown, rescore=True)  # the timeline moved meanwhile

        fut.add_done_callback(done)

    def follow(self, snap, rescore: bool) -> None:
        """The view now shows ``snap``: re-score the same choice (the same weight rank) there
        (``rescore``: the timeline moved), or mark the shown inspection stale (a new live step;
        scoring every step would slow the run)."""
        res = self.last
        if res is None or snap is None or self._busy or int(res["step"]) == int(snap.step):
            return
        if rescore:
            self.request(res["which"], res.get("rank"))
            return
        note = (f"**stale:** inspected at step {res['step']}; the view shows step {snap.step} "
                "(press **Inspect**, or scrub the timeline, to re-score)  \n")
        if not self.md.content.startswith("**stale:**"):
            self.md.content = note + self.md.content

    def request_depth(self, which: str | None = None, rank: int | None = None) -> None:
        """Depth-refine from the chosen pose of the displayed snapshot (app/viewer/depth_refine.py)."""
        if which is not None:
            self.which.value = which
        if rank is not None:
            self.rank.value = int(rank)
        self.viewer.depth.request(self.which.value, int(self.rank.value), self.md)

    def _lambdas(self) -> dict[str, float]:
        o = self.viewer.session.config.observation
        return {name: float(getattr(o, name)) for _, _, name in TERMS}

    def show(self, res: dict) -> None:
        rgb, dep, lab = images_of(res["inspection"], self.viewer._names())
        with self.viewer.target.atomic():
            self.md.content = table_markdown(res, self._lambdas())
            self.img_rgb.image = rgb
            self.img_depth.image = dep
            self.img_labels.image = lab
        self.viewer.cameras.show_inspected(res["pose"])
        self.last = res  # last: everything above is drawn


def viser_icon():
    import viser

    return viser.Icon.ZOOM_IN
