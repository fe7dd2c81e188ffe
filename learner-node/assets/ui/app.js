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

async function refresh() {
  let r;
  try { r = await fetch("/api/state", { headers: auth }); } catch (e) {
    setStatus("no connection to the learner: " + e.message + " — trying again", "error");
    setTimeout(refresh, 2000);
    return;
  }
  if (!r.ok) { setStatus(await errorOf(r), "error"); if (r.status >= 500) setTimeout(refresh, 2000); return; }
  state = await r.json();
  $("#scene").textContent = "scene " + state.scene;
  $("#progress").textContent = `${state.answered} of ${state.total} answered`;
  const pending = state.pending.filter((p) => !done.has(p.pair));
  const next = pending[0] || null;
  if (!next) {
    current = null;
    $("#pair").style.display = "none"; $("#empty").style.display = "block";
    setButtons(false);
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
  if (k === "ArrowLeft" || k === "1") { e.preventDefault(); answer("left"); }
  else if (k === "ArrowRight" || k === "2") { e.preventDefault(); answer("right"); }
  else if (k === "ArrowDown" || k === "0") { e.preventDefault(); answer("equal"); }
  else if (k === "r" || k === "R") $("#roi").click();
  else if (k === "v" || k === "V") $("#reset").click();
});

if (!token) setStatus("no token: open the address with the token that the learner showed on its terminal", "error");
refresh();
