"""Contact prediction: time to contact (TTC) per instrument and a warning state with hysteresis.

The gauge says how far an instrument is; this stage says how soon it will touch. Per instrument, per frame:

    monitor = ContactMonitor(cfg.contact)
    c1, c2 = monitor(stamp_s, psm1, psm2, fresh=True)   # InstrumentDistance x 2 -> ContactState x 2

Why a filter. The measured distance (``InstrumentDistance.distance_m``) carries the registration's jitter: ICP
moves the registered model by a fraction of a millimetre from frame to frame, so differencing two distances at
30 Hz gives closing speeds with errors of several cm/s, and a raw TTC (d / -dd/dt) would swing from seconds to
infinity and back. A constant-velocity Kalman filter on the closest-point distance (state ``[d, dd/dt]``,
white-acceleration process noise ``accel_sigma_mps2``, distance measurement noise ``distance_sigma_m``) averages
that jitter with a known, tunable lag, and needs nothing but the distance the pipeline already has. Frame
intervals are irregular (dropped camera frames, a slow global registration): every prediction step uses the
dt between the frames' capture stamps, so a long interval widens the uncertainty instead of being mistaken for
one frame. A gap longer than ``max_gap_s`` (or a jump back in time) restarts the filter.

Kinematics. The dVRK's kinematics are far less noisy than a registered distance, and they see the instrument
move before the distance has changed by more than its noise. When the closest points are known, the velocity
of the instrument's closest point (the axis point at the same fraction between RCM and tip, differenced
between frames: ``(1 - s) v_rcm + s v_tip``) projected on the closest-point direction (vessel -> instrument,
unit) is a second measurement of dd/dt, with noise ``sqrt(2) kinematic_sigma_m / dt``. It measures the
instrument's motion only (the vessel is taken as static in ecm between frames); the distance measurement
keeps the filter honest when the tissue moves.

TTC = filtered distance / closing speed, where the closing speed is ``-dd/dt``; reported only while closing
faster than ``min_closing_mps`` and than ``ttc_sigma_gate`` standard deviations of the filtered closing speed
(None otherwise: moving away or hovering has no time to contact, and a closing speed within the filter's own
noise is not evidence of an approach - without that gate a noisy hover near the vessel raises TTC warnings).

Measurement noise. The filter's distance noise is estimated from the distance itself (``NoiseEstimate``: the
MAD of each sample's residual from the line through its neighbours, over the last ``noise_window`` samples;
``adaptive_noise``), ``distance_sigma_m`` until it has 5 residuals. A fixed noise that is too large (it was
0.8 mm; the simulator's pipeline measures 0.2 mm) makes the closing speed lag a braking instrument by several
frames; one too small makes the TTC jumpy on noisier (real) data. The TTC gate (``ttc_sigma_gate``) follows.

Warn zone, horizon, confirmation. The TTC rule warns only while the filtered distance is under ``warn_zone_m``
(1.1 cm), when the TTC is under ``t_warn_s`` (0.4 s), and only once that has held on ``ttc_confirm_frames``
(2) consecutive frames. A constant-velocity TTC cannot tell a fast move that will brake short of the vessel
from one that will not (mid-move both have the same rate and no deceleration yet); what is left to tell them
apart is how close the instrument already is, how soon it would arrive, and whether the prediction survives
the next frame (a near miss starts braking at about the moment it enters the zone). docs/contact.md, "False
alarms": 12 false alarms a minute -> 6 on the dwell scenario's first 300 pipeline frames (6 -> 2 on 900),
8 -> 1 on its true distances, median lead 167 -> 167 ms (300 frames), 167 -> 133 ms (900 frames). ``motion_model = "acceleration"`` (optional, not the default: it flickers
on a noisy hover) filters ``[d, dd/dt, d2d/dt2]`` and takes the TTC from the quadratic (``time_to_reach``),
None when braking to a stop.

Warning state (``ContactState.level``):
- ``"no_data"``: the distance is unknown or stale (``known=False`` / ``fresh=False``): never "clear". The
  filter keeps its state over short gaps but reports nothing from it.
- ``"warning"``: turns on when the filtered distance is under ``danger_m`` or the TTC is under ``t_warn_s``
  within the warn zone on ``ttc_confirm_frames`` consecutive frames; turns off only when the distance is at
  least ``danger_m + release_margin_m`` AND the TTC is None or at least ``t_release_s`` (or the distance is
  outside the zone) AND the warning has lasted ``min_hold_s`` (hysteresis on both thresholds plus a hold
  time, so a hover at the threshold does not flicker).
- ``"clear"``: known, fresh, and not warning.
After NO DATA the warning state starts again from the first fresh distance (on if either rule holds).

Pure: arrays and dataclasses in and out, state only inside the monitor objects. Units: m, s, m/s.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline.types import ContactLevel as Level  # noqa: F401 (re-exported)
from pipeline.types import ContactState, InstrumentDistance  # noqa: F401 (ContactState: the record, in types)



class ContactConfig(BaseModel):
    """``[contact]`` in config.toml: the time-to-contact filter and the warning state's thresholds."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    danger_m: float = Field(0.005, gt=0)
    """Warning on when the filtered distance is under this (the paper's 0.5 cm contact threshold), m."""
    release_margin_m: float = Field(0.002, ge=0)
    """Warning off only once the distance is at least danger_m + this, m (hysteresis)."""
    t_warn_s: float = Field(0.4, ge=0)
    """Warning on when the time to contact is under this, s (0 = distance rule only)."""
    t_release_s: float = Field(0.75, ge=0)
    """Warning off only once the time to contact is None or at least this, s (>= t_warn_s)."""
    min_hold_s: float = Field(0.5, ge=0)
    """A warning lasts at least this long, s."""
    min_closing_mps: float = Field(0.002, ge=0)
    """TTC is reported only while closing faster than this, m/s (slower: hovering, no TTC)."""
    ttc_sigma_gate: float = Field(2.0, ge=0)
    """... and faster than this many standard deviations of the filtered closing speed (noise is not motion)."""
    motion_model: Literal["acceleration", "velocity"] = "velocity"
    """Kalman state: "velocity" = [d, dd/dt] (white acceleration; TTC = d / closing speed), or "acceleration"
    = [d, dd/dt, d2d/dt2] (white jerk; TTC from the quadratic, None when the instrument is braking to a stop
    short of the vessel). Measured in docs/contact.md: "acceleration" has fewer false alarms on the dwell
    scenario but flickers on a noisy hover from the distance alone, so "velocity" is the default."""
    accel_sigma_mps2: float = Field(0.15, gt=0)
    """"velocity" model: process noise, white acceleration of the distance, m/s^2 (instrument manoeuvres);
    "acceleration" model: the prior standard deviation of the acceleration at a (re)start, m/s^2."""
    jerk_sigma_mps3: float = Field(3.0, gt=0)
    """"acceleration" model: process noise, white jerk of the distance, m/s^3 (how fast the instrument can
    change its acceleration: a minimum-jerk reach of 12 mm in 0.8 s peaks at 1.4 m/s^3)."""
    ttc_confirm_frames: int = Field(2, ge=1)
    """The TTC rule warns only once its condition (TTC under t_warn_s inside the warn zone) has held on this
    many consecutive frames (1 = on the first): one noisy closing-speed estimate is not a prediction."""
    warn_zone_m: float = Field(0.011, gt=0)
    """The TTC rule warns only while the filtered distance is under this, m (beyond it, distance only: a fast
    move far from the vessel is not yet a coming contact; the prediction's error grows with the distance)."""
    distance_sigma_m: float = Field(0.0003, gt=0)
    """Kalman measurement noise of the distance (registration jitter), m: the value until the estimate has 5
    residuals (and always, with ``adaptive_noise`` off). Measured on the simulator's pipeline: 0.2 mm
    frame to frame, 0.3 mm about the truth (docs/contact.md)."""
    adaptive_noise: bool = True
    """Estimate the measurement noise from the distance itself: the robust spread (MAD) of each sample's
    residual from the line through its neighbours, over the last ``noise_window`` samples."""
    noise_window: int = Field(30, ge=5)
    """Samples in the noise estimate (30 = 1 s at 30 Hz)."""
    min_distance_sigma_m: float = Field(0.0001, gt=0)
    """Floor of the estimated measurement noise, m (a perfectly smooth distance is not infinitely precise)."""
    use_kinematics: bool = True
    """Also update the filter with the closest point's kinematic velocity along the closest-point direction."""
    kinematic_sigma_m: float = Field(0.0002, gt=0)
    """Noise of one kinematic position (tip/RCM), m; the velocity's noise is sqrt(2) x this / dt."""
    max_gap_s: float = Field(0.5, gt=0)
    """A gap between fresh distances longer than this restarts the filter, s."""

    @model_validator(mode="after")
    def _release_after_warn(self) -> "ContactConfig":
        if self.t_release_s < self.t_warn_s:
            raise ValueError(f"t_release_s ({self.t_release_s}) must be >= t_warn_s ({self.t_warn_s})")
        if self.warn_zone_m < self.danger_m:
            raise ValueError(f"warn_zone_m ({self.warn_zone_m}) must be >= danger_m ({self.danger_m})")
        return self


