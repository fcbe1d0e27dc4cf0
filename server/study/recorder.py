"""``StudyRecorder``: the console's session sink. Writes samples off the perception thread, in batches.

How a frame reaches the disk:

1. The perception thread calls ``record_frame(session_id, result)``. It copies the dozen numbers the study
   keeps (time, both distances, both tips, fitness, status) into a row, gives it the session's next sample
   number and a *ticket* (a global, increasing sequence number), appends it to an in-memory queue and
   returns at once (no I/O, never raises on a bad frame).
2. A background writer thread takes everything queued (waiting at most ``flush_interval_s`` = 50 ms after
   the oldest queued item, so a batch is committed every <= 100 ms), inserts it in ONE transaction and
   commits. Only after ``commit()`` returns does it advance ``last_committed_seq`` to the batch's last ticket.
3. A commit is durable: SQLite runs in WAL mode with ``synchronous=FULL`` (PostgreSQL's default
   ``synchronous_commit=on`` is the same), so a committed row survives SIGKILL of the process and power loss.

"Acknowledged", precisely: a sample (or event) is acknowledged once the transaction that holds it has
committed, i.e. once ``last_committed_seq >= its ticket`` (and it is not among ``failed`` tickets). Anything
that reports rows as saved - the HTTP ingestion route, ``flush()``, ``stop_session()`` - reports only
acknowledged ones; rows still queued when the process dies were never acknowledged and may be lost.

Events: ``start``/``stop`` are written synchronously by ``start_session``/``stop_session``; other events go
through the same queue as the samples (so they keep their order). From each frame's status flags the
recorder also logs ``tracking_lost`` (when ``TRACKING_LOST`` appears) and ``reregistration`` (when
``GLOBAL_REGISTRATION`` appears) on their rising edge. Every event carries both clocks: ``t_s`` on the
session's sample clock (the frame's stamp, or the newest sample's) and ``wall_s``.

The timeline: sample times never go backwards within a *segment*. A ``source`` event (the console switched
its source, or a remote client says so) starts the next segment, and so does a console frame whose stamp is
older than the previous one (logged as ``clock_step``); remote samples whose ``t_s`` decreases within a
segment are refused (``SampleOrderError``, HTTP 409). Readers compute the metrics per segment.

Failures (the study log never silently stops): every field is range-checked before a row is queued
(``store.sample_row``). If the database still refuses a batch, the writer tells the two kinds apart:
- *transient* (connection lost, database locked: ``OperationalError``, ``InterfaceError``, pool timeout): the
  batch stays and is retried with a back-off (0.05 .. 2 s) until it commits;
- *deterministic* (anything else: an out-of-range value, a constraint): retrying cannot help, so the batch is
  split in halves until the refused rows are alone; every other row is committed, each refused row is kept in
  the ``quarantine`` table with its error and its ticket is reported as failed (never acknowledged).
``health()`` (shown in ``/api/state`` as ``session.sink_errors`` / ``sink_health`` and on the console) counts
quarantined rows, refused frames, dropped rows and failed write attempts, with the last error.

Restart: a recorder that owns sessions (``close_orphans=True``, the console and ``study serve``) closes, when
it starts, the sessions a dead process of this host left open, as ``interrupted`` at their last sample.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from sqlalchemy.exc import DisconnectionError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

from server.study.modalities import Modality
from server.study.store import (
    StudyStore,
    StudyStoreError,
    event_row,
    sample_row,
    this_process,
    validate_modality,
    validate_subject_id,
)

TRANSIENT_ERRORS = (OperationalError, InterfaceError, DisconnectionError, PoolTimeoutError)
"""Database errors worth retrying (the database is unreachable or busy); every other one is the rows' fault."""

log = logging.getLogger("safear.study")

try:  # only the flag values are needed; keep the recorder importable without the pipeline
    from pipeline.types import Status

    _TRACKING_LOST = int(Status.TRACKING_LOST)
    _GLOBAL_REGISTRATION = int(Status.GLOBAL_REGISTRATION)
except Exception:  # pragma: no cover
    _TRACKING_LOST, _GLOBAL_REGISTRATION = 1 << 8, 1 << 9


try:  # the console's "this session action does not fit" error: its routes answer it with a 4xx, not a 503
    from server.sessions import SessionError as _ConsoleSessionError
