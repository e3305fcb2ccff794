"""Cameras: the GT frustum (green) carrying the query image, the MLE frustum (blue) carrying
the coarse map rendered at the MLE, both trajectories, the round's search box, and moving a
client's camera to the MLE or GT pose."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sg2loc.io.visualize import render_map

from .common import BOX_COLOR, GT_COLOR, MLE_COLOR, MODE_BOX_COLOR, pose_to_viser, resize_width

MAX_MODE_BOXES = 7  #: cubes drawn for the modes after the heaviest (rounds.reinit_modes <= 8 in the presets)

INSPECT_COLOR = (225, 30, 120)  #: the inspector's pose: pink (the scene graph's "same class" edges are purple)
IMAGE_WIDTH = 200  #: px of the images drawn on the frustums
RENDER_WIDTH = 160  #: px of the MLE render (a full ray cast per step; kept small)


@dataclass
class CameraPayload:
    gt: tuple | None  #: (position, wxyz)
    mle: tuple | None
    gt_image: np.ndarray | None  #: only when the frame changed
    mle_image: np.ndarray | None
    gt_path: np.ndarray | None  #: (S, 2, 3) or None (hidden)
    est_path: np.ndarray | None
    box: tuple | None  #: (centre (3,), edge) or None (hidden)
    mode_boxes: tuple = ()  #: ((centre (3,), edge), ...) of the other modes a multi-mode re-initialisation seeded


def _segments(points: list) -> np.ndarray | None:
    if len(points) < 2:
        return None
    P = np.asarray(points, np.float32)
    return np.stack([P[:-1], P[1:]], 1)


class CamerasView:
    def __init__(self, target, intrinsics, scale: float = 0.5):
        self.target = target
        self.set_intrinsics(intrinsics, scale)
        self._frame_key = None
        self._box: tuple | None = None  # (round, centre, edge)
        self.last_gt: np.ndarray | None = None
        self.last_mle: np.ndarray | None = None

    def set_intrinsics(self, intr, scale: float = 0.5) -> None:
        """(Re)create the frustums for a camera model (on open / scene change)."""
        for name in ("gt_frustum", "mle_frustum", "gt_path", "est_path", "box", "inspected", "teleport"):
            h = getattr(self, name, None)
            if h is not None:
                h.remove()
        self.intr = intr
        fov = float(2 * np.arctan2(intr.height / 2, intr.fy))
        aspect = intr.width / intr.height
        sc = self.target.scene
        blank = np.zeros((max(1, int(IMAGE_WIDTH / aspect)), IMAGE_WIDTH, 3), np.uint8)
        self.gt_frustum = sc.add_camera_frustum("/cams/gt", fov=fov, aspect=aspect, scale=scale, color=GT_COLOR,
                                                image=blank, format="jpeg", thickness=0.02,
                                                cast_shadow=False, receive_shadow=False, visible=False)
        self.mle_frustum = sc.add_camera_frustum("/cams/mle", fov=fov, aspect=aspect, scale=scale, color=MLE_COLOR,
                                                 image=blank, format="jpeg", thickness=0.02,
                                                 cast_shadow=False, receive_shadow=False, visible=False)
        z = np.zeros((1, 2, 3), np.float32)
        self.gt_path = sc.add_line_segments("/cams/gt_path", z, GT_COLOR, thickness=0.02, visible=False)
        self.est_path = sc.add_line_segments("/cams/est_path", z, MLE_COLOR, thickness=0.02, visible=False)
        self.box = sc.add_box("/cams/search_box", color=BOX_COLOR, dimensions=(1.0, 1.0, 1.0), wireframe=True,
                              cast_shadow=False, receive_shadow=False, visible=False)
        # The other modes of a multi-mode re-initialisation (rounds.reinit_modes): darker cubes.
        self.mode_boxes = [sc.add_box(f"/cams/mode_box_{i}", color=MODE_BOX_COLOR, dimensions=(1.0, 1.0, 1.0),
                                      wireframe=True, cast_shadow=False, receive_shadow=False, visible=False)
                           for i in range(MAX_MODE_BOXES)]
        self._render_intr = intr.scaled(RENDER_WIDTH, max(1, int(round(RENDER_WIDTH * intr.height / intr.width))))
        self._frame_key = None
        self._box = None
        self.inspected = None
        self.teleport = sc.add_camera_frustum("/cams/teleport", fov=fov, aspect=aspect, scale=scale, color=GT_COLOR,
                                              thickness=0.04, cast_shadow=False, receive_shadow=False, visible=False)
        self.teleport_label = sc.add_label("/cams/teleport/label", "the query after the teleport",
                                           position=(0.0, 0.0, -0.1), font_screen_scale=1.0, visible=True)

    def prepare(self, session, snap, estimate: bool | None = None) -> CameraPayload:
        win = session.window
        k = int(snap.frame)
        # No estimate before the first update (uniform weights: the "MLE" would be particle 0),
        # nor after a global re-initialisation until the next update (``estimate``).
        if estimate is None:
            estimate = snap.phase != "init"
        mle_pose = snap.mle_pose if estimate else None
        gt = pose_to_viser(snap.gt_pose) if snap.gt_pose is not None else None
        mle = pose_to_viser(mle_pose) if mle_pose is not None else None
        self.last_gt = None if snap.gt_pose is None else np.asarray(snap.gt_pose, float)
        self.last_mle = None if mle_pose is None else np.asarray(mle_pose, float)
        key = (id(win), k)
        gt_img = None
        if key != self._frame_key:
            gt_img = resize_width(np.asarray(win.frames[k].rgb), IMAGE_WIDTH)
            self._frame_key = key
        mle_img = None
        if mle_pose is not None:
            rgb, _, _ = render_map(session.graph, mle_pose, self._render_intr)
            mle_img = rgb
        gts = [win.gt(j)[:3, 3] for j in range(k + 1) if win.gt(j) is not None]
        est = [T[:3, 3] for r, f, T in snap.state.frame_mles if r == snap.round] if mle_pose is not None else []
        if snap.box is not None:
            others = tuple(np.asarray(c, float) for c, _, _, _ in snap.state.round_seeds[1:MAX_MODE_BOXES + 1])
            self._box = (snap.round, np.asarray(snap.box[0], float), float(snap.box[1]), others)
        box, modes = None, ()
        if self._box is not None and self._box[0] == snap.round and snap.phase not in ("refine", "done") \
                and snap.round > 0:
            box = (self._box[1], self._box[2])
            modes = tuple((c, self._box[2]) for c in self._box[3])
        return CameraPayload(gt, mle, gt_img, mle_img, _segments(gts), _segments(est), box, modes)

    def apply(self, p: CameraPayload) -> None:
        for fr, pose, img in ((self.gt_frustum, p.gt, p.gt_image), (self.mle_frustum, p.mle, p.mle_image)):
            if pose is None:
                fr.visible = False
                continue
            fr.position, fr.wxyz = pose
            if img is not None:
                fr.image = img
            fr.visible = True
        for h, seg in ((self.gt_path, p.gt_path), (self.est_path, p.est_path)):
            if seg is None:
                h.visible = False
            else:
                h.points = seg
                h.visible = True
        if p.box is None:
            self.box.visible = False
        else:
            c, e = p.box
            self.box.position = tuple(float(v) for v in c)
            self.box.dimensions = (e, e, e)
            self.box.visible = True
        for i, h in enumerate(self.mode_boxes):
            if i < len(p.mode_boxes):
                c, e = p.mode_boxes[i]
                h.position = tuple(float(v) for v in c)
                h.dimensions = (e, e, e)
                h.visible = True
            elif h.visible:
                h.visible = False

    def reset(self) -> None:
        self._frame_key = None
        self._box = None

    def show_inspected(self, T) -> None:
        """A pink frustum at the pose the inspector scored (None hides it)."""
        if getattr(self, "inspected", None) is None:
            fov = float(2 * np.arctan2(self.intr.height / 2, self.intr.fy))
            self.inspected = self.target.scene.add_camera_frustum(
                "/cams/inspected", fov=fov, aspect=self.intr.width / self.intr.height, scale=0.35,
                color=INSPECT_COLOR, thickness=0.025, cast_shadow=False, receive_shadow=False, visible=False)
        if T is None:
            self.inspected.visible = False
            return
        self.inspected.position, self.inspected.wxyz = pose_to_viser(T)
        self.inspected.visible = True

    def show_teleport(self, T) -> None:
        """A thick green frustum where the query jumps to (the next frame's GT after a teleport),
        drawn at once, before the filter sees that frame; None hides it."""
        if T is None:
            self.teleport.visible = False
            return
        self.teleport.position, self.teleport.wxyz = pose_to_viser(np.asarray(T, float))
        self.teleport.visible = True

    def view_from(self, client, which: str) -> bool:
        """Move ``client``'s camera to the MLE or GT pose (False if there is none yet)."""
        T = self.last_mle if which == "mle" else self.last_gt
        if T is None or client is None:
            return False
        pos, wxyz = pose_to_viser(T)
        with client.atomic():
            client.camera.position = pos  # position first: the wxyz setter derives look_at from it
            client.camera.wxyz = wxyz
            client.camera.fov = float(2 * np.arctan2(self.intr.height / 2, self.intr.fy))
        return True
