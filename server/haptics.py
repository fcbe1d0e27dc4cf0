"""The virtual fixture's output: repulsive forces to the dVRK's MTMs over rosbridge (docs/haptics.md).

``attach_haptics(loop, cfg, source=spec)`` (``safear serve``, ``[haptics] enabled = true``) feeds a
``HapticsPublisher`` from the perception loop: every frame result goes through the force law
(``pipeline.distance.fixture.VirtualFixture``) and the two wrenches (``geometry_msgs/WrenchStamped``) go out
at once, then again at ``rate_hz`` until the next frame, on ``[haptics] topic`` per master (default the PSM
teleoperation's ``/MTMR_PSM1/following/mtm/body/servo_cf``, which the dVRK applies to the MTM only while it
follows the PSM and resets on every clutch or engage).

What makes it safe to leave running (each has a test in tests/server/test_haptics.py):
- **Watchdog.** The publisher's own thread sends every ``1 / rate_hz``; when no new frame result has come for
  ``watchdog_s`` (the pipeline stalled, the source stopped, a slow global registration) the force sent is
  zero. A force is never older than ``watchdog_s`` + one period.
- **Zero on unknown.** The force law gives zero for unknown, stale or uncalibrated distances (fixture.py).
- **Zero outside haptic modalities and live sources.** ``gate()`` (the console: the study session's modality,
  and with ``live_only`` the source being a live ``rosbridge:``) turns forces off in the Control and AR
  modalities of the user study and on a replay or the simulator; zero wrenches are still sent, so the master
  is released at once when a session or the source changes.
- **No replay after a disconnect.** Messages are written to the open websocket only; while rosbridge is
  unreachable they are dropped (roslibpy's own ``Topic.publish`` would queue them and flush old forces on
  reconnection). Topics are advertised again, and the orientation flag re-sent, on every connection.
- **Zero on shutdown.** ``close()`` stops the thread, sends a zero wrench on every topic, unadvertises and
  disconnects; the zero goes out before the socket closes (same event loop, FIFO).
What it cannot do: a process killed outright (SIGKILL, power loss) sends nothing; the dVRK then keeps the
last wrench until the teleoperation stops following (clutch, operator leaves, or the teleop is disabled),
which resets it. ``max_force_n`` bounds that case.

The record: each frame's commanded wrench per master (``CommandedForce``: vector in the master's frame, N, and
the state: active, or why zero) is set on ``FrameResult.fixture`` by the loop's result hook before the frame is
published, so the console's telemetry (``wire.haptics_json``) and the study samples carry what the surgeon felt.

The transport reuses roslibpy (as ``pipeline/sources/rosbridge.py`` does) for connection and reconnection
with backoff, and writes the rosbridge v2 ``advertise`` / ``publish`` / ``unadvertise`` operations itself.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import deque
from typing import Any, Callable
from urllib.parse import urlparse

import numpy as np

from pipeline.distance.fixture import (
    CommandedForce,
    FixtureForce,
    HapticsConfig,
    VirtualFixture,
    commanded_force,
    rotation_psm1_from_ecm,
)
from pipeline.types import FrameResult
from server.study.modalities import HAPTIC

log = logging.getLogger(__name__)

WRENCH_TYPE = "geometry_msgs/WrenchStamped"
BOOL_TYPE = "std_msgs/Bool"
HAPTIC_MODALITIES = HAPTIC
"""Study modalities in which the fixture pushes (server/study/modalities.py); Control and AR get zero force."""


class HapticsError(RuntimeError):
    """The haptic output cannot start (no rosbridge URL, a malformed one)."""


def wrench_msg(force_n: np.ndarray) -> dict[str, Any]:
    """A ``geometry_msgs/WrenchStamped`` as rosbridge JSON: force (3,) N, zero torque. The header is left to
    rosbridge's defaults (zero stamp, empty frame id): the dVRK's ``body/servo_cf`` reads only the wrench, and
    ROS 1 and ROS 2 bridges spell stamps differently."""
    f = [float(x) for x in np.asarray(force_n, dtype=float).reshape(3)]
    return {"wrench": {"force": {"x": f[0], "y": f[1], "z": f[2]}, "torque": {"x": 0.0, "y": 0.0, "z": 0.0}}}


def source_gate(loop: Any) -> Callable[[], str | None]:
    """None while the loop's source is a live ``rosbridge:`` source; else why not ("source sim")."""

    def gate() -> str | None:
        spec = getattr(loop, "source_spec", None) or ""
        return None if spec.startswith("rosbridge:") else f"source {spec.partition(':')[0] or 'none'} is not live"

    return gate


