"""The pipeline runner: bad input gives a clear status and NO DATA, never a crash; the loop keeps running."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.runner import STAGES, Pipeline, build_pipeline
from pipeline.types import PsmKinematics, Status


@pytest.fixture()
def pipe(cfg, sim_source):
    """A fresh pipeline per test (registration state must not leak between tests)."""
    return build_pipeline(cfg, sim_source)


@pytest.fixture(scope="module")
def good_frame(sim_source):
    return sim_source.frame(40)


def _gauge_roi(img, pipe, side):
    x, y, w, h = pipe.renderer.gauge_rect(side)
    return img[y : y + h, x : x + w]


def gauge_shows_no_data(pipe, r, side: str, eye: str = "left") -> bool:
    """The ``side`` gauge ("left" = PSM2, "right" = PSM1) of the ``eye`` overlay is, pixel for pixel, the
    painter's NO DATA state drawn over the frame's plain rectified image (black when there is none)."""
    overlay = r.overlay_left if eye == "left" else r.overlay_right
    plain = r.plain_left if eye == "left" else r.plain_right
    ref = np.zeros_like(overlay) if plain is None else plain.copy()
    x, y, _, _ = pipe.renderer.gauge_rect(side)
    pipe.renderer.gauge_painter(side).draw(ref, (x, y), float("nan"), no_data=True)
    return bool(np.array_equal(_gauge_roi(overlay, pipe, side), _gauge_roi(ref, pipe, side)))


def stale_banner_shown(img) -> bool:
    """The red "NO DATA - STALE" banner across the middle of the image."""
    h = img.shape[0]
    band = img[int(0.42 * h) : int(0.58 * h)]
    return int(np.count_nonzero((band[..., 2] > 200) & (band[..., 1] < 60) & (band[..., 0] < 60))) > 300


def assert_loop_continues(pipe, frame):
    """The next good frame after bad input is processed normally: both distances known, no NO DATA."""
    r = pipe(frame)
    assert r.psm1.known and r.psm2.known, r.messages
    assert not r.status & (Status.STAGE_ERROR | Status.FRAME_CORRUPT | Status.LEFT_MISSING | Status.RIGHT_MISSING)
    assert not gauge_shows_no_data(pipe, r, "left") and not gauge_shows_no_data(pipe, r, "right")


def test_good_frame_produces_distances(pipe, good_frame):
    r = pipe(good_frame)
    assert r.status & Status.GLOBAL_REGISTRATION
    assert not r.status & (Status.STAGE_ERROR | Status.FRAME_CORRUPT | Status.EMPTY_MASK)
    assert r.psm1.known and r.psm2.known, r.messages
    assert set(STAGES) | {"total"} == set(r.stage_ms)
    # Segmentation runs beside disparity: the frame takes at least the sum of the other stages.
    assert r.stage_ms["total"] >= sum(r.stage_ms[s] for s in STAGES if s != "segmentation") * 0.99
    assert r.stage_ms["total"] >= r.stage_ms["segmentation"]
    assert r.overlay_left.shape == (360, 640, 3) and r.overlay_left.dtype == np.uint8
    # The gauge numbers are the truth within a few mm on a clean frame.
    t = good_frame.truth
    assert abs(r.psm2.distance_m - t.psm2_distance_m) < 0.004
    assert abs(r.psm1.distance_m - t.psm1_distance_m) < 0.004


@pytest.mark.parametrize("eye, flag", [("left", Status.LEFT_MISSING), ("right", Status.RIGHT_MISSING)])
def test_missing_image(pipe, sim_source, good_frame, eye, flag):
    pipe(good_frame)
    r = pipe(dataclasses.replace(good_frame, seq=good_frame.seq + 1, **{eye: None}))
    assert r.status & flag
    assert not r.psm1.known and not r.psm2.known
    for out in (r.overlay_left, r.overlay_right):  # NO DATA is shown, not nothing
        assert out is not None and out.shape == (360, 640, 3)
        assert stale_banner_shown(out)
    for side in ("left", "right"):
        assert gauge_shows_no_data(pipe, r, side, "left") and gauge_shows_no_data(pipe, r, side, "right")
    assert_loop_continues(pipe, sim_source.frame(41))


CORRUPT_IMAGES = {
    "float, wrong shape": np.zeros((7, 5), np.float64),
    "grey, not BGR": np.zeros((540, 960), np.uint8),
    "BGRA": np.zeros((540, 960, 4), np.uint8),
    "empty": np.zeros((1, 1, 3), np.uint8),
    "not an array": "not an image",
}


def test_corrupt_frame(pipe, sim_source, good_frame):
    """Each kind of corrupt image in turn (one pipeline, so one global registration): flagged, NO DATA, and
    the good frame after it is processed normally."""
    for kind, corrupt in CORRUPT_IMAGES.items():
        r = pipe(dataclasses.replace(good_frame, left=corrupt))
        assert r.status & Status.FRAME_CORRUPT, kind
        assert any(m.startswith("preprocess:") for m in r.messages), (kind, r.messages)
        assert not r.psm1.known and not r.psm2.known, kind
        assert r.overlay_left is not None and r.overlay_left.shape == (360, 640, 3), kind
        assert stale_banner_shown(r.overlay_left) and stale_banner_shown(r.overlay_right), kind
        assert gauge_shows_no_data(pipe, r, "left") and gauge_shows_no_data(pipe, r, "right"), kind
        assert_loop_continues(pipe, sim_source.frame(41))


def test_left_and_right_of_different_sizes_is_corrupt(pipe, good_frame):
    r = pipe(dataclasses.replace(good_frame, right=good_frame.right[:-2]))
    assert r.status & Status.FRAME_CORRUPT and not r.psm2.known


def test_nan_and_missing_kinematics(pipe, good_frame):
    bad = PsmKinematics(T_ecm_tip=np.full((4, 4), np.nan), rcm_ecm=np.zeros(3), stamp_s=good_frame.stamp_s)
    r = pipe(dataclasses.replace(good_frame, psm1=bad, psm2=None))
    assert r.status & Status.PSM1_KINEMATICS_MISSING and r.status & Status.PSM2_KINEMATICS_MISSING
    assert not r.psm1.known and not r.psm2.known
    assert not r.status & Status.STAGE_ERROR, r.messages
    assert gauge_shows_no_data(pipe, r, "left") and gauge_shows_no_data(pipe, r, "right")


@pytest.mark.parametrize("which", ["psm1", "psm2"])
def test_one_arm_without_kinematics(pipe, sim_source, good_frame, which):
    """Only the arm whose kinematics are bad (NaN pose, NaN RCM, or none) loses its gauge (PSM1 = right gauge,
    PSM2 = left); the other keeps its distance; the next frame with kinematics is measured again."""
    pipe(good_frame)
    kin = getattr(good_frame, which)
    bad_kinematics = {
        "nan": PsmKinematics(T_ecm_tip=np.full((4, 4), np.nan), rcm_ecm=kin.rcm_ecm, stamp_s=kin.stamp_s),
        "missing": None,
        "nan_rcm": PsmKinematics(T_ecm_tip=kin.T_ecm_tip, rcm_ecm=np.array([np.nan, 0.0, 0.0]), stamp_s=kin.stamp_s),
    }
    flag = Status.PSM1_KINEMATICS_MISSING if which == "psm1" else Status.PSM2_KINEMATICS_MISSING
    other_flag = Status.PSM2_KINEMATICS_MISSING if which == "psm1" else Status.PSM1_KINEMATICS_MISSING
    bad_side, good_side = ("right", "left") if which == "psm1" else ("left", "right")
    for kind, bad in bad_kinematics.items():
        r = pipe(dataclasses.replace(good_frame, seq=good_frame.seq + 1, **{which: bad}))
        assert r.status & flag and not r.status & other_flag, kind
        assert not getattr(r, which).known, kind
        assert (r.psm2 if which == "psm1" else r.psm1).known, kind
        for eye in ("left", "right"):
            assert gauge_shows_no_data(pipe, r, bad_side, eye), kind
            assert not gauge_shows_no_data(pipe, r, good_side, eye), kind
        assert not stale_banner_shown(r.overlay_left), kind
        assert_loop_continues(pipe, sim_source.frame(41))


def test_empty_mask(pipe, sim_source, good_frame):
    grey_l = np.full_like(good_frame.left, 128)
    grey_r = np.full_like(good_frame.right, 128)
    r = pipe(dataclasses.replace(good_frame, left=grey_l, right=grey_r))
    assert r.status & Status.EMPTY_MASK
    assert r.vessel_mask is not None and not r.vessel_mask.any()
    # Nothing was ever registered and there is no cloud: no distance can be known.
    assert not r.psm1.known and not r.psm2.known
    assert gauge_shows_no_data(pipe, r, "left") and gauge_shows_no_data(pipe, r, "right")
    assert not r.status & Status.STAGE_ERROR, r.messages
    assert_loop_continues(pipe, sim_source.frame(41))


def test_loop_recovers_after_bad_frames(pipe, sim_source, good_frame):
    pipe(dataclasses.replace(good_frame, left=None))
    pipe(dataclasses.replace(good_frame, psm2=None))
    r = pipe(sim_source.frame(41))
    assert r.psm1.known and r.psm2.known, r.messages


def test_stale_frame_is_flagged(pipe, good_frame):
    r = pipe(dataclasses.replace(good_frame, stale=True))
    assert r.status & Status.STALE


def test_unreadable_mesh_is_a_clear_error(tmp_path, cfg):
    from pipeline.registration.preop import PreopError, load_preop_model

    bad = tmp_path / "vessel.stl"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(PreopError, match="vessel.stl"):
        load_preop_model(bad)
    with pytest.raises(PreopError):
        load_preop_model(tmp_path / "absent.ply")


@pytest.mark.parametrize("content", [b"\x00garbage", None])
def test_unreadable_mesh_file_keeps_the_loop_running(tmp_path, cfg, sim_source, good_frame, content):
    """A configured pre-op mesh that is corrupt or absent: every frame says so, the overlay shows NO PRE-OP
    MODEL instead of a model, the gauges still show the cloud distance, and frames keep coming."""
    bad = tmp_path / "vessel.stl"
    if content is not None:
        bad.write_bytes(content)
    pipe = build_pipeline(cfg.updated({"registration": {"preop_mesh": str(bad)}}), sim_source)
    assert pipe.preop is None and "vessel.stl" in pipe.preop_error
    for frame in (good_frame, sim_source.frame(41)):
        r = pipe(frame)
        assert r.status & Status.PREOP_MISSING
        assert any(m.startswith("preop:") and "vessel.stl" in m for m in r.messages), r.messages
        assert r.psm2.source == "cloud" and r.psm2.known  # the cloud distance needs no model
        assert r.registration.T_ecm_preop is None
        ref = pipe.renderer(r.plain_left, r.plain_right, T_ecm_preop=None, psm1=r.psm1, psm2=r.psm2,
                            status=r.status, contact=(r.contact_psm1, r.contact_psm2),
                            tools=pipe._tool_models(frame, r.status))  # with the instrument models (issue 20)
        np.testing.assert_array_equal(r.overlay_left, ref[0])   # the NO PRE-OP MODEL overlay, nothing else
        yellow = (r.overlay_left[..., 1] > 150) & (r.overlay_left[..., 2] > 200) & (r.overlay_left[..., 0] < 60)
        assert np.count_nonzero(yellow[: int(0.2 * yellow.shape[0])]) > 100  # the banner's text and frame


def test_pipeline_without_preop_model(cfg, sim_source, good_frame):
    pipe = Pipeline(cfg, sim_source.calibration, None)
    r = pipe(good_frame)
    assert r.status & Status.PREOP_MISSING
    # The cloud distance still works without a model.
    assert r.psm2.source in ("cloud", "none")


def test_operator_reregistration(pipe, sim_source):
    pipe(sim_source.frame(40))
    r = pipe(sim_source.frame(41))
    assert r.registration.mode == "icp"
    pipe.request_global_registration()
    r = pipe(sim_source.frame(42))
    assert r.registration.mode == "global" and r.status & Status.GLOBAL_REGISTRATION


def test_concurrent_and_sequential_pipelines_agree(cfg, sim_source):
    """Running segmentation and the right eye on the worker thread changes timing only, not results."""
    frames = [sim_source.frame(40), sim_source.frame(41)]
    with build_pipeline(cfg, sim_source, concurrent=True) as conc, build_pipeline(cfg, sim_source, concurrent=False) as seq:
        assert conc._pool is not None and seq._pool is None
        for frame in frames:
            a, b = conc(frame), seq(frame)
            np.testing.assert_array_equal(a.plain_left, b.plain_left)
            np.testing.assert_array_equal(a.plain_right, b.plain_right)
            np.testing.assert_array_equal(a.disparity_px, b.disparity_px)
            np.testing.assert_array_equal(a.vessel_mask, b.vessel_mask)
            np.testing.assert_array_equal(a.vessel_cloud_ecm, b.vessel_cloud_ecm)
            assert a.status == b.status
            # Open3D's RANSAC is multithreaded: poses (hence distances) agree to ICP convergence, not bits.
            assert a.psm2.cloud_distance_m == b.psm2.cloud_distance_m
            assert abs(a.psm2.distance_m - b.psm2.distance_m) < 2e-4
            assert a.stage_ms["segmentation"] > 0 and a.stage_ms["disparity"] > 0
    assert conc._pool is None  # closed by the context manager


def test_forked_child_gets_its_own_worker(pipe, good_frame):
    """A process forked after the pipeline was built (a server worker, say) has no worker thread; the pipeline
    notices and starts one instead of waiting forever on the parent's."""
    import multiprocessing as mp

    pipe(good_frame)
    ctx = mp.get_context("fork")
    queue = ctx.Queue()

    def child():
        r = pipe(good_frame)
        queue.put((r.psm2.known, int(r.status)))

    proc = ctx.Process(target=child)
    proc.start()
    known, status = queue.get(timeout=120)
    proc.join(timeout=30)
    assert known and proc.exitcode == 0
    assert not Status(status) & Status.STAGE_ERROR


