// softstewart dashboard: one websocket, canvases drawn by hand (no library, works offline).
//
// Kept light for a browser on the rig's own cores: messages only store what came, and one
// requestAnimationFrame loop draws what changed: the camera when a new frame is decoded, the plate
// when a new snapshot came, the error plot and the text panels at most SLOW_HZ and only when their
// content changed (text is written only when it differs, so no needless layout).
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
// the camera rate the page asks for (the server caps it at its --fps); 10 fps is the least the page promises
const ASK_FPS = Math.max(1, Number(params.get("fps")) || 12);
const SLOW_HZ = 2; // plot and text panels
// the page's state, also read by the tests and the benchmark (frames and snapshots drawn, bytes received)
const D = (window.dash = {
  frames: 0, decoded: 0, snapshots: 0, series: [], marks: [], epoch: -1, next: 0, bytes: 0, draws: { plot: 0, plate: 0 },
  hello: null, snap: null, frame: null, img: null, replies: [], ws: null,
});
const dirty = { camera: true, plate: false, plot: false, text: false };
const MARK_COLOURS = {
  fault: "#c62828", eval_start: "#6a1b9a", eval_end: "#6a1b9a", pause: "#757575", resume: "#757575",
  start: "#000", stop: "#000", train_end: "#2e7d32", service_lost: "#ef6c00", service_back: "#ef6c00",
};

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/ws${location.search}`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => {
    setText("conn", "connected");
    ws.send(JSON.stringify({ type: "rate", fps: ASK_FPS }));
  };
  ws.onclose = () => { setText("conn", "disconnected, retrying…"); setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") { D.bytes += ev.data.length; onJson(JSON.parse(ev.data)); }
    else { D.bytes += ev.data.byteLength; onFrame(ev.data); }
  };
  D.ws = ws;
}

// binary message: 4-byte header length (big-endian), JSON header, JPEG. One decode at a time: a frame that
// comes while the previous one is still decoding replaces the waiting one (never a backlog)
let decoding = false, waiting = null;
function onFrame(buf) {
  if (decoding) { waiting = buf; return; }
  decoding = true;
  const n = new DataView(buf).getUint32(0);
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const blob = new Blob([new Uint8Array(buf, 4 + n)], { type: "image/jpeg" });
  createImageBitmap(blob).then((bmp) => {
    if (D.img) D.img.close();
    D.img = bmp;
    D.frame = head;
    D.decoded++;
    dirty.camera = true;
    lastImgAt = performance.now();
    kick();
  }).catch(() => {}).finally(() => {
    decoding = false;
    if (waiting) { const w = waiting; waiting = null; onFrame(w); }
  });
}

function onJson(m) {
  if (m.type === "hello") {
    D.hello = m;
    setText("rig", `rig ${m.rig}`);
    fill($("algo"), m.algos);
    fill($("fault-kind"), m.faults);
    return;
  }
  if (m.type === "reply") { showReply(m); return; }
  if (m.type !== "snapshot") return;
  // a new run, or the whole series again (after a reconnect): start over
  if (m.epoch !== D.epoch || m.series_from < D.next) D.series = [];
  D.epoch = m.epoch;
  D.next = m.series_next;
  if (m.series.length) { for (const p of m.series) D.series.push(p); dirty.plot = true; }
  if (D.series.length > 50000) D.series.splice(0, D.series.length - 25000);
  if (m.marks) { D.marks = m.marks; dirty.plot = true; }
  D.snap = m;
  D.snapshots++;
  dirty.plate = dirty.text = true;
  if (!D.img) dirty.camera = true;
  if (performance.now() - lastImgAt > FLOWING_MS) kick();
}

// ---- the one drawing loop: a requestAnimationFrame callback asked for only when something is to draw
// (each one costs the browser a composited frame, drawn or not): while camera frames flow, everything
// else is drawn in the camera's frames; without them, a snapshot asks for one. The plot and the text
// panels are drawn at most SLOW_HZ, a timer bringing them back when they are due and nothing else comes
const FLOWING_MS = 250; // camera frames came this recently: they will ask for the next drawing frame
let frameAsked = false, timer = null, lastImgAt = -1e9, lastSlow = -1e9;
function kick() {
  if (!frameAsked) { frameAsked = true; requestAnimationFrame(frame); }
}
function frame(now) {
  frameAsked = false;
  if (dirty.camera) { dirty.camera = false; drawCamera(); }
  if (dirty.plate) { dirty.plate = false; drawPlate(); }
  if ((dirty.plot || dirty.text) && now - lastSlow >= 1000 / SLOW_HZ) {
    lastSlow = now;
    if (dirty.plot) { dirty.plot = false; drawPlot(); }
    if (dirty.text) { dirty.text = false; drawRun(); drawHealth(); }
  }
  if ((dirty.plot || dirty.text) && timer === null && now - lastImgAt > FLOWING_MS) {
    timer = setTimeout(() => { timer = null; kick(); }, Math.max(0, lastSlow + 1000 / SLOW_HZ - now));
  }
}

// write text only when it changed: an unchanged panel costs no style or layout work
function setText(id, text) {
  const el = typeof id === "string" ? $(id) : id;
  if (el.textContent !== text) el.textContent = text;
}

function fill(sel, items) {
  sel.innerHTML = "";
  for (const it of items) { const o = document.createElement("option"); o.value = o.textContent = it; sel.appendChild(o); }
}

// ---- controls --------------------------------------------------------------------------------
for (const b of document.querySelectorAll("button[data-op]")) {
  b.addEventListener("click", () => {
    const op = b.dataset.op;
    const msg = { type: "control", op };
    if (op === "start") msg.algo = $("algo").value;
    if (op === "fault") msg.kind = $("fault-kind").value;
    if (op === "stop" && !confirm("Stop the run? Its records are closed.")) return;
    if (D.ws && D.ws.readyState === WebSocket.OPEN) D.ws.send(JSON.stringify(msg));
    $("reply").textContent = `${op}…`;
  });
}

function showReply(m) {
  D.replies.push(m);
  const el = $("reply");
  el.className = m.ok ? "" : "bad";
  if (!m.ok) { el.textContent = `${m.op}: ${m.error}`; return; }
  const rest = Object.entries(m).filter(([k]) => !["type", "ok", "op"].includes(k))
    .map(([k, v]) => `${k}=${typeof v === "object" ? JSON.stringify(v) : v}`).join("  ");
  el.textContent = `${m.op}: ${rest}`;
}

// ---- drawing ---------------------------------------------------------------------------------
const fmt = (x, d = 2) => (x === null || x === undefined || !isFinite(x) ? "–" : Number(x).toFixed(d));
const deg = (r) => (r * 180) / Math.PI;

function project(H, x, y) {
  const w = H[6] * x + H[7] * y + H[8];
  return [(H[0] * x + H[1] * y + H[2]) / w, (H[3] * x + H[4] * y + H[5]) / w];
}

// the camera canvas is opaque (nothing shows through it: the compositor need not blend it)
const CAMERA_CTX = $("camera").getContext("2d", { alpha: false });
function drawCamera() {
  const c = $("camera"), g = CAMERA_CTX;
  if (!D.img) {
    g.fillStyle = "#111"; g.fillRect(0, 0, c.width, c.height);
    g.fillStyle = "#aaa"; g.fillText("no camera frames yet", 20, 30);
    return;
  }
  if (c.width !== D.img.width || c.height !== D.img.height) { c.width = D.img.width; c.height = D.img.height; }
  g.drawImage(D.img, 0, 0);
  D.frames++;
  const f = D.frame, det = f.det, s = D.snap;
  const k = f.w / f.src_w;
  const scale = s && s.frame_scale < 1 ? s.frame_scale : 1;
  setText("cam-info", `${f.src_w}×${f.src_h}` + (scale < 1
    ? ` · frames at ${Math.round(scale * 100)} %: the control loop is missing deadlines` : ""));
  if (!det) return;
  g.lineWidth = 2;
  const valid = s && s.state && s.state.plate_valid;
  for (let i = 0; i < det.tag_ids.length; i++) {
    const q = det.tag_corners_px.slice(8 * i, 8 * i + 8);
    g.strokeStyle = valid ? "#00e676" : "#ff1744";
    g.beginPath();
    for (let j = 0; j < 4; j++) g[j ? "lineTo" : "moveTo"](q[2 * j] * k, q[2 * j + 1] * k);
    g.closePath(); g.stroke();
    g.fillStyle = "#ffd600"; g.fillText(String(det.tag_ids[i]), q[0] * k, q[1] * k - 4);
  }
  const H = det.plate_to_px;
  if (H && H.length === 9 && s) {
    const P = (x, y) => project(H, x, y).map((v) => v * k);
    if (s.path.length > 1) {
      g.strokeStyle = "rgba(255,171,64,0.8)"; g.lineWidth = 1.5; g.beginPath();
      s.path.forEach(([x, y], i) => { const [u, v] = P(x, y); g[i ? "lineTo" : "moveTo"](u, v); });
      g.stroke();
    }
    const r = s.schedule ? s.schedule.curriculum_radius_m : 0;
    if (r > 0) {
      g.setLineDash([5, 5]); g.strokeStyle = "#80d8ff"; g.lineWidth = 1; g.beginPath();
      for (let a = 0; a <= 48; a++) {
        const [u, v] = P(r * Math.cos((a / 48) * 2 * Math.PI), r * Math.sin((a / 48) * 2 * Math.PI));
        g[a ? "lineTo" : "moveTo"](u, v);
      }
      g.stroke(); g.setLineDash([]);
    }
    if (s.setpoint) {
      const [u, v] = P(s.setpoint.xy_m[0], s.setpoint.xy_m[1]);
      cross(g, u, v, 8, "#ff4081");
    }
  }
  if (det.puck_found) {
    g.strokeStyle = "#ff9100"; g.lineWidth = 2; g.beginPath();
    g.arc(det.puck_uv_px[0] * k, det.puck_uv_px[1] * k, Math.max(2, det.puck_radius_px * k), 0, 2 * Math.PI);
    g.stroke();
  }
}

function cross(g, u, v, r, colour) {
  g.strokeStyle = colour; g.lineWidth = 2; g.beginPath();
  g.moveTo(u - r, v); g.lineTo(u + r, v); g.moveTo(u, v - r); g.lineTo(u, v + r); g.stroke();
}

function drawPlate() {
  const c = $("plate"), g = c.getContext("2d"), s = D.snap, h = D.hello;
  D.draws.plate++;
  g.clearRect(0, 0, c.width, c.height);
  if (!h) return;
  const R = h.plate_side_m, cx = c.width / 2, cy = c.height / 2, sc = (0.45 * c.width) / R;
  const P = (x, y) => [cx + x * sc, cy - y * sc]; // plate frame: x right, y up
  g.fillStyle = "#eceff1"; g.strokeStyle = "#90a4ae"; g.lineWidth = 2; g.beginPath();
  for (let i = 0; i < 6; i++) { const [u, v] = P(R * Math.cos((i * Math.PI) / 3), R * Math.sin((i * Math.PI) / 3)); g[i ? "lineTo" : "moveTo"](u, v); }
  g.closePath(); g.fill(); g.stroke();
  if (!s) return;
  const r = s.schedule ? s.schedule.curriculum_radius_m : 0;
  if (r > 0) {
    g.setLineDash([5, 5]); g.strokeStyle = "#0288d1"; g.lineWidth = 1;
    g.beginPath(); g.arc(cx, cy, r * sc, 0, 2 * Math.PI); g.stroke(); g.setLineDash([]);
  }
  if (s.path.length > 1) {
    g.strokeStyle = "rgba(239,108,0,0.6)"; g.lineWidth = 1.5; g.beginPath();
    s.path.forEach(([x, y], i) => { const [u, v] = P(x, y); g[i ? "lineTo" : "moveTo"](u, v); });
    g.stroke();
  }
  if (s.setpoint) { const [u, v] = P(...s.setpoint.xy_m); cross(g, u, v, 7, "#d81b60"); }
  const st = s.state;
  if (st) {
    const [u, v] = P(...st.puck_xy_m);
    g.fillStyle = st.puck_valid ? "#ef6c00" : "rgba(120,120,120,0.5)";
    g.beginPath(); g.arc(u, v, h.puck_radius_m * sc, 0, 2 * Math.PI); g.fill();
    const [roll, pitch] = st.plate_rpy_rad;
    // tilt bubble: where a marble would roll (pitch about y moves it along x, roll about x along -y)
    const bx = 40, by = c.height - 40, br = 28, lim = (6 * Math.PI) / 180;
    g.strokeStyle = "#607d8b"; g.lineWidth = 1; g.beginPath(); g.arc(bx, by, br, 0, 2 * Math.PI); g.stroke();
    const clamp = (x) => Math.max(-1, Math.min(1, x / lim));
    g.fillStyle = st.plate_valid ? "#37474f" : "#c62828";
    g.beginPath(); g.arc(bx + br * clamp(pitch), by + br * clamp(roll), 4, 0, 2 * Math.PI); g.fill();
    setText("plate-info", `roll ${fmt(deg(roll))}°  pitch ${fmt(deg(pitch))}°` +
      (st.puck_valid ? "" : "  (puck not seen)") + (st.plate_valid ? "" : "  (plate not seen)"));
  }
}

function drawPlot() {
  const c = $("plot"), g = c.getContext("2d"), pts = D.series;
  D.draws.plot++;
  g.clearRect(0, 0, c.width, c.height);
  const L = 48, Rm = 52, T = 10, B = 24, W = c.width - L - Rm, Hh = c.height - T - B;
  g.strokeStyle = "#bbb"; g.strokeRect(L, T, W, Hh);
  if (!pts.length) { g.fillStyle = "#777"; g.fillText("no run steps yet", L + 10, T + 20); return; }
  const stride = Math.max(1, Math.floor(pts.length / W));
  const lastMark = D.marks.length ? D.marks[D.marks.length - 1].step : 0;
  const x0 = pts[0][0], x1 = Math.max(pts[pts.length - 1][0], lastMark, x0 + 1);
  let eMax = 0.5, rMin = Infinity, rMax = -Infinity;
  for (const [, e, r] of pts) {
    if (e !== null && e > eMax) eMax = e;
    if (r !== null) { rMin = Math.min(rMin, r); rMax = Math.max(rMax, r); }
  }
  if (!isFinite(rMin)) { rMin = -1; rMax = 0; }
  if (rMax - rMin < 1e-6) { rMin -= 0.5; rMax += 0.5; }
  const X = (st) => L + ((st - x0) / (x1 - x0)) * W;
  const YE = (e) => T + Hh - (e / eMax) * Hh;
  const YR = (r) => T + Hh - ((r - rMin) / (rMax - rMin)) * Hh;
  const rowEnd = [-Infinity, -Infinity, -Infinity, -Infinity];  // labels of marks close together stack in rows
  for (const m of D.marks) {
    if (m.step < x0) continue;
    const x = X(m.step);
    g.strokeStyle = MARK_COLOURS[m.kind] || "#999"; g.lineWidth = 1; g.setLineDash([3, 3]);
    g.beginPath(); g.moveTo(x, T); g.lineTo(x, T + Hh); g.stroke(); g.setLineDash([]);
    const row = rowEnd.findIndex((end) => x + 2 > end + 4);
    if (row < 0) continue;  // four labels deep already: the line alone marks it
    g.fillStyle = g.strokeStyle; g.fillText(m.kind, x + 2, T + 10 + 12 * row);
    rowEnd[row] = x + 2 + g.measureText(m.kind).width;
  }
  const line = (idx, Y, colour) => {
    g.strokeStyle = colour; g.lineWidth = 1.2; g.beginPath(); let on = false;
    for (let i = 0; i < pts.length; i += stride) {
      const v = pts[i][idx];
      if (v === null) { on = false; continue; }
      g[on ? "lineTo" : "moveTo"](X(pts[i][0]), Y(v)); on = true;
    }
    g.stroke();
  };
  line(2, YR, "#ef6c00");
  line(1, YE, "#1565c0");
  g.fillStyle = "#1565c0"; g.fillText(`${fmt(eMax, 1)} cm`, 4, T + 8); g.fillText("0", 30, T + Hh);
  g.fillStyle = "#ef6c00"; g.fillText(fmt(rMax), c.width - Rm + 4, T + 8); g.fillText(fmt(rMin), c.width - Rm + 4, T + Hh);
  g.fillStyle = "#555"; g.fillText(`step ${x0}`, L, c.height - 6); g.fillText(`step ${pts[pts.length - 1][0]}`, L + W - 60, c.height - 6);
  const last = pts[pts.length - 1];
  g.fillText(`now: ${fmt(last[1])} cm, r ${fmt(last[2])}`, L + W / 2 - 50, c.height - 6);
}

function drawRun() {
  const s = D.snap, sch = s.schedule;
  setText("run", sch && sch.run_id
    ? `run ${sch.run_id}: ${sch.phase} at step ${sch.step}, α ${fmt(sch.alpha, 3)}, curriculum ${fmt(100 * sch.curriculum_radius_m, 1)} cm`
    : "no run");
  const key = JSON.stringify(s.alerts);
  if (key === drawRun.alerts) return;
  drawRun.alerts = key;
  const al = $("alerts");
  al.innerHTML = "";
  for (const a of s.alerts.slice().reverse()) {
    const li = document.createElement("li"); li.textContent = `[${a.level}] ${a.source}: ${a.message}`; al.appendChild(li);
  }
}

// the services table: rows made once per set of names, then only changed cells written
const rows = {};
function drawHealth() {
  const s = D.snap, t = $("health");
  const names = Object.keys(s.health || {});
  if (names.join() !== Object.keys(rows).join()) {
    t.innerHTML = "";
    for (const k of Object.keys(rows)) delete rows[k];
    for (const name of names) {
      const tr = document.createElement("tr");
      for (let i = 0; i < 4; i++) tr.appendChild(document.createElement("td"));
      tr.cells[0].textContent = name;
      t.appendChild(tr);
      rows[name] = tr;
    }
  }
  for (const [name, h] of Object.entries(s.health || {})) {
    const c = rows[name].cells;
    setText(c[1], h.alive ? "alive" : "DOWN");
    const cls = h.alive ? "up" : "down";
    if (c[1].className !== cls) c[1].className = cls;
    setText(c[2], h.topic ? fmt(h.rate_hz, 1) + " Hz" : "");
    setText(c[3], h.topic || "");
  }
  const l = s.learner;
  setText("learner", l
    ? `mode ${l.mode}  step ${l.step}  updates ${l.updates}\nplan p50 ${fmt(l.plan_ms_p50, 1)} ms  p99 ${fmt(l.plan_ms_p99, 1)} ms\n` +
      `deadline misses ${l.deadline_misses}  reward ${fmt(l.reward, 3)}`
    : "no learner stats");
  const a = s.telemetry;
  setText("actuation", a
    ? `torque ${a.torque_on ? "on" : "OFF"}  ${a.holding_level ? "HOLDING LEVEL" : "tracking"}\n` +
      `temperature °C ${a.temperature_c.join(" ")}\nhw error ${a.hw_error.join(" ")}`
    : "no telemetry");
}

connect();
kick();
