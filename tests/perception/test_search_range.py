"""The tight disparity search range (``[disparity] range = "tight"``) and its guard (``check_search_range``,
``widen_search_range``, ``Pipeline._guard_search_range``), on textured planes of known disparity and on
Middlebury 2014 Motorcycle (scikit-image) against its truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.geometry.calibration import StereoCalibration
from pipeline.geometry.transforms import make_T
from pipeline.perception.disparity import (GUARD_MAX_WIDENINGS, GUARD_STEP_PX, DisparityConfig, SearchRange,
                                           check_search_range, estimate_search_range, widen_search_range)
from pipeline.perception.disparity_methods import make_disparity

W, H = 640, 360


def _texture(seed: int = 0, width: int = W + 96) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 255, (H, width, 3), dtype=np.uint8), (3, 3), 0)


def plane_pair(d: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A fronto-parallel textured plane at integer disparity ``d`` px (left u matches right u - d), W x H."""
    tex = _texture(seed)
    return np.ascontiguousarray(tex[:, :W]), np.ascontiguousarray(tex[:, d: d + W])


MASK = np.zeros((H, W), bool)
MASK[100:260, 260:420] = True


class TestTightEstimate:
    def test_fits_the_measured_range(self):
        left, right = plane_pair(20)
        tight = estimate_search_range(left, right, DisparityConfig(range="tight"), doffs_px=0.0)
        auto = estimate_search_range(left, right, DisparityConfig(range="auto"), doffs_px=0.0)
        assert tight.source == "tight" and tight.matches >= 100
        lo, hi = tight.measured  # ORB on noise: a few wrong matches pass the ratio and row checks
        assert 18 <= lo <= 20 <= hi <= 22
        # lo - 4 .. hi + 4 px (margin) -> 16 disparities, the slack split over both ends; "auto" keeps 0..47.
        assert tight.num_disparities == 16
        assert tight.min_disparity <= lo - 4 and tight.max_disparity >= hi + 4
        assert tight.min_disparity > 0 and tight.max_disparity < 32
        assert (auto.min_disparity, auto.num_disparities) == (0, 48)
        d = make_disparity(DisparityConfig(), search=tight)(left, right)
        ok = np.isfinite(d[MASK])
        assert ok.mean() > 0.98 and np.median(np.abs(d[MASK][ok] - 20)) < 0.1

    def test_clamped_at_infinity(self):
        """Zero-disparity rectification (doffs 0): the tight range never searches d < 0."""
        left, right = plane_pair(2)
        sr = estimate_search_range(left, right, DisparityConfig(range="tight"), doffs_px=0.0)
        assert sr.min_disparity == 0 and sr.max_disparity >= 6

    def test_falls_back_to_the_configured_range_without_features(self):
        flat = np.full((H, W, 3), 128, np.uint8)
        sr = estimate_search_range(flat, flat, DisparityConfig(range="tight"))
        assert (sr.min_disparity, sr.num_disparities) == (0, 48) and sr.source.startswith("fixed (")

    def test_motorcycle_tight_is_narrower_and_as_good(self):
        """Middlebury Motorcycle (truth 7..60 px, doffs 31 px): the tight range covers the truth's 2..98 %
        and SGBM finds as many right pixels there as with "auto"'s range (rounded out to 16, joined with 0..47)."""
        from skimage import data

        left, right, gt = data.stereo_motorcycle()
        left, right = np.ascontiguousarray(left[..., ::-1]), np.ascontiguousarray(right[..., ::-1])
        gt = np.where(np.isfinite(gt), gt, np.nan).astype(np.float32)
        tight = estimate_search_range(left, right, DisparityConfig(range="tight"), doffs_px=31.086)
        auto = estimate_search_range(left, right, DisparityConfig(range="auto"), doffs_px=31.086)
        lo, hi = np.nanpercentile(gt, [2, 98])
        assert tight.min_disparity <= lo and tight.max_disparity >= hi
        assert tight.num_disparities <= auto.num_disparities
        good = {}
        for name, sr in (("tight", tight), ("auto", auto)):
            d = make_disparity(DisparityConfig(), search=sr)(left, right)
            inside = np.isfinite(gt) & (gt >= tight.min_disparity + 1) & (gt <= tight.max_disparity - 1)
            good[name] = (np.isfinite(d) & (np.abs(d - gt) < 2))[inside].mean()
        assert good["tight"] >= good["auto"] - 0.01, good


