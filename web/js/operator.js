// Operator console: controls, both eyes, the 3D scene, status and latency.

import { api, adoptUrlToken, getToken, setToken, ApiError } from "./net.js";
import { VideoStream } from "./video.js";
import { TelemetryStream } from "./telemetry.js";
import { Gauge } from "./gauges.js";
import { gaugeReading } from "./safety.js";
import { WarningSound, contactLevel, soundButton, soundControl } from "./sound.js";
import { PaintSync } from "./paint.js";
import { LatencyBudget } from "./budget.js";

const $ = (id) => document.getElementById(id);
const shown = new Map();
/** Set an element's text (or HTML) only when it changed: panels refresh at 2 Hz. */
function put(id, value, html = false) {
  if (shown.get(id) === value) return;
  shown.set(id, value);
  const el = $(id);
  if (html) el.innerHTML = value;
  else el.textContent = value;
}
const fmt = (v, digits = 1, unit = "") => (v === null || v === undefined || !Number.isFinite(v) ? "–" : `${v.toFixed(digits)}${unit}`);

async function loadConfig() {
  for (let delay = 250; ; delay = Math.min(delay * 2, 5000)) {
    try {
      return await api("/api/config");
    } catch (err) {
      await new Promise((r) => setTimeout(r, delay));
    }
  }
}

function toast(message, kind = "ok") {
  const el = $("toast");
  el.textContent = message;
  el.className = `toast ${kind}`;
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => {
    el.textContent = "";
    el.className = "toast";
  }, kind === "error" ? 8000 : 3000);
}

async function act(button, path, body, okMessage) {
  button.disabled = true;
  try {
    const res = await api(path, body);
    if (okMessage) toast(typeof okMessage === "function" ? okMessage(res) : okMessage, "ok");
    return res;
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) $("card-token").classList.remove("hidden");
    toast(err.message, "error");
    return null;
  } finally {
    button.disabled = false;
    refreshState();
  }
}

adoptUrlToken();
const cfg = await loadConfig();
const staleMs = cfg.stale_ms;
const gaugeOpts = { scaleMm: cfg.gauge.scale_mm, riskMm: cfg.gauge.risk_mm, warnMm: cfg.gauge.warn_mm, dangerMm: cfg.gauge.danger_mm };
const gauges = {
  psm2: new Gauge($("gauge-psm2"), { label: "PSM2 · left instrument", ...gaugeOpts }),
  psm1: new Gauge($("gauge-psm1"), { label: "PSM1 · right instrument", ...gaugeOpts }),
};
const sound = new WarningSound({ enabled: false }); // off here by default (the surgeon view's is on): click to hear
soundControl(soundButton(), sound);
// The token card is for a console whose actions need a token and a tab that has none: not for an operator
// who logged in (the session cookie carries the role).
if (cfg.auth_required && !getToken()) {
  api("/api/whoami").then((who) => {
    if (!who || who.role !== "operator") $("card-token").classList.remove("hidden");
  }, () => $("card-token").classList.remove("hidden"));
}
// The 3D scene is loaded from the *other* loopback name (127.0.0.1 <-> localhost): a different site, so
// Chromium's site isolation renders it in its own process and its WebGL work (software-rendered on a
// machine without a GPU) never holds up the overlay video or the gauges on this page. Elsewhere it is
// same-origin. ?scene=off leaves it out; ?scene=same forces same-origin.
function sceneUrl() {
  const mode = new URLSearchParams(location.search).get("scene");
  const other = { "127.0.0.1": "localhost", localhost: "127.0.0.1", "[::1]": "127.0.0.1" }[location.hostname];
  const query = sceneDpr ? `?fixedDpr=${sceneDpr}` : "";
  // A login session cookie belongs to this host name only: with a login the scene must be same-origin.
  if (mode === "same" || !other || cfg.login_required) return `/viser/${query}`;
  return `${location.protocol}//${other}${location.port ? `:${location.port}` : ""}/viser/${query}`;
}
// Without a GPU the browser renders WebGL in software (SwiftShader, llvmpipe). viser then renders each scene
// update for a quarter second at full rate, so a scene that changes every frame costs 1.5 of a 2-core
// machine's cores (measured in headless Chromium: 1.6 cores at 20 updates/s, 0.6 at 1/s) - taken from the
// overlay stream and the gauges, the safety display. So with software WebGL the 3D view starts paused
// ("Show 3D view" loads it, at half the pixel ratio); with a GPU it is live. ?scene=on loads it regardless,
// ?scene=off leaves it out, ?scene_dpr=X sets viser's pixel ratio.
function softwareWebgl() {
  try {
    const gl = document.createElement("canvas").getContext("webgl");
    if (!gl) return true;
    const info = gl.getExtension("WEBGL_debug_renderer_info");
    const renderer = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    gl.getExtension("WEBGL_lose_context")?.loseContext();
    return /swiftshader|llvmpipe|softpipe|software/i.test(String(renderer));
  } catch {
    return true;
  }
}
const sceneMode = new URLSearchParams(location.search).get("scene") ?? "auto";
const software = softwareWebgl();
const sceneDprParam = parseFloat(new URLSearchParams(location.search).get("scene_dpr"));
const sceneDpr = Number.isFinite(sceneDprParam) && sceneDprParam > 0 ? sceneDprParam : software ? 0.5 : null;
let sceneLoaded = false;
function loadScene() {
  put("scene-box", `<iframe id="scene" title="3D scene" src="about:blank"></iframe>`, true);
  $("scene").src = sceneUrl();
  sceneLoaded = true;
}
if (!cfg.viser) put("scene-box", `<div class="hint" style="padding:12px">3D scene not running</div>`, true);
else if (sceneMode === "off") put("scene-box", `<div class="hint" style="padding:12px">3D scene hidden (?scene=off)</div>`, true);
else if (sceneMode === "auto" && software) {
  put("scene-box", `<div class="hint" style="padding:12px" id="scene-paused">3D view paused: this browser renders
    WebGL in software (no GPU), which would take the CPU the overlay and gauges need.
    <button id="scene-show" type="button">Show 3D view</button></div>`, true);
  $("scene-show").addEventListener("click", loadScene);
} else loadScene();

