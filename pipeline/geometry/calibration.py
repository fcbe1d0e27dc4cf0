"""The calibration file: one JSON document that camera, hand-hand and hand-eye calibration write and that
the pipeline and the console read. The format is documented in ``docs/calibration.md``.

Frames: ``lcam``/``rcam`` unrectified cameras (OpenCV: x right, y down, z forward), ``rect_lcam``/``rect_rcam``
rectified cameras, ``ecm`` the frame the dVRK reports PSM poses in.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.geometry.transforms import is_rigid, make_T

FORMAT = "safear.calibration/1"


class CalibrationError(ValueError):
    """An unreadable or inconsistent calibration file; the message names the field."""


@dataclass(frozen=True)
class RectifiedStereo:
    """The rectified stereo geometry at one image size (typically the 640x360 working size).

    After rectification both cameras share focal length and principal-point row and differ by a pure x
    translation; their principal-point columns may differ by ``doffs_px`` (input that arrives already
    rectified, Middlebury's ``doffs``), so depth = f * b / (disparity + doffs) and a rect_lcam point
    (x, y, z) projects to u = f x / z + cx in the left image and to u = f (x - b) / z + cx + doffs in the right.
    """

    size: tuple[int, int]
    """(width, height) px."""
    K: np.ndarray
    """(3, 3) shared rectified intrinsics at ``size``."""
    P1: np.ndarray
    P2: np.ndarray
    """(3, 4) rectified projection matrices at ``size`` (P2[0, 3] = -f * b)."""
    baseline_m: float
    T_rect_lcam: np.ndarray
    """(4, 4) rotation R1 that maps unrectified lcam points into rect_lcam."""
    T_rect_rcam: np.ndarray
    """(4, 4) rotation R2 that maps unrectified rcam points into rect_rcam."""
    doffs_px: float = 0.0
    """cx_right - cx_left of the rectified cameras at ``size``, px (P2[0, 2] - P1[0, 2]; Middlebury's
    ``doffs``): 0 after SafeAR's own (zero-disparity) rectification; depth = f b / (d + doffs_px)."""

    @property
    def Q(self) -> np.ndarray:
        """(4, 4) OpenCV disparity-to-depth matrix (``cv2.reprojectImageTo3D``): (u, v, d, 1) -> homogeneous
        rect_lcam point, m; includes ``doffs_px`` (Q[3, 3] = doffs / b)."""
        f, cx, cy = float(self.K[0, 0]), float(self.K[0, 2]), float(self.K[1, 2])
        b = self.baseline_m
        return np.array([[1.0, 0.0, 0.0, -cx], [0.0, 1.0, 0.0, -cy], [0.0, 0.0, 0.0, f],
                         [0.0, 0.0, 1.0 / b, self.doffs_px / b]])

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    @property
    def T_rect_rcam_rect_lcam(self) -> np.ndarray:
        """(4, 4) rect_lcam -> rect_rcam: a translation of -b along x."""
        return make_T(None, [-self.baseline_m, 0.0, 0.0])


@dataclass(frozen=True)
class StereoCalibration:
    """Camera intrinsics and distortion, stereo extrinsics, rectification, hand-eye and hand-hand transforms."""

    image_size: tuple[int, int]
    """(width, height) of the native (raw) images, px."""
    K_left: np.ndarray
    D_left: np.ndarray
    K_right: np.ndarray
    D_right: np.ndarray
    """(3, 3) intrinsics and (k,) OpenCV distortion coefficients at ``image_size``."""
    T_rcam_lcam: np.ndarray
    """(4, 4) stereo extrinsics (OpenCV stereoCalibrate's R, T): maps lcam points into rcam."""
    T_lcam_ecm: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) hand-eye transform: maps ECM-frame points (PSM kinematics) into the left camera frame."""
    T_psm2_psm1: np.ndarray = field(default_factory=lambda: np.eye(4))
    """(4, 4) hand-hand transform: maps PSM1-reported points into the PSM2 (= ECM) frame."""
    errors: dict[str, float] = field(default_factory=dict)
    """Measured calibration errors: e_cam_px, e_hand_hand_mm, e_hand_eye_px (whichever were measured)."""
    measured_at: dict[str, str] = field(default_factory=dict)
    """ISO-8601 time each part was measured: camera, hand_hand, hand_eye."""
    source: str = ""
    """Where the parameters came from ("simulator truth", "safear calibrate camera", "camera_info", ...)."""
    report: dict[str, Any] = field(default_factory=dict)
    """How each part was measured, for people (``report.camera``: per-pair errors, dropped pairs and why,
    uncertainty; docs/calibration.md); informative, the pipeline does not read it."""

    # ------------------------------------------------------------------ rectification
    @property
    def is_rectified(self) -> bool:
        """The cameras are already rectified: no distortion, no rotation, a baseline along x only, the same
        fx and fy and no skew; principal points may differ (cx by Middlebury's ``doffs``; a cy offset is
        corrected by the rectifying remap). ``rectify`` then keeps the images' own geometry (re-rectifying
        with cv2.stereoRectify would zoom and shift them)."""
        K1, K2 = self.K_left, self.K_right
        t = self.T_rcam_lcam[:3, 3]
        tol = 1e-9
        return bool(
            not np.any(np.abs(self.D_left) > tol) and not np.any(np.abs(self.D_right) > tol)
            and np.allclose(self.T_rcam_lcam[:3, :3], np.eye(3), rtol=0.0, atol=1e-9)
            and t[0] < 0 and abs(t[1]) <= 1e-9 and abs(t[2]) <= 1e-9
            and np.isclose(K1[0, 0], K2[0, 0], rtol=1e-9) and np.isclose(K1[1, 1], K2[1, 1], rtol=1e-9)
            and abs(K1[0, 1]) <= tol and abs(K2[0, 1]) <= tol
        )

    def rectify(self, size: tuple[int, int] | None = None, *, alpha: float = 0.0) -> RectifiedStereo:
        """Rectification (cv2.stereoRectify, zero-disparity principal points) scaled to ``size`` (w, h).

        Already-rectified cameras (``is_rectified``) keep their geometry: R1 = R2 = I, P1 = K_left,
        P2 = K_right with cy set to the left one's (the remap shifts the right image by any cy difference),
        so ``doffs_px`` = cx_right - cx_left."""
        w, h = self.image_size
        R = self.T_rcam_lcam[:3, :3]
        t = self.T_rcam_lcam[:3, 3]
        if self.is_rectified:
            R1 = R2 = np.eye(3)
            P1 = np.hstack([self.K_left, np.zeros((3, 1))])
            K2 = self.K_right.copy()
            K2[1, 2] = self.K_left[1, 2]
            P2 = np.hstack([K2, np.array([[K2[0, 0] * t[0]], [0.0], [0.0]])])
        else:
            R1, R2, P1, P2, _Q, _, _ = cv2.stereoRectify(
                self.K_left, self.D_left, self.K_right, self.D_right, (w, h), R, t,
                flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
            )
        out_w, out_h = size if size is not None else (w, h)
        sx, sy = out_w / w, out_h / h
        S = np.diag([sx, sy, 1.0])
        P1s, P2s = S @ P1, S @ P2
        # Keep square pixels: stereoRectify gives fx == fy; a non-uniform resize would break that.
        if abs(sx - sy) > 1e-3:
            raise CalibrationError(f"working size {size} does not keep the aspect ratio of {self.image_size}")
        K = P1s[:3, :3].copy()
        baseline = float(-P2s[0, 3] / P2s[0, 0])
        return RectifiedStereo(
            size=(int(out_w), int(out_h)), K=K, P1=P1s, P2=P2s, baseline_m=baseline,
            T_rect_lcam=make_T(R1), T_rect_rcam=make_T(R2), doffs_px=float(P2s[0, 2] - P1s[0, 2]),
        )

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_rcam_lcam[:3, 3]))

    def scaled(self, size: tuple[int, int]) -> "StereoCalibration":
        """The same cameras described at another native image size (intrinsics scaled, distortion kept)."""
        sx, sy = size[0] / self.image_size[0], size[1] / self.image_size[1]
        S = np.diag([sx, sy, 1.0])
        return replace(self, image_size=(int(size[0]), int(size[1])), K_left=S @ self.K_left, K_right=S @ self.K_right)

    # ------------------------------------------------------------------ file I/O
    def to_dict(self) -> dict[str, Any]:
        rect = self.rectify()
        return {
            "format": FORMAT,
            "source": self.source,
            "image_size": list(self.image_size),
            "left": {"K": self.K_left.tolist(), "D": np.ravel(self.D_left).tolist()},
            "right": {"K": self.K_right.tolist(), "D": np.ravel(self.D_right).tolist()},
            "T_rcam_lcam": self.T_rcam_lcam.tolist(),
            "rectification": {
                "R1": rect.T_rect_lcam[:3, :3].tolist(), "R2": rect.T_rect_rcam[:3, :3].tolist(),
                "P1": rect.P1.tolist(), "P2": rect.P2.tolist(),
                "note": ("already rectified (no distortion or rotation): kept as is, depth f b / (d + doffs), "
                         "doffs = P2[0,2] - P1[0,2]; informative" if self.is_rectified else
                         "derived from the fields above with cv2.stereoRectify (CALIB_ZERO_DISPARITY, alpha 0); informative"),
            },
            "T_lcam_ecm": self.T_lcam_ecm.tolist(),
            "T_psm2_psm1": self.T_psm2_psm1.tolist(),
            "errors": dict(self.errors),
            "measured_at": dict(self.measured_at),
        } | ({"report": self.report} if self.report else {})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "StereoCalibration":
        if not isinstance(data, dict):
            raise CalibrationError("calibration: expected a JSON object")
        fmt = data.get("format")
        if fmt != FORMAT:
            raise CalibrationError(f"calibration: 'format' is {fmt!r}, expected {FORMAT!r}")

        def arr(path: str, shape: tuple[int, ...] | None) -> np.ndarray:
            node: Any = data
            for key in path.split("."):
                if not isinstance(node, dict) or key not in node:
                    raise CalibrationError(f"calibration: missing field '{path}'")
                node = node[key]
            try:
                a = np.asarray(node, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise CalibrationError(f"calibration: field '{path}' is not numeric") from exc
            if shape is not None and a.shape != shape:
                raise CalibrationError(f"calibration: field '{path}' has shape {a.shape}, expected {shape}")
            if not np.all(np.isfinite(a)):
                raise CalibrationError(f"calibration: field '{path}' holds NaN or infinity")
            return a

        size = arr("image_size", (2,))
        if np.any(size <= 0):
            raise CalibrationError("calibration: 'image_size' must be positive")
        D_left, D_right = arr("left.D", None).ravel(), arr("right.D", None).ravel()
        for name, D in (("left.D", D_left), ("right.D", D_right)):
            if D.size not in (4, 5, 8, 12, 14):
                raise CalibrationError(f"calibration: '{name}' has {D.size} coefficients (OpenCV takes 4, 5, 8, 12 or 14)")
        out = cls(
            image_size=(int(size[0]), int(size[1])),
            K_left=arr("left.K", (3, 3)), D_left=D_left,
            K_right=arr("right.K", (3, 3)), D_right=D_right,
            T_rcam_lcam=arr("T_rcam_lcam", (4, 4)),
            T_lcam_ecm=arr("T_lcam_ecm", (4, 4)) if "T_lcam_ecm" in data else np.eye(4),
            T_psm2_psm1=arr("T_psm2_psm1", (4, 4)) if "T_psm2_psm1" in data else np.eye(4),
            errors={str(k): float(v) for k, v in (data.get("errors") or {}).items()},
            measured_at={str(k): str(v) for k, v in (data.get("measured_at") or {}).items()},
            source=str(data.get("source", "")),
            report=dict(data["report"]) if isinstance(data.get("report"), dict) else {},
        )
        for name in ("T_rcam_lcam", "T_lcam_ecm", "T_psm2_psm1"):
            if not is_rigid(getattr(out, name), tol=1e-4):
                raise CalibrationError(f"calibration: '{name}' is not a rigid transform")
        return out

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> "StereoCalibration":
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise CalibrationError(f"calibration file {path} cannot be read: {exc}") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"calibration file {path} is not valid JSON: {exc}") from exc
        return cls.from_dict(data)


def pixel_rays(K: np.ndarray, D: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Unit viewing rays of every pixel of a distorted camera, in its own frame.

    Args:
        K: (3, 3) intrinsics; D: OpenCV distortion coefficients; size: (width, height) px.
    Returns:
        (height, width, 3) float32 unit directions (z > 0) such that the ray of pixel (u, v) projects,
        through K and D, back onto (u, v) (used by the simulator to render distorted raw images).
    """
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    norm = cv2.undistortPointsIter(
        pix, K, np.asarray(D, np.float64), None, None,
        (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10),
    ).reshape(-1, 2)
    rays = np.concatenate([norm, np.ones((norm.shape[0], 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays.reshape(h, w, 3).astype(np.float32)
