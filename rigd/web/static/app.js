// The daemon's page: live status over server-sent events (/api/events), commands as POSTs to
// /api/CMD with the control socket's fields, the dry run of a schedule (/api/plan) before it
// starts, and the history (/api/runs). Everything is text through textContent: run names and
// replies are never parsed as HTML. Nothing is fetched from anywhere but this daemon.
"use strict";

const $ = (id) => document.getElementById(id);
const RPM = 60 / (2 * Math.PI);
const TRACE_S = 60;
const STALE_S = 1.0;                 // no snapshot for this long: everything shown is stale
let urgentWaitS = 20;                // how long a STOP waits for the daemon (/api/info: rigd stop's own wait)
let stateStaleS = 0.25;              // armed, the loop's view older than this: not confirmed (/api/info: rigd status's)

// what tests and people can read back: how many snapshots came, and when (the page's clock)
// stamps: [page_s, seq, daemon wall_s] of the last 200
window.rigd = { events: 0, stamps: [], last: null, plan: null };

let trace = [];                      // [wall_s, speed, setpoint, duty]
let lastJob = null;
let lastEventAt = 0;
let plan = null;                     // the last dry run the daemon answered
let drawPending = false;

function fmt(v, digits = 3) { return typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "–"; }
function speed(v) { return typeof v === "number" ? `${v.toFixed(3)} rad/s (${(v * RPM).toFixed(1)} rpm)` : "–"; }
function hms(s) {
  if (typeof s !== "number") return "?";
  s = Math.max(s, 0);
  return s < 120 ? `${s.toFixed(1)} s` : `${Math.floor(s / 60)} min ${(s % 60).toFixed(0).padStart(2, "0")} s`;
}
function set(id, text, stale = false, alarm = false) {
  const el = $(id);
  el.textContent = text;
  el.classList.toggle("stale", stale);
  el.classList.toggle("alarm", alarm);
}

async function call(path, body, timeoutS) {
  const res = await fetch(path, {
    method: "POST", headers: { "Content-Type": "application/json" }, credentials: "same-origin",
    body: JSON.stringify(body ?? {}), signal: timeoutS ? AbortSignal.timeout(1000 * timeoutS) : undefined,
  });
  try { return await res.json(); } catch (e) { return { ok: false, error: `HTTP ${res.status}` }; }
}
function replyText(r) { return r.text || r.error || (r.ok ? "ok" : "refused"); }

// ------------------------------------------------------------------ live view
function show(st, wall) {
  const link = st.link || {};
  const connected = !!st.connected;
  const faults = (st.faults || []).join(", ") || "none";
  set("rig-state", `${st.rig_state || "unknown"}${st.armed ? ", armed" : ", disarmed"}; faults: ${faults}`, !connected);
  if (st.estop) set("safety", "E-STOP LATCHED: clear e-stop, then arm", false, true);
  else if (st.tripped) set("safety", `TRIPPED: ${st.tripped}; nothing moves until arm`, false, true);
  else set("safety", (st.armed ? "armed" : "disarmed (the next job arms it)") + ", no trip");
  const age = st.state_age_s;          // as `rigd status` says it (rigd/service/status_text.py)
  if (st.armed && typeof age === "number" && age > stateStaleS)
    set("safety", `armed as of ${age.toFixed(1)} s ago, NOT confirmed since: the control loop has not read the rig `
        + "for that long (the daemon was held up); the rig's own watchdog may have stopped the motor", false, true);
  set("speed", `${speed(st.speed_rad_s)} estimated, ${speed(st.measured_rad_s)} measured`, !!st.speed_is_stale || !connected);
  set("setpoint", speed(st.setpoint_rad_s), !connected);
  set("duty", typeof st.duty === "number" ? `${st.duty.toFixed(3)} (${(100 * st.duty).toFixed(1)} %)` : "–", !connected);
  const hz = typeof link.telemetry_hz === "number" ? `, telemetry ${link.telemetry_hz.toFixed(0)} Hz` : "";
  set("link", `${connected ? "connected" : "NOT connected (it reconnects by itself)"}${hz}; ${link.frames ?? "–"} frames, `
      + `${link.bad_crc ?? 0} bad CRC, ${link.seq_gaps ?? 0} gaps, ${st.link_losses ?? 0} losses`, false, !connected);
  const twin = st.twin;
  if (!twin) set("twin", "none (this daemon runs no twin)");
  else if (twin.error) set("twin", `error: ${twin.error}`, false, true);
  else set("twin", `${twin.preset}: lag ${typeof twin.lag_s === "number" ? (1000 * twin.lag_s).toFixed(1) + " ms" : "–"}, `
           + `tip radius ${fmt(twin.tip_radius_m)} m, verticality ${fmt(twin.verticality_m)} m`, twin.lag_s == null);
  $("resume-pause").disabled = !st.paused;
  showJob(st);
  trace.push([wall, st.speed_rad_s, st.setpoint_rad_s, st.duty, !!st.speed_is_stale]);
  while (trace.length && trace[0][0] < wall - TRACE_S) trace.shift();
  if (!drawPending) { drawPending = true; requestAnimationFrame(draw); }
  if (lastJob && !st.job) loadHistory();          // a job ended: it is in the history now
  lastJob = st.job;
}

