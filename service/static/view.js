// The live rig page: polls /rigs/<id>/view/state (204 while nothing changed) and draws the rig in
// 3-D on a canvas (orthographic; drag to turn, wheel to zoom), the camera table, the events and
// the service's convergence and timeline plots. Served by the service itself; no libraries.
"use strict";

const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];  // tab10, as the report
const rigId = document.body.dataset.rig;
const pollMs = 1000 * Number(document.body.dataset.poll || 1);
const canvas = document.getElementById("rig");
const ctx = canvas.getContext("2d");
const view = { az: -0.9, el: 0.45, zoom: 1.0 };
let state = null;
let stamp = "";

if (location.search.includes("key=")) history.replaceState(null, "", location.pathname);

function text(el, value) { el.textContent = value === null || value === undefined ? "-" : String(value); }
function fmt(v, digits) { return typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "-"; }

// OpenCV reference axes (x right, y down, z forward) -> screen, z up on the page.
function project(p) {
  const X = p[0], Y = p[2], Z = -p[1];
  const ca = Math.cos(view.az), sa = Math.sin(view.az), ce = Math.cos(view.el), se = Math.sin(view.el);
  const x1 = X * ca - Y * sa, y1 = X * sa + Y * ca;
  return [x1, Z * ce - y1 * se, y1 * ce + Z * se];
}

function draw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const cams = state ? state.cameras.filter((c) => c.frustum) : [];
  if (!cams.length) {
    ctx.fillStyle = "#888";
    ctx.font = "16px sans-serif";
    ctx.fillText("no calibration yet: waiting for the first batch", 20, 40);
    return;
  }
  const pts = cams.flatMap((c) => c.frustum).concat([[0, 0, 0]]);
  const proj = pts.map(project);
  const lo = [0, 1].map((k) => Math.min(...proj.map((q) => q[k])));
  const hi = [0, 1].map((k) => Math.max(...proj.map((q) => q[k])));
  const scale = view.zoom * 0.85 * Math.min(canvas.width / Math.max(hi[0] - lo[0], 1e-3),
                                             canvas.height / Math.max(hi[1] - lo[1], 1e-3));
  const mid = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2];
  const px = (p) => { const q = project(p); return [canvas.width / 2 + (q[0] - mid[0]) * scale, canvas.height / 2 - (q[1] - mid[1]) * scale]; };
  const line = (a, b, color, width, dash) => {
    const p = px(a), q = px(b);
    ctx.strokeStyle = color; ctx.lineWidth = width; ctx.setLineDash(dash || []);
    ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke();
  };
  const size = state.size || 0.1;
  [["x", [size * 1.5, 0, 0], "#d62728"], ["y", [0, size * 1.5, 0], "#2ca02c"], ["z", [0, 0, size * 1.5], "#1f77b4"]]
    .forEach(([name, e, color]) => { line([0, 0, 0], e, color, 1); const p = px(e); ctx.fillStyle = color; ctx.fillText(name, p[0] + 3, p[1]); });
  state.cameras.forEach((cam, n) => {
    if (!cam.frustum) return;
    const color = COLORS[n % COLORS.length], F = cam.frustum;
    for (let k = 1; k < 5; k++) { line(F[0], F[k], color, 1); line(F[k], F[k % 4 + 1], color, k === 1 ? 4 : 1.5); }
    if (cam.ellipsoid) {
      const E = cam.ellipsoid, c = cam.centre;
      [[0, 1], [1, 2], [0, 2]].forEach(([i, j]) => {
        let prev = null;
        for (let s = 0; s <= 48; s++) {
          const t = (2 * Math.PI * s) / 48;
          const p = [0, 1, 2].map((k) => c[k] + Math.cos(t) * E[i][k] + Math.sin(t) * E[j][k]);
          if (prev) line(prev, p, color, 1);
          prev = p;
        }
      });
    }
    const st = cam.status;
    if (st && st.axis) {
      const a = st.axis.map((v, k) => cam.centre[k] + v * size * 1.2);
      const b = st.axis.map((v, k) => cam.centre[k] - v * size * 1.2);
      line(b, a, "#333", 1.5, [5, 4]);
    }
    const p = px(F[0]);
    ctx.fillStyle = color; ctx.font = "bold 13px sans-serif";
    ctx.fillText(cam.id + (st ? ` (${st.status})` : ""), p[0] + 5, p[1] - 5);
  });
  ctx.setLineDash([]);
}

