"""The pipeline runner: builds every stage once per camera, runs them per frame, times each stage.

    pipe = Pipeline(cfg, calibration, preop)     # SafeARConfig, StereoCalibration, PreopModel | None
    result = pipe(frame)                          # StereoFrame -> FrameResult; never raises on bad input
    pipe.request_global_registration()            # operator's re-register: the next frame runs FPFH + RANSAC
    pipe.close()                                  # stops the worker thread (also on garbage collection)

Stage names (``FrameResult.stage_ms`` keys) follow the paper's Table III: preprocess, disparity,
segmentation, reconstruction, registration, distance, rendering, and total.

Order of stages 2-3: by default (``[disparity] region = "vessel"``) segmentation runs first and disparity is
matched only in the vessel's window (``vessel_window``: the mask's bounding box plus a margin and the search
range), since reconstruction reprojects only mask pixels; on the simulator that window is ~40 % of the frame.
With ``region = "frame"`` the whole frame is matched and, when ``concurrent=True``, segmentation runs beside
it on one persistent worker thread (OpenCV and torch release the GIL). Either way the worker rectifies the
right eye during preprocessing and draws the right eye during rendering, while the calling thread does the
left. Each stage's ms is its own wall time, measured on the thread that ran it (for the two-eye stages, until
both eyes are done); ``total`` is the frame's wall time, which then can be less than the sum of the stages.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.config import SafeARConfig
from pipeline.distance.capsule import InstrumentDistancer, correct_psm1
from pipeline.distance.contact import ContactMonitor
from pipeline.distance.instruments import ToolDistancer
from pipeline.geometry.calibration import StereoCalibration
from pipeline.perception.device import describe_device, resolve_device
from pipeline.perception.disparity import (SearchRange, check_search_range, estimate_search_range, vessel_window,
                                           widen_search_range)
from pipeline.perception.disparity_methods import make_disparity
from pipeline.perception.preprocess import FrameError, Rectifier
from pipeline.perception.reconstruction import Reprojector
from pipeline.perception.segmentation import VesselSegmenter
from pipeline.registration.preop import PreopError, PreopModel
from pipeline.registration.registration import Registrar
from pipeline.rendering.overlay import OverlayRenderer
from pipeline.types import (
    INPUT_MISSING,
    UNCALIBRATED,
    FrameResult,
    InstrumentDistance,
    PsmKinematics,
    RegistrationState,
    Status,
    StereoFrame,
    uncalibrated_arms,
)

CALIBRATION_PARTS: tuple[tuple[str, str, Status], ...] = (
    ("hand_eye", "T_lcam_ecm", Status.HAND_EYE_UNCALIBRATED),
    ("hand_hand", "T_psm2_psm1", Status.HAND_HAND_UNCALIBRATED),
)
"""(``measured_at`` key, ``StereoCalibration`` field, flag) of each part a calibration may lack."""

_SIMULATOR_TRUTH = "simulator truth"
"""``StereoCalibration.source`` of the simulator's own calibration (``pipeline/sim/camera.py``)."""


def calibration_gaps(calibration: StereoCalibration, *, given: Iterable[str] = ()) -> Status:
    """The ``*_UNCALIBRATED`` flags of the parts ``calibration`` does not really carry.

    Readers fill an absent hand-eye / hand-hand transform with the identity (a calibration file without the
    field, ``safear calibrate camera`` alone, camera_info, which has neither), so the identity is what "not
    calibrated" looks like. A part counts as calibrated when any of these holds:

    - it was given explicitly (``given``: the ``StereoCalibration`` field names of ``--hand-eye`` /
      ``--hand-hand`` override files; an override is taken as meant, even the identity);
    - the calibration says when it was measured (``measured_at["hand_eye" | "hand_hand"]``);
    - the calibration is the simulator's truth (``source`` "simulator truth");
    - its transform is not the identity (a file carrying a deliberate transform).
    """
    given = set(given)
    truth = str(getattr(calibration, "source", "") or "").startswith(_SIMULATOR_TRUTH)
    measured = dict(getattr(calibration, "measured_at", None) or {})
    gaps = Status.OK
    for part, name, flag in CALIBRATION_PARTS:
        T = np.asarray(getattr(calibration, name), dtype=np.float64)
        if name in given or truth or measured.get(part) or not np.array_equal(T, np.eye(4)):
            continue
        gaps |= flag
    return gaps


