// The explorer page: viser's 3D view embedded (an iframe at /viewer/o/<token>/, the token
// carrying this page's id), and around it our timeline, plots, image views and status, fed by
// the REST API and the session's event stream (app/page.py). Every snapshot's numbers are
// held here, so a timeline drag shows them at once; the 3D view is asked to draw a snapshot
// only when a seek settles (a click, a key, a drag's release).
import uPlot from "/static/vendor/uplot/uPlot.esm.js";

const $ = (sel, root = document) => root.querySelector(sel);
const $$ = (sel, root = document) => [...root.querySelectorAll(sel)];
const COLORS = { a: "rgb(40, 100, 235)", a2: "rgb(120, 160, 245)", b: "rgb(240, 140, 20)", b2: "rgb(245, 185, 110)" };
const PHASE_COLORS = { init: "#6b7280", predict: "#9ca3af", update: "#2864eb", resample: "#16a34a",
                       reinit: "#ea580c", refine: "#7c3aed", done: "#111827" };

const S = {
  page: randomId(), sid: null, data: null, cursor: null /* null: live */, shown: null,
  pending: null /* the index asked of the 3D view */, plots: [], hasB: null, patches: new Map(),
  imgKey: null, overlay: false, dragging: false, es: null, refreshTimer: null, lastError: null,
};

function randomId() {
  const a = new Uint8Array(8);
  crypto.getRandomValues(a);
  return [...a].map((b) => b.toString(16).padStart(2, "0")).join("");
}

function esc(s) {
  return String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));
}

async function api(path, opts) {
  const r = await fetch(path, opts);
  let body = null;
  try { body = await r.json(); } catch (e) { body = null; }
  if (!r.ok) {
    const err = new Error((body && body.detail) || r.statusText || ("HTTP " + r.status));
    err.status = r.status;
    throw err;
  }
  return body;
}

function post(path, body) {
  return api(path, { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(body || {}) });
}

function showError(msg) {
  S.lastError = msg;
  setLine("verdict", '<span class="failed">' + esc(msg) + "</span>", msg);
}

// ---- opening: the iframe, then the session it opened --------------------------------------
function openKeys() {
  const q = new URLSearchParams(location.search);
  const out = new URLSearchParams();
  for (const k of ["scene", "sequence", "start", "length", "preset", "seed", "recording", "lesson"]) {
    if (q.get(k)) out.set(k, q.get(k));
  }
  if (q.get("token")) out.set("token", q.get("token"));
  out.set("page", S.page);
  return out;
}

async function connect() {
  $("[data-role=view3d] iframe").src = "/viewer/?" + openKeys().toString();
  const t0 = Date.now();
  while (Date.now() - t0 < 180000) {
    try {
      const r = await api("/api/pages/" + S.page);
      if (r.session) {
        S.sid = r.session;
        if (r.notice) showError("Could not open the link: " + r.notice);
        break;
      }
      await new Promise((res) => setTimeout(res, 200));
    } catch (e) {
      if (e.status === 409) { setLine("what", esc(e.message), e.message); return; }
      await new Promise((res) => setTimeout(res, 250));
    }
  }
  if (!S.sid) { showError("the 3D view did not connect"); return; }
  document.body.dataset.session = S.sid;
  await refresh();
  listen();
}

function listen() {
  const es = new EventSource("/api/sessions/" + S.sid + "/events");
  S.es = es;
  es.onmessage = (m) => {
    let ev;
    try { ev = JSON.parse(m.data); } catch (e) { return; }
    if (ev.type === "shown") {
      S.shown = ev.index;
      $("[data-role=timeline]").dataset.shown = String(ev.index);
      if (S.pending !== null && S.pending === ev.index) S.pending = null;
      // a seek from elsewhere (viser's own timeline): follow it
      if (S.pending === null && !S.dragging) {
        const cur = currentIndex();
        if (ev.live && S.cursor !== null) S.cursor = null;
        else if (!ev.live && ev.index !== cur) S.cursor = ev.index;
      }
      scheduleRefresh(0);
      return;
    }
    if (ev.type === "closed") {
      showError("this session was closed (its 3D view disconnected); reload the page for a new one");
      es.close();
      return;
    }
    scheduleRefresh(ev.type === "snapshot" ? 30 : 0);
  };
}

