"""Screenshots of the explorer's features on the shipped sample scenes (headless Chromium),
for docs/explorer.md:

    python -m app.feature_shots --out docs/img [--only timeline,inspector,...]

Writes explorer_<feature>.png: timeline (rewound), branches_before / branches_after (the
branch picker with two branches), inspector (GT scored lower than a wrong winner), compare
(A/B with both error curves), kidnap (teleport + gizmo), teaching (the explanation text),
lesson_depletion / lesson_ambiguity / lesson_symmetry, recordings (the Save/Export folder),
landing_recordings (the landing page's recordings list), replay (a recording opened from the
landing page's upload), export_gif_frame (one frame of the server-side GIF), learned_encoder
(the encoder picker on "learned": its predictions and confidence; the map's shipped or cached
weights, else trained first, minutes), depth_refine (a refined run at the refine phase: the depth
points before and after, the decision in the status line; 1600 x 1000), multimode (the
learned encoder on office/seq1 with the multimode preset at round 2's start: a cube per seeded
mode), learned_default (a sample scene opened from the landing page: the learned encoder's labels
on the first screen; 1600 x 1000), encoder_training (a generated room, no weights shipped: the
default learned encoder training, its progress in place of the predicted labels; 1600 x 1000).
Each shot is
driven through the UI (buttons, sliders, dropdowns, the landing page's file upload); Python
waits on the session's state and places this client's camera (closer to the room or to the
particles). Prints one line per screenshot.
"""

from __future__ import annotations

import argparse
import io
import re
import shutil
import tempfile
from pathlib import Path

from sg2loc.learned.choice import encoder_title

from .bench import ARGS, _wait, wait_viewer_ready

SHOTS = ("timeline", "branches", "inspector", "compare", "kidnap", "teaching", "lessons", "recordings",
         "landing", "export", "learned", "depth_refine", "multimode", "learned_default", "encoder_training")
WIDE = {"width": 1600, "height": 1000}  #: the issue-34 shots' viewport
# The refined preset at the teaching preset's sizes (depth_refine shot): minutes, not an hour, on 2 vCPUs.
REFINED_SHOT = {"init.cell_size": 0.4, "init.heights": "1.6", "init.samples_per_cell": 3, "observation.ssim_gray": True,
                "observation.ssim_window": 3, "patch_centre_rays": True, "resample.min_particles": 200,
                "resample.max_particles": 1000, "rounds.strides": "20,12", "rounds.box_sizes": "1.2",
                "rounds.yaw_sigmas": "0.2", "refine.frames": "last", "refine.n_views": 3, "display_cap": 1000}
DEPTH_SHOT = {"scene": "studio_rescan", "sequence": "seq0", "start": 0, "length": 8, "distance": 4.0}


def small_png(path: Path) -> None:
    """Re-save a screenshot as a 256-colour PNG (about a quarter of the size; fine for UI shots)."""
    from PIL import Image

    im = Image.open(path).convert("RGB")
    im.quantize(colors=256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE).save(path, optimize=True)


def wait(fn, timeout=120.0, what="condition"):
    return _wait(fn, timeout, what)


