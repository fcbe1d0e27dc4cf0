"""Stage 2 - disparity: rectified stereo pair -> left disparity map (float32 px, NaN invalid).

Estimators (``DisparityConfig.method``), all OpenCV, all returning the left image's disparity ``d`` such that
the left pixel (u, v) matches the right pixel (u - d, v), in px at the input's resolution:

- ``"sgbm"``: semi-global matching, ``MODE_SGBM_3WAY``, smoothness ``P1 = 8 cn bs^2``, ``P2 = 32 cn bs^2``
  (``cn`` = channels matched, 1 by default: grey; ``bs`` = block size), sub-pixel from OpenCV's 1/16 px
  output, then (``subpixel_refine``) ``refine_subpixel``;
- ``"bm"``: block matching on the grey images (fast; sparse and wrong on weak texture and at edges);
- ``"sgbm_wls"``: SGBM for both views, then the ``cv2.ximgproc`` weighted-least-squares filter guided by
  the left image, which fills and smooths the map (dense by default: ``wls_min_confidence`` = 0);
- ``"sgbm_net"``: SGBM, a background hole fill and a small learned residual network trained on synthetic
  scenes (``pipeline/perception/learned_disparity.py``, docs/stereo.md); dense.

Why the refinement: OpenCV's SGBM fits its sub-pixel parabola to a cost that includes the P1/P2 penalties,
which makes the output strongly pixel-locked. On a fronto-parallel plane its median error reaches 0.34 px at
fractional disparities (at the endoscope's 5 mm baseline and 10 cm, 0.3 px is 1.5 mm of depth). Refining
against a plain SAD cost brings that below 0.05 px and lowers the mean error on slanted raw planes from
0.21 to 0.13 px, while leaving Middlebury motorcycle's gross-error rates unchanged (bad-2 18.36 -> 18.38 %,
EPE 1.005 -> 0.990 px).

Pixels an estimator marks invalid (below the search range, failed left-right or uniqueness check,
speckle-filtered, the left border where the search range does not fit) are NaN. Disparities are signed: input
that arrived already rectified with principal points ``doffs`` px apart (``RectifiedStereo.doffs_px``) has
valid negative disparities down to ``-doffs`` (depth f b / (d + doffs)).

Search range (``range``): "fixed" searches ``min_disparity .. min_disparity + num_disparities - 1``. The
other two modes measure the scene's disparities from sparse feature matches (``estimate_search_range``: ORB or
SIFT, Lowe's ratio test, the rectified epipolar row check) at start and on every re-register (the runner calls
it) and take robust percentiles plus a margin. "tight" (the default) searches that measured range alone
(numDisparities rounded up to a multiple of 16, as OpenCV needs, the minimum any integer): SGBM's time grows
with the range, and on the simulator 16 px instead of 48 cut the vessel window's matching by a third with a
bit-identical vessel disparity. Sparse features can miss the texture-poor vessel itself, so the guard
(``check_search_range``, every frame, in the runner) drops vessel pixels at the range's limits and, when many
sit there, has the range estimated again on the next frame and widened past the limit hit
(``widen_search_range``); too few matches fall back to the configured range. "auto" (the behaviour before)
rounds outward to multiples of 16 and joins the fixed range (it extends the configured range, never narrows
it), so on the simulator it stays 0..48 and on the shared in-vivo pairs (negative disparities, doffs about 48
px at 640x480) it becomes -32..48. Both are clamped to what the geometry allows (d > -doffs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator


class DisparityConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    method: Literal["sgbm", "bm", "sgbm_wls", "sgbm_net"] = "sgbm"
    """Estimator: OpenCV SGBM (3-way), block matching, SGBM followed by the WLS filter, or SGBM refined by the
    learned network of ``pipeline/perception/learned_disparity.py`` (committed weights; needs torch)."""
    range: Literal["tight", "auto", "fixed"] = "tight"
    """Search range: "fixed" = ``min_disparity`` .. + ``num_disparities``; "auto" = that range extended to the
    disparities sparse feature matches measure at start and on re-register (``estimate_search_range``);
    "tight" = the measured disparities alone (percentiles + margin, ``num_disparities`` rounded up to 16,
    any integer minimum), with the configured range as the fallback when the features cannot be measured and
    ``range_guard`` watching the vessel's disparities for the range's limits."""
    min_disparity: int = 0
    """Lowest disparity searched, px at working resolution; signed (negative for already-rectified input whose
    principal points differ: ``RectifiedStereo.doffs_px``)."""
    num_disparities: int = 48
    """Search range, px at working resolution; a multiple of 16. SGBM's time grows with it, so keep it only as
    large as the scene needs: 48 px covers depths beyond f b / 48 = 42 mm for the simulated endoscope
    (f 399 px, b 5 mm; the phantom spans 21-41 px, the vessel 23-26 px). 64 px cost 4 ms more CPU per
    frame with identical vessel disparity error (0.265 px, measured on 10 simulated frames)."""
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    pre_filter_cap: int = 31
    use_colour: bool = False
    """SGBM matches the BGR images (cn = 3) instead of grey (cn = 1): about 2x slower, no more accurate
    (measured on Middlebury motorcycle: bad-2 18.2 vs 18.4 %, EPE 1.04 vs 1.00 px)."""
    bm_block_size: int = 15
    """Block size of the "bm" matcher (StereoBM needs 5..255, odd; 5 is far too noisy for it)."""
    subpixel_refine: bool = True
    """Re-estimate SGBM's sub-pixel part from a local SAD cost (``refine_subpixel``): OpenCV's SGBM output is
    strongly pixel-locked (up to 0.35 px bias on a plane at a fractional disparity; < 0.05 px after). Costs
    about 5-10 ms of one core at 640x360 (grows with the scene's disparity range); off = faster, biased."""
    refine_window: int = 7
    """Square window of the sub-pixel refinement cost, px (odd)."""
    wls_lambda: float = 4000.0
    """WLS smoothness weight ("sgbm_wls"; 4000 with sigma 1.0 measured best on Middlebury motorcycle)."""
    wls_sigma_color: float = 1.0
    """WLS edge sensitivity to the guide image ("sgbm_wls")."""
    region: Literal["vessel", "frame"] = "vessel"
    """Where to match. "vessel": segmentation runs first and the estimator sees only the vessel mask's bounding
    box, grown by ``region_margin`` px and, to the left, by the search range (``vessel_window``); the
    reconstruction reprojects only mask pixels, so nothing it uses changes (SGBM's disparity on the mask was
    identical to the whole frame's on the simulator) while matching costs 40 % of the whole frame there (the
    vessel spans a third of the width). "frame": the whole frame, matched concurrently with segmentation
    (the paper's order); outside the window "vessel" leaves NaN."""
    region_margin: int = 16
    """Margin around the vessel's bounding box in "vessel" region mode, px (>= 0): lets SGBM's path
    aggregation and speckle filter settle before they reach the vessel's pixels."""
    wls_min_confidence: float = 0.0
    """Keep WLS output only where its confidence map (0..255) reaches this; 0 = dense map ("sgbm_wls").
    Measured on motorcycle: thresholding at 50 drops density 0.91 -> 0.78 and raises bad-2 15.6 -> 25 %
    (missing counted wrong) while EPE on the kept pixels falls 1.3 -> 0.7 px."""

    pad_borders: Literal["auto", "on", "off"] = "auto"
    """Match up to the image borders: OpenCV leaves the leftmost max(maxD, 0) and rightmost max(-minD, 0)
    columns invalid (the whole search range does not fit there), though most of those pixels have their
    match in the other image. "on" pads both images by those columns (replicated edge) before matching;
    "auto" does so when the search range reaches negative disparities (already-rectified input with a
    principal-point offset, where both borders would be lost: on the shared in-vivo pairs they held up to
    half of the artery's pixels), and keeps OpenCV's borders for zero-disparity rectification (the
    simulator's figures); "off" never pads."""
    range_features: Literal["orb", "sift"] = "orb"
    """Feature detector of the "auto" range: ORB (binary, fast: about 10-30 ms at 640x480) or SIFT."""
    range_percentile: float = 2.0
    """"auto": the range spans the ``range_percentile`` .. ``100 - range_percentile`` percentiles of the matched
    disparities (robust to the few wrong matches that pass the ratio and row checks)."""
    range_margin_px: float = 4.0
    """"auto": px added on both sides of the percentile range before rounding to multiples of 16."""
    range_min_matches: int = 30
    """"auto": fewer matches than this keeps the fixed range (too little evidence)."""
    range_row_tolerance_px: float = 1.5
    """"auto": a match is kept only if its rows differ by at most this (rectified images: same row), px."""
    range_max_disparities: int = 256
    """"auto": the widest search range it may choose, px (multiple of 16): SGBM's time grows with it."""
    range_guard: bool = True
    """"tight" / "auto": check every frame's vessel disparities against the search range
    (``check_search_range``): mask pixels within ``GUARD_LIMIT_PX`` of the lowest or highest disparity searched
    are dropped (their true value may lie beyond the range), and when more than ``range_guard_fraction`` of them
    sit there, or fewer than ``range_guard_min_valid`` of the mask has a disparity, the frame is flagged
    (``Status.DISPARITY_RANGE``) and the range is estimated again on the next frame, widened past the limit
    that was hit (``widen_search_range``). Off: no check (the range can clip the vessel's depth unseen)."""
    range_guard_fraction: float = 0.02
    """Trip the guard when more than this fraction of the mask's disparities lie at the range's limits (on the 20
    in-vivo pairs 0.02 kept the artery's mask density of "auto", 0.938 -> 0.939; 0.05 left 4 pairs clipped by 2-3
    %, 0.933; 0.01 widened one pair twice for wrong matches at a limit)."""
    range_guard_min_valid: float = 0.5
    """Trip the guard when fewer than this fraction of the mask's pixels have a disparity (0 = never)."""

    @field_validator("num_disparities", "range_max_disparities")
    @classmethod
    def _multiple_of_16(cls, v: int) -> int:
        if v <= 0 or v % 16:
            raise ValueError("must be a positive multiple of 16")
        return v

    @field_validator("range_guard_fraction", "range_guard_min_valid")
    @classmethod
    def _fraction(cls, v: float) -> float:
        if not 0.0 <= v <= 1.0:
            raise ValueError("must be in 0..1")
        return v

    @field_validator("range_percentile")
    @classmethod
    def _percentile(cls, v: float) -> float:
        if not 0.0 <= v < 50.0:
            raise ValueError("must be in 0..50 (exclusive)")
        return v

    @field_validator("range_margin_px", "range_row_tolerance_px")
    @classmethod
    def _non_negative_px(cls, v: float) -> float:
        if v < 0:
            raise ValueError("must be >= 0")
        return v

    @field_validator("range_min_matches")
    @classmethod
    def _at_least_one(cls, v: int) -> int:
        if v < 1:
            raise ValueError("must be >= 1")
        return v

    @field_validator("region_margin")
    @classmethod
    def _non_negative(cls, v: int) -> int:
        if v < 0:
            raise ValueError("must be >= 0")
        return v

    @field_validator("block_size")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v < 1 or v % 2 == 0:
            raise ValueError("must be a positive odd number")
        return v

    @field_validator("refine_window")
    @classmethod
    def _odd_window(cls, v: int) -> int:
        if v < 3 or v > 15 or v % 2 == 0:
            raise ValueError("must be an odd number in 3..15")
        return v

    @field_validator("bm_block_size")
    @classmethod
    def _bm_block(cls, v: int) -> int:
        if v < 5 or v > 255 or v % 2 == 0:
            raise ValueError("must be an odd number in 5..255")
        return v


class DisparityEstimator(Protocol):
    """Rectified pair -> left disparity. Built once (matchers allocated), applied per frame."""

    name: str

    def __call__(self, rect_left: np.ndarray, rect_right: np.ndarray) -> np.ndarray:
        """(h, w, 3) uint8 BGR rectified pair -> (h, w) float32 disparity, px; NaN invalid."""
        ...


def fixed_to_disparity(raw: np.ndarray, *, min_disparity: int = 0) -> np.ndarray:
    """OpenCV 16x fixed-point disparity (int16) -> float32 px with NaN where invalid.

    Args:
        raw: (h, w) int16 disparity * 16 as ``StereoSGBM``/``StereoBM.compute`` return it.
        min_disparity: the matcher's minimum disparity (signed); anything below it is invalid (OpenCV writes
            ``(min_disparity - 1) * 16`` for invalid pixels). Negative disparities at or above it are valid.
    Returns:
        (h, w) float32 disparity, px.
    """
    d = raw.astype(np.float32) * np.float32(1.0 / 16.0)
    d[raw < min_disparity * 16] = np.nan
    return d


def refine_subpixel(
    disparity: np.ndarray,
    left_grey: np.ndarray,
    right_grey: np.ndarray,
    *,
    window: int = 7,
    pre_filter_cap: int = 31,
    max_change: float = 0.5,
) -> np.ndarray:
    """Re-estimate the sub-pixel part of a disparity map from a local matching cost.

    For every valid pixel with integer disparity ``d0 = round(d)``, the sum of absolute differences over a
    ``window`` x ``window`` block is evaluated at ``d0 - 1, d0, d0 + 1`` and the minimum located with the
    equiangular (V) fit that suits SAD: ``d0 + (c- - c+) / (2 (max(c-, c+) - c0))``. The cost is computed on
    horizontal-gradient images clipped to +-``pre_filter_cap`` (like SGBM's own prefilter), so a brightness
    or gain difference between the cameras does not bias it. One cost slice (uint8 absdiff + uint16 box
    filter) is computed per integer shift that some pixel needs, over the rows and columns whose disparity
    range reaches that shift, so the time grows with the disparity range of the scene, not with the search
    range (measured at 640x360, one thread: about 5 ms for a plane at one disparity, 9-10 ms for a steep plane
    spanning 19-59 px).

    Args:
        disparity: (h, w) float32 px, NaN invalid (left image's disparity, left u matches right u - d).
        left_grey, right_grey: (h, w) uint8 rectified grey images.
        window: odd block size, px.
        pre_filter_cap: clip of the gradient images (1..127).
        max_change: a refined value more than this from the input is rejected (the input kept): the
            refinement only places the disparity inside the pixel the matcher chose. px.
    Returns:
        (h, w) float32 refined disparity; pixels where the fit is undefined (flat cost, block outside the
        right image) or moved too far keep their input value; NaN stays NaN.
    """
    disp = np.asarray(disparity, np.float32)
    h, w = disp.shape
    valid = np.isfinite(disp)
    if not valid.any():
        return disp.copy()
    left_grey, right_grey = _gradient_u8(left_grey, pre_filter_cap), _gradient_u8(right_grey, pre_filter_cap)
    d0f = np.rint(disp)
    lo = int(np.nanmin(d0f)) - 1
    n_bins = int(np.nanmax(d0f)) - lo + 2
    d0f[~valid] = lo + 1  # any present value; invalid pixels are never written back
    d0 = d0f.astype(np.int32)
    # Shifts needed: d0 - 1, d0, d0 + 1 for every present d0. Each is computed only over the rows whose
    # disparity range reaches it (plus the window's margin). Around a present d0 the slots of d0 - 1, d0 and
    # d0 + 1 are consecutive, so one slot lookup serves all three costs.
    present = np.bincount((d0 - lo)[valid], minlength=n_bins) > 0
    needed = present.copy()
    needed[:-1] |= present[1:]
    needed[1:] |= present[:-1]
    shifts = np.flatnonzero(needed) + lo
    slot = np.zeros(n_bins, np.int32)
    slot[shifts - lo] = np.arange(shifts.size, dtype=np.int32)
    big = np.int32(1 << 20)
    lo_img, hi_img = np.where(valid, d0, big), np.where(valid, d0, -big)
    row_lo, row_hi = lo_img.min(axis=1) - 1, hi_img.max(axis=1) + 1
    col_lo, col_hi = lo_img.min(axis=0) - 1, hi_img.max(axis=0) + 1
    r = window // 2
    vol = np.empty((shifts.size, h, w), np.uint16)  # outside a shift's rectangle it is never read
    ad = np.empty((h, w), np.uint8)
    for i, s in enumerate(shifts.tolist()):
        rows = np.flatnonzero((row_lo <= s) & (row_hi >= s))
        cols = np.flatnonzero((col_lo <= s) & (col_hi >= s))
        if rows.size == 0 or cols.size == 0:
            continue
        y0, y1 = max(int(rows[0]) - r, 0), min(int(rows[-1]) + 1 + r, h)
        x0, x1 = max(int(cols[0]) - r, 0), min(int(cols[-1]) + 1 + r, w)
        # Left columns x0..x1 against right columns x0 - s..x1 - s; 255 where those leave the image.
        a = ad[y0:y1, x0:x1]
        v0, v1 = min(max(x0, s), x1), max(min(x1, w + s), x0)
        a[:, : v0 - x0] = 255
        a[:, v1 - x0:] = 255
        if v1 > v0:
            cv2.absdiff(left_grey[y0:y1, v0:v1], right_grey[y0:y1, v0 - s: v1 - s], dst=a[:, v0 - x0: v1 - x0])
        cv2.boxFilter(a, cv2.CV_16U, (window, window), dst=vol[i, y0:y1, x0:x1], normalize=False,
                      borderType=cv2.BORDER_REFLECT)
    hw = h * w
    itype = np.int32 if shifts.size * hw < 2**31 else np.int64
    flat = vol.reshape(-1)
    if valid.sum() * 2 < hw:
        # Sparse (the vessel inside the window it was matched in): the fit only at the valid pixels' flat
        # indices, the same arithmetic per pixel at a fraction of the cost.
        at = np.flatnonzero(valid).astype(itype)
        d0v = d0.reshape(-1).take(at)
        u = at % w
        disp_v = disp.reshape(-1).take(at)
        base = slot.take(d0v - lo).astype(itype, copy=False) * itype(hw) + at
        ok = np.ones(at.size, bool)
    else:
        at = None
        d0v, disp_v = d0, disp
        u = np.arange(w, dtype=np.int32)[None, :]
        base = slot[d0 - lo].astype(itype, copy=False) * itype(hw)
        base += np.arange(hw, dtype=itype).reshape(h, w)
        ok = valid
    c_0 = flat.take(base).astype(np.float32)
    base -= hw
    c_m = flat.take(base).astype(np.float32)
    base += 2 * hw
    c_p = flat.take(base).astype(np.float32)
    den = np.maximum(c_m, c_p)
    den -= c_0
    # The block must lie inside the right image at all three shifts: columns u - r - (d0 + 1) .. u + r - (d0 - 1).
    ok = ok & (den > 0) & (d0v <= u - r - 1) & (d0v >= u + r + 2 - w)
    den[~ok] = 1.0
    c_m -= c_p
    c_m /= den
    c_m *= 0.5
    np.clip(c_m, -1.0, 1.0, out=c_m)
    c_m += d0v  # the refined disparity (float32: d0v is int32, the in-place add keeps c_m's dtype)
    ok &= np.abs(c_m - disp_v) <= np.float32(max_change)  # NaN (invalid) compares False
    if at is None:
        return np.where(ok, c_m, disp)
    out = disp.copy()
    out.reshape(-1)[at[ok]] = c_m[ok]
    return out


def _gradient_u8(grey: np.ndarray, cap: int) -> np.ndarray:
    """Horizontal Sobel response clipped to +-cap and offset into uint8 (cap + response)."""
    cap = int(np.clip(cap, 1, 127))
    gx = cv2.Sobel(grey, cv2.CV_16S, 1, 0, ksize=3)
    return cv2.convertScaleAbs(np.clip(gx, -cap, cap) + cap)


def vessel_window(mask: np.ndarray, *, margin: int, search: int,
                  min_disparity: int = 0) -> tuple[slice, slice] | None:
    """The image window that matching needs for the disparity of every mask pixel.

    Args:
        mask: (h, w) bool, the pixels whose disparity is wanted (the vessel mask, rect_lcam).
        margin: px added on every side of the mask's bounding box.
        search: ``min_disparity + num_disparities``: the window also reaches this far left of the box, so that
            the estimator's own invalid left border (no room for the search range) falls outside the box.
        min_disparity: the search range's lower end; when negative the window also reaches ``-min_disparity``
            px right of the box (a negative disparity matches a right-image pixel right of the left one).
    Returns:
        (rows, cols) slices into the (h, w) image, or None when the mask is empty. The window is at least
        ``search + 16`` px wide when the image allows (SGBM needs more columns than its search range).
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    y0, y1 = max(int(rows[0]) - margin, 0), min(int(rows[-1]) + 1 + margin, h)
    x0 = max(int(cols[0]) - margin - max(search, 0), 0)
    x1 = min(int(cols[-1]) + 1 + margin + max(-min_disparity, 0), w)
    short = search + 16 - (x1 - x0)
    if short > 0:
        x1 = min(x1 + short, w)
        x0 = max(x1 - search - 16, 0)
    return slice(y0, y1), slice(x0, x1)


def to_fixed(disparity: np.ndarray, *, min_disparity: int = 0) -> np.ndarray:
    """float32 px (NaN invalid) -> OpenCV's int16 16x fixed point (invalid = ``(min_disparity - 1) * 16``)."""
    raw = np.full(disparity.shape, (min_disparity - 1) * 16, np.int16)
    ok = np.isfinite(disparity)
    raw[ok] = np.clip(np.rint(disparity[ok] * 16.0), -32768, 32767).astype(np.int16)
    return raw


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    for name, im in (("left", left), ("right", right)):
        if not isinstance(im, np.ndarray) or im.dtype != np.uint8 or im.ndim not in (2, 3):
            raise ValueError(f"disparity: {name} image must be a (h, w[, 3]) uint8 array")
    if left.shape != right.shape:
        raise ValueError(f"disparity: left {left.shape} and right {right.shape} images differ in shape")


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _border_pad(cfg: DisparityConfig) -> tuple[int, int]:
    """(left, right) columns to pad before matching (``pad_borders``): OpenCV leaves the ``max(maxD, 0)``
    leftmost and ``max(-minD, 0)`` rightmost columns invalid because the whole search range does not fit
    there, though most of those pixels have their match inside the other image."""
    on = cfg.pad_borders == "on" or (cfg.pad_borders == "auto" and cfg.min_disparity < 0)
    if not on:
        return 0, 0
    return max(cfg.min_disparity + cfg.num_disparities - 1, 0), max(-cfg.min_disparity, 0)


def _compute(matcher, first: np.ndarray, second: np.ndarray, cfg: DisparityConfig, *,
             pad: tuple[int, int] | None = None) -> np.ndarray:
    """``matcher.compute(first, second)`` with both images padded by ``_border_pad`` columns (replicated
    edge: a candidate outside the image matches a smeared column badly and loses to the true one inside),
    cropped back to the input's columns. int16 16x fixed point, as OpenCV returns it."""
    pl, pr = _border_pad(cfg) if pad is None else pad
    if pl == 0 and pr == 0:
        return matcher.compute(first, second)
    w = first.shape[1]
    a = cv2.copyMakeBorder(first, 0, 0, pl, pr, cv2.BORDER_REPLICATE)
    b = cv2.copyMakeBorder(second, 0, 0, pl, pr, cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(matcher.compute(a, b)[:, pl: pl + w])


def _sgbm(cfg: DisparityConfig, cn: int) -> cv2.StereoSGBM:
    bs = cfg.block_size
    return cv2.StereoSGBM_create(
        minDisparity=cfg.min_disparity,
        numDisparities=cfg.num_disparities,
        blockSize=bs,
        P1=8 * cn * bs * bs,
        P2=32 * cn * bs * bs,
        disp12MaxDiff=cfg.disp12_max_diff,
        preFilterCap=cfg.pre_filter_cap,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


class SgbmDisparity:
    """OpenCV semi-global block matching (3-way)."""

    name = "sgbm"

    def __init__(self, cfg: DisparityConfig) -> None:
        self.cfg = cfg
        self.matcher = _sgbm(cfg, 3 if cfg.use_colour else 1)

    def __call__(self, rect_left: np.ndarray, rect_right: np.ndarray) -> np.ndarray:
        """(h, w) float32 disparity, px, NaN invalid; sub-pixel refined everywhere when configured."""
        return self.refine(self.match(rect_left, rect_right), rect_left, rect_right)

    def match(self, rect_left: np.ndarray, rect_right: np.ndarray) -> np.ndarray:
        """SGBM alone (no sub-pixel refinement): (h, w) float32 px, NaN invalid."""
        _check_pair(rect_left, rect_right)
        if self.cfg.use_colour:
            raw = _compute(self.matcher, rect_left, rect_right, self.cfg)
        else:
            raw = _compute(self.matcher, _grey(rect_left), _grey(rect_right), self.cfg)
        return fixed_to_disparity(raw, min_disparity=self.cfg.min_disparity)

    def refine(self, disparity: np.ndarray, rect_left: np.ndarray, rect_right: np.ndarray,
               where: np.ndarray | None = None) -> np.ndarray:
        """``refine_subpixel`` of ``match``'s output when ``cfg.subpixel_refine`` (else unchanged).

        ``where``: optional (h, w) bool, the only pixels whose depth is used (the vessel mask); others keep
        SGBM's value. The refinement's cost grows with the image area the refined pixels span, so the
        pipeline refines just the vessel (about half the cost of the whole frame on the simulator).
        """
        if not self.cfg.subpixel_refine:
            return disparity
        d = disparity if where is None else np.where(where, disparity, np.float32(np.nan))
        refined = refine_subpixel(d, _grey(rect_left), _grey(rect_right), window=self.cfg.refine_window,
                                  pre_filter_cap=self.cfg.pre_filter_cap)
        return refined if where is None else np.where(where, refined, disparity)


class BmDisparity:
    """OpenCV block matching on the grey images (``bm_block_size``, normalised-response prefilter)."""

    name = "bm"

    def __init__(self, cfg: DisparityConfig) -> None:
        self.cfg = cfg
        m = cv2.StereoBM_create(numDisparities=cfg.num_disparities, blockSize=cfg.bm_block_size)
        m.setMinDisparity(cfg.min_disparity)
        m.setPreFilterCap(max(1, min(cfg.pre_filter_cap, 63)))
        m.setUniquenessRatio(cfg.uniqueness_ratio)
        m.setSpeckleWindowSize(cfg.speckle_window)
        m.setSpeckleRange(cfg.speckle_range)
        m.setDisp12MaxDiff(cfg.disp12_max_diff)
        self.matcher = m

    def __call__(self, rect_left: np.ndarray, rect_right: np.ndarray) -> np.ndarray:
        _check_pair(rect_left, rect_right)
        raw = _compute(self.matcher, _grey(rect_left), _grey(rect_right), self.cfg)
        return fixed_to_disparity(raw, min_disparity=self.cfg.min_disparity)


class SgbmWlsDisparity:
    """SGBM on both views + ``cv2.ximgproc`` WLS filtering guided by the left image."""

    name = "sgbm_wls"

    def __init__(self, cfg: DisparityConfig) -> None:
        self.cfg = cfg
        cn = 3 if cfg.use_colour else 1
        self.left_matcher = _sgbm(cfg, cn)
        self.right_matcher = cv2.ximgproc.createRightMatcher(self.left_matcher)
        self.wls = cv2.ximgproc.createDisparityWLSFilter(self.left_matcher)
        self.wls.setLambda(cfg.wls_lambda)
        self.wls.setSigmaColor(cfg.wls_sigma_color)

    def __call__(self, rect_left: np.ndarray, rect_right: np.ndarray) -> np.ndarray:
        _check_pair(rect_left, rect_right)
        grey_l, grey_r = _grey(rect_left), _grey(rect_right)
        left, right = (rect_left, rect_right) if self.cfg.use_colour else (grey_l, grey_r)
        pad = max(_border_pad(self.cfg))  # the right view's borders are the mirror image of the left's
        raw_l = _compute(self.left_matcher, left, right, self.cfg)
        raw_r = _compute(self.right_matcher, right, left, self.cfg, pad=(pad, pad))
        md = self.cfg.min_disparity
        d = fixed_to_disparity(raw_l, min_disparity=md)
        if self.cfg.subpixel_refine:
            d = refine_subpixel(d, grey_l, grey_r, window=self.cfg.refine_window,
                                pre_filter_cap=self.cfg.pre_filter_cap)
        raw_l = to_fixed(d, min_disparity=md)
        filtered = self.wls.filter(raw_l, rect_left, disparity_map_right=raw_r)
        d = fixed_to_disparity(filtered, min_disparity=md)
        # The filter extrapolates into the left border where nothing could be matched; never trust that.
        d[:, : max(md + self.cfg.num_disparities - 1, 0)] = np.nan
        if self.cfg.wls_min_confidence > 0:
            conf = self.wls.getConfidenceMap()
            d[conf < self.cfg.wls_min_confidence] = np.nan
        return d


@dataclass(frozen=True)
class SearchRange:
    """A disparity search range and where it came from."""

    min_disparity: int
    """Lowest disparity searched, px (signed)."""
    num_disparities: int
    """Number of disparities searched, px (multiple of 16)."""
    source: str = "fixed"
    """"fixed" (the configuration), "tight" or "auto" (estimated in that mode), "fixed (...)" saying why the
    estimate was not used; ", widened: ..." appended after the guard tripped (``widen_search_range``)."""
    matches: int = 0
    """Feature matches the estimate used (0 for a fixed range)."""
    measured: tuple[float, float] | None = None
    """(low, high) percentile disparities of the matches, px; None when not measured."""
    widened: int = 0
    """How many times the guard widened the range since the last plain estimate (``widen_search_range``)."""

    @property
    def max_disparity(self) -> int:
        """Highest disparity searched, px."""
        return self.min_disparity + self.num_disparities - 1

    @classmethod
    def fixed(cls, cfg: DisparityConfig, why: str = "") -> "SearchRange":
        return cls(int(cfg.min_disparity), int(cfg.num_disparities), f"fixed ({why})" if why else "fixed")

    def describe(self) -> str:
        text = f"disparity search {self.min_disparity}..{self.max_disparity} px ({self.source}"
        if self.measured is not None:
            text += f"; {self.matches} matches span {self.measured[0]:.1f}..{self.measured[1]:.1f} px"
        return text + ")"


def match_features(
    rect_left: np.ndarray,
    rect_right: np.ndarray,
    *,
    features: Literal["orb", "sift"] = "orb",
    ratio: float = 0.8,
    row_tolerance_px: float = 1.5,
    max_features: int = 2000,
) -> np.ndarray:
    """Sparse left-right correspondences of a rectified pair.

    Args:
        rect_left, rect_right: (h, w[, 3]) uint8 rectified images (BGR or grey), same shape.
        features: "orb" (Hamming distance) or "sift" (L2).
        ratio: Lowe's ratio test: keep a match whose best distance is below ``ratio`` x the second best.
        row_tolerance_px: keep matches whose rows differ by at most this (the epipolar constraint of a
            rectified pair), px.
        max_features: features detected per image.
    Returns:
        (N, 4) float64 rows (u_left, v_left, u_right, v_right), px; disparity = u_left - u_right.
    """
    _check_pair(rect_left, rect_right)
    gl, gr = _grey(rect_left), _grey(rect_right)
    if features == "sift":
        det, norm = cv2.SIFT_create(nfeatures=max_features), cv2.NORM_L2
    else:
        det, norm = cv2.ORB_create(nfeatures=max_features), cv2.NORM_HAMMING
    kl, dl = det.detectAndCompute(gl, None)
    kr, dr = det.detectAndCompute(gr, None)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return np.zeros((0, 4))
    pairs = cv2.BFMatcher(norm).knnMatch(dl, dr, k=2)
    rows = [(*kl[m[0].queryIdx].pt, *kr[m[0].trainIdx].pt) for m in pairs
            if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    out = np.asarray(rows, np.float64).reshape(-1, 4)
    return out[np.abs(out[:, 1] - out[:, 3]) <= row_tolerance_px]


def estimate_search_range(
    rect_left: np.ndarray,
    rect_right: np.ndarray,
    cfg: DisparityConfig,
    *,
    doffs_px: float | None = None,
) -> SearchRange:
    """The disparity search range for a rectified pair (``[disparity] range``; module docstring).

    Args:
        rect_left, rect_right: (h, w, 3) uint8 BGR rectified pair at working resolution.
        cfg: the disparity configuration (``range`` "fixed" returns ``SearchRange.fixed(cfg)`` at once).
        doffs_px: cx_right - cx_left of the rectified cameras, px (``RectifiedStereo.doffs_px``); a disparity
            must exceed ``-doffs_px`` (points beyond infinity do not exist), so the range starts no lower.
            None: unknown geometry (a bare image pair), no clamp.
    Returns:
        The range: ``num_disparities`` a multiple of 16 at most ``range_max_disparities``; ``min_disparity`` a
        multiple of 16 for "auto", any integer for "tight" (or the geometric limit); ``source`` says the mode
        ("tight" / "auto") or why the fixed range was kept (too few matches, too wide a span).
    """
    if cfg.range == "fixed":
        return SearchRange.fixed(cfg)
    m = match_features(rect_left, rect_right, features=cfg.range_features,
                       row_tolerance_px=cfg.range_row_tolerance_px)
    d = m[:, 0] - m[:, 2]
    if doffs_px is not None:
        d = d[d > -doffs_px]
    if d.size < cfg.range_min_matches:
        return SearchRange.fixed(cfg, f"{d.size} feature matches, fewer than {cfg.range_min_matches}")
    lo, hi = (float(x) for x in np.percentile(d, [cfg.range_percentile, 100.0 - cfg.range_percentile]))
    floor = math.floor(-doffs_px) if doffs_px is not None else None  # -doffs: a point at infinity
    if cfg.range == "tight":
        # The measured range alone: numDisparities must be a multiple of 16, minDisparity need not be, so the
        # rounding's slack is split between both ends (the guard then sees a change either way as early).
        low, high = math.floor(lo - cfg.range_margin_px), math.ceil(hi + cfg.range_margin_px)
        num = 16 * math.ceil((high - low + 1) / 16.0)
        low -= (num - (high - low + 1)) // 2
        if floor is not None:
            low = max(low, floor)
    else:
        low = min(16 * math.floor((lo - cfg.range_margin_px) / 16.0), cfg.min_disparity)
        high = max(hi + cfg.range_margin_px, cfg.min_disparity + cfg.num_disparities - 1)
        if floor is not None:
            low = max(low, floor)
        num = 16 * math.ceil((high - low + 1) / 16.0)
    if num > cfg.range_max_disparities:
        return SearchRange.fixed(cfg, f"matches span {lo:.1f}..{hi:.1f} px, wider than range_max_disparities "
                                      f"{cfg.range_max_disparities}")
    return SearchRange(int(low), int(num), cfg.range, int(d.size), (lo, hi))


GUARD_LIMIT_PX = 1.0
"""A disparity within this of the lowest or highest disparity searched sits at the range's limit: SGBM puts a
pixel whose true disparity lies beyond the range on the limit (measured on the simulator with ranges that miss
the vessel: 42-98 % of its pixels there; with a range that holds it, none)."""
GUARD_MIN_PIXELS = 50
"""Masks smaller than this (px) are too little evidence for the guard to trip (at-limit pixels still drop)."""
GUARD_STEP_PX = 16
"""How far past the limit it hit the guard widens the range, px (a multiple of 16: one matcher step)."""
GUARD_MAX_WIDENINGS = 2
"""Widenings in a row at most (until the next plain estimate, e.g. on re-register): a limit that keeps filling
after two steps is not the range (wrong matches that follow the limit, such as a border matched against
padding); its pixels are still dropped and the frame still flagged, but the range is not estimated again, so
neither the matcher's cost nor the estimates' can run away."""


@dataclass(frozen=True)
class RangeCheck:
    """One frame's vessel disparities against the search range in use (``check_search_range``)."""

    pixels: int
    """Mask pixels checked."""
    valid: float
    """Fraction of them with a disparity from the matcher (at-limit ones included)."""
    at_low: float
    """Fraction of the mask's disparities within ``GUARD_LIMIT_PX`` of the lowest disparity searched (0 when
    that is the geometric limit -doffs: nothing lies beyond infinity)."""
    at_high: float
    """The same at the highest disparity searched."""
    low: bool = False
    """The lower limit was hit (``at_low + at_high`` above ``range_guard_fraction``, ``at_low`` at least half
    of it)."""
    high: bool = False
    """The upper limit was hit."""
    collapsed: bool = False
    """Fewer than ``range_guard_min_valid`` of the mask has a disparity while the range is narrower than the
    configured one (inside it, holes are glare or occlusion, not the range)."""

    retry: bool = False
    """Tripped and the range may still be widened (``SearchRange.widened < GUARD_MAX_WIDENINGS``): estimate
    the range again (``widen_search_range``) on the next frame."""

    @property
    def tripped(self) -> bool:
        return self.low or self.high or self.collapsed

    def describe(self, search: "SearchRange") -> str:
        parts = []
        if self.low:
            parts.append(f"{self.at_low:.0%} of the vessel at the lower limit {search.min_disparity} px")
        if self.high:
            parts.append(f"{self.at_high:.0%} of the vessel at the upper limit {search.max_disparity} px")
        if self.collapsed:
            parts.append(f"only {self.valid:.0%} of the vessel has a disparity")
        return "; ".join(parts) if parts else "vessel disparities inside the range"


def check_search_range(
    disparity: np.ndarray,
    mask: np.ndarray,
    search: SearchRange,
    cfg: DisparityConfig,
    *,
    doffs_px: float | None = None,
) -> tuple[np.ndarray, RangeCheck]:
    """The search-range guard (``[disparity] range_guard``): are the vessel's disparities inside the range?

    A true disparity beyond the searched range is not reported as invalid: SGBM puts it on the nearest limit
    (or, less often, on a wrong match inside). So mask pixels within ``GUARD_LIMIT_PX`` of either limit are
    dropped (NaN; their depth may be clipped), and the check trips when more than ``range_guard_fraction`` of
    the mask's disparities sat at the limits (both together; each limit holding at least half of that is
    marked hit), or when fewer than ``range_guard_min_valid`` of the mask has a disparity while the range is
    narrower than the configured ``min_disparity`` .. + ``num_disparities``.
    Costs one pass over the mask's pixels (well under a millisecond at 640x360).

    Args:
        disparity: (h, w) float32 px, NaN invalid (rect_lcam), as the estimator returned it with ``search``.
        mask: (h, w) bool, the vessel mask (the pixels that are reprojected).
        search: the search range the disparity was matched with.
        cfg: the disparity configuration (``range_guard_fraction``, ``range_guard_min_valid``, fixed range).
        doffs_px: cx_right - cx_left of the rectified cameras, px; a lower limit at -doffs (infinity) or below
            is not a saturation. None: unknown geometry, both limits are checked.
    Returns:
        (disparity, check): the disparity with the at-limit mask pixels set to NaN (a copy when any were; the
        input itself otherwise) and the ``RangeCheck``.
    """
    values = disparity[mask]
    n = int(values.size)
    with np.errstate(invalid="ignore"):
        at_low = values <= search.min_disparity + GUARD_LIMIT_PX
        at_high = values >= search.max_disparity - GUARD_LIMIT_PX
    if doffs_px is not None and search.min_disparity <= math.floor(-doffs_px) + GUARD_LIMIT_PX:
        at_low[:] = False
    n_ok = int(np.count_nonzero(np.isfinite(values)))
    n_low, n_high = int(np.count_nonzero(at_low)), int(np.count_nonzero(at_high))
    out = disparity
    if n_low or n_high:
        out = disparity.copy()
        out[mask] = np.where(at_low | at_high, np.float32(np.nan), values)
    f_low = n_low / n_ok if n_ok else 0.0
    f_high = n_high / n_ok if n_ok else 0.0
    valid = n_ok / n if n else 0.0
    enough = n >= GUARD_MIN_PIXELS
    fallback = SearchRange.fixed(cfg)
    narrower = (search.min_disparity > fallback.min_disparity or search.max_disparity < fallback.max_disparity)
    # Both limits together: a scene far outside the range on fine texture gives wrong matches spread over the
    # whole range (measured on a noise plane 12 px above a 16 px range: 4 % at each limit, 60 % valid), a
    # smooth scene piles up on the nearer limit (the simulator: 42-98 %). A limit holding at least half the
    # trip fraction is widened.
    over = enough and f_low + f_high > cfg.range_guard_fraction
    low = over and f_low >= cfg.range_guard_fraction / 2
    high = over and f_high >= cfg.range_guard_fraction / 2
    collapsed = enough and narrower and valid < cfg.range_guard_min_valid
    check = RangeCheck(pixels=n, valid=valid, at_low=f_low, at_high=f_high, low=low, high=high,
                       collapsed=collapsed,
                       retry=(low or high or collapsed) and search.widened < GUARD_MAX_WIDENINGS)
    return out, check


def widen_search_range(
    estimate: SearchRange,
    previous: SearchRange,
    check: RangeCheck,
    cfg: DisparityConfig,
    *,
    doffs_px: float | None = None,
) -> SearchRange:
    """The range to use after the guard tripped with ``previous``: the new ``estimate`` (of the frame after),
    reaching at least ``GUARD_STEP_PX`` past each limit that was hit (sparse features may miss the vessel,
    so the estimate alone could repeat the range that clipped it), and joined with the configured range when
    the mask's disparities collapsed. Clamped to d >= -doffs and to ``range_max_disparities`` (keeping the
    end that was hit)."""
    low, high = estimate.min_disparity, estimate.max_disparity
    if check.low:
        low = min(low, previous.min_disparity - GUARD_STEP_PX)
    if check.high:
        high = max(high, previous.max_disparity + GUARD_STEP_PX)
    if check.collapsed:
        fallback = SearchRange.fixed(cfg)
        low = min(low, fallback.min_disparity, previous.min_disparity)
        high = max(high, fallback.max_disparity, previous.max_disparity)
    floor = math.floor(-doffs_px) if doffs_px is not None else None
    if floor is not None:
        low = max(low, floor)
    num = 16 * math.ceil((high - low + 1) / 16.0)
    if num > cfg.range_max_disparities:
        num = cfg.range_max_disparities
        if check.high and not check.low:  # keep the end that was hit
            low = high - num + 1
            if floor is not None:
                low = max(low, floor)
    source = f"{estimate.source}, widened: {check.describe(previous)}"
    return SearchRange(int(low), int(num), source, estimate.matches, estimate.measured, previous.widened + 1)
