"""A recording replayed by the console "as a camera" (``open_source_process(..., latest=True)``): read at its own
pace in a child process, each request answered with the newest frame, none queued behind a slow reader."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.geometry.calibration import StereoCalibration
from pipeline.geometry.transforms import make_T
from pipeline.sources.process import open_source_process
from pipeline.sources.process import ProcessSource

W, H, N, FPS = 64, 48, 90, 60.0


def _recording(root: Path) -> Path:
    for eye in ("left", "right"):
        (root / eye).mkdir(parents=True)
        for i in range(N):
            cv2.imwrite(str(root / eye / f"{i:04d}.png"), np.full((H, W, 3), i, np.uint8))
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    StereoCalibration(image_size=(W, H), K_left=K, D_left=np.zeros(5), K_right=K.copy(), D_right=np.zeros(5),
                      T_rcam_lcam=make_T(None, [-0.005, 0, 0])).save(root / "calibration.json")
    return root


def test_a_slow_reader_gets_the_newest_frame_and_the_end(cfg, tmp_path):
    spec = f"frames:{_recording(tmp_path / 'rec')}?fps={FPS:g}"
    src = open_source_process(spec, cfg, prefetch=False, realtime=True, latest=True)
    try:
        assert isinstance(src, ProcessSource) and src.latest and src.num_frames == N
        t0 = time.monotonic()
        seqs = []
        for frame in src:
            seqs.append(frame.seq)
            assert int(frame.left[0, 0, 0]) == frame.seq  # the frame's own images
            time.sleep(0.1)  # a pipeline at 10 fps behind a 60 fps recording
        took = time.monotonic() - t0
    finally:
        src.close()
    gaps = np.diff(seqs)
    # the recording keeps its own pace (1.5 s), the reader sees every ~6th frame, in order, and the last one
    assert took < N / FPS + 0.6
    assert np.all(gaps > 0) and np.median(gaps) >= 4
    assert seqs[-1] >= N - 8 and len(seqs) <= N / 4


def test_without_latest_a_recording_stays_in_process(cfg, tmp_path):
    spec = f"frames:{_recording(tmp_path / 'rec')}"
    src = open_source_process(spec, cfg, prefetch=False, realtime=True)
    assert not isinstance(src, ProcessSource)


def test_the_console_reads_such_a_replay_continuously(cfg, tmp_path):
    # The console's reader asks for frames back to back ("latest" feed): each request is answered with the
    # child's newest frame, so the newest frame is already received when the pipeline takes one (asking just in
    # time, "demand", left it one transfer and a slot wait older: source leg p50 15-16 -> 9-12 ms on a 30 fps bag).
    from server.console.loop import CameraPaced, resolve_feed_mode

    spec = f"frames:{_recording(tmp_path / 'rec')}?fps={FPS:g}"
    src = open_source_process(spec, cfg, prefetch=False, realtime=True, latest=True)
    try:
        assert resolve_feed_mode("auto", src) == "latest"
        assert resolve_feed_mode("demand", src) == "demand"
    finally:
        src.close()
    inproc = open_source_process(spec, cfg, prefetch=False, realtime=True)
    assert resolve_feed_mode("auto", inproc) == "demand"           # a recording read on request (safear run)
    assert resolve_feed_mode("auto", CameraPaced(inproc)) == "latest"
