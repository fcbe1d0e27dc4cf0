"""Durable storage of the user study: SQLAlchemy models and ``StudyStore``.

One database holds the whole study. The default is an embedded SQLite file (``[study] database_url`` in
config.toml, e.g. ``sqlite:///safear_study.db``), opened in WAL mode with ``synchronous=FULL`` so that every
committed transaction is on disk before ``commit()`` returns: a process killed with SIGKILL (or a power cut)
loses nothing that was committed. A PostgreSQL URL (``postgresql+psycopg://user:pw@host/db``) works the same
way, for a study run across several sites.

The schema is versioned with Alembic (``server/study/migrations/``); ``StudyStore(url)`` upgrades the database
to the newest revision when it opens it, so a store written by an older SafeAR is migrated in place.

Tables (units: metres and seconds; times are POSIX seconds, sample times are the source clock):

- ``subjects``: pseudonymous IDs only (``server.study.subject_id``: the one rule), never names.
- ``sessions``: subject, modality (``control`` | ``ar`` | ``haptic`` | ``ar_haptic``: ``modalities.py``), round, start/end (wall clock), how it ended
  (``end_reason``: ``stopped`` | ``interrupted``), which process records it (``owner``), source, config
  snapshot (secrets redacted: ``pipeline.config.redact_secrets``).
- ``samples``: one row per frame; primary key ``(session_id, idx)`` where ``idx`` is the session's sample
  number (0, 1, ...). Re-sending a sample with the same ``idx`` is a no-op, so a client that retries after a
  lost acknowledgement never duplicates rows. NaN (unknown) is stored as NULL and read back as NaN.
  ``segment``: the timeline segment (0, 1, ...): a source switch during a session starts the next one.
- ``events``: start, stop, pause, resume, reregister, reregistration, tracking_lost, source, interrupted, ...
  (``EVENT_KINDS``); ``t_s`` on the session's sample clock (as ``samples.t_s``; NULL before the first
  sample), ``wall_s`` on the wall clock (as ``samples.wall_s`` and ``sessions.*_at_s``).
- ``sus_answers``: the 10 answers (1..5) of one questionnaire and its score; the newest per subject and
  modality is the one the report uses.
- ``quarantine``: rows the database refused (with the error): kept for inspection, never retried.

Clocks, by column name: ``t_s`` is always the source clock of the frames (a session's sample clock);
``wall_s`` and ``*_at_s`` are always POSIX wall-clock seconds.

This module does storage only; the metrics live in ``metrics.py`` and are computed from the arrays that
``StudyStore.session_arrays`` returns.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
from sqlalchemy import (
    JSON,
    Text,
    CheckConstraint,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    SmallInteger,
    String,
    create_engine,
    event,
    func,
    select,
    text,
)
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker
from sqlalchemy.pool import StaticPool

from server.study.subject_id import SUBJECT_ID_PATTERN, subject_id_problem  # noqa: F401 (re-exported)

from server.study.modalities import MODALITIES, Modality, check_sql, modality_problem  # noqa: E402,F401 (re-exported)

EVENT_KINDS: tuple[str, ...] = (
    "start", "stop", "pause", "resume", "reregister", "reregistration", "tracking_lost", "source",
    "source_ended", "note", "interrupted", "clock_step",
)
"""Known event kinds. ``reregister``: the operator asked for global registration; ``reregistration``: it ran
(the frame's ``GLOBAL_REGISTRATION`` flag); ``tracking_lost``: ICP lost the model. Other lower-case
identifiers (``EVENT_KIND_PATTERN``) are stored as given, so a new console event never fails to log.
``interrupted``: the recording process died; the session was closed at its last sample when the next one
started. ``clock_step``: a console frame's time stamp went backwards (stored; readers segment there)."""
EVENT_KIND_PATTERN = r"^[a-z][a-z0-9_]{0,31}$"
_EVENT_RE = re.compile(EVENT_KIND_PATTERN)
INT32_MAX = 2**31 - 1
"""Largest value of an ``Integer`` column on every backend (PostgreSQL's ``integer`` is 32-bit)."""
TIME_LIMIT_S = 1e11
"""|t| beyond this is not a time in seconds (nanoseconds passed as seconds, a garbage value)."""
LENGTH_LIMIT_M = 10.0
"""|distance| and |tip coordinate| beyond this are not in an endoscope's field (mm passed as m, garbage)."""
DETAIL_MAX_DEPTH = 8
DETAIL_MAX_BYTES = 16384
"""Bounds of an event's ``detail`` (nesting depth, JSON size): a deeper or larger one is refused at the door."""

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
HEAD_REVISION = "0005"
"""The newest migration (a test checks it against Alembic's head). A database already there opens without
importing Alembic, which keeps a restarting logging process quick."""


class StudyStoreError(ValueError):
    """Bad input to the store (unknown session, malformed subject ID, ...); the message says which."""


class StudyStoreMissing(StudyStoreError):
    """A reading command named a store that does not exist (nothing was created)."""


def validate_subject_id(subject_id: str) -> str:
    """Return ``subject_id`` if it follows ``server.study.subject_id``'s rule.

    Raises:
        StudyStoreError: anything else (names with spaces, e-mail addresses, empty strings, non-strings).
    """
    problem = subject_id_problem(subject_id)
    if problem is not None:
        raise StudyStoreError(problem)
    return subject_id


def check_int(name: str, value: Any, *, lo: int = 0, hi: int = INT32_MAX) -> int:
    """``value`` as an int in ``[lo, hi]`` (bools and non-integers refused); ``StudyStoreError`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise StudyStoreError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if not lo <= value <= hi:
        raise StudyStoreError(f"{name} must be in {lo}..{hi}, got {value}")
    return value


def check_float(name: str, value: Any, *, limit: float, lo: float | None = None, unknown_ok: bool = True) -> float | None:
    """``value`` as a float with ``|value| <= limit`` (and ``>= lo``); None/NaN/inf are unknown (None) when
    ``unknown_ok``, else refused. ``StudyStoreError`` with the field's name otherwise."""
    if value is None:
        if unknown_ok:
            return None
        raise StudyStoreError(f"{name} is required")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise StudyStoreError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        if unknown_ok:
            return None
        raise StudyStoreError(f"{name} must be finite, got {value!r}")
    if abs(v) > limit or (lo is not None and v < lo):
        raise StudyStoreError(f"{name} must be in {lo if lo is not None else -limit:g}..{limit:g}, got {v:g}")
    return v


def detail_problem(detail: Any, *, max_depth: int = DETAIL_MAX_DEPTH, max_bytes: int = DETAIL_MAX_BYTES) -> str | None:
    """None when an event ``detail`` is plain JSON within the bounds, else what is wrong. Iterative (a deeply
    nested value cannot make this raise ``RecursionError``)."""
    stack = [(detail, 1)]
    nodes = 0
    while stack:
        node, depth = stack.pop()
        nodes += 1
        if nodes > max_bytes:
            return f"event detail has more than {max_bytes} values"
        if isinstance(node, dict):
            children = list(node.values())
            if any(not isinstance(k, str) for k in node):
                return "event detail keys must be strings"
        elif isinstance(node, (list, tuple)):
            children = list(node)
        elif node is None or isinstance(node, (str, bool)):
            continue
        elif isinstance(node, (int, np.integer)):
            if abs(int(node)) > 2**53:
                return f"event detail integer {int(node)} is beyond 2**53 (not exact in JSON)"
            continue
        elif isinstance(node, (float, np.floating)):
            if not math.isfinite(float(node)):
                return "event detail numbers must be finite"
            continue
        else:
            return f"event detail must be JSON (got a {type(node).__name__})"
        if children and depth >= max_depth:
            return f"event detail is nested deeper than {max_depth} levels"
        stack.extend((c, depth + 1) for c in children)
    size = len(json.dumps(detail, allow_nan=False, default=str))
    if size > max_bytes:
        return f"event detail is {size} bytes of JSON; at most {max_bytes}"
    return None


def validate_modality(modality: str) -> str:
    problem = modality_problem(modality)
    if problem:
        raise StudyStoreError(problem)
    return modality


# --------------------------------------------------------------------------------------------- models

_NAMING = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=_NAMING)


