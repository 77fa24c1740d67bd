// sprayswarm ground-station dashboard: polls /api/state (~5 Hz) and draws on canvases.
// No libraries, no network beyond this server.
"use strict";

const COLORS = ["#4fb3ff", "#ff9f43", "#3ccf7a", "#e056fd", "#f5d547", "#ff6b81", "#48dbfb", "#c8d6e5"];
const INFERNO = [[0, 0, 4], [40, 11, 84], [101, 21, 110], [159, 42, 99], [212, 72, 66],
                 [245, 125, 21], [250, 193, 39], [252, 255, 164]];
let mission = null;
let last = null;
const $ = (id) => document.getElementById(id);

function num(v) { return v === "inf" ? Infinity : v === "-inf" ? -Infinity : v; }
function fmt(v, d = 2) {
  v = num(v);
  if (v === null || v === undefined || Number.isNaN(v)) return "–";
  if (v === Infinity) return "∞";
  return Number(v).toFixed(d);
}
function colorOf(id) {
  const i = mission ? mission.vehicles.findIndex((v) => v.id === id) : -1;
  return COLORS[(i >= 0 ? i : id) % COLORS.length];
}
function inferno(f) {
  f = Math.max(0, Math.min(1, f)) * (INFERNO.length - 1);
  const i = Math.min(INFERNO.length - 2, Math.floor(f)), u = f - i, a = INFERNO[i], b = INFERNO[i + 1];
  return [a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), a[2] + u * (b[2] - a[2])];
}
function niceStep(range, n) {
  const raw = range / Math.max(1, n), p = Math.pow(10, Math.floor(Math.log10(raw))), m = raw / p;
  return (m < 1.5 ? 1 : m < 3 ? 2 : m < 7 ? 5 : 10) * p;
}
function ticks(lo, hi, n) {
  const s = niceStep(hi - lo, n), out = [];
  for (let v = Math.ceil(lo / s - 1e-9) * s; v <= hi + 1e-9 * s; v += s) out.push(Math.abs(v) < s * 1e-9 ? 0 : v);
  return out;
}
function tickLabel(v, step) { const d = Math.max(0, -Math.floor(Math.log10(step) + 1e-9)); return v.toFixed(d); }

// ------------------------------------------------------------------ map
function mapGeometry(cv) {
  const W = mission.domain.width_m, H = mission.domain.height_m;
  const L = 64, R = 96, T = 14, B = 48;
  const s = Math.min((cv.width - L - R) / W, (cv.height - T - B) / H);
  return { W, H, s, x0: L, y0: T + H * s, X: (e) => L + e * s, Y: (n) => T + (H - n) * s, pw: W * s, ph: H * s, T };
}

