"use strict";
// The operator page. Its token arrives once in the address (…/#token=…, or
// ?token= from older addresses), is kept for this tab only (sessionStorage)
// and removed from the address bar at once, and is then sent only in the
// X-PrefView-Token header: never in an address, so never in a history, a
// Referer or a server log. Renders are fetched with the header and shown as
// blob: URLs.
const token = (() => {
  const given = new URLSearchParams(location.hash.slice(1)).get("token")
    || new URLSearchParams(location.search).get("token");
  if (given) {
    try { sessionStorage.setItem("prefview-token", given); } catch (_) { /* storage off: this load only */ }
    history.replaceState(null, "", location.pathname);
    return given;
  }
  try { return sessionStorage.getItem("prefview-token") || ""; } catch (_) { return ""; }
})();
const auth = { "X-PrefView-Token": token };
const $ = (s) => document.querySelector(s);
const stats = { latencies: [], answered: [], refused: [], renders: 0, errors: [] };
window.prefview = stats;
Object.defineProperty(stats, "view", { get: () => view && { ...view } });

let state = null, current = null, view = null, roi = false, busy = false;
// Answers sent without a definite reply (no connection, a 5xx): pair -> idempotency key.
// A retry resends the same key, so the server can say whether the first press
// was stored (and with which choice) instead of storing a second answer.
const unsettled = new Map();
const done = new Set();            // pairs with a definite answer from this page
const inflight = { a: false, b: false }, again = { a: false, b: false };
const shown = { a: null, b: null };  // each view's blob: URL, revoked when replaced
const labels = { left: "left is better", right: "right is better", equal: "can't tell" };

function newKey() {
  if (crypto.randomUUID) return crypto.randomUUID();
  return Date.now().toString(36) + Math.random().toString(36).slice(2);
}
function setStatus(text, cls) { const s = $("#status"); s.textContent = text; s.className = cls || ""; }
function renderPath(pair, side, v) {
  return `/api/render?pair=${encodeURIComponent(pair)}&side=${side}&az=${v.az.toFixed(2)}&el=${v.el.toFixed(2)}&dist=${v.dist.toFixed(4)}&roi=${roi ? 1 : 0}`;
}
async function errorOf(r) {
  try { return (await r.json()).error || String(r.status); } catch (_) { return String(r.status); }
}

async function render(side) {
  if (!current) return;
  if (inflight[side]) { again[side] = true; return; }   // latest wins, one request at a time
  inflight[side] = true;
  const t0 = performance.now();
  const pair = current.pair;
  try {
    const r = await fetch(renderPath(pair, side, view), { headers: auth });
    if (!r.ok) throw new Error(await errorOf(r));
    const blob = await r.blob();
    if (current && current.pair === pair) {
      const img = $(`#side-${side} img`);
      const url = URL.createObjectURL(blob);
      await new Promise((ok) => { img.onload = ok; img.onerror = ok; img.src = url; });
      if (shown[side]) URL.revokeObjectURL(shown[side]);
      shown[side] = url;
      stats.latencies.push(performance.now() - t0);
      stats.renders++;
    }
  } catch (e) { stats.errors.push(String(e)); setStatus("render failed: " + e.message, "error"); }
  inflight[side] = false;
  if (again[side]) { again[side] = false; render(side); }
}
function renderBoth() { render("a"); render("b"); }

function preload(p) {
  // The next pair's models, loaded on the server ahead, so it appears at once.
  for (const side of ["a", "b"]) fetch(renderPath(p.pair, side, initialView()), { headers: auth }).catch(() => {});
}
function initialView() { const [az, el, dist] = state.initial_view; return { az, el, dist }; }

function describe(side, info) {
  const el = $(`#side-${side}`);
  el.querySelector(".seg").textContent = `segment ${info.segment} · round ${info.round}`;
  el.querySelector(".meta").textContent =
    `path length ${info.path_length_m.toFixed(3)} m · ${info.viewpoints.length} viewpoints: ${info.viewpoints.join(" → ")}`;
}


