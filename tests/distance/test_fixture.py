"""The forbidden-region force law (pipeline/distance/fixture.py): hand-computed values, direction, frames, zero on
unknown, the configuration's checks, and an approach through the real contact filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from pipeline.distance.contact import ContactConfig, ContactMonitor
from pipeline.types import ContactState
from pipeline.distance.fixture import (
    HapticsConfig,
    VirtualFixture,
    away_direction,
    fixture_force,
    repulsion_n,
    rotation_psm1_from_ecm,
)
from pipeline.geometry.transforms import from_euler
from pipeline.types import FrameResult, InstrumentDistance, RegistrationState, Status

CFG = HapticsConfig(threshold_m=0.01, stiffness_n_per_m=200.0, damping_ns_per_m=5.0, max_force_n=2.0)
R_AXIS = 0.004  # instrument radius, m


def instrument_at(d: float, vessel: np.ndarray, away: np.ndarray) -> InstrumentDistance:
    """An instrument whose axis runs perpendicular to ``away`` at distance d + r from the vessel point."""
    away = np.asarray(away, float) / np.linalg.norm(away)
    side = np.cross(away, [1.0, 0.0, 0.0] if abs(away[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    centre = vessel + away * (d + R_AXIS)
    return InstrumentDistance(
        distance_m=d, source="mesh", mesh_distance_m=d, point_on_instrument_ecm=vessel + away * d,
        point_on_vessel_ecm=vessel.copy(), tip_ecm=centre + 0.01 * side, rcm_ecm=centre - 0.10 * side,
    )


def result(psm1: InstrumentDistance, psm2: InstrumentDistance, *, c1=None, c2=None, status=Status.OK) -> FrameResult:
    return FrameResult(seq=0, stamp_s=0.0, processed_wall_s=0.0, status=status, psm1=psm1, psm2=psm2,
                       registration=RegistrationState(), stage_ms={}, contact_psm1=c1, contact_psm2=c2)


class TestRepulsion:
    @pytest.mark.parametrize("d, v, expected", [
        (0.012, 0.0, 0.0),      # outside the region
        (0.010, 0.5, 0.0),      # on the boundary: nothing, however fast
        (0.006, 0.0, 0.8),      # 200 N/m x 4 mm
        (0.006, 0.04, 1.0),     # + 5 N s/m x 4 cm/s
        (0.006, -0.5, 0.0),     # fast retreat: damper would pull (0.8 - 2.5); clipped at 0, never attracts
        (0.000, 0.0, 2.0),      # touching: 2 N
        (-0.002, 0.0, 2.0),     # penetrating: 2.4 N saturated at 2 N
        (0.009, float("nan"), 0.2),   # unknown closing speed: spring only
        (float("nan"), 0.0, 0.0),     # unknown distance
    ])
    def test_hand_computed(self, d, v, expected):
        assert repulsion_n(d, v, CFG) == pytest.approx(expected, abs=1e-12)

    def test_vectorised_and_bounded(self):
        d = np.linspace(-0.01, 0.03, 401)
        for v in (-1.0, 0.0, 0.05, 5.0):
            f = repulsion_n(d, np.full_like(d, v), CFG)
            assert f.shape == d.shape and f.min() >= 0.0 and f.max() <= CFG.max_force_n
            assert np.all(f[d >= CFG.threshold_m] == 0.0)
        static = repulsion_n(d, np.zeros_like(d), CFG)
        assert np.all(np.diff(static) <= 1e-12), "the spring force must not grow with distance"


class TestDirectionAndFrames:
    def test_direction_points_away_from_vessel_even_when_penetrating(self):
        vessel = np.array([0.01, 0.0, 0.10])
        away = np.array([0.0, -1.0, 0.0])
        for d in (0.005, 0.0, -0.003):  # -3 mm: the capsule surface point is past the vessel surface
            inst = instrument_at(d, vessel, away)
            n = away_direction(inst)
            assert n is not None and np.allclose(n, away, atol=1e-12)
        surface_dir = instrument_at(-0.003, vessel, away).point_on_instrument_ecm - vessel
        assert surface_dir @ away < 0  # the surface point alone would have pulled the wrong way

    def test_no_direction_gives_zero(self):
        inst = InstrumentDistance(distance_m=0.004, source="mesh")
        assert away_direction(inst) is None
        f = fixture_force(0.004, 0.0, None, CFG, R_mtm_ecm=np.eye(3))
        assert f.reason == "no_direction" and f.magnitude_n == 0.0

    def test_frames_hand_hand_and_teleop_rotation(self):
        vessel = np.array([0.0, 0.0, 0.10])
        p1 = instrument_at(0.004, vessel, [0.0, -1.0, 0.0])
        p2 = instrument_at(0.004, vessel + [0.02, 0, 0], [0.0, 0.0, -1.0])
        R_tele2 = from_euler([90.0, 0.0, 0.0])[:3, :3]  # a 90 deg teleop rotation about x for PSM2's master
        cfg = CFG.model_copy(update={"teleop_rotation_psm2": tuple(map(tuple, R_tele2))})
        T_psm2_psm1 = from_euler([0.0, 0.0, 90.0], [0.003, -0.002, 0.001])
        f1, f2 = VirtualFixture(cfg)(result(p1, p2), R_psm1_ecm=rotation_psm1_from_ecm(T_psm2_psm1))
        mag = 200.0 * 0.006
        assert f1.reason == f2.reason == "active"
        assert np.allclose(f1.force_ecm, [0.0, -mag, 0.0])
        # PSM1's master gets the force in the frame PSM1 reports in: R(T_psm2_psm1)^T f_ecm
        assert np.allclose(f1.force_mtm, T_psm2_psm1[:3, :3].T @ [0.0, -mag, 0.0])
        assert np.allclose(T_psm2_psm1[:3, :3] @ f1.force_mtm, f1.force_ecm)  # back into ecm: the same force
        assert np.allclose(f2.force_mtm, R_tele2 @ [0.0, 0.0, -mag])
        assert f1.magnitude_n == pytest.approx(mag)


class TestZeroWhenUntrusted:
    def setup_method(self):
        vessel = np.array([0.0, 0.0, 0.10])
        self.p1 = instrument_at(0.003, vessel, [0.0, -1.0, 0.0])
        self.p2 = instrument_at(0.003, vessel, [0.0, 0.0, -1.0])

    def test_no_data_contact_level(self):
        stale = ContactState(level="no_data", reason="stale")
        ok = ContactState(level="warning", reason="distance", ttc_s=None, distance_m=0.003, closing_mps=0.0)
        f1, f2 = VirtualFixture(CFG)(result(self.p1, self.p2, c1=stale, c2=ok))
        assert f1.reason == "no_data" and f1.magnitude_n == 0.0
        assert f2.reason == "active" and f2.magnitude_n == pytest.approx(1.4)

    def test_unknown_distance(self):
        f1, _ = VirtualFixture(CFG)(result(InstrumentDistance(), self.p2))
        assert f1.reason == "no_data" and f1.magnitude_n == 0.0

    @pytest.mark.parametrize("flag, zero1, zero2", [
        (Status.HAND_EYE_UNCALIBRATED, True, True),
        (Status.HAND_HAND_UNCALIBRATED, True, False),
    ])
    def test_uncalibrated(self, flag, zero1, zero2):
        f1, f2 = VirtualFixture(CFG)(result(self.p1, self.p2, status=flag))
        assert (f1.reason == "uncalibrated") == zero1 and (f1.magnitude_n == 0.0) == zero1
        assert (f2.reason == "uncalibrated") == zero2 and (f2.magnitude_n == 0.0) == zero2


def test_approach_through_the_contact_filter():
    """An instrument closing at 2 cm/s from 3 cm to 2 mm of penetration, 30 Hz, 0.3 mm registration jitter: the
    force is zero outside the region, then spring + damping on the Kalman estimates (closing speed ~2 cm/s,
    +0.1 N), saturated at 2 N; the closing speed keeps its sign while the capsule penetrates."""
    rng = np.random.default_rng(3)
    monitor = ContactMonitor(ContactConfig())
    fixture = VirtualFixture(CFG)
    vessel = np.array([0.0, 0.0, 0.10])
    speed = 0.02
    rows = []
    far = instrument_at(0.05, vessel, [0.0, 0.0, -1.0])
    for i in range(int((0.03 + 0.002) / speed * 30)):
        t = i / 30.0
        d_true = 0.03 - speed * t
        inst = instrument_at(d_true, vessel, [0.0, -1.0, 0.0])  # true kinematics ...
        inst.distance_m += rng.normal(0, 0.0003)  # ... and a registered distance with its jitter
        c1, c2 = monitor(t, inst, far)
        f1, _ = fixture(result(inst, far, c1=c1, c2=c2))
        rows.append((d_true, f1))
    outside = [f for d, f in rows if d > CFG.threshold_m + 0.002]
    assert all(f.magnitude_n == 0.0 for f in outside)
    inside = [(d, f) for d, f in rows if d < CFG.threshold_m - 0.002]
    assert inside and all(f.reason == "active" for _, f in inside)
    assert sum(d < 0 for d, _ in inside) >= 2
    for d, f in inside:
        assert f.magnitude_n <= CFG.max_force_n
        assert np.allclose(f.force_mtm / f.magnitude_n, [0.0, -1.0, 0.0], atol=1e-9)
        # the filter's closing speed (7 mm/s: its measurement noise is now the jitter it measures, 0.3 mm,
        # not a fixed 0.8 mm, so it smooths less; docs/contact.md "False alarms")
        assert f.closing_mps == pytest.approx(speed, abs=0.007)
        static = 200.0 * (CFG.threshold_m - d)
        assert f.magnitude_n == pytest.approx(min(static + 5.0 * speed, 2.0), abs=0.12)


class TestConfig:
    def test_defaults_standard_setup(self):
        cfg = HapticsConfig()
        assert cfg.enabled is False
        assert cfg.wrench_topic(1) == "/MTMR_PSM1/following/mtm/body/servo_cf"
        assert cfg.wrench_topic(2) == "/MTML_PSM2/following/mtm/body/servo_cf"
        assert cfg.orientation_topic_for(1) == "/MTMR/body/set_cf_orientation_absolute"
        assert np.array_equal(cfg.teleop_rotation(1), np.eye(3))

    def test_mapping_is_configurable(self):
        cfg = HapticsConfig(psm1_master="MTML", psm2_master="MTMR", topic="/{mtm}/body/servo_cf")
        assert cfg.wrench_topic(1) == "/MTML/body/servo_cf" and cfg.wrench_topic(2) == "/MTMR/body/servo_cf"

    @pytest.mark.parametrize("kwargs, needle", [
        ({"psm1_master": "MTML"}, "both MTML"),
        ({"teleop_rotation_psm1": ((1, 0, 0), (0, 1, 0), (0, 0, -1))}, "rotation"),
        ({"teleop_rotation_psm2": ((2, 0, 0), (0, 1, 0), (0, 0, 1))}, "rotation"),
        ({"max_force_n": 50.0}, "max_force_n"),
        ({"topic": "MTMR/servo_cf"}, "absolute ROS topic"),
        ({"topic": "/{arm}/servo_cf"}, "absolute ROS topic"),
        ({"rosbridge_url": "http://dvrk:9090"}, "websocket"),
        ({"watchdog_s": 0.0}, "watchdog_s"),
    ])
    def test_rejects(self, kwargs, needle):
        with pytest.raises(ValidationError, match=needle):
            HapticsConfig(**kwargs)

    def test_rotation_from_toml_lists(self):
        R = from_euler([0.0, 30.0, 0.0])[:3, :3]
        cfg = HapticsConfig.model_validate({"teleop_rotation_psm1": R.tolist()})
        assert np.allclose(cfg.teleop_rotation(1), R) and math.isclose(np.linalg.det(cfg.teleop_rotation(1)), 1.0)
