"""The console's wire format: the binary video message (header + JPEG) and the JSON views of a frame, the
calibration and the instruments that the pages and the study log read (docs/console.md).

Everything here is a pure function of a ``FrameResult`` (or a calibration): no threads, no sockets. What a
gauge may show is decided here (``instrument_json``), once for every client.
"""

from __future__ import annotations

import contextlib
import struct
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from pipeline.jsonsafe import finite_or_none
from pipeline.types import FrameResult, InstrumentDistance, Status, gauge_shown, uncalibrated_arms

if TYPE_CHECKING:
    from server.console.feed import FramePacket

Stream = Literal["overlay_left", "overlay_right", "plain_left", "plain_right"]
STREAMS: tuple[Stream, ...] = ("overlay_left", "overlay_right", "plain_left", "plain_right")
STREAM_ID: dict[str, int] = {name: i for i, name in enumerate(STREAMS)}
"""Stream ids in the binary frame header (docs/console.md)."""

FRAME_MAGIC = b"SAFR"
FRAME_VERSION = 1
FRAME_HEADER = struct.Struct("<4sBBHIIddd")
"""Binary video message header, little-endian, 40 bytes, then the JPEG:
magic "SAFR", version u8, stream id u8, flags u16 (bit 0: plain image), seq u32 (the console's own frame
counter, increasing for the life of the server), source_seq u32, capture_ms f64 (wall clock, epoch ms),
send_ms f64 (wall clock when the server sent the message), processed_ms f64 (pipeline finished)."""
FLAG_PLAIN = 1



def pack_frame(stream: str, packet: "FramePacket", jpeg: bytes, *, send_wall_s: float) -> bytes:
    """One binary video message: header + JPEG bytes."""
    flags = FLAG_PLAIN if stream.startswith("plain") else 0
    header = FRAME_HEADER.pack(
        FRAME_MAGIC, FRAME_VERSION, STREAM_ID[stream], flags,
        packet.seq & 0xFFFFFFFF, packet.source_seq & 0xFFFFFFFF,
        packet.capture_wall_s * 1e3, send_wall_s * 1e3, packet.result.processed_wall_s * 1e3,
    )
    return header + jpeg


def unpack_frame(message: bytes) -> tuple[dict[str, Any], bytes]:
    """Inverse of ``pack_frame`` (tests, tools): (header fields, JPEG bytes)."""
    magic, version, stream_id, flags, seq, source_seq, capture_ms, send_ms, processed_ms = FRAME_HEADER.unpack_from(
        message
    )
    if magic != FRAME_MAGIC or version != FRAME_VERSION:
        raise ValueError(f"not a SafeAR frame message (magic {magic!r}, version {version})")
    header = {
        "stream": STREAMS[stream_id], "flags": flags, "seq": seq, "source_seq": source_seq,
        "capture_ms": capture_ms, "send_ms": send_ms, "processed_ms": processed_ms,
    }
    return header, message[FRAME_HEADER.size:]


# ---------------------------------------------------------------------------------------------- JSON views
def finite(x: float | None, scale: float = 1.0, digits: int = 3) -> float | None:
    """``x * scale`` rounded to ``digits``, or None (JSON null) when ``x`` is None, NaN or infinite
    (``pipeline.jsonsafe.finite_or_none``, the one JSON-safe rule, then the page's unit and precision)."""
    value = finite_or_none(x)
    return None if value is None else round(value * scale, digits)


def _vec_mm(v: np.ndarray | None) -> list[float] | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size != 3 or not np.all(np.isfinite(a)):
        return None
    return [round(float(c) * 1e3, 3) for c in a]


def instrument_json(d: InstrumentDistance, status: Status, instrument: str) -> dict[str, Any]:
    """What ``instrument``'s ("psm1" / "psm2") gauge may show. The distance is null (NO DATA) unless it is
    known *and* every input it rests on was present and fresh (``pipeline.types.gauge_shown``, the one rule):
    a distance is never shown for a frame with missing images or kinematics."""
    known = gauge_shown(d.distance_m, status, instrument)
    return {
        "distance_mm": finite(d.distance_m, 1e3) if known else None,
        "known": bool(known),
        "source": d.source if known else "none",
        "mesh_mm": finite(d.mesh_distance_m, 1e3),
        "cloud_mm": finite(d.cloud_distance_m, 1e3),
        "closest_instrument_mm": _vec_mm(d.point_on_instrument_ecm) if known else None,
        "closest_vessel_mm": _vec_mm(d.point_on_vessel_ecm) if known else None,
    }


def contact_json(state: Any, *, known: bool) -> dict[str, Any] | None:
    """An instrument's contact prediction for the page (pipeline/distance/contact.py): ``level`` "warning",
    "clear" or "no_data" (also whenever the gauge's distance is not shown), ``ttc_s`` (null unless closing);
    None when the pipeline did not compute it (the page then beeps by distance alone)."""
    if state is None:
        return None
    if not known or state.level == "no_data":
        return {"level": "no_data", "reason": state.reason or "unknown", "ttc_s": None,
                "closing_mm_s": None}
    return {"level": state.level, "reason": state.reason, "ttc_s": finite(state.ttc_s, 1.0, 3),
            "closing_mm_s": finite(state.closing_mps, 1e3, 1)}


