"""Overlay videos that a browser plays: H.264 (yuv420p, MP4, moov atom first) through PyAV's bundled FFmpeg.

OpenCV's ``VideoWriter`` in the pip wheels writes MPEG-4 Part 2 (``mp4v``), which Chrome, Firefox and Safari
refuse; PyAV's wheels ship FFmpeg with libx264, so no system FFmpeg is needed. When PyAV or its H.264 encoder
is missing the writer falls back to OpenCV's ``mp4v`` and says so in ``warning`` (``safear run`` copies it into
summary.json), rather than writing nothing or failing the run.
"""

from __future__ import annotations

import logging
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger(__name__)

H264_ENCODERS = ("libx264", "h264")


class VideoWriter:
    """Writes BGR uint8 frames of one size to an MP4 file: H.264 when it can, else MPEG-4 Part 2.

    Args:
        path: the ``.mp4`` file to write.
        fps: frame rate, Hz (stored as a rational, e.g. 30 or 30000/1001).
        size: (width, height) px of every frame; odd sizes are padded by one edge pixel (yuv420p needs even).
        crf: x264 constant rate factor (18 visually lossless .. 28 small); 20 keeps the gauges' digits sharp.
        preset: x264 speed preset; "veryfast" costs about 3-3.7 CPU-ms a 640x360 frame (mp4v: 1.3-1.5).

    Attributes: ``codec`` ("h264" or "mp4v"), ``warning`` (None, or why the fallback was taken), ``frames``.
    Has ``write(img)`` and ``release()`` like ``cv2.VideoWriter``.
    """

    def __init__(self, path: str | Path, *, fps: float, size: tuple[int, int], crf: int = 20,
                 preset: str = "veryfast"):
        self.path = Path(path)
        self.size = (int(size[0]), int(size[1]))
        self.frames = 0
        self.warning: str | None = None
        self._even = (self.size[0] + self.size[0] % 2, self.size[1] + self.size[1] % 2)
        self._container = self._stream = self._cv = None
        try:
            self._open_av(fps, crf, preset)
            self.codec = "h264"
        except Exception as exc:  # ImportError, no encoder in the wheel, an FFmpeg error opening the file
            self.warning = (f"{self.path.name}: H.264 unavailable ({type(exc).__name__}: {exc}); wrote MPEG-4 "
                            "Part 2 (mp4v), which web browsers do not play")
            log.warning("%s", self.warning)
            self._close_av()
            self._cv = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), self.size)
            self.codec = "mp4v"

    def _open_av(self, fps: float, crf: int, preset: str) -> None:
        import av

        encoder = next((name for name in H264_ENCODERS if _has_encoder(av, name)), None)
        if encoder is None:
            raise RuntimeError("PyAV's FFmpeg has no H.264 encoder")
        rate = Fraction(float(fps)).limit_denominator(1001)
        # +faststart: the index goes before the data, so a browser starts playing before the whole file loads.
        self._container = av.open(str(self.path), mode="w", options={"movflags": "+faststart"})
        stream = self._container.add_stream(encoder, rate=rate)
        stream.width, stream.height = self._even
        stream.pix_fmt = "yuv420p"  # the only chroma format every browser's H.264 decoder takes
        stream.options = {"crf": str(int(crf)), "preset": preset}
        self._stream = stream
        self._av = av

    def write(self, img: np.ndarray) -> None:
        """Append one (height, width, 3) BGR uint8 frame of the writer's size."""
        if img.shape[:2] != (self.size[1], self.size[0]):
            raise ValueError(f"frame is {img.shape[1]}x{img.shape[0]}, the video {self.size[0]}x{self.size[1]}")
        if self._cv is not None:
            self._cv.write(img)
        else:
            if self._even != self.size:
                img = cv2.copyMakeBorder(img, 0, self._even[1] - self.size[1], 0, self._even[0] - self.size[0],
                                         cv2.BORDER_REPLICATE)
            # OpenCV's I420 is BT.601 limited range, what decoders assume for untagged H.264, and rounds as
            # swscale's accurate mode does (its default mode shifts colours by 1-2 levels) at a seventh of the cost.
            yuv = cv2.cvtColor(img, cv2.COLOR_BGR2YUV_I420)
            frame = self._av.VideoFrame.from_ndarray(yuv, format="yuv420p")
            frame.pts = self.frames
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
        self.frames += 1

    def release(self) -> None:
        """Flush the encoder and close the file (idempotent)."""
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        if self._stream is not None:
            try:
                for packet in self._stream.encode(None):
                    self._container.mux(packet)
            finally:
                self._close_av()

    def _close_av(self) -> None:
        if self._container is not None:
            self._container.close()
        self._container = self._stream = None

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _has_encoder(av: object, name: str) -> bool:
    try:
        av.codec.Codec(name, "w")  # type: ignore[attr-defined]
    except Exception:  # UnknownCodecError (its class moved between PyAV releases)
        return False
    return True