def test_streamed_frames_equal_frame_by_frame_results(cfg, sim_source):
    """``Pipeline.stream`` overlaps stages 1-4 of the next frame with 5-7 of this one; stages 1-4 keep no state,
    so each streamed result equals the frame-by-frame one (to RANSAC's thread nondeterminism on frame 1)."""
    frames = [sim_source.frame(i) for i in (40, 41, 42, 43)]
    with build_pipeline(cfg, sim_source) as one, build_pipeline(cfg, sim_source) as streamed:
        expected = [one(f) for f in frames]
        got = list(streamed.stream(iter(frames)))
        assert streamed._streaming is False  # the worker thread is used again after the stream
    assert [r.seq for r in got] == [f.seq for f in frames]
    for a, b in zip(expected, got):
        np.testing.assert_array_equal(a.disparity_px, b.disparity_px)
        np.testing.assert_array_equal(a.vessel_mask, b.vessel_mask)
        np.testing.assert_array_equal(a.vessel_cloud_ecm, b.vessel_cloud_ecm)
        np.testing.assert_array_equal(a.overlay_left.shape, b.overlay_left.shape)
        assert a.status == b.status and a.registration.mode == b.registration.mode
        assert a.psm2.cloud_distance_m == b.psm2.cloud_distance_m
        assert abs(a.psm1.distance_m - b.psm1.distance_m) < 2e-4 and abs(a.psm2.distance_m - b.psm2.distance_m) < 2e-4
        assert b.stage_ms["total"] >= b.stage_ms["registration"] + b.stage_ms["segmentation"]
    assert list(build_pipeline(cfg, sim_source).stream(iter([]))) == []