class TestGuard:
    def test_inside_the_range_nothing_trips_or_drops(self):
        left, right = plane_pair(20)
        sr = SearchRange(13, 16, "tight")
        d = make_disparity(DisparityConfig(), search=sr)(left, right)
        out, check = check_search_range(d, MASK, sr, DisparityConfig(), doffs_px=0.0)
        assert out is d and not check.tripped and check.at_low == 0 and check.at_high == 0

    @pytest.mark.parametrize("true_d, side", [(40, "high"), (4, "low")])
    def test_a_scene_outside_the_range_trips_it_and_the_widened_range_recovers(self, true_d, side):
        cfg = DisparityConfig()
        sr = SearchRange(13, 16, "tight")
        left, right = plane_pair(true_d, seed=1)
        d = make_disparity(cfg, search=sr)(left, right)
        wrong = np.isfinite(d[MASK]) & (np.abs(d[MASK] - true_d) > 1)
        assert wrong.mean() > 0.3  # what the tight range alone would have reprojected
        out, check = check_search_range(d, MASK, sr, cfg, doffs_px=0.0)
        assert check.tripped and check.retry and check.describe(sr)
        if side == "high":  # fine texture: wrong matches spread over the range, both limits may fill
            assert check.high
        # The at-limit pixels are gone: what is left of the mask is not at a limit.
        v = out[MASK][np.isfinite(out[MASK])]
        assert np.all((v > sr.min_disparity + 1) & (v < sr.max_disparity - 1))
        wide = widen_search_range(estimate_search_range(left, right, cfg, doffs_px=0.0), sr, check, cfg,
                                  doffs_px=0.0)
        assert wide.min_disparity < true_d < wide.max_disparity and wide.widened == 1
        assert "widened" in wide.source and wide.num_disparities % 16 == 0
        d2 = make_disparity(cfg, search=wide)(left, right)
        out2, check2 = check_search_range(d2, MASK, wide, cfg, doffs_px=0.0)
        assert not check2.tripped
        assert np.isfinite(out2[MASK]).mean() > 0.98 and np.median(np.abs(out2[MASK] - true_d)) < 0.1

    def test_widening_reaches_past_the_limit_even_when_features_repeat_the_range(self):
        cfg = DisparityConfig()
        sr = SearchRange(13, 16, "tight")
        d = np.full((H, W), np.nan, np.float32)
        d[MASK] = 28.0  # all at the upper limit
        _, check = check_search_range(d, MASK, sr, cfg, doffs_px=0.0)
        wide = widen_search_range(sr, sr, check, cfg, doffs_px=0.0)  # the estimate repeats 13..28
        assert wide.min_disparity == 13 and wide.max_disparity >= 28 + GUARD_STEP_PX
        # No features on the next frame: the configured range is the fallback, still reaching past the limit.
        blind = widen_search_range(SearchRange.fixed(cfg, "3 feature matches, fewer than 30"), sr, check, cfg,
                                   doffs_px=0.0)
        assert blind.min_disparity <= cfg.min_disparity and blind.max_disparity >= 47
        assert blind.source.startswith("fixed (3 feature matches") and "widened" in blind.source

    def test_widening_stops_after_the_cap(self):
        """A limit that keeps filling (wrong matches that follow it) may widen the range only
        GUARD_MAX_WIDENINGS times: then it still drops and flags, but asks for no new estimate."""
        cfg = DisparityConfig()
        d = np.full((H, W), np.nan, np.float32)
        d[MASK] = 20.0
        sr = SearchRange(13, 16, "tight")
        for k in range(GUARD_MAX_WIDENINGS + 1):
            d[MASK] = sr.max_disparity
            out, check = check_search_range(d, MASK, sr, cfg, doffs_px=0.0)
            assert check.high and not np.isfinite(out[MASK]).any()
            if k < GUARD_MAX_WIDENINGS:
                assert check.retry
                sr = widen_search_range(sr, sr, check, cfg, doffs_px=0.0)
            else:
                assert not check.retry and sr.widened == GUARD_MAX_WIDENINGS

    def test_collapse_trips_only_a_range_narrower_than_the_configured_one(self):
        cfg = DisparityConfig()
        d = np.full((H, W), np.nan, np.float32)
        d[100:130, 260:420] = 20.0  # a fifth of the mask has a disparity, none at a limit
        _, tight = check_search_range(d, MASK, SearchRange(13, 16, "tight"), cfg, doffs_px=0.0)
        assert tight.collapsed and tight.retry and not (tight.low or tight.high)
        wide = widen_search_range(SearchRange(13, 16, "tight"), SearchRange(13, 16, "tight"), tight, cfg,
                                  doffs_px=0.0)
        assert wide.min_disparity <= 0 and wide.max_disparity >= 47  # the configured fallback joined
        _, inside = check_search_range(d, MASK, SearchRange(0, 48), cfg, doffs_px=0.0)
        assert not inside.tripped  # holes inside the configured range are glare / occlusion, not the range

    def test_the_geometric_lower_limit_is_no_saturation(self):
        cfg = DisparityConfig()
        d = np.full((H, W), np.nan, np.float32)
        d[MASK] = 0.0
        _, check = check_search_range(d, MASK, SearchRange(0, 16), cfg, doffs_px=0.0)
        assert not check.low
        _, unknown = check_search_range(d, MASK, SearchRange(0, 16), cfg, doffs_px=None)
        assert unknown.low

    def test_tiny_masks_do_not_trip(self):
        m = np.zeros((H, W), bool)
        m[10:15, 10:15] = True
        d = np.full((H, W), 28.0, np.float32)
        _, check = check_search_range(d, m, SearchRange(13, 16), DisparityConfig(), doffs_px=0.0)
        assert not check.tripped and check.pixels == 25