class Driver:
    """One headless Chromium page on one explorer viewer."""

    def __init__(self, ctx, srv, out: Path):
        self.ctx, self.srv, self.out = ctx, srv, out
        self.page = None
        self.viewer = None

    # ---- opening ----------------------------------------------------------------------
    def open(self, query: str = "", path: str | None = None):
        if self.page is not None:
            self.page.close()
            wait(lambda: self.viewer is None or self.viewer.closed, 30, "the old viewer to close")
        page = self.ctx.new_page()
        page.goto(path or f"{self.srv.url}/viewer/{query}")
        return self.attach(page)

    def attach(self, page):
        self.page = page
        sid = wait_viewer_ready(page)
        self.viewer = wait(lambda: self.srv.explorer.viewer_for_session(sid), 60, "the viewer")
        self.zoom(0.72)
        return self.viewer

    def zoom(self, factor: float = 0.6, shift=(0.0, 0.0, 0.0)):
        """Move this client's camera ``factor`` of the way from the map's home view to its target."""
        import numpy as np

        pos, target = self.viewer.map.home_view()
        pos, target = np.asarray(pos, float), np.asarray(target, float) + np.asarray(shift, float)
        cam = self.viewer.client.camera
        cam.position = target + factor * (pos - target)
        cam.look_at = target
        self.page.wait_for_timeout(500)

    def focus(self, xyz, distance: float = 4.0):
        """Look at ``xyz`` from the home view's direction, ``distance`` m away."""
        import numpy as np

        pos, target = (np.asarray(x, float) for x in self.viewer.map.home_view())
        dirn = (pos - target) / np.linalg.norm(pos - target)
        cam = self.viewer.client.camera
        cam.position = np.asarray(xyz, float) + distance * dirn
        cam.look_at = np.asarray(xyz, float)
        self.page.wait_for_timeout(500)

    @property
    def session(self):
        return self.viewer.session

    # ---- UI -----------------------------------------------------------------------------
    RUN_BUTTONS = ("Step", "Next frame", "Run round", "Run to end")

    def button(self, name: str):
        if name in self.RUN_BUTTONS:
            self.folder("Run", True)
        b = self.page.get_by_role("button", name=name, exact=True).first
        b.scroll_into_view_if_needed()
        b.click()

    def folder(self, title: str, open_: bool = True):
        """Open (or close) a GUI folder by its title."""
        loc = self.page.get_by_text(title, exact=True).first
        loc.scroll_into_view_if_needed()
        # The title is a Paper inside the folder's bordered Paper: open when the folder is taller.
        is_open = self.page.evaluate("(el) => el.parentElement.getBoundingClientRect().height > "
                                     "el.getBoundingClientRect().height + 30", loc.element_handle())
        if is_open != open_:
            loc.click()
            self.page.wait_for_timeout(400)

    def row_input(self, label: str):
        row = self.page.locator("label", has_text=label).first.locator(
            "xpath=ancestor::div[contains(@class,'Flex-root')][1]")
        return row.locator("input:not([type='hidden'])").first

    def number(self, label: str, value):
        box = self.row_input(label)
        box.scroll_into_view_if_needed()
        box.fill(str(value))
        box.press("Enter")

    def choose(self, label: str, option: str):
        box = self.row_input(label)
        box.scroll_into_view_if_needed()
        box.click()
        self.page.get_by_role("option", name=option, exact=True).first.click()

    def idle(self, timeout=300):
        """Wait until the session is idle and the viewer has drawn its newest snapshot (or its cursor)."""
        s, v = self.session, self.viewer
        wait(lambda: s.idle and v._shown is not None
             and (v.cursor is not None or v._shown[1] is s.latest()), timeout, "the session to be idle")
        self.page.wait_for_timeout(300)

    def run_to(self, pred, unit="Next frame", timeout=300):
        for _ in range(200):
            if pred():
                return
            self.button(unit)
            self.idle(timeout)
        raise TimeoutError("the condition was never reached")

    def top(self, text: str | None = None):
        """Scroll the control panel so ``text`` (default: the session header) is at its top."""
        loc = self.page.get_by_text(text, exact=True).first if text else self.page.get_by_text(
            re.compile(r"^SG2Loc explorer · session")).first
        loc.evaluate("(e) => e.scrollIntoView({block: 'start'})")
        self.page.wait_for_timeout(300)

    def height(self, h: int):
        self.page.set_viewport_size({"width": 1500, "height": h})
        self.page.wait_for_timeout(800)

    def scrub_to(self, index: int):
        self.number("snapshot", index)
        wait(lambda: self.viewer._shown[0] == index, 30, "the scrub")

    def hold_sigma(self, sigma: float):
        """Set σ while rewound: held until "Re-run from here"."""
        self.folder("Parameters", True)
        self.number("σ likelihood", sigma)
        wait(lambda: self.viewer.timeline.pending, 30, "the held σ")
        self.folder("Parameters", False)

    def rerun_here(self):
        self.button("Re-run from here")
        wait(lambda: len(self.session.branch_list()) == 2, 30, "the fork")
        self.idle()

    def shot(self, name: str, settle_ms: int = 2500):
        self.page.mouse.move(5, 5)
        self.page.wait_for_timeout(settle_ms)
        path = self.out / f"explorer_{name}.png"
        self.page.screenshot(path=str(path))
        small_png(path)
        sn = self.viewer.displayed() if self.viewer is not None else None
        what = "" if sn is None else (f"{self.session.spec.scene}/{self.session.spec.sequence} step {sn.step} "
                                      f"{sn.phase} frame {sn.frame + 1} N={sn.n_particles} "
                                      f"err={'–' if sn.pos_error is None else f'{sn.pos_error:.2f} m'}")
        print(f"{path}: {what}", flush=True)