def test_bad_frames_inside_a_stream(cfg, sim_source, good_frame):
    """A corrupt frame in the middle of a stream is flagged like a single call, and the stream goes on."""
    import dataclasses

    bad = dataclasses.replace(good_frame, seq=99, left=good_frame.left[:10])
    with build_pipeline(cfg, sim_source) as pipe:
        results = list(pipe.stream([good_frame, bad, good_frame]))
    assert [r.seq for r in results] == [good_frame.seq, 99, good_frame.seq]
    assert results[1].status & Status.FRAME_CORRUPT and not results[1].psm1.known
    assert results[2].psm1.known and results[2].psm2.known


def test_vessel_window_matching_equals_whole_frame_on_the_vessel(cfg, sim_source, good_frame):
    """``region = "vessel"`` matches only the vessel's window: on the mask's pixels the disparity equals the
    whole frame's (SGBM's paths settle within the margin), outside the window it is NaN, and the window is
    smaller than the frame."""
    from pipeline.perception.disparity import vessel_window

    frame_cfg = cfg.updated({"disparity": {"region": "frame"}})
    with build_pipeline(cfg, sim_source) as win, build_pipeline(frame_cfg, sim_source) as whole:
        a, b = win(good_frame), whole(good_frame)
    m = a.vessel_mask
    np.testing.assert_array_equal(m, b.vessel_mask)
    same = np.isclose(a.disparity_px[m], b.disparity_px[m], atol=1e-6, equal_nan=True)
    assert same.mean() > 0.999, f"{(~same).sum()} of {m.sum()} mask pixels differ"
    dc = cfg.disparity
    rows, cols = vessel_window(m, margin=dc.region_margin, search=dc.min_disparity + dc.num_disparities)
    outside = np.ones(m.shape, bool)
    outside[rows, cols] = False
    assert outside.any() and np.isnan(a.disparity_px[outside]).all()
    assert (rows.stop - rows.start) * (cols.stop - cols.start) < 0.8 * m.size
    assert abs(a.psm2.distance_m - b.psm2.distance_m) < 5e-4


