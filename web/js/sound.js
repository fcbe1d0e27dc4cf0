// Parking-sensor warning tones (Web Audio), one voice per instrument: PSM2 (left instrument) panned hard left,
// PSM1 (right instrument) hard right. The closer the instrument, the faster the beeps and the higher the pitch;
// a contact warning (under danger_mm, or the pipeline's time-to-contact rule) is a continuous tone.
//
// Safety rules (docs/contact.md):
// - NO DATA (distance unknown, stale, disconnected) is SILENT and says so: silence must not be read as "far".
//   The page shows "NO DATA" beside the sound control whenever a voice is silent for that reason.
// - Browsers start audio only after a user gesture. Until the AudioContext runs, the control says
//   "sound off - click to enable"; it never claims to play while the context is suspended.
//
// Graph: OscillatorNode (per voice, always running) -> GainNode (the beep gate) -> StereoPannerNode ->
// master GainNode (mute) -> destination. Beeps are scheduled on the audio clock a little ahead (LOOKAHEAD_S).

/** Beep mapping defaults, mm and ms (the gauge's thresholds: risk area 30 mm, danger 5 mm). */
export const SOUND_DEFAULTS = {
  startMm: 30, // silent beyond this (the risk area)
  dangerMm: 5, // continuous tone under this
  slowMs: 1000, // beep period at startMm
  fastMs: 120, // beep period at dangerMm
  lowHz: 440,
  highHz: 1320,
  beepMs: 60,
};

/**
 * What one voice should play for a reading: {mode: "silent"|"beep"|"continuous", periodMs, freqHz, why}.
 * `mm`: the gauge's distance (null = NO DATA); `level`: the contact state ("warning" | "clear" | "no_data").
 * Period falls linearly from slowMs at startMm to fastMs at dangerMm; pitch rises from lowHz to highHz.
 */
export function beepPlan(mm, level = "clear", opts = {}) {
  const o = { ...SOUND_DEFAULTS, ...opts };
  if (level === "control") return { mode: "silent", periodMs: null, freqHz: null, why: "control" };
  if (mm === null || mm === undefined || !Number.isFinite(mm) || level === "no_data") {
    return { mode: "silent", periodMs: null, freqHz: null, why: "no data" };
  }
  if (mm < o.dangerMm) return { mode: "continuous", periodMs: 0, freqHz: o.highHz, why: "danger" };
  const frac = Math.max(0, Math.min(1, (mm - o.dangerMm) / (o.startMm - o.dangerMm))); // 0 near .. 1 far
  const freqHz = o.highHz - frac * (o.highHz - o.lowHz);
  if (level === "warning") {
    // time-to-contact warning above danger_mm: the fastest beep rate, so it is heard as urgent at once
    return { mode: "beep", periodMs: o.fastMs, freqHz: o.highHz, why: "warning" };
  }
  if (mm >= o.startMm) return { mode: "silent", periodMs: null, freqHz: null, why: "far" };
  return { mode: "beep", periodMs: o.fastMs + frac * (o.slowMs - o.fastMs), freqHz, why: "near" };
}

const LOOKAHEAD_S = 0.1;
const VOLUME = 0.25;

export class WarningSound {
  /**
   * @param {{enabled?: boolean, contextFactory?: () => AudioContext, opts?: object}} options
   * `enabled`: the operator's wish (on by default in the surgeon view); sound still needs a gesture to start.
   */
  constructor({ enabled = true, contextFactory = null, opts = {} } = {}) {
    this.enabled = enabled;
    this.opts = { ...SOUND_DEFAULTS, ...opts };
    this.contextFactory = contextFactory || (() => new (window.AudioContext || window.webkitAudioContext)());
    this.ctx = null;
    this.voices = {};
    this.plans = { psm1: beepPlan(null), psm2: beepPlan(null) };
    this.timer = null;
    this.listeners = [];
  }

  /** Build the graph (once) and try to start it; call from a user gesture to be sure it runs. */
  async start() {
    if (!this.ctx) {
      try {
        this.ctx = this.contextFactory();
      } catch (err) {
        this.error = String(err);
        this.changed();
        return false;
      }
      const ctx = this.ctx;
      this.master = ctx.createGain();
      this.master.gain.value = this.enabled ? 1 : 0;
      this.master.connect(ctx.destination);
      for (const [key, pan] of [["psm2", -1], ["psm1", 1]]) {
        const osc = ctx.createOscillator();
        osc.type = "sine";
        osc.frequency.value = this.opts.lowHz;
        const gate = ctx.createGain();
        gate.gain.value = 0;
        const panner = ctx.createStereoPanner();
        panner.pan.value = pan;
        osc.connect(gate).connect(panner).connect(this.master);
        osc.start();
        this.voices[key] = { osc, gate, panner, nextAt: 0, shown: null };
      }
      ctx.onstatechange = () => this.changed();
      this.timer = setInterval(() => this.tick(), 25);
    }
    try {
      await this.ctx.resume();
    } catch (err) {
      /* still suspended: the control keeps saying so */
    }
    this.changed();
    return this.running;
  }

  /** True only while the context runs and the sound is not muted: what the control may call "on". */
  get running() {
    return !!this.ctx && this.ctx.state === "running" && this.enabled;
  }

  setEnabled(on) {
    this.enabled = !!on;
    if (this.master) this.master.gain.value = this.enabled ? 1 : 0;
    if (this.enabled && this.ctx && this.ctx.state !== "running") this.ctx.resume().catch(() => {});
    this.changed();
  }

