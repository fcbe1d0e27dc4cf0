"""The records that flow one way through SafeAR: source -> ``StereoFrame`` -> stages -> ``FrameResult``.

Conventions (everywhere in SafeAR):
- metres and seconds; ``T_a_b`` is a 4x4 float64 that maps points in frame b into frame a (p_a = T_a_b @ p_b);
- frames: ``ecm`` (the endoscope frame the dVRK reports PSM poses in), ``lcam``/``rcam`` (unrectified cameras),
  ``rect_lcam`` (rectified left camera), ``psm1_ee``/``psm2_ee`` (instrument tips), ``preop`` (the model's frame);
- images are OpenCV BGR uint8, masks bool, disparity float32 px with NaN where invalid.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np


class Status(enum.IntFlag):
    """Per-frame status flags. ``OK`` (0) means every input was present and every stage produced data."""

    OK = 0
    LEFT_MISSING = enum.auto()
    RIGHT_MISSING = enum.auto()
    FRAME_CORRUPT = enum.auto()
    PSM1_KINEMATICS_MISSING = enum.auto()
    PSM2_KINEMATICS_MISSING = enum.auto()
    EMPTY_MASK = enum.auto()
    FEW_POINTS = enum.auto()
    PREOP_MISSING = enum.auto()
    TRACKING_LOST = enum.auto()
    GLOBAL_REGISTRATION = enum.auto()
    """Global (FPFH + RANSAC) registration ran on this frame (start, on request, or after tracking was lost)."""
    STALE = enum.auto()
    """Inputs were older than the staleness threshold (left/right pairing or kinematics too far in time)."""
    STAGE_ERROR = enum.auto()
    """A stage raised; its outputs are unknown for this frame (details in ``FrameResult.messages``)."""
    HAND_EYE_UNCALIBRATED = enum.auto()
    """No hand-eye calibration (``T_lcam_ecm``) was given: identity is in use, so the reconstructed vessel and
    both instruments are in frames that need not agree; both distances are uncalibrated (labelled, or NO DATA
    with ``[distance] uncalibrated = "refuse"``)."""
    HAND_HAND_UNCALIBRATED = enum.auto()
    """No hand-hand calibration (``T_psm2_psm1``) was given: PSM1 is used as reported, so its distance (the
    right gauge) is uncalibrated (labelled, or NO DATA under "refuse")."""
    REGISTRATION_STALE = enum.auto()
    """The registration and vessel cloud this frame's distances used came from a frame captured more than
    ``[overlay] stale_after_s`` earlier (or none exists yet): ``safear serve``'s presenter runs every camera frame
    against the newest perception result (``Pipeline.present``), which may lag; its distances are NO DATA.
    (Appended last: the stored ``status_code`` of the other flags keeps its bits.)"""
    DISPARITY_RANGE = enum.auto()
    """The disparity search range guard tripped (``[disparity] range_guard``): many vessel disparities sat at the
    limits of the searched range (the scene moved beyond it) or few had one; those at the limit were dropped
    from this frame's reconstruction and the range is estimated again, wider, on the next frame."""

    def names(self) -> list[str]:
        return [f.name for f in Status if f and f in self and f.name]


UNCALIBRATED = Status.HAND_EYE_UNCALIBRATED | Status.HAND_HAND_UNCALIBRATED
"""The calibration flags: set on every frame of a pipeline whose calibration lacks that part."""


INPUT_MISSING = (Status.LEFT_MISSING | Status.RIGHT_MISSING | Status.FRAME_CORRUPT | Status.STALE
                 | Status.REGISTRATION_STALE)
"""Flags under which both gauges show NO DATA (a distance is never shown for a frame with missing, corrupt or
stale inputs, a stale registration among them), whatever distance the pipeline computed; the overlay draws its
model as stale under them and the contact monitor reports no_data."""
KINEMATICS_MISSING: dict[str, Status] = {
    "psm1": Status.PSM1_KINEMATICS_MISSING,
    "psm2": Status.PSM2_KINEMATICS_MISSING,
}
"""Per instrument (``"psm1"`` / ``"psm2"``), the flag of its own missing kinematics."""


def no_data_flags(instrument: str) -> Status:
    """The status flags under which ``instrument``'s gauge shows NO DATA: ``INPUT_MISSING`` or its own
    kinematics missing. The one rule of what a gauge may show (runner, console, recorder, study metrics)."""
    return INPUT_MISSING | KINEMATICS_MISSING[instrument]


def gauge_shown(distance_m: float, status: Status | int, instrument: str) -> bool:
    """A gauge shows ``instrument``'s distance (m) on a frame with ``status``: the distance is known (finite)
    and none of ``no_data_flags(instrument)`` is set. Otherwise it shows NO DATA."""
    return bool(math.isfinite(float(distance_m)) and not (int(status) & int(no_data_flags(instrument))))