class Subject(Base):
    __tablename__ = "subjects"
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    """Pseudonymous ID (``SUBJECT_ID_PATTERN``)."""
    created_at_s: Mapped[float] = mapped_column(Float, nullable=False)


class StudySession(Base):
    __tablename__ = "sessions"
    __table_args__ = (
        CheckConstraint(check_sql(), name="modality"),
        Index(None, "subject_id"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    subject_id: Mapped[str] = mapped_column(String(32), ForeignKey("subjects.id"), nullable=False)
    modality: Mapped[str] = mapped_column(String(16), nullable=False)
    round: Mapped[int] = mapped_column(Integer, nullable=False)
    started_at_s: Mapped[float] = mapped_column(Float, nullable=False)
    """Wall clock (POSIX s) when the session was started."""
    ended_at_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Wall clock when it was stopped; NULL while it is open. An interrupted session ends at its last sample."""
    end_reason: Mapped[str | None] = mapped_column(String(16), nullable=True)
    """``stopped`` (by the coordinator or client) or ``interrupted`` (the recording process died); NULL while open."""
    owner: Mapped[str | None] = mapped_column(String(120), nullable=True)
    """The process that records the session (``pid:<pid>@<host>``), or ``remote`` (a remote client does)."""
    source: Mapped[str] = mapped_column(String(200), nullable=False, default="")
    config_snapshot: Mapped[dict[str, Any]] = mapped_column(JSON, nullable=False, default=dict)


class Sample(Base):
    __tablename__ = "samples"
    session_id: Mapped[int] = mapped_column(Integer, ForeignKey("sessions.id"), primary_key=True)
    idx: Mapped[int] = mapped_column(Integer, primary_key=True)
    """Sample number within the session (0, 1, ...), assigned by the recorder or the remote client."""
    frame_seq: Mapped[int | None] = mapped_column(Integer, nullable=True)
    t_s: Mapped[float] = mapped_column(Float, nullable=False)
    """Capture time of the frame, s (source clock)."""
    wall_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm1_distance_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_distance_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm1_tip_x: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm1_tip_y: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm1_tip_z: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_tip_x: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_tip_y: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_tip_z: Mapped[float | None] = mapped_column(Float, nullable=True)
    fitness: Mapped[float | None] = mapped_column(Float, nullable=True)
    status: Mapped[int] = mapped_column(Integer, nullable=False, default=0)
    """``pipeline.types.Status`` bit flags."""
    segment: Mapped[int] = mapped_column(Integer, nullable=False, default=0, server_default="0")
    """Timeline segment (0, 1, ...): a source switch during the session starts the next one."""
    psm1_ttc_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_ttc_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Time to contact, s (pipeline/distance/contact.py), as computed for the frame (whether the subject saw it
    depends on the session's modality); NULL when not closing, no data, or not recorded."""
    psm1_contact_level: Mapped[str | None] = mapped_column(String(8), nullable=True)
    psm2_contact_level: Mapped[str | None] = mapped_column(String(8), nullable=True)
    """Warning state computed for the frame: "warning", "clear" or "no_data"; NULL when not recorded (rows
    from before migration 0003, remote clients that send none)."""
    psm1_force_x: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm1_force_y: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm1_force_z: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm1_force_n: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm1_force_state: Mapped[str | None] = mapped_column(String(12), nullable=True)
    psm2_force_x: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_force_y: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_force_z: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_force_n: Mapped[float | None] = mapped_column(Float, nullable=True)
    psm2_force_state: Mapped[str | None] = mapped_column(String(12), nullable=True)
    """The wrench commanded to the master driving that PSM for the frame (virtual fixture, docs/haptics.md):
    force in the master's reference frame, N, its magnitude, and the state ("active", or why it was zero:
    ``FORCE_STATES``). NULL when not recorded (rows from before migration 0005, remote clients that send
    none); the vector is NULL with state "disconnected" (nothing could be sent: what the MTM held is unknown)."""


class Event(Base):
    __tablename__ = "events"
    __table_args__ = (Index(None, "session_id"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[int] = mapped_column(Integer, ForeignKey("sessions.id"), nullable=False)
    t_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    """The session's sample clock (as ``samples.t_s``): the frame's time for frame events, else the newest
    sample's; NULL before the session's first sample."""
    wall_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    """Wall clock (POSIX s)."""
    kind: Mapped[str] = mapped_column(String(32), nullable=False)
    detail: Mapped[Any] = mapped_column(JSON, nullable=True)


class QuarantinedRow(Base):
    """A row the database refused (deterministically): kept with its error, never retried."""

    __tablename__ = "quarantine"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at_s: Mapped[float] = mapped_column(Float, nullable=False)
    """Wall clock when it was refused."""
    session_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)
    """``sample`` or ``event``."""
    row: Mapped[str] = mapped_column(Text, nullable=False)
    """The row as JSON text (values ``repr``'d where JSON cannot hold them)."""
    error: Mapped[str] = mapped_column(Text, nullable=False)


class SusAnswer(Base):
    __tablename__ = "sus_answers"
    __table_args__ = (
        CheckConstraint(check_sql(), name="modality"),
        Index(None, "subject_id"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    subject_id: Mapped[str] = mapped_column(String(32), ForeignKey("subjects.id"), nullable=False)
    modality: Mapped[str] = mapped_column(String(16), nullable=False)
    session_id: Mapped[int | None] = mapped_column(Integer, ForeignKey("sessions.id"), nullable=True)
    submitted_at_s: Mapped[float] = mapped_column(Float, nullable=False)
    q1: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q2: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q3: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q4: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q5: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q6: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q7: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q8: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q9: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    q10: Mapped[int] = mapped_column(SmallInteger, nullable=False)
    score: Mapped[float] = mapped_column(Float, nullable=False)


SAMPLE_COLUMNS: tuple[str, ...] = tuple(c.name for c in Sample.__table__.columns)
SUS_COLUMNS: tuple[str, ...] = tuple(f"q{k}" for k in range(1, 11))


# --------------------------------------------------------------------------------------- records


@dataclass(frozen=True)
class SessionInfo:
    id: int
    subject_id: str
    modality: str
    round: int
    started_at_s: float
    ended_at_s: float | None
    source: str
    config_snapshot: dict[str, Any]
    sample_count: int = 0
    t_span_s: float | None = None
    """Last minus first sample time (the task's duration on the source clock); None without samples."""
    end_reason: str | None = None
    owner: str | None = None

    @property
    def open(self) -> bool:
        return self.ended_at_s is None

    def to_dict(self, *, with_config: bool = False) -> dict[str, Any]:
        out = {
            "id": self.id,
            "subject_id": self.subject_id,
            "modality": self.modality,
            "round": self.round,
            "started_at_s": self.started_at_s,
            "ended_at_s": self.ended_at_s,
            "source": self.source,
            "sample_count": self.sample_count,
            "t_span_s": self.t_span_s,
            "open": self.open,
            "end_reason": self.end_reason,
        }
        if with_config:
            out["config_snapshot"] = self.config_snapshot
        return out


@dataclass(frozen=True)
class SusRecord:
    id: int
    subject_id: str
    modality: str
    session_id: int | None
    submitted_at_s: float
    answers: tuple[int, ...]
    score: float


@dataclass(frozen=True)
class SessionArrays:
    """One session's samples as arrays, in sample order. Units: s and m, ecm; NaN where unknown."""

    t_s: np.ndarray
    """(N,) float64 s, source clock."""
    psm1_distance_m: np.ndarray
    psm2_distance_m: np.ndarray
    """(N,) float64 m."""
    psm1_tip_ecm: np.ndarray
    psm2_tip_ecm: np.ndarray
    """(N, 3) float64 m."""
    fitness: np.ndarray
    status: np.ndarray
    """(N,) int64 ``Status`` flags."""
    idx: np.ndarray
    """(N,) int64 sample numbers."""
    segment: np.ndarray | None = None
    """(N,) int64 timeline segments (a source switch starts the next); None means all 0."""

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class ForceArrays:
    """One session's commanded forces, in sample order (``StudyStore.force_arrays``)."""

    t_s: np.ndarray
    """(N,) float64 s, source clock."""
    segment: np.ndarray
    """(N,) int64 timeline segments."""
    psm1_force_n: np.ndarray
    psm2_force_n: np.ndarray
    """(N,) float64 N, |force| on the master driving PSM1 / PSM2; NaN where unknown or not recorded."""
    psm1_state: np.ndarray
    psm2_state: np.ndarray
    """(N,) object: ``FORCE_STATES`` values, None where not recorded."""

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def sample_row(
    session_id: int,
    idx: int,
    t_s: float,
    *,
    psm1_distance_m: float | None = None,
    psm2_distance_m: float | None = None,
    psm1_tip: Sequence[float] | None = None,
    psm2_tip: Sequence[float] | None = None,
    fitness: float | None = None,
    status: int = 0,
    frame_seq: int | None = None,
    wall_s: float | None = None,
    segment: int = 0,
    psm1_ttc_s: float | None = None,
    psm2_ttc_s: float | None = None,
    psm1_contact_level: str | None = None,
    psm2_contact_level: str | None = None,
    psm1_force: Sequence[float | None] | None = None,
    psm2_force: Sequence[float | None] | None = None,
    psm1_force_state: str | None = None,
    psm2_force_state: str | None = None,
) -> dict[str, Any]:
    """A ``samples`` row as a dict (NaN/inf -> NULL). Tips are (3,) m in ecm, or None when unknown.

    Every field is range-checked here (the one place both the console's frames and remote samples pass):
    integers within the database's 32-bit columns, times finite with ``|t| <= TIME_LIMIT_S``, lengths within
    ``LENGTH_LIMIT_M``, fitness in 0..1. Raises ``StudyStoreError`` naming the field."""
    session_id = check_int("session_id", session_id)
    idx = check_int("idx", idx)
    where = f"sample {idx}"
    row: dict[str, Any] = {
        "session_id": session_id,
        "idx": idx,
        "frame_seq": None if frame_seq is None else check_int(f"{where}: frame_seq", frame_seq),
        "t_s": check_float(f"{where}: t_s", t_s, limit=TIME_LIMIT_S, unknown_ok=False),
        "wall_s": check_float(f"{where}: wall_s", wall_s, limit=TIME_LIMIT_S),
        "psm1_distance_m": check_float(f"{where}: psm1_distance_m", psm1_distance_m, limit=LENGTH_LIMIT_M),
        "psm2_distance_m": check_float(f"{where}: psm2_distance_m", psm2_distance_m, limit=LENGTH_LIMIT_M),
        "fitness": check_float(f"{where}: fitness", fitness, limit=1.0, lo=0.0),
        "status": check_int(f"{where}: status", status),
        "segment": check_int(f"{where}: segment", segment),
        "psm1_ttc_s": check_float(f"{where}: psm1_ttc_s", psm1_ttc_s, limit=TIME_LIMIT_S, lo=0.0),
        "psm2_ttc_s": check_float(f"{where}: psm2_ttc_s", psm2_ttc_s, limit=TIME_LIMIT_S, lo=0.0),
        "psm1_contact_level": check_contact_level(f"{where}: psm1_contact_level", psm1_contact_level),
        "psm2_contact_level": check_contact_level(f"{where}: psm2_contact_level", psm2_contact_level),
    }
    for name, tip in (("psm1", psm1_tip), ("psm2", psm2_tip)):
        values = (None, None, None) if tip is None else tuple(tip)
        if len(values) != 3:
            raise StudyStoreError(f"{where}: {name} tip must have 3 coordinates, got {len(values)}")
        values = tuple(check_float(f"{where}: {name}_tip", v, limit=LENGTH_LIMIT_M) for v in values)
        row[f"{name}_tip_x"], row[f"{name}_tip_y"], row[f"{name}_tip_z"] = values
    for name, force, state in (("psm1", psm1_force, psm1_force_state), ("psm2", psm2_force, psm2_force_state)):
        row.update(force_columns(f"{where}: {name}", name, force, state))
    return row


def force_columns(where: str, arm: str, force: Sequence[float | None] | None, state: str | None) -> dict[str, Any]:
    """The five ``samples`` force columns of one master: (3,) N in its frame (None unknown) and the state.

    The magnitude is computed here (one definition). Checked: components within ``FORCE_LIMIT_N``, the state
    one of ``FORCE_STATES``, a force only with a state, and no non-zero force unless the state is "active"
    (a zeroed state with a force would be a lie about what the hand felt)."""
    state = check_force_state(f"{where}_force_state", state)
    values = (None, None, None) if force is None else tuple(force)
    if len(values) != 3:
        raise StudyStoreError(f"{where}_force must have 3 components (N), got {len(values)}")
    values = tuple(check_float(f"{where}_force", v, limit=FORCE_LIMIT_N) for v in values)
    known = all(v is not None for v in values)
    if any(v is not None for v in values) and not known:
        raise StudyStoreError(f"{where}_force must have all 3 components or none")
    if known and state is None:
        raise StudyStoreError(f"{where}_force needs its {arm}_force_state")
    magnitude = math.sqrt(sum(v * v for v in values)) if known else None
    if magnitude is not None and magnitude > FORCE_LIMIT_N:
        raise StudyStoreError(f"{where}_force is {magnitude:g} N; at most {FORCE_LIMIT_N:g} N")
    if magnitude and state != "active":
        raise StudyStoreError(f"{where}_force is {magnitude:g} N but its state is {state!r} (a zeroed force is 0)")
    return {f"{arm}_force_x": values[0], f"{arm}_force_y": values[1], f"{arm}_force_z": values[2],
            f"{arm}_force_n": magnitude, f"{arm}_force_state": state}


# ------------------------------------------------------------------------------------------ store


FORCE_STATES: tuple[str, ...] = ("active", "outside", "stale", "no_data", "uncalibrated", "no_direction", "disabled",
                                 "watchdog", "disconnected")
"""``samples.psm{1,2}_force_state`` values: ``pipeline.distance.fixture.FORCE_STATES`` (written out here so the
store stays importable without the pipeline; a test checks both agree)."""
FORCE_LIMIT_N = 10.0 + 1e-6
"""|force| beyond this is not a fixture's force: the configuration caps ``[haptics] max_force_n`` at 10 N."""


def check_force_state(name: str, value: Any) -> str | None:
    """A force state or None; anything else raises ``StudyStoreError`` naming the field."""
    if value is None:
        return None
    if value not in FORCE_STATES:
        raise StudyStoreError(f"{name} must be one of {', '.join(FORCE_STATES)} (or null), got {value!r}")
    return str(value)


CONTACT_LEVELS = ("warning", "clear", "no_data")
"""``ContactState.level`` values (pipeline/distance/contact.py), as stored in ``samples.psm{1,2}_contact_level``."""


def check_contact_level(name: str, value: Any) -> str | None:
    """A contact level or None; anything else raises ``StudyStoreError`` naming the field."""
    if value is None:
        return None
    if value not in CONTACT_LEVELS:
        raise StudyStoreError(f"{name} must be one of {', '.join(CONTACT_LEVELS)} (or null), got {value!r}")
    return str(value)


def _is_sqlite(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite"


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=FULL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=10000")
    cur.close()


def current_revision(engine: Engine) -> str | None:
    """The database's Alembic revision; None when it has none (new or foreign database)."""
    try:
        with engine.connect() as conn:
            return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
    except Exception:
        return None


def alembic_config():
    """Alembic's ``Config`` for the study migrations, built in code (no alembic.ini)."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def run_migrations(engine: Engine, revision: str = "head", *, downgrade: bool = False) -> None:
    """Upgrade (or downgrade) the database behind ``engine`` to ``revision`` with Alembic."""
    from alembic import command

    cfg = alembic_config()
    with engine.connect() as conn:
        sqlite = conn.dialect.name == "sqlite"
        if sqlite:
            # A constraint change rebuilds a SQLite table (copy, drop, rename), and dropping a table that others
            # reference fails with foreign keys on; the switch works only outside a transaction (SQLite's
            # documented procedure: off, migrate, foreign_key_check, on).
            conn.exec_driver_sql("PRAGMA foreign_keys=OFF")
            conn.commit()
        raw = conn.connection.dbapi_connection if sqlite else None
        isolation = getattr(raw, "isolation_level", None)
        try:
            with conn.begin():
                if sqlite:
                    # Python's sqlite3 opens its implicit transaction only before INSERT/UPDATE/DELETE, so the
                    # CREATE TABLE of a batch rebuild would run (and stay) outside it: a migration that fails
                    # later left its temporary table behind. An explicit BEGIN makes the whole migration one
                    # transaction (the driver's commit()/rollback() end it).
                    raw.isolation_level = None
                    conn.exec_driver_sql("BEGIN")
                cfg.attributes["connection"] = conn
                (command.downgrade if downgrade else command.upgrade)(cfg, revision)
                if sqlite:
                    broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:  # raising rolls the migration back
                        raise StudyStoreError(f"migration to {revision} would break {len(broken)} references: {broken[:3]}")
        finally:
            if sqlite:
                raw.isolation_level = isolation
                conn.exec_driver_sql("PRAGMA foreign_keys=ON")
                conn.commit()


class StudyStore:
    """The study database. Thread-safe: each method opens its own short transaction.

    Args:
        url: SQLAlchemy URL: ``sqlite:///path.db`` (WAL, synchronous=FULL) or ``postgresql+psycopg://...``.
        migrate: upgrade the schema to the newest Alembic revision on open (default).
        create: make the store if it does not exist (a SQLite file and its folders, the schema in an empty
            database). Only the commands that record (``serve``, ``demo``, the console) pass True; readers
            (report, export) pass False and get ``StudyStoreMissing`` naming the path instead.
    """

    def __init__(self, url: str, *, migrate: bool = True, create: bool = True) -> None:
        """Raises ``StudyStoreError`` for a URL that is not a supported database, or one that cannot be opened;
        ``StudyStoreMissing`` when ``create`` is False and there is no study store at ``url``."""
        self.url = url
        try:
            backend = make_url(url).get_backend_name()
        except Exception:
            raise StudyStoreError(
                f"study database URL {url!r} is not a SQLAlchemy URL; use e.g. sqlite:///safear_study.db "
                "or postgresql+psycopg://user:password@host:5432/dbname"
            ) from None
        if backend not in ("sqlite", "postgresql"):
            shown = make_url(url).render_as_string(hide_password=True)
            raise StudyStoreError(f"study database must be SQLite or PostgreSQL, got {backend!r} ({shown!r})")
        self.is_sqlite = backend == "sqlite"
        kwargs: dict[str, Any] = {"future": True}
        if self.is_sqlite:
            database = make_url(url).database
            if database in (None, "", ":memory:"):
                kwargs.update(poolclass=StaticPool, connect_args={"check_same_thread": False})
            else:
                path = Path(database).expanduser()
                if not create and not path.is_file():
                    raise StudyStoreMissing(
                        f"no study database at {path.resolve()} (give the right --database-url; only "
                        "'safear serve', 'safear study serve' and 'safear study demo' create one)"
                    )
                if not create and not _sqlite_has_study(path):  # checked read-only: the file stays as it is
                    raise StudyStoreMissing(
                        f"{path.resolve()} holds no SafeAR study (not a SQLite study database); nothing was changed"
                    )
                if create:
                    path.parent.mkdir(parents=True, exist_ok=True)
                kwargs.update(connect_args={"check_same_thread": False, "timeout": 10.0})
        else:
            kwargs.update(pool_pre_ping=True)
        try:
            self.engine: Engine = create_engine(url, **kwargs)
        except Exception as exc:  # e.g. a driver that is not installed
            raise StudyStoreError(f"cannot use the study database {self!r}: {exc}") from None
        if self.is_sqlite:
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._sessionmaker = sessionmaker(self.engine, expire_on_commit=False)
        try:
            if not create:
                with self.engine.connect():
                    pass
                if current_revision(self.engine) is None:
                    self.engine.dispose()
                    raise StudyStoreMissing(
                        f"{self!r} holds no SafeAR study (no schema revision); nothing was created"
                    )
            if migrate and current_revision(self.engine) != HEAD_REVISION:
                run_migrations(self.engine)
        except OperationalError as exc:  # server down, wrong password, unreadable file, ...
            self.engine.dispose()
            reason = str(getattr(exc, "orig", exc) or exc).strip().splitlines()
            raise StudyStoreError(
                f"cannot open the study database {self!r}: {reason[0] if reason else type(exc).__name__}"
            ) from None

    def __repr__(self) -> str:
        return f"StudyStore({make_url(self.url).render_as_string(hide_password=True)!r})"

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> "StudyStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _session(self) -> Session:
        return self._sessionmaker()

    # ------------------------------------------------------------------ subjects and sessions

    def ensure_subject(self, subject_id: str) -> str:
        validate_subject_id(subject_id)
        with self._session() as db, db.begin():
            if db.get(Subject, subject_id) is None:
                db.add(Subject(id=subject_id, created_at_s=time.time()))
        return subject_id

    def list_subjects(self) -> list[dict[str, Any]]:
        with self._session() as db:
            counts = dict(
                db.execute(select(StudySession.subject_id, func.count()).group_by(StudySession.subject_id)).all()
            )
            return [
                {"id": s.id, "created_at_s": s.created_at_s, "session_count": int(counts.get(s.id, 0))}
                for s in db.scalars(select(Subject).order_by(Subject.id))
            ]

    def create_session(
        self,
        subject_id: str,
        modality: str,
        round: int,
        *,
        source: str = "",
        config_snapshot: dict[str, Any] | None = None,
        started_at_s: float | None = None,
        owner: str | None = None,
    ) -> int:
        """Insert a session (and its subject if new) and commit; returns the session ID.

        ``config_snapshot`` is stored with every secret redacted (``pipeline.config.redact_secrets``), whoever
        made it. ``owner``: the process that records the session (default ``this_process()``), or ``"remote"``
        for one a remote client records (``close_orphans`` never closes those)."""
        validate_subject_id(subject_id)
        validate_modality(modality)
        round = check_int("round", round)
        snapshot = _redacted(config_snapshot or {})
        now = time.time() if started_at_s is None else float(started_at_s)
        with self._session() as db, db.begin():
            if db.get(Subject, subject_id) is None:
                db.add(Subject(id=subject_id, created_at_s=now))
                db.flush()
            row = StudySession(
                subject_id=subject_id,
                modality=modality,
                round=round,
                started_at_s=now,
                ended_at_s=None,
                source=str(source)[:200],
                config_snapshot=snapshot,
                owner=this_process() if owner is None else str(owner)[:120],
            )
            db.add(row)
            db.flush()
            db.add(Event(session_id=row.id, t_s=None, wall_s=now, kind="start", detail={"source": str(source)[:200]}))
            return int(row.id)

    def end_session(
        self,
        session_id: int,
        *,
        ended_at_s: float | None = None,
        t_s: float | None = None,
        reason: str = "stopped",
        detail: Any = None,
    ) -> bool:
        """Set the session's end (wall clock; first end wins), its ``end_reason`` and log a ``stop`` (or
        ``interrupted``) event at sample time ``t_s`` (default: the last sample's); commits. True if it ended it."""
        if reason not in ("stopped", "interrupted"):
            raise StudyStoreError(f"end reason must be 'stopped' or 'interrupted', got {reason!r}")
        now = time.time() if ended_at_s is None else float(ended_at_s)
        with self._session() as db, db.begin():
            row = db.get(StudySession, check_int("session id", session_id))
            if row is None:
                raise StudyStoreError(f"unknown session {session_id}")
            if row.ended_at_s is not None:
                return False
            if t_s is None:
                t_s = db.scalar(
                    select(Sample.t_s).where(Sample.session_id == row.id).order_by(Sample.idx.desc()).limit(1)
                )
            row.ended_at_s = now
            row.end_reason = reason
            db.add(Event(session_id=row.id, t_s=t_s, wall_s=now, kind="stop" if reason == "stopped" else reason,
                         detail=detail))
            return True

    def close_orphans(self, *, is_alive: Any = None) -> list[int]:
        """Close every open session whose recording process is gone as ``interrupted``, at its last sample's
        time (wall clock ``samples.wall_s``, else its start), with an ``interrupted`` event; returns their IDs.

        A session is orphaned when its ``owner`` is a process on this host that no longer runs (``is_alive(pid)``,
        default ``os.kill(pid, 0)``), or when it has no owner (written before owners were recorded). Sessions
        of processes on other hosts, and ``remote`` ones (a remote client continues them after a restart of
        the logging server), are left open. Called by every process that records (console, ``study serve``,
        the logging server) when it starts."""
        alive = is_alive or _pid_alive
        host = socket.gethostname()
        closed = []
        with self._session() as db:
            open_rows = db.execute(
                select(StudySession.id, StudySession.owner, StudySession.started_at_s).where(
                    StudySession.ended_at_s.is_(None)
                )
            ).all()
        for sid, owner, started in open_rows:
            if owner == "remote":
                continue
            if owner is not None:
                pid, _, where = owner.removeprefix("pid:").partition("@")
                if where != host or not pid.isdigit() or int(pid) == os.getpid() or alive(int(pid)):
                    continue
            with self._session() as db:
                last = db.execute(
                    select(Sample.idx, Sample.t_s, Sample.wall_s).where(Sample.session_id == sid)
                    .order_by(Sample.idx.desc()).limit(1)
                ).first()
            if last is None:
                end, t_last, detail = float(started), None, {"last_idx": None}
            else:
                end = float(last.wall_s) if last.wall_s is not None else float(started)
                t_last = float(last.t_s)
                detail = {"last_idx": int(last.idx)}
            detail.update(owner=owner, reason="the recording process ended without stopping the session",
                          closed_at_wall_s=time.time())
            if self.end_session(sid, ended_at_s=end, t_s=t_last, reason="interrupted", detail=detail):
                closed.append(int(sid))
        return closed

    def quarantine(self, kind: str, row: dict[str, Any], error: str) -> None:
        """Keep a row the database refused, with its error (commits; never raises for the row's content)."""
        sid = row.get("session_id") if isinstance(row, dict) else None
        sid = int(sid) if isinstance(sid, int) and 0 <= sid <= INT32_MAX else None
        text_row = json.dumps(row, default=repr, allow_nan=True)
        with self.engine.begin() as conn:
            conn.execute(
                QuarantinedRow.__table__.insert(),
                [{"at_s": time.time(), "session_id": sid, "kind": str(kind)[:16], "row": text_row,
                  "error": str(error)[:4000]}],
            )

    def quarantined(self) -> list[dict[str, Any]]:
        """Every quarantined row (oldest first): ``{id, at_s, session_id, kind, row (text), error}``."""
        with self.engine.connect() as conn:
            rows = conn.execute(select(QuarantinedRow.__table__).order_by(QuarantinedRow.id)).mappings().all()
        return [dict(r) for r in rows]

    def get_session(self, session_id: int) -> SessionInfo:
        with self._session() as db:
            row = db.get(StudySession, _sid(session_id))
            if row is None:
                raise StudyStoreError(f"unknown session {session_id}")
            n, t0, t1 = db.execute(
                select(func.count(), func.min(Sample.t_s), func.max(Sample.t_s)).where(Sample.session_id == row.id)
            ).one()
            return _session_info(row, (int(n or 0), t0, t1))

    def session_exists(self, session_id: int) -> bool:
        if not isinstance(session_id, int) or not 0 <= session_id <= INT32_MAX:
            return False
        with self._session() as db:
            return db.get(StudySession, int(session_id)) is not None

    def list_sessions(self, *, subject_id: str | None = None) -> list[SessionInfo]:
        with self._session() as db:
            stats = {
                sid: (int(n), t0, t1)
                for sid, n, t0, t1 in db.execute(
                    select(Sample.session_id, func.count(), func.min(Sample.t_s), func.max(Sample.t_s)).group_by(
                        Sample.session_id
                    )
                ).all()
            }
            query = select(StudySession).order_by(StudySession.id)
            if subject_id is not None:
                query = query.where(StudySession.subject_id == subject_id)
            return [_session_info(r, stats.get(r.id, (0, None, None))) for r in db.scalars(query)]

    def next_round(self, subject_id: str, modality: str) -> int:
        """1 + the highest round this subject has for ``modality`` (1 for a new subject)."""
        with self._session() as db:
            top = db.scalar(
                select(func.max(StudySession.round)).where(
                    StudySession.subject_id == subject_id, StudySession.modality == modality
                )
            )
            return 1 if top is None else int(top) + 1

    # ----------------------------------------------------------------------------- samples

    def add_samples(self, rows: Sequence[dict[str, Any]], events: Sequence[dict[str, Any]] = ()) -> None:
        """Insert sample rows (``sample_row`` dicts) and event rows in ONE transaction and commit.

        A sample whose ``(session_id, idx)`` is already stored is skipped (idempotent retries).
        """
        if not rows and not events:
            return
        with self.engine.begin() as conn:
            if rows:
                conn.execute(self._insert_ignore(Sample.__table__), list(rows))
            if events:
                conn.execute(Event.__table__.insert(), list(events))

    def _insert_ignore(self, table: Any) -> Any:
        if self.is_sqlite:
            from sqlalchemy.dialects.sqlite import insert
        elif self.engine.dialect.name == "postgresql":
            from sqlalchemy.dialects.postgresql import insert
        else:  # pragma: no cover - only SQLite and PostgreSQL are supported
            raise StudyStoreError(f"unsupported database {self.engine.dialect.name}")
        return insert(table).on_conflict_do_nothing()

    def last_sample(self, session_id: int) -> dict[str, Any] | None:
        """The session's highest-``idx`` sample as ``{idx, t_s, wall_s, segment}``; None without samples."""
        with self.engine.connect() as conn:
            row = conn.execute(
                select(Sample.idx, Sample.t_s, Sample.wall_s, Sample.segment)
                .where(Sample.session_id == _sid(session_id)).order_by(Sample.idx.desc()).limit(1)
            ).first()
        return None if row is None else {"idx": int(row.idx), "t_s": float(row.t_s), "wall_s": row.wall_s,
                                         "segment": int(row.segment or 0)}

    def max_sample_idx(self, session_id: int) -> int:
        """Highest stored sample number of the session; -1 when it has none."""
        with self._session() as db:
            top = db.scalar(select(func.max(Sample.idx)).where(Sample.session_id == int(session_id)))
            return -1 if top is None else int(top)

    def sample_count(self, session_id: int | None = None) -> int:
        with self._session() as db:
            query = select(func.count()).select_from(Sample)
            if session_id is not None:
                query = query.where(Sample.session_id == int(session_id))
            return int(db.scalar(query) or 0)

    def sample_indices(self, session_id: int) -> np.ndarray:
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(Sample.idx).where(Sample.session_id == int(session_id)).order_by(Sample.idx)
            ).all()
        return np.array([r[0] for r in rows], dtype=np.int64)

    def session_arrays(self, session_id: int) -> SessionArrays:
        """The session's samples as arrays, ordered by sample number (NULL -> NaN)."""
        cols = [
            Sample.idx, Sample.t_s, Sample.psm1_distance_m, Sample.psm2_distance_m,
            Sample.psm1_tip_x, Sample.psm1_tip_y, Sample.psm1_tip_z,
            Sample.psm2_tip_x, Sample.psm2_tip_y, Sample.psm2_tip_z,
            Sample.fitness, Sample.status, Sample.segment,
        ]  # fmt: skip
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(*cols).where(Sample.session_id == int(session_id)).order_by(Sample.idx)
            ).all()
        # Plain tuples: numpy probing SQLAlchemy Row objects for array interfaces is very slow. None -> NaN.
        data = np.array([tuple(r) for r in rows], dtype=np.float64).reshape(len(rows), len(cols))
        return SessionArrays(
            t_s=data[:, 1].copy(),
            psm1_distance_m=data[:, 2].copy(),
            psm2_distance_m=data[:, 3].copy(),
            psm1_tip_ecm=data[:, 4:7].copy(),
            psm2_tip_ecm=data[:, 7:10].copy(),
            fitness=data[:, 10].copy(),
            status=np.nan_to_num(data[:, 11]).astype(np.int64),
            idx=data[:, 0].astype(np.int64),
            segment=np.nan_to_num(data[:, 12]).astype(np.int64),
        )

    def force_arrays(self, session_id: int) -> ForceArrays:
        """The session's commanded forces (migration 0005) as arrays, ordered by sample number."""
        cols = [Sample.t_s, Sample.segment, Sample.psm1_force_n, Sample.psm2_force_n,
                Sample.psm1_force_state, Sample.psm2_force_state]
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(*cols).where(Sample.session_id == _sid(session_id)).order_by(Sample.idx)
            ).all()
        rows = [tuple(r) for r in rows]
        num = np.array([(r[0], r[1], r[2], r[3]) for r in rows], dtype=np.float64).reshape(len(rows), 4)
        return ForceArrays(
            t_s=num[:, 0].copy(),
            segment=np.nan_to_num(num[:, 1]).astype(np.int64),
            psm1_force_n=num[:, 2].copy(),
            psm2_force_n=num[:, 3].copy(),
            psm1_state=np.array([r[4] for r in rows], dtype=object),
            psm2_state=np.array([r[5] for r in rows], dtype=object),
        )

    # ------------------------------------------------------------------------------ events

    def add_event(
        self, session_id: int, kind: str, detail: Any = None, *, t_s: float | None = None, wall_s: float | None = None
    ) -> None:
        self.add_samples((), [event_row(session_id, kind, detail, t_s=t_s, wall_s=wall_s)])

    def last_event(self, session_id: int, kind: str) -> dict[str, Any] | None:
        """The session's newest event of ``kind`` (as in ``session_events``), or None."""
        with self._session() as db:
            e = db.scalars(
                select(Event).where(Event.session_id == _sid(session_id), Event.kind == kind)
                .order_by(Event.id.desc()).limit(1)
            ).first()
            return None if e is None else {"id": e.id, "t_s": e.t_s, "wall_s": e.wall_s, "kind": e.kind,
                                           "detail": readable_detail(e.detail)}

    def session_events(self, session_id: int) -> list[dict[str, Any]]:
        """Events in logging order: ``{id, t_s (sample clock or None), wall_s, kind, detail}``."""
        with self._session() as db:
            rows = db.scalars(select(Event).where(Event.session_id == _sid(session_id)).order_by(Event.id))
            return [{"id": e.id, "t_s": e.t_s, "wall_s": e.wall_s, "kind": e.kind, "detail": readable_detail(e.detail)}
                    for e in rows]

    # --------------------------------------------------------------------------------- SUS

    def add_sus(
        self,
        subject_id: str,
        modality: str,
        answers: Sequence[int],
        *,
        session_id: int | None = None,
        submitted_at_s: float | None = None,
    ) -> SusRecord:
        """Validate and store one SUS questionnaire (creates the subject if new); returns it with its score."""
        from server.study.sus import sus_score

        validate_subject_id(subject_id)
        validate_modality(modality)
        score = sus_score(answers)  # validates the answers
        now = time.time() if submitted_at_s is None else float(submitted_at_s)
        with self._session() as db, db.begin():
            if session_id is not None and (
                not isinstance(session_id, int) or not 0 <= session_id <= INT32_MAX
                or db.get(StudySession, int(session_id)) is None
            ):
                raise StudyStoreError(f"unknown session {session_id}")
            if db.get(Subject, subject_id) is None:
                db.add(Subject(id=subject_id, created_at_s=now))
                db.flush()
            row = SusAnswer(
                subject_id=subject_id,
                modality=modality,
                session_id=None if session_id is None else int(session_id),
                submitted_at_s=now,
                score=score,
                **{f"q{k + 1}": int(a) for k, a in enumerate(answers)},
            )
            db.add(row)
            db.flush()
            return _sus_record(row)

    def list_sus(self) -> list[SusRecord]:
        with self._session() as db:
            return [_sus_record(r) for r in db.scalars(select(SusAnswer).order_by(SusAnswer.id))]

    def latest_sus(self) -> dict[tuple[str, str], SusRecord]:
        """The newest questionnaire per ``(subject_id, modality)``."""
        out: dict[tuple[str, str], SusRecord] = {}
        for rec in self.list_sus():  # ordered by id, so later ones overwrite
            out[(rec.subject_id, rec.modality)] = rec
        return out

    # ------------------------------------------------------------------------------ export

    def table_frame(self, table: str, *, session_id: int | None = None):  # -> pandas.DataFrame
        """One table as a pandas DataFrame (``subjects``, ``sessions``, ``samples``, ``events``, ``sus_answers``)."""
        import pandas as pd

        tables = {t.name: t for t in Base.metadata.sorted_tables}
        if table not in tables:
            raise StudyStoreError(f"unknown table {table!r}; one of {sorted(tables)}")
        tab = tables[table]
        query = select(tab)
        if session_id is not None:
            key = tab.c.id if table == "sessions" else tab.c.get("session_id")
            if key is None:
                raise StudyStoreError(f"table {table!r} has no session column")
            query = query.where(key == int(session_id))
        order = [c for c in tab.primary_key.columns]
        with self.engine.connect() as conn:
            rows = conn.execute(query.order_by(*order)).mappings().all()
        records = [dict(r) for r in rows]
        if table == "events":  # a detail stored before the bounds existed must not break an export
            for r in records:
                r["detail"] = readable_detail(r["detail"])
        frame = pd.DataFrame(records, columns=[c.name for c in tab.columns])
        return frame

    def fingerprint(self) -> tuple[int, ...]:
        """Cheap change detector: counts and newest IDs of every table (for caching the report)."""
        with self.engine.connect() as conn:
            return tuple(
                int(v or 0)
                for v in conn.execute(
                    text(
                        "SELECT (SELECT COUNT(*) FROM sessions), (SELECT MAX(id) FROM sessions),"
                        " (SELECT COUNT(*) FROM sessions WHERE ended_at_s IS NOT NULL),"
                        " (SELECT COUNT(*) FROM samples), (SELECT MAX(id) FROM sus_answers),"
                        " (SELECT COUNT(*) FROM events), (SELECT COUNT(*) FROM quarantine)"
                    )
                ).one()
            )


def event_row(
    session_id: int, kind: str, detail: Any = None, *, t_s: float | None = None, wall_s: float | None = None
) -> dict[str, Any]:
    """An ``events`` row as a dict; ``kind`` is one of ``EVENT_KINDS`` or another ``EVENT_KIND_PATTERN`` name.

    ``t_s``: the session's sample clock (None: unknown, e.g. before the first sample); ``wall_s``: wall clock
    (default now). ``detail`` must be JSON within ``DETAIL_MAX_DEPTH`` / ``DETAIL_MAX_BYTES``."""
    if not isinstance(kind, str) or not _EVENT_RE.fullmatch(kind):
        raise StudyStoreError(
            f"event kind must be a lower-case identifier (e.g. {', '.join(EVENT_KINDS[:6])}); got {kind!r}"
        )
    problem = detail_problem(detail)
    if problem is not None:
        raise StudyStoreError(problem)
    return {
        "session_id": check_int("session_id", session_id),
        "t_s": check_float("event t_s", t_s, limit=TIME_LIMIT_S),
        "wall_s": time.time() if wall_s is None else check_float("event wall_s", wall_s, limit=TIME_LIMIT_S),
        "kind": kind,
        "detail": detail,
    }


def readable_detail(detail: Any) -> Any:
    """An event ``detail`` as stored, or - for one beyond the bounds (stored before they were enforced) - a
    short dict saying so, so that reading a session never fails (``RecursionError`` in an encoder)."""
    problem = detail_problem(detail, max_bytes=10 * DETAIL_MAX_BYTES)
    if problem is None:
        return detail
    try:
        prefix = json.dumps(detail, default=str)[:500]
    except (RecursionError, ValueError, TypeError):
        prefix = ""
    return {"unreadable_detail": problem, "json_prefix": prefix}


def _sqlite_has_study(path: Path) -> bool:
    """True when ``path`` is a SQLite database with the study's ``alembic_version`` (opened read-only)."""
    import sqlite3

    try:
        with open(path, "rb") as fh:
            if fh.read(16) != b"SQLite format 3\x00":
                return False
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=10.0)
        try:
            return conn.execute("SELECT version_num FROM alembic_version").fetchone() is not None
        finally:
            conn.close()
    except (OSError, sqlite3.Error):
        return False


def this_process() -> str:
    """The ``owner`` of sessions this process records: ``pid:<pid>@<host>``."""
    return f"pid:{os.getpid()}@{socket.gethostname()}"[:120]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _sid(session_id: Any) -> int:
    """A session ID for a query; an out-of-range one is unknown (``StudyStoreError``), never a driver overflow."""
    if isinstance(session_id, bool) or not isinstance(session_id, (int, np.integer)) or not 0 <= int(session_id) <= INT32_MAX:
        raise StudyStoreError(f"unknown session {session_id}")
    return int(session_id)


def _redacted(snapshot: dict[str, Any]) -> dict[str, Any]:
    from pipeline.config import redact_secrets

    return redact_secrets(dict(snapshot))


def _session_info(row: StudySession, stats: tuple[int, float | None, float | None]) -> SessionInfo:
    n, t0, t1 = stats
    return SessionInfo(
        id=int(row.id),
        subject_id=row.subject_id,
        modality=row.modality,
        round=int(row.round),
        started_at_s=float(row.started_at_s),
        ended_at_s=None if row.ended_at_s is None else float(row.ended_at_s),
        source=row.source or "",
        config_snapshot=dict(row.config_snapshot or {}),
        sample_count=n,
        t_span_s=None if t0 is None or t1 is None else float(t1) - float(t0),
        end_reason=row.end_reason,
        owner=row.owner,
    )


def _sus_record(row: SusAnswer) -> SusRecord:
    return SusRecord(
        id=int(row.id),
        subject_id=row.subject_id,
        modality=row.modality,
        session_id=row.session_id,
        submitted_at_s=float(row.submitted_at_s),
        answers=tuple(int(getattr(row, c)) for c in SUS_COLUMNS),
        score=float(row.score),
    )