class DistanceKalman:
    """Kalman filter on one scalar distance, state x = [d (m), dd/dt (m/s)] (``order`` 2, constant velocity,
    white-acceleration noise ``accel_sigma_mps2``) or [d, dd/dt, d2d/dt2 (m/s^2)] (``order`` 3, constant
    acceleration, white-jerk noise ``jerk_sigma_mps3``; the acceleration starts at 0 with prior standard
    deviation ``accel_sigma_mps2``). Discrete white-noise models (piecewise-constant acceleration / jerk).

    Initialised from the first measurement with an unknown rate; the second measurement sets the rate by
    two-point differencing (standard track initiation), so a constant-velocity trace is followed exactly from
    the second sample on (its innovations are zero, whatever the order).
    """

    def __init__(self, *, accel_sigma_mps2: float, distance_sigma_m: float, order: int = 2,
                 jerk_sigma_mps3: float = 1.0) -> None:
        if order not in (2, 3):
            raise ValueError(f"order must be 2 or 3, got {order}")
        self.order = order
        self.q = float(accel_sigma_mps2 if order == 2 else jerk_sigma_mps3) ** 2
        self.a0_var = float(accel_sigma_mps2) ** 2
        self.r = float(distance_sigma_m) ** 2
        self.x = np.zeros(order)
        self.P = np.eye(order)
        self.n = 0
        """Distance updates since the (re)start."""
        self._first: tuple[float, float] | None = None

    def reset(self) -> None:
        self.n = 0
        self._first = None

    def _start(self, d: float, v: float, P2: np.ndarray) -> None:
        self.x = np.zeros(self.order)
        self.x[:2] = (d, v)
        self.P = np.zeros((self.order, self.order))
        self.P[:2, :2] = P2
        if self.order == 3:
            self.P[2, 2] = self.a0_var

    def predict(self, dt: float) -> None:
        if self.n < 2 or dt <= 0:
            return
        if self.order == 2:
            F = np.array([[1.0, dt], [0.0, 1.0]])
            g = np.array([dt**2 / 2, dt])
        else:
            F = np.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
            g = np.array([dt**3 / 6, dt**2 / 2, dt])
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + self.q * np.outer(g, g)

    def update_distance(self, z: float, t: float) -> None:
        if self.n == 0:
            self._first = (t, z)
            self._start(z, 0.0, np.diag([self.r, 1.0]))
        elif self.n == 1:
            t0, z0 = self._first
            dt = t - t0
            if dt <= 0:  # a repeated stamp: it replaces the first sample
                self._first = (t, z)
                self._start(z, 0.0, np.diag([self.r, 1.0]))
                return
            self._start(z, (z - z0) / dt, np.array([[self.r, self.r / dt], [self.r / dt, 2 * self.r / dt**2]]))
        else:
            self._update(self._h(0), z, self.r)
        self.n += 1

    def update_rate(self, z: float, var: float) -> None:
        if self.n >= 1:
            self._update(self._h(1), z, var)

    def _h(self, i: int) -> np.ndarray:
        h = np.zeros(self.order)
        h[i] = 1.0
        return h

    def _update(self, H: np.ndarray, z: float, var: float) -> None:
        S = float(H @ self.P @ H) + var
        K = self.P @ H / S
        self.x = self.x + K * (z - float(H @ self.x))
        self.P = (np.eye(self.order) - np.outer(K, H)) @ self.P
        self.P = 0.5 * (self.P + self.P.T)

    @property
    def accel(self) -> float:
        """Filtered d2d/dt2, m/s^2 (0 for the constant-velocity model)."""
        return float(self.x[2]) if self.order == 3 and self.n >= 2 else 0.0

    @property
    def accel_sigma(self) -> float:
        return math.sqrt(max(float(self.P[2, 2]), 0.0)) if self.order == 3 and self.n >= 2 else 0.0


