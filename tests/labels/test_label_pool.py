"""The label pool's observer: fills with every shown frame, then weighs new frames at most every
``[labels] pool_every_s`` and keeps the frames most unlike each other."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from pipeline.config import load_config
from server.labels.service import LabelService


class _Loop:
    source_spec = "fake:test"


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
