"""Study store: the virtual fixture's commanded wrench per master in every sample (migration 0005), recorded from
the frame, exported (CSV, Parquet), summarised per session and in the report, and migrated from 0004."""

from __future__ import annotations

import math
import typing

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import inspect, text

from pipeline.distance.fixture import FORCE_STATES, CommandedForce
from server.study.force import force_summary, hold_times
from server.study.recorder import StudyRecorder
from server.study.store import FORCE_STATES as STORE_STATES
from server.study.store import StudyStore, StudyStoreError, run_migrations, sample_row

FORCE_COLUMNS = tuple(f"{a}_force_{c}" for a in ("psm1", "psm2") for c in ("x", "y", "z", "n", "state"))
F1 = np.array([0.3, -1.2, 0.4])          # |F1| = 1.3 N exactly
F2 = np.array([0.0, 0.6, -0.8])          # |F2| = 1.0 N


def test_one_vocabulary_of_force_states():
    from server.study.api import ForceStateIn

    assert tuple(FORCE_STATES) == tuple(STORE_STATES) == typing.get_args(ForceStateIn)


def test_recorded_from_the_frame_read_back_and_exported(store, make_frame, tmp_path):
    rec = StudyRecorder(store)
    sid = rec.start_session("S01", "haptic", 1, "rosbridge:ws://dvrk:9090", {})
    f0 = make_frame(0)
    f0.fixture = (CommandedForce("MTMR", F1, "active"), CommandedForce("MTML", np.zeros(3), "outside"))
    f1 = make_frame(1)
    f1.fixture = (CommandedForce("MTMR", np.zeros(3), "stale"), CommandedForce("MTML", F2, "active", saturated=True))
    f2 = make_frame(2)  # no force output consulted: NULL, never "0 N"
    f3 = make_frame(3)
    f3.fixture = (CommandedForce("MTMR", None, "disconnected"), CommandedForce("MTML", None, "disconnected"))
    for f in (f0, f1, f2, f3):
        assert rec.record_frame(sid, f) > 0
    assert rec.flush(timeout=10)
    rec.stop_session(sid)
    rec.close()

    df = store.table_frame("samples", session_id=sid)
    np.testing.assert_allclose(df.loc[0, ["psm1_force_x", "psm1_force_y", "psm1_force_z"]].to_numpy(float), F1)
    assert df.loc[0, "psm1_force_n"] == pytest.approx(1.3, abs=1e-12)
    assert df.loc[0, "psm1_force_state"] == "active" and df.loc[0, "psm2_force_state"] == "outside"
    assert df.loc[0, "psm2_force_n"] == 0.0
    assert df.loc[1, "psm1_force_state"] == "stale" and df.loc[1, "psm1_force_n"] == 0.0
    assert df.loc[1, "psm2_force_n"] == pytest.approx(1.0, abs=1e-12)
    assert pd.isna(df.loc[2, "psm1_force_state"]) and pd.isna(df.loc[2, "psm1_force_n"])
    assert df.loc[3, "psm2_force_state"] == "disconnected" and pd.isna(df.loc[3, "psm2_force_x"])

    from server.study.export import export_study, load_study_export, session_bytes

    for fmt in ("csv", "parquet"):
        out = export_study(store, tmp_path / f"study_{fmt}.zip", fmt)
        tables = load_study_export(out)
        samples = tables["samples"]
        assert set(FORCE_COLUMNS) <= set(samples.columns), fmt
        assert samples["psm1_force_n"].iloc[0] == pytest.approx(1.3) and samples["psm1_force_y"].iloc[0] == -1.2
        assert samples["psm2_force_state"].tolist()[:2] == ["outside", "active"]
        m = tables["metrics"].iloc[0]
        # Each sample holds 1/30 s (30 Hz stamps): PSM1 pushed in sample 0, PSM2 in sample 1.
        assert m["force_peak_n"] == pytest.approx(1.3) and m["force_mean_on_n"] == pytest.approx(1.15)
        assert m["force_on_s"] == pytest.approx(2 / 30) and m["force_impulse_ns"] == pytest.approx(2.3 / 30)
        assert m["force_n_unknown"] == 4  # sample 2 (not recorded) and 3 (disconnected), both masters
    data, _ = session_bytes(store, sid, "json")
    import json

    doc = json.loads(data)
    assert doc["metrics"]["force"]["peak_n"] == pytest.approx(1.3)
    assert doc["samples"][0]["psm1_force_state"] == "active"


