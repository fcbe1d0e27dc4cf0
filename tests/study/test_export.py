"""Export round trips: one session and the whole study, as CSV, Parquet and JSON."""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pandas as pd
import pytest

from server.study.export import ExportError, export_session, export_study, load_study_export, session_bytes
from server.study.store import StudyStoreError, sample_row

NAN = float("nan")


@pytest.fixture
def filled(store):
    sid = store.create_session("S01", "ar", 2, source="sim", config_snapshot={"study": {"risk_m": 0.03}, "list": [1, 2]})
    rows = [
        sample_row(sid, k, k / 30, psm1_distance_m=NAN if k == 3 else 0.004 + 1e-5 * k, psm2_distance_m=0.02,
                   psm1_tip=(1e-3 * k, 0.0, 0.1), psm2_tip=None if k == 5 else (0.0, 1e-3 * k, 0.1),
                   fitness=0.9, status=256 if k == 3 else 0, frame_seq=100 + k)
        for k in range(40)
    ]  # fmt: skip
    store.add_samples(rows)
    store.add_event(sid, "pause", {"by": "operator"})
    store.end_session(sid)
    other = store.create_session("S02", "control", 1)
    store.add_samples([sample_row(other, 0, 0.0, psm1_distance_m=0.03)])
    store.end_session(other)
    store.add_sus("S01", "ar", [4, 2, 4, 1, 4, 2, 5, 1, 4, 2], session_id=sid)
    return store, sid


def _assert_samples_equal(frame: pd.DataFrame, store, sid: int) -> None:
    arr = store.session_arrays(sid)
    assert frame["idx"].tolist() == arr.idx.tolist()
    np.testing.assert_allclose(frame["t_s"].to_numpy(float), arr.t_s)
    np.testing.assert_allclose(frame["psm1_distance_m"].to_numpy(float), arr.psm1_distance_m, equal_nan=True)
    np.testing.assert_allclose(frame[["psm2_tip_x", "psm2_tip_y", "psm2_tip_z"]].to_numpy(float), arr.psm2_tip_ecm,
                               equal_nan=True)  # fmt: skip
    # Status by name (issue 15), its integer beside it.
    assert frame["status_code"].tolist() == arr.status.tolist()
    from server.study.export import status_names

    assert frame["status"].tolist() == [status_names(c) for c in arr.status.tolist()]


class TestSession:
    def test_csv(self, filled, tmp_path):
        store, sid = filled
        path = export_session(store, sid, tmp_path, "csv")
        assert path.name == f"session_{sid}_S01_ar_r2.csv"
        frame = pd.read_csv(path)
        assert set(frame[["subject_id", "modality", "round"]].itertuples(index=False)) == {("S01", "ar", 2)}
        _assert_samples_equal(frame, store, sid)

    def test_parquet_carries_the_session(self, filled, tmp_path):
        import pyarrow.parquet as pq

        store, sid = filled
        path = export_session(store, sid, tmp_path / "s.parquet", "parquet")
        _assert_samples_equal(pd.read_parquet(path), store, sid)
        meta = json.loads(pq.read_schema(path).metadata[b"safear"])
        assert meta["session"]["config_snapshot"] == {"study": {"risk_m": 0.03}, "list": [1, 2]}
        assert [e["kind"] for e in meta["events"]] == ["start", "pause", "stop"]
        assert meta["metrics"]["n_samples"] == 40

    def test_json(self, filled, tmp_path):
        store, sid = filled
        doc = json.loads(export_session(store, sid, tmp_path / "s.json", "json").read_text())
        assert doc["format"] == "safear-study-session" and doc["session"]["subject_id"] == "S01"
        assert doc["samples"][3]["psm1_distance_m"] is None  # NaN -> null
        _assert_samples_equal(pd.DataFrame(doc["samples"]), store, sid)
        assert doc["metrics"]["d_min_m"] == pytest.approx(0.004)
        assert doc["metrics"]["n_collisions"] == 1

    def test_bad_input(self, filled):
        store, sid = filled
        with pytest.raises(ExportError, match="csv, parquet, json"):
            session_bytes(store, sid, "xlsx")
        with pytest.raises(StudyStoreError, match="unknown session"):
            session_bytes(store, 999, "csv")


@pytest.mark.parametrize("fmt", ["csv", "parquet", "json"])
def test_study_zip_round_trip(filled, tmp_path, fmt):
    store, sid = filled
    path = export_study(store, tmp_path, fmt)
    assert path.name == f"safear_study_{fmt}.zip"
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
    assert names == {"manifest.json"} | {f"{t}.{fmt}" for t in ("subjects", "sessions", "samples", "events", "sus_answers", "metrics", "quarantine")}
    back = load_study_export(path)
    for table in ("subjects", "sessions", "samples", "events", "sus_answers"):
        original = store.table_frame(table)
        if table == "samples":  # exported with the status by name and status_code beside it (issue 15)
            from server.study.export import _named_status

            original = _named_status(original)
        got = back[table]
        assert len(got) == len(original), table
        assert list(got.columns) == list(original.columns), table
    _assert_samples_equal(back["samples"][back["samples"]["session_id"] == sid], store, sid)
    sessions = back["sessions"].set_index("id")
    assert sessions.loc[sid, "config_snapshot"] == {"study": {"risk_m": 0.03}, "list": [1, 2]}
    assert math.isnan(float(sessions.loc[sid, "ended_at_s"])) is False
    events = back["events"]
    assert events[events["kind"] == "pause"]["detail"].tolist() == [{"by": "operator"}]
    sus = back["sus_answers"].iloc[0]
    assert [int(sus[f"q{k}"]) for k in range(1, 11)] == [4, 2, 4, 1, 4, 2, 5, 1, 4, 2] and sus["score"] == 82.5
    metrics = back["metrics"].set_index("session_id")
    assert metrics.loc[sid, "n_collisions"] == 1 and metrics.loc[sid, "d_min_m"] == pytest.approx(0.004)


def test_empty_study_exports(sqlite_store, tmp_path):
    back = load_study_export(export_study(sqlite_store, tmp_path / "empty.zip", "csv"))
    assert len(back["samples"]) == 0 and "psm1_distance_m" in back["samples"].columns


def test_not_an_export(tmp_path):
    bad = tmp_path / "x.zip"
    with zipfile.ZipFile(bad, "w") as zf:
        zf.writestr("hello.txt", "hi")
    with pytest.raises(ExportError, match="manifest"):
        load_study_export(bad)
