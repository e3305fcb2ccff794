"""Guided teaching mode: what the phase that just ran did, in words and with its live numbers,
and three ready-made lessons (each opens a scene with parameters chosen to show one effect).

:func:`explain` is pure (two snapshots and a config in, markdown out) so it is unit-tested.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sg2loc.core.filter import top_modes

from .controls import rays_short


def _err(s) -> str:
    return "unknown (no GT)" if s.pos_error is None else f"{s.pos_error:.2f} m / {s.rot_error:.0f}°"


def _spread(s) -> float | None:
    """Weighted std. dev. (m) of the displayed particles' xy positions."""
    if len(s.xyz) < 2:
        return None
    w = np.asarray(s.weight, float)
    if w.sum() <= 0:
        return None
    w = w / w.sum()
    xy = np.asarray(s.xyz, float)[:, :2]
    m = (w[:, None] * xy).sum(0)
    return float(np.sqrt((w * ((xy - m) ** 2).sum(1)).sum()))


def weight_modes(ps, sep: float = 1.0, min_mass: float = 0.1) -> list[tuple[int, float]]:
    """The separated modes of a particle set's weights: greedy clusters (``sg2loc.core.filter.top_modes``,
    ``sep`` m apart, any heading) holding at least ``min_mass`` of the weight. -> [(index, mass)]."""
    if ps is None or len(ps) == 0:
        return []
    return [(i, m) for i, m in top_modes(ps, 8, sep, np.inf) if m >= min_mass]


def distinct_particles(ps) -> int:
    """How many particles sit at different positions (after a resample: how many survived)."""
    if ps is None or len(ps) == 0:
        return 0
    return int(len(np.unique(np.round(np.asarray(ps.xyz, float), 6), axis=0)))


