"""Export of the study data: one session, or the whole study as one ZIP, as CSV, Parquet or JSON.

Units are the database's: metres, seconds (``t_s`` on the source clock; ``*_at_s``/``wall_s`` POSIX time);
NaN/unknown is empty in CSV, null in Parquet and JSON.

Clocks: ``t_s`` is always the source clock of the frames (samples, and events on the session's sample clock);
``wall_s`` and ``*_at_s`` are always POSIX wall clock. ``status`` is the frame's flags by name
(``OK`` or e.g. ``STALE|TRACKING_LOST``) with the integer beside it in ``status_code``. Files carry the
extension their format implies: ``.csv``/``.parquet``/``.json`` for a session, ``.zip`` for the study (an
``--out`` path without it gets it appended).

One session (``export_session``):
- ``csv``: its samples, one row per frame, led by ``session_id, subject_id, modality, round``.
- ``parquet``: the same table; the session's record, metrics, events and config snapshot are in the file's
  key-value metadata under ``safear`` (JSON).
- ``json``: ``{"format": "safear-study-session", "version": 1, "units": ..., "session": ..., "metrics": ...,
  "events": [...], "samples": [{...}, ...]}``.

The study (``export_study``): a ZIP with ``manifest.json`` and one file per table in the chosen format:
``subjects``, ``sessions`` (config snapshot as JSON text in CSV/Parquet), ``samples``, ``events``,
``sus_answers``, ``metrics`` (every stopped session's five metrics and its force summary, SI units, with the
NO DATA counts and timeline segments) and ``quarantine`` (rows the database refused, with their errors).
``load_study_export`` reads such a ZIP back into pandas DataFrames.
"""

from __future__ import annotations

import dataclasses
import io
import json
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any, Literal

import pandas as pd

from pipeline.jsonsafe import json_safe
from server.study.store import StudyStore

Format = Literal["csv", "parquet", "json"]
FORMATS: tuple[str, ...] = ("csv", "parquet", "json")
STUDY_TABLES: tuple[str, ...] = ("subjects", "sessions", "samples", "events", "sus_answers", "metrics", "quarantine")
_JSON_COLUMNS = {"sessions": ("config_snapshot",), "events": ("detail",)}
EXPORT_VERSION = 1
UNITS = {
    "distance": "m",
    "position": "m (ecm frame)",
    "t_s": "s, source clock (samples; events on the session's sample clock)",
    "wall_s / *_at_s": "s, POSIX time",
    "status": "frame status flags by name ('|'-joined; OK when none); status_code: the same as an integer",
    "metrics": "SI: d_min_m, d_mean_m, path_length_m in m; execution_time_s in s; force_*_n in N, force_*_s in s, "
               "force_impulse_ns in N s",
    "force": "samples psm{1,2}_force_x/y/z/n: N, commanded to the master driving that PSM, in the master's frame; "
             "psm{1,2}_force_state: active or why zero",
}
MEDIA_TYPES = {"csv": "text/csv", "parquet": "application/vnd.apache.parquet", "json": "application/json", "zip": "application/zip"}


class ExportError(ValueError):
    pass


