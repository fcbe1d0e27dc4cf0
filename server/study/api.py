"""The study's HTTP API: ``router`` (FastAPI ``APIRouter``, prefix ``/api/study``).

Wiring (``attach_to_console`` and ``make_app`` do this)::

    from server.study import api as study_api
    app.state.study = study_api.StudyContext(store, recorder, cfg)   # StudyStore, StudyRecorder | None, SafeARConfig
    app.include_router(study_api.router)

The routes reach the store through the dependencies ``get_store`` / ``get_recorder`` / ``get_study_config``,
which read the context in ``app.state.study`` (FastAPI's pattern; no module global, so one process may
hold several apps); an app (or a test) may instead override them with
``app.dependency_overrides[get_store] = lambda: my_store``. Without either, the routes answer 503.

State-changing routes (SUS submit, remote session start/stop, sample ingestion, events) and the exports
(which hand out the study's data) depend on ``require_study_token``, which applies
``server.auth.require_token`` (the console's token policy in ``app.state.auth``); reading the lists,
metrics, report and plots needs no token. ``server.auth`` is imported plainly: if it cannot be imported,
this module cannot either (fail closed, never an unprotected route).

Input bounds (422 with the field's name and the rule): IDs and integers within the database's 32-bit
columns, every number finite (``Infinity``/``NaN`` refused; ``null`` is "unknown"), times within
``TIME_LIMIT_S``, lengths within ``LENGTH_LIMIT_M``, fitness 0..1, event ``detail`` at most
``DETAIL_MAX_DEPTH`` deep and ``DETAIL_MAX_BYTES`` of JSON, subject IDs by ``server.study.subject_id``.
Remote samples whose ``t_s`` decreases within a session's timeline segment answer 409 (a ``source`` event
starts a new segment).

Routes (all JSON unless stated):
    GET  /subjects                          subjects with session counts
    GET  /sessions[?subject_id=]            sessions (open ones flagged)
    GET  /sessions/{id}                     one session with its events
    GET  /sessions/{id}/metrics             its five metrics (SI units)
    POST /sessions                          start a session (remote logger)       {subject_id, modality, round?, source?}
    POST /sessions/{id}/samples             log samples; answers only after commit {samples: [{idx, t_s, ...}]}
    POST /sessions/{id}/events              log an event                           {kind, detail?}
    POST /sessions/{id}/stop                flush and stop
    GET  /report[?round=last|N]             Table V (+ SUS) as JSON, per-subject values, plot URLs
    GET  /report/plots/{name}.{png|svg}     a figure (names: report.PLOT_NAMES)
    GET  /report.md                         the Markdown report (text/markdown)
    GET  /sus/items                         the 10 SUS items and the answer scale
    GET  /sus                               stored questionnaires
    POST /sus                               submit one {subject_id, modality, answers[10], session_id?} -> score
    GET  /export/sessions/{id}?fmt=csv|parquet|json    one session (download)
    GET  /export/study?fmt=csv|parquet|json            the study as one ZIP (download)
    GET  /health                            the writer's health (quarantined rows, errors) and open sessions
    GET  /quarantine                        rows the database refused, with their errors

Acknowledgement (``POST /sessions/{id}/samples``): the response is sent only after the batch's transaction
has committed (``StudyRecorder.wait_committed``); ``acknowledged`` counts exactly those samples. A sample the
server never acknowledged may be re-sent: the store skips an ``idx`` it already holds.
"""

from __future__ import annotations

import math
import os
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path as PathParam, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse
from pydantic import BaseModel, ConfigDict, Field, field_validator
from starlette.background import BackgroundTask
from starlette.requests import HTTPConnection

from server.auth import require_token  # plainly: no module, no routes (fail closed)
from server.study.store import (
    FORCE_LIMIT_N,
    EVENT_KIND_PATTERN,
    INT32_MAX,
    LENGTH_LIMIT_M,
    SUBJECT_ID_PATTERN,
    TIME_LIMIT_S,
    StudyStore,
    StudyStoreError,
    detail_problem,
    validate_subject_id,
)
from server.study.modalities import Modality
from server.study.subject_id import SUBJECT_ID_RULE, check_subject_id
from server.study.sus import SUS_ITEMS, SUS_SCALE, SusError, validate_answers


