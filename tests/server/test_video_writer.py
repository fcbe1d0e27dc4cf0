"""Overlay videos browsers play: H.264 through PyAV, read back by PyAV and OpenCV; mp4v fallback with a warning."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from server.video_writer import VideoWriter

av = pytest.importorskip("av")
_I = av.video.reformatter.Interpolation
ACCURATE = _I.BICUBIC | _I.ACCURATE_RND | _I.FULL_CHR_H_INT  # decode as a browser does, without swscale's bias


def frames(n: int, size: tuple[int, int]) -> list[np.ndarray]:
    """Frames whose mean brightness encodes the index (so order and count can be checked after lossy coding)."""
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w]
    base = ((xx + yy) % 64).astype(np.uint8)
    return [np.dstack([base, base, base]) + np.uint8(20 * k) for k in range(n)]


def test_h264_codec_frame_count_and_content(tmp_path):
    imgs = frames(12, (640, 360))
    path = tmp_path / "o.mp4"
    with VideoWriter(path, fps=30.0, size=(640, 360)) as w:
        for img in imgs:
            w.write(img)
    assert w.codec == "h264" and w.warning is None and w.frames == 12
    with av.open(str(path)) as f:
        stream = f.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.average_rate == 30
        assert stream.codec_context.pix_fmt == "yuv420p"  # what browsers decode
        decoded = [fr.reformat(format="bgr24", interpolation=ACCURATE).to_ndarray() for fr in f.decode(video=0)]
    assert len(decoded) == 12
    means = [d.mean() for d in decoded]
    assert np.allclose(means, [i.mean() for i in imgs], atol=1.0)  # same frames, in order, colours kept
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").lower() in (b"avc1", b"h264")
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    cap.release()


def test_odd_size_is_padded_not_refused(tmp_path):
    path = tmp_path / "odd.mp4"
    with VideoWriter(path, fps=25.0, size=(321, 181)) as w:
        for img in frames(3, (321, 181)):
            w.write(img)
    with av.open(str(path)) as f:
        s = f.streams.video[0]
        assert s.codec_context.name == "h264" and (s.width, s.height) == (322, 182)
        assert sum(1 for _ in f.decode(video=0)) == 3


def test_wrong_frame_size_is_an_error(tmp_path):
    with VideoWriter(tmp_path / "x.mp4", fps=30.0, size=(64, 36)) as w:
        with pytest.raises(ValueError, match="64x36"):
            w.write(np.zeros((36, 65, 3), np.uint8))


def test_fallback_without_pyav_writes_mp4v_and_says_so(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "av", None)  # import av -> ImportError
    path = tmp_path / "f.mp4"
    with VideoWriter(path, fps=30.0, size=(160, 90)) as w:
        for img in frames(5, (160, 90)):
            w.write(img)
    assert w.codec == "mp4v" and "H.264 unavailable" in w.warning and "browsers" in w.warning
    monkeypatch.undo()
    with av.open(str(path)) as f:
        assert f.streams.video[0].codec_context.name == "mpeg4"  # MPEG-4 Part 2
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    cap.release()
