"""SafeAR's user-study subsystem (issue #4): durable session logging, the paper's metrics, SUS, statistics,
report and export. See docs/study.md.

Modules: ``store`` (SQLAlchemy models, ``StudyStore``, Alembic migrations), ``recorder`` (``StudyRecorder``,
the console's session sink), ``metrics`` (D_min, D_mean, N_c, S_p, T_exe), ``sus``, ``stats`` (Wilcoxon and
stars), ``report``, ``export``, ``demo`` (virtual subjects), ``api`` (FastAPI router), ``cli``,
``logserver``, ``modalities`` (Control, AR, Haptic, AR+Haptic), ``force`` (what the subject felt: the
commanded force per session). Nothing is imported here, so importing one module stays cheap.
"""