function scheduleRefresh(ms) {
  if (S.refreshTimer !== null) return;
  S.refreshTimer = setTimeout(async () => {
    S.refreshTimer = null;
    try { await refresh(); } catch (e) { console.warn("refresh failed: " + e + " " + e.stack); }
  }, ms);
}

async function refresh() {
  const d = await api("/api/sessions/" + S.sid + "/series");
  S.data = d;
  if (S.shown === null && d.shown !== null) {
    S.shown = d.shown;
    $("[data-role=timeline]").dataset.shown = String(d.shown);
  }
  const hasB = !!(d.b && d.b.length);
  if (hasB !== S.hasB) buildPlots(hasB);
  updatePlots();
  render();
}

// ---- the cursor ------------------------------------------------------------------------------
function rows() { return (S.data && S.data.rows) || []; }
function firstIndex() { const r = rows(); return r.length ? r[0].i : 0; }
function lastIndex() { const r = rows(); return r.length ? r[r.length - 1].i : 0; }
function currentIndex() { return S.cursor === null ? lastIndex() : S.cursor; }
function rowAt(i) { const r = rows(); return r[i - firstIndex()] || null; }
function bRowAt(i) { const b = S.data && S.data.b; return b && b.length ? b[Math.min(i - firstIndex(), b.length - 1)] : null; }

function setCursor(i, { seek = true } = {}) {
  const n = lastIndex();
  i = Math.max(firstIndex(), Math.min(n, Math.round(i)));
  S.cursor = i >= n ? null : i;
  render();
  if (seek) seekViewer();
}

let seekTimer = null;
function seekViewer(delay = 0) {
  clearTimeout(seekTimer);
  seekTimer = setTimeout(() => {
    if (!S.sid) return;
    const live = S.cursor === null;
    S.pending = live ? lastIndex() : S.cursor;
    post("/api/sessions/" + S.sid + "/view", live ? { live: true } : { index: S.cursor })
      .catch((e) => showError("seek: " + e.message));
  }, delay);
}

// ---- drawing -------------------------------------------------------------------------------
function fmt(x, d = 2) { return x === null || x === undefined ? "–" : Number(x).toFixed(d); }

function setLine(key, html, title) {
  const el = $(`[data-role=status] [data-line=${key}]`);
  el.innerHTML = html || "&nbsp;";
  el.title = title || el.textContent;
}

function render() {
  const d = S.data;
  if (!d) return;
  const i = currentIndex();
  const r = rowAt(i);
  const tl = $("[data-role=timeline]");
  tl.dataset.cursor = String(i);
  tl.dataset.n = String(d.n);
  tl.setAttribute("aria-valuemin", String(firstIndex()));
  tl.setAttribute("aria-valuemax", String(lastIndex()));
  tl.setAttribute("aria-valuenow", String(i));
  const enc = d.oracle ? `<span class="oracle">${esc(d.encoder)}</span>` : esc(d.encoder);
  setLine("what", `<b>${esc(d.scene)}/${esc(d.sequence)}</b> frames ${d.start}+${d.length} on the ${esc(d.map_scene)} map` +
    ` · encoder: ${enc} · preset <b>${esc(d.preset)}</b> · branch ${esc(d.branch)}` +
    (d.b_name ? ` · A/B: run B = ${esc(d.b_name)}` : "") + ` · session ${esc(d.session)}`);
  if (r) {
    const view = S.cursor === null ? "live" : `viewing ${i} of ${lastIndex()}`;
    const drawn = S.shown === i ? "" : " · 3D: drawing…";
    const err = r.estimate ? `error <b>${fmt(r.pos)} m / ${fmt(r.rot, 1)}°</b>` : "error – (no estimate before the first update)";
    const b = bRowAt(i);
    const bt = b ? ` · run B: N ${b.n} · ESS ${fmt(b.ess, 1)} · error ${b.estimate ? fmt(b.pos) + " m / " + fmt(b.rot, 1) + "°" : "–"}` : "";
    setLine("where", `snapshot ${i} (${view}) · round ${r.round + 1}/${r.n_rounds} · frame ${r.frame + 1}/${d.length} · ` +
      `phase <b>${esc(r.phase)}</b> · N ${r.n} · ESS ${fmt(r.ess, 1)} · entropy ${fmt(r.entropy)} · ${err}${bt}${drawn}`);
  } else {
    setLine("where", esc(d.message || "no snapshot yet"));
  }
  if (!S.lastError) {
    const v = d.verdict;
    if (v) {
      const vb = d.verdict_b ? ` · run B ${esc(d.verdict_b.text)}` : "";
      setLine("verdict", `<span class="${v.found ? "found" : "failed"}">${esc(v.text)}</span>${vb}`);
    } else {
      const st = d.status === "waiting_for_encoder" ? esc(d.message) :
        `${esc(d.status)}: the run's end says <b>found</b> or <b>failed</b> (final pose within ` +
        `${d.found_threshold.m} m / ${d.found_threshold.deg}° of GT)`;
      setLine("verdict", st);
    }
  }
  const play = $("button[data-act=play]");
  play.textContent = d.playing ? "Pause" : "Play";
  play.classList.toggle("on", !!d.playing);
  $("button[data-act=live]").classList.toggle("active", S.cursor === null);
  drawTimeline();
  for (const p of S.plots) p.redraw(false, false);
  updateImages(i, r);
}