def require_study_token(request: Request) -> None:
    """``server.auth.require_token`` (the console's token policy in ``app.state.auth``)."""
    require_token(request)


# ----------------------------------------------------------------------------- dependencies


@dataclass
class StudyContext:
    """What the router serves: the store, the recorder for the remote-logging routes (None: off) and the
    configuration; held in ``app.state.study``. ``_cache`` keeps analysed results and figures per data
    fingerprint."""

    store: StudyStore
    recorder: Any = None
    cfg: Any = None
    _cache: dict[Any, Any] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)


def get_study_context(conn: HTTPConnection) -> StudyContext | None:
    """The app's study context (``app.state.study``); None on an app without one."""
    return getattr(conn.app.state, "study", None)


ContextDep = Annotated[StudyContext | None, Depends(get_study_context)]


def get_store(ctx: ContextDep) -> StudyStore:
    if ctx is None:
        raise HTTPException(503, "the study database is not configured on this server")
    return ctx.store


def get_recorder(ctx: ContextDep) -> Any:
    if ctx is None:
        raise HTTPException(503, "the study database is not configured on this server")
    if ctx.recorder is None:
        raise HTTPException(503, "this server has no study recorder (remote logging is off)")
    return ctx.recorder


def get_study_config(ctx: ContextDep) -> Any:
    return None if ctx is None else ctx.cfg


StoreDep = Annotated[StudyStore, Depends(get_store)]
RecorderDep = Annotated[Any, Depends(get_recorder)]
CfgDep = Annotated[Any, Depends(get_study_config)]

router = APIRouter(prefix="/api/study", tags=["study"])
_auth = [Depends(require_study_token)]


# ------------------------------------------------------------------------------------ models


def _check_subject(v: Any) -> str:
    return check_subject_id(v)  # the one rule; its message verbatim in the 422


Int32 = Annotated[int, Field(ge=0, le=INT32_MAX)]
SessionId = Annotated[int, PathParam(ge=0, le=INT32_MAX, description=f"session ID, 0..{INT32_MAX}")]


def _finite(name: str, v: float | None, limit: float, lo: float | None = None) -> float | None:
    if v is None:
        return None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number (null for unknown), got {v}")
    if abs(v) > limit or (lo is not None and v < lo):
        raise ValueError(f"{name} must be in {lo if lo is not None else -limit:g}..{limit:g}, got {v:g}")
    return v


class SusSubmission(BaseModel):
    model_config = ConfigDict(extra="forbid")
    subject_id: str
    modality: Modality
    answers: list[Any]
    """Ten integers 1..5, items 1..10 in order."""
    session_id: Int32 | None = None

    @field_validator("subject_id", mode="before")
    @classmethod
    def _subject(cls, v: Any) -> str:
        return _check_subject(v)

    @field_validator("answers", mode="before")
    @classmethod
    def _answers(cls, v: Any) -> list[int]:
        if not isinstance(v, list):
            raise ValueError("answers must be a list of 10 integers, each 1..5")
        try:
            return list(validate_answers(v))
        except SusError as exc:
            raise ValueError(str(exc)) from None


