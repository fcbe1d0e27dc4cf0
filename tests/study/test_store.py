"""StudyStore on SQLite and (with SAFEAR_TEST_PG_URL) PostgreSQL: migrations, sessions, samples, SUS."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sqlalchemy import text

from server.study.store import (
    HEAD_REVISION,
    Base,
    StudyStore,
    StudyStoreError,
    event_row,
    sample_row,
)


class TestMigrations:
    def test_schema_matches_models(self, store):
        from alembic.autogenerate import compare_metadata
        from alembic.migration import MigrationContext

        with store.engine.connect() as conn:
            assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
            assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == HEAD_REVISION

    def test_head_revision_constant(self):
        from alembic.script import ScriptDirectory

        from server.study.store import HEAD_REVISION, alembic_config

        assert ScriptDirectory.from_config(alembic_config()).get_current_head() == HEAD_REVISION

    def test_downgrade_and_upgrade(self, store):
        from server.study.store import current_revision, run_migrations

        run_migrations(store.engine, "base", downgrade=True)
        assert current_revision(store.engine) is None
        with store.engine.connect() as conn:
            assert conn.execute(text("SELECT COUNT(*) FROM alembic_version")).scalar() == 0
        run_migrations(store.engine)
        assert current_revision(store.engine) == HEAD_REVISION

    def test_reopen_keeps_data(self, store_url):
        with StudyStore(store_url) as a:
            sid = a.create_session("S01", "ar", 1, source="sim")
        with StudyStore(store_url) as b:  # migrations are a no-op the second time
            assert b.get_session(sid).subject_id == "S01"

    def test_sqlite_is_wal_and_synchronous_full(self, tmp_path):
        with StudyStore(f"sqlite:///{tmp_path / 'x.db'}") as s, s.engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1

    def test_sqlite_parent_directory_created(self, tmp_path):
        with StudyStore(f"sqlite:///{tmp_path / 'a' / 'b' / 'x.db'}"):
            pass
        assert (tmp_path / "a" / "b" / "x.db").exists()


class TestSessions:
    def test_lifecycle(self, store):
        sid = store.create_session("S01", "control", 2, source="sim", config_snapshot={"study": {"risk_m": 0.03}})
        info = store.get_session(sid)
        assert (info.subject_id, info.modality, info.round, info.source) == ("S01", "control", 2, "sim")
        assert info.open and info.config_snapshot == {"study": {"risk_m": 0.03}}
        store.end_session(sid)
        store.end_session(sid)  # the first stop wins
        info = store.get_session(sid)
        assert not info.open
        kinds = [e["kind"] for e in store.session_events(sid)]
        assert kinds == ["start", "stop"]
        assert store.list_subjects() == [{"id": "S01", "created_at_s": pytest.approx(info.started_at_s), "session_count": 1}]

    def test_next_round(self, store):
        assert store.next_round("S01", "ar") == 1
        store.create_session("S01", "ar", 3)
        assert store.next_round("S01", "ar") == 4
        assert store.next_round("S01", "control") == 1

    @pytest.mark.parametrize("subject", ["Jane Doe", "jane@example.org", "", "x" * 33, "ü", None, 7])
    def test_names_refused(self, store, subject):
        with pytest.raises(StudyStoreError, match="pseudonymous"):
            store.create_session(subject, "ar", 1)

    def test_bad_modality_and_round(self, store):
        with pytest.raises(StudyStoreError, match="modality"):
            store.create_session("S01", "experiment", 1)
        with pytest.raises(StudyStoreError, match="round"):
            store.create_session("S01", "ar", -1)
        with pytest.raises(StudyStoreError, match="round"):
            store.create_session("S01", "ar", 1.5)

    def test_unknown_session(self, store):
        with pytest.raises(StudyStoreError, match="unknown session"):
            store.get_session(999)
        with pytest.raises(StudyStoreError, match="unknown session"):
            store.end_session(999)


class TestSamples:
    def test_round_trip_with_unknowns(self, store):
        sid = store.create_session("S01", "ar", 1)
        rows = [
            sample_row(sid, 0, 0.0, psm1_distance_m=0.01, psm2_distance_m=float("nan"), psm1_tip=(1e-3, 2e-3, 0.1),
                       psm2_tip=None, fitness=0.8, status=4, frame_seq=17, wall_s=1.7e9),
            sample_row(sid, 1, 1 / 30, psm1_distance_m=float("inf"), psm2_distance_m=0.02, psm1_tip=(0.0, 0.0, float("nan")),
                       psm2_tip=(0.0, 0.01, 0.1), fitness=None),
        ]  # fmt: skip
        store.add_samples(rows)
        arr = store.session_arrays(sid)
        assert len(arr) == 2
        np.testing.assert_array_equal(arr.idx, [0, 1])
        np.testing.assert_allclose(arr.t_s, [0.0, 1 / 30])
        assert arr.psm1_distance_m[0] == pytest.approx(0.01) and math.isnan(arr.psm1_distance_m[1])
        assert math.isnan(arr.psm2_distance_m[0]) and arr.psm2_distance_m[1] == pytest.approx(0.02)
        np.testing.assert_allclose(arr.psm1_tip_ecm[0], [1e-3, 2e-3, 0.1])
        assert np.isnan(arr.psm2_tip_ecm[0]).all() and math.isnan(arr.psm1_tip_ecm[1, 2])
        assert arr.status.tolist() == [4, 0] and math.isnan(arr.fitness[1])
        info = store.get_session(sid)
        assert info.sample_count == 2 and info.t_span_s == pytest.approx(1 / 30)

    def test_resent_samples_are_skipped(self, store):
        sid = store.create_session("S01", "ar", 1)
        store.add_samples([sample_row(sid, k, k / 30, psm1_distance_m=0.01) for k in range(5)])
        store.add_samples([sample_row(sid, k, k / 30, psm1_distance_m=0.99) for k in range(3, 8)])
        arr = store.session_arrays(sid)
        assert arr.idx.tolist() == list(range(8))
        assert arr.psm1_distance_m[3] == pytest.approx(0.01)  # the first write stays
        assert store.max_sample_idx(sid) == 7 and store.sample_count(sid) == 8

    def test_samples_and_events_in_one_transaction(self, store):
        sid = store.create_session("S01", "ar", 1)
        with pytest.raises(Exception):
            store.add_samples([sample_row(sid, 0, 0.0)], [event_row(999, "note")])  # FK violation
        assert store.sample_count(sid) == 0

    def test_malformed_rows(self, store):
        with pytest.raises(StudyStoreError, match="finite"):
            sample_row(1, 0, float("nan"))
        with pytest.raises(StudyStoreError, match="3 coordinates"):
            sample_row(1, 0, 0.0, psm1_tip=(1.0, 2.0))
        with pytest.raises(StudyStoreError, match="lower-case identifier"):
            event_row(1, "Drop Table")

    def test_samples_for_unknown_session_rejected(self, store):
        from sqlalchemy.exc import IntegrityError

        with pytest.raises(IntegrityError):
            store.add_samples([sample_row(12345, 0, 0.0)])


class TestSus:
    def test_store_and_latest(self, store):
        sid = store.create_session("S02", "ar", 1)
        a = store.add_sus("S02", "ar", [3] * 10, session_id=sid)
        b = store.add_sus("S02", "ar", [4, 2, 4, 1, 4, 2, 5, 1, 4, 2])
        c = store.add_sus("S03", "control", [5, 1] * 5)  # creates the subject
        assert (a.score, b.score, c.score) == (50.0, 82.5, 100.0)
        assert [r.answers for r in store.list_sus()][1] == (4, 2, 4, 1, 4, 2, 5, 1, 4, 2)
        latest = store.latest_sus()
        assert latest[("S02", "ar")].score == 82.5 and latest[("S03", "control")].session_id is None

    def test_invalid(self, store):
        from server.study.sus import SusError

        with pytest.raises(SusError):
            store.add_sus("S02", "ar", [3] * 9)
        with pytest.raises(StudyStoreError, match="pseudonymous"):
            store.add_sus("Jane Doe", "ar", [3] * 10)
        with pytest.raises(StudyStoreError, match="unknown session"):
            store.add_sus("S02", "ar", [3] * 10, session_id=42)
        assert store.list_sus() == []


def test_table_frame(store):
    sid = store.create_session("S01", "ar", 1)
    store.add_samples([sample_row(sid, 0, 0.0, psm1_distance_m=0.01)])
    assert list(store.table_frame("samples")["psm1_distance_m"]) == [pytest.approx(0.01)]
    assert len(store.table_frame("events", session_id=sid)) == 1
    with pytest.raises(StudyStoreError, match="unknown table"):
        store.table_frame("users")
