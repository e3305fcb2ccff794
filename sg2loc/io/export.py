"""Server-side pictures of a run: a top-down frame per snapshot, and the timeline as GIF or MP4.

No browser is involved: each frame is drawn with matplotlib (Agg) from the stored snapshot
alone (its particles, MLE and GT poses, errors) over the map's object footprints, so a
recording can be exported on a headless machine. An optional second run (``other``, A/B
compare) is drawn in a second colour map.

    frames = [render_topdown(scene, s) for s in snaps]
    write_animation("run.gif", frames, fps=4)      # or "run.mp4"
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sg2loc.core.scene import SceneGraph
from .visualize import instance_color

SKIP_LABELS = ("ceiling", "floor")
STRUCTURE = ("wall", "door", "window")


def _footprints(scene: SceneGraph) -> list[tuple[np.ndarray, tuple, float]]:
    """(hull xy (K, 2), rgb in [0, 1], top z) per object, lowest first."""
    from scipy.spatial import ConvexHull, QhullError

    out = []
    for o in scene.objects:
        if o.label in SKIP_LABELS or len(o.vertices) < 3:
            continue
        xy = np.asarray(o.vertices, float)[:, :2]
        try:
            hull = xy[ConvexHull(xy).vertices]
        except (QhullError, ValueError):
            continue
        c = (0.55, 0.55, 0.55) if o.label in STRUCTURE else tuple(v / 255 for v in instance_color(o.instance_id))
        out.append((hull, c, float(np.asarray(o.vertices)[:, 2].max())))
    return sorted(out, key=lambda t: t[2])


def _pose_arrow(ax, T, color, label):
    T = np.asarray(T, float)
    p = T[:3, 3]
    f = T[:3, 2].copy()
    f[2] = 0
    n = np.linalg.norm(f)
    f = f / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    ax.plot([p[0]], [p[1]], "o", color=color, ms=7, mec="white", mew=1.2, zorder=6, label=label)
    ax.arrow(p[0], p[1], 0.45 * f[0], 0.45 * f[1], width=0.03, color=color, zorder=6, length_includes_head=True)


def _cloud(ax, snap, cmap: str, size: float):
    if len(snap.xyz) == 0:
        return
    w = np.asarray(snap.weight, float)
    top = np.log10(max(w.max(), 1e-300))
    v = np.clip((np.log10(np.maximum(w, 1e-300)) - (top - 6.0)) / 6.0, 0, 1)
    order = np.argsort(v)  # heaviest drawn last (on top)
    xyz = np.asarray(snap.xyz, float)[order]
    ax.scatter(xyz[:, 0], xyz[:, 1], c=v[order], cmap=cmap, vmin=0, vmax=1, s=size, linewidths=0, zorder=4)


def render_topdown(scene: SceneGraph, snap, other=None, title: str | None = None,
                   labels: tuple[str, str] = ("A", "B"), size: tuple[int, int] = (640, 520)) -> np.ndarray:
    """One snapshot from above -> (H, W, 3) uint8 RGB (``size`` = (W, H) px).

    Particles coloured by weight (log, 6 decades; plasma), MLE (blue) and GT (green) arrows.
    ``other``: a second snapshot (A/B compare), drawn in viridis with an orange MLE.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    W, H = size
    fig = Figure(figsize=(W / 100, H / 100), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.86))
    for hull, c, _ in _footprints(scene):
        ax.fill(hull[:, 0], hull[:, 1], color=c, alpha=0.55, lw=0.6, ec=(0.3, 0.3, 0.3), zorder=2)
    lo, hi = np.asarray(scene.bounds_min, float), np.asarray(scene.bounds_max, float)
    ax.set_xlim(lo[0] - 0.3, hi[0] + 0.3)
    ax.set_ylim(lo[1] - 0.3, hi[1] + 0.3)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    _cloud(ax, snap, "plasma", 9)
    if other is not None:
        _cloud(ax, other, "viridis", 9)
    if snap.gt_pose is not None:
        _pose_arrow(ax, snap.gt_pose, (0.12, 0.67, 0.24), "GT")
    if snap.mle_pose is not None:
        _pose_arrow(ax, snap.mle_pose, (0.16, 0.39, 0.92), f"MLE {labels[0]}" if other is not None else "MLE")
    if other is not None and other.mle_pose is not None:
        _pose_arrow(ax, other.mle_pose, (0.95, 0.55, 0.08), f"MLE {labels[1]}")
    ax.legend(loc="lower right", fontsize=7, framealpha=0.8)

    def err(s):
        return "–" if s.pos_error is None else f"{s.pos_error:.2f} m / {s.rot_error:.0f}°"

    head = title or ""
    line = (f"step {snap.step} · round {snap.round + 1}/{snap.n_rounds} · frame {snap.frame + 1} · "
            f"{snap.phase} · N {snap.n_particles} · ESS {snap.ess:.0f} · error {err(snap)}")
    if other is not None:
        line = f"{labels[0]}: " + line + f"\n{labels[1]}: N {other.n_particles} · ESS {other.ess:.0f} · error {err(other)}"
    fig.text(0.02, 0.985, head, fontsize=9, weight="bold", va="top")
    fig.text(0.02, 0.95, line, fontsize=7.5, va="top")
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    return img


class ExportError(ValueError):
    """An export this machine cannot write (e.g. no MP4 encoder); the message is one line."""


def write_animation(path: str | Path, frames: list[np.ndarray], fps: float = 4.0) -> Path:
    """Frames (H, W, 3) uint8 -> ``.gif`` (Pillow, one GIF frame per frame) or ``.mp4`` (OpenCV,
    mp4v). -> the path. Raises :class:`ExportError` when this machine cannot encode MP4."""
    path = Path(path)
    if not frames:
        raise ValueError("no frames to write")
    ext = path.suffix.lower()
    if ext == ".gif":
        from PIL import Image

        ims = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
        ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(round(1000 / fps)), loop=0,
                    optimize=False)
    elif ext == ".mp4":
        try:
            import cv2
        except ImportError:
            raise ExportError("cannot write MP4 here: OpenCV is not installed (export a GIF instead)") from None
        h, w = frames[0].shape[:2]
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not vw.isOpened():
            raise ExportError("cannot write MP4 here: this OpenCV build has no mp4v encoder (export a GIF instead)")
        try:
            for f in frames:
                if f.shape[:2] != (h, w):
                    raise ValueError(f"all frames must be {w}x{h} px, got {f.shape[1]}x{f.shape[0]}")
                vw.write(np.ascontiguousarray(f[:, :, ::-1]))
        finally:
            vw.release()
    else:
        raise ValueError(f"{path}: choose a .gif or .mp4 file name")
    return path


def export_timeline(path: str | Path, scene: SceneGraph, snapshots: list, others: list | None = None,
                    fps: float = 4.0, title: str | None = None, labels: tuple[str, str] = ("A", "B"),
                    size: tuple[int, int] = (640, 520)) -> Path:
    """Every snapshot (and, if given, ``others[i]`` next to it) as one GIF/MP4."""
    frames = []
    for i, s in enumerate(snapshots):
        o = others[min(i, len(others) - 1)] if others else None
        frames.append(render_topdown(scene, s, o, title=title, labels=labels, size=size))
    return write_animation(path, frames, fps)