def calibration_warnings(gaps: Status, *, refuse: bool) -> list[str]:
    """What a missing calibration part means, one sentence per part (logged at start, shown to the user)."""
    shown = "shown as NO DATA ([distance] uncalibrated = \"refuse\")" if refuse else "labelled UNCALIBRATED"
    out = []
    if gaps & Status.HAND_EYE_UNCALIBRATED:
        out.append("no hand-eye calibration (T_lcam_ecm): identity in use, both instruments' distances are "
                   f"{shown}; give --hand-eye FILE or a calibration file that carries it")
    if gaps & Status.HAND_HAND_UNCALIBRATED:
        out.append("no hand-hand calibration (T_psm2_psm1): PSM1 used as reported, its distance is "
                   f"{shown}; give --hand-hand FILE or a calibration file that carries it")
    return out


STAGES = ("preprocess", "disparity", "segmentation", "reconstruction", "registration", "distance", "rendering")


class _StageTimer:
    """Collects per-stage wall time (ms) of one frame."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t0) * 1e3


def _kinematics_ok(kin: PsmKinematics | None) -> bool:
    if kin is None:
        return False
    T = np.asarray(kin.T_ecm_tip, dtype=float)
    rcm = np.asarray(kin.rcm_ecm, dtype=float)
    return T.shape == (4, 4) and rcm.shape == (3,) and bool(np.all(np.isfinite(T)) and np.all(np.isfinite(rcm)))


@dataclass
class Perceived:
    """One frame after stages 1-4 (``Pipeline.perceive``), waiting for stages 5-7 (``Pipeline.finish``)."""

    frame: StereoFrame
    timer: _StageTimer
    status: Status = Status.OK
    messages: list[str] = field(default_factory=list)
    rect_left: np.ndarray | None = None
    rect_right: np.ndarray | None = None
    disparity: np.ndarray | None = None
    mask: np.ndarray | None = None
    depth: np.ndarray | None = None
    cloud: np.ndarray | None = None
    wall_ms: float = 0.0
    """Wall time of stages 1-4, ms."""

    def guarded(self, stage: str, fn: Callable[[], Any]) -> Any:
        """``fn()`` timed as ``stage``; an exception becomes STAGE_ERROR and a message (None returned): a stage
        must never take the loop down."""
        try:
            with self.timer(stage):
                return fn()
        except Exception as exc:
            self.status |= Status.STAGE_ERROR
            self.messages.append(f"{stage}: {type(exc).__name__}: {exc}")
            return None


PERCEPTION_FLAGS = (Status.EMPTY_MASK | Status.FEW_POINTS | Status.TRACKING_LOST | Status.GLOBAL_REGISTRATION
                    | Status.STAGE_ERROR)
"""The flags of stages 2-5 that a ``Perception`` hands on to the frames presented with it."""


@dataclass(frozen=True)
class Perception:
    """What stages 2-5 (``Pipeline.perceive`` + ``Pipeline.track``) made of one frame: the registration and the
    vessel cloud that ``Pipeline.present`` measures later camera frames against (``safear serve``). Shared
    read-only between the perception thread that makes it and the presenter that reads it."""

    seq: int
    """Source frame number of the perceived frame."""
    stamp_s: float
    """Capture time of the perceived frame, s (source clock): a presented frame's registration age is its own
    ``stamp_s`` minus this."""
    registration: RegistrationState
    tracking: bool
    """The registrar's pose was current after this frame (``Registrar.tracking``)."""
    cloud: np.ndarray | None = None
    """(N, 3) float32 m, ecm: the reconstructed vessel points."""
    mask: np.ndarray | None = None
    disparity: np.ndarray | None = None
    depth: np.ndarray | None = None
    status: Status = Status.OK
    """``PERCEPTION_FLAGS`` of the perceived frame."""
    messages: tuple[str, ...] = ()
    stage_ms: dict[str, float] = field(default_factory=dict)
    """segmentation, disparity, reconstruction, registration ms (wall, on the perception thread)."""
    wall_ms: float = 0.0
    """Wall time of stages 2-5 (and stage 1, when the frame was rectified for perception alone), ms."""
    done_wall_s: float = 0.0
    """``time.time()`` when it was ready."""