def haptics_json(fixture: Any) -> dict[str, Any] | None:
    """The wrench commanded per master for the frame (``FrameResult.fixture``: server/haptics.py), for the page
    and any telemetry client: ``{"psm1": {...}, "psm2": {...}}``, each ``master``, ``force_n`` [x, y, z] in the
    master's reference frame (N; null when unknown: "disconnected"), ``magnitude_n``, ``state`` ("active", or
    why zero: outside / stale / no_data / uncalibrated / no_direction / disabled / watchdog / disconnected,
    ``pipeline.distance.fixture.FORCE_STATES``), ``active``, ``saturated``. None when no force output was
    consulted."""
    if fixture is None:
        return None
    out: dict[str, Any] = {}
    for arm, f in zip(("psm1", "psm2"), fixture):
        vec = None if f.force_mtm is None else [finite(float(c), 1.0, 4) for c in np.asarray(f.force_mtm).reshape(3)]
        out[arm] = {"master": str(f.master), "force_n": vec, "magnitude_n": finite(f.magnitude_n, 1.0, 4),
                    "state": str(f.state), "active": bool(f.active), "saturated": bool(f.saturated)}
    return out


def frame_json(result: FrameResult) -> dict[str, Any]:
    """The per-frame telemetry the page shows (distances in mm, JSON-safe: NaN becomes null)."""
    status = Status(result.status)
    psm1 = instrument_json(result.psm1, status, "psm1")
    psm2 = instrument_json(result.psm2, status, "psm2")
    # A distance resting on a missing calibration part: the gauge labels it UNCALIBRATED.
    for name, flag in uncalibrated_arms(status).items():
        (psm1 if name == "psm1" else psm2)["uncalibrated"] = flag
    psm1["contact"] = contact_json(result.contact_psm1, known=psm1["known"])  # TTC + warning (issue 20)
    psm2["contact"] = contact_json(result.contact_psm2, known=psm2["known"])
    known = [d["distance_mm"] for d in (psm1, psm2) if d["distance_mm"] is not None]
    reg = result.registration
    return {
        "source_seq": int(result.seq),
        "status": status.names(),
        "status_code": int(status),
        "psm1": psm1,
        "psm2": psm2,
        "min_distance_mm": min(known) if known else None,
        "registration": {
            "mode": reg.mode,
            "fitness": finite(reg.fitness, 1.0, 4),
            "rmse_mm": finite(reg.inlier_rmse_m, 1e3),
            "registered": reg.T_ecm_preop is not None,
        },
        # Which frame's stages 2-5 (registration, cloud) the distances used, and how old they are (``safear serve``
        # presents every frame against the newest perception; over [overlay] stale_after_s: REGISTRATION_STALE).
        "perception": {
            "seq": None if result.perception_seq is None else int(result.perception_seq),
            "age_ms": finite(result.perception_age_s, 1e3, 1),
        },
        "stage_ms": {k: finite(v, 1.0, 2) for k, v in result.stage_ms.items()},
        "vessel_points": 0 if result.vessel_cloud_ecm is None else int(len(result.vessel_cloud_ecm)),
        "haptics": haptics_json(result.fixture),  # the commanded wrench per master (docs/haptics.md)
        "messages": [str(m) for m in result.messages[:5]],
    }


CALIBRATION_ERRORS: tuple[tuple[str, str], ...] = (
    ("e_cam_px", "camera"), ("e_hand_hand_mm", "hand_hand"), ("e_hand_eye_px", "hand_eye"),
)
"""The calibration errors the console shows (``StereoCalibration.errors`` keys) and the ``measured_at`` key of
the part each one belongs to (docs/calibration.md)."""


def calibration_json(calibration: Any, *, file: str | None = None,
                     uncalibrated: Status = Status.OK) -> dict[str, Any] | None:
    """The errors of the calibration in use, for the page: ``{source, file, errors, measured_at, baseline_mm,
    image_size, missing}``. ``missing`` lists the parts the pipeline runs without ("hand_eye", "hand_hand":
    from ``uncalibrated``, the pipeline's ``*_UNCALIBRATED`` flags; identity in use). Each of ``e_cam_px``, ``e_hand_hand_mm``, ``e_hand_eye_px`` is always present, ``null``
    when not measured (e.g. simulator truth); so is the ``measured_at`` stamp of its part (camera, hand_hand,
    hand_eye). Other finite error entries of the file are passed through. None without a calibration."""
    if calibration is None:
        return None
    raw_errors = dict(getattr(calibration, "errors", None) or {})
    raw_when = dict(getattr(calibration, "measured_at", None) or {})
    errors: dict[str, float | None] = {}
    for key, _ in CALIBRATION_ERRORS:
        try:
            errors[key] = finite(raw_errors.get(key), 1.0, 4)
        except (TypeError, ValueError):
            errors[key] = None
    for key, value in raw_errors.items():
        if key not in errors:
            with contextlib.suppress(TypeError, ValueError):
                if (v := finite(value, 1.0, 4)) is not None:
                    errors[str(key)] = v
    measured_at = {part: (str(raw_when[part]) if raw_when.get(part) else None) for _, part in CALIBRATION_ERRORS}
    measured_at.update({str(k): str(v) for k, v in raw_when.items() if k not in measured_at and v})
    try:
        baseline_mm = finite(calibration.baseline_m, 1e3, 3)
    except Exception:
        baseline_mm = None
    size = getattr(calibration, "image_size", None)
    return {
        "source": str(getattr(calibration, "source", "") or ""),
        "file": file or None,
        "errors": errors,
        "measured_at": measured_at,
        "baseline_mm": baseline_mm,
        "image_size": [int(size[0]), int(size[1])] if size is not None else None,
        "missing": [part for part, flag in (("hand_eye", Status.HAND_EYE_UNCALIBRATED),
                                            ("hand_hand", Status.HAND_HAND_UNCALIBRATED)) if uncalibrated & flag],
    }
