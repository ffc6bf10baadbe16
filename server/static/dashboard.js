// The activeface dashboard: reads /v1/telemetry/stream (Server-Sent Events) and draws the
// series on canvases. No libraries: the page must work on an air-gapped ground station.
"use strict";

const WINDOW_POINTS = 600; // per series, the most recent ones
const COLOURS = ["#4fb3ff", "#ffb84f", "#7ee081", "#ff6f91", "#c49bff"];
const data = {}; // series name -> {t: [], v: []}

function append(name, series) {
  const entry = data[name] || (data[name] = { t: [], v: [] });
  entry.t.push(...series.stamp_s);
  entry.v.push(...series.value);
  const extra = entry.t.length - WINDOW_POINTS;
  if (extra > 0) { entry.t.splice(0, extra); entry.v.splice(0, extra); }
}

function percentile(values, q) {
  if (!values.length) return NaN;
  const sorted = [...values].sort((a, b) => a - b);
  return sorted[Math.min(sorted.length - 1, Math.floor(q * sorted.length))];
}

function draw(canvas) {
  const names = canvas.dataset.series.split(",");
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth, height = canvas.clientHeight;
  canvas.width = width * ratio; canvas.height = height * ratio;
  const ctx = canvas.getContext("2d");
  ctx.scale(ratio, ratio);
  ctx.clearRect(0, 0, width, height);
  const present = names.filter((n) => data[n] && data[n].v.length);
  canvas.dataset.points = String(present.reduce((sum, n) => sum + data[n].v.length, 0));
  if (!present.length) {
    ctx.fillStyle = "#8a96a3"; ctx.fillText("waiting for data…", 8, 16); return;
  }
  let tMin = Infinity, tMax = -Infinity, vMax = 0;
  for (const n of present) {
    tMin = Math.min(tMin, data[n].t[0]); tMax = Math.max(tMax, data[n].t[data[n].t.length - 1]);
    vMax = Math.max(vMax, percentile(data[n].v, 0.99) * 1.2, 1e-3);
  }
  const left = 44, bottom = 16, plotW = width - left - 6, plotH = height - bottom - 6;
  const x = (t) => left + (tMax > tMin ? ((t - tMin) / (tMax - tMin)) * plotW : plotW);
  const y = (v) => 6 + plotH - Math.min(v / vMax, 1) * plotH;
  ctx.strokeStyle = "#2c3640"; ctx.fillStyle = "#8a96a3"; ctx.lineWidth = 1;
  for (let i = 0; i <= 4; i++) {
    const v = (vMax * i) / 4;
    ctx.beginPath(); ctx.moveTo(left, y(v)); ctx.lineTo(left + plotW, y(v)); ctx.stroke();
    ctx.fillText(v < 10 ? v.toFixed(2) : v.toFixed(0), 2, y(v) + 4);
  }
  ctx.fillText(`${Math.round(tMax - tMin)} s`, left + plotW - 30, height - 2);
  present.forEach((n) => {
    ctx.strokeStyle = COLOURS[names.indexOf(n) % COLOURS.length]; ctx.lineWidth = 1.5;
    ctx.beginPath();
    data[n].t.forEach((t, i) => (i ? ctx.lineTo(x(t), y(data[n].v[i])) : ctx.moveTo(x(t), y(data[n].v[i]))));
    ctx.stroke();
    if (data[n].t.length < 60) { // few points: mark each, a lone one would be invisible
      ctx.fillStyle = ctx.strokeStyle;
      data[n].t.forEach((t, i) => ctx.fillRect(x(t) - 2, y(data[n].v[i]) - 2, 4, 4));
    }
  });
}

function readout(name) {
  const element = document.getElementById(`readout-${name}`);
  if (!element || !data[name]) return;
  const v = data[name].v;
  element.textContent =
    `latest ${v[v.length - 1].toFixed(2)} · p50 ${percentile(v, 0.5).toFixed(2)} · ` +
    `p99 ${percentile(v, 0.99).toFixed(2)} · n ${v.length}`;
}

function legend() {
  const canvas = document.getElementById("chart-server");
  const names = canvas.dataset.series.split(",");
  document.getElementById("legend-server").innerHTML = names
    .map((n, i) => {
      const v = data[n] ? data[n].v : [];
      const last = v.length ? v[v.length - 1].toFixed(1) : "–";
      const label = n.replace(/^server_|_ms$/g, "");
      return `<span><b style="color:${COLOURS[i % COLOURS.length]}">■</b> ${label} ${last}</span>`;
    })
    .join(" ");
}

let frameSeq = null;
function show(snapshot) {
  for (const [name, series] of Object.entries(snapshot.series)) append(name, series);
  document.querySelectorAll("canvas[data-series]").forEach(draw);
  ["policy_ms", "frame_to_cmd_ms", "recognition_ms"].forEach(readout);
  legend();
  const drones = Object.entries(snapshot.drones).map(([d, n]) => `${d}: ${n} commands`);
  document.getElementById("drones").textContent = drones.join(" · ");
  if (snapshot.last_action) document.getElementById("action").textContent = snapshot.last_action;
  if (snapshot.frame_seq !== null && snapshot.frame_seq !== frameSeq) {
    frameSeq = snapshot.frame_seq;
    document.getElementById("frame").src = `/v1/telemetry/frame.jpg?seq=${frameSeq}`;
  }
  const r = snapshot.last_recognition;
  if (r) {
    document.getElementById("rec-identity").textContent = r.identity ?? "not recognised";
    document.getElementById("rec-confidence").textContent = r.confidence.toFixed(3);
    document.getElementById("rec-latency").textContent = `${r.round_trip_ms.toFixed(0)} ms`;
    document.getElementById("rec-frame").textContent = String(r.frame_id);
    document.getElementById("rec-error").textContent = r.error ?? "none";
  }
}

function connect() {
  const status = document.getElementById("status");
  const source = new EventSource("/v1/telemetry/stream");
  source.onopen = () => { status.textContent = "live"; };
  source.onmessage = (event) => show(JSON.parse(event.data));
  source.onerror = () => { status.textContent = "reconnecting…"; }; // EventSource retries itself
}

window.addEventListener("resize", () => document.querySelectorAll("canvas[data-series]").forEach(draw));
connect();
