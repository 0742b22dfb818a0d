// The monitoring page: server-sent updates (every sample, batched) drawn on canvases.
// No library: labs are often offline, and the page must load from the node's binary.
"use strict";

const WINDOW = 1000; // samples kept per series: 10 s at 100 Hz
const TICK_S = 0.01; // one rig tick

// A series of the last WINDOW (x, y) samples.
class Series {
  constructor(color, width) { this.color = color; this.width = width || 1; this.x = []; this.y = []; }
  push(x, y) {
    this.x.push(x); this.y.push(y === null ? NaN : y);
    if (this.x.length > WINDOW) { this.x.shift(); this.y.shift(); }
  }
}

// A strip chart of several series against the rig tick.
class Chart {
  constructor(id, series) { this.canvas = document.getElementById(id); this.series = series; }
  draw() {
    const c = this.canvas, g = c.getContext("2d"), w = c.width, h = c.height, pad = 42;
    g.clearRect(0, 0, w, h);
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const s of this.series) {
      for (let i = 0; i < s.x.length; i++) {
        if (!Number.isFinite(s.y[i])) continue;
        x0 = Math.min(x0, s.x[i]); x1 = Math.max(x1, s.x[i]);
        y0 = Math.min(y0, s.y[i]); y1 = Math.max(y1, s.y[i]);
      }
    }
    g.strokeStyle = "#ccd"; g.strokeRect(pad, 4, w - pad - 4, h - 20);
    if (!(x1 > x0)) { g.fillStyle = "#889"; g.fillText("waiting for data", pad + 8, h / 2); return; }
    if (!(y1 > y0)) { y0 -= 1e-9; y1 += 1e-9; }
    const span = y1 - y0; y0 -= 0.05 * span; y1 += 0.05 * span;
    const px = (x) => pad + (x - x0) / (x1 - x0) * (w - pad - 4);
    const py = (y) => 4 + (1 - (y - y0) / (y1 - y0)) * (h - 20);
    g.fillStyle = "#556"; g.font = "11px sans-serif";
    for (const y of [y0 + 0.05 * span / 1.1, (y0 + y1) / 2, y1 - 0.05 * span / 1.1]) {
      g.fillText(fmt(y), 2, py(y) + 4);
    }
    g.fillText(`last ${((x1 - x0) * TICK_S).toFixed(1)} s, to tick ${x1}`, w - 170, h - 4);
    for (const s of this.series) {
      g.strokeStyle = s.color; g.lineWidth = s.width; g.beginPath();
      let pen = false;
      for (let i = 0; i < s.x.length; i++) {
        if (!Number.isFinite(s.y[i])) { pen = false; continue; }
        if (pen) g.lineTo(px(s.x[i]), py(s.y[i])); else g.moveTo(px(s.x[i]), py(s.y[i]));
        pen = true;
      }
      g.stroke();
    }
  }
}

function fmt(v) {
  if (!Number.isFinite(v)) return "–";
  const a = Math.abs(v);
  return a !== 0 && (a < 1e-3 || a >= 1e4) ? v.toExponential(2) : v.toPrecision(3);
}

const series = {
  copz: new Series("#1d232b"),
  drag: new Series("#9aa"), dragMean: new Series("#111", 2),
  cp: new Series("#5a3"),
  cmdL: new Series("#1f77b4"), cmdR: new Series("#d62728"),
  spL: new Series("#7fb3df", 2), spR: new Series("#eb9394", 2),
};
const charts = [
  new Chart("plot-copz", [series.copz]),
  new Chart("plot-drag", [series.drag, series.dragMean]),
  new Chart("plot-cp", [series.cp]),
  new Chart("plot-flaps", [series.spL, series.spR, series.cmdL, series.cmdR]),
];

// What a test or a curious user can read from the console.
const state = window.reactMonitor = {
  connected: false, updates: 0, frames: 0, lagged: 0, lastSeq: null, rig: null,
  nodes: [], estop: null, phase: null, controller: null, taps: null, series,
};

function apply(u) {
  state.updates += 1; state.rig = u.rig;
  const b = u.batch;
  for (let i = 0; i < b.seq.length; i++) {
    series.copz.push(b.seq[i], b.cop_z[i]);
    series.drag.push(b.seq[i], b.drag_n[i]);
    series.dragMean.push(b.seq[i], b.drag_mean_n[i]);
    series.cp.push(b.seq[i], b.mean_cp[i]);
  }
  state.frames += b.seq.length;
  if (b.seq.length) state.lastSeq = b.seq[b.seq.length - 1];
  for (let i = 0; i < b.cmd_seq.length; i++) {
    series.cmdL.push(b.cmd_seq[i], b.cmd[i][0]); series.cmdR.push(b.cmd_seq[i], b.cmd[i][1]);
  }
  for (let i = 0; i < b.setpoint_seq.length; i++) {
    series.spL.push(b.setpoint_seq[i], b.setpoint[i][0]); series.spR.push(b.setpoint_seq[i], b.setpoint[i][1]);
  }
  if (u.taps) { state.taps = u.taps; drawTaps(u.taps); }
  state.nodes = u.nodes; state.estop = u.estop; state.phase = u.phase; state.controller = u.controller;
  showHeader(u); showNodes(u.nodes); showEstop(u.estop); showEnvelope(u.envelope, b.setpoint_reason);
  dirty = true;
}