// The marking step: the first step's captures, clicked on by the inspector.
// Each click is previewed at once (the server segments, the page shows the
// overlay); "Save image" commits the image's clicks under an idempotency key
// (a new key whenever the clicks change, the same one when a retry resends them).
const marking = { images: [], at: 0, clicks: new Map(), keys: new Map(), saved: new Map(), negative: false, shown: null, inflight: false, again: false };
stats.markLatencies = []; stats.marksSaved = [];
function markImage() { return marking.images[marking.at]; }
function markClicks(vp) { if (!marking.clicks.has(vp)) marking.clicks.set(vp, []); return marking.clicks.get(vp); }
async function showMark() {
  const img = markImage();
  if (!img) return;
  const vp = img.viewpoint, clicks = markClicks(vp);
  const saved = marking.saved.get(vp) === JSON.stringify(clicks);
  $("#mark-which").textContent = `— image ${marking.at + 1} of ${marking.images.length} (viewpoint ${vp}) · ${clicks.length} clicks${saved ? " · saved ✓" : ""}`;
  if (marking.inflight) { marking.again = true; return; }
  marking.inflight = true;
  const t0 = performance.now();
  try {
    const r = await fetch("/api/marks/preview", {
      method: "POST", headers: { ...auth, "Content-Type": "application/json" },
      body: JSON.stringify({ viewpoint: vp, clicks }),
    });
    if (!r.ok) throw new Error(await errorOf(r));
    const url = URL.createObjectURL(await r.blob());
    const el = $("#mark-img");
    await new Promise((ok) => { el.onload = ok; el.onerror = ok; el.src = url; });
    if (marking.shown) URL.revokeObjectURL(marking.shown);
    marking.shown = url;
    stats.markLatencies.push(performance.now() - t0);
  } catch (e) { stats.errors.push(String(e)); setStatus("the mask could not be shown: " + e.message, "error"); }
  marking.inflight = false;
  if (marking.again) { marking.again = false; showMark(); }
}
function addClick(e) {
  const img = markImage();
  if (!img) return;
  const rect = $("#mark-img").getBoundingClientRect();
  const [w, h] = marking.size;
  const x = (e.clientX - rect.left) / rect.width * w, y = (e.clientY - rect.top) / rect.height * h;
  if (!(x >= 0 && y >= 0 && x < w && y < h)) return;
  const positive = !(e.shiftKey || e.button === 2 || marking.negative);
  markClicks(img.viewpoint).push({ x, y, positive });
  showMark();
}
function undoClick() { const img = markImage(); if (img && markClicks(img.viewpoint).pop()) showMark(); }
async function saveMarks() {
  const img = markImage();
  if (!img) return true;
  const vp = img.viewpoint, clicks = markClicks(vp), text = JSON.stringify(clicks);
  if (marking.saved.get(vp) === text) return true;
  const k = marking.keys.get(vp);
  const key = k && k.text === text ? k.key : newKey();
  marking.keys.set(vp, { text, key });
  setStatus("saving the marks…");
  try {
    const r = await fetch("/api/marks", {
      method: "POST", headers: { ...auth, "Content-Type": "application/json" },
      body: JSON.stringify({ viewpoint: vp, clicks, key }),
    });
    let body = {};
    try { body = await r.json(); } catch (_) { /* handled by status */ }
    if (!r.ok) { setStatus("marks NOT saved: " + (body.error || r.status) + " — save again to retry", "error"); return false; }
    marking.saved.set(vp, text);
    stats.marksSaved.push({ viewpoint: vp, clicks: clicks.length });
    setStatus(`marks saved ✓ (${body.marked} of ${body.total} images)${body.repeat ? "; they had been stored before" : ""}`, "saved");
    showMark();
    return true;
  } catch (e) {
    setStatus("marks NOT saved, or no reply (no connection): " + e.message + " — save again to retry", "error");
    return false;
  }
}
async function moveMark(step) {
  if (!(await saveMarks())) return;
  marking.at = Math.min(marking.images.length - 1, Math.max(0, marking.at + step));
  showMark();
}
async function finishMarking() {
  if (!(await saveMarks())) return;
  const r = await fetch("/api/marks/done", { method: "POST", headers: { ...auth, "Content-Type": "application/json" }, body: JSON.stringify({ done: true }) });
  if (!r.ok) { setStatus(await errorOf(r), "error"); return; }
  setStatus("marking done ✓ — the session finds the regions in every view", "saved");
  refresh();
}
/// Whether the page is in the marking step (then it shows it and nothing else).
async function refreshMarking() {
  let r;
  try { r = await fetch("/api/marks", { headers: auth }); } catch (_) { return false; }
  if (!r.ok) return false;
  const m = await r.json();
  if (m.done || m.images.length === 0) { $("#marking").hidden = true; return false; }
  const first = marking.images.length === 0;
  marking.images = m.images; marking.size = m.size;
  for (const img of m.images) {
    if (img.marked && !marking.clicks.has(img.viewpoint)) {
      marking.clicks.set(img.viewpoint, img.clicks);
      marking.saved.set(img.viewpoint, JSON.stringify(img.clicks));
    }
  }
  $("#marking").hidden = false; $("#pair").style.display = "none"; $("#empty").style.display = "none";
  setButtons(false);
  $("#progress").textContent = `${m.images.filter((i) => i.marked).length} of ${m.images.length} images marked`;
  if (first) showMark();
  return true;
}
const markView = document.querySelector(".mark-view");
markView.addEventListener("pointerdown", (e) => { e.preventDefault(); addClick(e); });
markView.addEventListener("contextmenu", (e) => e.preventDefault());
$("#mark-undo").onclick = undoClick;
$("#mark-save").onclick = () => saveMarks();
$("#mark-prev").onclick = () => moveMark(-1);
$("#mark-next").onclick = () => moveMark(1);
$("#mark-done").onclick = finishMarking;
$("#mark-negative").onclick = () => { marking.negative = !marking.negative; $("#mark-negative").setAttribute("aria-pressed", String(marking.negative)); };