class NoiseEstimate:
    """The distance's measurement noise, estimated from the distance itself, m.

    Each sample's residual from the straight line through its two neighbours (their stamps may be irregular) is
    ``e_i - (w e_{i-1} + (1 - w) e_{i+1})`` plus a motion term ``~ a dt^2 / 2`` (0.04 mm at 80 mm/s^2 and
    30 Hz: negligible next to the jitter); for white noise of sigma it has variance
    ``sigma^2 (1 + w^2 + (1 - w)^2)``. The estimate is the median absolute normalised residual x 1.4826 (MAD:
    a registration jump or a few outliers do not inflate it) over the last ``window`` residuals, floored at
    ``floor``; ``prior`` until 5 residuals are in. Residuals survive a restart of the filter (the noise is the
    measurement's, not the motion's); the samples they are made from do not (no residual across a gap).
    """

    def __init__(self, *, window: int, prior: float, floor: float) -> None:
        self.prior, self.floor = float(prior), float(floor)
        self._res: deque[float] = deque(maxlen=int(window))
        self._last: deque[tuple[float, float]] = deque(maxlen=3)

    def restart(self) -> None:
        self._last.clear()

    def add(self, t: float, d: float) -> None:
        self._last.append((float(t), float(d)))
        if len(self._last) == 3:
            (t0, d0), (t1, d1), (t2, d2) = self._last
            span = t2 - t0
            if span > 0 and t0 < t1 < t2:
                w = (t2 - t1) / span
                self._res.append((d1 - (w * d0 + (1 - w) * d2)) / math.sqrt(1 + w * w + (1 - w) ** 2))

    @property
    def sigma(self) -> float:
        if len(self._res) < 5:
            return self.prior
        return max(self.floor, 1.4826 * float(np.median(np.abs(self._res))))


