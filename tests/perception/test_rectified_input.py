"""Already-rectified input (Middlebury's doffs): signed disparity, the auto search range and depth f b / (d + doffs),
on Middlebury 2014 Motorcycle (scikit-image) with the right image shifted so that part of the disparities go
negative; the recovered disparity and depth are scored against the shifted truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.geometry.calibration import StereoCalibration
from pipeline.geometry.transforms import make_T
from pipeline.perception.disparity import DisparityConfig, SearchRange, estimate_search_range
from pipeline.perception.disparity_methods import make_disparity
from pipeline.perception.preprocess import Rectifier
from pipeline.perception.reconstruction import ReconstructionConfig, Reprojector, disparity_to_depth

# scikit-image's docstring of stereo_motorcycle (quarter-size Middlebury 2014 calibration).
F_PX, CX, CY, DOFFS, BASELINE_M = 994.978, 311.193, 254.877, 31.086, 0.193001
SHIFT = 30
"""px the right image is moved to the right: disparity d' = d - 30 (truth spans about 7..60 px -> -23..30)."""


def _calibration(doffs: float, size: tuple[int, int]) -> StereoCalibration:
    K_l = np.array([[F_PX, 0, CX], [0, F_PX, CY], [0, 0, 1.0]])
    K_r = K_l.copy()
    K_r[0, 2] += doffs
    return StereoCalibration(image_size=size, K_left=K_l, D_left=np.zeros(5), K_right=K_r, D_right=np.zeros(5),
                             T_rcam_lcam=make_T(None, [-BASELINE_M, 0.0, 0.0]), source="Middlebury motorcycle")


@pytest.fixture(scope="module")
def moto():
    from skimage import data

    left, right, gt = data.stereo_motorcycle()
    # scikit-image returns RGB images and +inf (not NaN) where there is no truth.
    assert np.isinf(gt).any() and not np.isnan(gt).any()
    gt = np.where(np.isfinite(gt), gt, np.nan).astype(np.float32)
    left, right = np.ascontiguousarray(left[..., ::-1]), np.ascontiguousarray(right[..., ::-1])
    shifted = np.zeros_like(right)
    shifted[:, SHIFT:] = right[:, :-SHIFT]
    h, w = gt.shape
    valid = np.isfinite(gt) & (np.arange(w)[None, :] - (gt - SHIFT) < w - 1)  # match still inside the image
    return {"left": left, "right": shifted, "gt": gt - SHIFT, "valid": valid, "size": (w, h),
            "calib": _calibration(DOFFS + SHIFT, (w, h))}


