"""Forbidden-region virtual fixture: the repulsive force each master (MTM) feels near the vessel.

The paper's planned next step ("virtual fixtures based on the dVRK platform ... compare ... visual feedback and
force feedback"). Per instrument, per frame, from what the distance and contact stages already know:

    fixture = VirtualFixture(cfg.haptics)
    f1, f2 = fixture(result, R_psm1_ecm=R)          # FrameResult -> FixtureForce x 2 (PSM1, PSM2)

Force law (``repulsion_n``): a spring-damper that acts only inside the forbidden region, i.e. closer than
``threshold_m`` to the vessel surface, along the closest-point direction pointing away from the vessel:

    penetration  p = threshold_m - d                          (m; > 0 inside the region)
    magnitude    F = clip(k p + b v, 0, max_force_n)          (N) when p > 0, else 0
    force        F n,   n = unit(axis point - vessel point)   (ecm, away from the vessel)

with d the Kalman-filtered distance and v the filtered closing speed (``ContactState``: positive when
approaching, pipeline/distance/contact.py), k ``stiffness_n_per_m``, b ``damping_ns_per_m``. Choices:
- The damper resists approach only in effect: the total is clipped at 0, so a fast retreat never turns the
  fixture into an attraction towards the vessel (the classic forbidden-region rule: it may push, never pull).
- The direction runs from the vessel's closest point to the closest point of the instrument's AXIS (RCM-tip
  segment), not to its surface point: the surface point crosses the vessel surface when the capsule
  penetrates, and its direction would flip; the axis point stays on the instrument's side.
- Saturated at ``max_force_n`` (the MTM's motors can push harder than a hand should be pushed).
- Zero, with the reason, whenever the input cannot be trusted: distance unknown or stale (contact level
  ``no_data``), the calibration it rests on missing (``uncalibrated_arms``), or no direction (closest points
  unknown or coincident). A stale force is a stale distance pushed into the surgeon's hand.

Frames. The force is computed in ``ecm`` (where SafeAR measures), which is the frame PSM2 reports in; PSM1's
distances are corrected by the hand-hand calibration, so its force goes back into the frame PSM1 *reports* in
(``R_psm1_ecm`` = rotation of ``inv(T_psm2_psm1)``) before the teleoperation rotation maps it into the MTM's
reference frame (``teleop_rotation_psm1/2``; identity on dVRK >= 2.2, where the console's base frames put the
PSMs in the camera frame and the MTMs in the stereo display's, and the PSM teleoperation copies MTM
translations into PSM translations unrotated: docs/haptics.md).

Pure: arrays and dataclasses in and out. Units: m, s, N.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from pipeline.types import INPUT_MISSING, FrameResult, InstrumentDistance, uncalibrated_arms

Master = Literal["MTMR", "MTML"]
IDENTITY3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
MAX_FORCE_LIMIT_N = 10.0
"""Upper bound accepted for ``max_force_n``: a few newtons is what haptic guidance on the MTM uses; more is a
configuration error (or newtons typed as something else), not a fixture."""
_TOPIC_FIELDS = {"mtm", "psm"}


class HapticsConfig(BaseModel):
    """``[haptics]`` in config.toml: the forbidden-region virtual fixture published to the MTMs (docs/haptics.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    enabled: bool = False
    """Off by default: ``safear serve`` publishes forces only when true (and a rosbridge URL is known)."""
    rosbridge_url: str = ""
    """rosbridge of the dVRK (ws://HOST:9090); empty = the console's own ``rosbridge:`` source URL."""
    live_only: bool = True
    """Push only while the console's source is a live ``rosbridge:`` source: a replay or the simulator, whose
    instruments are not the ones in the surgeon's hands, never drives a real MTM (zero force is sent)."""
    psm1_master: Master = "MTMR"
    """The MTM that drives PSM1 (the standard dVRK set-up: MTMR drives PSM1)."""
    psm2_master: Master = "MTML"
    """The MTM that drives PSM2 (standard: MTML)."""
    topic: str = "/{mtm}_{psm}/following/mtm/body/servo_cf"
    """Wrench topic (geometry_msgs/WrenchStamped); {mtm} and {psm} are replaced (e.g. /MTMR_PSM1/...). The
    default is the PSM teleoperation's own input, applied to the MTM only while it follows (dVRK >= 2.2);
    "/{mtm}/body/servo_cf" drives the MTM directly, teleoperating or not."""
    orientation_topic: str = "/{mtm}/body/set_cf_orientation_absolute"
    """std_msgs/Bool sent true on every connection, so body/servo_cf forces keep the reference frame's
    orientation instead of turning with the operator's hand; empty = do not send."""
    threshold_m: float = Field(0.01, gt=0, le=0.05)
    """Forbidden-region boundary: forces act only closer than this to the vessel surface, m (the 1 cm warn line)."""
    stiffness_n_per_m: float = Field(200.0, ge=0)
    """Spring: N per metre of penetration into the region (200: 2 N at contact with the 1 cm default)."""
    damping_ns_per_m: float = Field(5.0, ge=0)
    """Damper: N per m/s of closing speed (filtered, contact stage), inside the region only."""
    max_force_n: float = Field(2.0, gt=0, le=MAX_FORCE_LIMIT_N)
    """Saturation of the force magnitude, N."""
    rate_hz: float = Field(100.0, ge=10, le=1000)
    """Publishing rate, Hz (the dVRK kinematics' ROS rate); a new frame is also sent at once."""
    watchdog_s: float = Field(0.15, gt=0, le=1.0)
    """No new frame result for this long (SafeAR stalled) -> zero force is sent, s."""
    teleop_rotation_psm1: tuple[tuple[float, float, float], ...] = IDENTITY3
    """3x3 rotation R_mtm_psm1: PSM1's reported-frame vectors into the reference frame of PSM1's master
    (identity on dVRK >= 2.2, see docs/haptics.md)."""
    teleop_rotation_psm2: tuple[tuple[float, float, float], ...] = IDENTITY3
    """3x3 rotation R_mtm_psm2: PSM2's (= ecm) vectors into the reference frame of PSM2's master."""

    @field_validator("teleop_rotation_psm1", "teleop_rotation_psm2")
    @classmethod
    def _rotation(cls, v: tuple) -> tuple:
        R = np.asarray(v, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"must be a 3x3 matrix of numbers, got shape {R.shape}")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or abs(np.linalg.det(R) - 1.0) > 1e-4:
            raise ValueError("must be a rotation (orthonormal, determinant +1)")
        return v

    @field_validator("topic", "orientation_topic")
    @classmethod
    def _topic(cls, v: str, info) -> str:
        if not v and info.field_name == "orientation_topic":
            return v
        names = set(re.findall(r"{(\w*)}", v))
        if not v.startswith("/") or names - _TOPIC_FIELDS or "{}" in v:
            raise ValueError(f"must be an absolute ROS topic using only {{mtm}} and {{psm}}, got {v!r}")
        return v

    @field_validator("rosbridge_url")
    @classmethod
    def _url(cls, v: str) -> str:
        if v and not re.match(r"^wss?://[^/:]+", v):
            raise ValueError(f"must be a websocket URL (ws://HOST:9090) or empty, got {v!r}")
        return v

    @model_validator(mode="after")
    def _two_masters(self) -> "HapticsConfig":
        if self.psm1_master == self.psm2_master:
            raise ValueError(f"psm1_master and psm2_master are both {self.psm1_master}: each MTM drives one PSM")
        return self

    def master(self, psm: int) -> str:
        """The MTM driving PSM ``psm`` (1 or 2)."""
        return self.psm1_master if psm == 1 else self.psm2_master

    def wrench_topic(self, psm: int) -> str:
        return self.topic.format(mtm=self.master(psm), psm=f"PSM{psm}")

    def orientation_topic_for(self, psm: int) -> str:
        return self.orientation_topic.format(mtm=self.master(psm), psm=f"PSM{psm}") if self.orientation_topic else ""

    def teleop_rotation(self, psm: int) -> np.ndarray:
        return np.asarray(self.teleop_rotation_psm1 if psm == 1 else self.teleop_rotation_psm2, dtype=float)


Reason = Literal["active", "outside", "no_data", "uncalibrated", "no_direction", "disabled", "watchdog"]


@dataclass(frozen=True)
class FixtureForce:
    """One master's force for one frame."""

    force_mtm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """(3,) N, in the master's reference frame (what is published); zeros unless ``reason == "active"``."""
    force_ecm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """(3,) N, the same force in ecm (for logs and tests)."""
    reason: Reason = "no_data"
    """"active" (inside the region, pushing), "outside" (beyond the threshold: zero), "no_data" (distance
    unknown or stale), "uncalibrated", "no_direction", "disabled" (modality or config), "watchdog" (stall)."""
    distance_m: float = float("nan")
    closing_mps: float = float("nan")
    saturated: bool = False

    @property
    def magnitude_n(self) -> float:
        return float(np.linalg.norm(self.force_mtm))

    def zeroed(self, reason: Reason) -> "FixtureForce":
        """The same record with no force (what the publisher sends when it overrides the law)."""
        return FixtureForce(reason=reason, distance_m=self.distance_m, closing_mps=self.closing_mps)


ForceState = Literal["active", "outside", "stale", "no_data", "uncalibrated", "no_direction", "disabled", "watchdog",
                     "disconnected"]
FORCE_STATES: tuple[str, ...] = ("active", "outside", "stale", "no_data", "uncalibrated", "no_direction", "disabled",
                                 "watchdog", "disconnected")
"""What a master was commanded for a frame, as the telemetry and the study samples record it: "active" (the
fixture pushed), or why the force was zero: "outside" (beyond the threshold), "stale" (the frame's inputs were
missing, corrupt or stale: the law's "no_data" on such a frame), "no_data" (the distance was unknown: no
kinematics, no registration, a stage error), "uncalibrated", "no_direction", "disabled" (the force output is
off: ``[haptics]`` disabled, a Control/AR session, a replay under ``live_only``), "watchdog" (no frame for
``watchdog_s``), "disconnected" (rosbridge down: nothing could be sent, so what the MTM held is unknown)."""


@dataclass(frozen=True)
class CommandedForce:
    """One master's commanded wrench for one frame (server/haptics.py ``HapticsPublisher.command``): the record
    the console's telemetry and the study's samples keep of what the surgeon's hand was pushed with."""

    master: str
    """The MTM (``[haptics] psm1_master`` / ``psm2_master``)."""
    force_mtm: np.ndarray | None
    """(3,) N in the master's reference frame, as published (zeros unless ``state == "active"``); None when
    unknown ("disconnected": nothing was sent, the dVRK may still hold an older wrench)."""
    state: ForceState
    saturated: bool = False
    """The law hit ``max_force_n``."""

    @property
    def magnitude_n(self) -> float:
        """|force|, N; NaN when unknown."""
        return float("nan") if self.force_mtm is None else float(np.linalg.norm(self.force_mtm))

    @property
    def active(self) -> bool:
        return self.state == "active"


def commanded_force(force: FixtureForce, master: str, *, status: int = 0, connected: bool = True) -> CommandedForce:
    """The record of ``force`` (what the publisher sends for a frame of ``status``): the law's "no_data" on a
    frame with missing, corrupt or stale inputs (``INPUT_MISSING``) is recorded as "stale"; without a
    connection the force is unknown ("disconnected")."""
    if not connected:
        return CommandedForce(master, None, "disconnected")
    state = force.reason
    if state == "no_data" and int(status) & int(INPUT_MISSING):
        state = "stale"
    vec = np.asarray(force.force_mtm, dtype=float).reshape(3).copy() if state == "active" else np.zeros(3)
    return CommandedForce(master, vec, state, bool(force.saturated and state == "active"))


def repulsion_n(distance_m, closing_mps, cfg: HapticsConfig):
    """Force magnitude, N, of the spring-damper law; vectorised over numpy arrays (m, m/s).

    Zero outside the region (distance >= threshold) and where the distance is not finite; a non-finite closing
    speed counts as 0 (no damping); clipped to [0, max_force_n]."""
    d = np.asarray(distance_m, dtype=float)
    v = np.nan_to_num(np.asarray(closing_mps, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
    pen = cfg.threshold_m - d
    inside = np.isfinite(d) & (pen > 0)
    raw = cfg.stiffness_n_per_m * np.where(inside, pen, 0.0) + cfg.damping_ns_per_m * v
    out = np.where(inside, np.clip(raw, 0.0, cfg.max_force_n), 0.0)
    return float(out) if out.ndim == 0 else out


def away_direction(d: InstrumentDistance) -> np.ndarray | None:
    """(3,) unit vector in ecm from the vessel's closest point to the closest point of the instrument's axis
    (RCM-tip segment); None when the points are unknown or coincide."""
    pv = d.point_on_vessel_ecm
    if pv is None:
        return None
    pv = np.asarray(pv, dtype=float).reshape(3)
    if d.tip_ecm is not None and d.rcm_ecm is not None:
        tip = np.asarray(d.tip_ecm, dtype=float).reshape(3)
        rcm = np.asarray(d.rcm_ecm, dtype=float).reshape(3)
        axis = tip - rcm
        n2 = float(axis @ axis)
        s = 0.0 if n2 <= 0 else float(np.clip((pv - rcm) @ axis / n2, 0.0, 1.0))
        target = rcm + s * axis
    elif d.point_on_instrument_ecm is not None:
        target = np.asarray(d.point_on_instrument_ecm, dtype=float).reshape(3)
    else:
        return None
    v = target - pv
    norm = float(np.linalg.norm(v))
    if not (np.all(np.isfinite(v)) and norm > 1e-6):
        return None
    return v / norm


def fixture_force(
    distance_m: float,
    closing_mps: float,
    direction_ecm: np.ndarray | None,
    cfg: HapticsConfig,
    *,
    R_mtm_ecm: np.ndarray,
) -> FixtureForce:
    """One instrument: the law's force along ``direction_ecm`` (unit (3,), away from the vessel), mapped into
    the master's frame by ``R_mtm_ecm`` (3x3). NaN distance -> no_data; no direction inside the region ->
    no_direction (never a guessed direction)."""
    if not np.isfinite(distance_m):
        return FixtureForce(reason="no_data")
    if distance_m >= cfg.threshold_m:
        return FixtureForce(reason="outside", distance_m=float(distance_m), closing_mps=float(closing_mps))
    if direction_ecm is None:
        return FixtureForce(reason="no_direction", distance_m=float(distance_m), closing_mps=float(closing_mps))
    mag = repulsion_n(distance_m, closing_mps, cfg)
    f_ecm = mag * np.asarray(direction_ecm, dtype=float).reshape(3)
    f_mtm = np.asarray(R_mtm_ecm, dtype=float) @ f_ecm
    return FixtureForce(f_mtm, f_ecm, "active", float(distance_m), float(closing_mps),
                        saturated=bool(mag >= cfg.max_force_n - 1e-12))


class VirtualFixture:
    """Both masters' forces from one ``FrameResult``; stateless (the filtering is the contact stage's)."""

    def __init__(self, cfg: HapticsConfig) -> None:
        self.cfg = cfg

    def __call__(
        self, result: FrameResult, *, R_psm1_ecm: np.ndarray | None = None
    ) -> tuple[FixtureForce, FixtureForce]:
        """(PSM1's master, PSM2's master).

        Args:
            result: one frame; its ``contact_psm1/2`` (filtered distance, closing speed, level) are used when
                present, else the raw distance without damping.
            R_psm1_ecm: (3, 3) ecm vectors into PSM1's reported frame (rotation of ``inv(T_psm2_psm1)``);
                None = identity.
        """
        uncal = uncalibrated_arms(result.status)
        R1 = np.eye(3) if R_psm1_ecm is None else np.asarray(R_psm1_ecm, dtype=float)
        out = []
        for psm, dist, contact, R_ref_ecm in ((1, result.psm1, result.contact_psm1, R1),
                                              (2, result.psm2, result.contact_psm2, np.eye(3))):
            if uncal[f"psm{psm}"]:
                out.append(FixtureForce(reason="uncalibrated", distance_m=float(dist.distance_m)))
                continue
            if contact is not None:
                if contact.level == "no_data" or not dist.known:
                    out.append(FixtureForce(reason="no_data"))
                    continue
                d, v = float(contact.distance_m), float(contact.closing_mps)
            else:
                d, v = float(dist.distance_m), float("nan")
            R = self.cfg.teleop_rotation(psm) @ R_ref_ecm
            out.append(fixture_force(d, v, away_direction(dist), self.cfg, R_mtm_ecm=R))
        return out[0], out[1]


def rotation_psm1_from_ecm(T_psm2_psm1: np.ndarray | None) -> np.ndarray | None:
    """(3, 3) rotation taking ecm (= PSM2 frame) vectors into PSM1's reported frame: R(T_psm2_psm1)^T; None
    when there is no hand-hand calibration (PSM1 is then used as reported: identity)."""
    if T_psm2_psm1 is None:
        return None
    T = np.asarray(T_psm2_psm1, dtype=float)
    return T[:3, :3].T.copy()
