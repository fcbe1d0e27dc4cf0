"""The perception loop behind the console: source -> pipeline -> the newest ``FrameResult``, handed on to
browsers (latest-only, JPEG encoded once per frame), the 3D scene and the session sink. The packets and
slots it hands on are in ``server/console/feed.py``, their wire format in ``server/console/wire.py``.

Threads:
- a *reader* per source pulls ``StereoFrame``s into a one-frame slot, so a slow pipeline never works
  through a backlog and a source that blocks cannot hold up control requests; live sources are read
  continuously (a newer frame replaces an unprocessed one, counted as dropped), sources that make frames on
  request are read just in time for the pipeline (``FeedMode``);
- the *perception* thread takes the newest frame, runs the pipeline, encodes the JPEGs that some client
  wants, and publishes a ``FramePacket``; it also carries out source switches. With ``[server] present =
  "every_frame"`` (default) it *presents* every frame (rectify, distances against the newest registration,
  contact, overlays: ``Pipeline.present``) while a ``Perceiver`` thread runs stages 2-5 on the newest presented
  frame whenever it is free (``server/console/present.py``); with "perceived" every published frame runs every
  stage (``overlap``: stages 1-4 of frame n + 1 beside 5-7 of frame n, ``server/console/overlap.py``);
- each observer (the 3D scene) runs on its own latest-only worker thread.

Clients subscribe with ``PerceptionLoop.subscribe``; each subscription is a one-packet slot plus an asyncio
event, never a queue, so a slow client always gets the newest frame. Nothing here knows about FastAPI.

Nothing a source, the pipeline, the sink or an observer raises takes the loop down: errors are caught,
counted by kind and shown in ``status()``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import gc
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from pipeline.config import SafeARConfig
from pipeline.types import INPUT_MISSING, UNCALIBRATED, FrameResult, Status, StereoFrame
from server.console.feed import FramePacket, LatestWorker, SourceClock, Subscription
from server.console.overlap import Finisher, FrameTiming
from server.console.present import PRESENT_MODES, Perceiver, can_present
from server.console.wire import STREAMS, calibration_json, finite
from server.sessions import SessionManager

log = logging.getLogger("safear.engine")


def _settle_heap() -> None:
    """Move everything alive into the garbage collector's permanent generation, once per process.

    The console's heap holds ~500 000 long-lived objects once started (torch, Open3D, FastAPI, the pipeline's
    models); a full (generation 2) collection walks them all with the GIL held, and no frame is presented or
    sent meanwhile (measured in ``safear serve``: 8 full collections in its first 7.6 s, p50 125 ms, max 290 ms;
    one more in a running console, due when the long-lived heap has grown by a quarter, would show as ~0.3 s of
    NO DATA). Frozen objects are skipped by later collections (reference counting still frees them). Done
    once, at the first pipeline's adoption and without a collection first (that would itself stall 150 ms and
    more); a later source switch does not freeze again, so the old pipeline's cycles stay collectable."""
    global _HEAP_SETTLED
    if not _HEAP_SETTLED:
        gc.freeze()
        _HEAP_SETTLED = True


_HEAP_SETTLED = False


class LoopStopped(RuntimeError):
    """The perception loop is not running (not started, or stopped)."""


LoopState = Literal["starting", "running", "paused", "ended", "error", "stopped"]
"""``starting``: the first source is being opened; ``ended``: the source has no more frames; ``error``: no
source could be opened, or the open one failed (see ``status()["last_error"]``)."""


# ---------------------------------------------------------------------------------------------- frame feed
FeedMode = Literal["auto", "latest", "demand"]
"""How the reader pulls frames: "latest" reads continuously and the newest frame wins (live cameras, whose
frames come whether or not anyone is ready); "demand" reads the next frame only once the perception thread
has taken the previous one, so the next frame is rendered or read while the current one is processed and
nothing is produced to be thrown away (the simulator, datasets, bags: frames made on request, kept
current by the source's own real-time pacing); "auto": "latest" for a source with ``num_frames`` None
(live) and for a recording replayed as a camera in a child process (``ProcessSource(latest=True)``: each
request is answered with the child's newest frame, so reading continuously keeps the newest frame, already
received, ready for the pipeline; measured on a 30 fps bag: source leg p50 15-16 -> 9-12 ms), else "demand"."""


def resolve_feed_mode(mode: FeedMode, source: Any) -> Literal["latest", "demand"]:
    if mode != "auto":
        return mode
    if getattr(source, "latest", False) is True or getattr(source, "num_frames", None) is None:
        return "latest"
    return "demand"


