"""Control, AR, Haptic, AR+Haptic (server/study/modalities.py): the store and its migration 0004, the API's
validation, the console's refusal of a Haptic session without forces, and the report comparing every modality
run (pairwise Wilcoxon, Holm-corrected, checked by hand and against scipy)."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from fastapi.testclient import TestClient
from scipy import stats

from server.study.modalities import MODALITIES, check_sql, modality_problem
from server.study.report import analyse_study, report_markdown, write_report
from server.study.stats import holm_adjust, pairwise_holm
from server.study.store import HEAD_REVISION, StudyStore, StudyStoreError, current_revision, run_migrations, sample_row

GOOD = [4, 2, 4, 1, 4, 2, 5, 1, 4, 2]


def add_session(store, subject, modality, *, contact_samples, step_m=0.001, n=90):
    """90 samples at 30 Hz; PSM1 at 4 mm for ``contact_samples`` samples, else 2 cm; PSM2 at 5 cm."""
    sid = store.create_session(subject, modality, 1)
    store.add_samples([
        sample_row(sid, k, k / 30, psm1_distance_m=0.004 if 10 <= k < 10 + contact_samples else 0.02,
                   psm2_distance_m=0.05, psm1_tip=(k * step_m, 0.0, 0.1), psm2_tip=(0.0, 0.0, 0.1))
        for k in range(n)
    ])
    store.end_session(sid)
    return sid


def d_mean_cm(contact: int) -> float:
    return (contact * 0.4 + (90 - contact) * 2.0) / 90


# ------------------------------------------------------------------------------------------- store


def test_store_accepts_the_four_modalities_and_names_them_when_refusing(store):
    for m in MODALITIES:
        sid = store.create_session("S01", m, 1)
        assert store.get_session(sid).modality == m
        assert store.add_sus("S01", m, GOOD).modality == m
    with pytest.raises(StudyStoreError, match="'control', 'ar', 'haptic', 'ar_haptic'"):
        store.create_session("S01", "vr", 1)
    with pytest.raises(StudyStoreError, match="one of"):
        store.add_sus("S01", "force", GOOD)
    assert modality_problem("ar_haptic") is None and "got 'AR'" in modality_problem("AR")


def test_check_constraint_enforced_by_the_database(store):
    from sqlalchemy import text
    from sqlalchemy.exc import IntegrityError

    store.create_session("S01", "haptic", 1)
    with pytest.raises(IntegrityError), store.engine.begin() as conn:
        conn.execute(text("UPDATE sessions SET modality = 'vr'"))
    with store.engine.connect() as conn:
        assert conn.execute(text("SELECT modality FROM sessions")).scalar() == "haptic"


def test_migration_0004_keeps_rows_renames_constraints_and_guards_the_downgrade(store_url):
    from sqlalchemy import create_engine, inspect, text

    url = store_url
    sqlite = url.startswith("sqlite")
    engine = create_engine(url)
    run_migrations(engine, "0002")  # a store of the previous SafeAR, with data referencing sessions
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO subjects VALUES ('S01', 1000.0)"))
        conn.execute(text("INSERT INTO sessions (subject_id, modality, round, started_at_s, ended_at_s, source,"
                          " config_snapshot, end_reason) VALUES ('S01', 'ar', 1, 1000.0, 1010.0, 'sim', '{}', 'stopped')"))
        assert conn.execute(text("SELECT id FROM sessions")).scalar() == 1  # (no explicit id: PG's sequence moves)
        for k in range(5):
            conn.execute(text("INSERT INTO samples (session_id, idx, t_s, wall_s, status, segment) "
                              "VALUES (1, :k, :t, :w, 0, 0)"), {"k": k, "t": k / 30, "w": 1000.0 + k})
        conn.execute(text("INSERT INTO events (session_id, t_s, wall_s, kind) VALUES (1, 0.0, 1000.0, 'start')"))
    engine.dispose()
    with StudyStore(url, create=False) as store:  # opens and migrates in place
        assert current_revision(store.engine) == HEAD_REVISION  # 0004 and what came after it (0005: forces)
        assert store.sample_count(1) == 5 and store.get_session(1).modality == "ar"
        checks = inspect(store.engine).get_check_constraints("sessions")
        assert [c["name"] for c in checks] == ["ck_sessions_modality"]
        if sqlite:  # PostgreSQL prints its own normal form of the expression
            assert checks[0]["sqltext"] == check_sql()
        assert [c["name"] for c in inspect(store.engine).get_check_constraints("sus_answers")] == ["ck_sus_answers_modality"]
        sid = store.create_session("S01", "ar_haptic", 1)
        with pytest.raises(StudyStoreError):
            store.create_session("S01", "vr", 1)
        if sqlite:
            with store.engine.connect() as conn:
                assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1  # back on after migrating
        with pytest.raises(RuntimeError, match="haptic modality"):
            run_migrations(store.engine, "0002", downgrade=True)  # would lose the AR+Haptic session
        assert current_revision(store.engine) == HEAD_REVISION  # rolled back as a whole
        with store.engine.begin() as conn:
            conn.execute(text("DELETE FROM events WHERE session_id = :s"), {"s": sid})
            conn.execute(text("DELETE FROM sessions WHERE id = :s"), {"s": sid})
        run_migrations(store.engine, "0002", downgrade=True)
        assert current_revision(store.engine) == "0002" and store.sample_count(1) == 5


# ---------------------------------------------------------------------------------------- console


@pytest.fixture
def console(cfg, tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "server"))
    from console_fakes import BASE_URL, WS_TEST_HOSTS, fake_factories

    from server.console.app import create_app
    from server.auth import make_policy
    from server.console.loop import PerceptionLoop

    src_f, pipe_f, _ = fake_factories()
    loop = PerceptionLoop(cfg, "fake:30", source_factory=src_f, pipeline_factory=pipe_f).start()
    app = create_app(cfg, loop, auth=make_policy(cfg, "127.0.0.1", extra_hosts=WS_TEST_HOSTS))
    with TestClient(app, base_url=BASE_URL) as c:
        yield c, app, loop
    loop.stop()


class StubPublisher:
    url = "ws://dvrk:9090"

    def __init__(self, connected=True, why=None):
        self.connected = connected
        self.why = why

    def gate(self):
        return self.why


def test_console_refuses_a_haptic_session_without_forces(console):
    client, app, loop = console
    body = {"subject_id": "S01", "modality": "haptic", "round": 1}
    r = client.post("/api/session/start", json=body)
    assert r.status_code == 409 and "[haptics] enabled = true" in r.json()["detail"]
    app.state.haptics = StubPublisher(connected=False)
    r = client.post("/api/session/start", json=body)
    assert r.status_code == 409 and "not connected" in r.json()["detail"]
    app.state.haptics = StubPublisher(why="source fake is not live")
    r = client.post("/api/session/start", json=dict(body, modality="ar_haptic"))
    assert r.status_code == 409 and "source fake is not live" in r.json()["detail"]
    assert client.post("/api/session/start", json=dict(body, modality="vr")).status_code == 422
    app.state.haptics = StubPublisher()
    r = client.post("/api/session/start", json=dict(body, modality="ar_haptic"))
    assert r.status_code == 200 and r.json()["session"]["modality"] == "ar_haptic"
    assert loop.sessions.modality == "ar_haptic"
    assert client.post("/api/session/stop", json={}).status_code == 200
    app.state.haptics = None
    assert client.post("/api/session/start", json=dict(body, modality="control")).status_code == 200  # no forces needed


def test_surgeon_stream_is_plain_in_control_and_haptic():
    from server.study.modalities import shows_overlay

    assert [shows_overlay(m) for m in (None, *MODALITIES)] == [True, False, True, False, True]


def test_remote_logger_and_sus_accept_the_haptic_modalities(sqlite_store):
    from server.auth import AuthPolicy
    from server.study.api import make_app
    from server.study.recorder import StudyRecorder

    rec = StudyRecorder(sqlite_store)
    app = make_app(sqlite_store, rec, None, auth=AuthPolicy(extra_hosts=frozenset({"testserver"})))
    try:
        with TestClient(app) as c:
            r = c.post("/api/study/sessions", json={"subject_id": "S02", "modality": "ar_haptic"})
            assert r.status_code == 201 and r.json()["modality"] == "ar_haptic", r.text
            r = c.post("/api/study/sus", json={"subject_id": "S02", "modality": "haptic", "answers": GOOD})
            assert r.status_code in (200, 201) and r.json()["modality"] == "haptic", r.text
            r = c.post("/api/study/sus", json={"subject_id": "S02", "modality": "force", "answers": GOOD})
            assert r.status_code == 422
    finally:
        rec.close()


# ----------------------------------------------------------------------------------------- report


def test_holm_hand_case():
    # sorted 0.005, 0.01, 0.03, 0.04 (m = 4): x4 = 0.02, x3 = 0.03, x2 = 0.06, x1 = 0.04 -> monotone 0.06
    assert holm_adjust([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    out = holm_adjust([0.2, float("nan"), 0.01])  # NaN: no test, not in the family (m = 2)
    assert out[0] == pytest.approx(0.2) and np.isnan(out[1]) and out[2] == pytest.approx(0.02)
    assert holm_adjust([0.6, 0.7]) == pytest.approx([1.0, 1.0])  # capped at 1


CONTACT = {  # PSM1 samples at 4 mm per subject and modality: AR and force both help, together most
    "control": [60, 55, 70, 52, 65, 58, 61],
    "ar": [30, 35, 20, 28, 40, 33, 25],
    "haptic": [40, 45, 30, 38, 47, 41, 36],
    "ar_haptic": [10, 12, 5, 15, 20, 9, 8],
}


@pytest.fixture
def four(sqlite_store):
    s = sqlite_store
    for k in range(7):
        for m in MODALITIES:
            add_session(s, f"S{k}", m, contact_samples=CONTACT[m][k])
            s.add_sus(f"S{k}", m, GOOD if m != "control" else [3] * 10)
    add_session(s, "S9", "control", contact_samples=50)  # Control and Haptic only: in those pairs
    add_session(s, "S9", "haptic", contact_samples=10)
    return s


def test_report_compares_every_modality_run(four, tmp_path):
    res = analyse_study(four)
    assert res.modalities_run == list(MODALITIES) and res.beyond_paper
    table = {r["key"]: r for r in res.table()}  # the paper's Table V is unchanged: Control vs AR, 7 pairs
    assert table["d_mean"]["n"] == 7
    assert table["d_mean"]["p_value"] == pytest.approx(
        stats.wilcoxon([d_mean_cm(c) for c in CONTACT["ar"]], [d_mean_cm(c) for c in CONTACT["control"]]).pvalue)
    comps = res.comparisons["d_mean"]
    assert [(c.a, c.b) for c in comps] == [("control", "ar"), ("control", "haptic"), ("control", "ar_haptic"),
                                           ("ar", "haptic"), ("ar", "ar_haptic"), ("haptic", "ar_haptic")]
    raw = []
    for c in comps:
        subjects = [k for k in range(7)] + ([9] if (c.a, c.b) == ("control", "haptic") else [])
        va = [d_mean_cm(CONTACT[c.a][k]) if k < 9 else d_mean_cm(50 if c.a == "control" else 10) for k in subjects]
        vb = [d_mean_cm(CONTACT[c.b][k]) if k < 9 else d_mean_cm(10) for k in subjects]
        assert c.test.n == len(subjects)
        assert c.test.p_value == pytest.approx(stats.wilcoxon(vb, va).pvalue)
        assert c.test.mean_control == pytest.approx(np.mean(va)) and c.test.mean_ar == pytest.approx(np.mean(vb))
        raw.append(c.test.p_value)
    # Holm by hand over the metric's six tests
    order = np.argsort(raw)
    adj = np.maximum.accumulate([min(1.0, (6 - i) * raw[j]) for i, j in enumerate(order)])
    expected = np.empty(6)
    expected[order] = adj
    assert [c.p_holm for c in comps] == pytest.approx(expected.tolist())
    assert all(c.family_size == 6 for c in comps)
    # Every pair goes one way: exact p = 2 / 2**7 = 0.0156 (7 subjects), 2 / 2**8 = 0.0078 (Control-Haptic, 8).
    # Holm: 0.0078 x 6 = 0.047 (*); the 0.0156s x 5 = 0.078 (ns): "significant" uncorrected, not after.
    assert [c.test.stars for c in comps] == ["*", "**", "*", "*", "*", "*"]
    assert [c.stars_holm for c in comps] == ["ns", "*", "ns", "ns", "ns", "ns"]
    assert comps[1].p_holm == pytest.approx(6 * 2 / 2**8) and comps[0].p_holm == pytest.approx(5 * 2 / 2**7)
    assert res.omnibus["d_mean"].n == 7 and res.omnibus["d_mean"].p_value < 0.001
    d = res.to_dict()
    assert d["modalities"] == list(MODALITIES) and len(d["comparisons"]) == 6 * 6
    assert d["subjects"][0]["haptic"]["session_id"] and d["labels"]["ar_haptic"] == "AR+Haptic"

    out = tmp_path / "rep"
    write_report(four, out, progress=False)
    md = (out / "report.md").read_text()
    assert "## All modalities: pairwise comparisons" in md and "Holm" in md and "Friedman" in md
    assert "| AR+Haptic |" in md and (out / "modalities.png").stat().st_size > 20_000
    rows = list(csv.DictReader(open(out / "comparisons.csv")))
    assert len(rows) == 36 and {r["modality_b"] for r in rows} == {"ar", "haptic", "ar_haptic"}
    subj = list(csv.DictReader(open(out / "subjects.csv")))
    assert {r["modality"] for r in subj} == set(MODALITIES)


def test_paper_study_report_has_no_extra_section(sqlite_store):
    for k in range(3):
        add_session(sqlite_store, f"S{k}", "control", contact_samples=40 + k)
        add_session(sqlite_store, f"S{k}", "ar", contact_samples=10 + k)
    res = analyse_study(sqlite_store)
    assert not res.beyond_paper and "All modalities" not in report_markdown(res)
    assert [(c.a, c.b) for c in res.comparisons["d_min"]] == [("control", "ar")]
    assert res.comparisons["d_mean"][0].p_holm == pytest.approx(res.tests["d_mean"].p_value)  # one test: unchanged


def test_pairwise_only_between_modalities_run(sqlite_store):
    for k in range(6):
        add_session(sqlite_store, f"S{k}", "ar", contact_samples=30 + k)
        add_session(sqlite_store, f"S{k}", "ar_haptic", contact_samples=5 + k)
    res = analyse_study(sqlite_store)
    assert res.modalities_run == ["ar", "ar_haptic"] and res.beyond_paper
    (c,) = res.comparisons["d_mean"]
    assert (c.a, c.b, c.test.n, c.family_size) == ("ar", "ar_haptic", 6, 1)
    assert c.p_holm == pytest.approx(c.test.p_value) and "d_mean" not in res.omnibus
    assert res.tests["d_mean"].n == 0  # Table V (Control vs AR) has nobody: it says so, the comparison does not hide it


def test_pairwise_holm_function_skips_untestable_pairs():
    values = {"S1": {"control": 1.0, "ar": 2.0}, "S2": {"control": 1.5, "ar": 2.5}, "S3": {"haptic": 3.0}}
    comps = pairwise_holm("x", values, ["control", "ar", "haptic"])
    by = {(c.a, c.b): c for c in comps}
    assert by[("control", "haptic")].test.n == 0 and np.isnan(by[("control", "haptic")].p_holm)
    assert by[("control", "ar")].family_size == 1


# ------------------------------------------------------------------------------------------- demo


def test_haptic_subject_is_pushed_away_without_reaction_time():
    from server.study.demo import InternalTask, NominalPath, SubjectModel, draw_profile

    task = InternalTask(6.0)
    dist = lambda t, r: task.vessel.distances(t, r, 0.004)  # noqa: E731
    path = NominalPath(task, dist)
    prof = draw_profile("V01", np.random.default_rng(1))
    runs = {m: SubjectModel(prof, path, dist, m, np.random.default_rng(2)).run() for m in MODALITIES}
    near = {m: np.percentile(np.concatenate([r["d1"], r["d2"]]), 1) for m, r in runs.items()}
    assert near["haptic"] > near["control"] and near["ar_haptic"] > near["ar"]
    assert all((r["d1"] >= 0).all() for r in runs.values())


def test_demo_four_modalities_end_to_end(cfg, tmp_path):
    from server.study.demo import run_demo
    from server.study.store import StudyStore

    fast = cfg.updated({"sim": {"seconds_per_node": 2.0}})
    report = run_demo(fast, 2, tmp_path, seed=3, progress=False, modalities=MODALITIES).read_text()
    assert "## All modalities: pairwise comparisons" in report and "| AR+Haptic |" in report
    with StudyStore(f"sqlite:///{tmp_path / 'demo_study.db'}") as store:
        assert sorted((s.subject_id, s.modality) for s in store.list_sessions()) == [
            (f"V0{k}", m) for k in (1, 2) for m in sorted(MODALITIES)]
        assert len(store.latest_sus()) == 8
    with pytest.raises(ValueError, match="one of"):
        run_demo(fast, 1, tmp_path / "x", modalities=("control", "vr"), progress=False)


def test_demo_cli_modalities_option():
    import argparse

    from server.cli.study import _modalities

    assert _modalities("control, ar,haptic,ar_haptic") == MODALITIES
    for bad in ("control,vr", "ar,ar", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            _modalities(bad)