function text(id, v) { document.getElementById(id).textContent = v; }

function showHeader(u) {
  text("rig", `rig ${u.rig}`);
  text("updates", state.updates); text("lagged", state.lagged);
  if (state.lastSeq !== null) text("seq", state.lastSeq);
  const c = u.controller;
  text("controller", c ? `${c.controller} (policy v${c.policy_version}, ${c.compute_us.toFixed(0)} µs)` : "–");
  const p = u.phase, bar = document.getElementById("progress-bar");
  if (p) {
    const of = p.phase_ticks ? ` ${p.ticks} / ${p.phase_ticks} ticks` : ` ${p.ticks} ticks`;
    text("phase", `episode ${p.episode}: ${p.phase} ${p.event}${p.label ? " (" + p.label + ")" : ""},${of}`);
    bar.style.width = p.phase_ticks ? `${Math.min(100, 100 * p.ticks / p.phase_ticks)}%` : "0";
  }
}

function showNodes(nodes) {
  const body = document.querySelector("#nodes tbody");
  body.replaceChildren(...nodes.map((n) => {
    const tr = document.createElement("tr");
    tr.dataset.node = n.node;
    if (!n.alive) tr.className = "dead";
    const cells = [n.node, n.alive ? "yes" : "NO", n.stats_age_s === null ? "–" : n.stats_age_s.toFixed(1),
      n.received, n.published, n.decode_errors, n.dropped, n.deadline_misses,
      fmt(n.latency_p99_ms), fmt(n.step_p99_ms)];
    for (const v of cells) { const td = document.createElement("td"); td.textContent = v; tr.appendChild(td); }
    return tr;
  }));
}

function showEstop(e) {
  const badge = document.getElementById("estop-state");
  if (!e || !e.answered) { badge.textContent = "no bridge answers"; badge.className = "badge off"; return; }
  if (e.latch) {
    badge.textContent = `LATCHED #${e.latch.id}`; badge.className = "badge alarm";
    text("estop-message", `by ${e.latch.source}: ${e.latch.reason}${e.latch_unsaved ? " (NOT saved: a restart would forget it)" : ""}\n` +
      `release: react estop reset --rig ${state.rig} --operator <you> --latch ${e.latch.id}`);
  } else {
    badge.textContent = "clear"; badge.className = "badge on";
  }
}

function showEnvelope(counts, reasons) {
  const names = Object.keys(counts || {});
  const now = reasons.filter((r) => r !== "ok");
  const last = now.length ? `now: ${now[now.length - 1]}; ` : "";
  text("envelope", names.length ? last + "since start " + names.map((k) => `${k} ${counts[k]}`).join(", ") : "no intervention");
}

// Blue (low) to white to red (high) around the map's own range.
function drawTaps(t) {
  const c = document.getElementById("taps"), g = c.getContext("2d");
  const rows = t.cp.length, cols = rows ? t.cp[0].length : 0;
  const all = t.cp.flat().filter(Number.isFinite);
  if (!all.length) return;
  const lo = Math.min(...all), hi = Math.max(...all), mid = (lo + hi) / 2, half = (hi - lo) / 2 || 1;
  const cw = c.width / cols, ch = c.height / rows;
  for (let r = 0; r < rows; r++) {
    for (let k = 0; k < cols; k++) {
      const v = t.cp[r][k];
      if (!Number.isFinite(v)) { g.fillStyle = "#888"; } else {
        const s = Math.max(-1, Math.min(1, (v - mid) / half));
        const a = Math.round(255 * (1 - Math.abs(s)));
        g.fillStyle = s < 0 ? `rgb(${a},${a + Math.round(0.3 * (255 - a))},255)` : `rgb(255,${a},${a})`;
      }
      g.fillRect(k * cw, r * ch, cw - 1, ch - 1);
    }
  }
  text("taps-min", fmt(lo)); text("taps-max", fmt(hi));
}

let dirty = false;
function frame() {
  if (dirty) { for (const c of charts) c.draw(); dirty = false; }
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);

function connect() {
  const es = new EventSource("events");
  const badge = document.getElementById("connection");
  es.onopen = () => { state.connected = true; badge.textContent = "live"; badge.className = "badge on"; };
  es.onerror = () => { state.connected = false; badge.textContent = "reconnecting"; badge.className = "badge alarm"; };
  es.addEventListener("update", (ev) => apply(JSON.parse(ev.data)));
  es.addEventListener("lagged", (ev) => { state.lagged += Number(ev.data); text("lagged", state.lagged); });
}
connect();

const operator = document.getElementById("operator");
operator.value = localStorage.getItem("react-operator") || "";
operator.addEventListener("change", () => localStorage.setItem("react-operator", operator.value));
document.getElementById("estop-button").addEventListener("click", async () => {
  text("estop-message", "sending…");
  const body = JSON.stringify({ operator: operator.value, reason: document.getElementById("estop-reason").value });
  try {
    const r = await fetch("api/estop", { method: "POST", headers: { "Content-Type": "application/json" }, body });
    const j = await r.json();
    text("estop-message", j.latched ? `latched #${j.latch.id}` : `NOT confirmed: ${j.error}`);
  } catch (e) {
    text("estop-message", `NOT sent: ${e}`);
  }
});
