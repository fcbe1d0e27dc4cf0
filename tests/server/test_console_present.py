"""The console presents every camera frame and perceives at the rate the CPU allows (``[server] present =
"every_frame"``, server/console/present.py), on the real pipeline and pre-rendered simulator frames replayed as a
30 fps camera: every presented frame went through the contact monitor, none was published twice, the study sink
got each one, a slow perception makes the distances NO DATA (never stale values shown as current), a failing one
shows STAGE_ERROR while the presenter goes on."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from pipeline.runner import build_pipeline
from pipeline.types import Status
from server.console.loop import PerceptionLoop
from server.console.present import Perceiver
from server.sessions import NullSink, SessionManager

pytestmark = pytest.mark.slow


class ReplayCamera:
    """Pre-rendered simulator frames played forwards and backwards as a live camera at ``fps`` (new seq and
    stamps on the wall clock, so nothing jumps): what the console's clip source does, without its cache."""

    num_frames = None

    def __init__(self, frames, fps: float = 30.0) -> None:
        self.frames, self.fps, self.closed = frames, fps, False
        self.calibration = None

    def __iter__(self):
        order = list(range(len(self.frames))) + list(range(len(self.frames) - 2, 0, -1))
        t0, i = time.time(), 0
        while not self.closed:
            due = t0 + i / self.fps
            if (delay := due - time.time()) > 0:
                time.sleep(delay)
            yield dataclasses.replace(self.frames[order[i % len(order)]], seq=i, stamp_s=due)
            i += 1

    def close(self) -> None:
        self.closed = True


class CountingSink(NullSink):
    def __init__(self) -> None:
        super().__init__()
        self.recorded: list[int] = []

    def record_frame(self, session_id, result) -> None:
        self.recorded.append(int(result.seq))
        super().record_frame(session_id, result)


@pytest.fixture(scope="module")
def clip(sim_source):
    return [sim_source.frame(i) for i in range(40, 52)]


def _run(cfg, sim_source, clip, *, seconds: float, wrap=None, session: bool = False):
    """Run the console's loop for ``seconds`` after its first fresh frame: (packets seen, loop status, pipeline
    and its call records, sink)."""
    made: dict = {}
    calls = {"present": [], "contact": 0, "perceive": 0}

    def pipeline_factory(c, source):
        pipe = build_pipeline(c, sim_source)
        present, contact, perceive = pipe.present, pipe.contact, pipe.perceive

        def counted_present(frame, **kw):
            calls["present"].append(frame.seq)
            return present(frame, **kw)

        def counted_contact(*a, **kw):
            calls["contact"] += 1
            return contact(*a, **kw)

        def counted_perceive(frame, **kw):
            calls["perceive"] += 1
            return perceive(frame, **kw)

        pipe.present, pipe.contact, pipe.perceive = counted_present, counted_contact, counted_perceive
        if wrap is not None:
            wrap(pipe)
        made["pipe"] = pipe
        return pipe

    sink = CountingSink()
    loop = PerceptionLoop(cfg, "replay", source_factory=lambda s, c: ReplayCamera(clip),
                          pipeline_factory=pipeline_factory, sessions=SessionManager(sink),
                          present="every_frame").start()
    packets = []
    try:
        deadline = time.time() + 120
        # until the first perception (its global registration) is done, unless it cannot be (a failing one)
        while loop.latest is None or loop.status()["frames"] < 5 or not (
                loop.status()["perception"]["frames"] or loop.status()["perception"]["errors"]):
            assert time.time() < deadline, loop.status()
            time.sleep(0.05)
        if session:
            loop.sessions.start("S01", "ar", 1, source="replay", config_snapshot={})
        t0, last = time.time(), None
        while time.time() - t0 < seconds:
            p = loop.latest
            if p is not None and p is not last:
                packets.append(p)
                last = p
            time.sleep(0.003)
        if session:
            loop.sessions.stop()
        status = loop.status()
    finally:
        loop.stop()
    # the counters once the loop's thread has ended (a frame may have been in flight above)
    final = loop.status()
    status["published"], status["errors"] = final["frames"], final["errors"]
    return packets, status, made["pipe"], calls, sink


