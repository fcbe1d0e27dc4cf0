"""Stage 1 - preprocessing: rectify the raw stereo pair and resize it to the working resolution.

``Rectifier`` builds its lookup maps once per input size and then rectifies, undistorts and downsizes each
raw (native, distorted) frame in one ``cv2.remap`` per eye (fixed-point maps, bilinear). When the working
size is much smaller than the native one (1920x1080 -> 640x360 is 3x), sampling the raw image directly
aliases fine texture and keeps all of the sensor noise, so the default (``prefilter="auto"`` -> "box") first
box-blurs the raw image over the integer downscale factor (``cv2.blur``, k x k, k made odd so the blur stays
centred) and then remaps it. Measured on four synthetic raw pairs of textured planes through the simulator's
distorted calibration (1920x1080, sensor noise sigma 2; ``tests/perception/test_preprocess.py`` keeps one),
the mean disparity error of the default SGBM went from 0.164 px ("none") to 0.148 px ("area": INTER_AREA
resize by k, then remap on the small image) and 0.126 px ("box"); single-thread CPU time per pair was
about 1.7 ms ("none"), 5.6 ms ("box") and 7.3 ms ("area").

Pixel-centre convention: OpenCV's, integer coordinates at pixel centres, for the raw images (the calibration)
and for the working-size rectified images (``Rectifier.rectified.K``). ``cv2.resize`` treats pixels as areas
(output pixel ``j`` is centred on input coordinate ``(j + 0.5) * k - 0.5`` for a downscale factor ``k``); the
maps account for that wherever a resize is involved.
"""

from __future__ import annotations

import threading
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator

from pipeline.geometry.calibration import RectifiedStereo, StereoCalibration


class CameraConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    work_width: int = 640
    """Working resolution of every perception stage, px (paper: 640x360)."""
    work_height: int = 360
    """Working height, px, for cameras of the working size's aspect ratio; a calibration of another aspect
    ratio keeps ``work_width`` and its own aspect (a 4:3 1280x960 endoscope works at 640x480:
    ``working_size``)."""
    calibration: str = ""
    """Calibration file (docs/calibration.md); empty = the simulator's true parameters."""
    prefilter: Literal["auto", "none", "area", "box"] = "auto"
    """Anti-aliasing before the rectifying remap, k = integer downscale factor (3 for 1920x1080 -> 640x360):
    "box" k x k box blur of the raw image, then remap; "area" INTER_AREA resize by k, then remap; "none"
    samples the raw image directly; "auto" = "box" when k >= 2, else "none"."""

    @field_validator("work_width", "work_height")
    @classmethod
    def _positive(cls, v: int) -> int:
        if v < 16:
            raise ValueError("must be at least 16 px")
        return v


class FrameError(ValueError):
    """A missing or malformed input image (None, wrong shape, wrong dtype); the message says which and why.

    The runner turns it into a ``Status`` flag (LEFT_MISSING / RIGHT_MISSING / FRAME_CORRUPT) for the frame.
    """


def working_size(native_size: tuple[int, int], work_size: tuple[int, int]) -> tuple[int, int]:
    """The working size for cameras of ``native_size`` (w, h): ``work_size`` when it keeps their aspect ratio
    (within 0.1 %), else ``work_size``'s width with the native aspect (height rounded): the pipeline's
    pixels stay square and no part of the picture is cropped or padded.

    >>> working_size((1920, 1080), (640, 360)), working_size((1280, 960), (640, 360))
    ((640, 360), (640, 480))
    """
    (W, H), (w, h) = native_size, work_size
    if abs(w / W - h / H) <= 1e-3 * max(w / W, h / H):
        return int(w), int(h)
    return int(w), max(16, int(round(w * H / W)))


def check_image(image: object, *, name: str = "image") -> np.ndarray:
    """Validate one BGR frame at a stage boundary.

    Args:
        image: expected (H, W, 3) uint8 BGR, H and W >= 2.
        name: what to call it in the error message ("left", "right", ...).
    Returns:
        The same array (not copied).
    Raises:
        FrameError: None, not an ndarray, not (H, W, 3), not uint8, or empty.
    """
    if image is None:
        raise FrameError(f"{name} image is missing (None)")
    if not isinstance(image, np.ndarray):
        raise FrameError(f"{name} image is a {type(image).__name__}, expected a numpy array")
    if image.ndim != 3 or image.shape[2] != 3:
        raise FrameError(f"{name} image has shape {image.shape}, expected (H, W, 3) BGR")
    if image.dtype != np.uint8:
        raise FrameError(f"{name} image has dtype {image.dtype}, expected uint8")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise FrameError(f"{name} image of shape {image.shape} is empty")
    return image


