"""The OpenIGTLink server against a pyigtl client: model once per connection, transforms, points and
distances at frame rate, in millimetres (``coordinates = "RAS"`` here: values as SafeAR has them; the LPS
default and its conversion are tested in test_coordinates.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from pipeline.geometry.transforms import from_euler
from pipeline.types import FrameResult, InstrumentDistance, RegistrationState, Status
from server.igtl import (
    POINT_NAMES,
    IgtlConfig,
    IgtlPublisher,
    axis_frame,
    format_distance_mm,
    frame_messages,
    wait_for_clients,
)

V = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.02, 0], [0, 0, 0.03]], float)
F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
T_REG = from_euler([3, -5, 10], [0.01, -0.02, 0.12])


def _result(k: int, *, known: bool = True) -> FrameResult:
    d1 = InstrumentDistance(
        distance_m=0.0123 + 0.0001 * k if known else float("nan"), source="mesh",
        point_on_instrument_ecm=np.array([0.011, 0.0, 0.1]), point_on_vessel_ecm=np.array([0.02, 0.001, 0.1]),
        tip_ecm=np.array([0.01, 0.0, 0.1]), rcm_ecm=np.array([0.05, -0.03, 0.0]),
    )
    return FrameResult(
        seq=k, stamp_s=1_700_000_000.0 + k / 30, processed_wall_s=time.time(),
        status=Status.OK if known else Status.STALE | Status.TRACKING_LOST, psm1=d1, psm2=InstrumentDistance(),
        registration=RegistrationState(T_ecm_preop=T_REG if known else None), stage_ms={},
    )


def test_model_transforms_points_and_distances_at_frame_rate(client_factory):
    with IgtlPublisher(0, V, F, coordinates="RAS") as pub:
        client = client_factory(pub.port)
        assert wait_for_clients(pub)
        model = client.wait_for_message("PreopModel", timeout=3)
        assert model is not None
        assert np.allclose(model.points, V * 1000.0, atol=1e-4)  # mm
        assert np.array_equal(model.triangles, F)

        per_frame = ("PreopToECM", "PSM1ToECM", "ClosestPoints", "PSM1Distance", "PSM2Distance", "SafeARStatus",
                     "PSM1DistanceMm", "PSM2DistanceMm")
        seen: dict[str, set[float]] = {name: set() for name in per_frame}
        k, t0 = 0, time.monotonic()
        next_at = t0
        while time.monotonic() - t0 < 1.5:  # publish at 30 Hz for 1.5 s
            if time.monotonic() >= next_at:
                assert pub.publish(_result(k)) == 1
                k += 1
                next_at += 1 / 30
            for msg in client.get_latest_messages():  # pyigtl keeps the newest message per device
                if msg.device_name in seen:
                    seen[msg.device_name].add(round(msg.timestamp, 4))
            time.sleep(0.003)
        assert k >= 40  # published at 30 Hz
        for name, stamps in seen.items():  # every per-frame device, at frame rate
            assert len(stamps) >= 0.9 * k, f"{name}: {len(stamps)} of {k} frames arrived ({len(stamps) / 1.5:.1f} Hz)"
        assert client.wait_for_message("PreopModel", timeout=0.2) is None  # the model went once per connection
        pub.publish(_result(k))  # one more frame to inspect (the loop consumed the others)

        reg = client.wait_for_message("PreopToECM", timeout=1)
        expected = T_REG.copy()
        expected[:3, 3] *= 1000.0
        assert np.allclose(reg.matrix, expected, atol=1e-4)
        tip = client.wait_for_message("PSM1ToECM", timeout=1)
        assert np.allclose(tip.matrix[:3, 3], [10.0, 0.0, 100.0], atol=1e-4)
        assert np.allclose(tip.matrix[:3, 2], axis_frame(np.array([0.01, 0, 0.1]), np.array([0.05, -0.03, 0]))[:3, 2])
        points = client.wait_for_message("ClosestPoints", timeout=1)
        assert points.names == list(POINT_NAMES)  # always 4 slots; PSM2's are unknown here
        assert np.allclose(points.positions[1], [20.0, 1.0, 100.0], atol=1e-4)
        assert np.all(np.isnan(points.positions[2])) and np.all(np.isnan(points.positions[3]))
        d1 = client.wait_for_message("PSM1Distance", timeout=1)
        assert float(d1.string) == pytest.approx((0.0123 + 0.0001 * k) * 1000, abs=0.01)
        assert client.wait_for_message("PSM2Distance", timeout=1).string == "nan"
        n1 = client.wait_for_message("PSM1DistanceMm", timeout=1)  # the number Slicer can plot
        assert n1.matrix[0, 3] == pytest.approx((0.0123 + 0.0001 * k) * 1000, abs=1e-3)
        assert np.allclose(n1.matrix[:3, :3], np.eye(3)) and np.allclose(n1.matrix[1:3, 3], 0.0)
        assert np.isnan(client.wait_for_message("PSM2DistanceMm", timeout=1).matrix[0, 3])
        assert client.wait_for_message("SafeARStatus", timeout=1).string == "OK"


def test_model_is_sent_again_to_each_new_connection(client_factory):
    with IgtlPublisher(0, V, F) as pub:
        pub.publish(_result(0))
        first = client_factory(pub.port)
        assert first.wait_for_message("PreopModel", timeout=3) is not None
        assert first.wait_for_message("PreopToECM", timeout=2) is not None  # the latest state on connect
        second = client_factory(pub.port)
        assert second.wait_for_message("PreopModel", timeout=3) is not None
        assert wait_for_clients(pub, 2)


def test_unknown_state_and_no_client_never_block():
    msgs = {m.device_name: m for m in frame_messages(_result(0, known=False))}
    assert "PreopToECM" not in msgs and msgs["PSM1Distance"].string == "nan"
    assert msgs["SafeARStatus"].string == "TRACKING_LOST|STALE"
    assert format_distance_mm(0.00456) == "4.56"
    with IgtlPublisher(0, None, None) as pub:
        t = time.monotonic()
        for k in range(100):
            assert pub.publish(_result(k)) == 0
        assert time.monotonic() - t < 1.0


def test_config_defaults():
    cfg = IgtlConfig()
    assert cfg.enabled is False and cfg.port == 18944 and cfg.host == "127.0.0.1"
    assert cfg.coordinates == "LPS" and cfg.overlay_image is False  # Slicer's model files; the image opt-in
    with pytest.raises(ValueError):
        IgtlConfig(port=70000)
    with pytest.raises(ValueError):
        IgtlConfig(coordinates="RAI")