class SessionStart(BaseModel):
    model_config = ConfigDict(extra="forbid")
    subject_id: str
    modality: Modality
    round: int | None = Field(default=None, ge=0, le=INT32_MAX)
    """None: the subject's next round in this modality."""
    source: str = Field(default="remote", max_length=200)
    config_snapshot: dict[str, Any] | None = None

    @field_validator("subject_id", mode="before")
    @classmethod
    def _subject(cls, v: Any) -> str:
        return _check_subject(v)

    @field_validator("config_snapshot")
    @classmethod
    def _snapshot(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        problem = None if v is None else detail_problem(v, max_depth=12, max_bytes=262144)
        if problem:
            raise ValueError(problem.replace("event detail", "config_snapshot"))
        return v


Vec3 = Annotated[list[float | None], Field(min_length=3, max_length=3)]
ForceStateIn = Literal["active", "outside", "stale", "no_data", "uncalibrated", "no_direction", "disabled", "watchdog",
                       "disconnected"]
"""``store.FORCE_STATES`` (a test checks both agree)."""


class SampleIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    idx: int = Field(ge=0, le=INT32_MAX)
    """The client's sample number in this session (re-sending the same idx is a no-op)."""
    t_s: float
    """Capture time, s (source clock); must not decrease within a session's segment (else 409)."""
    psm1_distance_m: float | None = None
    psm2_distance_m: float | None = None
    psm1_tip: Vec3 | None = None
    psm2_tip: Vec3 | None = None
    fitness: float | None = None
    status: int = Field(default=0, ge=0, le=INT32_MAX)
    frame_seq: int | None = Field(default=None, ge=0, le=INT32_MAX)
    wall_s: float | None = None
    psm1_ttc_s: float | None = Field(default=None, ge=0.0, le=TIME_LIMIT_S)
    psm2_ttc_s: float | None = Field(default=None, ge=0.0, le=TIME_LIMIT_S)
    """Time to contact, s (null: not closing or no data)."""
    psm1_contact_level: Literal["warning", "clear", "no_data"] | None = None
    psm2_contact_level: Literal["warning", "clear", "no_data"] | None = None
    psm1_force: Vec3 | None = None
    psm2_force: Vec3 | None = None
    """Wrench commanded to the master driving that PSM, [x, y, z] N in the master's frame (docs/haptics.md)."""
    psm1_force_state: ForceStateIn | None = None
    psm2_force_state: ForceStateIn | None = None
    """"active" or why the force was zero (``store.FORCE_STATES``); required with a force."""

    @field_validator("t_s")
    @classmethod
    def _time(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("t_s must be a finite time in s")
        return _finite("t_s", v, TIME_LIMIT_S)

    @field_validator("wall_s")
    @classmethod
    def _wall(cls, v: float | None) -> float | None:
        return _finite("wall_s", v, TIME_LIMIT_S)

    @field_validator("psm1_distance_m", "psm2_distance_m")
    @classmethod
    def _length(cls, v: float | None, info: Any) -> float | None:
        return _finite(f"{info.field_name} (m)", v, LENGTH_LIMIT_M)

    @field_validator("psm1_tip", "psm2_tip")
    @classmethod
    def _tip(cls, v: list[float | None] | None, info: Any) -> list[float | None] | None:
        return None if v is None else [_finite(f"{info.field_name} coordinate (m)", c, LENGTH_LIMIT_M) for c in v]

    @field_validator("fitness")
    @classmethod
    def _fitness(cls, v: float | None) -> float | None:
        return _finite("fitness", v, 1.0, lo=0.0)

    @field_validator("psm1_force", "psm2_force")
    @classmethod
    def _force(cls, v: list[float | None] | None, info: Any) -> list[float | None] | None:
        return None if v is None else [_finite(f"{info.field_name} component (N)", c, FORCE_LIMIT_N) for c in v]


class SampleBatch(BaseModel):
    model_config = ConfigDict(extra="forbid")
    samples: list[SampleIn] = Field(max_length=20000)


class EventIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: str = Field(pattern=EVENT_KIND_PATTERN)
    detail: Any = None
    """Any JSON within the store's bounds (depth, size); ``source`` starts a new timeline segment."""

    @field_validator("detail", mode="before")
    @classmethod
    def _bounded(cls, v: Any) -> Any:
        problem = detail_problem(v)
        if problem:
            raise ValueError(problem)
        return v


def _not_found(exc: Exception) -> HTTPException:
    return HTTPException(404, str(exc))


# ------------------------------------------------------------------------------------ reading


@router.get("/subjects")
def list_subjects(store: StoreDep) -> list[dict[str, Any]]:
    return store.list_subjects()


@router.get("/sessions")
def list_sessions(store: StoreDep, subject_id: Annotated[str | None, Query(max_length=200)] = None) -> list[dict[str, Any]]:
    if subject_id is not None:
        try:
            validate_subject_id(subject_id)  # the one rule, its message (not a bare regex mismatch)
        except StudyStoreError as exc:
            raise HTTPException(422, str(exc)) from None
    return [s.to_dict() for s in store.list_sessions(subject_id=subject_id)]


@router.get("/sessions/{session_id}")
def get_session(session_id: SessionId, store: StoreDep) -> dict[str, Any]:
    try:
        info = store.get_session(session_id)
    except StudyStoreError as exc:
        raise _not_found(exc) from None
    return dict(info.to_dict(with_config=True), events=store.session_events(session_id))


@router.get("/sessions/{session_id}/metrics")
def session_metrics(session_id: SessionId, store: StoreDep, cfg: CfgDep) -> dict[str, Any]:
    from pipeline.jsonsafe import json_safe
    from server.study.report import session_metrics_for

    if not store.session_exists(session_id):
        raise HTTPException(404, f"unknown session {session_id}")
    return json_safe(session_metrics_for(store, session_id, cfg).to_dict())


# ----------------------------------------------------------------------------------- report


def _results(store: StudyStore, cfg: Any, round: Any, ctx: StudyContext | None):
    from server.study.report import analyse_study

    key = ("results", store.fingerprint(), round)
    if ctx is not None and ctx.store is store:
        with ctx._lock:
            hit = ctx._cache.get(key)
        if hit is not None:
            return hit
    results = analyse_study(store, cfg, round=round)
    if ctx is not None and ctx.store is store:
        with ctx._lock:
            if len(ctx._cache) > 64:
                ctx._cache.clear()
            ctx._cache[key] = results
    return results


def _round(value: str) -> Any:
    if value == "last":
        return "last"
    try:
        n = int(value)
    except ValueError:
        n = -1
    if n < 0:
        raise HTTPException(422, f"round must be 'last' or a non-negative integer, got {value!r}")
    return n


@router.get("/report")
def report(store: StoreDep, cfg: CfgDep, ctx: ContextDep, round: str = "last") -> dict[str, Any]:
    from server.study.report import PLOT_NAMES

    rnd = _round(round)
    out = _results(store, cfg, rnd, ctx).to_dict()
    out["version"] = "-".join(str(v) for v in store.fingerprint())  # changes with the data; the page reloads figures then
    q = "" if rnd == "last" else f"?round={rnd}"
    out["plots"] = {
        name: {fmt: f"{router.prefix}/report/plots/{name}.{fmt}{q}" for fmt in ("png", "svg")} for name in PLOT_NAMES
    }
    return out


@router.get("/report/plots/{filename}")
def report_plot(filename: str, store: StoreDep, cfg: CfgDep, ctx: ContextDep, round: str = "last") -> Response:
    from server.study.report import PLOT_NAMES, render_plot

    name, _, fmt = filename.rpartition(".")
    if name not in PLOT_NAMES or fmt not in ("png", "svg"):
        raise HTTPException(404, f"no plot {filename!r}; names: {', '.join(PLOT_NAMES)}; formats png, svg")
    rnd = _round(round)
    results = _results(store, cfg, rnd, ctx)
    key = ("plot", store.fingerprint(), rnd, name, fmt)
    data = None
    if ctx is not None:
        with ctx._lock:
            data = ctx._cache.get(key)
    if data is None:
        data = render_plot(results, name, fmt)  # type: ignore[arg-type]
        if ctx is not None:
            with ctx._lock:
                ctx._cache[key] = data
    media = "image/png" if fmt == "png" else "image/svg+xml"
    return Response(data, media_type=media, headers={"Cache-Control": "no-cache"})


@router.get("/report.md", response_class=PlainTextResponse)
def report_markdown(store: StoreDep, cfg: CfgDep, ctx: ContextDep, round: str = "last") -> PlainTextResponse:
    from server.study.report import report_markdown as _md

    return PlainTextResponse(_md(_results(store, cfg, _round(round), ctx)), media_type="text/markdown; charset=utf-8")


# --------------------------------------------------------------------------------------- SUS


@router.get("/sus/items")
def sus_items() -> dict[str, Any]:
    return {"items": list(SUS_ITEMS), "scale": list(SUS_SCALE), "subject_id_pattern": SUBJECT_ID_PATTERN,
            "subject_id_rule": SUBJECT_ID_RULE}


@router.get("/sus")
def list_sus(store: StoreDep) -> list[dict[str, Any]]:
    return [
        {"id": r.id, "subject_id": r.subject_id, "modality": r.modality, "session_id": r.session_id,
         "submitted_at_s": r.submitted_at_s, "answers": list(r.answers), "score": r.score}
        for r in store.list_sus()
    ]


@router.post("/sus", status_code=201, dependencies=_auth)
def submit_sus(body: SusSubmission, store: StoreDep) -> dict[str, Any]:
    try:
        rec = store.add_sus(body.subject_id, body.modality, body.answers, session_id=body.session_id)
    except StudyStoreError as exc:
        raise HTTPException(422, str(exc)) from None
    return {"id": rec.id, "subject_id": rec.subject_id, "modality": rec.modality, "score": rec.score}


# --------------------------------------------------------------------------- remote logging


@router.post("/sessions", status_code=201, dependencies=_auth)
def start_session(body: SessionStart, store: StoreDep, recorder: RecorderDep) -> dict[str, Any]:
    rnd = body.round if body.round is not None else store.next_round(body.subject_id, body.modality)
    sid = recorder.start_session(
        body.subject_id, body.modality, rnd, body.source, body.config_snapshot or {}, owner="remote"
    )  # a remote client continues its session after a restart of this server: never closed as orphaned
    return store.get_session(sid).to_dict()


@router.post("/sessions/{session_id}/samples", dependencies=_auth)
def post_samples(session_id: SessionId, body: SampleBatch, recorder: RecorderDep) -> dict[str, Any]:
    from server.study.recorder import SampleOrderError

    try:
        tickets = recorder.record_samples(session_id, [s.model_dump(exclude_none=False) for s in body.samples])
    except SampleOrderError as exc:
        raise HTTPException(409, str(exc)) from None
    except StudyStoreError as exc:
        msg = str(exc)
        code = 404 if "unknown session" in msg else 409 if "is stopped" in msg else 422
        raise HTTPException(code, msg) from None
    if not recorder.wait_committed(tickets, timeout=10.0) and recorder.last_committed_seq < tickets.last:
        raise HTTPException(503, "the samples were not committed in time; re-send them (re-sending is safe)")
    # Rows the database refused were quarantined (never retried); the rest are committed: acknowledge exactly
    # those and name the refused ones. The recorder queued the samples in idx order, one ticket each.
    order = sorted(s.idx for s in body.samples)
    refused = sorted({order[t - tickets.first] for t in recorder.refused_tickets(tickets)})
    idx = [i for i in order if i not in set(refused)]
    return {
        "acknowledged": len(idx),
        "first_idx": min(idx) if idx else None,
        "last_idx": max(idx) if idx else None,
        "committed_seq": recorder.last_committed_seq,
        "refused_idx": refused,
        "refused_error": recorder.last_error if refused else None,
    }


@router.post("/sessions/{session_id}/events", status_code=201, dependencies=_auth)
def post_event(session_id: SessionId, body: EventIn, recorder: RecorderDep) -> dict[str, Any]:
    try:
        ticket = recorder.log_event(session_id, body.kind, body.detail)
    except StudyStoreError as exc:
        raise (_not_found(exc) if "unknown session" in str(exc) else HTTPException(422, str(exc))) from None
    return {"committed": recorder.wait_committed(ticket, timeout=10.0)}


@router.post("/sessions/{session_id}/stop", dependencies=_auth)
def stop_session(session_id: SessionId, store: StoreDep, recorder: RecorderDep) -> dict[str, Any]:
    try:
        recorder.stop_session(session_id)
    except StudyStoreError as exc:
        raise _not_found(exc) from None
    except TimeoutError as exc:
        raise HTTPException(503, str(exc)) from None
    return store.get_session(session_id).to_dict()


@router.get("/health")
def health(store: StoreDep, ctx: ContextDep) -> dict[str, Any]:
    """The writer's ``health()`` (None without a recorder), open and interrupted sessions, quarantined rows."""
    rec = ctx.recorder if ctx is not None else None
    sessions = store.list_sessions()
    return {
        "recorder": None if rec is None else rec.health(),
        "open_sessions": [s.id for s in sessions if s.open],
        "interrupted_sessions": [s.id for s in sessions if s.end_reason == "interrupted"],
        "quarantined_rows": len(store.quarantined()),
    }


@router.get("/quarantine")
def quarantine(store: StoreDep) -> list[dict[str, Any]]:
    return store.quarantined()


# ------------------------------------------------------------------------------------ export


def _fmt(fmt: str) -> str:
    from server.study.export import FORMATS

    if fmt not in FORMATS:
        raise HTTPException(422, f"fmt must be one of {', '.join(FORMATS)}; got {fmt!r}")
    return fmt


@router.get("/export/sessions/{session_id}", dependencies=_auth)
def export_session(session_id: SessionId, store: StoreDep, cfg: CfgDep, fmt: str = "csv") -> Response:
    from server.study.export import MEDIA_TYPES, session_bytes

    fmt = _fmt(fmt)
    try:
        data, name = session_bytes(store, session_id, fmt, cfg)  # type: ignore[arg-type]
    except StudyStoreError as exc:
        raise _not_found(exc) from None
    return Response(data, media_type=MEDIA_TYPES[fmt], headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.get("/export/study", dependencies=_auth)
def export_study(store: StoreDep, cfg: CfgDep, fmt: str = "csv") -> FileResponse:
    from server.study.export import export_study as _export

    fmt = _fmt(fmt)
    fd, tmp = tempfile.mkstemp(prefix="safear_study_", suffix=".zip")
    os.close(fd)
    path = _export(store, tmp, fmt, cfg)  # type: ignore[arg-type]
    return FileResponse(
        path,
        media_type="application/zip",
        filename=f"safear_study_{fmt}.zip",
        background=BackgroundTask(lambda: Path(path).unlink(missing_ok=True)),
    )


# ------------------------------------------------------------------------- standalone app


WEB_DIR = Path(__file__).resolve().parents[2] / "web"
STUDY_PAGES = ("study.html", "sus.html")


def make_app(store: StudyStore, recorder: Any = None, cfg: Any = None, *, auth: Any = None) -> FastAPI:
    """A minimal app with only the study: the router, the two pages at ``/study.html`` and ``/sus.html``
    and their assets at ``/study-assets``. For the durability test, ``python -m server.study`` and tests;
    the console mounts ``router`` into its own app instead.

    Args:
        auth: a ``server.auth.AuthPolicy`` for the state-changing routes; None: ``AuthPolicy()`` (loopback
            rules, no token); ``False``: no checks at all (a loopback-only logging process).
    """
    from fastapi.staticfiles import StaticFiles

    app = FastAPI(title="SafeAR study")

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's default echoes the input, which may be Infinity/NaN and then fails to encode (a 500):
        # answer the problems only, as the console does.
        problems = [{"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
                    for e in exc.errors()]
        return JSONResponse({"detail": problems}, status_code=422)
    if auth is False:
        app.dependency_overrides[require_study_token] = lambda: None
    elif auth is None:
        from server.auth import AuthPolicy

        auth = AuthPolicy()
    app.state.auth = auth or None
    app.state.study = StudyContext(store=store, recorder=recorder, cfg=cfg)
    app.include_router(router)

    def _page(name: str):
        def serve() -> HTMLResponse:
            return HTMLResponse((WEB_DIR / name).read_text(encoding="utf-8").replace("%ASSETS%", "/study-assets"))

        return serve

    for page in STUDY_PAGES:
        app.add_api_route(f"/{page}", _page(page), methods=["GET"], include_in_schema=False)
    if WEB_DIR.is_dir():
        app.mount("/study-assets", StaticFiles(directory=WEB_DIR), name="study-assets")
    return app


# ------------------------------------------------------------------------------ in the console


@dataclass
class ConsoleStudy:
    """What ``safear serve`` plugs into the console: the recorder as its session sink, the router and the
    router's context (``create_app(..., routers=[s.router], state=s.state)``)."""

    store: StudyStore
    recorder: Any
    router: APIRouter
    context: StudyContext

    @property
    def state(self) -> dict[str, Any]:
        """The ``app.state`` entries the router needs: ``{"study": context}``."""
        return {"study": self.context}

    def close(self) -> None:
        """Flush and stop the writer, then close the database (after the server has stopped)."""
        try:
            self.recorder.close()
        finally:
            self.store.close()


def attach_to_console(cfg: Any) -> ConsoleStudy:
    """Open ``[study] database_url`` for the console: sessions started on the console page are recorded by a
    ``StudyRecorder`` and ``/api/study/*`` (coordinator page ``/study.html``, SUS page ``/sus.html``) reads
    the same database. Pass ``.recorder`` as ``sink``, ``.router`` in ``routers`` and ``.state`` as ``state``
    to ``create_app``."""
    from server.study.recorder import StudyRecorder

    store = StudyStore(cfg.study.database_url)
    recorder = StudyRecorder(store, cfg.study, close_orphans=True)  # sessions a killed console left open
    context = StudyContext(store=store, recorder=recorder, cfg=cfg)
    return ConsoleStudy(store=store, recorder=recorder, router=router, context=context)