const canvases = { left: $("canvas-left"), right: $("canvas-right") };
// gauges, eye states and panels are updated with the video frames (paint.js); started below
const paint = new PaintSync();
// capture -> glass, leg by leg (budget.js): the server's legs from telemetry, this page's from the left eye
const budget = new LatencyBudget();
const video = new VideoStream("/ws/video?streams=overlay_left,overlay_right", {
  canvasFor: (side) => canvases[side],
  onDraw: (side, header, latency, marks) => {
    if (side === "left") budget.pageFrame(header.seq, { ...marks, captureMs: header.captureMs });
  },
  onFrame: () => paint.videoFrame(),
}).start();
// viser's own client retries a lost connection only while its document has focus (an iframe the operator
// has not clicked into never does), so after a server restart or a dropped connection the 3D view would stay
// frozen: reload it whenever the telemetry socket reconnects (each connection starts with "hello").
let hellos = 0;
let sceneReloads = 0;
function onTelemetry(msg) {
  if (msg.type === "frame") budget.serverFrame(msg.seq, msg.timing_ms);
  if (msg.type !== "hello") return;
  hellos += 1;
  if (hellos > 1 && sceneLoaded) {
    sceneReloads += 1;
    $("scene").src = sceneUrl();
  }
}
const telemetry = new TelemetryStream("/ws/telemetry", { onMessage: onTelemetry }).start();
let serverState = null;

// ---------------------------------------------------------------------------------- safety
// With every video frame, at 20 Hz while the video is idle, and at once (next 50 ms tick) whenever a gauge
// or an eye changes between showing data and NO DATA (paint.js).
const eyes = { left: $("eye-left"), right: $("eye-right") };
const gaugeState = { psm1: null, psm2: null };
function setData(el, text) {
  if (el.dataset.text !== text) el.dataset.text = text;
}
function why(fresh, age) {
  if (fresh) return "";
  if (!video.connected) return "video disconnected";
  return Number.isFinite(age) ? "newest frame is old" : "no frame yet";
}
/** What the gauges and eyes should show now, and `key`: which of them show data (and why not). */
function safetyNow(now = Date.now()) {
  const readings = {};
  const sides = {};
  const key = [];
  for (const k of ["psm1", "psm2"]) {
    const r = gaugeReading(telemetry.frame, telemetry.recvLocal, k, { staleMs, connected: telemetry.connected, nowMs: now });
    readings[k] = r;
    key.push((r.mm === null ? (r.reason || "").split(" (")[0] : "ok") + (r.uncalibrated ? "~uncal" : ""));
  }
  for (const side of ["left", "right"]) {
    const age = video.ageMs(side, now);
    const fresh = video.connected && age <= staleMs;
    sides[side] = { fresh, why: why(fresh, age) };
    key.push(sides[side].why || "ok");
  }
  return { readings, sides, key: key.join("|") };
}
let shownSafety = null;
function safetyTick() {
  const s = safetyNow();
  for (const key of ["psm1", "psm2"]) {
    gauges[key].show(s.readings[key].mm, s.readings[key].reason, s.readings[key].uncalibrated);
    gaugeState[key] = s.readings[key];
    gauges[key].showContact(s.readings[key].mm === null ? null : telemetry.frame && telemetry.frame[key].contact);
    sound.update(key, s.readings[key].mm, contactLevel(telemetry.frame, key, s.readings[key]));
  }
  for (const side of ["left", "right"]) {
    eyes[side].classList.toggle("stale", !s.sides[side].fresh);
    setData(eyes[side].querySelector(".why"), s.sides[side].why);
  }
  shownSafety = s.key;
}
paint.add(safetyTick, 0, () => safetyNow().key !== shownSafety);

