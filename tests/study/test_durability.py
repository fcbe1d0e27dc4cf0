"""SIGKILL a logging server again and again while it ingests samples: no acknowledged row may be lost.

The server (``python -m server.study.logserver``: the study router + StudyRecorder on uvicorn, 127.0.0.1, a
free port) answers a sample batch only after its transaction has committed. The client sends batches of 30
samples (one second at 30 Hz) as fast as it can; a timer SIGKILLs the server at a random moment (often in the
middle of a request or a commit); the client restarts it and re-sends from the first unacknowledged sample
(re-sending is idempotent). After the last kill, every acknowledged sample must be in the database, unchanged.

CI runs ``KILLS`` = 5 kills per backend; the acceptance run (the issue's "20 SIGKILLs") is

    SAFEAR_DURABILITY_KILLS=20 .venv/bin/pytest -s tests/study/test_durability.py

(``source scripts/ci_postgres.sh`` first for the PostgreSQL variant); it prints one summary line per backend.
"""

from __future__ import annotations

import os
import random
import selectors
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
KILLS = int(os.environ.get("SAFEAR_DURABILITY_KILLS", "5"))
"""SIGKILLs per run: 5 in CI (about 20 s per backend under load), 20 for the acceptance figure."""
BATCH = 30


def _distance(idx: int) -> float:
    return 0.001 * (idx % 97) + 0.0005


def _start(url: str, log: Path) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.study.logserver", "--database-url", url, "--port", "0"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=open(log, "ab"),
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + 60
    line = b""
    while time.monotonic() < deadline and not line.endswith(b"\n"):
        if proc.poll() is not None:
            raise RuntimeError(f"logging server exited with {proc.returncode}: {log.read_text()[-2000:]}")
        if sel.select(timeout=0.5):
            line += proc.stdout.read1(256)
    sel.close()
    if not line.startswith(b"LISTENING "):
        proc.kill()
        raise RuntimeError(f"logging server did not start: {line!r} {log.read_text()[-2000:]}")
    return proc, int(line.split()[1])


@pytest.mark.slow  # one server start per kill: 20 kills take 30-40 s on an idle 2-core machine, 80 s under load
def test_sigkill_loses_no_acknowledged_sample(store_url, tmp_path):
    from server.study.store import StudyStore

    if KILLS < 1:
        pytest.fail(f"SAFEAR_DURABILITY_KILLS must be a positive integer, got {KILLS}")

    rng = random.Random(20240601)
    log = tmp_path / "server.log"
    acked: set[int] = set()
    next_idx = 0
    sid = None
    kills = 0
    requests_cut = 0
    t0 = time.monotonic()
    for _ in range(KILLS):
        proc, port = _start(store_url, log)
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0) as client:
                if sid is None:
                    r = client.post("/api/study/sessions", json={"subject_id": "K01", "modality": "ar", "source": "durability"})
                    r.raise_for_status()
                    sid = r.json()["id"]
                timer = threading.Timer(rng.uniform(0.05, 0.7), os.kill, (proc.pid, signal.SIGKILL))
                timer.start()
                while True:
                    batch = [
                        {"idx": i, "t_s": i / 30.0, "psm1_distance_m": _distance(i), "psm2_distance_m": None,
                         "psm1_tip": [i * 1e-4, 0.0, 0.1], "status": i % 3}
                        for i in range(next_idx, next_idx + BATCH)
                    ]  # fmt: skip
                    try:
                        r = client.post(f"/api/study/sessions/{sid}/samples", json={"samples": batch})
                    except httpx.TransportError:
                        requests_cut += 1
                        break
                    assert r.status_code == 200, r.text
                    assert r.json()["acknowledged"] == BATCH
                    acked.update(range(next_idx, next_idx + BATCH))
                    next_idx += BATCH
                timer.join()
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
        kills += 1
    elapsed = time.monotonic() - t0

    with StudyStore(store_url) as store:
        arr = store.session_arrays(sid)
    present = dict(zip(arr.idx.tolist(), arr.psm1_distance_m.tolist()))
    missing = sorted(acked - present.keys())
    changed = [i for i in acked if i in present and abs(present[i] - _distance(i)) > 1e-12]
    summary = (
        f"{kills} SIGKILLs in {elapsed:.1f} s: {len(acked)} samples acknowledged, {len(present)} stored, "
        f"{len(missing)} acknowledged-but-missing, {len(changed)} changed, {requests_cut} requests cut by a kill"
    )
    print(f"\n[{'sqlite' if store_url.startswith('sqlite') else 'postgres'}] {summary}")
    assert kills == KILLS
    assert len(acked) > 0
    assert not missing, summary
    assert not changed, summary
    # Stored rows are exactly the acknowledged ones plus, possibly, batches committed just before a kill.
    assert set(present) >= acked and len(present) - len(acked) <= BATCH * requests_cut


POISON_M = 0.00123
"""psm2_distance_m the database's trigger refuses: a row that passes every API check and still fails to insert."""