function drawMap(st) {
  const cv = $("map"), g = cv.getContext("2d"), m = mapGeometry(cv);
  g.clearRect(0, 0, cv.width, cv.height);
  g.fillStyle = "#05080b";
  g.fillRect(m.x0, m.T, m.pw, m.ph);
  // heatmap: a small image of the interpolated readings, scaled up with bilinear smoothing
  const hm = st.heatmap;
  let vmax = 0;
  if (hm) {
    vmax = Math.max(1e-12, hm.max || 0);
    const off = document.createElement("canvas");
    off.width = hm.nx; off.height = hm.ny;
    const og = off.getContext("2d"), img = og.createImageData(hm.nx, hm.ny);
    for (let j = 0; j < hm.ny; j++) for (let i = 0; i < hm.nx; i++) {
      const v = num(hm.values[j * hm.nx + i]) || 0, c = inferno(Math.sqrt(Math.max(0, v) / vmax));
      const k = ((hm.ny - 1 - j) * hm.nx + i) * 4;
      img.data[k] = c[0]; img.data[k + 1] = c[1]; img.data[k + 2] = c[2]; img.data[k + 3] = 235;
    }
    og.putImageData(img, 0, 0);
    g.imageSmoothingEnabled = true;
    g.imageSmoothingQuality = "high";
    g.drawImage(off, m.x0, m.T, m.pw, m.ph);
    $("heat-label").textContent = hm.label + " (√ scale)";
  }
  // Voronoi cells V_i: the domain clipped by the perpendicular bisectors (the same nearest-UAV
  // rule as the server's partition of the sensors)
  const pts = st.uavs.filter((u) => num(u.east_m) !== null).map((u) => [num(u.east_m), num(u.north_m)]);
  g.strokeStyle = "rgba(230,238,247,0.9)"; g.lineWidth = 1.5; g.setLineDash([5, 4]);
  for (let i = 0; i < pts.length; i++) {
    let poly = [[0, 0], [m.W, 0], [m.W, m.H], [0, m.H]];
    for (let j = 0; j < pts.length && poly.length; j++) {
      if (j === i) continue;
      const [ax, ay] = pts[i], [bx, by] = pts[j], nx = bx - ax, ny = by - ay;
      const c = (nx * (ax + bx) + ny * (ay + by)) / 2, f = (p) => nx * p[0] + ny * p[1] - c, out = [];
      for (let k = 0; k < poly.length; k++) {
        const p = poly[k], q = poly[(k + 1) % poly.length], fp = f(p), fq = f(q);
        if (fp <= 0) out.push(p);
        if ((fp < 0 && fq > 0) || (fp > 0 && fq < 0)) { const u = fp / (fp - fq); out.push([p[0] + u * (q[0] - p[0]), p[1] + u * (q[1] - p[1])]); }
      }
      poly = out;
    }
    if (poly.length > 2) {
      g.beginPath(); poly.forEach((p, k) => (k ? g.lineTo(m.X(p[0]), m.Y(p[1])) : g.moveTo(m.X(p[0]), m.Y(p[1]))));
      g.closePath(); g.stroke();
    }
  }
  g.setLineDash([]);
  // sensors
  const sp = mission.sensors.positions;
  if (sp.length <= 4000) {
    g.fillStyle = "rgba(160,175,190,0.45)";
    for (const p of sp) g.fillRect(m.X(p[0]) - 1, m.Y(p[1]) - 1, 2, 2);
  }
  // sources
  g.strokeStyle = "#ff4d6d"; g.lineWidth = 2;
  for (const s of mission.sources) {
    const x = m.X(s[0]), y = m.Y(s[1]);
    g.beginPath(); g.moveTo(x, y - 7); g.lineTo(x + 7, y); g.lineTo(x, y + 7); g.lineTo(x - 7, y); g.closePath(); g.stroke();
  }
  // trails, setpoints, UAVs
  for (const u of st.uavs) {
    const c = colorOf(u.id);
    if (u.trail.length > 1) {
      g.strokeStyle = c; g.globalAlpha = 0.8; g.lineWidth = 1.6; g.beginPath();
      u.trail.forEach((p, k) => (k ? g.lineTo(m.X(p[0]), m.Y(p[1])) : g.moveTo(m.X(p[0]), m.Y(p[1]))));
      g.stroke(); g.globalAlpha = 1;
    }
    if (u.setpoint) {
      const x = m.X(u.setpoint[0]), y = m.Y(u.setpoint[1]);
      g.strokeStyle = "#fff"; g.lineWidth = 1; g.strokeRect(x - 4, y - 4, 8, 8);
    }
  }
  for (const u of st.uavs) {
    const e = num(u.east_m), n = num(u.north_m);
    if (e === null || n === null) continue;
    const x = m.X(e), y = m.Y(n), c = colorOf(u.id);
    if (mission.r_s) {
      g.strokeStyle = c; g.globalAlpha = 0.55; g.setLineDash([3, 4]); g.lineWidth = 1;
      g.beginPath(); g.arc(x, y, mission.r_s * m.s, 0, 2 * Math.PI); g.stroke(); g.setLineDash([]); g.globalAlpha = 1;
    }
    g.fillStyle = c; g.beginPath(); g.arc(x, y, 7, 0, 2 * Math.PI); g.fill();
    g.strokeStyle = u.in_area ? "#ffffff" : "#0b1015"; g.lineWidth = u.in_area ? 3 : 1.5; g.stroke();
    g.font = "bold 12px sans-serif"; g.fillStyle = "#fff"; g.strokeStyle = "#000"; g.lineWidth = 3;
    g.strokeText("UAV " + u.id, x + 10, y - 8); g.fillText("UAV " + u.id, x + 10, y - 8);
  }
  // frame, axes, ticks
  g.strokeStyle = "#8796a8"; g.lineWidth = 1; g.strokeRect(m.x0, m.T, m.pw, m.ph);
  if (mission.geofence_margin_m > 0) {
    const q = mission.geofence_margin_m * m.s;
    g.strokeStyle = "rgba(240,180,41,0.8)"; g.setLineDash([6, 4]);
    g.strokeRect(m.x0 + q, m.T + q, m.pw - 2 * q, m.ph - 2 * q); g.setLineDash([]);
  }
  g.fillStyle = "#c5d0dc"; g.font = "12px sans-serif";
  const sx = niceStep(m.W, 8), sy = niceStep(m.H, 8);
  g.textAlign = "center"; g.textBaseline = "top";
  for (const v of ticks(0, m.W, 8)) {
    const x = m.X(v); g.beginPath(); g.moveTo(x, m.y0); g.lineTo(x, m.y0 + 5); g.stroke();
    g.fillText(tickLabel(v, sx), x, m.y0 + 7);
  }
  g.textAlign = "right"; g.textBaseline = "middle";
  for (const v of ticks(0, m.H, 8)) {
    const y = m.Y(v); g.beginPath(); g.moveTo(m.x0 - 5, y); g.lineTo(m.x0, y); g.stroke();
    g.fillText(tickLabel(v, sy), m.x0 - 7, y);
  }
  g.textAlign = "center"; g.textBaseline = "alphabetic"; g.font = "13px sans-serif";
  g.fillText("east (m)", m.x0 + m.pw / 2, m.y0 + 40);
  g.save(); g.translate(16, m.T + m.ph / 2); g.rotate(-Math.PI / 2); g.fillText("north (m)", 0, 0); g.restore();
  // colour bar
  const bx = m.x0 + m.pw + 22, bw = 14;
  for (let k = 0; k < m.ph; k++) {
    const c = inferno(1 - k / m.ph); g.fillStyle = `rgb(${c[0]},${c[1]},${c[2]})`; g.fillRect(bx, m.T + k, bw, 1.5);
  }
  g.strokeStyle = "#8796a8"; g.strokeRect(bx, m.T, bw, m.ph);
  g.fillStyle = "#c5d0dc"; g.font = "11px sans-serif"; g.textAlign = "left"; g.textBaseline = "middle";
  for (const f of [0, 0.25, 0.5, 0.75, 1]) {
    const y = m.T + (1 - f) * m.ph; g.fillText(hm ? (f * f * vmax).toPrecision(2) : "–", bx + bw + 4, y);
  }
  g.save(); g.translate(bx + bw + 44, m.T + m.ph / 2); g.rotate(Math.PI / 2); g.textAlign = "center";
  g.fillText("ρ (units/m²)", 0, 0); g.restore();
}

