"""``Pipeline.present``: every camera frame measured against the newest perception (``safear serve``'s default,
``[server] present = "every_frame"``). Against the full pipeline as ground truth: on the perceived frame itself
the presented distances are the full pipeline's; a registration older than ``[overlay] stale_after_s`` (or none
yet) is NO DATA on the gauges, in the overlay and in the contact monitor."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.runner import Perception, build_pipeline
from pipeline.types import INPUT_MISSING, RegistrationState, Status, gauge_shown


class CountingRectifier:
    """Wraps a pipeline's rectifier, counting its calls (one rectification per frame)."""

    def __init__(self, inner) -> None:
        self.inner, self.calls = inner, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.inner(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _gauge_no_data(pipe, r, side: str) -> bool:
    """The ``side`` gauge of the left overlay is, pixel for pixel, the painter's NO DATA state."""
    ref = r.plain_left.copy()
    x, y, w, h = pipe.renderer.gauge_rect(side)
    pipe.renderer.gauge_painter(side).draw(ref, (x, y), float("nan"), no_data=True)
    return bool(np.array_equal(r.overlay_left[y:y + h, x:x + w], ref[y:y + h, x:x + w]))


def _perceive_and_present(pipe, frame):
    pre = pipe.preprocess(frame)
    perception = pipe.track(pipe.perceive(frame, rectified=(pre.rect_left, pre.rect_right)))
    return perception, pipe.present(frame, perception=perception, pre=pre)


def test_presented_frame_equals_the_full_pipeline_on_its_own_perception(cfg, sim_source):
    """Perceived and presented the same frame: the distances, contact states, flags and images are the full
    pipeline's (``finish`` and ``present`` share stages 6-7), the frame is rectified once."""
    frames = [sim_source.frame(i) for i in (40, 41, 42)]
    with build_pipeline(cfg, sim_source) as full, build_pipeline(cfg, sim_source) as split:
        split.rectifier = CountingRectifier(split.rectifier)
        for n, frame in enumerate(frames, start=1):
            expected = full(frame)
            perception, got = _perceive_and_present(split, frame)
            assert split.rectifier.calls == n  # the presenter's rectified pair was reused for perception
            assert got.status == expected.status and not got.status & Status.REGISTRATION_STALE
            assert got.perception_seq == frame.seq and got.perception_age_s == 0.0
            assert expected.perception_seq == frame.seq and expected.perception_age_s == 0.0
            np.testing.assert_array_equal(got.plain_left, expected.plain_left)
            np.testing.assert_array_equal(got.vessel_cloud_ecm, expected.vessel_cloud_ecm)
            np.testing.assert_array_equal(got.vessel_mask, expected.vessel_mask)
            assert got.registration.mode == expected.registration.mode
            for arm in ("psm1", "psm2"):
                a, b = getattr(expected, arm), getattr(got, arm)
                assert b.cloud_distance_m == a.cloud_distance_m  # no registration in it: bit for bit
                # Open3D's RANSAC is multithreaded (first frame): poses agree to ICP convergence, not bits
                assert abs(b.distance_m - a.distance_m) < 2e-4 and b.source == a.source
                assert gauge_shown(b.distance_m, got.status, arm)
                ca, cb = getattr(expected, f"contact_{arm}"), getattr(got, f"contact_{arm}")
                assert cb.level == ca.level and cb.distance_m == pytest.approx(ca.distance_m, abs=2e-4)
            assert got.overlay_left.shape == expected.overlay_left.shape
            assert set(got.stage_ms) == set(expected.stage_ms)
            assert got.stage_ms["registration"] == perception.stage_ms["registration"] > 0


def test_a_registration_older_than_stale_after_s_is_no_data(cfg, sim_source):
    """Perceived on frame 40 (30 fps), presented on later frames: within ``stale_after_s`` (0.2 s) their own
    kinematics give known distances; beyond, both gauges are NO DATA (flag, telemetry rule, overlay, contact)."""
    limit = cfg.overlay.stale_after_s
    with build_pipeline(cfg, sim_source) as pipe:
        perception, _ = _perceive_and_present(pipe, sim_source.frame(40))
        fresh = sim_source.frame(43)  # 0.1 s later
        r = pipe.present(fresh, perception=perception)
        assert r.perception_age_s == pytest.approx(fresh.stamp_s - perception.stamp_s) and r.perception_age_s < limit
        assert not r.status & Status.REGISTRATION_STALE
        assert gauge_shown(r.psm1.distance_m, r.status, "psm1") and gauge_shown(r.psm2.distance_m, r.status, "psm2")
        assert r.contact_psm1.level != "no_data" and not _gauge_no_data(pipe, r, "left")
        # the presenter measured this frame's kinematics: the same distance as the full stages 6-7 give from
        # the same pose and cloud (the tool distancer called directly)
        kin = fresh.psm2
        direct = pipe.tools("psm2", kin, kin.tip_ecm, kin.rcm_ecm, R_fix=None, cloud_ecm=perception.cloud,
                            T_ecm_preop=perception.registration.T_ecm_preop, tracking_ok=perception.tracking)
        assert r.psm2.distance_m == direct.distance_m
        assert r.psm2.tip_ecm is not None and np.allclose(r.psm2.tip_ecm, kin.tip_ecm)

        old = sim_source.frame(40 + int(np.ceil(limit * 30)) + 1)  # just over 0.2 s
        r = pipe.present(old, perception=perception)
        assert r.perception_age_s > limit and r.status & Status.REGISTRATION_STALE
        assert Status.REGISTRATION_STALE & INPUT_MISSING
        for arm in ("psm1", "psm2"):
            assert not gauge_shown(getattr(r, arm).distance_m, r.status, arm)
            assert getattr(r, f"contact_{arm}").level == "no_data"
        assert _gauge_no_data(pipe, r, "left") and _gauge_no_data(pipe, r, "right")
        assert any("ms old" in m for m in r.messages), r.messages

        # a perception from a later frame than the one presented (a clock that jumped back): not trusted
        r = pipe.present(sim_source.frame(39), perception=perception)
        assert r.status & Status.REGISTRATION_STALE


def test_before_the_first_perception_and_after_a_failed_one(cfg, sim_source):
    """No perception yet: NO DATA, as the full pipeline before its first registration. A failed perception (the
    console's ``failed_perception``): STAGE_ERROR shown with the message, the presenter goes on, NO DATA."""
    from server.console.present import failed_perception

    with build_pipeline(cfg, sim_source) as pipe:
        frame = sim_source.frame(40)
        r = pipe.present(frame, perception=None)
        assert r.status & Status.REGISTRATION_STALE and r.perception_seq is None and np.isnan(r.perception_age_s)
        assert not r.psm1.known and not r.psm2.known and r.overlay_left is not None
        failed = failed_perception(None, "perception: RuntimeError: boom")
        r = pipe.present(frame, perception=failed)
        assert r.status & Status.STAGE_ERROR and r.status & Status.REGISTRATION_STALE
        assert "perception: RuntimeError: boom" in r.messages
        perception, _ = _perceive_and_present(pipe, frame)
        after = failed_perception(perception, "perception: RuntimeError: again")
        assert after.stamp_s == perception.stamp_s and after.registration is perception.registration
        r = pipe.present(sim_source.frame(41), perception=after)
        assert r.status & Status.STAGE_ERROR and r.psm2.known  # still young: shown, with the error flagged
        r = pipe.present(sim_source.frame(49), perception=after)
        assert r.status & Status.REGISTRATION_STALE and not gauge_shown(r.psm2.distance_m, r.status, "psm2")


def test_bad_presented_frame_is_flagged_and_not_perceived(cfg, sim_source):
    """A corrupt frame presented against a fresh perception: FRAME_CORRUPT, NO DATA; its ``preprocess`` carries
    an ``INPUT_MISSING`` flag, which is what keeps the console from handing it to perception."""
    with build_pipeline(cfg, sim_source) as pipe:
        good = sim_source.frame(40)
        perception, _ = _perceive_and_present(pipe, good)
        bad = dataclasses.replace(sim_source.frame(41), left=good.left[:10])
        pre = pipe.preprocess(bad)
        assert pre.status & INPUT_MISSING
        r = pipe.present(bad, perception=perception, pre=pre)
        assert r.status & Status.FRAME_CORRUPT and not r.psm1.known and not r.psm2.known
        r = pipe.present(sim_source.frame(42), perception=perception)
        assert r.psm1.known and r.psm2.known


def test_perception_dataclass_is_what_present_reads(cfg, sim_source):
    """A hand-made perception (the model's true pose, no cloud) gives the mesh distance of the true pose: the
    presenter needs nothing but the ``Perception`` fields."""
    frame = sim_source.frame(40)
    truth = frame.truth
    with build_pipeline(cfg, sim_source) as pipe:
        p = Perception(seq=frame.seq, stamp_s=frame.stamp_s, tracking=True,
                       registration=RegistrationState(T_ecm_preop=truth.T_ecm_preop, fitness=1.0, mode="icp"))
        r = pipe.present(frame, perception=p)
        assert r.psm2.source == "mesh" and r.psm1.source == "mesh"
        # against the simulator's own oracle (capsule-to-mesh, true poses): the reported kinematics' noise only
        assert r.psm2.distance_m == pytest.approx(truth.psm2_distance_m, abs=1.5e-3)
        assert r.psm1.distance_m == pytest.approx(truth.psm1_distance_m, abs=1.5e-3)
