"""Test doubles for the console: a paced source of tiny stereo frames and a pipeline that returns
FrameResults with synthetic 640x360 overlay/plain images (no perception at all)."""

from __future__ import annotations

import itertools
import math
import threading
import time

import cv2
import numpy as np
import trimesh

from pipeline.geometry.transforms import from_euler
from pipeline.sim.camera import sim_calibration
from pipeline.sim.config import SimConfig
from pipeline.types import (
    FrameResult,
    InstrumentDistance,
    PsmKinematics,
    RegistrationState,
    Status,
    StereoFrame,
)

WORK = (640, 360)
BASE_URL = "http://127.0.0.1:8000"
"""TestClient base URL: a loopback Host, as the console's auth policy expects when bound to loopback."""
WS_TEST_HOSTS = frozenset({"testserver"})
"""Starlette's TestClient sends ``Host: testserver`` on WebSocket handshakes whatever its base URL; apps under
test accept it beside the loopback names (``AuthPolicy.extra_hosts``)."""


class FakeSource:
    """Yields StereoFrames at ``fps`` (paced like a live camera when ``realtime``); stamps on its own clock
    starting at 0 s. ``frames`` None: endless. ``fail_every``: every n-th frame raises."""

    def __init__(self, fps: float = 30.0, *, frames: int | None = None, realtime: bool = True,
                 fail_every: int = 0, name: str = "fake") -> None:
        self.fps = fps
        self.frames = frames
        self.realtime = realtime
        self.fail_every = fail_every
        self.name = name
        self.calibration = sim_calibration(SimConfig(width=640, height=360, focal_px=400.0))
        tube = trimesh.creation.cylinder(radius=0.003, height=0.04, sections=16)
        tube.apply_transform(from_euler([0.0, 90.0, 0.0]))
        self.preop_vertices = np.asarray(tube.vertices, float)
        self.preop_faces = np.asarray(tube.faces, np.int32)
        self.num_frames = frames
        self.closed = False
        self.yielded = 0
        self._img = np.zeros((36, 64, 3), np.uint8)

    def __iter__(self):
        t0 = time.perf_counter()
        counter = itertools.count() if self.frames is None else range(self.frames)
        for i in counter:
            if self.closed:
                return
            if self.realtime:
                delay = t0 + i / self.fps - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            if self.fail_every and i % self.fail_every == self.fail_every - 1:
                # a bad frame: both images and kinematics missing (flagged by the pipeline; the loop carries on)
                yield StereoFrame(seq=i, stamp_s=i / self.fps, left=None, right=None, psm1=None, psm2=None)
                continue
            t = i / self.fps
            psm = lambda side: PsmKinematics(  # noqa: E731
                T_ecm_tip=from_euler([0, 0, 0], [side * 0.01, 0.0, 0.09 + 0.005 * math.sin(t)]),
                rcm_ecm=np.array([side * 0.05, -0.03, -0.02]), stamp_s=t,
            )
            self.yielded += 1
            yield StereoFrame(seq=i, stamp_s=t, left=self._img, right=self._img, psm1=psm(1.0), psm2=psm(-1.0))

    def close(self) -> None:
        self.closed = True