async function refresh() {
  if (await refreshMarking()) { setTimeout(refresh, 2000); return; }
  let r;
  try { r = await fetch("/api/state", { headers: auth }); } catch (e) {
    setStatus("no connection to the learner: " + e.message + " — trying again", "error");
    setTimeout(refresh, 2000);
    return;
  }
  if (!r.ok) { setStatus(await errorOf(r), "error"); if (r.status >= 500) setTimeout(refresh, 2000); return; }
  state = await r.json();
  $("#scene").textContent = "scene " + state.scene;
  // A session whose operator answered elsewhere (synthetic, files) posted no questions here.
  $("#progress").textContent = state.total ? `${state.answered} of ${state.total} answered` : "";
  const pending = state.pending.filter((p) => !done.has(p.pair));
  const next = pending[0] || null;
  const s = state.session;
  $("#session-line").hidden = s.state !== "stopped";
  $("#session-line").textContent = s.state === "stopped" ? idleText(s) : "";
  if (!next) {
    current = null;
    $("#pair").style.display = "none";
    setButtons(false);
    if (s.state === "finished") { showFinished(s.report); return; }  // nothing more will come
    $("#empty").textContent = idleText(s);
    $("#empty").style.display = s.state === "stopped" ? "none" : "block";
    setTimeout(refresh, 2000);
    return;
  }
  $("#pair").style.display = ""; $("#empty").style.display = "none";
  if (!current || current.pair !== next.pair) {
    current = next;
    if (!view) view = initialView();
    describe("a", current.a); describe("b", current.b);
    document.title = `PrefView — ${current.pair}`;
    renderBoth();
    if (pending[1]) preload(pending[1]);
  }
  setButtons(true);
}

