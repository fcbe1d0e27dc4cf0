"""Stamps stay integer nanoseconds from the recording to the frame (issue 15): a ROS 2 / ROS 1 bag's header
stamps, a dropped left eye's right stamp, a ``dvrk_data record`` sidecar's ``cpu_ns`` and a bag's total frame
count under a limit."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.sources.dvrk_record import sidecar_stamps_ns
from pipeline.sources.rosbag import RosbagSource
from pipeline.types import StereoFrame

from .bags import BagSpec, stamp_of, write_bag


def _header_ns(k: int, spec: BagSpec, dt: float = 0.0) -> int:
    return int(round((stamp_of(k, spec) + dt) * 1e9))  # what bags.py writes into the headers


@pytest.mark.parametrize("ros", [1, 2])
def test_frame_stamp_ns_is_the_left_header_stamp(tmp_path, ros):
    spec = BagSpec(ros=ros, frames=15)
    path = write_bag(tmp_path / ("b.bag" if ros == 1 else "b"), spec)
    frames = list(RosbagSource(path))
    expected = [_header_ns(k, spec) for k in range(spec.frames)]
    assert [f.stamp_ns for f in frames] == expected
    assert all(isinstance(f.stamp_ns, int) for f in frames)
    # float64 seconds would not have kept them (the reason for the integer path)
    assert any(int(round(f.stamp_s * 1e9)) != f.stamp_ns for f in frames)


def test_a_frame_with_one_eye_keeps_its_exact_stamp(tmp_path):
    """A dropped right image: that frame is stale and still stamped by its left header, exactly."""
    spec = BagSpec(frames=5, drop_right=(2,))
    frames = list(RosbagSource(write_bag(tmp_path / "b", spec)))
    assert [f.stamp_ns for f in frames] == [_header_ns(k, spec) for k in range(5)]
    assert frames[2].stale and frames[2].right is None


def test_a_limited_bag_still_knows_its_length(tmp_path):
    src = RosbagSource(write_bag(tmp_path / "b", BagSpec(frames=9)), max_frames=4)
    assert src.num_frames == 4 and src.total_frames == 9 and len(list(src)) == 4


def test_sidecar_nanoseconds_stay_exact():
    big = [1_700_000_000_123_456_789, 1_700_000_000_156_790_123]
    assert sidecar_stamps_ns({"frames": [{"cpu_ns": v} for v in big]}).tolist() == big
    assert sidecar_stamps_ns({"timestamps_ns": big, "estimated_latency_ms": 10}).tolist() == [v - 10_000_000 for v in big]
    assert sidecar_stamps_ns({"frames": [{"cpu_ts": big[0]}], "estimated_latency": 0.0125}).tolist() == [big[0] - 12_500_000]
    assert sidecar_stamps_ns({"timestamps_ms": [1500.5]}).tolist() == [1_500_500_000]
    assert sidecar_stamps_ns({"timestamps": [2.25]}).tolist() == [2_250_000_000]
    assert sidecar_stamps_ns({"timestamps": big}).tolist() == big  # ns under the old name
    assert sidecar_stamps_ns({"frames": [{"cpu_ns": big[0]}]}).dtype == np.int64


def test_frames_without_an_integer_stamp_derive_it():
    f = StereoFrame(seq=0, stamp_s=1.25, left=None, right=None, psm1=None, psm2=None)
    assert f.stamp_ns == 1_250_000_000
    g = StereoFrame(seq=0, stamp_s=1.7e9, left=None, right=None, psm1=None, psm2=None, stamp_ns=1_700_000_000_000_000_123)
    assert g.stamp_ns == 1_700_000_000_000_000_123