def rectify_maps(
    K: np.ndarray,
    D: np.ndarray,
    R: np.ndarray,
    K_new: np.ndarray,
    out_size: tuple[int, int],
) -> np.ndarray:
    """Float lookup map of a rectifying undistortion: output pixel -> raw image coordinate.

    Args:
        K: (3, 3) raw camera intrinsics; D: OpenCV distortion coefficients.
        R: (3, 3) rectifying rotation (unrectified camera -> rectified camera).
        K_new: (3, 3) or (3, 4) rectified projection (intrinsics of the output image).
        out_size: (width, height) of the output, px.
    Returns:
        (height, width, 2) float32 raw-image (x, y) coordinates, px.
    """
    mx, my = cv2.initUndistortRectifyMap(
        np.asarray(K, np.float64), np.asarray(D, np.float64), np.asarray(R, np.float64),
        np.asarray(K_new, np.float64), (int(out_size[0]), int(out_size[1])), cv2.CV_32FC1,
    )
    return np.dstack([mx, my])


def area_factor(src_size: tuple[int, int], dst_size: tuple[int, int]) -> int:
    """Largest integer box-downscale factor k with src/k still at least dst on both axes (1 = none)."""
    k = int(min(src_size[0] // dst_size[0], src_size[1] // dst_size[1]))
    return max(k, 1)


def _to_fixed(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 2) float32 map -> OpenCV's fixed-point CV_16SC2 + CV_16UC1 pair (faster remap)."""
    return cv2.convertMaps(np.ascontiguousarray(xy[..., 0]), np.ascontiguousarray(xy[..., 1]), cv2.CV_16SC2)


@dataclass(frozen=True)
class _Maps:
    """Rectification maps for one raw input size."""

    factor: int
    """INTER_AREA downscale factor applied to the raw image before the remap ("area"; 1 = none)."""
    small_size: tuple[int, int]
    """(w, h) of the downscaled raw image (the raw size when ``factor`` is 1)."""
    left: tuple[np.ndarray, np.ndarray]
    right: tuple[np.ndarray, np.ndarray]
    """Fixed-point (CV_16SC2, CV_16UC1) maps: output pixel -> coordinate in the (downscaled) raw image."""
    box: int = 0
    """Odd box-blur size applied to the raw image before a direct remap ("box"; 0 = none)."""


class Rectifier:
    """Raw stereo pair (native size, distorted) -> rectified, undistorted pair at the working size.

    Built once per camera: the maps for the calibration's native size are computed here, those for any other
    input size (a source that delivers 1280x720 from a 1920x1080 calibration, say) lazily on first use, via
    ``StereoCalibration.scaled``, and cached. The output geometry is always ``self.rectified``
    (``calibration.rectify(work_size)``), whatever the input size.

    Args:
        calibration: the stereo calibration at its native ``image_size``.
        work_size: (width, height) of the output, px; when it does not keep the calibration's aspect ratio,
            the output keeps its width and the native aspect (``working_size``; ``self.work_size``).
        prefilter: see ``CameraConfig.prefilter``.
    """

    def __init__(
        self,
        calibration: StereoCalibration,
        work_size: tuple[int, int],
        *,
        prefilter: Literal["auto", "none", "area", "box"] = "auto",
    ) -> None:
        if prefilter not in ("auto", "none", "area", "box"):
            raise ValueError(f"prefilter must be 'auto', 'none', 'area' or 'box', got {prefilter!r}")
        self.calibration = calibration
        self.work_size = working_size(calibration.image_size, (int(work_size[0]), int(work_size[1])))
        self.prefilter = prefilter
        self.rectified: RectifiedStereo = calibration.rectify(self.work_size)
        """Rectified geometry of the output images (shared K, baseline, T_rect_lcam, T_rect_rcam)."""
        self._maps: dict[tuple[int, int], _Maps] = {}
        self._native_maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._scratch = threading.local()
        self._maps_for(calibration.image_size)

    @classmethod
    def from_config(cls, calibration: StereoCalibration, cfg: CameraConfig) -> "Rectifier":
        return cls(calibration, (cfg.work_width, cfg.work_height), prefilter=cfg.prefilter)

    # ------------------------------------------------------------------ maps
    def _calibration_at(self, size: tuple[int, int]) -> StereoCalibration:
        return self.calibration if tuple(size) == tuple(self.calibration.image_size) else self.calibration.scaled(size)

    def _maps_for(self, size: tuple[int, int]) -> _Maps:
        size = (int(size[0]), int(size[1]))
        maps = self._maps.get(size)
        if maps is not None:
            return maps
        cal = self._calibration_at(size)
        rect = self.rectified
        k = 1 if self.prefilter == "none" else area_factor(size, self.work_size)
        box = 0
        if self.prefilter in ("auto", "box"):
            # An odd kernel keeps the blur centred (an even one would shift the image by half a pixel).
            box, k = ((k | 1) if k >= 2 else 0), 1
        small = (size[0] // k, size[1] // k)
        out = []
        for K, D, T_rect, P in (
            (cal.K_left, cal.D_left, rect.T_rect_lcam, rect.P1),
            (cal.K_right, cal.D_right, rect.T_rect_rcam, rect.P2),
        ):
            xy = rectify_maps(K, D, T_rect[:3, :3], P, self.work_size)
            if k > 1:
                # Raw coordinate x -> coordinate in the box-downscaled image: (x + 0.5) / k - 0.5.
                xy = (xy + np.float32(0.5)) / np.float32(k) - np.float32(0.5)
            out.append(_to_fixed(xy))
        maps = _Maps(factor=k, small_size=small, left=out[0], right=out[1], box=box)
        self._maps[size] = maps
        return maps

    def _native_left_maps(self, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        size = (int(size[0]), int(size[1]))
        maps = self._native_maps.get(size)
        if maps is None:
            cal = self._calibration_at(size)
            K_nat = self.native_K(size)
            xy = rectify_maps(cal.K_left, cal.D_left, self.rectified.T_rect_lcam[:3, :3], K_nat, size)
            maps = _to_fixed(xy)
            self._native_maps[size] = maps
        return maps

    def native_K(self, size: tuple[int, int] | None = None) -> np.ndarray:
        """(3, 3) intrinsics of ``rectify_left_native``'s output for a raw input of ``size`` (w, h).

        Chosen so that ``cv2.resize(native, work_size, interpolation=cv2.INTER_AREA)`` lands exactly on the
        working grid of ``self.rectified.K``: native pixel centre ``u = (u_work + 0.5) * s - 0.5`` with
        ``s = native_w / work_w`` (per axis).
        """
        w, h = size if size is not None else self.calibration.image_size
        sx, sy = w / self.work_size[0], h / self.work_size[1]
        K = self.rectified.K
        return np.array([
            [K[0, 0] * sx, 0.0, (K[0, 2] + 0.5) * sx - 0.5],
            [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5],
            [0.0, 0.0, 1.0],
        ])

    # ------------------------------------------------------------------ per frame
    def _remap(self, image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], m: _Maps) -> np.ndarray:
        if m.factor > 1:
            h, w = image.shape[:2]
            if (w, h) != (m.small_size[0] * m.factor, m.small_size[1] * m.factor):
                image = image[: m.small_size[1] * m.factor, : m.small_size[0] * m.factor]
            image = cv2.resize(image, m.small_size, interpolation=cv2.INTER_AREA)
        elif m.box > 1:
            # The blurred raw image is scratch, consumed by the remap below: reuse one buffer per thread
            # instead of allocating (and page-faulting) 6 MB per eye per frame at 1920x1080.
            scratch = getattr(self._scratch, "blur", None)
            if scratch is None or scratch.shape != image.shape:
                scratch = self._scratch.blur = np.empty_like(image)
            image = cv2.blur(image, (m.box, m.box), dst=scratch)
        return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def __call__(
        self, left: np.ndarray, right: np.ndarray, *, executor: Executor | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rectify one raw pair.

        Args:
            left, right: (H, W, 3) uint8 BGR raw images of the same size (any size with the calibration's
                aspect ratio; maps are built on first use of a size).
            executor: when given, the right eye is rectified on it while the calling thread does the left
                (OpenCV releases the GIL; ``cv2.blur`` is single-threaded, so two cores halve the wall time).
        Returns:
            (rect_left, rect_right): (h, w, 3) uint8 BGR at ``work_size``, rect_lcam / rect_rcam; pixels that
            see outside the raw image are black.
        Raises:
            FrameError: missing or malformed images, or left and right of different sizes.
        """
        check_image(left, name="left")
        check_image(right, name="right")
        if left.shape != right.shape:
            raise FrameError(f"left image is {left.shape} but right image is {right.shape}")
        m = self._maps_for((left.shape[1], left.shape[0]))
        if executor is None:
            return self._remap(left, m.left, m), self._remap(right, m.right, m)
        pending = executor.submit(self._remap, right, m.right, m)
        rect_left = self._remap(left, m.left, m)
        return rect_left, pending.result()

    def rectify_left_native(self, left: np.ndarray) -> np.ndarray:
        """The rectified left image at the raw input's resolution (for full-resolution segmentation).

        Args:
            left: (H, W, 3) uint8 BGR raw left image.
        Returns:
            (H, W, 3) uint8 BGR with intrinsics ``native_K((W, H))``: an INTER_AREA resize to ``work_size``
            is pixel-aligned with ``rect_left``.
        """
        check_image(left, name="left")
        size = (left.shape[1], left.shape[0])
        mx, my = self._native_left_maps(size)
        return cv2.remap(left, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