// ---- timeline ------------------------------------------------------------------------------
function drawTimeline() {
  const tr = $(".track");
  const cv = $(".track canvas");
  const w = tr.clientWidth, h = tr.clientHeight, dpr = window.devicePixelRatio || 1;
  if (cv.width !== Math.round(w * dpr) || cv.height !== Math.round(h * dpr)) {
    cv.width = Math.round(w * dpr); cv.height = Math.round(h * dpr);
  }
  const g = cv.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  const rs = rows();
  const lab = $("[data-tl=label]");
  if (!rs.length) { lab.textContent = "snapshot –"; return; }
  const a = firstIndex(), b = Math.max(lastIndex(), a + 1);
  const x = (i) => 6 + (w - 12) * (i - a) / (b - a);
  // rounds: alternating bands
  for (const r of rs) {
    if (r.round % 2 === 1) { g.fillStyle = "rgba(120,120,120,0.12)"; g.fillRect(x(r.i - 0.5), 0, x(r.i + 0.5) - x(r.i - 0.5), h); }
  }
  g.fillStyle = "#d5dae2"; g.fillRect(6, h / 2 - 2, w - 12, 4);
  // phases: one tick a snapshot; frames: a taller tick at each update; rounds: a dark line
  let prevRound = rs[0].round;
  for (const r of rs) {
    g.fillStyle = PHASE_COLORS[r.phase] || "#999";
    const tall = r.phase === "update" ? 9 : 5;
    g.fillRect(Math.round(x(r.i)) - 1, h / 2 - tall, 2, 2 * tall);
    if (r.round !== prevRound) { g.fillStyle = "#111827"; g.fillRect(Math.round(x(r.i - 0.5)), 0, 1.5, h); prevRound = r.round; }
  }
  const i = currentIndex();
  g.fillStyle = "rgba(40,100,235,0.95)";
  g.fillRect(Math.round(x(i)) - 1.5, 0, 3, h);
  g.beginPath(); g.arc(x(i), h / 2, 6, 0, 2 * Math.PI); g.fill();
  if (S.shown !== null && S.shown !== i) {
    g.strokeStyle = "rgba(40,100,235,0.6)"; g.setLineDash([3, 3]);
    g.beginPath(); g.moveTo(x(S.shown), 0); g.lineTo(x(S.shown), h); g.stroke(); g.setLineDash([]);
  }
  const r = rowAt(i);
  lab.textContent = r ? `snapshot ${i}/${lastIndex()} · round ${r.round + 1} · frame ${r.frame + 1} · ${r.phase}` : "";
  lab.title = "ticks: one a snapshot (colour = phase; tall = a frame's update); dark lines: rounds";
}

function trackIndex(ev) {
  const tr = $(".track").getBoundingClientRect();
  const a = firstIndex(), b = Math.max(lastIndex(), a + 1);
  return a + (b - a) * (ev.clientX - tr.left - 6) / Math.max(tr.width - 12, 1);
}

