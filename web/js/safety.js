// What the gauges may show. A distance is shown only while it is fresh: the newest frame's age must not
// exceed stale_ms, the stream must be connected, and the distance must be known. Otherwise: NO DATA.
//
// Age without trusting the two machines' clocks to agree:
//   age = (send_ms - capture_ms)            time the frame spent on the server (server clock)
//       + (Date.now() - received_local_ms)  time since it arrived (browser clock)
// Network transit is not counted (loopback / LAN: well under a millisecond to a few ms).

/** Age (ms) of a frame stamped by the server, received at local time `recvLocalMs`. */
export function frameAgeMs(captureMs, sendMs, recvLocalMs, nowMs = Date.now()) {
  if (!Number.isFinite(captureMs) || !Number.isFinite(sendMs) || !Number.isFinite(recvLocalMs)) return Infinity;
  return Math.max(0, sendMs - captureMs) + Math.max(0, nowMs - recvLocalMs);
}

/**
 * The gauge reading for one instrument: {mm: number|null, reason: string|null, uncalibrated?: true}.
 * `frame` is the newest telemetry frame message, `recvLocalMs` when it arrived. `uncalibrated`: the frame says
 * the distance rests on a missing calibration part (no hand-eye, or for PSM1 no hand-hand); the gauge labels it.
 */
export function gaugeReading(frame, recvLocalMs, key, { staleMs, connected, nowMs = Date.now() }) {
  if (!connected) return { mm: null, reason: "disconnected" };
  if (!frame) return { mm: null, reason: "no frame yet" };
  const age = frameAgeMs(frame.capture_ms, frame.send_ms, recvLocalMs, nowMs);
  if (!(age <= staleMs)) return { mm: null, reason: `stale (${Number.isFinite(age) ? Math.round(age) : "?"} ms)` };
  const inst = frame[key];
  const tag = inst && inst.uncalibrated ? { uncalibrated: true } : {};
  if (!inst || inst.distance_mm === null || inst.distance_mm === undefined || !Number.isFinite(inst.distance_mm)) {
    if ((frame.status || []).includes("REGISTRATION_STALE")) {  // the registration in use is too old (or none yet)
      const a = frame.perception ? frame.perception.age_ms : null;
      return { mm: null, reason: `registration stale (${Number.isFinite(a) ? Math.round(a) : "none"} ms)`, ...tag };
    }
    return { mm: null, reason: tag.uncalibrated ? "uncalibrated" : "unknown", ...tag };
  }
  return { mm: inst.distance_mm, reason: null, ...tag };
}