def shown_mask(distance_m: np.ndarray, status: np.ndarray, instrument: str) -> np.ndarray:
    """(N,) bool, ``gauge_shown`` over arrays: (N,) distances in m (NaN unknown) and (N,) ``Status`` ints."""
    d = np.asarray(distance_m, dtype=np.float64)
    st = np.asarray(status, dtype=np.int64)
    return np.isfinite(d) & ((st & int(no_data_flags(instrument))) == 0)


def uncalibrated_arms(status: Status) -> dict[str, bool]:
    """Which instruments' distances rest on a missing calibration part: ``{"psm1": bool, "psm2": bool}``
    (hand-eye affects both, hand-hand only PSM1, whose reports it corrects)."""
    eye = bool(status & Status.HAND_EYE_UNCALIBRATED)
    return {"psm1": eye or bool(status & Status.HAND_HAND_UNCALIBRATED), "psm2": eye}


def stamp_ns_of(stamp_s: float) -> int | None:
    """Integer nanoseconds of a float stamp (for sources whose clock is a float: the simulator, old datasets);
    None for a stamp that is not a finite number (bad input is carried, never raised on). Sources that read
    integer stamps (ROS headers, recorder sidecars) pass those on instead: an epoch stamp in float64 seconds is
    only exact to ~240 ns."""
    try:
        value = float(stamp_s)
    except (TypeError, ValueError):
        return None
    return int(round(value * 1e9)) if math.isfinite(value) else None


@dataclass(frozen=True)
class PsmKinematics:
    """One PSM's pose as the dVRK publishes it (``measured_cp`` tip, SUJ RCM), in the ECM frame, metres.

    For PSM1 this is the *reported* pose, before the hand-hand correction.
    """

    T_ecm_tip: np.ndarray
    """(4, 4) float64, tip pose in ecm."""
    rcm_ecm: np.ndarray
    """(3,) float64 m, remote centre of motion in ecm."""
    stamp_s: float
    jaw_rad: float = float("nan")
    """Full jaw opening, rad (``/PSMx/jaw/measured_js`` position[0]); NaN when unknown (no jaw topic, stale,
    malformed): the tool models then take every opening the tool can reach (pipeline/distance/instruments.py)."""

    @property
    def tip_ecm(self) -> np.ndarray:
        return self.T_ecm_tip[:3, 3]


@dataclass
class FrameTruth:
    """What the simulator knows about a frame; absent for real data. Images at the working resolution,
    in the rectified left camera; None when the source was asked not to render them (the live console, which
    shows no per-pixel truth: ``SimSource(truth_images=False)``)."""

    depth_m: np.ndarray | None
    """(h, w) float32 m, z in rect_lcam; NaN where no surface."""
    disparity_px: np.ndarray | None
    """(h, w) float32 px at working resolution; NaN where no surface."""
    vessel_mask: np.ndarray | None
    """(h, w) bool, visible vessel pixels."""
    instrument_mask: np.ndarray | None
    """(h, w) bool, visible instrument pixels."""
    T_ecm_preop: np.ndarray
    """(4, 4) true pose of the pre-op model in ecm."""
    psm1_tip_ecm: np.ndarray
    psm1_rcm_ecm: np.ndarray
    psm2_tip_ecm: np.ndarray
    psm2_rcm_ecm: np.ndarray
    """(3,) true instrument axis end points in ecm (PSM1 already in the true frame)."""
    psm1_distance_m: float
    psm2_distance_m: float
    """True minimum surface-to-surface distance of each instrument capsule to the vessel mesh, m."""


@dataclass
class StereoFrame:
    """One synchronised input: the raw (unrectified) stereo pair and both PSMs' kinematics."""

    seq: int
    stamp_s: float
    """Capture time, s (source clock); for arithmetic. The exact stamp is ``stamp_ns``."""
    left: np.ndarray | None
    """(H, W, 3) uint8 BGR, native resolution, unrectified; None if missing."""
    right: np.ndarray | None
    psm1: PsmKinematics | None
    psm2: PsmKinematics | None
    truth: FrameTruth | None = None
    stale: bool = False
    """Set by a source when the pair or kinematics are too far apart in time to trust."""
    stamp_ns: int | None = None
    """Capture time, int ns (source clock), exactly as the source recorded it (a ROS header stamp); sources
    with integer stamps set it, otherwise it is ``stamp_s`` rounded to ns (None when that is not finite)."""

    def __post_init__(self) -> None:
        self.stamp_ns = stamp_ns_of(self.stamp_s) if self.stamp_ns is None else int(self.stamp_ns)