function setupTimeline() {
  const tr = $(".track");
  tr.addEventListener("pointerdown", (ev) => {
    if (!rows().length) return;
    S.dragging = true;
    document.body.classList.add("dragging");
    tr.setPointerCapture(ev.pointerId);
    setCursor(trackIndex(ev), { seek: false });
  });
  tr.addEventListener("pointermove", (ev) => { if (S.dragging) setCursor(trackIndex(ev), { seek: false }); });
  const end = (ev) => {
    if (!S.dragging) return;
    S.dragging = false;
    document.body.classList.remove("dragging");
    setCursor(trackIndex(ev), { seek: true });
  };
  tr.addEventListener("pointerup", end);
  tr.addEventListener("pointercancel", end);
  document.addEventListener("keydown", (ev) => {
    if (ev.target.closest && ev.target.closest("input, textarea, select")) return;
    if (!S.data) return;
    const i = currentIndex();
    if (ev.key === "ArrowLeft" || ev.key === "ArrowRight") {
      setCursor(i + (ev.key === "ArrowLeft" ? -1 : 1), { seek: false });
      seekViewer(150);  // a held key draws the 3D once it pauses
    } else if (ev.key === "Home") { setCursor(firstIndex()); }
    else if (ev.key === "End") { setCursor(lastIndex()); }
    else if (ev.key === " ") { togglePlay(); }
    else return;
    ev.preventDefault();
  });
}

// ---- plots (uPlot) -------------------------------------------------------------------------
function cursorPlugin() {
  return {
    hooks: {
      draw: [(u) => {
        const x = u.valToPos(currentIndex(), "x", true);
        const c = u.ctx;
        c.save();
        c.strokeStyle = "rgba(40,100,235,0.9)";
        c.lineWidth = 2 * (window.devicePixelRatio || 1);
        c.beginPath(); c.moveTo(x, u.bbox.top); c.lineTo(x, u.bbox.top + u.bbox.height); c.stroke();
        c.restore();
      }],
    },
  };
}

const AXIS = { stroke: "#394150", grid: { stroke: "rgba(0,0,0,0.07)", width: 1 }, ticks: { stroke: "rgba(0,0,0,0.2)", width: 1 },
               font: "11px system-ui, sans-serif", labelFont: "11px system-ui, sans-serif" };

function decades(lo, hi) {
  const out = [];
  for (let e = Math.floor(Math.log10(Math.max(lo, 1e-9))); e <= Math.ceil(Math.log10(Math.max(hi, 1))); e++) {
    const v = Math.pow(10, e);
    if (v >= lo * 0.999 && v <= hi * 1.001) out.push(v);
  }
  return out.length ? out : [lo, hi];
}

// at least 8 snapshots wide, so the first screen's axes already have ticks
const X_SCALE = { time: false, range: (u, lo, hi) => (lo === null || !Number.isFinite(lo) ? [0, 8] : [lo, Math.max(hi, lo + 8)]) };

function kilo(v) { return v === null || v === undefined ? "" : v >= 1000 ? (v / 1000) + "k" : String(v); }

function plotSpecs(hasB) {
  const sn = { label: "snapshot", value: (u, v) => (v === null || v === undefined ? "–" : String(Math.round(v))) };
  const line = (label, scale, stroke, dash, fmtd) => ({
    label, scale, stroke, width: 1.8, dash, spanGaps: true, points: { show: false },
    value: (u, v) => (v === null || v === undefined ? "–" : Number(v).toFixed(fmtd)),
  });
  const xAxis = { ...AXIS, scale: "x", label: "snapshot (ticks on the timeline: frames, rounds)", labelSize: 14, size: 30,
                  values: (u, vs) => vs.map((v) => (Number.isInteger(v) ? String(v) : "")) };
  const err = {
    key: "error", title: "pose error (position m, rotation °)",
    series: [sn, line("A position (m)", "m", COLORS.a, undefined, 2), line("A rotation (°)", "deg", COLORS.a2, [5, 3], 1)],
    axes: [xAxis, { ...AXIS, scale: "m", label: "position (m)", labelSize: 14, size: 44 },
           { ...AXIS, scale: "deg", side: 1, label: "rotation (°)", labelSize: 14, size: 40, grid: { show: false } }],
    scales: { x: X_SCALE, m: { range: (u, lo, hi) => [0, Math.max(hi * 1.1, 0.1)] },
              deg: { range: (u, lo, hi) => [0, Math.max(hi * 1.1, 1)] } },
    cols: (r) => [r.pos, r.rot],
  };
  const parts = {
    key: "particles", title: "particles N and ESS (log scale)",
    series: [sn, line("A N", "n", COLORS.a, undefined, 0), line("A ESS", "n", COLORS.a2, [5, 3], 1)],
    axes: [xAxis, { ...AXIS, scale: "n", label: "count", labelSize: 14, size: 44,
                    splits: (u, ax, lo, hi) => decades(lo, hi), values: (u, vs) => vs.map(kilo) }],
    scales: { x: X_SCALE, n: { distr: 3, log: 10,
      range: (u, lo, hi) => (lo === null || !Number.isFinite(lo) || lo <= 0 ? [1, 10000] : uPlot.rangeLog(lo, hi, 10, true)) } },
    cols: (r) => [r.n > 0 ? r.n : null, r.ess > 0 ? r.ess : null],
  };
  const ent = {
    key: "entropy", title: "weight entropy (nats)",
    series: [sn, line("A entropy (nats)", "h", COLORS.a, undefined, 2)],
    axes: [xAxis, { ...AXIS, scale: "h", label: "entropy (nats)", labelSize: 14, size: 44 }],
    scales: { x: X_SCALE, h: { range: (u, lo, hi) => [0, Math.max(hi * 1.1, 0.5)] } },
    cols: (r) => [r.entropy],
  };
  if (hasB) {
    err.series.push(line("B position (m)", "m", COLORS.b, undefined, 2), line("B rotation (°)", "deg", COLORS.b2, [5, 3], 1));
    parts.series.push(line("B N", "n", COLORS.b, undefined, 0), line("B ESS", "n", COLORS.b2, [5, 3], 1));
    ent.series.push(line("B entropy (nats)", "h", COLORS.b, undefined, 2));
  }
  return [err, parts, ent];
}

