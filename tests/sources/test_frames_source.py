"""frames:DIR: pairing by file stem, orphan/duplicate errors, timestamps, kinematics, damaged frames, and a run."""

from __future__ import annotations

import re

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.config import load_config
from pipeline.geometry.calibration import StereoCalibration
from pipeline.geometry.transforms import make_T
from pipeline.sources import SourceError
from pipeline.sources.factory import open_source
from pipeline.sources.frames import FramesError, FramesSource, natural_key
from pipeline.types import Status

W, H = 128, 96


def _img(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (3, 3), 0)


def _folder(root: Path, stems, *, ext=".png", right_ext=None) -> Path:
    for eye in ("left", "right"):
        (root / eye).mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(stems):
        cv2.imwrite(str(root / "left" / f"{s}{ext}"), _img(i))
        cv2.imwrite(str(root / "right" / f"{s}{right_ext or ext}"), _img(100 + i))
    return root


def _calibration() -> StereoCalibration:
    K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
    return StereoCalibration(image_size=(W, H), K_left=K, D_left=np.zeros(5), K_right=K.copy(), D_right=np.zeros(5),
                             T_rcam_lcam=make_T(None, [-0.005, 0, 0]))


def test_natural_order():
    assert sorted(["f10", "f2", "f1"], key=natural_key) == ["f1", "f2", "f10"]


def test_pairs_by_stem_in_natural_order(tmp_path):
    root = _folder(tmp_path, ["frame10", "frame2", "frame1"], ext=".jpg", right_ext=".tiff")
    src = FramesSource(root)
    assert src.stems == ["frame1", "frame2", "frame10"]
    assert src.num_frames == 3 and src.image_size == (W, H) and src.calibration is None
    frames = list(src)
    assert [f.seq for f in frames] == [0, 1, 2]
    assert [f.stamp_s for f in frames] == pytest.approx([0, 1 / 30, 2 / 30])
    assert frames[0].left.shape == (H, W, 3) and frames[0].psm1 is None and frames[0].psm2 is None
    np.testing.assert_array_equal(frames[0].right, cv2.imread(str(root / "right" / "frame1.tiff")))


def test_orphans_and_duplicates_are_listed(tmp_path):
    root = _folder(tmp_path, ["a", "b", "c"])
    (root / "right" / "c.png").unlink()
    cv2.imwrite(str(root / "right" / "z.png"), _img(9))
    cv2.imwrite(str(root / "left" / "b.jpg"), _img(9))
    with pytest.raises(FramesError) as info:
        FramesSource(root)
    msg = str(info.value)
    assert "c.png" in msg and "z.png" in msg and "b.jpg + b.png" in msg
    assert "without a right one" in msg and "without a left one" in msg


def test_missing_eye_folder_and_empty(tmp_path):
    (tmp_path / "left").mkdir()
    with pytest.raises(FramesError, match="no right/ folder"):
        FramesSource(tmp_path)
    (tmp_path / "right").mkdir()
    with pytest.raises(FramesError, match="no image pairs"):
        FramesSource(tmp_path)
    with pytest.raises(SourceError, match="not found"):
        open_source(f"frames:{tmp_path / 'nope'}", load_config())


def test_timestamps_by_stem_and_by_order(tmp_path):
    root = _folder(tmp_path, ["000", "001", "002"])
    pd.DataFrame({"stem": ["002", "000", "001"], "stamp_ns": [3_000_000_000, 1_000_000_000, 2_000_000_000]}).to_csv(
        root / "timestamps.csv", index=False)
    src = FramesSource(root)
    assert src.stamps_s == pytest.approx([1.0, 2.0, 3.0]) and src.fps == pytest.approx(1.0)
    pd.DataFrame({"stamp_s": [0.5, 0.6]}).to_csv(root / "timestamps.csv", index=False)
    with pytest.raises(FramesError, match="2 rows for 3 pairs"):
        FramesSource(root)
    pd.DataFrame({"t": [0.5, 0.6, 0.7]}).to_csv(root / "timestamps.csv", index=False)
    with pytest.raises(FramesError, match="stamp_s"):
        FramesSource(root)


def _kin_row(seq: int, *, nan: bool = False) -> dict:
    row = {"seq": seq, "stamp_s": seq * 0.1}
    for arm, x in (("psm1", 0.01), ("psm2", -0.01)):
        T = np.eye(4)
        T[:3, 3] = [x, 0.0, 0.08]
        for i in range(4):
            for j in range(4):
                row[f"{arm}_T_ecm_tip_{i}{j}"] = float(T[i, j])
        for a, v in zip("xyz", (x, 0.0, 0.0)):
            row[f"{arm}_rcm_ecm_{a}_m"] = v  # the column rule (docs/dataset.md)
        row[f"{arm}_stamp_s"] = seq * 0.1
    if nan:
        row["psm2_T_ecm_tip_03"] = float("nan")
    return row


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_kinematics_in_dataset_columns(tmp_path, fmt):
    root = _folder(tmp_path, ["0", "1", "2"])
    df = pd.DataFrame([_kin_row(0), _kin_row(2, nan=True)])
    getattr(df, f"to_{fmt}")(root / f"kinematics.{fmt}", index=False)
    f0, f1, f2 = list(FramesSource(root))
    np.testing.assert_allclose(f0.psm1.tip_ecm, [0.01, 0, 0.08])
    np.testing.assert_allclose(f0.psm2.rcm_ecm, [-0.01, 0, 0])
    assert f1.psm1 is None and f1.psm2 is None  # no row
    assert f2.psm1 is not None and f2.psm2 is None  # NaN column