function showJob(st) {
  const p = st.progress;
  if (!st.job) {
    $("job").textContent = st.holding || (st.queued ? `none, ${st.queued} queued` : "none");
    $("progress").value = 0;
    $("time-left").textContent = "";
    for (const id of ["job", "progress", "time-left"]) $(id).classList.remove("stale");
    return;
  }
  let text = `${st.job} running`;
  if (p) text = `${p.job}: segment ${p.segment} (${p.kind}), ${p.index + 1} of ${p.of}`;
  if (st.paused) text += ` — PAUSED (${st.paused}): Resume goes on`;
  $("job").textContent = text;
  for (const id of ["job", "progress", "time-left"]) $(id).classList.remove("stale");
  if (!p) return;
  const left = Array.isArray(p.remaining_s) ? p.remaining_s : [p.remaining_s, p.remaining_s];
  const total = p.elapsed_s + left[1];
  $("progress").value = total > 0 ? p.elapsed_s / total : 0;
  $("progress").dataset.elapsed = p.elapsed_s;
  $("time-left").textContent = `elapsed ${hms(p.elapsed_s)}, left ${Math.abs(left[1] - left[0]) < 0.05 ? hms(left[0])
    : `${hms(left[0])} to ${hms(left[1])}`}`;
}

function draw() {
  drawPending = false;
  const c = $("trace"), g = c.getContext("2d");
  const w = c.width, h = c.height, pad = 34;
  g.clearRect(0, 0, w, h);
  if (!trace.length) return;
  const t1 = trace[trace.length - 1][0], t0 = t1 - TRACE_S;
  let top = 1;
  for (const r of trace) top = Math.max(top, r[1] || 0, r[2] || 0);
  top = Math.ceil(top * 1.1);
  const x = (t) => pad + (w - 2 * pad) * (t - t0) / TRACE_S;
  const y = (v, max) => h - pad / 2 - (h - pad) * Math.min(Math.max(v / max, 0), 1);
  g.strokeStyle = "#ccc"; g.fillStyle = "#555"; g.font = "11px sans-serif"; g.lineWidth = 1;
  for (let k = 0; k <= 4; k++) {
    const v = top * k / 4, yy = y(v, top);
    g.beginPath(); g.moveTo(pad, yy); g.lineTo(w - pad, yy); g.stroke();
    g.fillText(v.toFixed(0), 4, yy + 4);
    g.fillText((k / 4).toFixed(2), w - pad + 4, yy + 4);
  }
  g.fillText("rad/s", 4, 10); g.fillText("−60 s", pad, h - 2); g.fillText("now", w - pad - 20, h - 2);
  const line = (i, max, colour) => {
    g.strokeStyle = colour; g.lineWidth = 2; g.beginPath();
    let on = false;
    for (const r of trace) {
      if (typeof r[i] !== "number") { on = false; continue; }
      on ? g.lineTo(x(r[0]), y(r[i], max)) : g.moveTo(x(r[0]), y(r[i], max));
      on = true;
    }
    g.stroke();
  };
  line(3, 1, "#2e7d32");
  line(2, top, "#e65100");
  line(1, top, "#1f5fbf");
}