def test_sample_row_checks_the_force_fields():
    row = sample_row(1, 0, 0.0, psm1_force=(3.0, 4.0, 0.0), psm1_force_state="active")
    assert row["psm1_force_n"] == 5.0 and row["psm2_force_state"] is None and row["psm2_force_n"] is None
    assert sample_row(1, 0, 0.0, psm2_force=(0, 0, 0), psm2_force_state="watchdog")["psm2_force_n"] == 0.0
    with pytest.raises(StudyStoreError, match="psm1_force is 1 N but its state is 'stale'"):
        sample_row(1, 0, 0.0, psm1_force=(1.0, 0, 0), psm1_force_state="stale")
    with pytest.raises(StudyStoreError, match="psm2_force_state"):
        sample_row(1, 0, 0.0, psm2_force=(0, 0, 0), psm2_force_state="pushing")
    with pytest.raises(StudyStoreError, match="needs its psm1_force_state"):
        sample_row(1, 0, 0.0, psm1_force=(0.5, 0, 0))
    with pytest.raises(StudyStoreError, match="psm1_force"):
        sample_row(1, 0, 0.0, psm1_force=(12.0, 0, 0), psm1_force_state="active")  # beyond the 10 N cap
    with pytest.raises(StudyStoreError, match="at most 10 N"):
        sample_row(1, 0, 0.0, psm1_force=(6.0, 6.0, 6.0), psm1_force_state="active")
    with pytest.raises(StudyStoreError, match="all 3 components"):
        sample_row(1, 0, 0.0, psm1_force=(1.0, None, 0.0), psm1_force_state="active")


def test_remote_sample_carries_the_force_fields():
    from pydantic import ValidationError

    from server.study.api import SampleIn

    s = SampleIn(idx=0, t_s=0.0, psm1_force=[0.0, 0.6, 0.8], psm1_force_state="active")
    row = sample_row(1, s.idx, s.t_s, **{k: v for k, v in s.model_dump().items() if k not in ("idx", "t_s")})
    assert row["psm1_force_n"] == pytest.approx(1.0) and row["psm1_force_state"] == "active"
    with pytest.raises(ValidationError):
        SampleIn(idx=0, t_s=0.0, psm2_force_state="felt")
    with pytest.raises(ValidationError):
        SampleIn(idx=0, t_s=0.0, psm1_force=[11.0, 0.0, 0.0], psm1_force_state="active")


def test_force_summary_hand_computed():
    """Five samples at 30 Hz with a stall of 0.43 s after the third: the third's force holds only for the 0.15 s
    watchdog (the publisher then sends zero); the last sample holds one more period."""
    t = np.array([0.0, 1 / 30, 2 / 30, 0.5, 0.5 + 1 / 30])
    f1 = np.array([0.0, 1.0, 2.0, 0.0, np.nan])
    s1 = np.array(["outside", "active", "active", "stale", None], dtype=object)
    f2 = np.array([0.0, 0.0, 0.5, 0.0, 0.0])
    s2 = np.array(["outside", "outside", "active", "no_data", "disabled"], dtype=object)
    np.testing.assert_allclose(hold_times(t, cap_s=0.15), [1 / 30, 1 / 30, 0.15, 1 / 30, 1 / 30])
    s = force_summary(t, f1, f2, s1, s2, watchdog_s=0.15)
    assert s.peak_n == 2.0
    assert s.mean_on_n == pytest.approx((1.0 + 2.0 + 0.5) / 3)
    assert s.psm1_on_s == pytest.approx(1 / 30 + 0.15) and s.psm2_on_s == pytest.approx(0.15)
    assert s.on_s == pytest.approx(1 / 30 + 0.15)  # either master: the union, not the sum
    assert s.impulse_ns == pytest.approx(1.0 / 30 + 2.0 * 0.15 + 0.5 * 0.15)
    assert (s.n_recorded, s.n_unknown) == (9, 1)
    assert s.states == {"active": 3, "disabled": 1, "no_data": 1, "outside": 3, "stale": 1}
    # A segment boundary (source switch) ends a hold there too.
    seg = np.array([0, 0, 1, 1, 1])
    np.testing.assert_allclose(hold_times(t, seg, cap_s=1.0), [1 / 30, 1 / 30, 0.5 - 2 / 30, 1 / 30, 1 / 30])
    empty = force_summary(np.empty(0), np.empty(0), np.empty(0), np.empty(0, object), np.empty(0, object))
    assert math.isnan(empty.peak_n) and empty.on_s == 0.0 and empty.n_unknown == 0