function row(cells, cls) {
  const tr = document.createElement("tr");
  cells.forEach((v, k) => { const td = document.createElement("td"); text(td, v); if (k === 1 && cls) td.className = cls; tr.appendChild(td); });
  return tr;
}

function render() {
  const r = state.rig;
  text(document.getElementById("summary"),
       `version ${r.version} · ${r.applied} of ${r.batches} batches applied · ${r.queued} queued · ${r.failed} failed`);
  const body = document.querySelector("#cameras tbody");
  body.replaceChildren(...state.cameras.map((c) => {
    const st = c.status || {};
    const tr = row([c.id + (c.id === r.reference ? " (reference)" : ""),
                    st.status ? st.status + (st.reason ? ` (${st.reason})` : "") : (c.frustum ? "n/a" : "waiting"),
                    st.kind ? `${st.kind} [${(st.axis || []).map((v) => v.toFixed(2)).join(", ")}]` : "-",
                    st.sigma === undefined || st.sigma === null ? "-" : fmt(st.sigma, 3) + (st.kind === "rotation" ? " deg" : " mm"),
                    fmt(c.sigma_rot_deg, 4), fmt(c.sigma_trans_mm, 2), st.points, c.lens || "pinhole",
                    c.depth_gain === undefined || c.depth_gain === null ? "-" : fmt(c.depth_gain, 4)], st.status);
    tr.dataset.camera = c.id;
    return tr;
  }));
  const events = state.events.map((e) => row([e.batch, e.type, e.camera]));
  document.querySelector("#events tbody").replaceChildren(...(events.length ? events : [row(["-", "no events yet", "-"])]));
  text(document.getElementById("rig-note"), state.exaggeration
    ? `2-sigma position ellipsoids${state.exaggeration !== 1 ? ` drawn x${state.exaggeration}` : ""}; dashed: weakest direction; thick edge: image top. Drag to turn, wheel to zoom.`
    : "Drag to turn, wheel to zoom.");
  if (r.version > 0) {
    ["convergence", "timeline"].forEach((name) => {
      document.getElementById(name).src = `/rigs/${encodeURIComponent(rigId)}/view/${name}.png?v=${encodeURIComponent(stamp)}`;
    });
  }
  document.body.dataset.version = String(r.version);
  document.body.dataset.stamp = stamp;
  draw();
}

async function poll() {
  try {
    const res = await fetch(`/rigs/${encodeURIComponent(rigId)}/view/state?since=${encodeURIComponent(stamp)}`, { cache: "no-store" });
    if (res.status === 200) { state = await res.json(); stamp = state.stamp; render(); }
    else if (res.status !== 204) {
      const detail = (await res.json().catch(() => ({}))).detail || res.statusText;
      text(document.getElementById("summary"), `the service answered ${res.status}: ${detail}`);
      document.getElementById("summary").className = "error";
      if (res.status === 401 || res.status === 404) return;  // no point asking again
    }
  } catch (err) {
    text(document.getElementById("summary"), `the service does not answer (${err.message}); retrying`);
  }
  setTimeout(poll, pollMs);
}

let drag = null;
canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
window.addEventListener("mouseup", () => { drag = null; });
window.addEventListener("mousemove", (e) => {
  if (!drag) return;
  view.az += (e.clientX - drag[0]) * 0.01;
  view.el = Math.max(-1.5, Math.min(1.5, view.el + (e.clientY - drag[1]) * 0.01));
  drag = [e.clientX, e.clientY];
  draw();
});
canvas.addEventListener("wheel", (e) => { e.preventDefault(); view.zoom *= e.deltaY < 0 ? 1.1 : 1 / 1.1; draw(); }, { passive: false });

draw();
poll();