except Exception:  # pragma: no cover
    _ConsoleSessionError = RuntimeError


class SessionRejected(StudyStoreError, _ConsoleSessionError):
    """``start_session`` refused its input (e.g. a subject ID that is not pseudonymous); the message says why.

    Both a ``StudyStoreError`` and the console's ``SessionError``, so the console's session start answers 409
    with this message instead of reporting a failed sink (503)."""


class SampleOrderError(StudyStoreError):
    """Remote samples whose ``t_s`` decreases within a timeline segment (HTTP 409); nothing was queued."""


@dataclass(frozen=True)
class Tickets:
    """The tickets ``first..last`` (inclusive) of rows handed to the recorder in one call; empty if last < first."""

    first: int
    last: int

    @property
    def empty(self) -> bool:
        return self.last < self.first


@dataclass
class _SessionState:
    next_idx: int
    open: bool = True
    prev_status: int = 0
    committed: int = 0
    """Samples of this session committed by this recorder."""
    segment: int = 0
    """Timeline segment of the next sample."""
    last_t: float | None = None
    """Sample time of the newest sample queued (highest idx), s; None before the first one."""
    last_idx: int = -1
    segment_started: bool = False
    """A new segment was opened and has no sample yet (its first sample may be earlier than ``last_t``)."""


