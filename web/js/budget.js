// The latency budget from capture to glass (docs/console.md, "Latency budget"), each leg measured live:
// the server's legs come with each telemetry frame (`timing_ms`: source, queue, perceive, finish, encode and
// the publication time), the page's own legs with each drawn image (send: published -> received here,
// decode, paint: decoded -> drawn in the animation frame). Joined by the frame's `seq`.

import { LatencyStats } from "./stats.js";

/** The designed budget per leg, ms (docs/console.md); the sum is the page's 120 ms p95 goal. */
export const BUDGET_MS = { source: 5, queue: 17, perceive: 30, finish: 20, encode: 6, send: 10, decode: 8, paint: 17 };
export const LEGS = Object.keys(BUDGET_MS);
const SERVER_LEGS = ["source", "queue", "perceive", "finish", "encode"];
/**
 * Beside the path, not summed into the total (`[server] present = "every_frame"`: stages 2-5 run off the frame's
 * path): `perception`, the wall time of the perception whose registration the frame used, and
 * `registration_age`, how old that registration was (over [overlay] stale_after_s, 200 ms: NO DATA).
 */
export const SIDE_MS = { perception: 100, registration_age: 200 };
const KEEP = 64; // frames waiting for their other half (telemetry and video arrive on separate sockets)

export class LatencyBudget {
  constructor(capacity = 600) {
    this.capacity = capacity;
    this.server = new Map();
    this.page = new Map();
    this.reset();
  }

  reset() {
    this.stats = {};
    for (const k of [...LEGS, "total", ...Object.keys(SIDE_MS)]) this.stats[k] = new LatencyStats(this.capacity);
    this.joined = 0;
  }

  /** A telemetry frame's server-side timing (`timing_ms`). */
  serverFrame(seq, timing) {
    if (!timing) return;
    this.server.set(seq, timing);
    this.join(seq);
  }

  /** One drawn image's page-side marks (Date.now() ms): `recvLocal`, `decodedLocal`, `drawLocal`, `captureMs`. */
  pageFrame(seq, marks) {
    this.page.set(seq, marks);
    this.join(seq);
  }

  join(seq) {
    const s = this.server.get(seq);
    const p = this.page.get(seq);
    if (s && p) {
      for (const k of SERVER_LEGS) this.stats[k].add(s[k]);
      this.stats.send.add(p.recvLocal - s.published_ms);
      this.stats.decode.add(p.decodedLocal - p.recvLocal);
      this.stats.paint.add(p.drawLocal - p.decodedLocal);
      this.stats.total.add(p.drawLocal - p.captureMs);
      for (const k of Object.keys(SIDE_MS)) if (Number.isFinite(s[k])) this.stats[k].add(s[k]);
      this.joined += 1;
      this.server.delete(seq);
      this.page.delete(seq);
    }
    for (const m of [this.server, this.page]) {
      while (m.size > KEEP) m.delete(m.keys().next().value);
    }
  }

  /** {leg: {budget, p50, p95, n}} for every leg, "total" (budget: the sum) and the SIDE_MS rows. */
  summary() {
    const out = {};
    const sum = LEGS.reduce((a, k) => a + BUDGET_MS[k], 0);
    for (const [k, st] of Object.entries(this.stats)) {
      const s = st.summary();
      out[k] = { budget: k === "total" ? sum : (BUDGET_MS[k] ?? SIDE_MS[k]), p50: s.p50, p95: s.p95, n: s.n };
    }
    return out;
  }
}
