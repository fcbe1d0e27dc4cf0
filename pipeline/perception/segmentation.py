"""Stage 3 - vessel segmentation of the rectified left image, with mask post-processing.

A ``Segmenter`` maps a BGR image to a raw boolean vessel mask at the image's own size; ``make_segmenter``
builds the one ``SegmentationConfig.method`` names: "unet" (the learned MONAI UNet, ``unet_segmenter.py``; the default)
or "colour" (HSV thresholds, no weights needed).
``postprocess_mask`` applies the paper's two refinements: boundary erosion (drops boundary pixels whose
disparity mixes vessel and background) and small-object removal (drops outliers elsewhere).
``VesselSegmenter`` is the stage: segmenter + post-processing, always returning a mask at the working size.
"""

from __future__ import annotations

from typing import Literal, Protocol

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator

from pipeline.perception.unet_segmenter import Backend, InputWidth, Threshold


class SegmentationConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    method: Literal["unet", "colour"] = "unet"
    """Segmenter; "unet" = the trained MONAI UNet (``unet_*`` fields), "colour" = HSV thresholds."""
    full_resolution: bool = False
    """Segment the native image (paper-faithful, slower) instead of the working-resolution one."""
    hue_ranges: list[tuple[int, int]] = [(0, 12), (165, 180), (100, 130)]
    """Vessel hue intervals, OpenCV HSV (H in 0..180)."""
    min_saturation: int = 90
    min_value: int = 40
    erosion_px: int = 1
    """Erode the mask by this radius to drop boundary pixels whose disparity mixes vessel and background."""
    min_object_px: int = 40
    """Remove connected components smaller than this (px at working resolution)."""
    unet_weights: str = ""
    """UNet checkpoint (``safear seg train --out``, .pt); empty = the shipped simulator UNet
    (pipeline/perception/weights/unet_sim.pt); a bare file name is looked up in that folder: "unet_invivo.pt" =
    the shipped UNet fine-tuned on real in-vivo da Vinci frames (one operation; docs/segmentation.md)."""
    unet_backend: Backend = "auto"
    """UNet inference engine: "auto" (CUDA when present, else ONNX Runtime), "onnx", "torch_bf16", "torch"."""
    unet_input_width: InputWidth = 0
    """Width the frame is resized to before the UNet, px (logits are up-sampled back); 0 = as trained (256)."""
    unet_threshold: Threshold = 0.0
    """UNet probability threshold; 0 = the one tuned on the validation split (stored in the checkpoint)."""
    unet_threads: int = 1
    """CPU threads of the UNet backend (0 = the library default). 1: in the live loop (``Pipeline.stream``) the
    other core runs the previous frame's registration and rendering, and a second ONNX Runtime thread then
    waits for a core: measured on the loaded 2-core machine, 13.8 ms per call with 1 thread, 17.6 with 2
    (the same CPU time, 5.5 ms)."""

    @field_validator("hue_ranges")
    @classmethod
    def _hue_ranges(cls, v: list[tuple[int, int]]) -> list[tuple[int, int]]:
        for lo, hi in v:
            if not (0 <= lo <= hi <= 180):
                raise ValueError(f"hue range ({lo}, {hi}) must satisfy 0 <= lo <= hi <= 180")
        return v

    @field_validator("min_saturation", "min_value")
    @classmethod
    def _byte(cls, v: int) -> int:
        if not 0 <= v <= 255:
            raise ValueError("must be in 0..255")
        return v

    @field_validator("erosion_px", "min_object_px", "unet_threads")
    @classmethod
    def _non_negative(cls, v: int) -> int:
        if v < 0:
            raise ValueError("must be >= 0")
        return v



class Segmenter(Protocol):
    """BGR image -> raw vessel mask of the same size (no post-processing)."""

    name: str

    def __call__(self, bgr: np.ndarray) -> np.ndarray:
        """(h, w, 3) uint8 BGR -> (h, w) bool; an empty (zero-size) image gives an empty mask."""
        ...