def test_every_presented_frame_is_published_once_and_seen_by_the_contact_monitor(cfg, sim_source, clip):
    packets, status, pipe, calls, sink = _run(cfg, sim_source, clip, seconds=4.0, session=True)
    presented = calls["present"]
    print(f"\n[present] published {status['frames']} frames, read {status['frames_read']}, dropped "
          f"{status['dropped']}; perception {status['perception']}; {calls['perceive']} perceived")
    assert status["present"] == "every_frame"
    assert presented == sorted(set(presented)), "a frame was presented twice or out of order"
    assert status["published"] == len(presented)  # every presented frame was published ...
    assert calls["contact"] == len(presented)  # ... and went through the contact monitor (not perception)
    assert status["frames"] + status["dropped"] >= status["frames_read"] - 3  # read: presented or dropped
    assert calls["perceive"] < len(presented) and status["perception"]["frames"] >= 2
    assert status["perception"]["fps"] > 0 and status["perception"]["perception_ms"] > 0
    seqs = [p.seq for p in packets]
    assert seqs == sorted(set(seqs))
    assert sink.recorded == sorted(set(sink.recorded)) and len(sink.recorded) >= 0.9 * len(packets)
    assert status["errors"]["pipeline"] == 0
    # the gauge rule on every published frame: distances shown only with a registration within stale_after_s
    limit_ms = cfg.overlay.stale_after_s * 1e3
    for p in packets:
        age = p.summary["perception"]["age_ms"]
        stale = "REGISTRATION_STALE" in p.summary["status"]
        if age is not None and abs(age - limit_ms) < 0.2:
            continue  # on the limit itself (the telemetry rounds the age to 0.1 ms)
        assert stale == (age is None or not (0 <= age <= limit_ms)), (age, p.summary["status"])
        if stale:
            assert p.summary["psm1"]["distance_mm"] is None and p.summary["psm2"]["distance_mm"] is None
        timing = p.timing.json()
        assert timing["registration_age"] == (None if age is None else pytest.approx(age, abs=0.1))
        assert p.summary["perception"]["seq"] is None or p.summary["perception"]["seq"] <= p.source_seq


def test_a_slow_perception_makes_every_distance_no_data(cfg, sim_source, clip):
    """Perception takes 0.35 s more than it does (a CPU too busy for it): every registration is older than
    stale_after_s by the time it is used, so no frame shows a distance, while the presenter keeps the camera's
    rate far above the perception's."""

    def slow(pipe):
        perceive = pipe.perceive
        pipe.perceive = lambda frame, **kw: (time.sleep(0.35), perceive(frame, **kw))[1]

    packets, status, pipe, calls, _ = _run(cfg, sim_source, clip, seconds=3.0, wrap=slow)
    perception_fps = status["perception"]["fps"]
    print(f"\n[slow perception] {len(packets)} frames published in 3 s, perception {perception_fps:.1f} /s")
    assert len(packets) > 3 * max(calls["perceive"] / 3.0, 1.0)
    assert perception_fps < 3.0
    for p in packets:
        assert "REGISTRATION_STALE" in p.summary["status"]
        assert p.summary["psm1"]["distance_mm"] is None and p.summary["psm2"]["distance_mm"] is None
        assert p.summary["psm1"]["contact"]["level"] == "no_data"
        age = p.summary["perception"]["age_ms"]
        assert age is None or age > 350.0


def test_a_failing_perception_shows_stage_error_and_the_presenter_goes_on(cfg, sim_source, clip):
    def failing(pipe):
        def boom(frame, **kw):
            raise RuntimeError("segmenter crashed")
        pipe.perceive = boom

    packets, status, pipe, calls, _ = _run(cfg, sim_source, clip, seconds=2.0, wrap=failing)
    assert len(packets) >= 5 and status["errors"]["pipeline"] == 0
    assert status["perception"]["errors"] > 0 and "segmenter crashed" in status["perception"]["last_error"]
    for p in packets:
        assert {"STAGE_ERROR", "REGISTRATION_STALE"} <= set(p.summary["status"])
        assert any("segmenter crashed" in m for m in p.summary["messages"])
        assert p.summary["psm2"]["distance_mm"] is None


def test_perceiver_takes_the_newest_frame_and_never_blocks():
    """``offer`` returns at once while a perception runs; the thread then takes the newest offer only."""

    class Slow:
        def __init__(self) -> None:
            self.seen: list[int] = []
            self.release = threading.Event()

        def perceive(self, frame, rectified):
            self.release.wait(5)
            self.seen.append(frame.seq)
            return frame

        def track(self, frame):
            from pipeline.runner import Perception
            from pipeline.types import RegistrationState

            return Perception(seq=frame.seq, stamp_s=frame.stamp_s, registration=RegistrationState(), tracking=False)

    from pipeline.types import StereoFrame

    pipe, perceiver = Slow(), Perceiver()
    try:
        frames = [StereoFrame(seq=i, stamp_s=i / 30, left=None, right=None, psm1=None, psm2=None) for i in range(6)]
        t0 = time.perf_counter()
        for f in frames:
            perceiver.offer(pipe, f, (np.zeros(1), np.zeros(1)))
            time.sleep(0.01)
        assert time.perf_counter() - t0 < 0.5  # never waited for the running perception
        pipe.release.set()
        assert perceiver.drain(5)
        assert pipe.seen[0] == 0 and pipe.seen[-1] == 5 and len(pipe.seen) == 2  # the first, then the newest
        assert perceiver.latest(pipe).seq == 5 and perceiver.latest(object()) is None
        assert perceiver.skipped == 4
    finally:
        perceiver.stop()
