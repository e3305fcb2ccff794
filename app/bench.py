"""Measure the explorer's step latency and the websocket bytes per step, in a real browser.

    python -m app.bench [--root DIR] [--scene NAME] [--particles 1000 2500] [--presets teaching paper]

For each preset and particle count (fixed through resample.min/max_particles = N, display cap
>= N) it opens the viewer in headless Chromium, steps the session phase by phase through the
REST API (which returns once the viewer has pushed the step), and records per phase type:
the filter's own time, the viewer's draw time (prepare + handle updates), the API round trip,
and the websocket frames and bytes relayed to the browser for that step. Timings are of this
machine (2 vCPUs, CPU WebGL); the byte counts are machine independent.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--enable-unsafe-swiftshader"]


def wait_viewer_ready(page) -> str:
    """Wait until a viewer page has connected, drawn a few frames and shown its session;
    dismiss headless Chromium's "Software WebGL" toast. Returns the session id."""
    page.wait_for_selector("canvas[data-engine^='three.js']", state="visible", timeout=90_000)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=90_000)
    sid = _wait(lambda: re.search(r"session\s+([0-9a-f]{8})", page.inner_text("body")), 90, "the session").group(1)
    page.wait_for_function("() => window.__viserTestpoints && "
                           "window.__viserTestpoints.rendererInfo.render.frame >= 3", timeout=90_000)
    try:
        note = page.locator(".mantine-Notification-root", has_text="Software WebGL")
        note.wait_for(timeout=5000)
        note.get_by_role("button").click()
    except Exception:  # noqa: BLE001 - no toast on a real GPU
        pass
    return sid


def _wait(fn, timeout=60.0, what="condition"):
    """Poll ``fn()`` until it is truthy; its value, or TimeoutError naming ``what``."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = fn()
        if v:
            return v
        time.sleep(0.05)
    raise TimeoutError(f"timed out waiting for {what}")


def run(root: str | None, scene: str | None, presets: list[str], counts: list[int], steps: int,
        length: int = 3, chromium: str = "/usr/bin/chromium") -> list[dict]:
    import httpx
    from playwright.sync_api import sync_playwright

    from .server import BackgroundServer

    rows = []
    with BackgroundServer(root=root) as srv, httpx.Client(base_url=srv.url, timeout=600) as api:
        scene = scene or srv.explorer.default_scene
        ud = tempfile.mkdtemp(prefix="pw-bench-")
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(ud, executable_path=chromium, args=ARGS, headless=True,
                                                       viewport={"width": 1400, "height": 900})
            for preset in presets:
                for n in counts:
                    page = ctx.new_page()
                    page.goto(f"{srv.url}/viewer/?scene={scene}&preset={preset}&length={length}")
                    page.wait_for_selector("canvas[data-engine^='three.js']", state="visible", timeout=90_000)
                    m = _wait(lambda: re.search(r"session\s+([0-9a-f]{8})", page.inner_text("body")))
                    sid = m.group(1)
                    ov = {"resample.min_particles": n, "resample.max_particles": n, "display_cap": max(n, 1000),
                          "refine.enabled": False}
                    api.post(f"/api/sessions/{sid}/config", json={"overrides": ov}).raise_for_status()
                    viewer = srv.explorer.viewer_for_session(sid)
                    time.sleep(1.0)
                    per: dict[str, list] = defaultdict(list)
                    ex = srv.explorer
                    for _ in range(steps):
                        b0, f0 = ex.relay_bytes, ex.relay_frames
                        t0 = time.perf_counter()
                        st = api.post(f"/api/sessions/{sid}/step", json={"unit": "phase"}).json()
                        rtt = time.perf_counter() - t0
                        time.sleep(0.4)  # let the step's frames through the relay
                        nbytes, nframes = ex.relay_bytes - b0, ex.relay_frames - f0
                        key = f"{st['phase']} r{st['round'] + 1}"
                        per[key].append({"filter_ms": st["timings"].get("total", 0) * 1e3,
                                         "draw_ms": viewer.last_draw_ms, "rtt_ms": rtt * 1e3,
                                         "frames": nframes, "bytes": nbytes,
                                         "n_particles": st["n_particles"]})
                        if st["done"]:
                            break
                    for key, v in per.items():
                        rows.append({"preset": preset, "particles": n, "phase": key, "steps": len(v),
                                     "n_particles": int(statistics.median(x["n_particles"] for x in v)),
                                     **{f: round(statistics.median(x[f] for x in v), 1)
                                        for f in ("filter_ms", "draw_ms", "rtt_ms", "frames", "bytes")}})
                    page.close()
            ctx.close()
        shutil.rmtree(ud, ignore_errors=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root")
    ap.add_argument("--scene")
    ap.add_argument("--presets", nargs="+", default=["teaching", "paper"])
    ap.add_argument("--particles", nargs="+", type=int, default=[1000, 2500])
    ap.add_argument("--steps", type=int, default=30, help="phases per configuration (at most)")
    ap.add_argument("--length", type=int, default=3, help="window length (short: every round is reached)")
    ap.add_argument("--json", help="write the rows here")
    a = ap.parse_args(argv)
    rows = run(a.root, a.scene, a.presets, a.particles, a.steps, a.length)
    hdr = f"{'preset':<9}{'N':>6} {'phase':<12}{'steps':>5}{'N med':>7}{'filter ms':>11}{'draw ms':>9}" \
          f"{'API rtt ms':>12}{'ws frames':>10}{'ws bytes':>10}"
    print(hdr)
    for r in rows:
        print(f"{r['preset']:<9}{r['particles']:>6} {r['phase']:<12}{r['steps']:>5}{r['n_particles']:>7}"
              f"{r['filter_ms']:>11}{r['draw_ms']:>9}{r['rtt_ms']:>12}{r['frames']:>10.0f}{r['bytes']:>10.0f}")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