// ------------------------------------------------------------------ table, alerts, events
function renderTable(st) {
  const tb = document.querySelector("#uav-table tbody");
  const alerting = new Set(st.alerts.filter((a) => a.vehicle_id !== null).map((a) => a.vehicle_id));
  for (const u of st.uavs) {
    let tr = tb.querySelector(`tr[data-uav="${u.id}"]`);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.uav = String(u.id);
      tr.className = "uav-row";
      tr.innerHTML = `<td class="id"><span class="dot" style="background:${colorOf(u.id)}"></span>UAV ${u.id}</td>` +
        '<td class="pos"></td><td class="mode"></td><td class="armed"></td><td class="battery"></td>' +
        '<td class="spray"></td><td class="tank"></td><td class="link"></td><td class="inarea"></td>';
      tb.appendChild(tr);
    }
    const cell = (c) => tr.querySelector("." + c);
    const e = num(u.east_m), n = num(u.north_m);
    cell("pos").textContent = e === null ? "–" : `${fmt(e, 3)}, ${fmt(n, 3)}`;
    tr.dataset.east = e === null ? "" : String(e);
    tr.dataset.north = n === null ? "" : String(n);
    cell("mode").textContent = u.mode || (u.stage ? `(${u.stage})` : "–");
    cell("armed").textContent = u.armed === null ? "–" : u.armed ? "yes" : "no";
    cell("armed").className = "armed " + (u.armed ? "good" : "");
    const b = num(u.battery_pct);
    cell("battery").textContent = b === null ? "–" : `${fmt(b, 0)} %`;
    cell("battery").className = "battery " + (b !== null && b < 20 ? "bad" : b !== null && b < 40 ? "warn" : "");
    cell("spray").textContent = fmt(u.spray_rate, 3);
    const tank = num(u.tank_left);
    cell("tank").textContent = fmt(tank, 2);
    cell("tank").className = "tank " + (tank === 0 ? "bad" : "");
    const age = num(u.link_age_s);
    cell("link").textContent = age === Infinity ? "never" : `${fmt(age, 1)} s`;
    cell("link").className = "link " + (u.alive === false || (age !== Infinity && age > mission.link_timeout_s) ? "bad" : age < 1 ? "good" : "warn");
    cell("inarea").textContent = u.in_area === null ? "–" : u.in_area ? "inside" : "outside";
    cell("inarea").className = "inarea " + (u.in_area ? "good" : "");
    tr.classList.toggle("alerting", alerting.has(u.id));
  }
}

function renderList(el, items, empty, fn) {
  el.innerHTML = "";
  if (!items.length) { const li = document.createElement("li"); li.className = "none"; li.textContent = empty; el.appendChild(li); return; }
  for (const it of items) el.appendChild(fn(it));
}