// What the page says while no question waits, by the session's step.
const phaseWords = {
  exploring: "capturing views", marking: "waiting for the regions of interest to be marked",
  asking: "waiting for answers", learning: "learning from the answers",
  evaluating: "evaluating the learned policy", finished: "writing its report",
};
function idleText(s) {
  const round = s.round ? ` (round ${s.round})` : "";
  const again = " This page looks again every 2 s.";
  switch (s.state) {
    case "exploring": return `No question is waiting: the arm is capturing views${round}; questions come once its segments are reconstructed.${again}`;
    case "marking": return `The session waits for the regions of interest to be marked.${again}`;
    case "asking": return `Every question is answered; the session goes on to learn from the answers.${again}`;
    case "learning": return `No question is waiting: the session is learning from the answers${round}, the reward model and then the policy.${again}`;
    case "evaluating": return `No question is waiting: the session is evaluating the learned policy against the others; its report comes next.${again}`;
    case "stopped": return `The session is not running: it stopped while ${phaseWords[s.phase] || "starting"}${round}. Answers given here are kept; run it again with the same --session-dir to go on.`;
    default: return `No question is waiting: the session is starting.${again}`;
  }
}

// A finished session: its report's Table II and figures (fetched with the token, shown as blob: URLs).
async function showFinished(report) {
  $("#empty").style.display = "none";
  const f = $("#finished");
  if (!f.hidden) return;
  f.hidden = false;
  document.title = "PrefView — session finished";
  $("#finished-facts").textContent = report.rlhf_vs_random || "No paired intervals: the evaluation had fewer than 2 starts.";
  const head = document.createElement("tr");
  for (const h of report.header) { const th = document.createElement("th"); th.textContent = h; head.appendChild(th); }
  $("#table2 thead").appendChild(head);
  for (const row of report.rows) {
    const tr = document.createElement("tr");
    for (const c of row) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
    $("#table2 tbody").appendChild(tr);
  }
  for (const name of report.figures) {
    const fig = document.createElement("figure");
    const img = document.createElement("img");
    img.alt = name; img.id = "figure-" + name;
    const cap = document.createElement("figcaption");
    cap.textContent = name + ".png";
    fig.append(img, cap);
    $("#figures").appendChild(fig);
    try {
      const r = await fetch(`/api/figure?name=${encodeURIComponent(name)}`, { headers: auth });
      if (!r.ok) throw new Error(await errorOf(r));
      img.src = URL.createObjectURL(await r.blob());
    } catch (e) { stats.errors.push(String(e)); setStatus(`${name}.png could not be shown: ${e.message}`, "error"); }
  }
}

function setButtons(on) { for (const id of ["left", "equal", "right"]) $("#" + id).disabled = !on || busy; }

async function answer(choice) {
  if (!current || busy) return;
  busy = true; setButtons(false);
  const pair = current.pair;
  if (!unsettled.has(pair)) unsettled.set(pair, newKey());
  const key = unsettled.get(pair);
  setStatus("saving…");
  try {
    const r = await fetch("/api/answer", {
      method: "POST",
      headers: { ...auth, "Content-Type": "application/json" },
      body: JSON.stringify({ pair, choice, key }),
    });
    let body = {};
    try { body = await r.json(); } catch (_) { /* no JSON: handled by status */ }
    if (r.ok) {
      // The server's choice is the stored one: on a repeat it is the first press's.
      unsettled.delete(pair); done.add(pair);
      stats.answered.push({ pair, choice: body.choice });
      const again = body.repeat ? "; it had been stored before" : "";
      setStatus(`saved ✓ ${labels[body.choice] || body.choice} (${body.answered} of ${body.total})${again}`, "saved");
    } else if (r.status === 409) {
      // A definite answer was stored before; answers are final, so nothing changes.
      unsettled.delete(pair); done.add(pair);
      stats.refused.push({ pair, status: 409, stored: body.stored_choice });
      setStatus(`already answered: "${labels[body.stored_choice] || body.stored_choice}" is stored for this pair and was kept`, "error");
    } else if (r.status === 422) {
      // The key belongs to another pair: nothing was stored; the next press sends a new key.
      unsettled.delete(pair);
      stats.refused.push({ pair, status: 422 });
      setStatus("NOT saved: " + (body.error || r.status) + " — press again", "error");
    } else {
      // Not stored (the server says so): the next press resends the same key.
      stats.refused.push({ pair, status: r.status });
      setStatus("NOT saved: " + (body.error || r.status) + " — press again to retry", "error");
    }
  } catch (e) {
    setStatus("NOT saved, or no reply (no connection): " + e.message + " — press again to retry; the learner will say if it had stored it", "error");
  }
  busy = false;
  await refresh();
}