def _rectified_calibration() -> StereoCalibration:
    K = np.array([[400.0, 0, W / 2], [0, 400.0, H / 2], [0, 0, 1.0]])
    return StereoCalibration(image_size=(W, H), K_left=K, D_left=np.zeros(5), K_right=K.copy(), D_right=np.zeros(5),
                             T_rcam_lcam=make_T(None, [-0.005, 0.0, 0.0]), source="synthetic plane")


def test_runner_guard_trips_when_the_scene_leaves_the_tight_range_and_recovers():
    """The pipeline with the tight range: a plane at 20 px fixes the range (13..28), then the 'camera moves
    closer' (40 px): that frame is flagged DISPARITY_RANGE with a message and reprojects no clipped depth,
    the next frame estimates the range again, wider, and measures 40 px unflagged."""
    from pipeline.config import load_config
    from pipeline.runner import Pipeline
    from pipeline.types import Status, StereoFrame

    cfg = load_config(None, {"segmentation": {"method": "colour"}})
    assert cfg.disparity.range == "tight" and cfg.disparity.range_guard
    calib = _rectified_calibration()
    with Pipeline(cfg, calib, None, render=False) as pipe:
        assert pipe.rectified.size == (W, H) and pipe.rectified.doffs_px == pytest.approx(0.0)
        pipe.segmenter = lambda bgr, native_bgr=None: MASK.copy()  # the seam the label tool swaps models by
        results = []
        for seq, d in enumerate((20, 20, 40, 40, 40)):
            left, right = plane_pair(d, seed=seq)
            results.append(pipe(StereoFrame(seq=seq, stamp_s=seq / 30, left=left, right=right, psm1=None, psm2=None)))
            if seq == 1:
                tight = pipe.search_range
                assert tight.num_disparities == 16 and tight.min_disparity < 20 < tight.max_disparity < 39
    flagged = [bool(r.status & Status.DISPARITY_RANGE) for r in results]
    assert flagged == [False, False, True, False, False], flagged
    assert any(m.startswith("disparity range guard:") and f"limit {tight.max_disparity}" in m
               for m in results[2].messages), results[2].messages
    # The clipped frame reprojected no at-limit depth ...
    d2 = results[2].disparity_px[MASK]
    assert np.all(~np.isfinite(d2) | (d2 < tight.max_disparity - 1))
    # ... the next estimated the range again (its message) and measured the plane.
    assert any(m.startswith("disparity search") and "widened" in m for m in results[3].messages)
    for r in results[3:]:
        d = r.disparity_px[MASK]
        assert np.isfinite(d).mean() > 0.98 and np.median(np.abs(d - 40)) < 0.1
    assert not any(m.startswith("disparity search") for m in results[4].messages)