class _FrameFeed:
    """Pulls frames from one source on a reader thread into a one-frame slot."""

    def __init__(self, source: Any, *, running: threading.Event, name: str, mode: Literal["latest", "demand"],
                 iterator: Iterator[StereoFrame] | None = None, first: tuple[StereoFrame, float] | None = None) -> None:
        self.source = source
        self._iterator = iterator
        """The source's iterator when a probe (``_probe_source``) has already started it."""
        self.mode = mode
        self._running = running
        self._cv = threading.Condition()
        self._item: tuple[StereoFrame, float] | None = first
        self._stop = False
        self.ended = False
        self.ended_after_error = False
        """The source ended right after a failing read (a crashed child process): a failure, not an end."""
        self.opened_mono = time.monotonic()
        self.last_read_mono: float | None = time.monotonic() if first is not None else None
        self.no_image_since: float | None = None
        """Monotonic time since which every frame read had no images (None: the last one had one)."""
        self.failed: str | None = None
        self.read = 1 if first is not None else 0
        self.dropped = 0
        self.errors = 0
        self.last_error: str | None = None
        self.fetch_s = 0.0
        """Smoothed time one ``next()`` on the source takes (render/read, or waiting for the frame's due time)."""
        self.process_s = 0.0
        """Smoothed time the perception thread spends per frame (``processed``)."""
        self._taken_at = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"safear-reader-{name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        consecutive = 0
        if self._item is not None:
            self._note(self._item[0])
        try:
            it: Iterator[StereoFrame] = self._iterator if self._iterator is not None else iter(self.source)
        except Exception as exc:
            self._fail(f"source cannot be iterated: {type(exc).__name__}: {exc}")
            return
        while not self._stop:
            if not self._running.wait(0.2):
                continue
            if self.mode == "demand":
                # Start the next fetch so that it is ready just as the current frame is done: a frame fetched
                # any earlier would only wait (and age) in the slot.
                with self._cv:
                    while self._item is not None and not self._stop:
                        self._cv.wait(0.2)
                    start_at = self._taken_at + max(0.0, self.process_s - self.fetch_s - 0.005)
                    while not self._stop and (wait := start_at - time.monotonic()) > 0:
                        self._cv.wait(min(wait, 0.2))
                if self._stop:
                    return
            t_fetch = time.monotonic()
            try:
                frame = next(it)
            except StopIteration:
                with self._cv:
                    self.ended = True
                    self.ended_after_error = consecutive > 0
                    self._cv.notify_all()
                return
            except Exception as exc:
                consecutive += 1
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                if consecutive >= 50:
                    self._fail(f"source failed {consecutive} times in a row; last: {self.last_error}")
                    return
                time.sleep(min(0.5, 0.01 * consecutive))
                continue
            consecutive = 0
            self._note(frame)
            read_wall = time.time()
            self.fetch_s += 0.2 * ((time.monotonic() - t_fetch) - self.fetch_s)
            with self._cv:
                if self._stop:
                    return
                if self._item is not None:
                    self.dropped += 1
                self._item = (frame, read_wall)
                self.read += 1
                self._cv.notify_all()

    def _note(self, frame: StereoFrame) -> None:
        now = time.monotonic()
        self.last_read_mono = now
        if getattr(frame, "left", None) is None and getattr(frame, "right", None) is None:
            if self.no_image_since is None:
                self.no_image_since = now
        else:
            self.no_image_since = None

    def _fail(self, message: str) -> None:
        with self._cv:
            self.failed = message
            self._cv.notify_all()

    def get(self, timeout: float) -> tuple[StereoFrame, float] | None:
        with self._cv:
            if self._item is None and not (self.ended or self.failed or self._stop):
                self._cv.wait(timeout)
            item, self._item = self._item, None
            if item is not None:
                self._taken_at = time.monotonic()
                self._cv.notify_all()  # a "demand" reader may fetch the next frame now
            return item

    def processed(self, seconds: float) -> None:
        """The perception thread's time for one frame (paces a "demand" reader)."""
        self.process_s += 0.2 * (seconds - self.process_s)

    def clear(self) -> None:
        with self._cv:
            self._item = None
            self._cv.notify_all()

    def stop(self, timeout: float = 2.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout)  # a paused reader re-checks _stop every 0.2 s
        _close_source(self.source)


def _close_source(source: Any) -> None:
    close = getattr(source, "close", None)
    if callable(close):
        try:
            close()
        except Exception:
            log.exception("closing source failed")


@dataclass
class LoopContext:
    """What listeners (the 3D scene) need when a new source and pipeline become active."""

    spec: str
    source: Any
    pipeline: Any
    calibration: Any = None
    preop_vertices: np.ndarray | None = None
    preop_faces: np.ndarray | None = None
    work_size: tuple[int, int] = (640, 360)


# ``--source sim`` renders the phantom at ``[sim] live_scale`` of the native size (1/3: 640x360 raw images) for
# the live console; ``sim:SCALE`` picks another scale (``sim:1`` is the native 1920x1080).


MIN_SIM_SCALE = 0.05
MAX_SIM_SCALE = 2.0
"""``sim:SCALE`` bounds: 96x54 .. 3840x2160 (beyond, a render cannot fit the frame budget or memory)."""

PROBE_TIMEOUT_S = 30.0
"""A source being switched to must deliver its first frame within this (else the switch fails, 4xx)."""
STALL_S = 2.0
"""A running source that has delivered nothing for this long (and ten frame periods) is reported stalled."""
NO_IMAGE_S = 1.0
"""A source whose every frame for this long carried no images is reported as delivering no data."""


