"""The instrument models in the overlay (pipeline/rendering/tool_overlay.py) against the simulator's truth: the
projected jaw tips land where the simulator's true jaw plates are (and where its renderer drew them); the
nearest part and the closest pair are marked; nothing is drawn on stale frames, without kinematics, or for an
uncalibrated arm. Prints the drawing cost against the overlay without it (interleaved)."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from pipeline.config import SafeARConfig
from pipeline.distance.capsule import correct_psm1
from pipeline.distance.instruments import TOOLS, ToolDistancer
from pipeline.perception.preprocess import Rectifier
from pipeline.rendering.overlay import OverlayRenderer
from pipeline.rendering.tool_overlay import SWEPT_BGR, ToolOverlay
from pipeline.sim.instruments import dvrk_tip_pose, plate_frames
from pipeline.sources.sim import SimSource
from pipeline.types import InstrumentDistance, Status

TOOL1, TOOL2 = "cadiere_forceps", "large_needle_driver"
FRAMES = (0, 300, 600, 900, 1200, 1500)
"""Dwell-scenario frames (jaws open 10 to 37 degrees); tips outside the image are left out."""


@pytest.fixture(scope="module")
def scene():
    cfg = SafeARConfig().updated({"sim": {"psm1_tool": TOOL1, "psm2_tool": TOOL2, "scenario": "dwell"},
                                 "instruments": {"psm1_tool": TOOL1, "psm2_tool": TOOL2}})
    src = SimSource(cfg, scale=1 / 3, truth_images=True)
    rect = Rectifier.from_config(src.calibration, cfg.camera).rectified
    renderer = OverlayRenderer(rect, src.calibration.T_lcam_ecm, None, cfg.overlay)
    return cfg, src, renderer, ToolDistancer(cfg.distance, cfg.instruments)


def models(src, tools, frame):
    """(PSM1, PSM2) capsules as the runner builds them (PSM1 through the hand-hand transform)."""
    T = np.asarray(src.calibration.T_psm2_psm1, float)
    tip1, rcm1 = correct_psm1(T, frame.psm1)
    return (tools.capsules("psm1", frame.psm1, tip1, rcm1, T[:3, :3]),
            tools.capsules("psm2", frame.psm2, frame.psm2.tip_ecm, frame.psm2.rcm_ecm))


def true_jaw_tips(src, index, arm, tool):
    """(2, 3) m, ecm: the distal face centres of the simulator's true jaw plates (the model's jaw capsule ends)."""
    a = src.state(index).arm(arm)
    spec = TOOLS[tool]
    plates = plate_frames(spec, dvrk_tip_pose(a.T_ecm_tip), a.jaw_rad)
    return np.array([F @ [spec.jaw_thickness_m / 2, 0.0, spec.jaw_length_m, 1.0] for F in plates])[:, :3]


def test_projected_jaw_tips_land_on_the_simulators_truth(scene):
    cfg, src, renderer, tools = scene
    overlay = renderer.tool_overlay
    errors, to_mask = [], []
    for i in FRAMES:
        f = src.frame(i)
        ys, xs = np.nonzero(f.truth.instrument_mask)
        for arm, tool, caps in zip(("psm1", "psm2"), (TOOL1, TOOL2), models(src, tools, f)):
            jaws = [k for k, p in enumerate(caps.parts) if p == "jaw"]
            assert len(jaws) == 2  # the jaw topic is known: one opening, two jaws
            uv_model, _ = overlay.project(caps.b[jaws])
            uv_true, _ = overlay.project(true_jaw_tips(src, i, arm, tool))
            inside = np.all((uv_true >= 2) & (uv_true <= np.array(renderer.size) - 3), axis=1)  # in view
            errors += np.linalg.norm(uv_model - uv_true, axis=1)[inside].tolist()
            # The simulator's renderer (ray casting, independent code) drew the instrument there.
            to_mask += [float(np.min(np.hypot(xs - u, ys - v))) for u, v in uv_true[inside]]
            for eye in ("left", "right"):  # and both eyes: the right one is the left shifted by f b / z
                uv_r, z = overlay.project(caps.b[jaws], "right")
                uv_l, _ = overlay.project(caps.b[jaws], "left")
                np.testing.assert_allclose(uv_l[:, 1], uv_r[:, 1], atol=1e-6)
                np.testing.assert_allclose(uv_l[:, 0] - uv_r[:, 0], renderer.K[0, 0] * renderer.rect.baseline_m / z,
                                           rtol=1e-6)
    errors, to_mask = np.array(errors), np.array(to_mask)
    assert len(errors) >= 20
    print(f"\njaw tips, model vs simulator truth: median {np.median(errors):.2f} px, max {errors.max():.2f} px "
          f"({len(errors)} tips); truth to the rendered instrument: max {to_mask.max():.2f} px")
    # The reported kinematics carry the simulator's noise (0.2 mm, a few px at 5-10 cm): within 3 px.
    assert errors.max() < 3.0 and np.median(errors) < 2.0
    assert to_mask.max() <= 1.0


def _marked(scene, index=600):
    cfg, src, renderer, tools = scene
    f = src.frame(index)
    caps = models(src, tools, f)
    # A distance result whose closest instrument point is PSM2's first jaw tip (on its capsule's surface).
    jaw = [k for k, p in enumerate(caps[1].parts) if p == "jaw"][0]
    axis = caps[1].b[jaw] - caps[1].a[jaw]
    on_jaw = caps[1].b[jaw] + caps[1].radius[jaw] * axis / np.linalg.norm(axis)
    d2 = InstrumentDistance(distance_m=0.004, source="mesh", point_on_instrument_ecm=on_jaw,
                            point_on_vessel_ecm=on_jaw + [0.0, 0.0, 0.004], tip_ecm=f.psm2.tip_ecm)
    return f, caps, jaw, d2


def test_nearest_part_and_closest_pair_are_marked(scene):
    cfg, src, renderer, tools = scene
    f, caps, jaw, d2 = _marked(scene)
    assert ToolOverlay.nearest_part(caps[1], d2.point_on_instrument_ecm) == jaw
    plain = (f.truth.vessel_mask * 0).astype(np.uint8)[..., None].repeat(3, axis=2)
    img = plain.copy()
    renderer.tool_overlay.draw(img, "left", caps, (InstrumentDistance(), d2), Status.OK)
    uv, _ = renderer.tool_overlay.project(d2.point_on_instrument_ecm[None])
    u, v = uv[0]
    patch = img[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2].reshape(-1, 3)
    # The dot at the closest point is in the gauge's colour for 4 mm (danger, red under 5 mm).
    assert (patch == np.array(cfg.overlay.danger_bgr, np.uint8)).all(axis=1).any()
    assert img.any(axis=2).sum() > 200  # outlines drawn
    # Jaw opening unknown: the swept jaws as one amber outline, no guessed opening.
    f.psm2 = type(f.psm2)(f.psm2.T_ecm_tip, f.psm2.rcm_ecm, f.psm2.stamp_s, float("nan"))
    swept = tools.capsules("psm2", f.psm2, f.psm2.tip_ecm, f.psm2.rcm_ecm)
    img2 = plain.copy()
    renderer.tool_overlay.draw(img2, "left", (None, swept), (InstrumentDistance(), InstrumentDistance()))
    def amber(im):  # SWEPT_BGR anti-aliased over black: no blue, green about 0.75 x red
        b, g, r = (im[..., k].astype(int) for k in range(3))
        return int(((b == 0) & (r > 60) & (g > 0.6 * r) & (g < 0.9 * r)).sum())

    assert SWEPT_BGR[0] == 0 and amber(img2) > 20 and amber(img) == 0


def test_nothing_drawn_on_stale_frames_without_kinematics_or_calibration(scene):
    cfg, src, renderer, tools = scene
    f, caps, _, d2 = _marked(scene)
    left, right = f.truth.vessel_mask.astype(np.uint8)[..., None].repeat(3, axis=2) * 50, None
    right = left.copy()
    kwargs = dict(T_ecm_preop=None, psm1=InstrumentDistance(), psm2=d2)
    base = renderer(left, right, **kwargs, status=Status.STALE, stale=True)
    drawn = renderer(left, right, **kwargs, status=Status.STALE, stale=True, tools=caps)
    assert all(np.array_equal(a, b) for a, b in zip(base, drawn))  # stale: not a pixel of tool model
    fresh = renderer(left, right, **kwargs, status=Status.OK, tools=caps)
    plain = renderer(left, right, **kwargs, status=Status.OK)
    assert all(not np.array_equal(a, b) for a, b in zip(plain, fresh))  # fresh: drawn in both eyes
    none = renderer(left, right, **kwargs, status=Status.OK, tools=(None, None))  # kinematics missing
    assert all(np.array_equal(a, b) for a, b in zip(plain, none))
    uncal = renderer(left, right, **kwargs, status=Status.HAND_EYE_UNCALIBRATED, tools=caps)
    uncal_plain = renderer(left, right, **kwargs, status=Status.HAND_EYE_UNCALIBRATED)
    assert all(np.array_equal(a, b) for a, b in zip(uncal, uncal_plain))
    off = OverlayRenderer(renderer.rect, src.calibration.T_lcam_ecm, None,
                          cfg.overlay.model_copy(update={"tools": False}))
    assert all(np.array_equal(a, b) for a, b in zip(off(left, right, **kwargs, tools=caps), plain))


def test_runner_builds_the_models_and_leaves_out_missing_kinematics(scene):
    from pipeline.runner import Pipeline

    cfg, src, _, tools = scene
    f = src.frame(300)
    pipe = Pipeline(cfg, src.calibration, None, concurrent=False)
    try:
        c1, c2 = pipe._tool_models(f, Status.OK)
        ref1, ref2 = models(src, tools, f)
        np.testing.assert_allclose(c1.b, ref1.b) and np.testing.assert_allclose(c2.b, ref2.b)
        assert pipe._tool_models(f, Status.PSM1_KINEMATICS_MISSING)[0] is None
        f.psm2 = None
        assert pipe._tool_models(f, Status.PSM2_KINEMATICS_MISSING)[1] is None
    finally:
        pipe.close()


def test_cost_per_frame(scene):
    """Both eyes, both arms with tool models: the overlay with and without the models, interleaved A B A B."""
    cfg, src, renderer, tools = scene
    f, caps, _, d2 = _marked(scene)
    img = np.full((360, 640, 3), 90, np.uint8)
    kwargs = dict(T_ecm_preop=None, psm1=InstrumentDistance(), psm2=d2, status=Status.OK)
    with_ms, without_ms = [], []
    for _ in range(60):
        t0 = time.perf_counter()
        renderer(img, img, **kwargs)
        t1 = time.perf_counter()
        renderer(img, img, **kwargs, tools=caps)
        t2 = time.perf_counter()
        without_ms.append((t1 - t0) * 1e3)
        with_ms.append((t2 - t1) * 1e3)
    extra = np.median(np.array(with_ms) - np.array(without_ms))
    # CPU time of this thread (what the drawing costs, less the waits for a core on a loaded machine).
    c0 = time.thread_time()
    for _ in range(200):
        for eye in ("left", "right"):
            renderer.tool_overlay.draw(img, eye, caps, (InstrumentDistance(), d2))
    cpu_ms = (time.thread_time() - c0) / 200 * 1e3
    load = os.getloadavg()[0]
    print(f"\ntool models: +{extra:.3f} ms wall per frame (median of 60 interleaved pairs; overlay without "
          f"{np.median(without_ms):.2f} ms, with {np.median(with_ms):.2f} ms); draw() both eyes, both arms "
          f"{cpu_ms:.3f} ms CPU per frame; load average {load:.1f}")
    assert cpu_ms < (1.0 if os.environ.get("SAFEAR_QUIET_MACHINE") == "1" else 5.0)
