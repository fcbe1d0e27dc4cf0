"""Time to contact and the warning state (pipeline/distance/contact.py) on hand-made distance traces."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from pipeline.distance.contact import (
    ContactConfig, ContactMonitor, ContactPredictor, DistanceKalman, NoiseEstimate, predict_trace,
)
from pipeline.evaluation.contact_eval import PREVIOUS_RULE
from pipeline.types import InstrumentDistance

CFG = ContactConfig()


def _irregular_stamps(n: int, fps: float = 30.0, seed: int = 0) -> np.ndarray:
    """30 Hz with dropped frames (one interval in five is doubled or tripled): dt comes from the stamps."""
    rng = np.random.default_rng(seed)
    steps = rng.choice([1, 1, 1, 2, 3], size=n)
    return np.cumsum(steps) / fps


class TestConstantVelocity:
    def test_ttc_exact_on_a_constant_velocity_approach(self):
        t = _irregular_stamps(60)
        t = t - t[0]
        speed = 0.04  # m/s closing
        d = 0.08 - speed * t
        t, d = t[d > 0], d[d > 0]
        states = predict_trace(t, d, CFG)
        assert states[0].ttc_s is None  # one sample: no rate yet
        for ti, di, s in zip(t[1:], d[1:], states[1:]):
            assert s.closing_mps == pytest.approx(speed, rel=1e-9)  # two-point start: exact from sample 2
            if ti > 0.3:  # TTC is withheld only while the rate's uncertainty is above the gate
                assert s.ttc_s == pytest.approx(di / speed, rel=1e-9)

    def test_ttc_rule_fires_t_warn_before_contact(self):
        fps, speed = 30.0, 0.04
        t = np.arange(0, 1.5, 1 / fps)
        d = 0.06 - speed * t  # contact (d = 0) at 1.5 s
        # the TTC rule itself (no warn zone): on t_warn_s before contact
        states = predict_trace(t, d, CFG.model_copy(update={"warn_zone_m": 1.0}))
        first = next(i for i, s in enumerate(states) if s.warning)
        assert states[first].reason == "ttc"
        assert 1.5 - t[first] == pytest.approx(CFG.t_warn_s, abs=1 / fps)
        # with the default warn zone (1.1 cm) it comes on at the zone's edge, confirmed on the next frame
        # (ttc_confirm_frames = 2): 0.275 s - 1 frame before contact at 4 cm/s (changed with the zone,
        # docs/contact.md: far from the vessel a fast move is not yet a warning)
        assert CFG.ttc_confirm_frames == 2
        states = predict_trace(t, d, CFG)
        first = next(i for i, s in enumerate(states) if s.warning)
        assert states[first].reason == "ttc" and d[first - 1] < CFG.warn_zone_m <= d[first - 2]
        assert 1.5 - t[first] == pytest.approx(CFG.warn_zone_m / speed - 1 / fps, abs=1 / fps)
        # the distance-only rule (d < 5 mm) would come on only 0.125 s before contact
        assert 1.5 - t[np.flatnonzero(d < CFG.danger_m)[0]] < 0.13

    def test_moving_away_has_no_ttc(self):
        t = np.arange(0, 1, 1 / 30)
        states = predict_trace(t, 0.01 + 0.01 * t, CFG)
        assert all(s.ttc_s is None and s.level == "clear" for s in states[1:])


class TestNoise:
    def test_noisy_approach_is_filtered(self):
        rng = np.random.default_rng(1)
        fps, speed = 30.0, 0.02
        t = np.arange(0, 1.5, 1 / fps)
        truth = 0.05 - speed * t
        d = truth + rng.normal(0, 0.0008, t.size)  # registration jitter, 0.8 mm
        states = predict_trace(t, d, CFG)
        late = slice(int(0.7 * fps), None)  # after the filter has settled
        closing = np.array([s.closing_mps for s in states])[late]
        raw = -np.diff(d)[late.start - 1:] * fps
        assert np.median(np.abs(closing - speed)) < 0.3 * speed
        assert np.std(closing - speed) < 0.3 * np.std(raw - speed)  # finite differences: ~3.4 cm/s of noise
        ttc = np.array([s.ttc_s for s in states], dtype=float)[late]
        true_ttc = truth[late] / speed
        assert np.nanmedian(np.abs(ttc - true_ttc) / true_ttc) < 0.2

    def test_hover_just_above_danger_does_not_flicker(self):
        rng = np.random.default_rng(2)
        fps = 30.0
        t = np.arange(0, 30, 1 / fps)
        d = CFG.danger_m + 0.001 + rng.normal(0, 0.0006, t.size)  # 6 mm +- 0.6 mm for 30 s
        warn = np.array([s.warning for s in predict_trace(t, d, CFG)])
        switches = int(np.abs(np.diff(warn.astype(int))).sum())
        raw_switches = int(np.abs(np.diff((d < CFG.danger_m).astype(int))).sum())
        assert raw_switches > 40  # the frame-by-frame rule flickers
        # At most two warnings in 30 s, both from the distance rule (a 1.7-sigma hover dips under 5 mm). Was at
        # most one with the fixed 0.8 mm measurement noise; the filter now follows the noise it measures
        # (adaptive_noise), smooths less, and one more dip reaches 5 mm (docs/contact.md, "False alarms").
        assert switches <= 4, switches
        # (a dip under 5 mm holds the warning until 7 mm: conservative, but one warning, not a flicker)
        assert warn.mean() < 0.2


class TestStates:
    def test_unknown_and_stale_are_no_data_never_clear(self):
        p = ContactPredictor(CFG)
        assert p.update(0.0, 0.03).level == "clear"
        s = p.update(0.033, float("nan"))
        assert (s.level, s.reason, s.ttc_s) == ("no_data", "unknown", None) and np.isnan(s.distance_m)
        s = p.update(0.066, 0.03, fresh=False)
        assert (s.level, s.reason) == ("no_data", "stale")

    def test_a_long_gap_restarts_the_filter(self):
        p = ContactPredictor(CFG)
        for k in range(10):
            p.update(k / 30, 0.03 - 0.02 * k / 30)
        s = p.update(10 / 30 + CFG.max_gap_s + 0.1, 0.02)
        assert s.ttc_s is None and np.isnan(s.closing_mps)  # no rate across the gap: one sample since restart
        t0 = 10 / 30 + CFG.max_gap_s + 0.1
        s = p.update(t0 + 1 / 30, 0.02 - 0.02 / 30)
        assert s.closing_mps == pytest.approx(0.02)  # the rate comes from the samples after the gap only

    def test_hysteresis_release_needs_margin_and_hold(self):
        p = ContactPredictor(CFG.model_copy(update={"t_warn_s": 0.0, "t_release_s": 0.0}))
        t = 0.0
        for _ in range(3):
            s = p.update(t, 0.004)
            t += 1 / 30
        assert s.warning and s.reason == "distance"
        # back to 6 mm (above danger_m, under danger_m + margin = 7 mm): still warning
        for _ in range(30):
            s = p.update(t, 0.006)
            t += 1 / 30
        assert s.warning and s.reason == "hold"

    def test_hold_time_keeps_a_short_warning_on(self):
        cfg = CFG.model_copy(update={"t_warn_s": 0.0, "t_release_s": 0.0, "min_hold_s": 0.5})
        p = ContactPredictor(cfg)
        p.update(0.0, 0.02)
        p.update(1 / 30, 0.02)
        p.kf.reset()  # jump the filter straight to the new distance (no rate, no lag)
        assert p.update(2 / 30, 0.004).warning
        p.kf.reset()
        states = [p.update(k / 30, 0.02) for k in range(3, 30)]
        first_clear = next(k for k, s in zip(range(3, 30), states) if not s.warning)
        assert (first_clear - 2) / 30 == pytest.approx(0.5, abs=1 / 30 + 1e-9)

    def test_config_rejects_release_before_warn(self):
        with pytest.raises(ValidationError, match="t_release_s"):
            ContactConfig(t_warn_s=1.0, t_release_s=0.5)


def test_kinematic_rate_sharpens_the_closing_speed():
    """The tip moves straight at the vessel at 2 cm/s; the distance carries 0.8 mm of jitter. With the
    kinematic rate the closing speed settles at once; from the distance alone it is noisier."""
    rng = np.random.default_rng(3)
    fps, speed = 30.0, 0.02
    errors = {}
    for use in (True, False):
        mon = ContactMonitor(CFG.model_copy(update={"use_kinematics": use, "kinematic_sigma_m": 0.00005}))
        err = []
        for k in range(30):
            t = k / fps
            tip = np.array([0.0, 0.0, 0.05 - speed * t]) + rng.normal(0, 0.00005, 3)
            d = InstrumentDistance(distance_m=0.05 - speed * t - 0.004 + rng.normal(0, 0.0008),
                                   point_on_instrument_ecm=tip - [0, 0, 0.004], point_on_vessel_ecm=np.zeros(3),
                                   tip_ecm=tip, rcm_ecm=np.array([0.0, 0.0, 0.15]))
            s, _ = mon(t, d, InstrumentDistance())
            if k >= 5:
                err.append(s.closing_mps - speed)
        errors[use] = float(np.sqrt(np.mean(np.square(err))))
    assert errors[True] < 0.6 * errors[False], errors
    assert errors[True] < 0.005


def test_monitor_pairs_psm1_and_psm2():
    mon = ContactMonitor(CFG)
    a, b = mon(0.0, InstrumentDistance(distance_m=0.003), InstrumentDistance())
    assert a.warning and a.reason == "distance" and b.level == "no_data"
    a, b = mon(0.033, InstrumentDistance(distance_m=0.003), InstrumentDistance(distance_m=0.02), fresh=False)
    assert a.level == b.level == "no_data"


def _min_jerk_stop(d0: float, d1: float, move_s: float, *, dwell_s: float = 1.0, fps: float = 30.0):
    """(t, d): a minimum-jerk move of the distance from d0 to d1 in move_s (the dwell scenario's descent), then
    a dwell at d1."""
    t = np.arange(0, move_s + dwell_s, 1 / fps)
    tau = np.clip(t / move_s, 0, 1)
    return t, d0 + (d1 - d0) * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)


class TestWarnZone:
    """The TTC rule warns only under warn_zone_m (1 cm): a fast move that stops well short of the vessel is not a
    coming contact. The rule before the zone (warn_zone_m = 1 m) warned at every such move."""

    def test_fast_move_that_stops_at_12_mm_does_not_warn(self):
        t, d = _min_jerk_stop(0.040, 0.012, 1.0)  # peak 52 mm/s, stops 12 mm from the vessel
        assert not any(s.warning for s in predict_trace(t, d, CFG))
        old = predict_trace(t, d, CFG.model_copy(update={**PREVIOUS_RULE, "warn_zone_m": 1.0}))
        assert any(s.warning and s.reason == "ttc" for s in old)  # the rule before the zone: a false alarm

    def test_steady_approach_into_contact_warns_150_ms_ahead(self):
        fps, speed = 30.0, 0.02
        t = np.arange(0, 2.0, 1 / fps)
        d = 0.03 - speed * t  # 2 cm/s, under danger_m (5 mm) from 1.25 s
        onset = t[np.flatnonzero(d < CFG.danger_m)[0]]
        states = predict_trace(t, d, CFG)
        first = next(i for i, s in enumerate(states) if s.warning)
        assert states[first].reason == "ttc"
        # TTC under 0.4 s from 8 mm (150 ms before the 5 mm onset), confirmed one frame later: 133 ms ahead
        assert onset - t[first] >= 0.12
        assert all(s.warning for s in states[first:])
        # the previous rule (0.5 s horizon, 1 cm zone, no confirmation) entered the zone 250 ms ahead
        prev = predict_trace(t, d, CFG.model_copy(update=PREVIOUS_RULE))
        assert onset - t[next(i for i, s in enumerate(prev) if s.warning)] >= 0.15


class TestAccelerationModel:
    """motion_model = "acceleration": state [d, v, a]; the TTC sees braking."""

    ACC = CFG.model_copy(update={"motion_model": "acceleration"})

    def test_constant_velocity_trace_is_exact(self):
        t = np.arange(0, 1, 1 / 30)
        states = predict_trace(t, 0.05 - 0.03 * t, self.ACC)
        assert all(s.closing_mps == pytest.approx(0.03, rel=1e-9) for s in states[1:])

    def test_braking_to_a_stop_at_7_mm_does_not_warn(self):
        t, d = _min_jerk_stop(0.0195, 0.0075, 0.8)  # the dwell scenario's near miss: 12 mm in 0.8 s, 28 mm/s peak
        # on a precise distance (measurement noise 0.3 mm) the braking is seen in time: no warning ...
        acc = self.ACC.model_copy(update={"distance_sigma_m": 0.0003})
        assert not any(s.warning for s in predict_trace(t, d, acc))
        # ... where the previous constant-velocity TTC rule warns, with or without the zone (the stop is
        # inside it); today's (0.4 s horizon, confirmed on two frames) does not on this noise-free trace
        prev = CFG.model_copy(update=PREVIOUS_RULE)
        assert any(s.warning for s in predict_trace(t, d, prev.model_copy(update={"warn_zone_m": 1.0})))
        assert any(s.warning for s in predict_trace(t, d, prev))
        assert not any(s.warning for s in predict_trace(t, d, CFG))
        # with a fixed 0.8 mm the acceleration lags and it warns too (docs/contact.md: not the default)
        slow = self.ACC.model_copy(update={"distance_sigma_m": 0.0008, "adaptive_noise": False})
        assert any(s.warning for s in predict_trace(t, d, slow))

    def test_time_to_reach(self):
        from pipeline.distance.contact import time_to_reach
        assert time_to_reach(0.01, -0.02, 0.0, 0.0) == pytest.approx(0.5)
        assert time_to_reach(0.01, -0.02, 0.04, 0.0) is None        # stops after v^2 / 2a = 5 mm: short of it
        assert time_to_reach(0.01, -0.02, -0.04, 0.0) == pytest.approx((-0.02 + np.sqrt(0.0004 + 0.0008)) / 0.04)
        assert time_to_reach(0.003, -0.01, 0.0, 0.005) == 0.0
        assert time_to_reach(0.01, 0.01, 0.0, 0.0) is None


class TestFalseAlarmTuning:
    """The measured noise, the two-frame confirmation and the 0.4 s horizon (docs/contact.md, "False alarms")."""

    def test_kalman_step_by_hand(self):
        # r = (1 mm)^2, negligible process noise; samples 10 mm at 0 s, 9 mm at 0.1 s -> two-point start:
        # x = [9 mm, -10 mm/s], P = [[r, r/dt], [r/dt, 2 r/dt^2]] = [[1e-6, 1e-5], [1e-5, 2e-4]].
        kf = DistanceKalman(accel_sigma_mps2=1e-9, distance_sigma_m=0.001)
        kf.update_distance(0.010, 0.0)
        kf.predict(0.1)
        kf.update_distance(0.009, 0.1)
        assert kf.x == pytest.approx([0.009, -0.01])
        # predict 0.1 s: x = [8 mm, -10 mm/s]; P00 = 1e-6 + 2 (0.1) 1e-5 + 0.01 (2e-4) = 5e-6, P01 = 3e-5.
        # measure 8.6 mm: S = 5e-6 + 1e-6, K = [5/6, 5 /s], innovation 0.6 mm
        kf.predict(0.1)
        assert kf.P[0, 0] == pytest.approx(5e-6) and kf.P[0, 1] == pytest.approx(3e-5)
        kf.update_distance(0.0086, 0.2)
        assert kf.x[0] == pytest.approx(0.008 + 5 / 6 * 0.0006)  # 8.5 mm
        assert kf.x[1] == pytest.approx(-0.01 + 5 * 0.0006)  # -7 mm/s
        assert kf.P[0, 0] == pytest.approx(5e-6 * 1e-6 / 6e-6)  # (1 - K0) P00

    def test_noise_estimate_residual_by_hand(self):
        est = NoiseEstimate(window=30, prior=0.0005, floor=1e-6)
        for t, d in ((0.0, 0.0), (1.0, 1.0), (3.0, 0.0)):
            est.add(t, d)
        # the middle sample against the line through its neighbours (w = 2/3): 1 - 0 = 1, over
        # sqrt(1 + 4/9 + 1/9) = sqrt(14/9)
        assert list(est._res) == [pytest.approx(1 / np.sqrt(14 / 9))]
        assert est.sigma == 0.0005  # the prior until 5 residuals are in

    def test_noise_estimate_recovers_the_jitter_of_a_moving_distance(self):
        rng = np.random.default_rng(7)
        t = _irregular_stamps(300)
        d = 0.03 - 0.02 * t + 0.003 * np.sin(2 * np.pi * 0.5 * t) + rng.normal(0, 0.0003, t.size)
        est = NoiseEstimate(window=300, prior=0.001, floor=1e-6)
        for ti, di in zip(t, d):
            est.add(ti, di)
        assert est.sigma == pytest.approx(0.0003, rel=0.12)

    def test_hover_inside_the_warn_zone_raises_no_alarm(self):
        """8 mm from the vessel (inside the 1.1 cm zone, above the 7 mm release) with 0.25 mm of jitter and
        0.3 mm / 1.3 Hz tremor for 60 s: no warning, of either rule."""
        rng = np.random.default_rng(11)
        t = np.arange(0, 60, 1 / 30)
        d = 0.008 + 0.0003 * np.sin(2 * np.pi * 1.3 * t) + rng.normal(0, 0.00025, t.size)
        assert not any(s.warning for s in predict_trace(t, d, CFG))

    @pytest.mark.parametrize("seed", range(5))
    def test_noisy_fast_approach_warns_100_ms_ahead(self, seed):
        """Straight at the vessel at 28 mm/s (the dwell scenario's peak) with 0.25 mm of jitter: warned at
        least 100 ms before the true distance goes under 5 mm, and on from then on."""
        rng = np.random.default_rng(seed)
        fps, speed = 30.0, 0.028
        t = np.arange(0, 1.0, 1 / fps)
        truth = 0.025 - speed * t
        states = predict_trace(t, truth + rng.normal(0, 0.00025, t.size), CFG)
        onset = t[np.flatnonzero(truth < CFG.danger_m)[0]]
        first = next(i for i, s in enumerate(states) if s.warning)
        assert onset - t[first] >= 0.1
        assert all(s.warning for s in states[first:])

    def test_one_frame_of_short_ttc_is_not_a_warning(self):
        def spiked(confirm: int):
            p = ContactPredictor(CFG.model_copy(update={"use_kinematics": False, "ttc_confirm_frames": confirm}))
            for k in range(20):
                p.update(k / 30, 0.009)
            p.kf.x[1] = -0.1  # a spike of the closing speed at 9 mm, inside the zone
            return p.update(20 / 30, 0.009)
        s = spiked(2)
        assert s.ttc_s is not None and s.ttc_s < CFG.t_warn_s and not s.warning  # one frame: not yet
        assert spiked(1).warning and spiked(1).reason == "ttc"