  /** A reading for one instrument: the gauge's mm (null: NO DATA) and the contact level. */
  update(key, mm, level) {
    const plan = beepPlan(mm, level, this.opts);
    const old = this.plans[key];
    this.plans[key] = plan;
    if (!old || old.mode !== plan.mode || old.why !== plan.why) this.changed();
    if (this.ctx) this.apply(key);
  }

  apply(key) {
    const v = this.voices[key];
    const plan = this.plans[key];
    if (!v) return;
    const now = this.ctx.currentTime;
    if (plan.freqHz !== null) v.osc.frequency.setTargetAtTime(plan.freqHz, now, 0.01);
    if (plan.mode === v.shown && plan.mode !== "beep") return;
    if (plan.mode !== v.shown) {
      v.gate.gain.cancelScheduledValues(now);
      v.gate.gain.setValueAtTime(plan.mode === "continuous" ? VOLUME : 0, now);
      v.nextAt = now;
      v.shown = plan.mode;
    }
  }

  /** Schedules the beeps due within the look-ahead window (every 25 ms). */
  tick() {
    if (!this.ctx || this.ctx.state !== "running") return;
    const now = this.ctx.currentTime;
    for (const [key, v] of Object.entries(this.voices)) {
      const plan = this.plans[key];
      if (plan.mode !== "beep") continue;
      if (v.nextAt < now) v.nextAt = now;
      while (v.nextAt < now + LOOKAHEAD_S) {
        v.gate.gain.setValueAtTime(VOLUME, v.nextAt);
        v.gate.gain.setValueAtTime(0, v.nextAt + this.opts.beepMs / 1000);
        v.nextAt += plan.periodMs / 1000;
      }
    }
  }

  /** What the control shows: {text, kind: "off"|"blocked"|"on"|"muted", noData: [keys]}. */
  label() {
    const noData = Object.entries(this.plans).filter(([, p]) => p.why === "no data").map(([k]) => k);
    if (!this.enabled) return { text: "sound muted (click or m to unmute)", kind: "muted", noData };
    if (Object.values(this.plans).every((p) => p.why === "control")) {
      return { text: "sound silent (control modality)", kind: this.running ? "on" : "blocked", noData };
    }
    if (!this.running) return { text: "sound off \u2014 click to enable", kind: "blocked", noData };
    const nd = noData.length ? ` \u00b7 NO DATA: ${noData.map((k) => k.toUpperCase()).join(", ")} silent` : "";
    return { text: `sound on (m: mute)${nd}`, kind: "on", noData };
  }

  onChange(fn) {
    this.listeners.push(fn);
  }

  changed() {
    for (const fn of this.listeners) fn(this);
  }

  /** The audio graph's state, for tests and window.safearStats. */
  state() {
    const voices = {};
    for (const key of ["psm1", "psm2"]) {
      const v = this.voices[key];
      voices[key] = {
        ...this.plans[key],
        pan: v ? v.panner.pan.value : null,
        gate: v ? v.gate.gain.value : null,
        freqNow: v ? v.osc.frequency.value : null,
      };
    }
    return {
      context: this.ctx ? this.ctx.state : "none",
      enabled: this.enabled,
      running: this.running,
      master: this.master ? this.master.gain.value : null,
      label: this.label(),
      voices,
    };
  }
}

/**
 * Wire a WarningSound to a button (`el`): click = enable (first gesture) / mute toggle, key "m" = mute toggle.
 * The button's text and data-state always say what the audio context really does.
 */
export function soundControl(el, sound) {
  const render = () => {
    const l = sound.label();
    el.textContent = l.text;
    el.dataset.state = l.kind;
    el.classList.toggle("nodata", l.noData.length > 0);
  };
  sound.onChange(render);
  el.addEventListener("click", async (ev) => {
    ev.stopPropagation();
    if (!sound.running && sound.enabled) await sound.start(); // the gesture the browser waits for
    else sound.setEnabled(!sound.enabled);
    if (sound.enabled && !sound.running) await sound.start();
  });
  window.addEventListener("keydown", (ev) => {
    if (ev.key === "m") sound.setEnabled(!sound.enabled);
  });
  // Try at once (allowed when the page already had a gesture or the browser's policy permits), else the
  // button says "click to enable"; any first click on the page also starts it.
  if (sound.enabled) sound.start();
  const first = (ev) => {
    if (ev.target === el) return; // the button's own click decides
    if (sound.enabled && !sound.running) sound.start();
    window.removeEventListener("pointerdown", first, true);
  };
  window.addEventListener("pointerdown", first, true);
  render();
}

/**
 * The contact level to sound for one instrument: "no_data" unless the gauge shows a value (`reading.mm`),
 * else the telemetry's contact level (pipeline/distance/contact.py; "clear" from a server without it).
 */
export function contactLevel(frame, key, reading) {
  if (!reading || reading.mm === null || reading.mm === undefined) return "no_data";
  const c = frame && frame[key] && frame[key].contact;
  return c && c.level ? c.level : "clear";
}

/** The page's sound button (created once, bottom-left, above everything). */
export function soundButton(parent = document.body) {
  let el = document.getElementById("sound");
  if (el) return el;
  el = document.createElement("button");
  el.id = "sound";
  el.type = "button";
  el.className = "sound-control";
  el.style.cssText = "position:fixed;left:10px;bottom:34px;z-index:50;padding:6px 10px;font:13px sans-serif;" +
    "border-radius:6px;border:1px solid #555;background:#1b1f24;color:#e8e8e8;cursor:pointer;opacity:0.9";
  parent.appendChild(el);
  return el;
}