def test_failed_segmentation_skips_matching(cfg, sim_source, good_frame, monkeypatch):
    """No mask, nothing to reproject: the frame says why (STAGE_ERROR + message) and no disparity is computed."""
    pipe = build_pipeline(cfg, sim_source)

    def broken(*args, **kwargs):
        raise RuntimeError("segmenter exploded")

    monkeypatch.setattr(pipe.segmenter, "__call__", broken, raising=False)
    monkeypatch.setattr(pipe, "segmenter", broken)
    r = pipe(good_frame)
    assert r.status & Status.STAGE_ERROR and r.disparity_px is None and r.vessel_cloud_ecm is None
    assert any("segmenter exploded" in m for m in r.messages)
    assert r.overlay_left is not None  # the overlay still shows (gauges from the last registration / NO DATA)
    pipe.close()


def test_stage_ms_counts_each_stage_once(pipe, good_frame):
    """Each stage's ms is the time spent in it, once: with the distance and rendering stages slowed by a known
    delay per call, their ms are those delays (the two arms' distance calls add up), not a multiple of them."""
    import time

    # the delay dwarfs the stages' real work even on a loaded 2-core machine (rendering alone can take 50 ms
    # there), so "counted once" and "counted twice" stay far apart
    delay_s = 0.2
    pipe(good_frame)  # global registration out of the way
    distancer, renderer = pipe.distancer, pipe.renderer
    calls = {"distance": 0, "rendering": 0}

    def slow(stage, fn):
        def wrapped(*args, **kwargs):
            calls[stage] += 1
            time.sleep(delay_s)
            return fn(*args, **kwargs)
        return wrapped

    # both arms carry the default "cylinder" tool: the distance stage reaches the distancer through pipe.tools
    pipe.tools.cylinder, pipe.renderer = slow("distance", distancer), slow("rendering", renderer)
    r = pipe(good_frame)
    assert calls == {"distance": 2, "rendering": 1}
    assert r.psm1.known and r.psm2.known, r.messages
    t0 = time.perf_counter()
    distancer(good_frame.psm2.tip_ecm, good_frame.psm2.rcm_ecm, cloud_ecm=r.vessel_cloud_ecm,
              T_ecm_preop=r.registration.T_ecm_preop, tracking_ok=True)
    one_call_ms = (time.perf_counter() - t0) * 1e3
    # 2 x 200 ms of sleep plus two real distance calls; counted twice it would be over 800 ms
    assert 2 * delay_s * 1e3 <= r.stage_ms["distance"] < 2 * delay_s * 1e3 + 2 * one_call_ms + 25
    assert delay_s * 1e3 <= r.stage_ms["rendering"] < 2 * delay_s * 1e3