// Rotation and zoom: pointer events cover mouse, pen and touch; two pointers pinch.
const pointers = new Map();
for (const el of document.querySelectorAll(".view")) {
  el.addEventListener("pointerdown", (e) => { el.setPointerCapture(e.pointerId); pointers.set(e.pointerId, { x: e.clientX, y: e.clientY }); el.style.cursor = "grabbing"; });
  el.addEventListener("pointermove", (e) => {
    const p = pointers.get(e.pointerId);
    if (!p || !view) return;
    if (pointers.size === 2) {
      const [a, b] = [...pointers.values()];
      const d0 = Math.hypot(a.x - b.x, a.y - b.y);
      p.x = e.clientX; p.y = e.clientY;
      const [c, d] = [...pointers.values()];
      const d1 = Math.hypot(c.x - d.x, c.y - d.y);
      if (d0 > 0 && d1 > 0) { view.dist = Math.min(5, Math.max(0.05, view.dist * d0 / d1)); renderBoth(); }
      return;
    }
    const dx = e.clientX - p.x, dy = e.clientY - p.y;
    p.x = e.clientX; p.y = e.clientY;
    view.az -= dx * 0.4;
    view.el = Math.min(89, Math.max(-10, view.el + dy * 0.3));
    renderBoth();
  });
  const up = (e) => { pointers.delete(e.pointerId); el.style.cursor = "grab"; };
  el.addEventListener("pointerup", up); el.addEventListener("pointercancel", up);
  el.addEventListener("wheel", (e) => {
    e.preventDefault();
    if (!view) return;
    view.dist = Math.min(5, Math.max(0.05, view.dist * Math.exp(e.deltaY * 0.001)));
    renderBoth();
  }, { passive: false });
}

$("#left").onclick = () => answer("left");
$("#right").onclick = () => answer("right");
$("#equal").onclick = () => answer("equal");
$("#roi").onclick = () => { roi = !roi; $("#roi").setAttribute("aria-pressed", String(roi)); renderBoth(); };
$("#reset").onclick = () => { if (state) { view = initialView(); renderBoth(); } };
document.addEventListener("keydown", (e) => {
  if (e.repeat || e.ctrlKey || e.metaKey || e.altKey) return;
  const k = e.key;
  if (!$("#marking").hidden) {
    if (k === "ArrowLeft") { e.preventDefault(); moveMark(-1); }
    else if (k === "ArrowRight") { e.preventDefault(); moveMark(1); }
    else if (k === "u" || k === "U" || k === "Backspace") { e.preventDefault(); undoClick(); }
    else if (k === "n" || k === "N") $("#mark-negative").click();
    else if (k === "Enter") { e.preventDefault(); saveMarks(); }
    else if (k === "d" || k === "D") finishMarking();
    return;
  }
  if (k === "ArrowLeft" || k === "1") { e.preventDefault(); answer("left"); }
  else if (k === "ArrowRight" || k === "2") { e.preventDefault(); answer("right"); }
  else if (k === "ArrowDown" || k === "0") { e.preventDefault(); answer("equal"); }
  else if (k === "r" || k === "R") $("#roi").click();
  else if (k === "v" || k === "V") $("#reset").click();
});

if (!token) setStatus("no token: open the address with the token that the learner showed on its terminal", "error");
refresh();