function onSnapshot(data) {
  const ev = JSON.parse(data);
  const now = performance.now() / 1000;
  window.rigd.events += 1;
  window.rigd.stamps.push([now, ev.seq, ev.wall_s]);
  if (window.rigd.stamps.length > 200) window.rigd.stamps.shift();
  window.rigd.last = ev.status;
  lastEventAt = now;
  $("conn").textContent = "live";
  $("conn").className = "pill ok";
  show(ev.status, ev.wall_s);
}
function onStreamError() { $("conn").textContent = "reconnecting…"; $("conn").className = "pill bad"; }

function listen() {
  // one stream shared by the browser's tabs (feed-worker.js says why); a tab of its own without SharedWorker
  if (typeof SharedWorker === "function") {
    const worker = new SharedWorker("/static/feed-worker.js", { name: "rigd live status" });
    worker.port.onmessage = (m) => (m.data.error ? onStreamError() : onSnapshot(m.data.data));
    addEventListener("pagehide", () => worker.port.postMessage("bye"), { once: true });
    worker.port.start();
    return;
  }
  const source = new EventSource("/api/events");
  source.onmessage = (m) => onSnapshot(m.data);
  source.onerror = () => {
    onStreamError();
    if (source.readyState === EventSource.CLOSED) setTimeout(listen, 2000);   // refused: try again
  };
}

function watchStale() {                 // no snapshot for a while: nothing shown is current
  const quiet = performance.now() / 1000 - lastEventAt;
  const stale = lastEventAt > 0 && quiet > STALE_S;
  $("stale-all").hidden = !stale;
  $("stale-all").textContent = stale ? `no update from the daemon for ${quiet.toFixed(0)} s: all values stale` : "";
  for (const id of ["rig-state", "safety", "speed", "setpoint", "duty", "link", "twin", "job", "progress", "time-left"]) {
    if (stale) $(id).classList.add("stale");
  }
  if (stale) { $("conn").textContent = "no updates"; $("conn").className = "pill bad"; }
}

// ------------------------------------------------------------------ commands
async function stopCommand(cmd) {
  const out = $("stop-reply"), what = cmd === "estop" ? "e-stop" : "stop";
  out.textContent = `${what} sent…`;
  out.className = "";
  let r;
  // as `rigd stop` waits: the daemon answers a stop within its own bound, so no answer by
  // then is a frozen or dead daemon, and the motor's state is unknown
  try { r = await call(`/api/${cmd}`, {}, urgentWaitS); }
  catch (e) {
    const why = e.name === "TimeoutError" ? `did not answer in ${urgentWaitS} s (is it frozen?)`
      : "did not answer (is it running?)";
    r = { ok: false, text: `${what} NOT confirmed: the daemon ${why}; cut power` };
  }
  let text = replyText(r);
  if (!r.ok && !text.includes("NOT confirmed")) text = `${what} NOT confirmed: ${text}; cut power`;   // refused (a new token?)
  out.textContent = text;
  out.className = r.ok && r.confirmed !== false ? "ok" : "bad";
}

async function simpleCommand(cmd) {
  const r = await call(`/api/${cmd}`);
  $("command-reply").textContent = `${cmd.replace("_", "-")}: ${replyText(r)}`;
}