class StudyRecorder:
    """Implements the console's ``SessionSink`` on a ``StudyStore``.

    Args:
        store: where to write.
        cfg: ``StudyConfig`` (kept for the config snapshot and the metrics' thresholds; may be None).
        flush_interval_s: longest time an item waits in the queue before its batch is written (<= 0.1).
        max_batch: most rows in one transaction.
        max_pending: queued rows beyond this are dropped (counted in ``dropped``) rather than blocking.
        close_orphans: close the sessions a dead process of this host left open (``StudyStore.close_orphans``)
            before recording; the processes that own sessions pass True (the console, ``study serve``).
    """

    def __init__(
        self,
        store: StudyStore,
        cfg: Any = None,
        *,
        flush_interval_s: float = 0.05,
        max_batch: int = 5000,
        max_pending: int = 1_000_000,
        close_orphans: bool = False,
    ) -> None:
        if not 0 < flush_interval_s <= 0.1:
            raise ValueError(f"flush_interval_s must be in (0, 0.1] s, got {flush_interval_s}")
        self.store = store
        self.cfg = cfg
        self.flush_interval_s = flush_interval_s
        self.max_batch = max_batch
        self.max_pending = max_pending
        self._cond = threading.Condition()
        self._queue: deque[tuple[int, str, dict[str, Any], float]] = deque()
        self._next_ticket = 1
        self._committed = 0
        self._flush_target = 0
        self._acked_samples = 0
        self._failed: list[Tickets] = []
        self._sessions: dict[int, _SessionState] = {}
        self._closing = False
        self.dropped = 0
        """Rows never written: queue overflow or rows the database rejected (see ``failed``)."""
        self.rejected_frames = 0
        """Frames that could not be turned into a row (e.g. a non-finite time stamp)."""
        self.ignored_frames = 0
        """Frames recorded for a session that was already stopped."""
        self.write_errors = 0
        """Failed write attempts (transient ones are retried, deterministic ones isolate the refused rows)."""
        self.quarantined = 0
        """Rows the database refused deterministically, kept in the ``quarantine`` table, never acknowledged."""
        self.retrying = False
        """True while the writer waits for the database to come back."""
        self.last_error: str | None = None
        self.interrupted_sessions: list[int] = []
        """Orphaned sessions this recorder closed at start (``close_orphans``)."""
        if close_orphans:
            self.interrupted_sessions = store.close_orphans()
            for sid in self.interrupted_sessions:
                log.warning("study session %d was left open by a process that died: closed as interrupted", sid)
        self._writer = threading.Thread(target=self._run, name="study-writer", daemon=True)
        self._writer.start()

    def health(self) -> dict[str, Any]:
        """What went wrong so far (``SessionManager.status`` shows it in ``/api/state``): ``errors`` is the sum
        of dropped rows (queue overflow and quarantined rows), refused frames and failed write attempts."""
        with self._cond:
            pending = len(self._queue)
        return {
            "errors": self.rejected_frames + self.dropped + self.write_errors,
            "quarantined": self.quarantined,
            "rejected_frames": self.rejected_frames,
            "dropped": self.dropped,
            "write_errors": self.write_errors,
            "retrying": self.retrying,
            "pending": pending,
            "last_error": self.last_error,
        }

    # -------------------------------------------------------------------------- SessionSink

    def start_session(
        self,
        subject_id: str,
        modality: Modality,
        round: int,
        source: str,
        config_snapshot: dict[str, Any],
        *,
        owner: str | None = None,
        started_at_s: float | None = None,
    ) -> int:
        """Create the session and commit it before returning (so the returned ID is acknowledged).

        Args:
            owner: ``"remote"`` for a session a remote client records (it survives a restart of this
                process); default this process (closed as ``interrupted`` if the process dies).
            started_at_s: wall clock of the start (default now; the demo passes its virtual clock).
        Raises:
            SessionRejected: a malformed subject ID, modality or round.
        """
        from server.study.store import check_int

        try:
            validate_subject_id(subject_id)
            validate_modality(modality)
            check_int("round", round)
        except StudyStoreError as exc:
            raise SessionRejected(str(exc)) from None
        session_id = self.store.create_session(
            subject_id, modality, round, source=source, config_snapshot=config_snapshot,
            owner=owner or this_process(), started_at_s=started_at_s,
        )
        with self._cond:
            self._sessions[session_id] = _SessionState(next_idx=0)
        log.info("study session %d started: subject %s, %s, round %d", session_id, subject_id, modality, round)
        return session_id

    def record_frame(self, session_id: int, result: Any) -> int:
        """Queue one ``FrameResult`` as a sample; returns its ticket (-1 when the frame was not queued).

        Never blocks on I/O and never raises for a bad frame (it is counted in ``rejected_frames``).
        Raises ``StudyStoreError`` only for a session ID that does not exist at all.
        """
        state = self._state(session_id)
        try:
            psm1, psm2 = result.psm1, result.psm2
            status = int(result.status)
            fitness = getattr(result.registration, "fitness", None)
            with self._cond:
                if not state.open:
                    self.ignored_frames += 1
                    return -1
                stamp = float(result.stamp_s)
                wall = result.processed_wall_s
                events = []
                if state.last_t is not None and stamp < state.last_t and not state.segment_started:
                    # The source's clock went back (a looping recording, a restarted source): keep the frame,
                    # start a new segment so that no reader ever sees a backwards step inside one.
                    state.segment += 1
                    events.append(event_row(session_id, "clock_step", {
                        "idx": state.next_idx, "from_t_s": state.last_t, "to_t_s": stamp, "segment": state.segment,
                    }, t_s=stamp, wall_s=wall))
                row = sample_row(
                    session_id,
                    state.next_idx,
                    stamp,
                    psm1_distance_m=psm1.distance_m,
                    psm2_distance_m=psm2.distance_m,
                    psm1_tip=None if psm1.tip_ecm is None else tuple(float(v) for v in psm1.tip_ecm),
                    psm2_tip=None if psm2.tip_ecm is None else tuple(float(v) for v in psm2.tip_ecm),
                    fitness=fitness,
                    status=status,
                    frame_seq=result.seq,
                    wall_s=wall,
                    segment=state.segment,
                    **contact_fields(result),
                    **force_fields(result),
                )
                state.last_idx, state.last_t, state.segment_started = state.next_idx, stamp, False
                state.next_idx += 1
                rising = status & ~state.prev_status
                state.prev_status = status
                detail = {"frame_seq": int(result.seq), "idx": row["idx"]}
                if rising & _TRACKING_LOST:
                    events.append(event_row(session_id, "tracking_lost", detail, t_s=stamp, wall_s=wall))
                if rising & _GLOBAL_REGISTRATION:
                    events.append(event_row(session_id, "reregistration", detail, t_s=stamp, wall_s=wall))
                ticket = self._enqueue_locked("sample", row)
                for ev in events:
                    self._enqueue_locked("event", ev)
                return ticket
        except Exception as exc:  # a malformed frame must not take the perception loop down
            self.rejected_frames += 1
            self.last_error = f"frame of session {session_id} not recorded: {type(exc).__name__}: {exc}"[:1000]
            log.warning("study: frame of session %s not recorded: %s", session_id, exc)
            return -1

    def record_samples(self, session_id: int, samples: Iterable[Mapping[str, Any]]) -> Tickets:
        """Queue samples given as ``sample_row`` keyword dicts, each with its own ``idx`` (remote clients).

        Each mapping needs ``idx`` and ``t_s`` and may have the other ``sample_row`` keywords. A sample whose
        ``idx`` is already stored is skipped when written, so re-sending unacknowledged samples is safe.

        Order: taken in ``idx`` order, every sample newer than the newest one queued (higher ``idx``) must
        have ``t_s`` >= its predecessor's within the current segment (a ``source`` event starts a new one).
        Samples at or below the newest ``idx`` are re-sends (skipped if stored) and are not order-checked.

        Raises:
            SampleOrderError: ``t_s`` decreases within the segment (nothing is queued then).
            StudyStoreError: unknown or stopped session, or a malformed sample (nothing is queued then).
        """
        state = self._state(session_id)
        parsed = []
        for s in samples:
            s = dict(s)
            s.pop("segment", None)  # the recorder assigns segments
            try:
                idx, t_s = s.pop("idx"), s.pop("t_s")
            except KeyError as exc:
                raise StudyStoreError(f"sample needs {exc.args[0]!r}") from None
            parsed.append((idx, t_s, s))
        with self._cond:
            if not state.open:
                raise StudyStoreError(f"session {session_id} is stopped")
            rows = []
            last_idx, last_t, fresh = state.last_idx, state.last_t, state.segment_started
            for idx, t_s, s in sorted(parsed, key=lambda p: (p[0] if isinstance(p[0], int) else -1)):
                row = sample_row(session_id, idx, t_s, segment=state.segment, **s)
                if row["idx"] > last_idx:
                    if last_t is not None and row["t_s"] < last_t and not fresh:
                        raise SampleOrderError(
                            f"sample {row['idx']}: t_s {row['t_s']:g} s is before sample {last_idx}'s {last_t:g} s; "
                            "sample times must not decrease within a session (log a 'source' event first to "
                            "start a new timeline segment)"
                        )
                    last_idx, last_t, fresh = row["idx"], row["t_s"], False
                rows.append(row)
            first = self._next_ticket
            for row in rows:
                self._enqueue_locked("sample", row)
                state.next_idx = max(state.next_idx, row["idx"] + 1)
            state.last_idx, state.last_t, state.segment_started = last_idx, last_t, fresh
            return Tickets(first, self._next_ticket - 1)

    def log_event(self, session_id: int, kind: str, detail: Any = None) -> int:
        """Queue an event (``pause``, ``resume``, ``reregister``, ``note``, ...: ``EVENT_KINDS``); returns its ticket.

        Stamped with the newest sample's ``t_s`` and the wall clock. A ``source`` event (the source was
        switched) starts the next timeline segment. Raises ``StudyStoreError`` for a malformed kind or detail."""
        state = self._state(session_id)
        with self._cond:
            row = event_row(session_id, kind, detail, t_s=state.last_t)
            if kind == "source" and state.last_idx >= 0:
                state.segment += 1
                state.segment_started = True
                if isinstance(row["detail"], dict):
                    row["detail"] = dict(row["detail"], segment=state.segment, first_idx=state.next_idx)
            return self._enqueue_locked("event", row)

    def stop_session(self, session_id: int, *, timeout: float = 30.0, ended_at_s: float | None = None) -> None:
        """Stop accepting frames for the session, commit everything queued, then commit its end time.

        Rows the database refuses are quarantined (module doc), so this waits only for a database that is
        unreachable. ``ended_at_s``: wall clock of the end (default now).

        Raises:
            TimeoutError: the queued rows could not be committed within ``timeout`` s (database down).
        """
        state = self._state(session_id)
        with self._cond:
            state.open = False
        self.flush(timeout=timeout)
        with self._cond:
            if self._committed < self._next_ticket - 1:
                raise TimeoutError(f"study: could not commit session {session_id}'s samples within {timeout} s")
        self.store.end_session(session_id, ended_at_s=ended_at_s, t_s=state.last_t)
        log.info("study session %d stopped (%d samples committed here)", session_id, state.committed)

    # ----------------------------------------------------------------------------- acks

    @property
    def last_committed_seq(self) -> int:
        """The newest ticket whose transaction has committed (0 before the first commit)."""
        with self._cond:
            return self._committed

    @property
    def acknowledged_count(self) -> int:
        """Samples this recorder has committed (acknowledged) since it was created."""
        with self._cond:
            return self._acked_samples

    def committed_samples(self, session_id: int) -> int:
        with self._cond:
            state = self._sessions.get(int(session_id))
            return 0 if state is None else state.committed

    @property
    def pending(self) -> int:
        with self._cond:
            return len(self._queue)

    @property
    def failed(self) -> list[Tickets]:
        """Ticket ranges the database rejected (never acknowledged)."""
        with self._cond:
            return list(self._failed)

    def refused_tickets(self, tickets: Tickets) -> list[int]:
        """The tickets within ``tickets`` the database refused (quarantined)."""
        with self._cond:
            return sorted(
                t for f in self._failed if f.first <= tickets.last and tickets.first <= f.last
                for t in range(max(f.first, tickets.first), min(f.last, tickets.last) + 1)
            )

    def is_acknowledged(self, tickets: Tickets | int) -> bool:
        if isinstance(tickets, int):
            tickets = Tickets(tickets, tickets)
        if tickets.empty:
            return True
        with self._cond:
            return self._acked_locked(tickets)

    def _acked_locked(self, tickets: Tickets) -> bool:
        if self._committed < tickets.last:
            return False
        return not any(f.first <= tickets.last and tickets.first <= f.last for f in self._failed)

    def wait_committed(self, tickets: Tickets | int, timeout: float | None = None) -> bool:
        """Block until ``tickets`` are committed (True) or rejected / ``timeout`` s passed (False)."""
        if isinstance(tickets, int):
            tickets = Tickets(tickets, tickets)
        if tickets.empty:
            return True
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._flush_target = max(self._flush_target, tickets.last)
            self._cond.notify_all()
            while self._committed < tickets.last:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return self._acked_locked(tickets)

    def flush(self, timeout: float | None = None) -> bool:
        """Commit everything queued so far now; True once it is committed (False on timeout or rejection)."""
        with self._cond:
            target = self._next_ticket - 1
        return self.wait_committed(Tickets(1, target) if target else Tickets(1, 0), timeout)

    def close(self, timeout: float = 30.0) -> None:
        """Flush and stop the writer thread (idempotent)."""
        self.flush(timeout=timeout)
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._writer.join(timeout=timeout)

    def __enter__(self) -> "StudyRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------- internals

    def _state(self, session_id: int) -> _SessionState:
        session_id = int(session_id)
        with self._cond:
            state = self._sessions.get(session_id)
        if state is not None:
            return state
        # A session started by another process (or before a restart): continue after its last sample.
        info = self.store.get_session(session_id)  # raises StudyStoreError if unknown
        last = self.store.last_sample(session_id)
        state = _SessionState(next_idx=0, open=info.open)
        if last is not None:
            state.last_idx, state.last_t, state.segment = last["idx"], last["t_s"], last["segment"]
            state.next_idx = last["idx"] + 1
            # A source switch committed after the last sample (the process died in between) still opens
            # the next segment.
            switch = self.store.last_event(session_id, "source")
            detail = switch.get("detail") if switch else None
            if isinstance(detail, dict) and isinstance(detail.get("segment"), int) and detail["segment"] > state.segment:
                state.segment, state.segment_started = detail["segment"], True
        with self._cond:
            return self._sessions.setdefault(session_id, state)

    def _enqueue_locked(self, kind: str, row: dict[str, Any]) -> int:
        if self._closing:
            raise RuntimeError("study recorder is closed")
        if len(self._queue) >= self.max_pending:
            self.dropped += 1
            return -1
        ticket = self._next_ticket
        self._next_ticket += 1
        self._queue.append((ticket, kind, row, time.monotonic()))
        self._cond.notify_all()
        return ticket

    def _take_batch(self) -> list[tuple[int, str, dict[str, Any], float]] | None:
        with self._cond:
            while not self._queue:
                if self._closing:
                    return None
                self._cond.wait(0.5)
            deadline = self._queue[0][3] + self.flush_interval_s
            while not (
                self._closing or len(self._queue) >= self.max_batch or self._flush_target >= self._queue[0][0]
            ):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            n = min(len(self._queue), self.max_batch)
            return [self._queue.popleft() for _ in range(n)]

    def _run(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            refused = self._write(batch)
            with self._cond:
                for ticket, kind, row, _ in batch:
                    if ticket in refused:
                        self._failed.append(Tickets(ticket, ticket))
                    elif kind == "sample":
                        self._acked_samples += 1
                        state = self._sessions.get(row["session_id"])
                        if state is not None:
                            state.committed += 1
                self._committed = batch[-1][0]
                self._cond.notify_all()

    def _write(self, batch: list[tuple[int, str, dict[str, Any], float]]) -> set[int]:
        """Commit ``batch``; returns the tickets of the rows the database refused (now quarantined).

        A transient failure retries the same rows (back-off up to 2 s); a deterministic one splits the rows
        in halves until each refused row is alone, commits every other row and quarantines the refused ones."""
        refused: set[int] = set()
        work = [batch]
        backoff = 0.05
        while work:
            chunk = work.pop()
            samples = [row for _, kind, row, _ in chunk if kind == "sample"]
            events = [row for _, kind, row, _ in chunk if kind == "event"]
            try:
                self.store.add_samples(samples, events)
                self.retrying = False
                backoff = 0.05
                continue
            except TRANSIENT_ERRORS as exc:  # connection lost, database locked, ...: keep the rows and retry
                self.write_errors += 1
                self.retrying = True
                self.last_error = f"write failed, retrying: {type(exc).__name__}: {exc}"[:1000]
                log.warning("study: write failed (%s); retrying in %.2f s", exc, backoff)
                work.append(chunk)
                time.sleep(backoff)
                backoff = min(2.0 * backoff, 2.0)
                continue
            except Exception as exc:  # the rows' fault: never retried as they are
                self.write_errors += 1
                error = f"{type(exc).__name__}: {exc}"[:2000]
            if len(chunk) > 1:
                half = len(chunk) // 2
                work += [chunk[half:], chunk[:half]]  # the first half is written first
                continue
            ticket, kind, row, _ = chunk[0]
            refused.add(ticket)
            self.quarantined += 1
            self.dropped += 1
            self.last_error = f"{kind} of session {row.get('session_id')} quarantined: {error}"[:1000]
            log.error("study: the database refused a %s row (quarantined): %s", kind, error)
            self._quarantine(kind, row, error)
        return refused

    def _quarantine(self, kind: str, row: dict[str, Any], error: str) -> None:
        backoff = 0.05
        for _ in range(20):  # the quarantine insert itself can only fail transiently
            try:
                self.store.quarantine(kind, row, error)
                return
            except Exception as exc:
                log.warning("study: could not quarantine a row (%s); retrying", exc)
                time.sleep(backoff)
                backoff = min(2.0 * backoff, 2.0)
        log.error("study: gave up quarantining a %s row: %r (%s)", kind, row, error)


def contact_fields(result: Any) -> dict[str, Any]:
    """``sample_row`` keywords of a frame's contact states (``FrameResult.contact_psm1/2``): TTC in s (None when
    not closing) and the level; None for both when the pipeline computed no contact state."""
    out: dict[str, Any] = {}
    for arm in ("psm1", "psm2"):
        c = getattr(result, f"contact_{arm}", None)
        out[f"{arm}_ttc_s"] = None if c is None else c.ttc_s
        out[f"{arm}_contact_level"] = None if c is None else c.level
    return out


def force_fields(result: Any) -> dict[str, Any]:
    """``sample_row`` keywords of a frame's commanded wrenches (``FrameResult.fixture``, server/haptics.py): the
    (3,) force in N (None when unknown) and the state per master; None for both when no force output was
    consulted (never invented)."""
    fixture = getattr(result, "fixture", None)
    out: dict[str, Any] = {}
    for k, arm in enumerate(("psm1", "psm2")):
        f = None if fixture is None else fixture[k]
        vec = None if f is None or f.force_mtm is None else tuple(float(v) for v in f.force_mtm)
        out[f"{arm}_force"] = vec
        out[f"{arm}_force_state"] = None if f is None else f.state
    return out