// ---------------------------------------------------------------------------------- calibration errors
const esc = (t) => String(t).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
/** "2026-12-15 10:02" (local time) from an ISO-8601 stamp; the text itself if it does not parse. */
function when(iso) {
  const d = new Date(iso);
  if (!iso || Number.isNaN(d.getTime())) return iso || "";
  const p2 = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p2(d.getMonth() + 1)}-${p2(d.getDate())} ${p2(d.getHours())}:${p2(d.getMinutes())}`;
}
/** One error line: value with unit, and when it was measured (or "not measured"). */
function calibrationCell(value, unit, measuredAt) {
  if (value === null || value === undefined || !Number.isFinite(value)) return "not measured";
  const stamp = measuredAt ? `<small>measured ${esc(when(measuredAt))}</small>` : "<small>measured: time unknown</small>";
  return `${value.toFixed(2)} ${unit}${stamp}`;
}
function renderCalibration(cal) {
  if (!cal) {
    put("c-source", "–");
    for (const id of ["c-cam", "c-hh", "c-he"]) put(id, "–");
    return;
  }
  const name = cal.file ? cal.file.split(/[\\/]/).pop() : "";
  put("c-source", `${esc(cal.source || (cal.file ? "file" : "–"))}${cal.file ? `<small title="${esc(cal.file)}">${esc(name)}</small>` : ""}`, true);
  const e = cal.errors || {};
  const m = cal.measured_at || {};
  put("c-cam", calibrationCell(e.e_cam_px, "px", m.camera), true);
  // A part the pipeline runs without (identity in use) says so: its distances are labelled UNCALIBRATED.
  const missing = new Set(cal.missing || []);
  const absent = '<span class="uncal-part">MISSING</span><small>identity in use: distances UNCALIBRATED</small>';
  put("c-hh", missing.has("hand_hand") ? absent : calibrationCell(e.e_hand_hand_mm, "mm", m.hand_hand), true);
  put("c-he", missing.has("hand_eye") ? absent : calibrationCell(e.e_hand_eye_px, "px", m.hand_eye), true);
  $("card-calibration").classList.toggle("uncalibrated", missing.size > 0);
}

// ---------------------------------------------------------------------------------- panels (2 Hz)
// Numbers for reading, not for safety (the gauges and the eyes' NO DATA follow every frame). At 4 Hz their
// updates cost the browser ~2.5 ms of CPU per video frame in software compositing (measured on the 2-core
// target, the operator page at 28 fps: 18.5 ms with the panels, 16.1 without), CPU the console on the same
// laptop needs; 2 Hz halves that.
const STAGE_ORDER = ["preprocess", "disparity", "segmentation", "reconstruction", "registration", "distance", "rendering", "total"];
function renderPanels() {
  const conn = $("conn");
  const ok = video.connected && telemetry.connected;
  conn.className = `pill ${ok ? "ok" : telemetry.connected || video.connected ? "warn" : ""}`;
  put("conn-text", ok ? "connected" : "reconnecting…");
  const eng = telemetry.engine;
  put("m-source", eng ? eng.source || "–" : "–");
  put("m-state", eng ? eng.state : "–");
  put("m-pfps", eng ? fmt(eng.fps, 1) : "–");
  put("m-fps", fmt(video.fps(), 1));
  const lat = video.latency.summary();
  put("m-p95", fmt(lat.p95, 0, " ms"));
  put("l-last", fmt(lat.last, 0, " ms"));
  put("l-p50", fmt(lat.p50, 0, " ms"));
  put("l-p95", fmt(lat.p95, 0, " ms"));
  put("l-max", fmt(lat.max, 0, " ms"));
  put("l-n", String(lat.n));
  put("btn-pause", eng && eng.state === "paused" ? "Resume" : "Pause");

  const s = telemetry.session;
  put("m-session", s ? `#${s.id} ${s.subject_id} · ${s.modality.toUpperCase()} · round ${s.round}` : "none");
  $("session-info").textContent = s
    ? `Session #${s.id} running since ${new Date(s.started_ms).toLocaleTimeString()} (${{ control: "Control: surgeon sees the plain image", ar: "AR", haptic: "Haptic: plain image, force on the MTMs", ar_haptic: "AR+Haptic: overlay and force" }[s.modality] || s.modality}).`
    : "No session running.";
  // The study log's own failures (rows refused and quarantined, the database unreachable): never silent.
  const sink = serverState && serverState.session;
  if (sink && sink.sink_errors > 0) {
    const h = sink.sink_health || {};
    $("session-info").textContent += ` Study log: ${sink.sink_errors} error${sink.sink_errors > 1 ? "s" : ""}` +
      `${h.quarantined ? ` (${h.quarantined} rows quarantined)` : ""}${h.retrying ? ", database unreachable, retrying" : ""}` +
      `${sink.last_sink_error ? `: ${sink.last_sink_error}` : ""}.`;
    $("session-info").classList.add("bad");
  } else {
    $("session-info").classList.remove("bad");
  }
  $("btn-start").disabled = !!s;
  $("btn-stop").disabled = !s;

  // The force output (docs/haptics.md): off, not connected, or each master's force and why.
  const hp = serverState && serverState.haptics;
  put("s-haptics", !hp ? "off" : (hp.connected ? "" : "NOT CONNECTED · ") +
    hp.last.map((l, i) => `PSM${i + 1} ${l.force_n.toFixed(2)} N (${l.reason})`).join(" · "));
  const f = telemetry.frame;
  const age = f ? Math.max(0, f.send_ms - f.capture_ms) + (Date.now() - telemetry.recvLocal) : null;
  put("s-age", age === null ? "–" : `${Math.round(age)} ms${age > staleMs ? " (STALE)" : ""}`);
  put("s-seq", f ? `#${f.seq} (source ${f.source_seq})` : "–");
  const names = f ? (f.status.length ? f.status : ["OK"]) : ["NO DATA"];
  put("flags", names.map((n) => `<span class="flag ${n === "OK" ? "ok" : "bad"}">${n}</span>`).join(""), true);
  if (f) {
    put("s-reg", f.registration.mode);
    put("s-fit", fmt(f.registration.fitness, 3));
    put("s-rmse", fmt(f.registration.rmse_mm, 2, " mm"));
    put("s-points", String(f.vessel_points));
    const pa = f.perception ? f.perception.age_ms : null;  // the registration's age (serve presents every frame)
    put("b-age", pa === null || pa === undefined ? "none yet" :
      `${Math.round(pa)} ms${f.status.includes("REGISTRATION_STALE") ? " (STALE: NO DATA)" : ""}`);
    const rows = STAGE_ORDER.filter((k) => k in f.stage_ms).map((k) => {
      const ms = f.stage_ms[k] ?? 0;
      const total = f.stage_ms.total || 1;
      const w = k === "total" ? 100 : Math.min(100, (100 * ms) / total);
      return `<tr><td>${k}</td><td><div class="bar" style="width:${w.toFixed(0)}%"></div></td><td class="ms">${fmt(ms, 1)}</td></tr>`;
    });
    put("stages", rows.join(""), true);
  }
  const b = budget.summary();
  put("budget", ["<tr><th>leg</th><th>budget</th><th>p50</th><th>p95</th></tr>", ...Object.entries(b).map(([k, v]) =>
    `<tr class="${k === "total" ? "total" : ""}${v.p95 !== null && v.p95 > v.budget ? " over" : ""}"><td>${k}</td>` +
    `<td class="ms">${v.budget}</td><td class="ms">${fmt(v.p50, 1)}</td><td class="ms">${fmt(v.p95, 1)}</td></tr>`)].join(""), true);
  if (eng) {
    put("b-perception", Number.isFinite(eng.perception_fps) ? `${eng.perception_fps.toFixed(1)} /s` : "every frame");
    put("s-dropped", String(eng.dropped));
    put("s-errors", String(eng.errors));
    put("s-lasterr", eng.last_error || "–");
    const ss = eng.source_state;
    put("s-source", ss ? `${ss.state}${ss.reason ? `: ${ss.reason}` : ""}` : "–");
    $("s-source").className = ss && ss.state !== "running" ? "bad" : "";
  }
  renderCalibration(serverState && "calibration" in serverState ? serverState.calibration : telemetry.calibration);
  if (serverState) {
    const c = serverState.clients;
    put("s-clients", `${c.video} video · ${c.telemetry} telemetry · ${c.viser} 3D`);
  }
  for (const side of ["left", "right"]) {
    const st = video.sides[side];
    setData(eyes[side].querySelector(".seq"), st ? `#${st.lastSeq}` : "");
  }
}
paint.add(renderPanels, 500).start();