def all_gates(*gates: Callable[[], str | None]) -> Callable[[], str | None]:
    """The first reason any gate gives (None: all allow)."""

    def gate() -> str | None:
        for g in gates:
            why = g()
            if why is not None:
                return why
        return None

    return gate


def modality_gate(sessions: Any) -> Callable[[], str | None]:
    """The console's gate: None (forces allowed) outside a study session and in the haptic modalities; else
    why not ("modality control")."""

    def gate() -> str | None:
        modality = getattr(sessions, "modality", None)
        if modality is None or modality in HAPTIC_MODALITIES:
            return None
        return f"modality {modality}"

    return gate


class HapticsPublisher:
    """Frame results in (``observe``), wrenches out over rosbridge, with a watchdog.

    Args:
        cfg: ``[haptics]``.
        url: rosbridge websocket URL (``ws://HOST:9090``; the port defaults to 9090).
        gate: ``() -> None | reason``; a reason zeroes the force (study modality).
        connect: connect now (tests may connect later).
    Attributes:
        stats: counters (``sent``, ``sent_zero``, ``watchdog_trips``, ``dropped_disconnected``, ``frames``).
        latency_s: recent (frame observed -> its force written to the socket) delays, s.
    """

    def __init__(self, cfg: HapticsConfig, url: str, *, gate: Callable[[], str | None] | None = None,
                 connect: bool = True, reconnect_min_s: float = 0.5, reconnect_max_s: float = 8.0,
                 on_watchdog: Callable[[float], None] | None = None) -> None:
        parsed = urlparse(url)
        if parsed.scheme not in ("ws", "wss") or not parsed.hostname:
            raise HapticsError(f"haptics: {url!r} is not a websocket URL (ws://HOST:9090)")
        self.url = url if parsed.port else f"{parsed.scheme}://{parsed.hostname}:9090{parsed.path}"
        self.cfg = cfg
        self.fixture = VirtualFixture(cfg)
        self.gate = gate or (lambda: None)
        self.on_watchdog = on_watchdog
        """Called with the stall (s since the last frame) when the watchdog zeroes the force (the console logs
        a ``haptics_watchdog`` event into the study session: a stall has no frames, hence no samples)."""
        self.reconnect_min_s = float(reconnect_min_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.topics = {psm: cfg.wrench_topic(psm) for psm in (1, 2)}
        self.stats: dict[str, int] = {"sent": 0, "sent_zero": 0, "watchdog_trips": 0, "dropped_disconnected": 0,
                                      "frames": 0, "connects": 0}
        self.latency_s: deque[float] = deque(maxlen=1000)
        self.last: tuple[FixtureForce, FixtureForce] = (FixtureForce(), FixtureForce())
        """What was sent last (PSM1's master, PSM2's master), with the reason of each."""
        self._R_psm1_ecm: np.ndarray | None = None
        self._cv = threading.Condition()
        self._latest: tuple[FixtureForce, FixtureForce] | None = None
        self._latest_mono: float | None = None
        self._new = False
        self._tripped = False
        self._stop = False
        self._ids = itertools.count(1)
        self._ros: Any = None
        self._proto: Any = None
        self._thread: threading.Thread | None = None
        if connect:
            self.start()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "HapticsPublisher":
        """Connect (roslibpy reconnects by itself) and start the publishing thread."""
        if self._thread is not None:
            return self
        from pipeline.sources.rosbridge import rosbridge_client

        self._ros = rosbridge_client(self.url, on_ready=self._on_ready, on_close=self._on_close,
                                     reconnect_min_s=self.reconnect_min_s, reconnect_max_s=self.reconnect_max_s)
        self._thread = threading.Thread(target=self._run, name="safear-haptics", daemon=True)
        self._thread.start()
        return self

    @property
    def connected(self) -> bool:
        return self._proto is not None

    def wait_connected(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._proto is None and time.monotonic() < deadline:
                self._cv.wait(0.02)
            return self._proto is not None

    def close(self) -> None:
        """Stop publishing, send zero force on every topic, unadvertise, disconnect."""
        with self._cv:
            if self._stop:
                return
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(2.0)
        zero = FixtureForce(reason="disabled")
        if not self._send_pair((zero, zero)):
            log.warning("haptics: shutdown with rosbridge %s unreachable: no zero force could be sent", self.url)
        proto = self._proto
        if proto is not None:
            for topic in self.topics.values():
                self._write(proto, {"op": "unadvertise", "topic": topic})
        ros = self._ros
        if ros is not None:
            factory = getattr(ros, "factory", None)
            if factory is not None and hasattr(factory, "_stop"):
                factory._stop = True  # no reconnection after close
            try:
                if ros.is_connected:
                    ros.close(timeout=2.0)
            except Exception as exc:  # noqa: BLE001 - closing must not fail
                log.debug("haptics: close: %s", exc)
        self._proto = None

    def __enter__(self) -> "HapticsPublisher":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ inputs (loop threads)
    def set_context(self, ctx: Any) -> None:
        """A new source/pipeline: PSM1's hand-hand rotation (its forces go back into the frame it reports in)."""
        calibration = getattr(ctx, "calibration", None)
        self._R_psm1_ecm = rotation_psm1_from_ecm(getattr(calibration, "T_psm2_psm1", None))

    def observe(self, result: FrameResult) -> None:
        """One frame result: compute both forces and wake the publishing thread (which sends them at once)."""
        forces = self.fixture(result, R_psm1_ecm=self._R_psm1_ecm)
        with self._cv:
            self._latest = forces
            self._latest_mono = time.monotonic()
            self._new = True
            self.stats["frames"] += 1
            self._cv.notify_all()

    def command(self, result: FrameResult) -> tuple[CommandedForce, CommandedForce]:
        """``observe(result)`` and return what is commanded for it (PSM1's master, PSM2's master): the law's
        forces through the gates, as the publishing thread sends them right after, recorded per frame in the
        telemetry and the study samples (``CommandedForce``: "stale", "disabled", "disconnected", ...)."""
        self.observe(result)
        pair = self.current()
        connected = self.connected
        return (commanded_force(pair[0], self.cfg.master(1), status=int(result.status), connected=connected),
                commanded_force(pair[1], self.cfg.master(2), status=int(result.status), connected=connected))

    def annotate(self, result: FrameResult) -> None:
        """The console's result hook: ``result.fixture = self.command(result)`` before the frame is published."""
        result.fixture = self.command(result)

    # ------------------------------------------------------------------ publishing thread
    def current(self, now: float | None = None) -> tuple[FixtureForce, FixtureForce]:
        """What would be sent now: the latest forces, or zeros (watchdog, gate, nothing yet)."""
        now = time.monotonic() if now is None else now
        with self._cv:
            latest, mono = self._latest, self._latest_mono
        if latest is None or mono is None:
            z = FixtureForce(reason="no_data")
            return z, z
        if now - mono > self.cfg.watchdog_s:
            return latest[0].zeroed("watchdog"), latest[1].zeroed("watchdog")
        if self.gate() is not None:
            return latest[0].zeroed("disabled"), latest[1].zeroed("disabled")
        return latest

    def _run(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        next_t = time.monotonic()
        while True:
            with self._cv:
                while not (self._stop or self._new):
                    wait = next_t - time.monotonic()
                    if wait <= 0:
                        break
                    self._cv.wait(wait)
                if self._stop:
                    return
                fresh, self._new = self._new, False
                observed = self._latest_mono
            now = time.monotonic()
            pair = self.current(now)
            tripped = pair[0].reason == "watchdog"
            if tripped and not self._tripped:
                self.stats["watchdog_trips"] += 1
                stall = now - (observed or now)
                log.warning("haptics: no frame for %.0f ms: zero force", stall * 1e3)
                if self.on_watchdog is not None:
                    try:
                        self.on_watchdog(stall)
                    except Exception as exc:  # noqa: BLE001 - logging must not stop the zero force
                        log.debug("haptics: watchdog callback: %s", exc)
            self._tripped = tripped
            if self._send_pair(pair) and fresh and observed is not None:
                self.latency_s.append(time.monotonic() - observed)
            next_t = now + period

    def _send_pair(self, pair: tuple[FixtureForce, FixtureForce]) -> bool:
        proto = self._proto
        if proto is None:
            self.stats["dropped_disconnected"] += 1
            return False
        for psm, force in zip((1, 2), pair):
            self._write(proto, {"op": "publish", "id": f"publish:{self.topics[psm]}:{next(self._ids)}",
                                "topic": self.topics[psm], "msg": wrench_msg(force.force_mtm)})
            self.stats["sent"] += 1
            if force.reason != "active":
                self.stats["sent_zero"] += 1
        self.last = pair
        return True

    # ------------------------------------------------------------------ connection (roslibpy's thread)
    def _write(self, proto: Any, op: dict[str, Any]) -> None:
        import roslibpy

        proto.send_ros_message(roslibpy.Message(op))

    def _on_ready(self, proto: Any) -> None:
        with self._cv:
            if proto is self._proto:
                return
        for psm, topic in self.topics.items():
            self._write(proto, {"op": "advertise", "id": f"advertise:{topic}", "type": WRENCH_TYPE, "topic": topic,
                                "latch": False, "queue_size": 1})
        for psm in (1, 2):
            flag = self.cfg.orientation_topic_for(psm)
            if flag:
                self._write(proto, {"op": "advertise", "id": f"advertise:{flag}", "type": BOOL_TYPE, "topic": flag,
                                    "latch": True, "queue_size": 1})
                self._write(proto, {"op": "publish", "id": f"publish:{flag}", "topic": flag, "msg": {"data": True},
                                    "latch": True})
        with self._cv:
            self._proto = proto
            self.stats["connects"] += 1
            self._cv.notify_all()
        log.info("haptics: connected to %s; forces on %s", self.url, ", ".join(self.topics.values()))

    def _on_close(self, _proto: Any) -> None:
        with self._cv:
            self._proto = None
            self._cv.notify_all()
        if not self._stop:
            log.warning("haptics: connection to %s lost: forces dropped until it is back", self.url)

    def status(self) -> dict[str, Any]:
        lat = sorted(self.latency_s)
        return {
            "url": self.url, "connected": self.connected, "topics": list(self.topics.values()),
            "last": [{"reason": f.reason, "force_n": round(f.magnitude_n, 3)} for f in self.last],
            "latency_ms_p50": round(lat[len(lat) // 2] * 1e3, 2) if lat else None, **self.stats,
        }


def haptic_modality_problem(modality: str, publisher: "HapticsPublisher | None") -> str | None:
    """Why a study session in ``modality`` cannot start now, or None: the Haptic modalities need a publisher
    (``[haptics] enabled``) that is connected and whose gates (other than the modality) let forces through."""
    if modality not in HAPTIC:
        return None
    if publisher is None:
        return (f"the {modality} modality needs the force output: set [haptics] enabled = true and restart "
                "safear serve (docs/haptics.md)")
    if not publisher.connected:
        return f"the {modality} modality needs the force output, but rosbridge {publisher.url} is not connected"
    why = publisher.gate()
    if why is not None:
        return f"the {modality} modality needs the force output, which is off now: {why}"
    return None


def haptics_url(cfg: Any, source: str | None) -> str:
    """``[haptics] rosbridge_url``, else the URL of a ``rosbridge:`` source spec; ``HapticsError`` otherwise."""
    url = cfg.haptics.rosbridge_url
    if url:
        return url
    kind, _, arg = (source or "").partition(":")
    if kind == "rosbridge" and arg:
        return arg
    raise HapticsError("[haptics] enabled needs the dVRK's rosbridge: set [haptics] rosbridge_url = \"ws://HOST:9090\" "
                       f"or serve from --source rosbridge:ws://HOST:9090 (source is {source!r})")


def attach_haptics(loop: Any, cfg: Any, *, source: str | None) -> HapticsPublisher | None:
    """``safear serve``: when ``[haptics] enabled = true``, a connected ``HapticsPublisher`` fed by the loop
    (``add_context_listener``, and ``add_result_hook``: each frame's commanded forces go into
    ``FrameResult.fixture`` before it is published, so the telemetry and the study sample carry them), gated by
    the study modality and (``live_only``) by the source being a live rosbridge; a watchdog trip is logged into
    the study session (``haptics_watchdog``). The caller closes it when the loop stops. None when disabled (the
    frames then record zero force, "disabled"); ``HapticsError`` without a usable URL."""
    hook = getattr(loop, "add_result_hook", None)
    if not cfg.haptics.enabled:
        if hook is not None:  # the record says so: no force output, no force felt (docs/haptics.md)
            hook(no_force_output(cfg.haptics), name="haptics")
        return None
    gates = [modality_gate(loop.sessions)] + ([source_gate(loop)] if cfg.haptics.live_only else [])
    sessions = loop.sessions

    def watchdog_event(stall_s: float) -> None:
        sessions.log_event("haptics_watchdog", {"stall_ms": round(stall_s * 1e3, 1)})

    pub = HapticsPublisher(cfg.haptics, haptics_url(cfg, source), gate=all_gates(*gates), on_watchdog=watchdog_event)
    loop.add_context_listener(pub.set_context)
    # Synchronously, before the frame is published: the telemetry and the study sample of a frame carry the
    # force commanded for it (and the wrench goes out without an observer thread's hop).
    loop.add_result_hook(pub.annotate, name="haptics")
    return pub


def no_force_output(cfg: HapticsConfig) -> Callable[[FrameResult], None]:
    """The result hook of a console without force output: every frame records zero force, "disabled"."""
    zero = FixtureForce(reason="disabled")
    masters = (cfg.master(1), cfg.master(2))

    def annotate(result: FrameResult) -> None:
        result.fixture = (commanded_force(zero, masters[0]), commanded_force(zero, masters[1]))

    return annotate
