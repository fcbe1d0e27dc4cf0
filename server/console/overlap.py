"""Frame-level overlap in the console's loop (issue 17), and the per-frame timing of the latency budget.

The perception thread runs stages 1-4 (``Pipeline.perceive``, stateless between frames) of frame n + 1 while a
``Finisher`` thread runs stages 5-7 (``Pipeline.finish``: registration tracks frame to frame, so frames are
finished one at a time, in order), encodes the JPEGs and publishes frame n - as ``Pipeline.stream`` does for
``safear run``, but with a camera's newest-frame-wins input: there is never more than one perceived frame
waiting, and the perception thread starts its next frame only so early that it is done when the finisher is
free (``Finisher.wait_for_turn``), so a frame never waits between its two halves: overlap adds throughput and
no frame of latency (while it waits, a newer camera frame replaces the one in the slot).

``FrameTiming`` carries each frame's wall-clock marks from capture to publication; the telemetry sends them
(``timing_ms``) and the operator page adds its own (send, decode, paint): docs/console.md, "Latency budget".
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("safear.engine")


@dataclass
class FrameTiming:
    """Wall-clock marks (s, ``time.time()``) of one frame in the console."""

    capture: float = 0.0
    """Capture time (``SourceClock``: the source's stamp on the wall clock)."""
    read: float = 0.0
    """The reader had the frame (in the one-frame slot)."""
    perceive_start: float = 0.0
    perceive_end: float = 0.0
    finish_start: float = 0.0
    processed: float = 0.0
    """Stages 5-7 done (``FrameResult.processed_wall_s``)."""
    published: float = 0.0
    """JPEGs encoded, offered to the clients."""
    perception_ms: float = float("nan")
    """``[server] present = "every_frame"``: wall time of the perception (stages 2-5) whose registration this
    frame used, ms; NaN otherwise (or before the first)."""
    registration_age_ms: float = float("nan")
    """Age of that registration (this frame's capture minus the perceived frame's), ms; 0 when every stage ran
    on this frame, NaN before the first registration."""

    def json(self) -> dict[str, float]:
        """Durations in ms (``source`` = read - capture, ``queue`` = waits in the slot and between the two
        halves, ``perceive``, ``finish``, ``encode``, ``server`` = published - capture), ``published_ms``
        (epoch ms, for the page's send leg), ``perception`` and ``registration_age`` (ms, null when unknown;
        presented frames: "perceive" is then the rectification alone, "finish" the rest of the presenter)."""
        def ms(a: float, b: float) -> float:
            return round(max(0.0, (b - a) * 1e3), 2)

        def opt(x: float) -> float | None:
            return round(float(x), 2) if math.isfinite(x) else None

        return {
            "source": ms(self.capture, self.read),
            "queue": round(ms(self.read, self.perceive_start) + ms(self.perceive_end, self.finish_start), 2),
            "perceive": ms(self.perceive_start, self.perceive_end),
            "finish": ms(self.finish_start, self.processed),
            "encode": ms(self.processed, self.published),
            "server": ms(self.capture, self.published),
            "published_ms": round(self.published * 1e3, 3),
            "perception": opt(self.perception_ms),
            "registration_age": opt(self.registration_age_ms),
        }


class Finisher:
    """Runs ``job()`` callables (a perceived frame's stages 5-7 and its publication) one at a time, in order,
    on a thread of its own, holding at most one waiting job.

    ``finish_s`` is the smoothed time a job takes; ``hand_off`` blocks while a job waits (never the case when
    the caller paces itself with ``wait_for_turn``)."""

    def __init__(self, *, name: str = "safear-finish") -> None:
        self._cv = threading.Condition()
        self._job: Callable[[], None] | None = None
        self._busy_since: float | None = None
        self._stop = False
        self.finish_s = 0.0
        self.jobs = 0
        self.handoff_wait_s = 0.0
        """Smoothed time ``hand_off`` waited for the previous job (0 when the pacing works)."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._stop:
                    self._cv.wait()
                if self._job is None:  # stopped and drained
                    return
                job, self._job = self._job, None
                self._busy_since = time.monotonic()
                self._cv.notify_all()
            try:
                job()
            except Exception:  # the job guards itself; this only keeps the thread alive
                log.exception("finishing a frame failed")
            with self._cv:
                took = time.monotonic() - self._busy_since
                self.finish_s = took if self.jobs == 0 else self.finish_s + 0.2 * (took - self.finish_s)
                self.jobs += 1
                self._busy_since = None
                self._cv.notify_all()

    def wait_for_turn(self, perceive_s: float, *, timeout: float = 1.0) -> float:
        """Wait until a perceive of ``perceive_s`` started now would end no earlier than the finisher is free
        (its job's expected end, from ``finish_s``); returns the time waited (s)."""
        t0 = time.monotonic()
        with self._cv:
            while not self._stop:
                if self._job is None and self._busy_since is None:
                    break
                start_at = (self._busy_since or time.monotonic()) + self.finish_s - perceive_s
                if self._job is not None:  # one more job queued: it runs after the current one
                    start_at += self.finish_s
                wait = start_at - time.monotonic()
                if wait <= 0 or time.monotonic() - t0 >= timeout:
                    break
                self._cv.wait(min(wait, 0.05))
        return time.monotonic() - t0

    def hand_off(self, job: Callable[[], None]) -> None:
        """Queue ``job`` after the current one (waits while another job is already queued)."""
        t0 = time.monotonic()
        with self._cv:
            while self._job is not None and not self._stop:
                self._cv.wait(0.1)
            waited = time.monotonic() - t0
            self.handoff_wait_s += 0.2 * (waited - self.handoff_wait_s)
            if self._stop:
                return
            self._job = job
            self._cv.notify_all()

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until no job is queued or running; False on timeout."""
        with self._cv:  # the worker notifies when a job ends
            return self._cv.wait_for(lambda: self._job is None and self._busy_since is None, timeout)

    def stop(self, timeout: float = 5.0) -> None:
        """Finish the queued job, then end the thread."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout)

    def status(self) -> dict[str, Any]:
        return {"finish_ms": round(self.finish_s * 1e3, 1), "handoff_wait_ms": round(self.handoff_wait_s * 1e3, 2),
                "frames": self.jobs}