async function refreshState() {
  try {
    serverState = await api("/api/state");
  } catch (err) {
    serverState = null;
  }
}
setInterval(refreshState, 2000);
refreshState();

// ---------------------------------------------------------------------------------- controls
$("btn-start").addEventListener("click", () => {
  const subject = $("subject").value.trim();
  const round = Number($("round").value);
  if (!subject) return toast("enter a subject ID first", "error");
  act($("btn-start"), "/api/session/start", { subject_id: subject, modality: $("modality").value, round: Number.isInteger(round) ? round : $("round").value }, (r) => `session #${r.session.id} started`);
});
$("btn-stop").addEventListener("click", () =>
  act($("btn-stop"), "/api/session/stop", {}, (r) => `session #${r.session.id} stopped (${r.frames_recorded} frames recorded)`),
);
$("btn-pause").addEventListener("click", () => {
  const paused = telemetry.engine && telemetry.engine.state === "paused";
  act($("btn-pause"), paused ? "/api/resume" : "/api/pause", {}, paused ? "resumed" : "paused");
});
$("btn-reregister").addEventListener("click", () => act($("btn-reregister"), "/api/reregister", {}, "global re-registration requested"));
$("btn-source").addEventListener("click", () => {
  const kind = $("source-kind").value;
  const arg = $("source-arg").value.trim();
  const spec = kind === "sim" ? "sim" : `${kind}:${arg}`;
  toast(`opening ${spec}…`, "ok");
  act($("btn-source"), "/api/source", { spec }, (r) => `source: ${r.source}`);
});
$("btn-token").addEventListener("click", () => {
  setToken($("token").value.trim());
  $("token").value = "";
  $("card-token").classList.add("hidden");
  toast("token stored for this tab", "ok");
});