class FakePipeline:
    """FrameResult per frame: distances that vary smoothly, images with the frame number written in."""

    def __init__(self, cfg=None, source=None, *, raise_every: int = 0, delay_s: float = 0.0) -> None:
        self.cfg = cfg
        self.calibration = getattr(source, "calibration", None)
        self.raise_every = raise_every
        self.delay_s = delay_s
        self.global_requests = 0
        self.calls = 0
        self._lock = threading.Lock()
        base = np.zeros((WORK[1], WORK[0], 3), np.uint8)
        base[:, :, 0] = np.linspace(40, 120, WORK[0], dtype=np.uint8)[None, :]
        base[:, :, 2] = np.linspace(30, 90, WORK[1], dtype=np.uint8)[:, None]
        self._base = base

    def request_global_registration(self) -> None:
        with self._lock:
            self.global_requests += 1

    def __call__(self, frame: StereoFrame) -> FrameResult:
        self.calls += 1
        if self.raise_every and self.calls % self.raise_every == 0:
            raise RuntimeError(f"synthetic pipeline failure on frame {frame.seq}")
        if self.delay_s:
            time.sleep(self.delay_s)
        status = Status.OK
        if frame.left is None:
            status |= Status.LEFT_MISSING
        if frame.right is None:
            status |= Status.RIGHT_MISSING
        t = frame.stamp_s
        d1 = 0.02 + 0.01 * math.sin(t)
        d2 = 0.03 + 0.01 * math.cos(t)
        psm1 = InstrumentDistance(
            distance_m=d1, source="mesh", mesh_distance_m=d1, cloud_distance_m=d1 + 0.001,
            point_on_instrument_ecm=np.array([0.01, 0.0, 0.09]), point_on_vessel_ecm=np.array([0.01, 0.0, 0.09 + d1]),
            tip_ecm=np.array([0.01, 0.0, 0.09]), rcm_ecm=np.array([0.05, -0.03, -0.02]),
        )
        psm2 = InstrumentDistance(
            distance_m=d2, source="mesh", mesh_distance_m=d2, cloud_distance_m=d2,
            point_on_instrument_ecm=np.array([-0.01, 0.0, 0.09]), point_on_vessel_ecm=np.array([-0.01, 0.0, 0.09 + d2]),
            tip_ecm=np.array([-0.01, 0.0, 0.09]), rcm_ecm=np.array([-0.05, -0.03, -0.02]),
        )
        if status & Status.LEFT_MISSING:
            psm1, psm2 = InstrumentDistance(), InstrumentDistance()
            overlay_l = overlay_r = plain_l = plain_r = None
        else:
            overlay_l = self._base.copy()
            cv2.putText(overlay_l, f"L {frame.seq}", (20, 60), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 3)
            cv2.circle(overlay_l, (320 + int(100 * math.sin(t)), 200), 30, (60, 200, 60), -1)
            overlay_r = overlay_l.copy()
            cv2.putText(overlay_r, "R", (560, 60), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (0, 255, 255), 3)
            plain_l = self._base.copy()
            plain_r = self._base.copy()
        rng = np.random.default_rng(frame.seq)
        cloud = (np.array([0.0, 0.0, 0.1]) + rng.normal(0, 0.005, (500, 3))).astype(np.float32)
        return FrameResult(
            seq=frame.seq, stamp_s=frame.stamp_s, processed_wall_s=time.time(), status=status,
            psm1=psm1, psm2=psm2,
            registration=RegistrationState(T_ecm_preop=from_euler([0, 0, 0], [0, 0, 0.1]), fitness=0.8,
                                           inlier_rmse_m=0.0007, mode="icp"),
            stage_ms={"preprocess": 1.0, "disparity": 2.0, "total": 3.0},
            overlay_left=overlay_l, overlay_right=overlay_r, plain_left=plain_l, plain_right=plain_r,
            vessel_cloud_ecm=cloud,
        )


def fake_factories(**pipeline_kwargs):
    """(source_factory, pipeline_factory, made) for PerceptionLoop; ``made`` records what was built.
    Specs: "sim" / "fake" -> FakeSource(30 fps); "fake:N" -> N fps; "broken" -> raises; "ended:N" -> N frames;
    "slowopen:S" -> takes S seconds to open; "dataset:..." -> FileNotFoundError."""
    made: dict[str, list] = {"sources": [], "pipelines": []}

    def source_factory(spec: str, cfg):
        kind, _, arg = spec.partition(":")
        if kind in ("sim", "fake"):
            src = FakeSource(float(arg) if arg else 30.0, name=spec)
        elif kind == "slowopen":
            time.sleep(float(arg or 1.0))
            src = FakeSource(30.0, name=spec)
        elif kind == "ended":
            src = FakeSource(30.0, frames=int(arg or 5), name=spec)
        elif kind == "dataset":
            raise FileNotFoundError(f"dataset folder not found: {arg}")
        else:
            raise ValueError(f"unknown source {spec!r}")
        made["sources"].append(src)
        return src

    def pipeline_factory(cfg, source):
        pipe = FakePipeline(cfg, source, **pipeline_kwargs)
        made["pipelines"].append(pipe)
        return pipe

    return source_factory, pipeline_factory, made