def _stored_session(store, subject, modality, forces1, *, dt=1 / 30, watchdog_s=0.15):
    sid = store.create_session(subject, modality, 1, source="sim",
                               config_snapshot={"haptics": {"watchdog_s": watchdog_s}})
    rows = []
    for k, f in enumerate(forces1):
        active = f > 0
        rows.append(sample_row(sid, k, k * dt, psm1_distance_m=0.004 if active else 0.02, psm2_distance_m=0.03,
                               psm1_tip=(0.0, 0.0, 0.1 + 0.001 * k), psm2_tip=(0.01, 0.0, 0.1),
                               psm1_force=(0.0, -f, 0.0), psm1_force_state="active" if active else "outside",
                               psm2_force=(0.0, 0.0, 0.0),
                               psm2_force_state="outside" if modality != "ar" else "disabled"))
    store.add_samples(rows)
    store.end_session(sid, t_s=(len(forces1) - 1) * dt)
    return sid


def test_report_force_summary_hand_computed(sqlite_store, tmp_path):
    """Two subjects in Haptic (S01: 10 samples, 1 N in 3 of them; S02: 2 N in 6) and one AR session (no force):
    the report's per-modality means are the hand-computed figures."""
    from server.study.report import analyse_study, report_markdown, write_csvs

    s = sqlite_store
    _stored_session(s, "S01", "haptic", [0, 0, 1, 1, 1, 0, 0, 0, 0, 0])
    _stored_session(s, "S02", "haptic", [0, 2, 2, 2, 2, 2, 2, 0, 0, 0])
    _stored_session(s, "S01", "ar", [0] * 10)
    res = analyse_study(s)
    table = {r["modality"]: r for r in res.force_table()}
    h = table["haptic"]
    assert h["sessions"] == h["recorded_sessions"] == 2
    assert h["peak_n"] == pytest.approx((1.0 + 2.0) / 2)
    assert h["mean_on_n"] == pytest.approx((1.0 + 2.0) / 2)
    assert h["on_s"] == pytest.approx((3 / 30 + 6 / 30) / 2)
    assert h["impulse_ns"] == pytest.approx((3 * 1.0 / 30 + 6 * 2.0 / 30) / 2)
    ar = table["ar"]
    assert ar["peak_n"] == 0.0 and ar["on_s"] == 0.0 and ar["mean_on_n"] is None
    md = report_markdown(res)
    assert "## Force feedback" in md and "| Haptic | 2 (2) | 1.500 | 1.500 | 0.15 | 0.250 | 0 |" in md
    paths = write_csvs(res, tmp_path)
    force = pd.read_csv(next(p for p in paths if p.name == "force.csv"))
    row = force[(force.subject_id == "S02") & (force.modality == "haptic")].iloc[0]
    assert row["force_on_s"] == pytest.approx(0.2) and row["force_impulse_ns"] == pytest.approx(0.4)
    assert row["states"] == "active=6 outside=14"


@pytest.fixture
def migration_store(store_url):
    s = StudyStore(store_url)
    yield s
    s.close()


def test_migration_0005_upgrades_a_0004_database_without_losing_rows(migration_store):
    s = migration_store
    sid = _stored_session(s, "S01", "ar_haptic", [0, 1.5, 1.5, 0])
    other = _stored_session(s, "S02", "control", [0] * 3)
    run_migrations(s.engine, "0004", downgrade=True)
    cols = {c["name"] for c in inspect(s.engine).get_columns("samples")}
    assert not set(FORCE_COLUMNS) & cols and "psm1_contact_level" in cols
    with s.engine.begin() as conn:  # a row written by a 0004 SafeAR
        conn.execute(text("INSERT INTO samples (session_id, idx, t_s, psm1_distance_m, status, segment) "
                          "VALUES (:s, 3, 0.1, 0.0123, 0, 0)"), {"s": other})
    run_migrations(s.engine)
    assert s.sample_count() == 4 + 4
    with s.engine.connect() as conn:
        rows = conn.execute(text("SELECT session_id, idx, psm1_distance_m, psm1_tip_z, psm1_force_n, psm1_force_state "
                                 "FROM samples ORDER BY session_id, idx")).all()
    assert [(r[0], r[1]) for r in rows] == [(sid, k) for k in range(4)] + [(other, k) for k in range(4)]
    assert all(r[4] is None and r[5] is None for r in rows)  # not invented
    assert rows[1][2] == pytest.approx(0.004) and rows[1][3] == pytest.approx(0.101)
    assert rows[-1][2] == pytest.approx(0.0123)
    assert s.get_session(sid).modality == "ar_haptic"
    # Written again at head, read back.
    s.add_samples([sample_row(sid, 4, 0.2, psm1_force=(0.0, 0.0, 2.0), psm1_force_state="active")])
    assert s.force_arrays(sid).psm1_force_n.tolist()[-1] == 2.0