function plotSize(el) {
  const legend = el.querySelector(".u-legend");
  const lh = legend ? legend.offsetHeight : 20;
  return { width: Math.max(el.clientWidth, 120), height: Math.max(el.clientHeight - 16 - lh - 2, 60) };
}

function buildPlots(hasB) {
  for (const p of S.plots) p.destroy();
  S.plots = [];
  S.hasB = hasB;
  for (const spec of plotSpecs(hasB)) {
    const el = $(`[data-plot=${spec.key}]`);
    el.replaceChildren();
    const u = new uPlot({
      title: spec.title, width: Math.max(el.clientWidth, 120), height: Math.max(el.clientHeight - 40, 60),
      series: spec.series, axes: spec.axes, scales: spec.scales, plugins: [cursorPlugin()],
      cursor: { sync: { key: "sg2loc", setSeries: false }, drag: { x: false, y: false }, points: { size: 5 } },
      legend: { live: true },
    }, [[]].concat(spec.series.slice(1).map(() => [])), el);
    u._spec = spec;
    u.over.addEventListener("click", (ev) => {
      const rect = u.over.getBoundingClientRect();
      const v = u.posToVal(ev.clientX - rect.left, "x");
      if (Number.isFinite(v) && rows().length) setCursor(v);
    });
    S.plots.push(u);
  }
  resizePlots();
}

function resizePlots() {
  for (const u of S.plots) {
    const el = u.root.parentElement;
    u.setSize(plotSize(el));
  }
}

function updatePlots() {
  const rs = rows();
  const b = (S.data && S.data.b) || [];
  for (const u of S.plots) {
    const spec = u._spec;
    const xs = rs.map((r) => r.i);
    const cols = spec.series.slice(1).map(() => []);
    const na = (spec.series.length - 1) / (S.hasB ? 2 : 1);
    const m = (v) => (v === null || v === undefined || Number.isNaN(v) ? null : v);
    rs.forEach((r, j) => {
      // the errors, N, ESS and entropy are read at each scored frame (update) and at the end
      const sampled = r.phase === "update" || r.phase === "refine" || r.phase === "done";
      const va = spec.cols(r);
      for (let c = 0; c < na; c++) cols[c].push(sampled ? m(va[c]) : null);
      if (S.hasB) {
        const rb = b[j];
        const vb = rb ? spec.cols(rb) : [];
        const ok = rb && (rb.phase === "update" || rb.phase === "refine" || rb.phase === "done");
        for (let c = 0; c < na; c++) cols[na + c].push(ok ? m(vb[c]) : null);
      }
    });
    if (xs.length === 1) { xs.push(xs[0] + 1); cols.forEach((c) => c.push(null)); }
    u.setData([xs, ...cols]);
  }
}

// ---- images and the hover tooltip ----------------------------------------------------------
let imgTimer = null;
function updateImages(i, r) {
  if (!S.sid || !r) return;
  clearTimeout(imgTimer);
  imgTimer = setTimeout(() => loadImages(i, r), S.dragging ? 120 : 0);
}