def _poison_trigger(url: str) -> None:
    from sqlalchemy import create_engine

    from server.study.store import StudyStore

    StudyStore(url).close()  # the schema first
    engine = create_engine(url)
    with engine.begin() as conn:
        if engine.dialect.name == "sqlite":
            conn.exec_driver_sql(
                f"CREATE TRIGGER poison BEFORE INSERT ON samples WHEN NEW.psm2_distance_m = {POISON_M} "
                "BEGIN SELECT RAISE(ABORT, 'poisoned row'); END"
            )
        else:
            conn.exec_driver_sql(
                "CREATE OR REPLACE FUNCTION safear_poison() RETURNS trigger AS $$ BEGIN "
                f"IF NEW.psm2_distance_m = {POISON_M} THEN RAISE EXCEPTION 'poisoned row' USING ERRCODE = '23514'; "
                "END IF; RETURN NEW; END $$ LANGUAGE plpgsql"
            )
            conn.exec_driver_sql(
                "CREATE TRIGGER poison BEFORE INSERT ON samples FOR EACH ROW EXECUTE FUNCTION safear_poison()"
            )
    engine.dispose()


def _post_until_killed(proc: subprocess.Popen, rng: random.Random, post_one) -> None:
    """SIGKILL ``proc`` at a random moment while ``post_one()`` posts batches (it returns False once cut)."""
    timer = threading.Timer(rng.uniform(0.1, 0.5), os.kill, (proc.pid, signal.SIGKILL))
    timer.start()
    while post_one():
        pass
    timer.join()


def _reap(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


@pytest.mark.slow  # three server starts (about 10 s on an idle 2-core machine)
def test_poison_source_switch_and_sigkill_in_one_session(store_url, tmp_path):
    """Issue 16: a poisoned row, a source switch and SIGKILLs in ONE session lose 0 acknowledged rows, and the
    report and every export still answer."""
    from server.study.store import StudyStore

    _poison_trigger(store_url)
    rng = random.Random(16)
    log = tmp_path / "server.log"
    acked: set[int] = set()
    refused: set[int] = set()
    state = {"next": 0, "t0": 100.0, "segment_start": 0}

    def batch(poison_at: int | None = None) -> list[dict]:
        n = state["next"]
        return [
            {"idx": i, "t_s": state["t0"] + (i - state["segment_start"]) / 30.0, "psm1_distance_m": _distance(i),
             "psm2_distance_m": POISON_M if i == poison_at else 0.02, "psm1_tip": [i * 1e-4, 0.0, 0.1]}
            for i in range(n, n + BATCH)
        ]  # fmt: skip

    def post(client, sid, samples) -> bool:
        try:
            r = client.post(f"/api/study/sessions/{sid}/samples", json={"samples": samples})
        except httpx.TransportError:
            return False
        assert r.status_code == 200, r.text
        body = r.json()
        acked.update(s["idx"] for s in samples if s["idx"] not in body["refused_idx"])
        refused.update(body["refused_idx"])
        assert body["acknowledged"] == len(samples) - len(body["refused_idx"])
        state["next"] += len(samples)
        return True

    # Life 1: samples, one poisoned row, a source switch (its clock restarts at 0), then a SIGKILL.
    proc, port = _start(store_url, log)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=15.0) as client:
            sid = client.post("/api/study/sessions", json={"subject_id": "K02", "modality": "ar"}).json()["id"]
            for k in range(3):
                assert post(client, sid, batch(poison_at=state["next"] + 7 if k == 1 else None))
            assert refused == {37}
            health = client.get("/api/study/health").json()
            assert health["quarantined_rows"] == 1 and health["recorder"]["errors"] >= 1
            r = client.post(f"/api/study/sessions/{sid}/events", json={"kind": "source", "detail": {"spec": "sim"}})
            assert r.status_code == 201
            state["t0"], state["segment_start"] = 0.0, state["next"]
            _post_until_killed(proc, rng, lambda: post(client, sid, batch()))
    finally:
        _reap(proc)
    # Life 2: re-send from the first unacknowledged sample (same segment, same clock), SIGKILL again.
    state["next"] = max(acked) + 1
    proc, port = _start(store_url, log)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=15.0) as client:
            _post_until_killed(proc, rng, lambda: post(client, sid, batch()))
    finally:
        _reap(proc)
    # Life 3: the session is still open (a remote client's), stops, and every reader answers.
    proc, port = _start(store_url, log)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60.0) as client:
            info = client.get(f"/api/study/sessions/{sid}").json()
            assert info["open"] is True
            assert client.post(f"/api/study/sessions/{sid}/stop").status_code == 200
            m = client.get(f"/api/study/sessions/{sid}/metrics").json()
            assert m["n_segments"] == 2 and m["n_clock_steps"] == 0
            for path in ("/api/study/report", "/api/study/report.md", f"/api/study/export/sessions/{sid}",
                         "/api/study/export/study"):
                assert client.get(path).status_code == 200, path
            assert len(client.get("/api/study/quarantine").json()) == 1
    finally:
        _reap(proc)

    with StudyStore(store_url) as store:
        arr = store.session_arrays(sid)
    present = set(arr.idx.tolist())
    missing = sorted(acked - present)
    print(f"\n[{'sqlite' if store_url.startswith('sqlite') else 'postgres'}] poison + switch + 2 SIGKILLs: "
          f"{len(acked)} acknowledged, {len(present)} stored, {len(missing)} acknowledged-but-missing, "
          f"{len(refused)} refused (quarantined)")
    assert not missing and 37 not in present and len(acked) > 3 * BATCH
    assert set(arr.segment[arr.idx >= 90].tolist()) == {1} and set(arr.segment[arr.idx < 90].tolist()) == {0}