// ------------------------------------------------------------------ schedules
function planRow(r) {
  const d = r.duration_s;
  const dur = Array.isArray(d) ? `${d[0]}..${d[1]}` : String(d);
  const notes = [];
  if (r.text) notes.push(JSON.stringify(r.text));
  if (r.stop) notes.push("motor stopped");
  if (r.abort) notes.push(`abort ${JSON.stringify(r.abort)}`);
  const tr = document.createElement("tr");
  for (const v of [r.index + 1, r.segment, r.kind, r.start_s.toFixed(2), r.from_rad_s.toFixed(3), r.to_rad_s.toFixed(3),
                   dur, notes.join("; ")]) {
    const td = document.createElement("td");
    td.textContent = v;
    tr.appendChild(td);
  }
  return tr;
}

async function dryRun(body) {
  $("plan-error").textContent = "";
  $("plan-box").hidden = true;
  $("start").disabled = true;
  plan = null;
  const r = await call("/api/plan", body);
  window.rigd.plan = r;
  if (!r.ok) { $("plan-error").textContent = r.error; return; }
  plan = r;
  const p = r.plan;
  const count = p.segment_count ?? p.segments.length;
  $("plan-title").textContent = `Dry run of ${r.name}: “${p.name}”, ${count} segments, end = ${p.end}`;
  const body_ = $("plan").querySelector("tbody");
  const rows = p.segments.map(planRow);
  const left = (p.rows_left_out || {}).segments;
  if (left) {                          // a long schedule: its first and last rows (the daemon's reply)
    const gap = document.createElement("tr");
    const td = document.createElement("td");
    td.colSpan = 99;
    td.textContent = `… ${left} segments not shown …`;
    gap.append(td);
    rows.splice(p.segments.length / 2, 0, gap);
  }
  body_.replaceChildren(...rows);
  const t = p.total_s;
  $("plan-total").textContent = `total ${Array.isArray(t) ? `${hms(t[0])} to ${hms(t[1])}` : hms(t)}`
    + (p.pauses ? `, plus ${p.pauses} operator pause(s)` : "");
  $("plan-box").hidden = false;
  $("start").disabled = false;
  const resume = $("resume-run");
  resume.hidden = !r.resume;
  if (r.resume) resume.textContent = `Resume ${r.resume.words}`;
  $("resume-note").textContent = r.resume ? "" : (r.resume_refused || "");
}

async function startRun(fromSegment) {
  if (!plan) return;
  const st = window.rigd.last;
  if (st && (st.job || st.queued)) {              // one run at a time: never queued behind another
    $("run-reply").textContent = `${plan.plan.name}: not started: a ${st.job || "queued"} job is running; STOP it, or wait for its end`;
    return;
  }
  const body = { sha256: plan.sha256 };   // the text the daemon checked, kept there
  if (fromSegment) body.from_segment = fromSegment;
  $("run-reply").textContent = `${plan.plan.name}: starting${fromSegment ? ` from segment ${fromSegment}` : ""}…`;
  $("start").disabled = true;
  $("resume-run").hidden = true;
  let r;
  // answered once the job starts (its end shows in the status and the history)
  try { r = await call("/api/run", body, 30); } catch (e) { r = { ok: false, error: "the daemon did not answer" }; }
  $("run-reply").textContent = `${plan.plan.name}: ${replyText(r)}`;
  $("start").disabled = false;
  loadHistory();
}

async function readFile(input) {
  const file = input.files[0];
  if (!file) return;
  $("example").value = "";
  await dryRun({ schedule: await file.text(), name: file.name });
}