@dataclass
class InstrumentDistance:
    """Minimum distance from one instrument (capsule surface) to the vessel (surface), with closest points."""

    distance_m: float = float("nan")
    """What the gauge shows (from ``source``); NaN when unknown."""
    source: str = "none"
    """"mesh" (registered pre-op surface), "cloud" (reconstructed vessel points) or "none"."""
    mesh_distance_m: float = float("nan")
    cloud_distance_m: float = float("nan")
    point_on_instrument_ecm: np.ndarray | None = None
    """(3,) m, closest point on the capsule surface, ecm."""
    point_on_vessel_ecm: np.ndarray | None = None
    """(3,) m, closest point on the vessel, ecm."""
    tip_ecm: np.ndarray | None = None
    rcm_ecm: np.ndarray | None = None
    """(3,) m, instrument axis in ecm after hand-hand correction (what the distance used)."""

    @property
    def known(self) -> bool:
        return bool(np.isfinite(self.distance_m))


@dataclass
class RegistrationState:
    T_ecm_preop: np.ndarray | None = None
    """(4, 4) registered pose of the pre-op model in ecm; None before the first success."""
    fitness: float = float("nan")
    inlier_rmse_m: float = float("nan")
    mode: str = "none"
    """"global", "icp", "lost" or "none"."""


ContactLevel = Literal["no_data", "clear", "warning"]


@dataclass(frozen=True)
class ContactState:
    """One instrument's contact prediction for one frame."""

    level: ContactLevel = "no_data"
    """"no_data" (distance unknown or stale), "clear" or "warning"."""
    reason: str = ""
    """Why warning: "distance", "ttc", "hold" (kept on by the hysteresis); why no_data: "unknown", "stale"."""
    ttc_s: float | None = None
    """Time to contact, s; None when not closing (or no data)."""
    distance_m: float = float("nan")
    """Filtered distance, m; NaN under no_data."""
    closing_mps: float = float("nan")
    """Filtered closing speed (-dd/dt), m/s, positive when approaching; NaN under no_data."""

    @property
    def warning(self) -> bool:
        return self.level == "warning"


@dataclass
class FrameResult:
    """Everything SafeAR knows about one frame; consumed by the server, the logger and the run writer."""

    seq: int
    stamp_s: float
    """Capture time of the input, s (source clock)."""
    processed_wall_s: float
    """time.time() when the pipeline finished this frame."""
    status: Status
    psm1: InstrumentDistance
    psm2: InstrumentDistance
    registration: RegistrationState
    stage_ms: dict[str, float]
    """Per-stage wall time, ms, in pipeline order, plus "total"."""
    overlay_left: np.ndarray | None = None
    overlay_right: np.ndarray | None = None
    """(h, w, 3) uint8 BGR, rectified working-resolution images with model, gauges and NO DATA marks."""
    plain_left: np.ndarray | None = None
    plain_right: np.ndarray | None = None
    """(h, w, 3) uint8 BGR, rectified images without any overlay (Control modality)."""
    vessel_cloud_ecm: np.ndarray | None = None
    """(N, 3) float32 m, reconstructed vessel points in ecm."""
    vessel_mask: np.ndarray | None = None
    disparity_px: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    """(h, w) float32, rect_lcam z in m; NaN invalid."""
    messages: list[str] = field(default_factory=list)
    truth: FrameTruth | None = None
    contact_psm1: ContactState | None = None
    contact_psm2: ContactState | None = None
    """Time to contact and warning state per instrument (pipeline/distance/contact.py); None: not computed."""
    stamp_ns: int | None = None
    """Capture time of the input, int ns: the source's ``StereoFrame.stamp_ns`` unchanged (``stamp_s`` rounded
    to ns when not given)."""
    perception_seq: int | None = None
    """Source frame number whose stages 2-5 (segmentation .. registration) this frame's distances used: its own
    ``seq`` when the pipeline ran every stage on it (``Pipeline.finish``), an earlier frame's in ``safear serve``
    (``Pipeline.present``), None when nothing was perceived yet."""
    perception_age_s: float = 0.0
    """This frame's capture time minus that frame's, s: the age of the registration and vessel cloud in use (0 for
    ``finish``; NaN when nothing was perceived yet). Over ``[overlay] stale_after_s``: ``REGISTRATION_STALE``."""
    fixture: tuple | None = None
    """(PSM1's master, PSM2's master) ``pipeline.distance.fixture.CommandedForce``: the wrench the console
    commanded for this frame (server/haptics.py, set before the frame is published); None where no force
    output was consulted (headless runs, offline tools)."""

    def __post_init__(self) -> None:
        self.stamp_ns = stamp_ns_of(self.stamp_s) if self.stamp_ns is None else int(self.stamp_ns)

    @property
    def min_distance_m(self) -> float:
        """Smaller of the two known distances (what colours the model); NaN if neither is known."""
        values = [d.distance_m for d in (self.psm1, self.psm2) if d.known]
        return float(min(values)) if values else float("nan")
