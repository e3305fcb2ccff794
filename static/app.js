// Landing page: list the sample scenes from the API, each with its map thumbnail and an
// "Open <scene>/<sequence> in the explorer" button per query sequence, and the lessons (each
// link opens the lesson's window; the explorer then starts the lesson, teaching mode on).
"use strict";

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "text") e.textContent = v; else e.setAttribute(k, v);
  }
  for (const c of children) if (c) e.append(c);
  return e;
}

// The explorer page (/explore/: the 3D view with our timeline, plots and images around it), or
// viser's own page (/viewer/: everything in its side panels).
function viewerLink(scene, sequence, extra, path) {
  const q = new URLSearchParams({ scene });
  if (sequence) q.set("sequence", sequence);
  for (const [k, v] of Object.entries(extra || {})) q.set(k, String(v));
  return (path || "/explore/") + "?" + q.toString();
}

// The lessons of app/viewer/teaching.py (LESSONS; tests/test_app_ux.py checks they agree).
const LESSONS = [
  { key: "depletion", title: "σ too small → particle depletion", scene: "office", sequence: "seq1", start: 21, length: 6 },
  { key: "ambiguity", title: "encoder accuracy falls → ambiguity in the office", scene: "office", sequence: "seq2", start: 8, length: 8 },
  { key: "symmetry", title: "symmetric room → two modes until a view breaks the tie", scene: "symmetric", sequence: "seq2", start: 0, length: 10 },
];

function listLessons(scenes) {
  const ul = document.getElementById("lesson-list");
  const have = new Set(scenes.map((s) => s.name));
  for (const ls of LESSONS) {
    if (!have.has(ls.scene)) continue;
    ul.append(el("li", {},
      el("span", { text: ls.title + " · " + ls.scene + "/" + ls.sequence }),
      el("a", { class: "button primary small", "data-lesson": ls.key,
                href: viewerLink(ls.scene, ls.sequence, { start: ls.start, length: ls.length, preset: "teaching",
                                                          lesson: ls.key }),
                text: "Start the lesson" })));
  }
  document.getElementById("lessons").hidden = ul.children.length === 0;
}

async function main() {
  const status = document.getElementById("status");
  const grid = document.getElementById("scenes");
  let scenes;
  try {
    const r = await fetch("/api/scenes");
    if (!r.ok) throw new Error((await r.json()).detail || r.statusText);
    scenes = await r.json();
  } catch (err) {
    status.textContent = "Could not load the scenes: " + err.message;
    status.className = "error";
    return;
  }
  status.textContent = scenes.length + " scene" + (scenes.length === 1 ? "" : "s") +
    ". Queries of a rescan are localised against the original scan's map (cross-temporal), as in the paper.";
  for (const s of scenes) {
    const seqs = el("ul", { class: "seqs" });
    for (const q of s.sequences) {
      seqs.append(el("li", {},
        el("span", { text: q.name + " · " + q.frames + " frames" }),
        el("span", { class: "links" },
          el("a", { class: "button primary small", href: viewerLink(s.name, q.name),
                    "data-scene": s.name, "data-sequence": q.name, "data-layout": "page",
                    text: "Open " + s.name + "/" + q.name + " in the explorer" }),
          el("a", { class: "button small", href: viewerLink(s.name, q.name, null, "/viewer/"),
                    "data-scene": s.name, "data-sequence": q.name, "data-layout": "panels",
                    title: "viser's own page: the 3D view with every panel in its side columns",
                    text: "3D only" }))));
    }
    const meta = "map: " + s.map_scene + " · " + s.objects + " objects" +
      (s.rescan_of ? " · rescan of " + s.rescan_of : "");
    grid.append(el("article", { class: "card", "data-scene": s.name },
      el("img", { src: s.thumbnail, alt: "map of " + s.name, loading: "lazy" }),
      el("div", { class: "body" },
        el("h2", { text: s.name }),
        el("div", { class: "meta", text: meta }),
        seqs)));
  }
  listLessons(scenes);
}

async function listRecordings() {
  const ul = document.getElementById("recording-list");
  try {
    const r = await fetch("/api/recordings");
    if (!r.ok) return;
    ul.replaceChildren();
    const recs = await r.json();
    document.getElementById("recording-list-title").hidden = recs.length === 0;
    for (const rec of recs) {
      const what = (rec.scene ? rec.scene + "/" + rec.sequence + " · " : "") +
        (rec.snapshots !== undefined ? rec.snapshots + " snapshots · " + rec.branches +
          (rec.branches === 1 ? " branch" : " branches") : "");
      ul.append(el("li", {},
        el("span", {}, el("strong", { text: rec.name }), el("span", { class: "muted", text: "  " + what })),
        el("a", { class: "button primary small", href: rec.viewer, "data-recording": rec.id, text: "Open" })));
    }
  } catch (err) { /* the list is a convenience */ }
}

async function openRecording() {
  const input = document.getElementById("recording-file");
  const status = document.getElementById("recording-status");
  const f = input.files && input.files[0];
  if (!f) { status.textContent = "Choose a recording file first."; return; }
  status.textContent = "Uploading " + f.name + "…";
  try {
    const r = await fetch("/api/recordings?name=" + encodeURIComponent(f.name), { method: "POST", body: f,
                                                headers: { "content-type": "application/octet-stream" } });
    const body = await r.json();
    if (!r.ok) throw new Error(body.detail || r.statusText);
    window.location.href = body.viewer;
  } catch (err) {
    status.textContent = "Could not open the recording: " + err.message;
    status.className = "error";
  }
}

document.getElementById("recording-open").addEventListener("click", openRecording);
listRecordings();
main();