class Pipeline:
    """The paper's Fig. 1 as one callable: stereo frame + kinematics in, distances and overlays out."""

    def __init__(
        self,
        cfg: SafeARConfig,
        calibration: StereoCalibration,
        preop: PreopModel | None,
        *,
        render: bool = True,
        concurrent: bool = True,
        preop_error: str | None = None,
        uncalibrated: Status | None = None,
    ) -> None:
        self.cfg = cfg
        self.calibration = calibration
        self.uncalibrated = Status(calibration_gaps(calibration) if uncalibrated is None else uncalibrated & UNCALIBRATED)
        """The ``*_UNCALIBRATED`` flags set on every frame (``calibration_gaps``; ``build_pipeline`` also counts
        the override files as given)."""
        self.preop = preop
        self.render = render
        self.rectifier = Rectifier.from_config(calibration, cfg.camera)
        self.rectified = self.rectifier.rectified
        self.device = resolve_device(cfg.runtime.device)
        """"cpu" or "cuda": where the segmentation UNet and the learned disparity run (``[runtime] device``;
        ``DeviceError`` when "cuda" was asked for and is not usable)."""
        self.disparity = make_disparity(cfg.disparity, device=self.device)
        self.search_range = SearchRange.fixed(cfg.disparity)
        """The disparity search range in use; ``[disparity] range = "tight"`` / ``"auto"`` re-estimates it on the
        first frame, after each re-register request (``estimate_search_range``) and, wider, on the frame after
        the range guard tripped (``_guard_search_range``)."""
        self._range_due = threading.Event()
        self._range_due.set()
        self._range_trip = None  # the guard's last RangeCheck that asked for a wider range (_guard_search_range)
        self.segmenter = VesselSegmenter(cfg.segmentation, device=self.device)
        self.reprojector = Reprojector(self.rectified, calibration.T_lcam_ecm, cfg.reconstruction)
        self.registrar = Registrar(preop, cfg.registration) if preop is not None else None
        self.distancer = InstrumentDistancer(cfg.distance, preop)
        # Per-tool models ([instruments]); a "cylinder" arm goes through ``self.distancer`` unchanged.
        self.tools = ToolDistancer(cfg.distance, cfg.instruments, preop, cylinder=self.distancer)
        self.contact = ContactMonitor(cfg.contact)  # time to contact + warning state (state across frames)
        # Built with or without a model: without one it still draws the gauges and a NO PRE-OP MODEL banner.
        self.renderer = OverlayRenderer(self.rectified, calibration.T_lcam_ecm, preop, cfg.overlay)
        self.preop_error = preop_error
        """Why the configured pre-op model could not be loaded (repeated in every frame's messages), or None."""
        self.concurrent = concurrent
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="safear-worker") if concurrent else None
        self._pool_pid = os.getpid()  # a forked child has no worker thread: it makes its own pool
        self._streaming = False
        self._presenting = False  # set by ``present``: the presenter and the perception thread share the cores
        # Registration state lives in one place, the Registrar (its pose, mode, tracking and pending request).

    def device_report(self) -> dict[str, str]:
        """Where each learned stage runs: {"device": "cpu" | "cuda", "device_name", "segmentation",
        "disparity"} (e.g. "unet onnx on cpu", "sgbm (OpenCV, CPU)"); printed by bench, run and serve."""
        seg = self.segmenter.segmenter
        backend = getattr(seg, "backend", None)
        seg_text = (f"{seg.name} {backend} on {getattr(seg, 'device_type', 'cpu')}" if backend else
                    f"{seg.name} (OpenCV, CPU)")
        disp = self.disparity
        disp_dev = getattr(getattr(disp, "device", None), "type", None)
        disp_text = (f"{disp.name} {getattr(disp, 'backend', 'torch')} on {disp_dev}" if disp_dev else
                     f"{disp.name} (OpenCV, CPU)")
        return {"device": self.device, "device_name": describe_device(self.device), "requested":
                self.cfg.runtime.device, "segmentation": seg_text, "disparity": disp_text}

    # ------------------------------------------------------------------ control
    def request_global_registration(self) -> None:
        """Run global (FPFH + RANSAC) registration on the next frame (thread-safe); the disparity search
        range is re-estimated too (the scene may have changed)."""
        if self.registrar is not None:
            self.registrar.request_global()
        self._range_due.set()

    def close(self) -> None:
        """Stop the worker thread (a closed pipeline runs its stages sequentially)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> "Pipeline":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ per frame
    def _segment(self, frame: StereoFrame, rect_left: np.ndarray) -> tuple[np.ndarray | None, float, str | None]:
        """Stage 3 on whichever thread calls it: (mask or None, its wall ms, error message or None)."""
        t0 = time.perf_counter()
        try:
            native = None
            if self.cfg.segmentation.full_resolution:
                native = self.rectifier.rectify_left_native(frame.left)
            mask = self.segmenter(rect_left, native_bgr=native)
            return mask, (time.perf_counter() - t0) * 1e3, None
        except Exception as exc:  # reported by the caller as a stage error
            return None, (time.perf_counter() - t0) * 1e3, f"segmentation: {type(exc).__name__}: {exc}"

    def _worker(self) -> ThreadPoolExecutor | None:
        """The worker thread for the second eye / segmentation, or None: inside ``stream`` (and once ``present``
        runs beside a perception thread) the two threads already keep both cores busy, and a third thread only
        contends (measured at 960x540 on 2 cores: 32.0 fps without it, 29.7 with it)."""
        return None if self._streaming or self._presenting else self._pool

    def _deferred_refine(self) -> bool:
        # An estimator that can defer its sub-pixel refinement (SGBM) refines only the vessel mask's pixels, the
        # only ones reprojected, once the mask is known; its time still counts as disparity.
        return hasattr(self.disparity, "match") and hasattr(self.disparity, "refine")

    def _frame_concurrent(self, per: Perceived):
        """Disparity of the whole frame on this thread while the worker segments: (mask, disparity, error)."""
        frame, rect_left, rect_right, guarded = per.frame, per.rect_left, per.rect_right, per.guarded
        pool = self._worker()
        pending = pool.submit(self._segment, frame, rect_left) if pool is not None else None
        deferred = self._deferred_refine()
        match = self.disparity.match if deferred else self.disparity
        disparity = guarded("disparity", lambda: match(rect_left, rect_right))
        mask, seg_ms, seg_error = pending.result() if pending is not None else self._segment(frame, rect_left)
        per.timer.ms["segmentation"] = seg_ms
        if deferred and disparity is not None:
            raw = disparity
            disparity = guarded("disparity", lambda: self.disparity.refine(raw, rect_left, rect_right, mask))
        return mask, disparity, seg_error

    def _vessel_first(self, per: Perceived):
        """Segment, then match only the vessel's window (``vessel_window``): (mask, disparity, error).

        No mask (segmentation failed or found nothing): no matching either - nothing would be reprojected."""
        rect_left, rect_right = per.rect_left, per.rect_right
        mask, seg_ms, seg_error = self._segment(per.frame, rect_left)
        per.timer.ms["segmentation"] = seg_ms
        dc, sr = self.cfg.disparity, self.search_range
        window = None if mask is None else vessel_window(
            mask, margin=dc.region_margin, search=sr.min_disparity + sr.num_disparities,
            min_disparity=sr.min_disparity)
        if window is None:
            return mask, None, seg_error
        rows, cols = window
        left, right = rect_left[rows, cols], rect_right[rows, cols]
        deferred = self._deferred_refine()

        def run() -> np.ndarray:
            if deferred:
                d = self.disparity.refine(self.disparity.match(left, right), left, right, mask[rows, cols])
            else:
                d = self.disparity(left, right)
            full = np.full(mask.shape, np.nan, np.float32)
            full[rows, cols] = d
            return full

        return mask, per.guarded("disparity", run), seg_error

    def __call__(self, frame: StereoFrame) -> FrameResult:
        """All seven stages of one frame (never raises on bad input)."""
        return self.finish(self.perceive(frame))

    def stream(self, frames: Iterable[StereoFrame], *, lookahead: int = 2) -> Iterator[FrameResult]:
        """Results of ``frames`` in order, stages 1-4 of the next frames (up to ``lookahead`` ahead, on one extra
        thread that also reads ``frames``) overlapping stages 5-7 of this one. Stages 1-4 keep no state between
        frames, so every result equals ``self(frame)``'s; only the throughput changes (``safear bench``'s
        ``pipelined`` column). For finite sources (replay, evaluation): closing the stream early waits for the
        frames already being perceived."""
        it = iter(frames)
        self._streaming = True
        try:
            def read_and_perceive() -> Perceived | None:
                # The source is read on the front thread too, so reading frame n + 1 also overlaps frame n.
                frame = next(it, None)
                return None if frame is None else self.perceive(frame)

            with ThreadPoolExecutor(max_workers=1, thread_name_prefix="safear-perceive") as front:
                # Up to ``lookahead`` frames perceived ahead: a slow finish (the first frame's global
                # registration, say) does not stall the front thread, nor a slow perceive the back.
                pending = deque(front.submit(read_and_perceive) for _ in range(max(1, lookahead)))
                while True:
                    perceived = pending.popleft().result()
                    if perceived is None:
                        return
                    pending.append(front.submit(read_and_perceive))
                    yield self.finish(perceived)
        finally:
            self._streaming = False

    def preprocess(self, frame: StereoFrame, *, rectified: tuple[np.ndarray, np.ndarray] | None = None) -> Perceived:
        """Stage 1 alone (rectify + resize) and the frame's input flags; ``rectified``: the frame's rectified
        (left, right) pair, already made (by ``present``), so it is not rectified twice. Stateless."""
        if self._pool is not None and self._pool_pid != os.getpid():
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="safear-worker")
            self._pool_pid = os.getpid()
        t_start = time.perf_counter()
        per = Perceived(frame=frame, timer=_StageTimer(), status=self.uncalibrated)
        timer = per.timer
        if frame.stale:
            per.status |= Status.STALE
        if frame.left is None:
            per.status |= Status.LEFT_MISSING
        if frame.right is None:
            per.status |= Status.RIGHT_MISSING

        # 1. preprocessing (rectify + resize)
        if rectified is not None:
            per.rect_left, per.rect_right = rectified
        elif frame.left is not None and frame.right is not None:
            try:
                with timer("preprocess"):
                    per.rect_left, per.rect_right = self.rectifier(frame.left, frame.right, executor=self._worker())
            except FrameError as exc:
                per.status |= Status.FRAME_CORRUPT
                per.messages.append(f"preprocess: {exc}")
            except Exception as exc:
                per.status |= Status.STAGE_ERROR
                per.messages.append(f"preprocess: {type(exc).__name__}: {exc}")
        per.wall_ms = (time.perf_counter() - t_start) * 1e3
        return per

    def perceive(self, frame: StereoFrame, *, rectified: tuple[np.ndarray, np.ndarray] | None = None) -> Perceived:
        """Stages 1-4 (preprocess, segmentation, disparity, reconstruction); stateless between frames.
        ``rectified``: the frame's rectified pair when it was already made (``preprocess``)."""
        t_start = time.perf_counter()
        per = self.preprocess(frame, rectified=rectified)
        guarded = per.guarded

        # 2-4. disparity (its search range first, at start and after re-register), segmentation, reprojection
        if per.rect_left is not None and self._range_due.is_set():
            self._range_due.clear()
            guarded("disparity", lambda: self._update_search_range(per))
        if per.rect_left is not None:
            stages = self._vessel_first if self.cfg.disparity.region == "vessel" else self._frame_concurrent
            per.mask, per.disparity, seg_error = stages(per)
            if seg_error is not None:
                per.status |= Status.STAGE_ERROR
                per.messages.append(seg_error)
            if per.mask is not None and not per.mask.any():
                per.status |= Status.EMPTY_MASK
            if per.disparity is not None and per.mask is not None:
                guarded("disparity", lambda: self._guard_search_range(per))
                recon = guarded("reconstruction", lambda: self.reprojector(per.disparity, per.mask))
                if recon is not None:
                    per.depth = recon.depth_m
                    per.cloud = recon.points_ecm
        per.wall_ms = (time.perf_counter() - t_start) * 1e3
        return per

    def finish(self, per: Perceived) -> FrameResult:
        """Stages 5-7 (registration, distance, rendering) of a ``perceive``d frame; frames must be finished in
        order (registration tracks from one frame to the next)."""
        t_start = time.perf_counter()
        reg = self._register(per)
        result = self._present_stages(per, reg=reg, tracking=self._tracking, t_start=t_start)
        result.perception_seq, result.perception_age_s = per.frame.seq, 0.0  # stages 2-5 ran on this very frame
        return result

    def track(self, per: Perceived) -> Perception:
        """Stage 5 (registration: global / ICP) of a ``perceive``d frame, for ``present``: the registration and
        the cloud later frames are measured against. Frames must be tracked in order, on one thread. A frame
        with missing, corrupt or stale inputs should not be tracked (``safear serve`` perceives only frames
        whose ``preprocess`` set none of ``INPUT_MISSING``): its capture time would pass for a fresh
        registration."""
        t_start = time.perf_counter()
        reg = self._register(per)
        ms = per.timer.ms
        return Perception(
            seq=per.frame.seq, stamp_s=float(per.frame.stamp_s), registration=reg, tracking=self._tracking,
            cloud=per.cloud, mask=per.mask, disparity=per.disparity, depth=per.depth,
            status=per.status & PERCEPTION_FLAGS, messages=tuple(per.messages),
            stage_ms={k: ms.get(k, 0.0) for k in ("segmentation", "disparity", "reconstruction", "registration")},
            wall_ms=per.wall_ms + (time.perf_counter() - t_start) * 1e3, done_wall_s=time.time(),
        )

    def present(self, frame: StereoFrame, *, perception: Perception | None,
                pre: Perceived | None = None) -> FrameResult:
        """Every camera frame in ``safear serve``: stage 1 (rectify; or ``pre``, this frame's ``preprocess``), then
        stages 6-7 - this frame's kinematics against ``perception``'s registration and cloud (the newest
        ``track`` result), the contact monitor, the overlays - in the same code as ``finish``.

        ``perception`` older than ``[overlay] stale_after_s`` (this frame's capture time minus the perceived
        frame's), from a later frame, or None (nothing perceived yet) flags ``REGISTRATION_STALE``: both
        distances NO DATA (``pipeline.types.gauge_shown``), the overlay stale, the contact monitor no_data.
        ``FrameResult.perception_age_s`` / ``perception_seq`` say which perception the frame used. The contact
        monitor sees every presented frame, so ``present`` (like ``finish``) must be called in frame order on one
        thread; ``track`` runs on another."""
        t_start = time.perf_counter()
        self._presenting = True
        per = pre if pre is not None else self.preprocess(frame)
        age = float("nan")
        if perception is None:
            reg, tracking = RegistrationState(), False
            per.status |= Status.REGISTRATION_STALE
            per.messages.append("registration: none yet (the first frame is being perceived)")
        else:
            reg, tracking = perception.registration, perception.tracking
            age = float(frame.stamp_s) - perception.stamp_s
            limit = self.cfg.overlay.stale_after_s
            # NaN, older than the limit, or from a later frame (a clock jump); 1 us: an epoch stamp's float64 grain
            if not (-1e-6 <= age <= limit + 1e-6):
                per.status |= Status.REGISTRATION_STALE
                per.messages.append(f"registration: {age * 1e3:.0f} ms old (over {limit * 1e3:.0f} ms): NO DATA")
            per.status |= perception.status & PERCEPTION_FLAGS
            per.messages.extend(perception.messages)
            per.cloud = perception.cloud
            if perception.seq == frame.seq and perception.stamp_s == frame.stamp_s:  # per-pixel maps: this frame's
                per.mask, per.disparity, per.depth = perception.mask, perception.disparity, perception.depth
            per.timer.ms.update(perception.stage_ms)
        result = self._present_stages(per, reg=reg, tracking=tracking, t_start=t_start,
                                      skip_ms=per.wall_ms if pre is None else 0.0)
        result.perception_seq = None if perception is None else perception.seq
        result.perception_age_s = age
        return result

    def _register(self, per: Perceived) -> RegistrationState:
        """Stage 5 on a perceived frame (the one holder of registration state: ``Registrar``); sets FEW_POINTS,
        GLOBAL_REGISTRATION, TRACKING_LOST."""
        cloud_ok = per.cloud is not None and len(per.cloud) >= self.cfg.registration.min_points
        if per.rect_left is not None and not cloud_ok and not (per.status & Status.EMPTY_MASK):
            per.status |= Status.FEW_POINTS

        # 5. registration (global once / on request / after loss, ICP every frame)
        if self.registrar is not None and cloud_ok:
            per.guarded("registration", lambda: self.registrar(per.cloud))  # a failed call leaves its state as it was
        reg = self.registrar.state if self.registrar is not None else RegistrationState()
        if reg.mode == "global":
            per.status |= Status.GLOBAL_REGISTRATION
        if reg.mode == "lost":
            per.status |= Status.TRACKING_LOST
        return reg

    def _present_stages(self, per: Perceived, *, reg: RegistrationState, tracking: bool, t_start: float,
                        skip_ms: float = 0.0) -> FrameResult:
        """Stages 6-7 (distances, contact, rendering) and the ``FrameResult``: the one code ``finish`` (after
        registering this frame) and ``present`` (with the newest perception's registration) share. ``t_start``:
        when the caller started; ``skip_ms`` of ``per.wall_ms`` that already lie after it."""
        frame, timer, messages, guarded = per.frame, per.timer, per.messages, per.guarded
        if self.registrar is None:
            per.status |= Status.PREOP_MISSING
            if self.preop_error is not None:
                messages.append(f"preop: {self.preop_error}")

        # 6. distances (PSM1 through the hand-hand transform)
        psm1 = InstrumentDistance()
        psm2 = InstrumentDistance()
        images_ok = per.rect_left is not None
        if not _kinematics_ok(frame.psm1):
            per.status |= Status.PSM1_KINEMATICS_MISSING
        if not _kinematics_ok(frame.psm2):
            per.status |= Status.PSM2_KINEMATICS_MISSING
        # A distance resting on a missing calibration part: computed and labelled, or refused (NO DATA).
        refused = uncalibrated_arms(self.uncalibrated) if self.cfg.distance.uncalibrated == "refuse" else {}
        if images_ok:
            # Each arm's call is timed by ``guarded`` and the two add up to the stage's ms (an enclosing timer
            # here would count the stage twice).
            if not (per.status & Status.PSM1_KINEMATICS_MISSING) and not refused.get("psm1"):
                psm1 = guarded("distance", lambda: self._distance(
                    *correct_psm1(self.calibration.T_psm2_psm1, frame.psm1), per.cloud, reg, arm="psm1",
                    kin=frame.psm1, tracking=tracking)) or psm1
            if not (per.status & Status.PSM2_KINEMATICS_MISSING) and not refused.get("psm2"):
                kin = frame.psm2
                psm2 = guarded("distance", lambda: self._distance(kin.tip_ecm, kin.rcm_ecm, per.cloud, reg,
                                                                  arm="psm2", kin=kin, tracking=tracking)) or psm2

        # 6b. time to contact and warning state (NO DATA when the distance is unknown or the inputs stale)
        contact = self.contact(frame.stamp_s, psm1, psm2, fresh=not (per.status & INPUT_MISSING))

        # 7. AR rendering (NO DATA wherever an input is missing or stale)
        overlay_left = overlay_right = None
        if self.render:
            left_img, right_img = per.rect_left, per.rect_right
            if left_img is None or right_img is None:
                blank = np.zeros((self.rectified.size[1], self.rectified.size[0], 3), np.uint8)
                left_img = left_img if left_img is not None else blank
                right_img = right_img if right_img is not None else blank
            if self.renderer is not None:
                out = guarded(
                    "rendering",
                    lambda: self.renderer(
                        left_img, right_img,
                        T_ecm_preop=reg.T_ecm_preop if tracking or reg.mode == "lost" else None,
                        psm1=psm1, psm2=psm2,
                        stale=bool(per.status & INPUT_MISSING),
                        status=per.status,
                        executor=self._worker(),
                        contact=contact,
                        tools=self._tool_models(frame, per.status) if self.cfg.overlay.tools else None,
                    ),
                )
                if out is not None:
                    overlay_left, overlay_right = out
            if overlay_left is None:
                overlay_left, overlay_right = left_img, right_img

        timer.ms["total"] = per.wall_ms - skip_ms + (time.perf_counter() - t_start) * 1e3
        stage_ms = {name: timer.ms.get(name, 0.0) for name in STAGES}
        stage_ms["total"] = timer.ms["total"]
        return FrameResult(
            seq=frame.seq,
            stamp_s=frame.stamp_s,
            stamp_ns=frame.stamp_ns,
            processed_wall_s=time.time(),
            status=per.status,
            psm1=psm1,
            psm2=psm2,
            registration=reg,
            stage_ms=stage_ms,
            overlay_left=overlay_left,
            overlay_right=overlay_right,
            plain_left=per.rect_left,
            plain_right=per.rect_right,
            vessel_cloud_ecm=per.cloud,
            vessel_mask=per.mask,
            disparity_px=per.disparity,
            depth_m=per.depth,
            messages=messages,
            truth=frame.truth,
            contact_psm1=contact[0],
            contact_psm2=contact[1],
        )

    def _guard_search_range(self, per: Perceived) -> None:
        """The search-range guard (``check_search_range``): drop the vessel's at-limit disparities, flag the frame
        and have the range estimated again, wider, on the next frame when the range clipped the vessel."""
        dc = self.cfg.disparity
        if dc.range == "fixed" or not dc.range_guard or per.disparity is None or per.mask is None:
            return
        sr = self.search_range
        per.disparity, check = check_search_range(per.disparity, per.mask, sr, dc, doffs_px=self.rectified.doffs_px)
        if check.tripped:
            per.status |= Status.DISPARITY_RANGE
            then = "estimating it again on the next frame" if check.retry else "widened as far as the guard goes"
            per.messages.append(f"disparity range guard: {check.describe(sr)} ({sr.min_disparity}.."
                                f"{sr.max_disparity} px); at-limit pixels dropped, {then}")
        if check.retry:
            self._range_trip = check
            self._range_due.set()

    def _tool_models(self, frame: StereoFrame, status: Status) -> tuple:
        """(PSM1, PSM2) instrument models for the overlay: the capsules the distance stage measures from (ecm,
        PSM1 through the hand-hand transform); None for an arm whose kinematics are missing."""
        out = []
        for arm, kin, flag in (("psm1", frame.psm1, Status.PSM1_KINEMATICS_MISSING),
                               ("psm2", frame.psm2, Status.PSM2_KINEMATICS_MISSING)):
            caps = None
            if not status & flag:
                try:  # a model that cannot be built is not drawn; it must not cost the frame its overlay
                    T = np.asarray(self.calibration.T_psm2_psm1, float)
                    tip, rcm = correct_psm1(T, kin) if arm == "psm1" else (kin.tip_ecm, kin.rcm_ecm)
                    caps = self.tools.capsules(arm, kin, tip, rcm, T[:3, :3] if arm == "psm1" else None)
                except Exception:
                    caps = None
            out.append(caps)
        return tuple(out)

    def _update_search_range(self, per: Perceived) -> None:
        sr = estimate_search_range(per.rect_left, per.rect_right, self.cfg.disparity,
                                   doffs_px=self.rectified.doffs_px)
        trip, self._range_trip = self._range_trip, None
        if trip is not None:  # the guard tripped on the previous frame: reach past the limit it hit
            sr = widen_search_range(sr, self.search_range, trip, self.cfg.disparity, doffs_px=self.rectified.doffs_px)
        if (sr.min_disparity, sr.num_disparities) != (self.search_range.min_disparity,
                                                      self.search_range.num_disparities):
            self.disparity = make_disparity(self.cfg.disparity, search=sr, device=self.device)
        self.search_range = sr
        per.messages.append(sr.describe())

    def _distance(self, tip: np.ndarray, rcm: np.ndarray, cloud: np.ndarray | None, reg: RegistrationState, *,
                  arm: str, kin: Any, tracking: bool):
        R_fix = np.asarray(self.calibration.T_psm2_psm1, float)[:3, :3] if arm == "psm1" else None
        return self.tools(
            arm, kin, tip, rcm, R_fix=R_fix,
            cloud_ecm=cloud if cloud is not None and len(cloud) else None,
            T_ecm_preop=reg.T_ecm_preop,
            tracking_ok=tracking,
        )

    @property
    def _tracking(self) -> bool:
        return self.registrar is not None and self.registrar.tracking


