"""A/B compare: run B (another config from the start, same seed, or another branch) in lockstep
with the current run A (the viewer always says "run A" / "run B": branches are "main", "fork 1", …), drawn next to it: B's particles in a second colour map (viridis; A
uses plasma), B's MLE as an orange frustum, B's position error dashed in the error plot, and
one shared timeline (snapshot i of A is shown with snapshot i of B)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import viser

from .common import pose_to_viser, weight_values

B_FRUSTUM = (240, 140, 20)
KEY_TEXT = ("<small>run A: plasma dots, blue MLE, solid curves · run B: viridis squares, orange MLE, "
            "dashed curves</small>")
IDLE_TEXT = "<small>no A/B compare running</small>  \n" + KEY_TEXT


def _viridis() -> np.ndarray:
    v = np.arange(256, dtype=np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(v, cv2.COLORMAP_VIRIDIS)[:, 0, ::-1].copy()


B_LUT = _viridis()

#: (label, dotted key or "encoder.<field>") the B run may change
B_PARAMS = (("σ likelihood", "observation.sigma"), ("motion noise (m)", "motion.sigma_trans"),
            ("encoder accuracy", "encoder.accuracy"), ("λ depth", "observation.lambda_depth"),
            ("λ RGB", "observation.lambda_rgb"), ("KLD ε", "resample.epsilon"),
            ("augmented MCL α_fast", "resample.alpha_fast"))


@dataclass
class ComparePayload:
    points: np.ndarray | None
    colors: np.ndarray | None
    mle: tuple | None
    text: str


class CompareView:
    def __init__(self, viewer, point_size: float = 0.05):
        self.viewer = viewer
        t = viewer.target
        g = t.gui
        self.cloud = t.scene.add_point_cloud("/particles_b", points=np.zeros((1, 3), np.float32),
                                             colors=np.zeros((1, 3), np.uint8), point_size=point_size,
                                             point_shape="square", precision="float32", visible=False)
        intr = viewer.session.window.intrinsics
        self.frustum = t.scene.add_camera_frustum(
            "/cams/mle_b", fov=float(2 * np.arctan2(intr.height / 2, intr.fy)), aspect=intr.width / intr.height,
            scale=0.45, color=B_FRUSTUM, thickness=0.02, cast_shadow=False, receive_shadow=False, visible=False)
        with g.add_folder("A/B compare", expand_by_default=False):
            self.param = g.add_dropdown("run B changes", options=tuple(lbl for lbl, _ in B_PARAMS),
                                        initial_value=B_PARAMS[0][0], hint="The one parameter run B differs in")
            self.value = g.add_number("run B value", 0.5, step=0.01, hint="Run B's value of that parameter")
            self.btn_start = g.add_button("Start A/B", icon=viser.Icon.ARROWS_SPLIT, color="orange",
                                          hint="Run B from the start with the same seed, in lockstep with A")
            self.btn_stop = g.add_button("Stop A/B", icon=viser.Icon.X, color="gray")
            self.md = g.add_markdown(IDLE_TEXT)
        self.btn_start.on_click(lambda ev: self.start())
        self.btn_stop.on_click(lambda ev: viewer.controls._call(viewer.session.stop_compare))

    def start(self) -> None:
        key = dict(B_PARAMS)[self.param.value]
        v = float(self.value.value)
        s = self.viewer.session
        if key.startswith("encoder."):
            self.viewer.controls._call(s.compare, encoder={key.split(".", 1)[1]: v})
        else:
            self.viewer.controls._call(s.compare, overrides={key: v})

    def prepare(self, index: int) -> ComparePayload:
        s = self.viewer.session
        snaps = s.compare_snapshots()
        if s.compare_id is None or not snaps:
            return ComparePayload(None, None, None, "")
        b = snaps[min(index - s._dropped, len(snaps) - 1)] if index >= 0 else snaps[-1]
        vals, _ = weight_values(np.asarray(b.weight, float), "log")
        cols = B_LUT[np.clip(np.round(vals * 255), 0, 255).astype(np.intp)] if len(vals) else None
        mle = pose_to_viser(b.mle_pose) if b.mle_pose is not None else None
        name = s.branches[s.compare_id].name
        err = "–" if b.pos_error is None else f"{b.pos_error:.2f} m / {b.rot_error:.0f}°"
        text = (f"**run A**: branch {s.branch.name} · **run B**: branch {name} "
                f"({s.branches[s.compare_id].note}) · {b.phase} · N {b.n_particles} · "
                f"ESS {b.ess:.0f} · error **{err}**  \n{KEY_TEXT}")
        return ComparePayload(np.asarray(b.xyz, np.float32) if len(b.xyz) else None, cols, mle, text)

    def apply(self, p: ComparePayload) -> None:
        if p.points is None:
            if self.cloud.visible or self.md.content != IDLE_TEXT:
                self.hide()
            return
        self.cloud.points = p.points
        self.cloud.colors = p.colors
        self.cloud.visible = True
        if p.mle is not None:
            self.frustum.position, self.frustum.wxyz = p.mle
            self.frustum.visible = True
        self.md.content = p.text

    def hide(self) -> None:
        self.cloud.visible = False
        self.frustum.visible = False
        self.md.content = IDLE_TEXT  # no stale "run B" line once the compare ended
