"""Present every camera frame, perceive at the rate the CPU allows (``[server] present = "every_frame"``).

The design AR systems use, so that the heavy perception (segmentation, disparity, reconstruction, registration:
~35-45 ms of CPU a frame here) never gates the video:

- the loop's thread *presents* every frame the reader delivers: ``Pipeline.preprocess`` (rectify), then
  ``Pipeline.present``: this frame's kinematics against the newest registration and vessel cloud, the contact
  monitor (it sees every frame), the overlays; then the JPEGs and the publication (``PerceptionLoop``);
- a ``Perceiver`` thread takes the newest presented frame whenever it is idle - its rectified pair, so nothing
  is rectified twice - and runs ``Pipeline.perceive`` + ``Pipeline.track``; its ``Perception`` is what the
  following frames are presented with. It never blocks the presenter: an offer while it is busy only replaces
  the waiting frame.

Safety: each presented frame carries the age of the perception it used (``FrameResult.perception_age_s``);
older than ``[overlay] stale_after_s``, and before the first one, its distances are NO DATA
(``Status.REGISTRATION_STALE``, decided in ``Pipeline.present``). A perception that raises becomes the previous
perception flagged ``STAGE_ERROR`` with the message, with its old capture time: the presenter goes on, and within
``stale_after_s`` the gauges say NO DATA.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from pipeline.types import RegistrationState, Status, StereoFrame

log = logging.getLogger("safear.engine")

PRESENT_MODES = ("every_frame", "perceived")
"""``[server] present``: "every_frame" (this module) or "perceived" (every stage on each published frame, the
frame-level overlap of ``server/console/overlap.py``)."""


def can_present(pipe: Any) -> bool:
    """The pipeline has the presenter's methods (``preprocess``, ``perceive``, ``track``, ``present``)."""
    return all(callable(getattr(pipe, name, None)) for name in ("preprocess", "perceive", "track", "present"))


class Perceiver:
    """Stages 2-5 on the newest offered frame, one at a time, on a thread of its own.

    ``offer(pipe, frame, rectified)`` (presenter thread) never blocks; ``latest(pipe)`` is the newest
    ``Perception`` that ``pipe`` made (None before the first, or after a source switch to another pipeline)."""

    def __init__(self, *, name: str = "safear-perceive") -> None:
        self._cv = threading.Condition()
        self._job: tuple[Any, StereoFrame, tuple[np.ndarray, np.ndarray]] | None = None
        self._latest: tuple[Any, Any] | None = None
        self._stop = False
        self._busy = False
        self.offered = 0
        self.skipped = 0
        """Offers replaced by a newer one before the thread was free."""
        self.perceived = 0
        self.errors = 0
        self.last_error: str | None = None
        self.wall_s = 0.0
        """Smoothed wall time of one perception (stages 2-5), s."""
        self._done: deque[float] = deque(maxlen=60)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def offer(self, pipe: Any, frame: StereoFrame, rectified: tuple[np.ndarray, np.ndarray]) -> None:
        with self._cv:
            if self._job is not None:
                self.skipped += 1
            self._job = (pipe, frame, rectified)
            self.offered += 1
            self._cv.notify_all()

    def latest(self, pipe: Any) -> Any:
        item = self._latest
        return item[1] if item is not None and item[0] is pipe else None

    @property
    def busy(self) -> bool:
        return self._busy or self._job is not None

    def reset(self) -> None:
        """Forget the waiting frame and the newest perception (a source switch: a new pipeline)."""
        with self._cv:
            self._job = None
            self._latest = None

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                (pipe, frame, rectified), self._job = self._job, None
                self._busy = True
            t0 = time.monotonic()
            try:
                perception = pipe.track(pipe.perceive(frame, rectified=rectified))
            except Exception as exc:  # the pipeline guards its stages; this keeps the presenter going regardless
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                if self.errors <= 3:
                    log.exception("perception failed")
                perception = failed_perception(self.latest(pipe), f"perception: {self.last_error}")
            took = time.monotonic() - t0
            with self._cv:
                self.wall_s = took if self.perceived == 0 else self.wall_s + 0.2 * (took - self.wall_s)
                self.perceived += 1
                self._done.append(time.time())
                if self._job is None or self._job[0] is pipe:  # not a switch's leftover
                    self._latest = (pipe, perception)
                self._busy = False
                self._cv.notify_all()

    def fps(self) -> float:
        """Perceptions per second over the last 2 s (0 when none for 1 s)."""
        now = time.time()
        times = [t for t in list(self._done) if now - t <= 2.0]
        if len(times) < 2:
            return 0.0
        return (len(times) - 1) / max(now - times[0], 1e-6) if now - times[-1] < 1.0 else 0.0

    def drain(self, timeout: float = 5.0) -> bool:
        with self._cv:  # the worker notifies when a job ends
            return self._cv.wait_for(lambda: self._job is None and not self._busy, timeout)

    def stop(self, timeout: float = 5.0) -> None:
        with self._cv:
            self._stop = True
            self._job = None
            self._cv.notify_all()
        self._thread.join(timeout)

    def status(self) -> dict[str, Any]:
        return {"fps": round(self.fps(), 2), "perception_ms": round(self.wall_s * 1e3, 1), "frames": self.perceived,
                "offered": self.offered, "skipped": self.skipped, "errors": self.errors, "last_error": self.last_error}


def failed_perception(previous: Any, message: str) -> Any:
    """What a perception that raised leaves for the presenter: the previous one (its registration, cloud and
    capture time, so its age keeps growing) flagged ``STAGE_ERROR`` with ``message``; with none before, an
    empty one whose capture time is unknown (NaN: every frame presented with it is REGISTRATION_STALE)."""
    from pipeline.runner import Perception

    if previous is None:
        return Perception(seq=-1, stamp_s=float("nan"), registration=RegistrationState(), tracking=False,
                          status=Status.STAGE_ERROR, messages=(message,), done_wall_s=time.time())
    return dataclasses.replace(previous, status=previous.status | Status.STAGE_ERROR,
                               messages=(*previous.messages, message)[-5:], done_wall_s=time.time())