def time_to_reach(d: float, rate: float, accel: float, level: float) -> float | None:
    """First time tau >= 0 at which d + rate tau + accel tau^2 / 2 reaches ``level`` (m, m/s, m/s^2 -> s);
    None when it never does (moving away, or braking to a stop short of it)."""
    gap = d - level
    if gap <= 0:
        return 0.0
    disc = rate * rate - 2.0 * accel * gap
    if disc < 0:
        return None  # stops (and turns back) before reaching it
    den = -rate + math.sqrt(disc)  # the smaller root in its cancellation-free form
    return 2.0 * gap / den if den > 0 else None


def _axis_fraction(point: np.ndarray, tip: np.ndarray, rcm: np.ndarray) -> float:
    axis = tip - rcm
    n2 = float(axis @ axis)
    return 0.0 if n2 <= 0 else float(np.clip((point - rcm) @ axis / n2, 0.0, 1.0))


class ContactPredictor:
    """One instrument's filter and warning latch; ``update`` once per frame, in time order."""

    def __init__(self, cfg: ContactConfig) -> None:
        self.cfg = cfg
        self.kf = DistanceKalman(accel_sigma_mps2=cfg.accel_sigma_mps2, distance_sigma_m=cfg.distance_sigma_m,
                                 order=3 if cfg.motion_model == "acceleration" else 2,
                                 jerk_sigma_mps3=cfg.jerk_sigma_mps3)
        self.noise = NoiseEstimate(window=cfg.noise_window, prior=cfg.distance_sigma_m,
                                   floor=cfg.min_distance_sigma_m)
        self._t: float | None = None
        """Stamp of the last fresh distance, s."""
        self._kin: tuple[float, np.ndarray, np.ndarray] | None = None
        """(stamp, tip, rcm) of the last known kinematics."""
        self._on_since: float | None = None
        self._ttc_run = 0
        """Consecutive frames on which the TTC rule's condition has held."""

    def reset(self) -> None:
        self.kf.reset()
        self.noise.restart()
        self._t = None
        self._kin = None
        self._on_since = None
        self._ttc_run = 0

    def update(
        self,
        stamp_s: float,
        distance_m: float,
        *,
        fresh: bool = True,
        point_on_instrument: np.ndarray | None = None,
        point_on_vessel: np.ndarray | None = None,
        tip: np.ndarray | None = None,
        rcm: np.ndarray | None = None,
    ) -> ContactState:
        """One frame. ``distance_m`` NaN = unknown; ``fresh=False`` = the frame's inputs are stale or missing.

        Args:
            stamp_s: capture time, s (source clock).
            point_on_instrument, point_on_vessel, tip, rcm: (3,) m, ecm, from the distance stage (optional;
                they give the kinematic rate measurement).
        """
        cfg = self.cfg
        known = bool(np.isfinite(distance_m)) and fresh
        if not known:
            self._on_since = None
            self._ttc_run = 0
            self._kin = None
            return ContactState(level="no_data", reason="stale" if not fresh else "unknown")
        t = float(stamp_s)
        dt = 0.0 if self._t is None else t - self._t
        if self._t is None or dt < 0.0 or dt > cfg.max_gap_s:
            self.kf.reset()  # first sample, a long gap or time going backwards: start again
            self.noise.restart()
            self._kin = None
            dt = 0.0
        if cfg.adaptive_noise:
            self.noise.add(t, float(distance_m))
            self.kf.r = self.noise.sigma ** 2
        self.kf.predict(dt)
        self.kf.update_distance(float(distance_m), t)
        self._t = t
        if cfg.use_kinematics:
            self._kinematic_rate(t, point_on_instrument, point_on_vessel, tip, rcm)

        d_f, rate = float(self.kf.x[0]), float(self.kf.x[1])
        closing = -rate if self.kf.n >= 2 else float("nan")
        ttc = None
        sigma = math.sqrt(max(float(self.kf.P[1, 1]), 0.0))
        if math.isfinite(closing) and closing > max(cfg.min_closing_mps, cfg.ttc_sigma_gate * sigma):
            ttc = time_to_reach(d_f, rate, self.kf.accel, 0.0)  # None: predicted to stop short of the vessel

        by_distance = d_f < cfg.danger_m
        predicted = ttc is not None and ttc < cfg.t_warn_s and d_f < cfg.warn_zone_m
        self._ttc_run = self._ttc_run + 1 if predicted else 0
        by_ttc = self._ttc_run >= cfg.ttc_confirm_frames
        if by_distance or by_ttc:
            if self._on_since is None:
                self._on_since = t
            return ContactState("warning", "distance" if by_distance else "ttc", ttc, d_f, closing)
        if self._on_since is not None:
            released = (d_f >= cfg.danger_m + cfg.release_margin_m
                        and (ttc is None or ttc >= cfg.t_release_s or d_f >= cfg.warn_zone_m)
                        and t - self._on_since >= cfg.min_hold_s)
            if not released:
                return ContactState("warning", "hold", ttc, d_f, closing)
            self._on_since = None
        return ContactState("clear", "", ttc, d_f, closing)

    def _kinematic_rate(self, t, p_inst, p_vessel, tip, rcm) -> None:
        if tip is None or rcm is None:
            self._kin = None
            return
        tip = np.asarray(tip, float).reshape(3)
        rcm = np.asarray(rcm, float).reshape(3)
        prev, self._kin = self._kin, (t, tip, rcm)
        if prev is None or p_inst is None or p_vessel is None:
            return
        t0, tip0, rcm0 = prev
        dt = t - t0
        if not (0.0 < dt <= self.cfg.max_gap_s):
            return
        p_inst = np.asarray(p_inst, float).reshape(3)
        s = _axis_fraction(p_inst, tip, rcm)
        # Vessel -> closest AXIS point: the surface point crosses the vessel surface when the capsule
        # penetrates, and its direction (hence the rate's sign) would flip.
        normal = rcm + s * (tip - rcm) - np.asarray(p_vessel, float).reshape(3)
        norm = float(np.linalg.norm(normal))
        if not (norm > 1e-6 and np.all(np.isfinite(normal))):
            return  # axis on the vessel: no direction
        v = ((1 - s) * (rcm - rcm0) + s * (tip - tip0)) / dt
        var = 2.0 * (self.cfg.kinematic_sigma_m / dt) ** 2
        self.kf.update_rate(float(v @ normal / norm), var)


