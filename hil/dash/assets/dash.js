// hil dash: the tuning page. Polls /api/state at 20 Hz (status + the controller's decimated
// trace after the last index it has), redraws the plots with uPlot, and sends changes to
// /api/set and /api/{start,stop,reset,estop} with this page load's token.
"use strict";

const CSRF = document.querySelector('meta[name="dash-csrf"]').content;
const POLL_MS = 50;                 // 20 Hz
const KEYS = ["kp", "kd", "ki", "friction_comp_kf"];
const $ = (id) => document.getElementById(id);

let n = null;                       // joint count, from the first status
let epoch = null, next = 0;         // position in the server's trace window
let statusSeq = -1, status = null;
let gainChanges = null;             // count at the last status
const marks = [];                   // controller times of gain changes seen here [s]
const data = { t: [], qref: [], q: [], duty: [] };   // data.qref[j] = [...]
const charts = [];                  // per joint: [position chart, error/duty chart]
let windowS = 10;

async function api(path, body) {
  const opts = { headers: { "X-Dash-Token": CSRF } };
  if (body !== undefined) {
    opts.method = "POST";
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const r = await fetch(path, opts);
  let reply;
  try { reply = await r.json(); } catch (e) { reply = { ok: false, error: `HTTP ${r.status}` }; }
  return reply;
}

function fmt(x, digits = 3) {
  if (x === null || x === undefined) return "–";
  const a = Math.abs(Number(x));
  if (a >= 10 ** digits) return `${Math.round(Number(x))}`;
  return `${+Number(x).toPrecision(digits)}`;
}

// ------------------------------------------------------------------ layout
function build(nJoints) {
  n = nJoints;
  const body = $("gains").tBodies[0];
  const track = $("tracking").tBodies[0];
  for (let j = 0; j < n; j++) {
    const tr = body.insertRow();
    tr.insertCell().textContent = `${j + 1}`;
    for (const key of KEYS) {
      const inp = document.createElement("input");
      inp.type = "text"; inp.inputMode = "decimal"; inp.autocomplete = "off";
      inp.id = `${key}-${j + 1}`; inp.dataset.key = key; inp.dataset.joint = `${j + 1}`;
      tr.insertCell().appendChild(inp);
    }
    const tt = track.insertRow();
    tt.insertCell().textContent = `${j + 1}`;
    tt.insertCell().id = `rmse-${j + 1}`;
    tt.insertCell().id = `maxe-${j + 1}`;
    data.qref.push([]); data.q.push([]); data.duty.push([]);
  }
  for (const inp of document.querySelectorAll("#side input")) {
    inp.addEventListener("input", () => markDirty(inp));
    inp.addEventListener("keydown", (e) => { if (e.key === "Enter") applyEdits(); });
  }
  const grid = $("joints");
  for (let j = 0; j < n; j++) {
    const card = document.createElement("div");
    card.className = "joint";
    card.innerHTML = `<h3>joint ${j + 1}</h3><div class="pos"></div><div class="err"></div>`;
    grid.appendChild(card);
    const width = Math.max(360, card.clientWidth - 16);
    const markHook = { draw: [drawMarks] };
    const pos = new uPlot({
      width, height: 130, legend: { show: true }, cursor: { drag: { x: false, y: false } },
      scales: { x: { time: false } },
      axes: [{ size: 28 }, { size: 48, label: "rad", labelSize: 12 }],
      series: [{ label: "t [s]" }, { label: "q_ref", stroke: "#8250df", width: 1.5 },
               { label: "q", stroke: "#0969da", width: 1.5 }],
      hooks: markHook,
    }, [[], [], []], card.querySelector(".pos"));
    const err = new uPlot({
      width, height: 110, legend: { show: true }, cursor: { drag: { x: false, y: false } },
      scales: { x: { time: false }, duty: { range: [-1, 1] } },
      axes: [{ size: 28 }, { size: 48, label: "mrad", labelSize: 12 },
             { scale: "duty", side: 1, size: 40, label: "duty", labelSize: 12, grid: { show: false } }],
      series: [{ label: "t [s]" }, { label: "e [mrad]", stroke: "#cf222e", width: 1.5 },
               { label: "duty", stroke: "#1f883d", width: 1, scale: "duty" }],
      hooks: markHook,
    }, [[], [], []], card.querySelector(".err"));
    charts.push([pos, err]);
  }
}

function drawMarks(u) {
  const ctx = u.ctx;
  const [x0, x1] = [u.scales.x.min, u.scales.x.max];
  ctx.save();
  ctx.strokeStyle = "#d4a72c"; ctx.setLineDash([4, 3]); ctx.lineWidth = 1.5;
  for (const t of marks) {
    if (t < x0 || t > x1) continue;
    const x = u.valToPos(t, "x", true);
    ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke();
  }
  ctx.restore();
}

// ------------------------------------------------------------------ gains
function current(key, joint) {
  if (!status) return null;
  if (key === "smith_delay_s") return status.smith_delay_s;
  const vec = key === "friction_comp_kf" ? status.friction_comp_kf : status.gains[key];
  return vec[joint - 1];
}

function markDirty(inp) {
  const v = inp.value.trim();
  const ok = v !== "" && Number.isFinite(Number(v)) && Number(v) >= 0;
  inp.classList.toggle("bad", !ok);
  inp.classList.toggle("dirty", ok && Number(v) !== current(inp.dataset.key, Number(inp.dataset.joint)));
}

function showGains() {
  for (const inp of document.querySelectorAll("#side input")) {
    if (inp.classList.contains("dirty") || inp.classList.contains("bad") || document.activeElement === inp) continue;
    const v = current(inp.dataset.key, Number(inp.dataset.joint));
    inp.value = v === null || v === undefined ? "" : `${+Number(v).toPrecision(6)}`;
  }
}

function showReply(text, bad) {
  $("reply").textContent = text;
  $("reply").classList.toggle("bad", !!bad);
}

async function applyEdits() {
  const req = {};
  for (const inp of document.querySelectorAll("#side input.dirty")) {
    const v = Number(inp.value.trim());
    if (inp.dataset.key === "smith_delay_s") { req.smith_delay_s = v; continue; }
    (req[inp.dataset.key] = req[inp.dataset.key] || {})[inp.dataset.joint] = v;
  }
  if (document.querySelector("#side input.bad")) { showReply("fix the red fields first: each is a number >= 0", true); return; }
  if (!Object.keys(req).length) { showReply("nothing edited: change a field, then Enter or Apply"); return; }
  const r = await api("/api/set", req);
  if (!r.ok) { showReply(`refused: ${r.error}`, true); return; }
  for (const inp of document.querySelectorAll("#side input.dirty")) inp.classList.remove("dirty");
  const parts = Object.entries(r.applied).map(([k, ch]) => `${k} ${JSON.stringify(ch.old)} → ${JSON.stringify(ch.new)}`);
  showReply(`tick ${r.tick}: ${parts.join("; ")}`);
}

function revertEdits() {
  for (const inp of document.querySelectorAll("#side input")) inp.classList.remove("dirty", "bad");
  showGains();
  showReply("");
}

async function command(cmd) {
  const r = await api(`/api/${cmd}`, {});
  if (r.ok) showReply(`tick ${r.tick}: ${cmd}: ${r.from} → ${r.state}${r.note ? ` (${r.note})` : ""}`);
  else showReply(`${cmd} refused: ${r.error}`, true);
}

// ------------------------------------------------------------------ status
function showStatus(st) {
  const el = $("state");
  el.textContent = st.state;
  el.className = `state ${st.state}`;
  const tr = st.last_transition;
  $("cause").textContent = tr ? `${tr.from ?? ""}${tr.from ? " → " : ""}${tr.state}: ${tr.cause} (t = ${fmt(tr.t_s ?? 0, 5)} s)` : "no transition yet";
  const age = st.snapshot_age_s ? `; controller not ticking for ${fmt(st.snapshot_age_s)} s` : "";
  $("clock").textContent = `t = ${st.t_s.toFixed(2)} s, tick ${st.tick}, law ${st.law}${age}`;
  for (let j = 0; j < n; j++) {
    const r = st.rmse_rad ? st.rmse_rad[j] : null, m = st.max_abs_err_rad ? st.max_abs_err_rad[j] : null;
    $(`rmse-${j + 1}`).textContent = r === null || r === undefined ? "–" : fmt(1e3 * r);
    $(`maxe-${j + 1}`).textContent = m === null || m === undefined ? "–" : fmt(1e3 * m);
  }
  const rows = [["gain changes", st.gain_changes]];
  const t = st.timing;
  if (t) {
    const pct = (s) => (s && s.p50 !== undefined ? `${fmt(s.p50)} / ${fmt(s.p99)} / ${fmt(s.max)}` : "–");
    rows.push(["ticks", t.ticks], ["overruns", t.overruns],
              ["lateness p50/p99/max [µs]", pct(t.lateness_us)], ["compute p50/p99/max [µs]", pct(t.compute_us)],
              ["round trip p50/p99/max [µs]", pct(t.rtt_us)], ["stale ticks", t.stale_ticks],
              ["reconnects", t.reconnects]);
  } else {
    rows.push(["timing", "not reported (in-process run)"]);
  }
  const tb = $("timing").tBodies[0];
  tb.replaceChildren(...rows.map(([k, v]) => {
    const r = document.createElement("tr");
    r.insertCell().textContent = k; r.insertCell().textContent = `${v}`;
    return r;
  }));
  if (gainChanges !== null && st.gain_changes > gainChanges) marks.push(st.t_s);
  gainChanges = st.gain_changes;
  showGains();
}

// ------------------------------------------------------------------ trace
function resetTrace() {
  data.t.length = 0;
  for (const a of [data.qref, data.q, data.duty]) for (const s of a) s.length = 0;
  marks.length = 0;
}

function addTrace(tr) {
  if (tr.epoch !== epoch) { resetTrace(); epoch = tr.epoch; }
  next = tr.next;
  const step = tr.rate_hz ? 0.5 / tr.rate_hz : 1e-3;
  for (let i = 0; i < tr.t_s.length; i++) {
    const gap = tr.t_s[i] === null;
    const last = data.t.length ? data.t[data.t.length - 1] : 0;
    data.t.push(gap ? last + step : tr.t_s[i]);
    for (let j = 0; j < n; j++) {
      data.qref[j].push(gap ? null : tr.q_ref_rad[i][j]);
      data.q[j].push(gap ? null : tr.q_rad[i][j]);
      data.duty[j].push(gap ? null : tr.duty[i][j]);
    }
  }
  // keep the widest window the page offers
  const tEnd = data.t.length ? data.t[data.t.length - 1] : 0;
  let cut = 0;
  while (cut < data.t.length && data.t[cut] < tEnd - 40) cut++;
  if (cut) {
    data.t.splice(0, cut);
    for (const a of [data.qref, data.q, data.duty]) for (const s of a) s.splice(0, cut);
  }
  return tr.t_s.length > 0;
}

function redraw() {
  if (!data.t.length) return;
  const tEnd = data.t[data.t.length - 1];
  let i0 = 0;
  while (i0 < data.t.length && data.t[i0] < tEnd - windowS) i0++;
  const t = data.t.slice(i0);
  for (let j = 0; j < n; j++) {
    const qref = data.qref[j].slice(i0), q = data.q[j].slice(i0);
    const e = qref.map((r, i) => (r === null || q[i] === null ? null : 1e3 * (r - q[i])));
    charts[j][0].setData([t, qref, q]);
    charts[j][1].setData([t, e, data.duty[j].slice(i0)]);
  }
}

// ------------------------------------------------------------------ loop
async function poll() {
  try {
    const q = `/api/state?since=${next}` + (epoch === null ? "" : `&epoch=${epoch}`);
    const v = await api(q);
    if (v.ok === false) throw new Error(v.error);
    if (v.status && n === null) build(v.status.gains.kp.length);
    if (v.status && v.status_seq !== statusSeq) { statusSeq = v.status_seq; status = v.status; showStatus(status); }
    if (n !== null && addTrace(v.trace)) redraw();
    const banner = $("banner");
    banner.hidden = !v.error;
    banner.textContent = v.error ? `controller: ${v.error}` : "";
  } catch (e) {
    $("banner").hidden = false;
    $("banner").textContent = `the dash server does not answer (${e.message}); is hil dash still running?`;
  } finally {
    setTimeout(poll, POLL_MS);
  }
}

for (const b of document.querySelectorAll("button[data-cmd]")) b.addEventListener("click", () => command(b.dataset.cmd));
$("btn-apply").addEventListener("click", applyEdits);
$("btn-revert").addEventListener("click", revertEdits);
$("window").addEventListener("change", (e) => { windowS = Number(e.target.value); redraw(); });
document.addEventListener("keydown", (e) => { if (e.key === "Escape") command("estop"); });
window.addEventListener("resize", () => {
  for (const pair of charts) {
    for (const u of pair) {
      u.setSize({ width: Math.max(360, u.root.parentElement.parentElement.clientWidth - 16), height: u.height });
    }
  }
});
poll();
