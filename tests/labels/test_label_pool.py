"""The label pool's observer: fills with every shown frame, then weighs new frames at most every
``[labels] pool_every_s`` and keeps the frames most unlike each other."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from pipeline.config import load_config
from server.labels.service import LabelService


class _Loop:
    source_spec = "fake:test"
    latest = None
    latest_perceived = None


def _frame(seq: int, value: int) -> SimpleNamespace:
    img = np.zeros((36, 64, 3), np.uint8)
    img[:, : 8 + (value % 48)] = 40 + (value * 37) % 200  # a different layout and colour per value
    return SimpleNamespace(seq=seq, stamp_s=seq / 30.0, plain_left=img, vessel_mask=None)


def _service(tmp_path, *, pool_frames: int, every_s: float) -> LabelService:
    cfg = load_config(None).updated({"labels": {"root": str(tmp_path / "labels"), "models": str(tmp_path / "models"),
                                                "pool_frames": pool_frames, "pool_every_s": every_s,
                                                "apply_active": False}})
    return LabelService(cfg, _Loop())


def test_pool_fills_with_every_frame_then_weighs_at_most_every_interval(tmp_path, monkeypatch):
    svc = _service(tmp_path, pool_frames=4, every_s=0.5)
    clock = [100.0]
    monkeypatch.setattr("server.labels.service.time.monotonic", lambda: clock[0])
    for seq in range(4):  # filling: every frame goes in, whatever the clock says
        svc._observe(_frame(seq, seq))
    assert [c.frame_id for c in svc.pool] == [0, 1, 2, 3]
    # Full: a very different frame 0.1 s later is not even weighed ...
    calls = []
    real = svc._observe.__globals__["distances"]
    monkeypatch.setitem(svc._observe.__globals__, "distances", lambda a, b: calls.append(1) or real(a, b))
    clock[0] += 0.1
    svc._observe(_frame(10, 200))
    assert not calls and 10 not in [c.frame_id for c in svc.pool]
    # ... the next one after the interval is, and replaces the most redundant pool frame.
    clock[0] += 0.5
    svc._observe(_frame(11, 200))
    assert calls and 11 in [c.frame_id for c in svc.pool] and len(svc.pool) == 4
    svc.close()


def test_pool_every_zero_weighs_every_frame(tmp_path):
    svc = _service(tmp_path, pool_frames=2, every_s=0.0)
    for seq, value in enumerate((0, 1, 200, 201)):
        svc._observe(_frame(seq, value))
    assert len(svc.pool) == 2 and {c.frame_id for c in svc.pool} != {0, 1}
    svc.close()


def _packet(seq: int, wall_s: float, *, mask: bool, perception_seq: int | None = None) -> SimpleNamespace:
    res = _frame(seq, seq)
    res.vessel_mask = np.ones(res.plain_left.shape[:2], bool) if mask else None
    res.perception_seq = seq if perception_seq is None else perception_seq
    return SimpleNamespace(result=res, capture_wall_s=wall_s)


def test_capture_takes_the_newest_frame_with_its_own_mask(tmp_path):
    """Presenting every frame (``[server] present = "every_frame"``), most frames carry no mask of their own: the
    capture must pair an image with the segmenter's mask of that same frame."""
    svc = _service(tmp_path, pool_frames=4, every_s=0.5)
    svc.loop.latest = _packet(10, 100.3, mask=False, perception_seq=8)
    svc.loop.latest_perceived = _packet(8, 100.23, mask=True)
    cap = svc.capture_latest()
    assert cap.frame_id == 8 and cap.prior is not None and cap.prior.all()
    svc.loop.latest_perceived = _packet(8, 98.0, mask=True)  # perception stalled for 2 s: the newest frame
    cap = svc.capture_latest()
    assert cap.frame_id == 10 and cap.prior is None
    svc.close()


def test_pool_skips_frames_presented_against_another_frames_perception(tmp_path):
    svc = _service(tmp_path, pool_frames=4, every_s=0.0)
    svc._observe(_packet(1, 0.0, mask=False, perception_seq=0).result)  # presented with frame 0's perception
    svc._observe(_packet(2, 0.0, mask=True).result)                      # perceived itself
    svc._observe(_packet(3, 0.0, mask=False).result)                     # perceived, the segmenter found nothing
    assert [c.frame_id for c in svc.pool] == [2, 3]
    svc.close()
