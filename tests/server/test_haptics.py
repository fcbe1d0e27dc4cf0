"""The virtual fixture over rosbridge (server/haptics.py) against the loopback rosbridge stand-in
(tests/sources/rosbridge_server.py): what reaches the wire, with which sign and frame; zero on stale data, on a
stall (watchdog), outside the haptic modalities, after a disconnect and on shutdown; never above the maximum.
Prints the force-vs-distance curve and the frame-to-wire latency, and saves the curve as a PNG
($SAFEAR_ARTIFACTS, default /tmp)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import SafeARConfig
from pipeline.distance.contact import ContactConfig, ContactMonitor
from pipeline.distance.fixture import HapticsConfig, repulsion_n
from pipeline.geometry.transforms import from_euler
from pipeline.types import FrameResult, InstrumentDistance, RegistrationState, Status
from server.haptics import (
    HapticsError,
    HapticsPublisher,
    all_gates,
    attach_haptics,
    haptics_url,
    modality_gate,
    source_gate,
)
from tests.sources.rosbridge_server import FakeRosbridge

HCFG = HapticsConfig(enabled=True, threshold_m=0.01, stiffness_n_per_m=200.0, damping_ns_per_m=5.0,
                     max_force_n=2.0, rate_hz=100.0, watchdog_s=0.15)
TOPIC1 = "/MTMR_PSM1/following/mtm/body/servo_cf"
TOPIC2 = "/MTML_PSM2/following/mtm/body/servo_cf"
VESSEL = np.array([0.0, 0.0, 0.10])
AWAY1 = np.array([0.0, -1.0, 0.0])   # PSM1 comes down onto the vessel (ecm y points down): pushed back up
AWAY2 = np.array([0.0, 0.0, -1.0])   # PSM2 comes in along the view axis: pushed back towards the camera
R_AXIS = 0.004
QUIET = os.environ.get("SAFEAR_QUIET_MACHINE") == "1"
"""Only on a quiet machine are the latency bars strict (as the browser tests do, docs/console.md)."""


def instrument_at(d: float, away: np.ndarray, vessel: np.ndarray = VESSEL) -> InstrumentDistance:
    side = np.cross(away, [1.0, 0.0, 0.0] if abs(away[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    centre = vessel + away * (d + R_AXIS)
    return InstrumentDistance(distance_m=d, source="mesh", mesh_distance_m=d, point_on_instrument_ecm=vessel + away * d,
                              point_on_vessel_ecm=vessel.copy(), tip_ecm=centre + 0.01 * side,
                              rcm_ecm=centre - 0.10 * side)


def frame(seq: int, t: float, d1: float, d2: float, monitor: ContactMonitor, *, fresh: bool = True,
          status: Status = Status.OK) -> FrameResult:
    p1, p2 = instrument_at(d1, AWAY1), instrument_at(d2, AWAY2)
    c1, c2 = monitor(t, p1, p2, fresh=fresh)
    return FrameResult(seq=seq, stamp_s=t, processed_wall_s=time.time(), status=status, psm1=p1, psm2=p2,
                       registration=RegistrationState(), stage_ms={}, contact_psm1=c1, contact_psm2=c2)


def wrenches(bridge: FakeRosbridge, topic: str, after: float = 0.0) -> list[tuple[float, np.ndarray]]:
    out = []
    for t, op in list(bridge.received):
        if t >= after and op.get("op") == "publish" and op.get("topic") == topic:
            f = op["msg"]["wrench"]["force"]
            out.append((t, np.array([f["x"], f["y"], f["z"]])))
    return out


def wait_for(pred, timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return False


@pytest.fixture
def bridge():
    server = FakeRosbridge(fps=5.0, kin_hz=10.0)  # images and poses are not used here: keep it quiet
    server.start()
    yield server
    server.stop()


@pytest.fixture
def pub(bridge):
    p = HapticsPublisher(HCFG, f"ws://127.0.0.1:{bridge.port}", reconnect_min_s=0.2, reconnect_max_s=0.5)
    assert p.wait_connected(5.0), "no connection to the loopback rosbridge"
    yield p
    p.close()


def test_advertises_topics_and_absolute_orientation(bridge, pub):
    assert wait_for(lambda: sum(op.get("op") == "publish" and op.get("topic", "").endswith("absolute")
                                for _, op in bridge.received) >= 2)
    ops = [op for _, op in bridge.received]
    adv = {op["topic"]: op["type"] for op in ops if op.get("op") == "advertise"}
    assert adv[TOPIC1] == adv[TOPIC2] == "geometry_msgs/WrenchStamped"
    assert adv["/MTMR/body/set_cf_orientation_absolute"] == adv["/MTML/body/set_cf_orientation_absolute"] == "std_msgs/Bool"
    flags = [op["msg"] for op in ops if op.get("op") == "publish" and op["topic"].endswith("absolute")]
    assert flags == [{"data": True}, {"data": True}]
    # Before any frame: zeros at the configured rate (the master is never left with an old wrench).
    assert wait_for(lambda: len(wrenches(bridge, TOPIC1)) >= 10)
    assert all(np.all(f == 0.0) for _, f in wrenches(bridge, TOPIC1))


def test_approach_sign_frame_max_and_curve(bridge, pub, capsys):
    """Both instruments approach at 2 cm/s from 2.5 cm to 2 mm beyond contact (30 Hz frames); PSM1 has a
    hand-hand rotation of 90 deg about z. Every wire force: zero outside 1 cm, away from the vessel in the
    master's frame, at most 2 N; its magnitude follows the law on the filter's estimates."""

    class Ctx:
        class calibration:  # noqa: N801 - stands for a StereoCalibration
            T_psm2_psm1 = from_euler([0.0, 0.0, 90.0], [0.003, -0.002, 0.001])

    pub.set_context(Ctx)
    R1 = Ctx.calibration.T_psm2_psm1[:3, :3].T  # ecm -> PSM1's reported frame
    monitor = ContactMonitor(ContactConfig())
    speed, fps = 0.02, 30.0
    rows = []
    t0 = time.monotonic()
    n = int((0.025 + 0.002) / speed * fps)
    for i in range(n):
        t = i / fps
        d = 0.025 - speed * t
        res = frame(i, t, d, d, monitor)
        sent_after = time.monotonic()
        pub.observe(res)
        expected = pub.fixture(res, R_psm1_ecm=R1)
        assert wait_for(lambda: any(np.allclose(f, expected[0].force_mtm, atol=1e-12)
                                    for _, f in wrenches(bridge, TOPIC1, sent_after)), 1.0), f"frame {i} not on the wire"
        rows.append((d, res.contact_psm1, expected))
        time.sleep(max(0.0, t0 + (i + 1) / fps - time.monotonic()))

    w1, w2 = wrenches(bridge, TOPIC1, t0), wrenches(bridge, TOPIC2, t0)
    assert max(np.linalg.norm(f) for _, f in w1 + w2) <= HCFG.max_force_n + 1e-12
    for d, contact, (f1, f2) in rows:
        if d >= HCFG.threshold_m + 0.001:
            assert f1.magnitude_n == 0.0 and f2.magnitude_n == 0.0, f"force outside the region at d = {d * 1e3:.1f} mm"
        if d <= HCFG.threshold_m - 0.002:
            assert f1.reason == f2.reason == "active"
            assert np.allclose(f1.force_mtm / f1.magnitude_n, R1 @ AWAY1, atol=1e-9)  # PSM1 reported frame
            assert np.allclose(f1.force_ecm / f1.magnitude_n, AWAY1, atol=1e-9)       # away from the vessel
            assert np.allclose(f2.force_mtm / f2.magnitude_n, AWAY2, atol=1e-9)       # identity teleop rotation
            law = repulsion_n(contact.distance_m, contact.closing_mps, HCFG)
            assert f1.magnitude_n == pytest.approx(law, abs=1e-12)
    # Measured curve: wire force vs true distance, against the static spring and the spring + 2 cm/s damping.
    d_true = np.array([d for d, _, _ in rows])
    f_wire = np.array([f1.magnitude_n for _, _, (f1, _) in rows])
    f_static = repulsion_n(d_true, np.zeros_like(d_true), HCFG)
    f_damped = repulsion_n(d_true, np.full_like(d_true, speed), HCFG)
    inside = d_true < HCFG.threshold_m - 0.002
    err = np.abs(f_wire - f_damped)[inside]
    print(f"\nforce vs distance (approach 2 cm/s, 30 Hz, via rosbridge; {len(w1)} PSM1 wrenches received):")
    for mm in (20, 12, 10, 8, 6, 4, 2, 0, -2):
        i = int(np.argmin(np.abs(d_true * 1e3 - mm)))
        print(f"  d {d_true[i] * 1e3:6.2f} mm  wire {f_wire[i]:.3f} N  spring {f_static[i]:.3f} N  "
              f"spring+damper(2 cm/s) {f_damped[i]:.3f} N")
    print(f"  inside the region: |wire - law at the true distance and speed| median {np.median(err):.3f} N, "
          f"max {err.max():.3f} N; max wire force {max(np.linalg.norm(f) for _, f in w1 + w2):.3f} N")
    assert np.median(err) < 0.1
    _save_curve(d_true, f_wire, f_static, f_damped)


def _save_curve(d, f_wire, f_static, f_damped) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.linspace(-0.003, 0.02, 400)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.plot(grid * 1e3, repulsion_n(grid, np.zeros_like(grid), HCFG), "k--", lw=1, label="law, static (v = 0)")
    ax.plot(grid * 1e3, repulsion_n(grid, np.full_like(grid, 0.02), HCFG), "C1-", lw=1, label="law, closing 2 cm/s")
    ax.plot(d * 1e3, f_wire, "C0o", ms=3, label="on the wire (approach 2 cm/s, Kalman estimates)")
    ax.axvline(HCFG.threshold_m * 1e3, color="grey", lw=0.8)
    ax.text(HCFG.threshold_m * 1e3 + 0.2, 1.8, "threshold", color="grey", fontsize=8)
    ax.set_xlabel("true distance to the vessel (mm)")
    ax.set_ylabel("force on the MTM (N)")
    ax.set_title("Forbidden-region virtual fixture (k 200 N/m, b 5 N s/m, max 2 N)")
    ax.invert_xaxis()
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    out = Path(os.environ.get("SAFEAR_ARTIFACTS", "/tmp")) / "haptics_force_curve.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    print(f"  plot: {out}")
    assert out.stat().st_size > 10_000


def test_frame_to_wire_latency(bridge, pub):
    """Time from a frame result reaching the publisher to its wrench arriving at rosbridge (loopback)."""
    monitor = ContactMonitor(ContactConfig())
    lat = []
    for i in range(60):
        d = 0.008 - 0.00005 * i  # inside the region: every frame has a new force
        res = frame(i, i / 30.0, d, 0.05, monitor)
        expected = pub.fixture(res)[0].force_mtm
        t0 = time.monotonic()
        pub.observe(res)
        assert wait_for(lambda: any(np.allclose(f, expected, atol=1e-12) for _, f in wrenches(bridge, TOPIC1, t0)), 1.0)
        t1 = next(t for t, f in wrenches(bridge, TOPIC1, t0) if np.allclose(f, expected, atol=1e-12))
        lat.append(t1 - t0)
        time.sleep(1 / 30.0)
    lat_ms = np.array(lat) * 1e3
    own = np.array(pub.latency_s) * 1e3
    print(f"\nframe result -> wrench at rosbridge (loopback, 60 frames): p50 {np.median(lat_ms):.2f} ms, "
          f"p95 {np.percentile(lat_ms, 95):.2f} ms, max {lat_ms.max():.2f} ms; "
          f"publisher's own (observe -> socket write) p50 {np.median(own):.2f} ms")
    # Sent on arrival, not at the next 10 ms tick; a loaded machine adds its scheduling delays.
    bar_p50, bar_p95 = (5.0, 20.0) if QUIET else (50.0, 250.0)
    assert np.median(lat_ms) < bar_p50 and np.percentile(lat_ms, 95) < bar_p95
    st = pub.status()
    assert st["connected"] and st["topics"] == [TOPIC1, TOPIC2] and st["latency_ms_p50"] is not None
    assert st["last"][0]["reason"] == "active" and st["last"][1]["reason"] == "outside"


def _active(bridge, pub, monitor, seq: int, t: float) -> float:
    """Push one frame with both instruments 4 mm from the vessel; returns when its force is on the wire."""
    res = frame(seq, t, 0.004, 0.004, monitor)
    expected = pub.fixture(res)[0].force_mtm
    start = time.monotonic()
    pub.observe(res)
    assert np.linalg.norm(expected) > 1.0
    assert wait_for(lambda: any(np.allclose(f, expected) for _, f in wrenches(bridge, TOPIC1, start)))
    return start


def test_zero_on_stale_frame(bridge):
    """A stale frame (the source flagged it) zeroes both masters at once, well before any watchdog (1 s here)."""
    pub = HapticsPublisher(HCFG.model_copy(update={"watchdog_s": 1.0}), f"ws://127.0.0.1:{bridge.port}")
    try:
        assert pub.wait_connected(5.0)
        monitor = ContactMonitor(ContactConfig())
        _active(bridge, pub, monitor, 0, 0.0)
        _active(bridge, pub, monitor, 1, 1 / 30)
        t_stale = time.monotonic()
        pub.observe(frame(2, 2 / 30, 0.004, 0.004, monitor, fresh=False, status=Status.STALE))
        assert wait_for(lambda: any(np.all(f == 0) for _, f in wrenches(bridge, TOPIC1, t_stale))
                        and any(np.all(f == 0) for _, f in wrenches(bridge, TOPIC2, t_stale)), 1.0)
        stale_ms = (next(t for t, f in wrenches(bridge, TOPIC1, t_stale) if np.all(f == 0)) - t_stale) * 1e3
        assert pub.last[0].reason == pub.last[1].reason == "no_data" and pub.stats["watchdog_trips"] == 0
        assert stale_ms < 1000.0
    finally:
        pub.close()
    print(f"\nzero force on the wire {stale_ms:.1f} ms after a stale frame")


def test_zero_on_stall_watchdog_and_on_shutdown(bridge):
    """SafeAR stops delivering frames: zero within watchdog_s (+ one period, + the machine's scheduling delay);
    then forces again, and close(): the last wrench on each topic is zero, then unadvertise, then nothing."""
    pub = HapticsPublisher(HCFG, f"ws://127.0.0.1:{bridge.port}")
    monitor = ContactMonitor(ContactConfig())
    try:
        assert pub.wait_connected(5.0)
        last_frame = _active(bridge, pub, monitor, 0, 0.0)  # observe time of the last frame
        assert wait_for(lambda: pub.last[0].reason == "watchdog", 2.0)

        def first_zero():  # the first zero on the wire after the last pushing wrench
            pushing = [t for t, f in wrenches(bridge, TOPIC1, last_frame) if np.linalg.norm(f) > 0]
            after = pushing[-1] if pushing else last_frame
            return next((t for t, f in wrenches(bridge, TOPIC1, after) if np.all(f == 0)), None)

        assert wait_for(lambda: first_zero() is not None, 1.0)
        t_zero = first_zero()
        stall_ms = (t_zero - last_frame) * 1e3
        slack = 30 if QUIET else 400  # a loaded 2-core machine delays threads by hundreds of ms
        assert HCFG.watchdog_s * 1e3 - 5 <= stall_ms <= (HCFG.watchdog_s + 1 / HCFG.rate_hz) * 1e3 + slack
        assert pub.stats["watchdog_trips"] >= 1
        time.sleep(0.1)
        assert all(np.all(f == 0) for _, f in wrenches(bridge, TOPIC1, t_zero))  # and stays zero
        _active(bridge, pub, monitor, 1, 1 / 30)  # forces again
    finally:
        t_close = time.monotonic()
        pub.close()
    assert wait_for(lambda: sum(op.get("op") == "unadvertise" for t, op in bridge.received if t >= t_close) == 2)
    for topic in (TOPIC1, TOPIC2):
        ops = [op for _, op in bridge.received if op.get("topic") == topic]
        last_pub = [op for op in ops if op["op"] == "publish"][-1]
        assert last_pub["msg"]["wrench"]["force"] == {"x": 0.0, "y": 0.0, "z": 0.0}
        assert ops[-1]["op"] == "unadvertise"
    n_after = len(bridge.received)
    time.sleep(0.1)
    assert len(bridge.received) == n_after, "nothing is sent after close"
    print(f"\nzero force on the wire {stall_ms:.0f} ms after the last frame when SafeAR stalls "
          f"(watchdog {HCFG.watchdog_s * 1e3:.0f} ms); on shutdown a zero wrench on both topics, then unadvertise")


def test_modality_gate_zeroes_control_and_ar(bridge):
    class Sessions:
        modality = None

    sessions = Sessions()
    pub = HapticsPublisher(HCFG, f"ws://127.0.0.1:{bridge.port}", gate=modality_gate(sessions))
    try:
        assert pub.wait_connected(5.0)
        monitor = ContactMonitor(ContactConfig())
        for i, (modality, pushes) in enumerate([(None, True), ("control", False), ("ar", False),
                                                ("haptic", True), ("ar_haptic", True)]):
            sessions.modality = modality
            res = frame(i, i / 30, 0.004, 0.004, monitor)
            pub.observe(res)
            expected = pub.fixture(res)[0].force_mtm if pushes else np.zeros(3)
            # Messages computed before the change may still be in flight: judge those sent from now on.
            assert wait_for(lambda: any(np.allclose(f, expected) for _, f in wrenches(bridge, TOPIC1)), 1.0), modality
            settled = time.monotonic()
            assert wait_for(lambda: len(wrenches(bridge, TOPIC1, settled + 0.02)) >= 2, 1.0)
            assert all(np.allclose(f, expected) for _, f in wrenches(bridge, TOPIC1, settled + 0.02)), modality
            assert (np.linalg.norm(expected) > 1.0) == pushes
            assert pub.last[0].reason == ("active" if pushes else "disabled")
    finally:
        pub.close()


def test_no_replay_of_old_forces_after_a_disconnect(bridge):
    pub = HapticsPublisher(HCFG, f"ws://127.0.0.1:{bridge.port}", reconnect_min_s=0.2, reconnect_max_s=0.4)
    try:
        assert pub.wait_connected(5.0)
        monitor = ContactMonitor(ContactConfig())
        _active(bridge, pub, monitor, 0, 0.0)
        bridge.stop()
        assert wait_for(lambda: not pub.connected, 3.0)
        for i in range(1, 6):  # frames keep coming while the bridge is away: their forces cannot be sent
            pub.observe(frame(i, i / 30, 0.004, 0.004, monitor))
            time.sleep(1 / 30)
        assert pub.stats["dropped_disconnected"] > 0
        time.sleep(HCFG.watchdog_s + 0.05)  # ... and then stop: the newest force is older than the watchdog
        back = time.monotonic()
        bridge.start()
        assert wait_for(lambda: len(wrenches(bridge, TOPIC1, back)) >= 5, 10.0), "no wrench after reconnection"
        adv = [op for t, op in bridge.received if t >= back and op.get("op") == "advertise"]
        assert {op["topic"] for op in adv} >= {TOPIC1, TOPIC2}  # advertised again on the new connection
        assert all(np.all(f == 0) for _, f in wrenches(bridge, TOPIC1, back)), "an old force was replayed"
        assert pub.stats["connects"] == 2
    finally:
        pub.close()


def test_attach_needs_a_rosbridge_url():
    cfg = SafeARConfig().updated({"haptics": {"enabled": True}})
    assert haptics_url(cfg, "rosbridge:ws://dvrk:9090") == "ws://dvrk:9090"
    with pytest.raises(HapticsError, match="rosbridge_url"):
        haptics_url(cfg, "sim")
    assert attach_haptics(object(), SafeARConfig(), source="sim") is None  # disabled: nothing is started
    with pytest.raises(HapticsError, match="websocket"):
        HapticsPublisher(HCFG, "dvrk:9090", connect=False)


def test_console_loop_feeds_the_publisher(bridge):
    """``attach_haptics`` on a real PerceptionLoop (fake source and pipeline): frames reach the wire as forces;
    stopping the loop (SafeAR stalls) brings the watchdog's zero; close sends zero."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from console_fakes import fake_factories

    from server.console.loop import PerceptionLoop

    src_f, _, _ = fake_factories()
    monitor = ContactMonitor(ContactConfig())

    def pipeline_factory(cfg, source):
        def run(f):
            d = 0.004 + 0.002 * np.sin(f.stamp_s)
            return frame(f.seq, f.stamp_s, d, 0.05, monitor)
        run.calibration = None
        return run

    url = f"ws://127.0.0.1:{bridge.port}"
    # live_only (default) would hold a fake source at zero (test_live_only_source_gate); off here.
    cfg = SafeARConfig().updated({"haptics": {"enabled": True, "rosbridge_url": url, "live_only": False}})
    loop = PerceptionLoop(cfg, "fake:30", source_factory=src_f, pipeline_factory=pipeline_factory)
    pub = attach_haptics(loop, cfg, source="fake:30")
    try:
        assert pub.wait_connected(5.0)
        loop.start()
        assert wait_for(lambda: pub.stats["frames"] >= 10, 10.0), "the loop's frames do not reach the publisher"
        assert sum(np.linalg.norm(f) > 0.5 for _, f in wrenches(bridge, TOPIC1)) >= 10
        assert all(np.all(f == 0) for _, f in wrenches(bridge, TOPIC2))  # PSM2 is 5 cm away
        stopped = time.monotonic()
        loop.stop()
        assert wait_for(lambda: any(np.all(f == 0) for _, f in wrenches(bridge, TOPIC1, stopped)), 1.0)
    finally:
        loop.stop()
        pub.close()


def test_live_only_source_gate():
    class Loop:
        source_spec = "rosbridge:ws://dvrk:9090"

        class sessions:  # noqa: N801
            modality = "ar_haptic"

    loop = Loop()
    gate = all_gates(modality_gate(loop.sessions), source_gate(loop))
    assert gate() is None
    for spec in ("sim", "rosbag:/data/run3.bag", "fake:30", None):
        loop.source_spec = spec
        assert gate() is not None and "not live" in gate()
    loop.source_spec = "rosbridge:ws://dvrk:9090"
    loop.sessions.modality = "control"
    assert gate() == "modality control"


def test_command_records_what_is_sent(bridge):
    """``command(result)``: the force the wire carries for the frame, per master, with the state of each: active,
    outside, stale (a stale frame: the law's no_data), no_data (unknown distance), disabled (gate), disconnected."""
    from pipeline.distance.fixture import CommandedForce

    class Sessions:
        modality = None

    sessions = Sessions()
    pub = HapticsPublisher(HCFG, f"ws://127.0.0.1:{bridge.port}", gate=modality_gate(sessions))
    try:
        assert pub.wait_connected(5.0)
        monitor = ContactMonitor(ContactConfig())
        res = frame(0, 0.0, 0.004, 0.05, monitor)
        c1, c2 = pub.command(res)
        assert isinstance(c1, CommandedForce) and (c1.master, c2.master) == ("MTMR", "MTML")
        assert c1.state == "active" and c1.magnitude_n == pytest.approx(200.0 * 0.006, abs=1e-9)
        np.testing.assert_allclose(c1.force_mtm, 1.2 * AWAY1, atol=1e-9)
        assert c2.state == "outside" and c2.magnitude_n == 0.0
        start = time.monotonic()
        assert wait_for(lambda: any(np.allclose(f, c1.force_mtm) for _, f in wrenches(bridge, TOPIC1, start - 1.0)))
        stale = frame(1, 1 / 30, 0.004, 0.004, monitor, fresh=False, status=Status.STALE)
        assert [c.state for c in pub.command(stale)] == ["stale", "stale"]
        unknown = frame(2, 2 / 30, 0.004, 0.004, monitor)
        unknown.psm2 = InstrumentDistance()
        unknown.contact_psm2 = monitor(2 / 30, unknown.psm1, unknown.psm2, fresh=True)[1]
        assert pub.command(unknown)[1].state == "no_data"
        sessions.modality = "ar"
        c1, _ = pub.command(frame(3, 3 / 30, 0.004, 0.004, monitor))
        assert c1.state == "disabled" and c1.magnitude_n == 0.0 and not c1.active
    finally:
        pub.close()
    offline = HapticsPublisher(HCFG, "ws://127.0.0.1:9", connect=False)
    c1, c2 = offline.command(frame(0, 0.0, 0.004, 0.004, ContactMonitor(ContactConfig())))
    assert c1.state == c2.state == "disconnected" and c1.force_mtm is None and np.isnan(c1.magnitude_n)


def test_telemetry_carries_the_commanded_wrench():
    import json

    from pipeline.distance.fixture import CommandedForce
    from server.console.wire import frame_json

    res = frame(0, 0.0, 0.004, 0.05, ContactMonitor(ContactConfig()))
    assert frame_json(res)["haptics"] is None  # no force output consulted
    res.fixture = (CommandedForce("MTMR", np.array([0.0, -1.2, 0.0]), "active"),
                   CommandedForce("MTML", None, "disconnected"))
    doc = json.loads(json.dumps(frame_json(res), allow_nan=False))  # strict JSON
    h = doc["haptics"]
    assert h["psm1"] == {"master": "MTMR", "force_n": [0.0, -1.2, 0.0], "magnitude_n": 1.2, "state": "active",
                         "active": True, "saturated": False}
    assert h["psm2"]["force_n"] is None and h["psm2"]["magnitude_n"] is None and h["psm2"]["state"] == "disconnected"


def test_console_frames_carry_the_force_in_telemetry_and_study_sample(bridge, tmp_path):
    """On a real PerceptionLoop: every published frame's telemetry and study sample hold the force commanded
    for it; a console without force output records zero force, "disabled"; a stall is logged as an event."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from console_fakes import fake_factories

    from server.console.loop import PerceptionLoop
    from server.sessions import SessionManager
    from server.study.recorder import StudyRecorder
    from server.study.store import StudyStore

    src_f, _, _ = fake_factories()
    monitor = ContactMonitor(ContactConfig())

    def pipeline_factory(cfg, source):
        def run(f):
            return frame(f.seq, f.stamp_s, 0.004, 0.05, monitor)
        run.calibration = None
        return run

    url = f"ws://127.0.0.1:{bridge.port}"
    store = StudyStore(f"sqlite:///{tmp_path / 'study.db'}")
    recorder = StudyRecorder(store)
    for enabled in (True, False):
        cfg = SafeARConfig().updated({"haptics": {"enabled": enabled, "rosbridge_url": url, "live_only": False}})
        sessions = SessionManager(recorder)
        loop = PerceptionLoop(cfg, "fake:30", source_factory=src_f, pipeline_factory=pipeline_factory,
                              sessions=sessions)
        pub = attach_haptics(loop, cfg, source="fake:30")
        try:
            assert (pub is not None) == enabled
            if pub is not None:
                assert pub.wait_connected(5.0)
            sid = sessions.start("S01", "haptic" if enabled else "ar", 1, source="fake:30", config_snapshot={}).id
            loop.start()
            assert wait_for(lambda: sessions.frames_recorded >= 10, 10.0)
            h = loop.latest.summary["haptics"]
            if enabled:
                # 200 N/m x 6 mm of penetration (the contact filter's residual speed adds a few mN)
                assert h["psm1"]["state"] == "active" and h["psm1"]["magnitude_n"] == pytest.approx(1.2, abs=5e-3)
                assert h["psm2"]["state"] == "outside"
            else:
                assert h["psm1"]["state"] == h["psm2"]["state"] == "disabled" and h["psm1"]["magnitude_n"] == 0.0
            loop.stop()
            if pub is not None:  # the loop stopped: SafeAR "stalls", the watchdog zeroes and says so
                assert wait_for(lambda: pub.stats["watchdog_trips"] >= 1, 2.0)
            sessions.stop()
        finally:
            loop.stop()
            if pub is not None:
                pub.close()
        df = store.table_frame("samples", session_id=sid)
        assert len(df) >= 10
        if enabled:
            assert (df["psm1_force_state"] == "active").all()
            assert df["psm1_force_n"].to_numpy() == pytest.approx(1.2, abs=5e-3)
            # Along AWAY1, in the frame PSM1 reports in (the fake source's hand-hand rotation), as on the wire.
            R = np.eye(3) if pub._R_psm1_ecm is None else pub._R_psm1_ecm
            vec = df[["psm1_force_x", "psm1_force_y", "psm1_force_z"]].to_numpy()
            np.testing.assert_allclose(vec, df["psm1_force_n"].to_numpy()[:, None] * (R @ AWAY1)[None], atol=1e-9)
            assert (df["psm2_force_state"] == "outside").all() and (df["psm2_force_n"] == 0.0).all()
            assert [e["kind"] for e in store.session_events(sid)].count("haptics_watchdog") == 1
        else:
            assert (df["psm1_force_state"] == "disabled").all() and (df["psm1_force_n"] == 0.0).all()
    recorder.close()
    store.close()