class SourceOpenError(RuntimeError):
    """A source opened but cannot deliver: its first read failed, it has no frames, or it is not connected."""


def _probe_source(source: Any, spec: str, *, require_connected: bool,
                  timeout_s: float = PROBE_TIMEOUT_S) -> tuple[Iterator[StereoFrame], tuple[StereoFrame, float]]:
    """Start ``source`` and read its first frame before it replaces the running one (``_prepare``' thread):
    (its iterator, (first frame, read wall time)). Raises ``SourceOpenError`` with the reason when the read
    fails, the source has no frames, does not answer within ``timeout_s``, or (``require_connected``) a live
    source reports it is not connected (``connected`` False: nothing listens at its URL)."""
    box: dict[str, Any] = {}
    done = threading.Event()

    def read() -> None:
        try:
            it = iter(source)
            box["it"] = it
            box["frame"] = next(it)
            box["wall"] = time.time()
        except StopIteration:
            box["error"] = "the source has no frames"
        except Exception as exc:  # the source's own failure: its message is the reason
            box["error"] = f"{type(exc).__name__}: {exc}"
        finally:
            done.set()

    threading.Thread(target=read, name="safear-probe-source", daemon=True).start()
    if not done.wait(timeout_s):
        raise SourceOpenError(f"no frame within {timeout_s:.0f} s")
    if "error" in box:
        raise SourceOpenError(box["error"])
    if require_connected and getattr(source, "connected", True) is False:
        url = getattr(source, "url", spec)
        raise SourceOpenError(f"not connected to {url}: nothing answers there (is rosbridge running?)")
    return box["it"], (box["frame"], box["wall"])


def _default_source_factory(spec: str, cfg: SafeARConfig) -> Any:
    from pipeline.sources.process import open_source_process

    kind, _, arg = spec.partition(":")
    if kind == "sim":
        try:
            scale = float(arg) if arg else cfg.sim.live_scale
        except ValueError:
            raise ValueError(f"sim source: scale must be a number, got {arg!r} (sim or sim:SCALE)") from None
        if not (math.isfinite(scale) and MIN_SIM_SCALE <= scale <= MAX_SIM_SCALE):
            raise ValueError(f"sim source: scale {arg} is out of range: {MIN_SIM_SCALE:g}..{MAX_SIM_SCALE:g} of the "
                             "native size (sim:1 = 1920x1080)")
        return open_source_process("sim", cfg, prefetch=False, realtime=True, scale=scale, clip=True)
    # Live: the feed asks for each frame just in time (a prefetched frame would only age in the pipe).
    # A recording is replayed as a camera: read at its own pace in a child process, the newest frame sent when
    # asked ("demand" feed, just in time); in-process (``[server] source_process`` off) it is read as a live
    # source instead (``CameraPaced``). Either way frames the pipeline cannot take are dropped, not queued.
    source = open_source_process(spec, cfg, prefetch=False, realtime=True, latest=True)
    if getattr(source, "latest", False) or getattr(source, "num_frames", None) is None:
        return source
    return CameraPaced(source)


class CameraPaced:
    """A recording (bag, dataset, frames, video) replayed in real time, read as a camera: its ``num_frames`` is
    hidden (None), so the feed reads it continuously at its own pace and the newest frame wins ("latest").

    Why: a recording does not skip late frames (``safear run --realtime`` must not lose any), so read on demand
    by a pipeline slower than the recording it fell ever further behind the wall clock and every frame it showed
    was old (measured: 4.5 s behind after 10 s of a 30 fps bag at 5 fps, all NO DATA). As a camera, frames the
    pipeline cannot take are dropped and counted, and what is shown is what the camera shows now. Every other
    attribute is the recording's; ``recording_frames`` keeps its length."""

    def __init__(self, source: Any) -> None:
        self._source = source
        self.num_frames = None
        self.recording_frames = getattr(source, "num_frames", None)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._source, name)

    def __iter__(self) -> Iterator[StereoFrame]:
        return iter(self._source)

    def close(self) -> None:
        _close_source(self._source)


def _default_pipeline_factory(cfg: SafeARConfig, source: Any) -> Any:
    from pipeline.runner import build_pipeline

    return build_pipeline(cfg, source)


def _context_for(spec: str, source: Any, pipe: Any, cfg: SafeARConfig) -> LoopContext:
    calibration = getattr(pipe, "calibration", None) or getattr(source, "calibration", None)
    preop = getattr(pipe, "preop", None)
    vertices = getattr(preop, "vertices", None) if preop is not None else None
    faces = getattr(preop, "faces", None) if preop is not None else None
    if vertices is None:
        vertices = getattr(source, "preop_vertices", None)
        faces = getattr(source, "preop_faces", None)
    return LoopContext(
        spec=spec, source=source, pipeline=pipe, calibration=calibration,
        preop_vertices=None if vertices is None else np.asarray(vertices),
        preop_faces=None if faces is None else np.asarray(faces),
        work_size=(cfg.camera.work_width, cfg.camera.work_height),
    )