// ------------------------------------------------------------------ history
function cell(tr, ...nodes) {
  const td = document.createElement("td");
  for (const n of nodes) td.append(n);
  tr.appendChild(td);
  return td;
}
function link(href, text, download) {
  const a = document.createElement("a");
  a.href = href; a.textContent = text;
  if (download) a.download = "";
  else a.target = "_blank";
  return a;
}
function jobLine(run, j) {
  const div = document.createElement("div");
  div.className = "job";
  const name = j.schedule ? `“${j.schedule.name}”` : j.job;
  div.textContent = `#${j.job_no ?? "?"} ${name}: ${j.status}${j.ended ? ` (${j.ended})` : ""}, `
    + `${j.segments_finished ?? 0} segment${j.segments_finished === 1 ? "" : "s"} finished`;
  if (j.cut_segment) {
    div.append(`; cut segment ${j.cut_segment.segment}`);
    if (j.schedule && j.schedule.known) {
      const b = document.createElement("button");
      b.className = "small resume";
      b.textContent = "resume…";
      b.onclick = () => dryRun({ sha256: j.schedule.sha256, run: run.folder });
      div.append(" ", b);
    }
  }
  return div;
}

async function loadHistory() {
  let r;
  try { r = await (await fetch("/api/runs", { credentials: "same-origin" })).json(); } catch (e) { return; }
  if (!r.ok) return;
  $("runs-dir").textContent = r.runs_dir ? `run folders under ${r.runs_dir}` : "this daemon records no runs";
  const rows = r.runs.map((run) => {
    const tr = document.createElement("tr");
    tr.dataset.folder = run.folder;
    cell(tr, `${run.folder}${run.name ? ` (${run.name})` : ""}`);
    cell(tr, run.start || "–");
    cell(tr, run.status || "–");
    cell(tr, typeof run.duration_s === "number" ? hms(run.duration_s) : "–");
    const jobs = cell(tr);
    for (const j of run.jobs) jobs.appendChild(jobLine(run, j));
    if (!run.jobs.length && run.schedule) {
      jobs.textContent = `“${run.schedule.name}”${run.cut_segment ? `, cut segment ${run.cut_segment.segment}` : ""}`;
      if (run.cut_segment && run.schedule.known) {
        const b = document.createElement("button");
        b.className = "small resume"; b.textContent = "resume…";
        b.onclick = () => dryRun({ sha256: run.schedule.sha256, run: run.folder });
        jobs.append(" ", b);
      }
    }
    const files = cell(tr, link(run.report, "report"));
    for (const f of run.recordings) files.append(" · ", link(f.url, `${f.name} (${(f.bytes / 1e6).toFixed(1)} MB)`, true));
    return tr;
  });
  $("history").querySelector("tbody").replaceChildren(...rows);
}

// ------------------------------------------------------------------ start
async function start() {
  $("stop").onclick = () => stopCommand("stop");
  $("estop").onclick = () => stopCommand("estop");
  $("arm").onclick = () => simpleCommand("arm");
  $("clear-estop").onclick = () => simpleCommand("clear_estop");
  $("resume-pause").onclick = () => simpleCommand("resume");
  $("start").onclick = () => startRun(null);
  $("resume-run").onclick = () => plan && plan.resume && startRun(plan.resume.segment);
  $("refresh-history").onclick = loadHistory;
  $("schedule-file").onchange = (e) => readFile(e.target);
  $("example").onchange = (e) => e.target.value && dryRun({ example: e.target.value });
  const info = await (await fetch("/api/info", { credentials: "same-origin" })).json();
  if (!(info.examples || []).length) {           // examples/ is a checkout's: a wheel install has none
    const o = document.createElement("option");
    o.disabled = true; o.textContent = "(no examples in this install: upload a file)";
    $("example").appendChild(o);
  }
  for (const name of info.examples || []) {
    const o = document.createElement("option");
    o.value = name; o.textContent = name;
    $("example").appendChild(o);
  }
  if (!info.viewer) $("viewer").hidden = true;
  if (typeof info.urgent_wait_s === "number") urgentWaitS = info.urgent_wait_s;
  if (typeof info.state_stale_s === "number") stateStaleS = info.state_stale_s;
  listen();
  // back from the back-forward cache: its port was let go at pagehide, so connect again
  addEventListener("pageshow", (e) => { if (e.persisted) listen(); });
  loadHistory();
  setInterval(watchStale, 250);
  setInterval(loadHistory, 15000);
}
start();