def test_corrupt_frame_is_a_visible_degraded_state(tmp_path, caplog):
    """A truncated JPEG: that frame's left image is None with a warning, the pipeline flags LEFT_MISSING and
    keeps going; the next frame is processed."""
    from pipeline.runner import Pipeline

    root = _folder(tmp_path, ["0", "1"], ext=".jpg")
    data = (root / "left" / "0.jpg").read_bytes()
    (root / "left" / "0.jpg").write_bytes(data[:20])
    (root / "right" / "1.jpg").write_bytes(b"")
    src = FramesSource(root)
    frames = list(src)
    assert frames[0].left is None and frames[0].right is not None
    assert frames[1].right is None
    assert "0.jpg cannot be read" in caplog.text
    cfg = load_config(None, {"segmentation": {"method": "colour"}})
    with Pipeline(cfg, _calibration(), None) as pipe:
        r0, r1 = pipe(frames[0]), pipe(frames[1])
    assert r0.status & Status.LEFT_MISSING and r1.status & Status.RIGHT_MISSING
    assert r0.overlay_left is not None and not r0.psm1.known


def test_open_source_with_fps_and_folder_calibration(tmp_path):
    root = _folder(tmp_path, ["a", "b"])
    _calibration().save(root / "calibration.json")
    src = open_source(f"frames:{root}?fps=10", load_config(), frames=1)
    assert src.fps == 10.0 and src.num_frames == 1 and src.calibration is not None
    assert [f.stamp_s for f in src] == [0.0]
    with pytest.raises(SourceError, match="unknown option"):
        open_source(f"frames:{root}?speed=2", load_config())


def test_unknown_kind_lists_frames_and_video():
    with pytest.raises(SourceError, match="frames:DIR, video:LEFT,RIGHT"):
        open_source("nosuch:x", load_config())


def test_run_headless_over_frames(tmp_path):
    """``safear run --source frames:DIR --calibration F``: every frame processed and written, NO DATA distances."""
    from server.run import run_headless

    root = _folder(tmp_path / "rec", [f"{i:03d}" for i in range(3)])
    cal = tmp_path / "cal.json"
    _calibration().save(cal)
    cfg = load_config(None, {"camera": {"calibration": str(cal)}, "segmentation": {"method": "colour"}})
    summary = run_headless(cfg, source=f"frames:{root}", frames=None, out_dir=tmp_path / "out", progress=False)
    assert summary["frames"] == 3
    rows = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    assert rows["psm1_distance_m"].isna().all() and rows["status"].str.contains("PSM1_KINEMATICS_MISSING").all()
    assert (tmp_path / "out" / "overlay_left.mp4").stat().st_size > 0


REPO = Path(__file__).resolve().parents[2]
INVIVO = REPO.parent / "shared" / "data" / "dvrk-invivo"
XML = REPO.parent / "shared" / "data" / "dvrk-calibration" / "CalibrationParameters.xml"


@pytest.mark.slow
@pytest.mark.skipif(not (INVIVO / "left").is_dir() or not XML.is_file(),
                    reason="../shared/data/dvrk-invivo or dvrk-calibration absent")
def test_run_on_the_shared_invivo_frames(tmp_path):
    """Issue 14: ``safear run --source frames:../shared/data/dvrk-invivo --calibration F`` runs all 20 frames
    with overlays, no stage error, distances NO DATA (no kinematics), a vessel cloud wherever a mask was found."""
    import argparse

    from server.cli.calibrate import cmd_rectified
    from server.run import run_headless

    cal = tmp_path / "invivo.json"
    args = argparse.Namespace(opencv_xml=XML, size=(1920, 1080), crop=(310, 20, 1280, 960), units="mm", alpha=-1.0,
                              zero_disparity=False, frames=None, out=cal)
    assert cmd_rectified(args) == 0
    cfg = load_config(None, {"camera": {"calibration": str(cal)}})
    summary = run_headless(cfg, source=f"frames:{INVIVO}", frames=None, out_dir=tmp_path / "out", progress=False)
    assert summary["frames"] == 20
    rows = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    assert not rows["status"].str.contains("STAGE_ERROR|FRAME_CORRUPT|LEFT_MISSING|RIGHT_MISSING").any()
    assert rows["psm1_distance_m"].isna().all() and rows["psm2_distance_m"].isna().all()
    segmented = ~rows["status"].str.contains("EMPTY_MASK")
    assert (rows.loc[segmented, "vessel_points"] > 0).all()
    assert re.match(r"disparity search -\d+\.\.", rows["messages"][0])  # a signed range (tight: -24..23 here)
    for eye in ("left", "right"):
        cap = cv2.VideoCapture(str(tmp_path / "out" / f"overlay_{eye}.mp4"))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 20 and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 640
        cap.release()