class TestRectifiedCalibration:
    def test_recognised_and_kept(self, moto):
        cal = moto["calib"]
        assert cal.is_rectified
        rect = cal.rectify()
        np.testing.assert_allclose(rect.T_rect_lcam, np.eye(4))
        np.testing.assert_allclose(rect.T_rect_rcam, np.eye(4))
        assert rect.focal_px == pytest.approx(F_PX)
        assert rect.baseline_m == pytest.approx(BASELINE_M)
        assert rect.doffs_px == pytest.approx(DOFFS + SHIFT)
        half = cal.rectify((moto["size"][0] // 2, moto["size"][1] // 2)) if moto["size"][0] % 2 == 0 else None
        if half is not None:
            assert half.doffs_px == pytest.approx((DOFFS + SHIFT) / 2)

    def test_distorted_or_rotated_is_not_rectified(self, moto):
        from dataclasses import replace

        cal = moto["calib"]
        assert not replace(cal, D_left=np.array([0.01, 0, 0, 0, 0.0])).is_rectified
        assert not replace(cal, T_rcam_lcam=make_T(cv2.Rodrigues(np.array([0.0, 0.01, 0.0]))[0], [-0.19, 0, 0])).is_rectified
        zd = _calibration(0.0, moto["size"])
        assert zd.is_rectified and zd.rectify().doffs_px == 0.0

    def test_rectifier_is_the_identity_at_native_size(self, moto):
        rect = Rectifier(moto["calib"], moto["size"])
        L, R = rect(moto["left"], moto["right"])
        np.testing.assert_array_equal(L, moto["left"])
        np.testing.assert_array_equal(R, moto["right"])

    def test_row_offset_of_the_right_camera_is_corrected(self, moto):
        """A right camera whose cy is 2 px lower: the rectifier moves its image up by 2 rows."""
        from dataclasses import replace

        cal = moto["calib"]
        K_r = cal.K_right.copy()
        K_r[1, 2] += 2.0
        low = np.zeros_like(moto["right"])
        low[2:] = moto["right"][:-2]
        L, R = Rectifier(replace(cal, K_right=K_r), moto["size"])(moto["left"], low)
        np.testing.assert_array_equal(R[:-2], moto["right"][:-2])

    def test_q_matrix_matches_opencv_reprojection(self, moto):
        rect = moto["calib"].rectify()
        d = np.full((4, 5), -10.0, np.float32)
        d[1, 2] = 12.5
        pts = cv2.reprojectImageTo3D(d, rect.Q)
        z = disparity_to_depth(d, rect.focal_px, rect.baseline_m, doffs_px=rect.doffs_px)
        np.testing.assert_allclose(pts[..., 2], z, rtol=1e-5)
        np.testing.assert_allclose(z[1, 2], F_PX * BASELINE_M / (12.5 + DOFFS + SHIFT), rtol=1e-6)


@pytest.fixture(scope="module")
def estimate(moto):
    """The auto range (``range = "auto"``, before "tight" became the default) and SGBM on the shifted pair."""
    cfg = DisparityConfig(range="auto")
    doffs = moto["calib"].rectify().doffs_px
    sr = estimate_search_range(moto["left"], moto["right"], cfg, doffs_px=doffs)
    return sr, make_disparity(cfg, search=sr)(moto["left"], moto["right"])


def test_tight_range_covers_the_signed_truth(moto):
    """The default "tight" range on the shifted pair: inside what "auto" searches, still covering the signed
    truth's 2..98 %, never beyond infinity, and as many pixels within 2 px of the truth there."""
    doffs = moto["calib"].rectify().doffs_px
    tight = estimate_search_range(moto["left"], moto["right"], DisparityConfig(), doffs_px=doffs)
    auto = estimate_search_range(moto["left"], moto["right"], DisparityConfig(range="auto"), doffs_px=doffs)
    gt, valid = moto["gt"], moto["valid"]
    lo, hi = np.percentile(gt[valid], [2, 98])
    assert tight.source == "tight" and tight.num_disparities % 16 == 0
    assert tight.min_disparity <= lo and tight.max_disparity >= hi and tight.min_disparity >= -(DOFFS + SHIFT)
    assert tight.num_disparities < auto.num_disparities
    inside = valid & (gt > tight.min_disparity + 1) & (gt < tight.max_disparity - 1)
    good = [(np.isfinite(d) & (np.abs(d - gt) < 2))[inside].mean() for d in
            (make_disparity(DisparityConfig(), search=sr)(moto["left"], moto["right"]) for sr in (tight, auto))]
    assert good[0] >= good[1] - 0.01, good


class TestSignedDisparity:
    def test_auto_range_covers_the_signed_truth(self, moto, estimate):
        sr, _ = estimate
        gt = moto["gt"][moto["valid"]]
        lo, hi = np.percentile(gt, [2, 98])
        assert sr.source == "auto" and sr.matches >= 100
        assert sr.min_disparity < 0 and sr.min_disparity % 16 == 0 and sr.num_disparities % 16 == 0
        assert sr.min_disparity <= lo and sr.max_disparity >= hi
        assert sr.min_disparity >= -(DOFFS + SHIFT)  # never beyond infinity

    def test_negative_disparities_are_recovered(self, moto, estimate):
        _, d = estimate
        gt, valid = moto["gt"], moto["valid"]
        neg = valid & (gt < -2)
        assert neg.sum() > 20000
        err = np.abs(d - gt)
        # Figures of the unshifted pair with the fixed 0..64 range (docs/stereo.md): EPE ~1.0 px, bad-2 ~18 %.
        found = np.isfinite(d) & neg
        assert found.sum() / neg.sum() > 0.75
        assert np.median(err[found]) < 0.5
        ok = np.isfinite(d) & valid
        assert np.mean(err[ok]) < 1.6
        assert np.mean(err[ok] > 2.0) < 0.15

    def test_depth_equals_truth_of_the_unshifted_geometry(self, moto, estimate):
        """Depth through the Reprojector (f b / (d + doffs)) against the truth depth f b / (d_true + doffs)."""
        _, d = estimate
        rect = moto["calib"].rectify()
        rp = Reprojector(rect, np.eye(4), ReconstructionConfig(min_depth_m=0.1, max_depth_m=100.0, voxel_m=0.0))
        valid = moto["valid"]
        res = rp(d, valid, keep_rect=True)
        z_true = F_PX * BASELINE_M / (moto["gt"] + SHIFT + DOFFS)  # = the unshifted pair's depth
        ok = np.isfinite(res.depth_m) & valid
        rel = np.abs(res.depth_m[ok] - z_true[ok]) / z_true[ok]
        assert np.median(rel) < 0.01
        assert np.mean(rel < 0.05) > 0.85
        # The cloud's z is the same depth map (identity hand-eye, rectified = lcam).
        assert res.points_rect[:, 2].min() > 0

    def test_fixed_non_negative_range_loses_the_negative_part(self, moto):
        """What SafeAR did before: 0..48 marks every negative-disparity pixel invalid or wrong."""
        d = make_disparity(DisparityConfig(range="fixed"))(moto["left"], moto["right"])
        neg = moto["valid"] & (moto["gt"] < -2)
        right = np.isfinite(d) & (np.abs(d - moto["gt"]) < 2)
        assert (right & neg).sum() / neg.sum() < 0.05

    def test_border_padding_matches_up_to_the_edges(self, moto):
        sr = SearchRange(-32, 96)
        pad = make_disparity(DisparityConfig(), search=sr)(moto["left"], moto["right"])
        off = make_disparity(DisparityConfig(pad_borders="off"), search=sr)(moto["left"], moto["right"])
        edge = np.zeros(moto["gt"].shape, bool)
        edge[:, :63] = True
        edge &= moto["valid"]
        assert np.isfinite(off[edge]).mean() < 0.01
        good = np.isfinite(pad) & (np.abs(pad - moto["gt"]) < 2)
        assert good[edge].mean() > 0.4  # measured 0.49 (the whole image: about 0.8)


def test_working_size_keeps_the_native_aspect():
    from pipeline.perception.preprocess import working_size

    assert working_size((1920, 1080), (640, 360)) == (640, 360)
    assert working_size((1280, 960), (640, 360)) == (640, 480)
    assert working_size((741, 500), (640, 360)) == (640, 432)


def test_vessel_window_reaches_right_for_negative_disparities():
    from pipeline.perception.disparity import vessel_window

    m = np.zeros((50, 200), bool)
    m[10:20, 100:120] = True
    rows, cols = vessel_window(m, margin=4, search=48 - 32, min_disparity=-32)
    assert (cols.start, cols.stop) == (100 - 4 - 16, 120 + 4 + 32)
    assert (rows.start, rows.stop) == (6, 24)


def test_runner_estimates_the_range_at_start_and_on_reregister(moto):
    """The pipeline on offset-rectified input: frame 0 estimates a signed range (in its messages), later frames
    keep it, a re-register request estimates again."""
    from pipeline.config import load_config
    from pipeline.runner import Pipeline
    from pipeline.types import StereoFrame

    cfg = load_config(None, {"segmentation": {"method": "colour"}, "disparity": {"region": "frame", "range": "auto"}})
    frame = StereoFrame(seq=0, stamp_s=0.0, left=moto["left"], right=moto["right"], psm1=None, psm2=None)
    with Pipeline(cfg, moto["calib"], None, render=False) as pipe:
        r0 = pipe(frame)
        assert pipe.rectified.size == (640, 432)
        sr = pipe.search_range
        assert sr.source == "auto" and sr.min_disparity < 0
        assert any(m.startswith("disparity search") for m in r0.messages), r0.messages
        r1 = pipe(frame)
        assert not any(m.startswith("disparity search") for m in r1.messages)
        pipe.request_global_registration()
        r2 = pipe(frame)
        assert any(m.startswith("disparity search") for m in r2.messages)
    d = r0.disparity_px
    assert np.isfinite(d).mean() > 0.7 and np.nanmin(d) < -10