def build_pipeline(
    cfg: SafeARConfig,
    source: Any,
    *,
    render: bool = True,
    matrix_overrides: dict[str, Any] | None = None,
    concurrent: bool = True,
    strict_preop: bool = False,
) -> Pipeline:
    """A pipeline for a source: its calibration (or the configured file; hand-eye / hand-hand overrides applied)
    and its pre-op model (or the configured one). ``concurrent``: see the module docstring.

    A calibration part that is missing (``calibration_gaps``: no hand-eye / hand-hand from the source, the
    calibration file or an override file) flags every frame ``*_UNCALIBRATED`` and is logged as a warning.

    A configured pre-op mesh that cannot be read raises ``PreopError`` with ``strict_preop`` (the command line:
    a file the user named must be usable). Otherwise it does not stop the loop: the pipeline runs without a
    model (every frame flagged PREOP_MISSING with the loader's message, the overlay showing NO PRE-OP MODEL, the
    gauges the cloud distance) and a warning is logged."""
    from pipeline.sources.factory import resolve_calibration, resolve_preop

    log = logging.getLogger(__name__)
    calibration = resolve_calibration(cfg, source, matrix_overrides)
    gaps = calibration_gaps(calibration, given=(matrix_overrides or {}).keys())
    for text in calibration_warnings(gaps, refuse=cfg.distance.uncalibrated == "refuse"):
        log.warning("%s", text)
    try:
        preop, preop_error = resolve_preop(cfg, source), None
    except PreopError as exc:
        if strict_preop:
            raise
        preop, preop_error = None, str(exc)
        log.warning("running without a pre-op model: %s", exc)
    return Pipeline(cfg, calibration, preop, render=render, concurrent=concurrent, preop_error=preop_error,
                    uncalibrated=gaps)