function renderAlerts(st) {
  $("alert-count").textContent = st.alerts.length ? `${st.alerts.length} active` : "";
  renderList($("alerts"), st.alerts, "no active alerts", (a) => {
    const li = document.createElement("li");
    li.className = `alert ${a.severity} alert-${a.kind}`;
    li.dataset.kind = a.kind; if (a.vehicle_id !== null) li.dataset.uav = a.vehicle_id;
    li.innerHTML = `<span class="kind"></span><span class="text"></span>`;
    li.querySelector(".kind").textContent = a.kind.replace("_", " ");
    li.querySelector(".text").textContent = a.text;
    return li;
  });
  renderList($("events"), st.events.slice().reverse(), "no events", (e) => {
    const li = document.createElement("li"); li.className = e.severity;
    li.textContent = `t=${fmt(e.t_s, 2)} s  ${e.source}  ${e.kind}${e.vehicle_id ? " (UAV " + e.vehicle_id + ")" : ""}: ${e.text}`;
    return li;
  });
}

// ------------------------------------------------------------------ P chart
function drawChart(st) {
  const cv = $("pchart"), g = cv.getContext("2d"), h = st.p_history;
  g.clearRect(0, 0, cv.width, cv.height);
  $("p-label").textContent = h.label;
  const L = 58, R = 12, T = 10, B = 34, w = cv.width - L - R, hh = cv.height - T - B;
  const ts = h.t_s, ps = h.p.map((v) => num(v) || 0);
  // an empty or all-zero history still gets a readable axis (0..1)
  const tmax = Math.max(1, ts.length ? ts[ts.length - 1] : 1), pmax = (Math.max(...ps, 0) || 1) * 1.1;
  const X = (t) => L + (t / tmax) * w, Y = (p) => T + hh - (p / pmax) * hh;
  g.strokeStyle = "#2a3542"; g.fillStyle = "#c5d0dc"; g.font = "11px sans-serif"; g.lineWidth = 1;
  const sx = niceStep(tmax, 6), sy = niceStep(pmax, 4);
  g.textAlign = "center"; g.textBaseline = "top";
  for (const v of ticks(0, tmax, 6)) { g.beginPath(); g.moveTo(X(v), T); g.lineTo(X(v), T + hh); g.stroke(); g.fillText(tickLabel(v, sx), X(v), T + hh + 4); }
  g.textAlign = "right"; g.textBaseline = "middle";
  for (const v of ticks(0, pmax, 4)) { g.beginPath(); g.moveTo(L, Y(v)); g.lineTo(L + w, Y(v)); g.stroke(); g.fillText(tickLabel(v, sy), L - 5, Y(v)); }
  g.strokeStyle = "#8796a8"; g.strokeRect(L, T, w, hh);
  g.textAlign = "center"; g.textBaseline = "alphabetic"; g.fillText("t (s)", L + w / 2, cv.height - 4);
  g.save(); g.translate(12, T + hh / 2); g.rotate(-Math.PI / 2); g.fillText("P (units)", 0, 0); g.restore();
  if (ts.length > 1) {
    g.strokeStyle = "#f98c0a"; g.lineWidth = 2; g.beginPath();
    ts.forEach((t, k) => (k ? g.lineTo(X(t), Y(ps[k])) : g.moveTo(X(t), Y(ps[k]))));
    g.stroke();
  }
}

// ------------------------------------------------------------------ loop
function render(st) {
  $("t").textContent = fmt(st.t_s, 2);
  $("tick").textContent = st.tick === null ? "–" : st.tick;
  $("messages").textContent = st.messages;
  $("drops").textContent = st.drops_total;
  $("drops").title = JSON.stringify(st.drops);
  drawMap(st); renderTable(st); renderAlerts(st); drawChart(st);
}

async function poll() {
  try {
    const r = await fetch("/api/state", { cache: "no-store" });
    if (!r.ok) throw new Error("HTTP " + r.status);
    last = await r.json();
    render(last);
    $("conn").textContent = "connected"; $("conn").className = "conn ok";
    document.body.dataset.polls = String(Number(document.body.dataset.polls || 0) + 1);
  } catch (err) {
    $("conn").textContent = "dashboard server unreachable"; $("conn").className = "conn bad";
  }
  setTimeout(poll, 200);
}

async function init() {
  try {
    const r = await fetch("/api/mission", { cache: "no-store" });
    mission = await r.json();
  } catch (err) { setTimeout(init, 1000); return; }
  $("mission-name").textContent = mission.name + (mission.algorithm ? ` (${mission.algorithm})` : "");
  $("source-badge").textContent = mission.source; $("source-badge").className = "badge " + mission.source;
  const o = mission.origin;
  $("origin").textContent = `local metres from the SW corner; geo origin ${o.lat_deg.toFixed(6)}°, ` +
    `${o.lon_deg.toFixed(6)}°, ${o.alt_m.toFixed(1)} m AMSL (flight alt ${o.flight_alt_m} m); ` +
    `domain ${mission.domain.width_m} × ${mission.domain.height_m} m`;
  document.title = `sprayswarm · ${mission.name}`;
  poll();
}
init();