def _check_bgr(bgr: object) -> np.ndarray:
    if not isinstance(bgr, np.ndarray):
        raise ValueError(f"segmentation: expected a (h, w, 3) uint8 array, got {type(bgr).__name__}")
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"segmentation: expected a (h, w, 3) uint8 array, got {bgr.shape} {bgr.dtype}")
    return bgr


def hue_lut(hue_ranges: list[tuple[int, int]]) -> np.ndarray:
    """(256,) uint8 lookup table, 255 where an OpenCV hue (0..179) falls in any inclusive range, else 0."""
    lut = np.zeros(256, np.uint8)
    for lo, hi in hue_ranges:
        lut[int(lo): int(hi) + 1] = 255
    lut[180:] = 0
    return lut


class ColourSegmenter:
    """HSV thresholds: vessel = hue in any of ``hue_ranges`` and S >= min_saturation and V >= min_value.

    OpenCV HSV for 8-bit images: H in 0..179 (degrees / 2), S and V in 0..255. The phantom's artery is
    saturated red (H near 0/180), its vein saturated blue (H about 100-130); the tissue bed is pale (low S),
    the kidney orange-brown (H 15-30), the nodes white and the instruments grey (low S).
    """

    name = "colour"

    def __init__(self, cfg: SegmentationConfig) -> None:
        self.cfg = cfg
        self._hue = hue_lut(cfg.hue_ranges)
        self._lo = np.array([0, cfg.min_saturation, cfg.min_value], np.uint8)
        self._hi = np.array([255, 255, 255], np.uint8)

    def __call__(self, bgr: np.ndarray) -> np.ndarray:
        bgr = _check_bgr(bgr)
        h, w = bgr.shape[:2]
        if h == 0 or w == 0:
            return np.zeros((h, w), bool)
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        sv = cv2.inRange(hsv, self._lo, self._hi)
        hue = cv2.LUT(hsv[..., 0], self._hue)
        return cv2.bitwise_and(sv, hue) > 0


def make_segmenter(cfg: SegmentationConfig, *, device: str | None = None) -> Segmenter:
    """The segmenter that ``cfg.method`` names.

    Args:
        cfg: segmentation settings.
        device: torch device of the UNet ("cpu", "cuda"); None = CUDA when present, else CPU.
    Raises:
        FileNotFoundError: method "unet" and the weights file is missing.
    """
    if cfg.method == "colour":
        return ColourSegmenter(cfg)
    if cfg.method == "unet":
        from pipeline.perception.unet_segmenter import UNetSegmenter

        return UNetSegmenter.from_segmentation_config(cfg, device=device)
    raise ValueError(f"unknown segmentation method {cfg.method!r}")


def disc(radius: int) -> np.ndarray:
    """(2r+1, 2r+1) uint8 structuring element: 1 where x^2 + y^2 <= r^2."""
    r = int(radius)
    y, x = np.mgrid[-r: r + 1, -r: r + 1]
    return (x * x + y * y <= r * r).astype(np.uint8)