// ---------------------------------------------------------------------------------- for tests
window.safearStats = {
  page: "operator",
  get sound() {
    return sound.state();
  },
  get fps() {
    return video.fps();
  },
  get latency() {
    return video.latency.summary();
  },
  get video() {
    return video.stats();
  },
  get telemetry() {
    return telemetry.stats();
  },
  get gauges() {
    return { psm1: gaugeState.psm1, psm2: gaugeState.psm2 };
  },
  get stale() {
    return { left: eyes.left.classList.contains("stale"), right: eyes.right.classList.contains("stale") };
  },
  /** How often the page's updates ran with a video frame, on the idle timer, or at once (paint.js). */
  get paintRuns() {
    return { ...paint.runs };
  },
  get sceneReloads() {
    return sceneReloads;
  },
  /** "live" (iframe loaded), "paused" (software WebGL, waiting for "Show 3D view"), "off" or "absent". */
  get scene() {
    if (sceneLoaded) return "live";
    if (!cfg.viser) return "absent";
    return sceneMode === "off" ? "off" : "paused";
  },
  get softwareWebgl() {
    return software;
  },
  /** The latency budget, leg by leg: {leg: {budget, p50, p95, n}} (budget.js). */
  get budget() {
    return budget.summary();
  },
  reset() {
    video.resetStats();
    budget.reset();
  },
  snapshot() {
    return JSON.parse(JSON.stringify({ fps: this.fps, latency: this.latency, video: this.video, telemetry: this.telemetry, gauges: this.gauges, stale: this.stale }));
  },
};