def lesson(d: Driver, title: str):
    d.folder("Teaching", True)
    d.choose("lesson", title)
    d.button("Start lesson")
    from .viewer.teaching import LESSON_BY_TITLE

    ls = LESSON_BY_TITLE[title]
    wait(lambda: d.session.spec.scene == ls.scene and d.session.spec.start == ls.start
         and d.session.config.to_dict()["observation"]["sigma"] == ls.spec().overrides.get(
             "observation.sigma", d.session.config.observation.sigma)
         and d.session.n_snapshots == 1, 120, "the lesson to open")
    d.idle()
    return ls


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", help="scene root (default: sample_scenes/)")
    ap.add_argument("--out", default="docs/img")
    ap.add_argument("--only", default=",".join(SHOTS), help=f"comma-separated subset of {', '.join(SHOTS)}")
    a = ap.parse_args(argv)
    only = set(a.only.split(","))

    import httpx
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from .server import BackgroundServer

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with BackgroundServer(root=a.root, max_sessions=8) as srv, httpx.Client(base_url=srv.url, timeout=600) as api:
        ud = tempfile.mkdtemp(prefix="pw-feature-shots-")
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(ud, executable_path="/usr/bin/chromium", args=ARGS,
                                                       headless=True, viewport={"width": 1500, "height": 1100})
            d = Driver(ctx, srv, out)

            if "timeline" in only or "branches" in only:
                d.open("?scene=studio_rescan&sequence=seq0&length=6&preset=teaching")
                d.button("Run round")
                d.idle()
                d.button("Run to end")
                d.idle()
                d.folder("Run", False)
                d.scrub_to(4)
                d.shot("timeline")
                if "branches" in only:
                    d.folder("Plots", False)
                    d.hold_sigma(0.03)
                    d.page.get_by_text("Timeline", exact=True).first.scroll_into_view_if_needed()
                    d.shot("branches_before")
                    d.rerun_here()
                    d.button("Run to end")
                    d.idle()
                    d.folder("Plots", True)
                    d.row_input("branch").scroll_into_view_if_needed()
                    d.row_input("branch").click()
                    d.shot("branches_after", 1200)
                    d.page.keyboard.press("Escape")

            if "inspector" in only:
                d.open("?scene=symmetric&preset=teaching")
                lesson(d, "symmetric room → two modes until a view breaks the tie")
                # Frame 3's update: the MLE sits on the twin, and GT scores a little lower than it.
                d.run_to(lambda: d.session.latest().frame >= 2 and d.session.latest().phase == "update")
                d.page.get_by_text("Inspector", exact=True).first.click()
                d.choose("inspect", "GT")
                d.button("Inspect")
                wait(lambda: d.viewer.inspector.last is not None and d.viewer.inspector.last["which"] == "GT", 60,
                     "the inspector")
                t = d.viewer.inspector.last["table"]
                print(f"  inspector: GT log-lik {t['selected']['log_likelihood']:.2f} (rank "
                      f"{t['selected']['likelihood_rank']} of {t['selected']['of']}), MLE "
                      f"{t['MLE']['log_likelihood']:.2f}, MLE error {t['MLE'].get('pos_error', float('nan')):.2f} m")
                d.shot("inspector")
                d.page.get_by_text("Query and patch labels", exact=True).first.click()

            if "compare" in only:
                d.open("?scene=office&preset=teaching")
                lesson(d, "σ too small → particle depletion")
                d.button("Compare with the contrast (A/B)")
                wait(lambda: d.session.compare_id is not None, 60, "run B")
                d.idle()
                d.button("Run round")
                d.idle()
                d.folder("Timeline", False)
                d.folder("Teaching", False)
                d.page.locator(".u-legend").first.scroll_into_view_if_needed()
                a_mle, gt = d.session.latest().mle_pose[:3, 3], d.session.latest().gt_pose[:3, 3]
                d.focus((a_mle + gt) / 2, 7.0)
                d.shot("compare")

            if "kidnap" in only:
                d.open("?scene=studio_rescan&sequence=seq0&length=10&preset=teaching")
                d.run_to(lambda: d.session.latest().frame >= 3 and d.session.latest().phase == "update")
                d.folder("Timeline", False)
                d.folder("Kidnap and relocalize", True)
                d.choose("teleport to sequence", "seq1")
                d.number("teleport to frame", 15)
                d.button("Teleport the query")
                wait(lambda: d.session.segments[-1][0] == "seq1", 30, "the teleport")
                d.run_to(lambda: d.session.latest().frame >= 5 and d.session.latest().phase == "update")
                d.page.get_by_role("checkbox", name="pose estimate gizmo").check()
                wait(lambda: d.viewer.kidnap.gizmo is not None, 30, "the gizmo")
                for f in ("Run", "Timeline", "Query"):
                    d.folder(f, False)
                d.height(1600)
                d.top()
                d.shot("kidnap")
                d.height(1100)

            if "teaching" in only or "lessons" in only:
                d.open("?scene=office&preset=teaching")
                lesson(d, "σ too small → particle depletion")
                d.run_to(lambda: d.session.latest().frame >= 2)
                d.button("Step")  # a resample: teaching mode counts the survivors
                d.idle()
                for f in ("Run", "Timeline", "Plots", "Query", "Teaching"):
                    d.folder(f, False)
                d.top()
                d.shot("teaching")
                if "lessons" in only:
                    d.height(1700)
                    for key, title, frame in (
                            ("depletion", "σ too small → particle depletion", 4),
                            ("ambiguity", "encoder accuracy falls → ambiguity in the office", 2),
                            ("symmetry", "symmetric room → two modes until a view breaks the tie", 2)):
                        if key != "depletion":
                            lesson(d, title)
                        if key == "ambiguity":  # the rank scale shows the clusters (log: all alike)
                            d.folder("View", True)
                            d.choose("weight colour scale", "rank")
                            d.folder("View", False)
                        d.run_to(lambda: d.session.latest().frame >= frame and d.session.latest().phase == "update")
                        for f in ("Run", "Timeline", "Query"):
                            d.folder(f, False)
                        d.folder("Plots", True)
                        d.folder("Teaching", True)
                        if key == "depletion":
                            d.focus(d.session.latest().gt_pose[:3, 3], 7.0)
                        else:
                            d.zoom(0.85)
                        d.top("Plots")  # the plots, then the lesson's text
                        d.shot(f"lesson_{key}")
                    d.height(1100)

            if "learned" in only:
                d.open("?scene=studio_rescan&sequence=seq0&length=8&preset=teaching")
                d.folder("Encoder", True)
                d.choose("encoder", encoder_title("learned"))  # the default already; chosen as a user would
                wait(lambda: d.session.encoder_kind == "learned", 3600,
                     "the learned encoder (trained first when the map ships none and none is cached)")
                d.run_to(lambda: d.session.latest().frame >= 3 and d.session.latest().phase == "update")
                for f in ("Run", "Timeline", "Plots", "Query"):
                    d.folder(f, False)
                d.top()
                src = d.session.encoder_source or {}
                print(f"  learned encoder: {src.get('source')} {src.get('path')} held-out {src.get('held_out_accuracy')}")
                d.shot("learned_encoder")

            if "multimode" in only:
                # The learned encoder on office/seq1 (the window the multimode preset fixes on the
                # sample benchmark): round 2 starts around the modes pooled over round 1.
                d.open("?scene=office&sequence=seq1&length=10&preset=multimode")
                d.folder("Encoder", True)
                d.choose("encoder", encoder_title("learned"))
                wait(lambda: d.session.encoder_kind == "learned", 3600, "the learned encoder")
                d.session.step("round").result(timeout=1800)
                snap = d.session.step("phase").result(timeout=600)  # the re-initialisation
                d.idle(600)
                print(f"  {snap.phase}: " + ", ".join(f"mass {m:.2g} / {n} particles" for _, _, m, n in
                                                       snap.state.round_seeds))
                for f in ("Run", "Timeline", "Plots", "Query", "Encoder"):
                    d.folder(f, False)
                d.top()
                import numpy as np
                d.focus(np.mean([c for c, _, _, _ in snap.state.round_seeds[:2]], axis=0), 6.0)
                d.shot("multimode")

            if "depth_refine" in only:
                ctx.set_default_timeout(180_000)  # a loaded 2-vCPU machine renders the studio slowly
                d.open(f"?scene={DEPTH_SHOT['scene']}&sequence={DEPTH_SHOT['sequence']}&start={DEPTH_SHOT['start']}"
                       f"&length={DEPTH_SHOT['length']}&preset=teaching")  # a fast init; then refined:
                d.session.configure(preset="refined", overrides=REFINED_SHOT).result(timeout=60)
                d.session.reset().result(timeout=60)
                d.session.step("all").result(timeout=1800)  # minutes; the UI's Run to end does the same
                d.idle(1800)
                i = next(j for j, x in enumerate(d.session.snapshots()) if x.phase == "refine")
                d.viewer.show_index(i)  # as the timeline's scrub does
                dr = d.session.snapshot(i).depth_refine
                print(f"  refine phase: {'accepted' if dr.accepted else 'refused'} ({dr.reason}); cost "
                      f"{dr.cost_before:.3f} -> {dr.cost_after:.3f}, inliers {dr.inliers_before:.0%} -> "
                      f"{dr.inliers_after:.0%}, {dr.delta_yaw_deg:+.2f} deg, {dr.delta_m:.3f} m, {dr.points} points")
                for f in ("Run", "Timeline", "Plots", "Query"):
                    d.folder(f, False)
                d.folder("Depth refinement", True)
                d.page.set_viewport_size({"width": 1600, "height": 1000})
                d.top()
                d.focus(d.viewer.depth.after.points.mean(axis=0), DEPTH_SHOT["distance"])
                d.shot("depth_refine")
                d.page.set_viewport_size({"width": 1500, "height": 1100})
                ctx.set_default_timeout(30_000)

            if "learned_default" in only:
                # The landing page's button for studio_rescan/seq0: every default (the learned
                # encoder, shipped with the map; the default preset), nothing picked by hand.
                if d.page is not None:
                    d.page.close()
                page = ctx.new_page()
                page.set_viewport_size(WIDE)
                page.goto(srv.url + "/")
                page.locator("a[data-scene='studio_rescan'][data-sequence='seq0']").click()
                page.wait_for_url(re.compile(r"/viewer/"), timeout=60_000)
                d.attach(page)
                wait(lambda: d.session.encoder_kind == "learned" and d.viewer._shown is not None, 120,
                     "the first screen")
                d.idle()
                print(f"  {d.session.spec.preset} preset, encoder {d.session.encoder_source.get('source')}: "
                      f"{d.viewer.images.predicted.label}")
                d.shot("learned_default")
                d.page.set_viewport_size({"width": 1500, "height": 1100})

            if "encoder_training" in only:
                # A generated room (no encoder shipped, an empty cache): the default learned
                # encoder trains (minutes) while the steps wait; shot once the training stage runs.
                from sg2loc.synth.variants import build_variants

                from .session import LearnedOptions

                rooms = Path(ud) / "rooms"
                build_variants(rooms, 1)
                with BackgroundServer(root=rooms, learned=LearnedOptions(cache_dir=str(Path(ud) / "cache"))) as srv2:
                    if d.page is not None:
                        d.page.close()
                    page = ctx.new_page()
                    page.set_viewport_size(WIDE)
                    page.goto(srv2.url + "/viewer/?scene=room_000_rescan")
                    sid = wait_viewer_ready(page)
                    d.page, d.srv = page, srv2
                    d.viewer = wait(lambda: srv2.explorer.viewer_for_session(sid), 60, "the viewer")
                    d.zoom(0.72)
                    d.button("Next frame")  # queued behind the training
                    tr = wait(lambda: (t := d.session.encoder_training) and t["stage"].startswith("train")
                              and t["percent"] >= 10 and t["eta_s"] is not None and t, 1800, "the training stage")
                    print(f"  training: {tr}")
                    d.shot("encoder_training", 1500)
                    page.close()
                    d.page, d.viewer, d.srv = None, None, srv

            rec_bytes = None
            if "recordings" in only or "landing" in only or "export" in only:
                d.open("?scene=studio_rescan&sequence=seq0&length=6&preset=teaching")
                d.button("Run round")
                d.idle()
                d.scrub_to(4)  # a second branch: re-run from snapshot 4 with σ 0.5
                d.hold_sigma(0.5)
                d.rerun_here()
                d.button("Run round")
                d.idle()
                d.folder("Timeline", False)
                d.folder("Plots", False)
                d.folder("Recordings and export", True)
                with d.page.expect_download() as dl:
                    d.button("Save recording")
                rec_bytes = Path(dl.value.path()).read_bytes()
                wait(lambda: "sent" in d.viewer.recordings.md.content, 60, "the recording")
                d.shot("recordings")
                if "export" in only:
                    gif = api.get(f"/api/sessions/{d.session.id}/export.gif")
                    gif.raise_for_status()
                    im = Image.open(io.BytesIO(gif.content))
                    print(f"  export.gif: {im.n_frames} frames for {d.session.n_snapshots} snapshots")
                    im.seek(min(12, im.n_frames - 1))
                    im.convert("RGB").save(out / "explorer_export_gif_frame.png")
                    print(f"{out / 'explorer_export_gif_frame.png'}: frame {im.tell()} of the GIF")

            if "landing" in only and rec_bytes is not None:
                r = api.post("/api/recordings", content=rec_bytes, params={"name": "studio_rescan-two-branches.sg2rec"})
                r.raise_for_status()
                page = ctx.new_page()
                page.goto(srv.url + "/")
                page.locator(f"a[data-recording='{r.json()['id']}']").wait_for(timeout=30_000)
                page.wait_for_function("() => [...document.querySelectorAll('.card img')].every(i => i.naturalWidth > 0)",
                                       timeout=30_000)
                page.locator("#recordings").scroll_into_view_if_needed()
                page.wait_for_timeout(500)
                page.screenshot(path=str(out / "explorer_landing_recordings.png"))
                small_png(out / "explorer_landing_recordings.png")
                print(f"{out / 'explorer_landing_recordings.png'}: landing page, recordings section")
                # Upload a file through the landing page: it opens the viewer on the recording.
                f = Path(ud) / "uploaded-from-the-landing-page.sg2rec"
                f.write_bytes(rec_bytes)
                page.set_input_files("#recording-file", str(f))
                page.click("#recording-open")
                page.wait_for_url(re.compile(r"/viewer/"), timeout=60_000)
                if d.page is not None:
                    d.page.close()
                d.attach(page)
                assert d.session.replayed is not None and len(d.session.branch_list()) == 2
                d.folder("Run", False)
                d.folder("Plots", False)
                d.scrub_to(9)
                d.row_input("branch").click()
                d.shot("replay", 1200)
                d.page.keyboard.press("Escape")
            ctx.close()
        shutil.rmtree(ud, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
