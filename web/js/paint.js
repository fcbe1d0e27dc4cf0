// Page updates in step with the video. Every DOM change costs the browser a style/layout pass, a paint and
// a composite of the page; where it composites in software (no GPU) that is a few milliseconds of CPU each.
// Updated on their own timers (gauges at 20 Hz, panels at 4 Hz) the gauges and panels doubled the
// composites per video frame. So they run inside the animation frame that draws the overlay, and on their
// own timers only when the video is idle - except for changes that must not wait for the next image: a
// gauge or an eye going to NO DATA (or coming back) is shown at the next timer tick, whatever the video does.

export class PaintSync {
  /**
   * @param {{idleMs?: number, tickMs?: number}} opts
   * `idleMs`: with no video frame drawn for this long the tasks run on their own periods (timer);
   * `tickMs`: how often the timer checks (and so the longest a NO DATA change waits).
   */
  constructor({ idleMs = 100, tickMs = 50 } = {}) {
    this.idleMs = idleMs;
    this.tickMs = tickMs;
    this.tasks = [];
    this.lastVideoMs = -Infinity;
    this.runs = { video: 0, timer: 0, urgent: 0 };
    this.timer = null;
  }

  /**
   * Run `fn()` at most every `periodMs` (0: with every video frame). `urgent()`, when given, is checked at
   * every timer tick; true runs `fn` at once.
   */
  add(fn, periodMs, urgent = null) {
    this.tasks.push({ fn, periodMs, urgent, last: -Infinity });
    return this;
  }

  /** Call once per animation frame that drew video (VideoStream's `onFrame`). */
  videoFrame(now = performance.now()) {
    this.lastVideoMs = now;
    // 0.9: a task with a 250 ms period at 15 fps runs every 4th frame (268 ms), not every 5th.
    for (const t of this.tasks) if (now - t.last >= 0.9 * t.periodMs) this.run(t, now, "video");
  }

  tick(now = performance.now()) {
    const idle = now - this.lastVideoMs > this.idleMs;
    for (const t of this.tasks) {
      if (t.urgent && t.urgent()) this.run(t, now, "urgent");
      else if (idle && now - t.last >= Math.max(t.periodMs, this.tickMs)) this.run(t, now, "timer");
    }
  }

  run(t, now, why) {
    t.last = now;
    this.runs[why] += 1;
    t.fn();
  }

  start() {
    if (this.timer === null) this.timer = setInterval(() => this.tick(), this.tickMs);
    return this;
  }
}
