"""Screenshots of the explorer in headless Chromium, for the docs and for looking at.

    python -m app.screenshots --out test-artifacts/screens [--root DIR]

Writes start.png (after init), round1.png (end of round 1), converged.png (done), and
failure.png: the symmetric room with a weak encoder (accuracy 0.3) on a short window, where the
filter settles in the mirror-image pose. Prints one line per screenshot with the errors.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from .bench import ARGS, _wait, wait_viewer_ready


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root")
    ap.add_argument("--out", default="test-artifacts/screens")
    ap.add_argument("--scene", help="scene of the start/round1/converged shots (default: the server's)")
    ap.add_argument("--failure", default="symmetric:seq0:20:5:0.3", help="scene:sequence:start:length:accuracy")
    a = ap.parse_args(argv)

    import httpx
    from playwright.sync_api import sync_playwright

    from .server import BackgroundServer

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with BackgroundServer(root=a.root) as srv, httpx.Client(base_url=srv.url, timeout=600) as api:
        ud = tempfile.mkdtemp(prefix="pw-shots-")
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(ud, executable_path="/usr/bin/chromium", args=ARGS,
                                                       headless=True, viewport={"width": 1400, "height": 900})

            def open_viewer(query: str):
                page = ctx.new_page()
                page.goto(f"{srv.url}/viewer/{query}")
                return page, wait_viewer_ready(page)

            def shot(page, sid, name):
                page.wait_for_timeout(2500)
                page.screenshot(path=str(out / name))
                st = api.get(f"/api/sessions/{sid}/state").json()
                print(f"{out / name}: {st['scene']} round {st['round'] + 1}/{st['n_rounds']} frame {st['frame'] + 1} "
                      f"{st['phase']} N={st['n_particles']} error {st['pos_error']:.2f} m {st['rot_error']:.1f}°")

            q = f"?scene={a.scene}&preset=teaching" if a.scene else "?preset=teaching"  # fast: minutes in all
            page, sid = open_viewer(q)
            shot(page, sid, "start.png")
            page.get_by_role("button", name="Run round", exact=True).click()
            _wait(lambda: api.get(f"/api/sessions/{sid}/state").json()["next_phase"] == "reinit", 300)
            shot(page, sid, "round1.png")
            page.get_by_role("button", name="Run to end", exact=True).click()
            _wait(lambda: api.get(f"/api/sessions/{sid}/state").json()["done"], 600)
            shot(page, sid, "converged.png")
            page.get_by_text("View", exact=True).click()
            page.get_by_role("button", name="View from MLE camera").click()
            shot(page, sid, "view_from_mle.png")
            page.close()

            scene, seq, start, length, acc = a.failure.split(":")
            page, sid = open_viewer(f"?scene={scene}&sequence={seq}&start={start}&length={length}&preset=teaching")
            # a failure made on purpose: the oracle's accuracy knob (the simulated encoder, picked explicitly)
            api.post(f"/api/sessions/{sid}/config",
                     json={"encoder": {"kind": "simulated", "accuracy": float(acc)}}).raise_for_status()
            api.post(f"/api/sessions/{sid}/reset", json={}).raise_for_status()
            api.post(f"/api/sessions/{sid}/step", json={"unit": "all"}).raise_for_status()
            shot(page, sid, "failure.png")
            page.close()
            ctx.close()
        shutil.rmtree(ud, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