def few_distinct(nd: int, n: int) -> bool:
    """``nd`` distinct of ``n`` particles is a collapse (copies of a handful)."""
    return nd <= max(3, n // 50)


def depletion_text(nd: int, n: int, earlier) -> str:
    """The resample's sentence on how many distinct particles survive. ``earlier``: the previous
    resample snapshot of this round (None: this is the round's first, or the first after a
    re-initialisation).

    A collapse at the first resample after an (re-)initialisation is healthy: the first update
    scores a coarse grid and one cell wins; the next predict's motion noise spreads the copies
    again (the default sample run: 1 distinct at frame 1, 38 by frame 3). It is *depletion* only
    when the cloud stays collapsed: this resample and the one before in the round both left few
    (the σ lesson: 1-2 distinct at every resample)."""
    word = "particle survives" if nd == 1 else "particles survive"
    if not few_distinct(nd, n):
        return f" **{nd}** distinct {word}."
    e_nd = None if earlier is None or earlier.state is None or earlier.state.particles is None \
        else distinct_particles(earlier.state.particles)
    if e_nd is not None and few_distinct(e_nd, int(earlier.n_particles)):
        return (f" Only **{nd}** distinct {word}, as after the previous resample (**{e_nd}**) — "
                "particle depletion: the cloud is copies of a few, and the motion noise no longer "
                "spreads them into new candidates (σ too small makes one particle win every update).")
    if e_nd is None:
        return (f" Only **{nd}** distinct {word}: the first update of a grid lets the best cells win; "
                "the next predict's motion noise spreads the copies again (if the next resample still "
                "leaves this few, that is particle depletion).")
    return f" Only **{nd}** distinct {word} (**{e_nd}** after the previous resample)."


def explain(prev, snap, config, window_length: int | None = None, earlier=None) -> str:
    """Markdown: what ``snap``'s phase did (``prev``: the snapshot before it, or None; for a
    resample, ``earlier``: the round's previous resample snapshot, see :func:`depletion_text`)."""
    ph = snap.phase
    cfg = config
    n = snap.n_particles
    spread = _spread(snap)
    sp = "" if spread is None else f" Their spread (weighted std. dev. in xy) is **{spread:.2f} m**."
    L = f"/{window_length}" if window_length else ""
    st = snap.state
    if ph == "init":
        return (f"**Init** spread **{n}** particles uniformly over the floor: a grid of "
                f"{cfg.init.cell_size:g} m cells × {len(cfg.init.heights)} camera heights × "
                f"{cfg.init.samples_per_cell} poses each, all with the same weight. The filter knows nothing yet, "
                f"so every place and heading is equally likely.{sp}")
    if ph == "reinit":
        if snap.box is not None and snap.round > 0 and prev is not None and prev.phase == "update":
            c, e = snap.box
            seeds = st.round_seeds
            if len(seeds) > 1:  # rounds.reinit_modes > 1 (the multimode / reference presets)
                return (f"**Reinit** (round {snap.round + 1}/{snap.n_rounds}, {rays_short(cfg, snap.stride)}): the "
                        f"previous round ended with its MLE {_err(prev)} from GT. The **{len(seeds)}** heaviest modes "
                        f"it held over its frames were brought back to the first frame through the odometry, and "
                        f"**{n}** particles were drawn in {e:g} m cubes around them: **{seeds[0][3]}** around the "
                        f"heaviest (mass {seeds[0][2]:.2g}, the orange box), the rest around the others (darker boxes; "
                        f"masses {', '.join(f'{m:.2g}' for _, _, m, _ in seeds[1:])}), so a place the round held for "
                        f"a while gets another chance at finer rays.")
            return (f"**Reinit** (round {snap.round + 1}/{snap.n_rounds}, {rays_short(cfg, snap.stride)}): the previous "
                    f"round ended with its MLE {_err(prev)} from GT. Its best pose was brought back to the first "
                    f"frame through the odometry, and **{n}** particles were drawn in a {e:g} m cube around it "
                    f"(the orange box). The window is replayed with finer rays.")
        if snap.box is not None:
            return (f"**Pose estimate**: **{n}** particles were placed in a {snap.box[1]:g} m cube around the "
                    f"pose you set (as AMCL's \"2D pose estimate\"); the next update scores them.")
        return (f"**Global re-initialisation** (kidnap recovery): the estimate was thrown away and **{n}** "
                f"particles spread over the whole floor again, at frame {snap.frame + 1}.")
    if ph == "predict":
        return (f"**Predict** moved all **{n}** particles by the odometry from frame {snap.frame} to "
                f"{snap.frame + 1}{L}, each with its own noise (σ {cfg.motion.sigma_trans:g} m, "
                f"{cfg.motion.sigma_rot:g} rad). The weights did not change; the cloud only moved and blurred."
                f"{sp}")
    if ph == "update":
        ess0 = prev.ess if prev is not None else None
        fell = "" if ess0 is None else f"ESS fell from **{ess0:.0f}** to **{snap.ess:.0f}**"
        if ess0 is not None and snap.ess > ess0:
            fell = f"ESS rose from **{ess0:.0f}** to **{snap.ess:.0f}**"
        sem = None if snap.score_semantic is None or len(snap.score_semantic) == 0 else float(snap.score_semantic[0])
        best = "" if sem is None else f" The winner's semantic score is {sem:.2f} of 2."
        nm = len(weight_modes(st.particles)) if st is not None and st.particles is not None else None
        modes = "" if not nm else (" The weight sits in **one** mode." if nm == 1 else
                                   f" The weight sits in **{nm}** separated modes (≥ 10 % each, 1 m apart): "
                                   f"several places explain the query.")
        return (f"**Update** (frame {snap.frame + 1}{L}, {rays_short(cfg, snap.stride)}): each particle's view of the "
                f"coarse map was ray-cast and compared with the query (patch labels, depth, colour); the weight "
                f"was multiplied by exp(-(s_max - s)² / 2σ²) with σ = {cfg.observation.sigma:g}. "
                f"{fell + '.' if fell else ''}{best}{modes} The MLE is now {_err(snap)} from GT.{sp}")
    if ph == "resample":
        ess0 = prev.ess if prev is not None else snap.ess
        bins = f" in **{snap.kld_bins}** bins" if snap.kld_bins is not None else ""
        inj = getattr(st, "injected", 0)
        aug = (f" Augmented MCL injected **{inj}** random particles (w_fast/w_slow = "
               f"{st.w_fast / st.w_slow:.2f})." if inj and st.w_slow > 0 else
               (f" **{inj}** random particles were injected." if inj else ""))
        kind = "KLD-sampling" if cfg.resample.adaptive else "fixed-size resampling"
        nd = distinct_particles(st.particles) if st is not None and st.particles is not None else None
        dist = "" if nd is None else depletion_text(nd, n, earlier)
        return (f"**Resample** ({kind}): ESS was **{ess0:.0f}** of {prev.n_particles if prev else n}; "
                f"resampling keeps **{n}** particles{bins}, drawn in proportion to their weights, so heavy "
                f"particles are copied and light ones vanish.{dist} All weights are equal again.{aug}{sp}")
    if ph == "refine":
        r = snap.refine
        how = "" if r is None else f" ({'accepted' if r.accepted else 'not accepted'}: {r.reason})"
        d = getattr(snap, "depth_refine", None)
        depth = "" if d is None else ("the depth refinement (the window's query depth aligned to the map) was "
                                      + ("accepted; " if d.accepted else f"refused ({d.reason}); "))
        pnp = "" if r is None and d is not None else f"PnP on rendered views polished the final pose{how}"
        return f"**Refine**: {depth}{pnp}. Final error {_err(snap)}.".replace("; .", ".")
    if ph == "done":
        return f"**Done.** Final error {_err(snap)}."
    return ""


@dataclass(frozen=True)
class Lesson:
    """A ready-made scene, window and parameter set that shows one effect, and the setting to
    compare it with (``contrast_*``: what changes for the "healthy" run)."""

    key: str
    title: str
    scene: str
    sequence: str
    start: int
    length: int
    preset: str
    overrides: dict = field(default_factory=dict)
    #: all three settings of the simulated encoder (accuracy, same_class_share, noise): each lesson
    #: turns the oracle's knobs on purpose (the explorer says it is the oracle)
    encoder: dict = field(default_factory=dict)
    contrast_overrides: dict = field(default_factory=dict)
    contrast_encoder: dict = field(default_factory=dict)
    contrast: str = ""  #: the contrast in words (the lesson panel)
    text: str = ""

    def spec(self, contrast: bool = False, seed: int | None = None):
        """The :class:`app.session.SessionSpec` of the lesson (or of its contrast run)."""
        from ..session import SessionSpec

        ov = {**self.overrides, **(self.contrast_overrides if contrast else {})}
        enc = {"kind": "simulated", **self.encoder, **(self.contrast_encoder if contrast else {})}
        return SessionSpec(scene=self.scene, sequence=self.sequence, start=self.start, length=self.length,
                           preset=self.preset, overrides=ov, encoder=enc, seed=seed)


DEFAULT_ENCODER = {"accuracy": 0.9, "same_class_share": 0.5, "noise": 0.1}  #: a good encoder (the lessons' base)

# The settings below were chosen by running each lesson headless (tests/test_lessons.py asserts
# the effect; docs/explorer.md has the numbers): the sample scenes are easy at the defaults, so
# each lesson picks a window and parameters where the effect is plain to see.
LESSONS = (
    Lesson("depletion", "σ too small → particle depletion", "office", "seq1", 21, 6, "teaching",
           {"observation.sigma": 0.03}, dict(DEFAULT_ENCODER), {"observation.sigma": 0.3}, {},
           "σ 0.3 instead of 0.03",
           "With σ = 0.03 the likelihood is so sharp that after each update one particle carries almost "
           "all the weight: **ESS** stays at ~1 (particle plot) and resampling makes every particle a copy "
           "of that one (teaching mode says how many distinct ones survive). This window starts on a view "
           "that a wrong pose explains best, and with nothing left to explore the filter never leaves it: "
           "round 1 ends about 1.5 m off. Then go back to the first update (Timeline), set σ to 0.3 "
           "(Parameters) and **Re-run from here**, or start an A/B compare on σ: the cloud stays wide, "
           "and the error falls to 0.1–0.2 m."),
    Lesson("ambiguity", "encoder accuracy falls → ambiguity in the office", "office", "seq2", 8, 8, "teaching",
           {"observation.sigma": 0.8, "init.cell_size": 0.25, "init.samples_per_cell": 6},
           {"accuracy": 0.3, "same_class_share": 1.0, "noise": 0.1}, {}, dict(DEFAULT_ENCODER),
           "encoder accuracy 0.9 instead of 0.3",
           "The office has four identical desks and chairs. At encoder accuracy 0.3, every wrong patch "
           "names another object *of the same class*, so the patch labels fit several desks almost equally "
           "well: the weights keep **two or three separated clusters** (teaching mode counts them) for three "
           "frames before one wins. Start an A/B compare on \"encoder accuracy\" with 0.9 (or raise it in "
           "the Encoder panel and re-run from the start): there the clusters merge into one after the "
           "first frame."),
    Lesson("symmetry", "symmetric room → two modes until a view breaks the tie", "symmetric", "seq2", 0, 10,
           "teaching", {"observation.sigma": 0.8, "init.cell_size": 0.25, "init.samples_per_cell": 6},
           {"accuracy": 0.5, "same_class_share": 1.0, "noise": 0.1}, {}, {}, "",
           "This room is the same when turned by 180° about its centre: every object has a twin. The encoder "
           "here confuses each object with its twin half the time, so a pose and its rotated twin explain "
           "the query equally well: the particles split into **two modes** on opposite sides, with similar "
           "weights, and the MLE flips between them (the error jumps by ~3 m). Use the inspector on GT and on "
           "the other mode. After a few frames the views have, by chance, said the true twin's name more often "
           "and the other mode dies. Step with **Next frame** and watch the entropy plot."),
)
LESSON_BY_TITLE = {ls.title: ls for ls in LESSONS}
LESSON_BY_KEY = {ls.key: ls for ls in LESSONS}