def _check_format(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ExportError(f"export format must be one of {', '.join(FORMATS)}; got {fmt!r}")
    return fmt


def metrics_frame(store: StudyStore, cfg: Any = None, *, session_ids: list[int] | None = None) -> pd.DataFrame:
    """Every stopped session's five metrics (SI units), one row per session."""
    from server.study.force import session_force_for
    from server.study.report import session_metrics_for

    rows = []
    for info in store.list_sessions():
        if session_ids is not None and info.id not in session_ids:
            continue
        if info.open:
            continue
        m = session_metrics_for(store, info.id, cfg)
        rows.append({"session_id": info.id, "subject_id": info.subject_id, "modality": info.modality,
                     "round": info.round, "end_reason": info.end_reason, **m.to_dict(),
                     **force_columns(session_force_for(store, info.id, cfg))})
    from server.study.metrics import SessionMetrics

    cols = ["session_id", "subject_id", "modality", "round", "end_reason",
            *[f.name for f in dataclasses.fields(SessionMetrics)], *FORCE_METRIC_COLUMNS]
    return pd.DataFrame(rows, columns=cols)


FORCE_METRIC_COLUMNS: tuple[str, ...] = (
    "force_peak_n", "force_mean_on_n", "force_on_s", "force_psm1_on_s", "force_psm2_on_s", "force_impulse_ns",
    "force_n_recorded", "force_n_unknown",
)
"""The ``metrics`` table's force columns (server/study/force.py: N, s, N s)."""


def force_columns(summary: Any) -> dict[str, Any]:
    """A ``ForceSummary`` as the ``metrics`` table's ``force_*`` columns."""
    d = summary.to_dict()
    return {"force_peak_n": d["peak_n"], "force_mean_on_n": d["mean_on_n"], "force_on_s": d["on_s"],
            "force_psm1_on_s": d["psm1_on_s"], "force_psm2_on_s": d["psm2_on_s"], "force_impulse_ns": d["impulse_ns"],
            "force_n_recorded": d["n_recorded"], "force_n_unknown": d["n_unknown"]}


def status_names(code: Any) -> str:
    """``pipeline.types.Status`` flags by name, ``|``-joined (``OK`` for 0); unknown bits as ``BIT<k>``."""
    from pipeline.types import Status

    code = int(code)
    names = [f.name for f in Status if f.value and code & f.value]
    known = 0
    for f in Status:
        known |= f.value
    names += [f"BIT{k}" for k in range(32) if code & (1 << k) and not known & (1 << k)]
    return "|".join(names) if names else "OK"


def _named_status(frame: pd.DataFrame) -> pd.DataFrame:
    if "status" in frame:
        codes = frame["status"].astype("int64")
        pos = frame.columns.get_loc("status")
        frame = frame.drop(columns=["status"])
        frame.insert(pos, "status", [status_names(c) for c in codes])
        frame.insert(pos + 1, "status_code", codes.to_numpy())
    return frame


def _table(store: StudyStore, name: str, cfg: Any) -> pd.DataFrame:
    if name == "metrics":
        return metrics_frame(store, cfg)
    frame = store.table_frame(name)
    return _named_status(frame) if name == "samples" else frame


def _frame_bytes(frame: pd.DataFrame, fmt: str, table: str, *, metadata: dict[str, Any] | None = None) -> bytes:
    frame = frame.copy()
    if fmt in ("csv", "parquet"):
        for col in _JSON_COLUMNS.get(table, ()):
            if col in frame:
                frame[col] = [None if v is None else json.dumps(json_safe(v)) for v in frame[col]]
    if fmt == "csv":
        return frame.to_csv(index=False).encode("utf-8")
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        tab = pa.Table.from_pandas(frame, preserve_index=False)
        if metadata is not None:
            meta = dict(tab.schema.metadata or {})
            meta[b"safear"] = json.dumps(json_safe(metadata)).encode("utf-8")
            tab = tab.replace_schema_metadata(meta)
        buf = io.BytesIO()
        pq.write_table(tab, buf)
        return buf.getvalue()
    records = [json_safe(r) for r in frame.to_dict(orient="records")]
    return json.dumps(records, allow_nan=False).encode("utf-8")


# -------------------------------------------------------------------------------- one session


def session_bytes(store: StudyStore, session_id: int, fmt: Format = "csv", cfg: Any = None) -> tuple[bytes, str]:
    """One session's export as ``(bytes, file name)``."""
    from server.study.force import session_force_for
    from server.study.report import session_metrics_for

    _check_format(fmt)
    info = store.get_session(session_id)  # raises StudyStoreError when unknown
    samples = _named_status(store.table_frame("samples", session_id=session_id))
    samples.insert(1, "subject_id", info.subject_id)
    samples.insert(2, "modality", info.modality)
    samples.insert(3, "round", info.round)
    metrics = session_metrics_for(store, session_id, cfg).to_dict()
    metrics["force"] = session_force_for(store, session_id, cfg).to_dict()
    meta = {
        "format": "safear-study-session",
        "version": EXPORT_VERSION,
        "units": UNITS,
        "session": info.to_dict(with_config=True),
        "metrics": metrics,
        "events": store.session_events(session_id),
    }
    name = f"session_{info.id}_{info.subject_id}_{info.modality}_r{info.round}.{fmt}"
    if fmt == "json":
        doc = dict(meta, samples=[json_safe(r) for r in samples.to_dict(orient="records")])
        return json.dumps(json_safe(doc), allow_nan=False).encode("utf-8"), name
    return _frame_bytes(samples, fmt, "samples", metadata=meta), name


def export_session(
    store: StudyStore, session_id: int, out_path: str | Path, fmt: Format = "csv", cfg: Any = None
) -> Path:
    """Write one session as CSV, Parquet or JSON to ``out_path`` (a file, or a directory to put it in)."""
    data, name = session_bytes(store, session_id, fmt, cfg)
    out = Path(out_path)
    if out.is_dir():
        out = out / name
    out = with_extension(out, f".{fmt}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    return out


def with_extension(path: Path, ext: str) -> Path:
    """``path`` ending in ``ext`` (case-insensitive): appended when missing (``study`` -> ``study.zip``,
    ``study.csv`` -> ``study.csv.zip``), so the file says what it is."""
    return path if path.name.lower().endswith(ext.lower()) else path.with_name(path.name + ext)


# ------------------------------------------------------------------------------------- study


def export_study(store: StudyStore, out_path: str | Path, fmt: Format = "csv", cfg: Any = None) -> Path:
    """Write the whole study as ONE ZIP: ``manifest.json`` + one ``<table>.<fmt>`` per table (module doc).

    ``out_path`` is the ZIP file, or a directory to put ``safear_study_<fmt>.zip`` in.
    """
    _check_format(fmt)
    out = Path(out_path)
    if out.is_dir():
        out = out / f"safear_study_{fmt}.zip"
    out = with_extension(out, ".zip")
    out.parent.mkdir(parents=True, exist_ok=True)
    counts = {}
    with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", delete=False) as tmp:
        tmp_path = Path(tmp.name)
    try:
        with zipfile.ZipFile(tmp_path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for table in STUDY_TABLES:
                frame = _table(store, table, cfg)
                counts[table] = int(len(frame))
                zf.writestr(f"{table}.{fmt}", _frame_bytes(frame, fmt, table))
            manifest = {
                "format": "safear-study",
                "version": EXPORT_VERSION,
                "created_at_s": time.time(),
                "file_format": fmt,
                "tables": {t: {"file": f"{t}.{fmt}", "rows": counts[t]} for t in STUDY_TABLES},
                "units": UNITS,
                "json_columns": {t: list(c) for t, c in _JSON_COLUMNS.items()},
            }
            zf.writestr("manifest.json", json.dumps(manifest, indent=2))
        tmp_path.replace(out)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return out


def load_study_export(path: str | Path) -> dict[str, pd.DataFrame]:
    """Read a study ZIP written by ``export_study`` back into DataFrames (JSON columns decoded)."""
    out: dict[str, pd.DataFrame] = {}
    with zipfile.ZipFile(path) as zf:
        try:
            manifest = json.loads(zf.read("manifest.json"))
        except KeyError:
            raise ExportError(f"{path} is not a SafeAR study export (no manifest.json)") from None
        fmt = manifest["file_format"]
        for table, entry in manifest["tables"].items():
            raw = zf.read(entry["file"])
            if fmt == "csv":
                frame = pd.read_csv(io.BytesIO(raw)) if raw.strip() and entry["rows"] else _empty_from_csv(raw)
            elif fmt == "parquet":
                frame = pd.read_parquet(io.BytesIO(raw))
            else:
                frame = pd.DataFrame(json.loads(raw))
            for col in manifest.get("json_columns", {}).get(table, ()):
                if fmt != "json" and col in frame:
                    frame[col] = [json.loads(v) if isinstance(v, str) else None for v in frame[col]]
            out[table] = frame
    return out


def _empty_from_csv(raw: bytes) -> pd.DataFrame:
    header = raw.decode("utf-8").splitlines()[0].split(",") if raw.strip() else []
    return pd.DataFrame(columns=header)