function loadImages(i, r) {
  const key = i;
  if (S.imgKey === key) return;
  S.imgKey = key;
  const base = "/api/sessions/" + S.sid + "/images/";
  const frameKey = `${r.frame}`;
  const q = $("img[data-img=query]");
  if (!q.onload) {  // the views take the query's aspect ratio (placeholders before their first image)
    q.onload = () => document.documentElement.style.setProperty("--aspect", `${q.naturalWidth} / ${q.naturalHeight}`);
  }
  if (q.dataset.frame !== frameKey || !q.src) { q.dataset.frame = frameKey; q.src = base + "query.png?k=" + i; }
  const dp = $("img[data-img=depth]");
  if (dp.dataset.frame !== frameKey || !dp.src) { dp.dataset.frame = frameKey; dp.src = base + "depth.png?k=" + i; }
  const lab = $("img[data-img=rendered_labels_mle]");
  const none = $("[data-none=rendered_labels_mle]");
  if (r.estimate) { lab.src = base + "rendered_labels_mle.png?k=" + i; none.hidden = true; }
  else { none.hidden = false; }
  $("[data-cap=query]").textContent = `· frame ${r.frame + 1} · hover: the object and the encoder's top 3`;
  loadPatches(i).then(() => drawOverlay(i)).catch(() => {});
}

async function loadPatches(i) {
  if (S.patches.has(i)) return S.patches.get(i);
  const p = await api("/api/sessions/" + S.sid + "/patches?k=" + i);
  S.patches.set(i, p);
  if (S.patches.size > 200) S.patches.delete(S.patches.keys().next().value);
  drawLegend(p);
  return p;
}

function drawLegend(p) {
  if (!p.predicted) { $("[data-role=legend]").textContent = p.none || ""; return; }
  const counts = new Map();
  for (const id of p.predicted) if (id > 0) counts.set(id, (counts.get(id) || 0) + 1);
  const top = [...counts.entries()].sort((a, b) => b[1] - a[1]).slice(0, 12);
  $("[data-role=legend]").innerHTML = "predicted in view (" + esc(p.encoder) + "):" + top.map(([id]) => {
    const c = p.colors[id] || [0, 0, 0];
    return `<span><i style="background:rgb(${c.join(",")})"></i>${esc(p.names[id] || "#" + id)}</span>`;
  }).join(" ");
}

function drawOverlay(i) {
  const cv = $("canvas[data-overlay=query]");
  const img = $("img[data-img=query]");
  const p = S.patches.get(i);
  const w = img.clientWidth, h = img.clientHeight;
  cv.width = w; cv.height = h;
  const g = cv.getContext("2d");
  g.clearRect(0, 0, w, h);
  if (!S.overlay || !p || !p.predicted) return;
  const [cols, rs] = p.grid;
  for (let y = 0; y < rs; y++) for (let x = 0; x < cols; x++) {
    const id = p.predicted[y * cols + x];
    if (id <= 0) continue;
    const c = p.colors[id] || [0, 0, 0];
    g.fillStyle = `rgba(${c[0]},${c[1]},${c[2]},0.5)`;
    g.fillRect(Math.floor(x * w / cols), Math.floor(y * h / rs), Math.ceil(w / cols), Math.ceil(h / rs));
  }
}

function nameOf(p, id) {
  if (id === null || id === undefined) return "–";
  if (id <= 0) return "nothing";
  const c = p.colors[id] || [0, 0, 0];
  return `<i style="background:rgb(${c.join(",")})"></i>${esc(p.names[id] || "#" + id)}`;
}