def postprocess_mask(mask: np.ndarray, *, erosion_px: int, min_object_px: int) -> np.ndarray:
    """The paper's mask refinement: erode the boundary, then drop small connected components.

    Args:
        mask: (h, w) bool raw mask (another dtype: nonzero = vessel).
        erosion_px: disc radius of the erosion, px (0 = none). Pixels outside the image count as vessel, so
            the image border does not erode the mask.
        min_object_px: components (8-connected, after erosion) with fewer pixels are removed (0/1 = none).
    Returns:
        (h, w) bool.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask has shape {m.shape}, expected (h, w)")
    m = np.ascontiguousarray(m if m.dtype == np.bool_ else m != 0).view(np.uint8)   # 0 / 1, no copy for bool
    if m.size == 0 or not cv2.countNonZero(m):
        return np.zeros(m.shape, bool)
    # Work on the mask's bounding box grown by the erosion radius: every disc that touches a vessel pixel lies
    # inside it (or meets the image border, which erodes nothing either way), so the result is the same as on
    # the whole image at a fraction of the cost (the vessel covers ~10 % of a frame).
    h, w = m.shape
    bx, by, bw, bh = cv2.boundingRect(m)
    pad = max(int(erosion_px), 0) + 1
    r0, r1 = max(by - pad, 0), min(by + bh + pad, h)
    c0, c1 = max(bx - pad, 0), min(bx + bw + pad, w)
    roi = m[r0:r1, c0:c1]
    if erosion_px > 0:
        # A constant 1 outside: the image border does not erode the mask; inside the image, the box's own
        # border is at least ``pad`` px from any vessel pixel, so no disc of a vessel pixel reaches past it.
        roi = cv2.erode(roi, disc(erosion_px), borderType=cv2.BORDER_CONSTANT, borderValue=1)
    if min_object_px > 1:
        # 16-bit labels where they cannot overflow (8-connected components of an a x b box number at most
        # ceil(a/2) ceil(b/2)): OpenCV's labelling runs about twice as fast on them.
        rh, rw = roi.shape
        ltype = cv2.CV_16U if ((rh + 1) // 2) * ((rw + 1) // 2) < 65535 else cv2.CV_32S
        n, labels, stats, _ = cv2.connectedComponentsWithStats(roi, connectivity=8, ltype=ltype)
        keep = stats[:, cv2.CC_STAT_AREA] >= min_object_px
        keep[0] = False  # background
        if not keep[1:].all():       # the usual frame has no small component: the mask stays as it is
            roi = keep[labels]
    out = np.zeros((h, w), bool)
    out[r0:r1, c0:c1] = roi
    return out


def downsample_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bool mask -> bool mask at ``size`` (w, h): INTER_AREA coverage fraction >= 0.5."""
    m = np.asarray(mask, np.float32)
    if (m.shape[1], m.shape[0]) == tuple(size):
        return m >= 0.5
    return cv2.resize(m, (int(size[0]), int(size[1])), interpolation=cv2.INTER_AREA) >= 0.5


class VesselSegmenter:
    """The segmentation stage: segmenter + post-processing, mask at the working size.

    With ``cfg.full_resolution`` and a native rectified image (``Rectifier.rectify_left_native``), the
    segmenter runs on that image and its mask is downsampled (INTER_AREA coverage >= 0.5) to the working size
    before post-processing; ``erosion_px`` and ``min_object_px`` are always in working-resolution pixels.

    Args:
        cfg: segmentation settings.
        segmenter: inject another segmenter (tests, the learned model); default ``make_segmenter(cfg)``.
        device: torch device of a learned segmenter ("cpu", "cuda"; ``pipeline/perception/device.py``);
            None = CUDA when present, else the CPU.
    """

    def __init__(self, cfg: SegmentationConfig, *, segmenter: Segmenter | None = None,
                 device: str | None = None) -> None:
        self.cfg = cfg
        self.segmenter = segmenter if segmenter is not None else make_segmenter(cfg, device=device)

    def raw(self, bgr_work: np.ndarray, *, native_bgr: np.ndarray | None = None) -> np.ndarray:
        """The segmenter's mask at the working size, before post-processing."""
        bgr_work = _check_bgr(bgr_work)
        h, w = bgr_work.shape[:2]
        if self.cfg.full_resolution and native_bgr is not None and h > 0 and w > 0:
            return downsample_mask(self.segmenter(_check_bgr(native_bgr)), (w, h))
        return np.asarray(self.segmenter(bgr_work), bool)

    def __call__(self, bgr_work: np.ndarray, *, native_bgr: np.ndarray | None = None) -> np.ndarray:
        """Vessel mask of the rectified left image.

        Args:
            bgr_work: (h, w, 3) uint8 BGR rectified left image at the working size.
            native_bgr: (H, W, 3) uint8 BGR native-resolution rectified left image (used only with
                ``cfg.full_resolution``), pixel-aligned with ``bgr_work`` under an INTER_AREA resize.
        Returns:
            (h, w) bool post-processed mask (possibly empty).
        """
        mask = self.raw(bgr_work, native_bgr=native_bgr)
        return postprocess_mask(mask, erosion_px=self.cfg.erosion_px, min_object_px=self.cfg.min_object_px)