class ContactMonitor:
    """Both instruments' predictors (PSM1, PSM2); call once per frame, in order."""

    def __init__(self, cfg: ContactConfig) -> None:
        self.cfg = cfg
        self.psm1 = ContactPredictor(cfg)
        self.psm2 = ContactPredictor(cfg)

    def __call__(
        self, stamp_s: float, psm1: InstrumentDistance, psm2: InstrumentDistance, *, fresh: bool = True
    ) -> tuple[ContactState, ContactState]:
        """(PSM1, PSM2) states. ``fresh=False``: the frame's inputs are stale or missing (NO DATA for both)."""
        return tuple(
            pred.update(stamp_s, d.distance_m, fresh=fresh, point_on_instrument=d.point_on_instrument_ecm,
                        point_on_vessel=d.point_on_vessel_ecm, tip=d.tip_ecm, rcm=d.rcm_ecm)
            for pred, d in ((self.psm1, psm1), (self.psm2, psm2))
        )


def predict_trace(
    t: np.ndarray, d: np.ndarray, cfg: ContactConfig, *, fresh: np.ndarray | None = None
) -> list[ContactState]:
    """One instrument's states over a whole trace (evaluation and tests): (N,) s stamps, (N,) m distances
    (NaN unknown), optional (N,) bool freshness; distances only (no kinematic rate)."""
    t = np.asarray(t, float)
    d = np.asarray(d, float)
    if t.shape != d.shape or t.ndim != 1:
        raise ValueError(f"t and d must be (N,) arrays of the same length, got {t.shape} and {d.shape}")
    ok = np.ones(t.shape, bool) if fresh is None else np.asarray(fresh, bool)
    pred = ContactPredictor(cfg)
    return [pred.update(float(ti), float(di), fresh=bool(fi)) for ti, di, fi in zip(t, d, ok)]