function setupHover() {
  const tip = $("[data-role=tooltip]");
  const onMove = (ev, which) => {
    const p = S.patches.get(currentIndex());
    const el = ev.currentTarget;
    if (!p || !p.predicted) { tip.hidden = true; return; }
    const rect = el.getBoundingClientRect();
    const [cols, rs] = p.grid;
    const cx = Math.min(cols - 1, Math.max(0, Math.floor((ev.clientX - rect.left) / rect.width * cols)));
    const cy = Math.min(rs - 1, Math.max(0, Math.floor((ev.clientY - rect.top) / rect.height * rs)));
    const k = cy * cols + cx;
    const lines = [];
    if (which === "query") {
      lines.push(`<b>${nameOf(p, p.predicted[k])}</b> <span class="dim">predicted (${esc(p.encoder)})</span>`);
      if (p.top3 && p.top3[k] && p.top3[k].length) {
        lines.push('<span class="dim">top 3 (cosine similarity):</span> ' +
          p.top3[k].map(([id, s]) => `${nameOf(p, id)} ${s.toFixed(2)}`).join(" · "));
      }
      if (p.confidence) lines.push(`<span class="dim">confidence</span> ${p.confidence[k].toFixed(2)}`);
    }
    lines.push(`<span class="dim">at the estimate:</span> ${p.rendered_mle ? nameOf(p, p.rendered_mle[k]) : "no estimate yet"}`);
    if (p.rendered_gt) lines.push(`<span class="dim">at GT:</span> ${nameOf(p, p.rendered_gt[k])}`);
    lines.push(`<span class="dim">patch (${cx}, ${cy}) of ${cols}×${rs}</span>`);
    tip.innerHTML = lines.join("<br>");
    tip.hidden = false;
    const x = Math.min(ev.clientX + 14, window.innerWidth - tip.offsetWidth - 4);
    const y = Math.min(ev.clientY + 14, window.innerHeight - tip.offsetHeight - 4);
    tip.style.left = x + "px"; tip.style.top = y + "px";
  };
  for (const [role, which] of [["query-image", "query"], ["label-image", "label"]]) {
    const el = $(`[data-role=${role}]`);
    el.addEventListener("mousemove", (ev) => onMove(ev, which));
    el.addEventListener("mouseleave", () => { tip.hidden = true; });
  }
}

// ---- buttons, toggles, splitters -----------------------------------------------------------
async function togglePlay() {
  if (!S.sid) return;
  const playing = !(S.data && S.data.playing);
  try { await post("/api/sessions/" + S.sid + "/play", playing ? { playing: true } : { playing: false }); }
  catch (e) { showError("play: " + e.message); }
  scheduleRefresh(0);
}

function setupButtons() {
  for (const b of $$("button[data-act]")) {
    b.addEventListener("click", async () => {
      if (!S.sid) return;
      const act = b.dataset.act;
      S.lastError = null;
      try {
        if (act === "play") return togglePlay();
        if (act === "live") { setCursor(lastIndex()); return; }
        if (act === "panel") {
          const open = !b.classList.contains("active");
          b.classList.toggle("active", open);
          await post("/api/sessions/" + S.sid + "/view", { panel: open ? "expand" : "minimize" });
          return;
        }
        S.cursor = null;  // a step shows the newest snapshot
        await post("/api/sessions/" + S.sid + "/step", { unit: act });
      } catch (e) { showError(act + ": " + e.message); }
    });
  }
  $("input[data-toggle=graph]").addEventListener("change", (ev) => {
    if (S.sid) post("/api/sessions/" + S.sid + "/view", { graph: ev.target.checked }).catch((e) => showError(e.message));
  });
  $("input[data-toggle=overlay]").addEventListener("change", (ev) => { S.overlay = ev.target.checked; drawOverlay(currentIndex()); });
}

function setupSplitters() {
  const root = document.documentElement;
  for (const sp of $$("[data-split]")) {
    sp.addEventListener("pointerdown", (ev) => {
      sp.setPointerCapture(ev.pointerId);
      sp.classList.add("drag");
      document.body.classList.add("dragging");
      const move = (e) => {
        if (sp.dataset.split === "images") {
          root.style.setProperty("--img-w", Math.max(240, Math.min(window.innerWidth * 0.6, window.innerWidth - e.clientX)) + "px");
        } else {
          root.style.setProperty("--strip-h", Math.max(170, Math.min(window.innerHeight * 0.6, window.innerHeight - e.clientY)) + "px");
        }
      };
      const up = () => {
        sp.classList.remove("drag");
        document.body.classList.remove("dragging");
        sp.removeEventListener("pointermove", move);
        sp.removeEventListener("pointerup", up);
        resizePlots(); render();
      };
      sp.addEventListener("pointermove", move);
      sp.addEventListener("pointerup", up);
    });
  }
  new ResizeObserver(() => { resizePlots(); drawTimeline(); drawOverlay(currentIndex()); }).observe($(".strip"));
  new ResizeObserver(() => drawOverlay(currentIndex())).observe($("[data-role=query-image]"));
}

setupTimeline();
setupButtons();
setupSplitters();
setupHover();
buildPlots(false);
connect().catch((e) => showError(e.message));
S.refresh = refresh;
window.__sg2locPage = S;  // for tests and the tour