@dataclass
class _Counters:
    frames: int = 0
    pipeline_errors: int = 0
    encode_errors: int = 0
    publish_errors: int = 0
    source_errors: int = 0
    switch_errors: int = 0
    reregister_requests: int = 0
    last_error: str | None = None
    last_error_wall_s: float | None = None
    recent: deque = field(default_factory=lambda: deque(maxlen=120))
    """Publish wall times (FPS over the last 2 s)."""


class PerceptionLoop:
    """Source -> pipeline -> newest ``FramePacket``, on a background thread.

    Args:
        cfg: the product configuration (``server.jpeg_quality`` is used here).
        source: the initial source spec ("sim", "dataset:DIR", ...).
        source_factory: ``(spec, cfg) -> source``; default ``pipeline.sources.process.open_source_process(..., realtime=True)``
            (sim / dataset / rosbag in a child process, see ``[server] source_process``).
        pipeline_factory: ``(cfg, source) -> pipeline``; default ``pipeline.runner.build_pipeline``.
        sessions: the session manager frames are handed to; default one with a ``NullSink``.
        feed: how frames are pulled from the source (``FeedMode``).
        overlap: frame-level overlap (``server/console/overlap.py``: stages 1-4 of frame n + 1 beside stages 5-7 of
            frame n) for pipelines with ``perceive`` / ``finish``; default ``[server] overlap``. Unused while
            presenting (``present="every_frame"`` and a pipeline that can).
        present: "every_frame" (present every camera frame, perceive on a thread of its own:
            ``server/console/present.py``) or "perceived" (every stage on each published frame); default
            ``[server] present``. Pipelines without ``present`` / ``track`` (test fakes) run as "perceived".
    """

    def __init__(
        self,
        cfg: SafeARConfig,
        source: str = "sim",
        *,
        source_factory: Callable[[str, SafeARConfig], Any] | None = None,
        pipeline_factory: Callable[[SafeARConfig, Any], Any] | None = None,
        sessions: SessionManager | None = None,
        feed: FeedMode = "auto",
        overlap: bool | None = None,
        present: str | None = None,
    ) -> None:
        self.cfg = cfg
        self.present = str(cfg.server.present if present is None else present)
        if self.present not in PRESENT_MODES:
            raise ValueError(f"present must be one of {PRESENT_MODES}, got {self.present!r}")
        self.overlap = bool(cfg.server.overlap if overlap is None else overlap)
        self._perceiver: Perceiver | None = None
        self._finisher: Finisher | None = None
        self._perceive_s = 0.0
        """Smoothed wall time of stages 1-4 (paces the perception thread against the finisher)."""
        self.feed_mode: FeedMode = feed
        self.sessions = sessions if sessions is not None else SessionManager()
        self._source_factory = source_factory or _default_source_factory
        self._pipeline_factory = pipeline_factory or _default_pipeline_factory
        self._initial_spec = source
        self._spec: str | None = None
        self._source: Any = None
        self._pipe: Any = None
        self._feed: _FrameFeed | None = None
        self._context: LoopContext | None = None
        self._running = threading.Event()  # set unless paused
        self._running.set()
        self._cv = threading.Condition()
        self._ready: deque[tuple[str, Any, Any, concurrent.futures.Future, Any]] = deque()
        """Sources opened (with their pipelines) by ``_prepare`` threads, for the perception thread to adopt."""
        self._opening: dict[concurrent.futures.Future, str] = {}
        self._stop = False
        self._state: LoopState = "starting"
        self._clock = SourceClock()
        self._seq = 0
        self._subs: set[Subscription] = set()
        self._subs_lock = threading.Lock()
        self._observers: list[LatestWorker] = []
        self._context_listeners: list[Callable[[LoopContext], None]] = []
        self._result_hooks: list[tuple[str, Callable[[FrameResult], None]]] = []
        self._counters = _Counters()
        self._dropped_before = 0
        self.latest: FramePacket | None = None
        self.latest_perceived: FramePacket | None = None
        """The newest packet whose frame was itself perceived (its result carries the vessel mask, disparity and
        depth of that very frame): every packet with every stage, one in a few when presenting every frame
        (``Pipeline.present`` attaches the per-pixel maps only to the frame they were computed from). What the
        label tool captures, so that the image and the segmenter's mask belong together."""
        self._thread: threading.Thread | None = None
        self.initial_open: concurrent.futures.Future | None = None
        self.started_wall_s = time.time()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "PerceptionLoop":
        if self._thread is not None:
            return self
        self._stop = False
        if self.overlap and self._finisher is None:
            self._finisher = Finisher()
        if self.present == "every_frame" and self._perceiver is None:
            self._perceiver = Perceiver()
        self._thread = threading.Thread(target=self._run, name="safear-perception", daemon=True)
        self._thread.start()
        self.initial_open = self._open(self._initial_spec, log_failure=False)
        """Resolves to the startup spec once it is open, or raises why it could not be (``safear serve`` waits
        on it and exits rather than serve an idle console)."""
        return self

    def stop(self, timeout: float = 5.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._running.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._finisher is not None:
            self._finisher.stop()
            self._finisher = None
        if self._perceiver is not None:
            self._perceiver.stop()
            self._perceiver = None
        if self._feed is not None:
            self._feed.stop()
            self._feed = None
        for obs in self._observers:
            obs.stop()
        self._state = "stopped"
        with self._cv:
            ready, self._ready = list(self._ready), deque()
        for _, source, _, fut, _ in ready:
            _close_source(source)
            if not fut.done():
                fut.set_exception(LoopStopped("perception loop stopped"))

    @property
    def state(self) -> LoopState:
        return self._state

    @property
    def source_spec(self) -> str | None:
        return self._spec

    @property
    def context(self) -> LoopContext | None:
        return self._context

    def calibration_info(self) -> dict[str, Any] | None:
        """``calibration_json`` of the active pipeline's calibration (None before a source is open)."""
        ctx = self._context
        if ctx is None:
            return None
        gaps = Status(getattr(ctx.pipeline, "uncalibrated", Status.OK) or Status.OK) & UNCALIBRATED
        return calibration_json(ctx.calibration, file=self.cfg.camera.calibration or None, uncalibrated=gaps)

    # ------------------------------------------------------------------ control (any thread)
    def pause(self) -> bool:
        """Stop processing (and reading) frames; returns False if already paused."""
        if not self._running.is_set():
            return False
        self._running.clear()
        if self._state == "running":
            self._state = "paused"
        self.sessions.log_event("pause", {})
        return True

    def resume(self) -> bool:
        if self._running.is_set():
            return False
        self._clock.reset()
        if self._feed is not None:
            self._feed.clear()  # the frame read before the pause is old now
        self._running.set()
        if self._state == "paused":
            self._state = "running"
        with self._cv:
            self._cv.notify_all()
        self.sessions.log_event("resume", {})
        return True

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def request_reregistration(self) -> bool:
        """Ask the pipeline to run global registration on its next frame; False when no pipeline is active."""
        pipe = self._pipe
        if pipe is None:
            return False
        pipe.request_global_registration()
        self._counters.reregister_requests += 1
        self.sessions.log_event("reregister", {"source_seq": self.latest.source_seq if self.latest else None})
        return True

    def switch_source(self, spec: str) -> concurrent.futures.Future:
        """Open ``spec`` and build its pipeline on a helper thread while the current source keeps running;
        switch once both are ready, keep the current source if they cannot be made. The future resolves to
        the spec, or raises what opening raised."""
        if self._stop or self._thread is None:
            fut: concurrent.futures.Future = concurrent.futures.Future()
            fut.set_exception(LoopStopped("perception loop is not running"))
            return fut
        return self._open(spec)

    def _open(self, spec: str, *, log_failure: bool = True) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._cv:
            self._opening[fut] = spec
        threading.Thread(target=self._prepare, args=(spec, fut, log_failure), name="safear-open-source",
                         daemon=True).start()
        return fut

    def _prepare(self, spec: str, fut: concurrent.futures.Future, log_failure: bool = True) -> None:
        source = None
        initial = self._context is None and self._feed is None
        try:
            source = self._source_factory(spec, self.cfg)
            pipe = self._pipeline_factory(self.cfg, source)
            # The first frame is read here, while the current source keeps running: a source that opens but
            # cannot deliver (a crashing renderer, a URL where nothing listens) fails the switch, 4xx, instead
            # of replacing a working source. At start-up a live source that is not connected yet is kept
            # (state "connecting"): the bridge may come up after the console.
            probe = _probe_source(source, spec, require_connected=not initial)
        except Exception as exc:
            if source is not None:
                _close_source(source)
            self._counters.switch_errors += 1
            # The startup source's failure is the caller's to report (``safear serve`` says it once and exits).
            self._record_error("switch", f"cannot open source {spec!r}: {type(exc).__name__}: {exc}",
                               log_failure=log_failure)
            with self._cv:
                self._opening.pop(fut, None)
                if self._feed is None and not self._opening and not self._ready and not self._stop:
                    self._state = "error"
            fut.set_exception(exc)
            return
        with self._cv:
            self._opening.pop(fut, None)
            if self._stop:
                _close_source(source)
                fut.set_exception(LoopStopped("perception loop stopped"))
                return
            self._ready.append((spec, source, pipe, fut, probe))
            self._cv.notify_all()

    @property
    def switching_to(self) -> list[str]:
        """Specs being opened right now."""
        return list(self._opening.values())

    # ------------------------------------------------------------------ consumers
    def subscribe(self, aio_loop: asyncio.AbstractEventLoop, streams: frozenset[str] | set[str] = frozenset()) -> Subscription:
        unknown = set(streams) - set(STREAMS)
        if unknown:
            raise ValueError(f"unknown streams {sorted(unknown)}; expected some of {list(STREAMS)}")
        sub = Subscription(aio_loop, frozenset(streams))
        with self._subs_lock:
            self._subs.add(sub)
        if self.latest is not None:
            sub.offer(self.latest)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        sub.alive = False
        with self._subs_lock:
            self._subs.discard(sub)

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)

    def add_observer(self, fn: Callable[[FrameResult], None], *, name: str) -> LatestWorker:
        """Run ``fn(result)`` for the newest frame on its own thread (slow observers skip frames)."""
        worker = LatestWorker(fn, name=name)
        self._observers.append(worker)
        return worker

    def add_result_hook(self, fn: Callable[[FrameResult], None], *, name: str) -> None:
        """Call ``fn(result)`` on the publishing thread for every frame, before it is published: what it sets on
        the result reaches the telemetry, the session sink and the observers (the haptics publisher's commanded
        forces, ``FrameResult.fixture``). Must be quick (microseconds); an exception is counted, never raised."""
        self._result_hooks.append((name, fn))

    def add_context_listener(self, fn: Callable[[LoopContext], None]) -> None:
        """Call ``fn(context)`` whenever a source and pipeline become active (and now, if one is)."""
        self._context_listeners.append(fn)
        if self._context is not None:
            self._notify_context(fn, self._context)

    # ------------------------------------------------------------------ perception thread
    def _run(self) -> None:
        while True:
            with self._cv:
                if self._stop:
                    break
                ready = self._ready.popleft() if self._ready else None
            if ready is not None:
                self._adopt(*ready)
                continue
            feed = self._feed
            if feed is None:
                with self._cv:
                    if not self._stop and not self._ready:
                        self._cv.wait(0.2)
                continue
            if not self._running.is_set():
                with self._cv:
                    if not self._stop and not self._ready:
                        self._cv.wait(0.1)
                continue
            # Overlap: take the next frame only so early that its stages 1-4 end as the finisher gets free (a
            # frame taken earlier would wait, and age, between its two halves; meanwhile newer frames arrive).
            turn_s = self._finisher.wait_for_turn(self._perceive_s) if self._finisher is not None else 0.0
            item = feed.get(timeout=0.1)
            if item is None:
                if feed.failed and self._state != "error":
                    self._record_error("source", feed.failed)
                    self._state = "error"
                elif feed.ended and feed.ended_after_error and self._state != "error":
                    self._record_error("source", f"the source failed and ended: {feed.last_error}")
                    self._state = "error"
                    self.sessions.log_event("source_failed", {"spec": self._spec, "error": feed.last_error})
                elif feed.ended and not feed.ended_after_error and self._state != "ended":
                    self._state = "ended"
                    self.sessions.log_event("source_ended", {"spec": self._spec})
                continue
            if self._state not in ("running",) and self._running.is_set():
                self._state = "running"
            t0 = time.monotonic()
            self._process(*item)
            feed.processed(time.monotonic() - t0 + turn_s)

    def _adopt(self, spec: str, source: Any, pipe: Any, fut: concurrent.futures.Future, probe: Any = None) -> None:
        """Switch to a source opened by ``_prepare`` (perception thread, between frames)."""
        old = self._feed
        if self._finisher is not None:
            self._finisher.drain()  # the old pipeline's last frame is published before the switch
        if self._perceiver is not None:
            self._perceiver.reset()  # the new pipeline starts with no registration (NO DATA until its first)
        if old is not None:
            self._dropped_before += old.dropped
            self._counters.source_errors += old.errors
            old.stop()
        self._clock.reset()
        self.latest_perceived = None  # the label tool must not capture the old source's frame
        self._source, self._pipe, self._spec = source, pipe, spec
        iterator, first = probe if probe is not None else (None, None)
        self._feed = _FrameFeed(
            source, running=self._running, name=spec.partition(":")[0], mode=resolve_feed_mode(self.feed_mode, source),
            iterator=iterator, first=first,
        )
        self._state = "running" if self._running.is_set() else "paused"
        self._context = _context_for(spec, source, pipe, self.cfg)
        for fn in list(self._context_listeners):
            self._notify_context(fn, self._context)
        if old is not None:
            self.sessions.log_event("source", {"spec": spec})
        _settle_heap()
        fut.set_result(spec)

    def _notify_context(self, fn: Callable[[LoopContext], None], ctx: LoopContext) -> None:
        try:
            fn(ctx)
        except Exception as exc:
            self._record_error("context", f"{type(exc).__name__}: {exc}")
            log.exception("context listener failed")

    def _process(self, frame: StereoFrame, read_wall_s: float) -> None:
        """Stages 1-4 here; stages 5-7 and publishing here too, or on the finisher (overlap). Presenting
        (``[server] present = "every_frame"``): ``_present_frame``."""
        pipe = self._pipe
        if self._perceiver is not None and can_present(pipe):
            self._present_frame(pipe, frame, read_wall_s)
            return
        split = callable(getattr(pipe, "perceive", None)) and callable(getattr(pipe, "finish", None))
        timing = FrameTiming(read=read_wall_s)
        try:
            timing.capture = self._clock.to_wall(frame.stamp_s, read_wall_s)
            timing.perceive_start = time.time()
            out = pipe.perceive(frame) if split else pipe(frame)
            timing.perceive_end = timing.finish_start = time.time()
        except Exception as exc:  # the pipeline promises not to raise; the loop does not rely on it
            self._counters.pipeline_errors += 1
            self._record_error("pipeline", f"{type(exc).__name__}: {exc}")
            return
        took = timing.perceive_end - timing.perceive_start
        self._perceive_s = took if self._perceive_s == 0 else self._perceive_s + 0.2 * (took - self._perceive_s)
        if not split:
            self._deliver(out, timing)
        elif self._finisher is not None:
            self._finisher.hand_off(lambda: self._finish(pipe, out, timing))
        else:
            self._finish(pipe, out, timing)

    def _present_frame(self, pipe: Any, frame: StereoFrame, read_wall_s: float) -> None:
        """Every frame: rectify, hand the rectified pair to the perceiver (when it may be trusted for a
        registration), present it against the newest perception, publish. Timing legs: ``perceive`` is the
        rectification, ``finish`` the rest of the presenter; ``perception`` / ``registration_age`` are those of
        the perception it used."""
        perceiver = self._perceiver
        timing = FrameTiming(read=read_wall_s)
        try:
            timing.capture = self._clock.to_wall(frame.stamp_s, read_wall_s)
            timing.perceive_start = time.time()
            pre = pipe.preprocess(frame)
            timing.perceive_end = timing.finish_start = time.time()
            if pre.rect_left is not None and pre.rect_right is not None and not (pre.status & INPUT_MISSING):
                perceiver.offer(pipe, frame, (pre.rect_left, pre.rect_right))
            perception = perceiver.latest(pipe)
            result = pipe.present(frame, perception=perception, pre=pre)
        except Exception as exc:  # the pipeline promises not to raise; the loop does not rely on it
            self._counters.pipeline_errors += 1
            self._record_error("pipeline", f"{type(exc).__name__}: {exc}")
            return
        took = timing.finish_start - timing.perceive_start
        self._perceive_s = took if self._perceive_s == 0 else self._perceive_s + 0.2 * (took - self._perceive_s)
        if perception is not None:
            timing.perception_ms = float(getattr(perception, "wall_ms", float("nan")))
        self._deliver(result, timing)

    def _finish(self, pipe: Any, perceived: Any, timing: FrameTiming) -> None:
        timing.finish_start = time.time()
        try:
            result = pipe.finish(perceived)
        except Exception as exc:
            self._counters.pipeline_errors += 1
            self._record_error("pipeline", f"{type(exc).__name__}: {exc}")
            return
        self._deliver(result, timing)

    def _deliver(self, result: Any, timing: FrameTiming) -> None:
        if not isinstance(result, FrameResult):
            self._counters.pipeline_errors += 1
            self._record_error("pipeline", f"pipeline returned {type(result).__name__}, not FrameResult")
            return
        timing.processed = result.processed_wall_s
        timing.registration_age_ms = float(getattr(result, "perception_age_s", float("nan"))) * 1e3
        try:
            self._publish(result, capture_wall_s=timing.capture, read_wall_s=timing.read, timing=timing)
        except Exception as exc:
            self._counters.publish_errors += 1
            self._record_error("publish", f"{type(exc).__name__}: {exc}")
            log.exception("publishing a frame failed")

    def _publish(self, result: FrameResult, *, capture_wall_s: float, read_wall_s: float,
                 timing: FrameTiming | None = None) -> None:
        for name, hook in self._result_hooks:
            try:
                hook(result)
            except Exception as exc:
                self._record_error(f"hook {name}", f"{type(exc).__name__}: {exc}")
        self._seq += 1
        packet = FramePacket(
            self._seq, result, capture_wall_s=capture_wall_s, read_wall_s=read_wall_s,
            jpeg_quality=self.cfg.server.jpeg_quality,
        )
        packet.timing = timing
        with self._subs_lock:
            subs = [s for s in self._subs if s.alive]
            self._subs.intersection_update(subs)
        wanted = set().union(*(s.streams for s in subs)) if subs else set()
        for stream in STREAMS:  # encode once here, not per client
            if stream in wanted:
                try:
                    packet.jpeg(stream)
                except Exception as exc:
                    self._counters.encode_errors += 1
                    self._record_error("encode", f"{stream}: {type(exc).__name__}: {exc}")
        if timing is not None:
            timing.published = time.time()
        self.latest = packet
        if result.vessel_mask is not None:
            self.latest_perceived = packet
        c = self._counters
        c.frames += 1
        c.recent.append(packet.published_wall_s)
        self.sessions.record(result)
        for sub in subs:
            sub.offer(packet)
        for obs in self._observers:
            obs.offer(result)

    def _record_error(self, kind: str, message: str, *, log_failure: bool = True) -> None:
        self._counters.last_error = f"{kind}: {message}"
        self._counters.last_error_wall_s = time.time()
        if log_failure:
            log.warning("%s: %s", kind, message)

    # ------------------------------------------------------------------ status
    def source_state(self) -> dict[str, Any]:
        """What is true of the source the console is on, now: ``{"state", "reason", "spec"}``, ``state`` one of
        ``connecting`` (opened, nothing delivered yet, or a live source not connected), ``running``,
        ``no_data`` (frames come without images), ``stalled`` (nothing for ``STALL_S``), ``failed`` (with the
        source's own reason), ``ended`` (a recording's last frame was read); ``reason`` says why (None when
        running). The loop's ``last_error`` is history; this is the present."""
        feed, spec = self._feed, self._spec
        now = time.monotonic()
        if feed is None:
            if self._opening:
                return {"state": "connecting", "reason": f"opening {', '.join(self._opening.values())}", "spec": None}
            if self._state == "error":
                return {"state": "failed", "reason": self._counters.last_error, "spec": None}
            return {"state": "connecting", "reason": "no source opened yet", "spec": None}
        if feed.failed:
            return {"state": "failed", "reason": feed.failed, "spec": spec}
        if feed.ended:
            if feed.ended_after_error:
                return {"state": "failed", "reason": f"the source failed and ended: {feed.last_error}", "spec": spec}
            return {"state": "ended", "reason": f"the source has no more frames ({feed.read} read)", "spec": spec}
        connected = getattr(self._source, "connected", None)
        url = getattr(self._source, "url", spec)
        if connected is False:
            return {"state": "connecting", "reason": f"not connected to {url} (retrying; "
                    f"{getattr(self._source, 'connects', 0)} connections so far)", "spec": spec}
        if feed.last_read_mono is None:
            waited = now - feed.opened_mono
            why = f"; last error: {feed.last_error}" if feed.last_error else ""
            return {"state": "connecting", "reason": f"waiting for the first frame ({waited:.1f} s){why}", "spec": spec}
        if self.paused:
            return {"state": "running", "reason": "paused (the source is not read)", "spec": spec}
        fps = finite(getattr(self._source, "fps", None)) or 30.0
        quiet = now - feed.last_read_mono
        if quiet > max(STALL_S, 10.0 / max(fps, 0.1)):
            why = f"; last error: {feed.last_error}" if feed.last_error else ""
            return {"state": "stalled", "reason": f"no frame for {quiet:.1f} s{why}", "spec": spec}
        if feed.no_image_since is not None and now - feed.no_image_since >= NO_IMAGE_S:
            return {"state": "no_data", "reason": f"frames arrive without images for {now - feed.no_image_since:.1f} s"
                    + (f"; last error: {feed.last_error}" if feed.last_error else ""), "spec": spec}
        if feed.errors and feed.last_error:
            return {"state": "running", "reason": f"{feed.errors} frames failed; last: {feed.last_error}", "spec": spec}
        return {"state": "running", "reason": None, "spec": spec}

    def fps(self) -> float:
        now = time.time()
        times = [t for t in list(self._counters.recent) if now - t <= 2.0]
        if len(times) < 2:
            return 0.0
        span = max(now - times[0], 1e-6)
        return (len(times) - 1) / span if now - times[-1] < 1.0 else 0.0

    def status(self) -> dict[str, Any]:
        c = self._counters
        feed = self._feed
        latest = self.latest
        now = time.time()
        return {
            "state": self._state,
            "paused": self.paused,
            "source": self._spec,
            "source_fps": finite(getattr(self._source, "fps", None), 1.0, 2),
            "device": getattr(self._pipe, "device", None),  # [runtime] device resolved: "cpu" | "cuda"
            "feed": feed.mode if feed else None,
            "switching_to": self.switching_to,
            "process_ms": round(feed.process_s * 1e3, 1) if feed else None,
            "overlap": None if self._finisher is None else {
                "perceive_ms": round(self._perceive_s * 1e3, 1), **self._finisher.status()},
            "present": self.present,
            "perception": None if self._perceiver is None else {
                "rectify_ms": round(self._perceive_s * 1e3, 1), **self._perceiver.status(),
                "registration_age_ms": None if latest is None else finite(
                    getattr(latest.result, "perception_age_s", None), 1e3, 1)},
            "fetch_ms": round(feed.fetch_s * 1e3, 1) if feed else None,
            "fps": round(self.fps(), 2),
            "frames": c.frames,
            "frames_read": (feed.read if feed else 0),
            "dropped": self._dropped_before + (feed.dropped if feed else 0),
            "errors": {
                "pipeline": c.pipeline_errors,
                "encode": c.encode_errors,
                "publish": c.publish_errors,
                "source": c.source_errors + (feed.errors if feed else 0),
                "switch": c.switch_errors,
                "sink": self.sessions.sink_errors,
            },
            "last_error": c.last_error,
            "last_error_ms": finite(c.last_error_wall_s, 1e3, 1),
            "reregister_requests": c.reregister_requests,
            "source_state": self.source_state(),
            "latest": None if latest is None else {
                "seq": latest.seq,
                "source_seq": latest.source_seq,
                "capture_ms": round(latest.capture_wall_s * 1e3, 1),
                "age_ms": round((now - latest.capture_wall_s) * 1e3, 1),
                "status": latest.summary["status"],
            },
            "subscribers": self.subscriber_count,
            "observers": {w.name: w.status() for w in self._observers},
            "uptime_s": round(now - self.started_wall_s, 1),
        }
