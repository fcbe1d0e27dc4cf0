"""One clock per column name, timeline segments, how a session ended, and the quarantine of rejected rows.

- ``events.wall_s`` (new): the event's wall clock (POSIX s), what ``events.t_s`` held before;
  ``events.t_s`` becomes the session's SAMPLE clock (the source clock, like ``samples.t_s``), NULL when the
  session had no sample yet. Old rows: ``t_s`` is taken from the newest sample at or before the event's wall
  time (NULL if none).
- ``samples.segment`` (new, default 0): the timeline segment; a source switch during a session starts the next.
- ``sessions.end_reason`` (``stopped`` | ``interrupted``; NULL while open) and ``sessions.owner`` (which process
  records the session: ``pid:<pid>@<host>``, or ``remote`` for a remote client; NULL for old rows).
- ``quarantine`` (new): rows the database refused, with the error, never retried.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("events") as batch:
        batch.add_column(sa.Column("wall_s", sa.Float(), nullable=True))
    op.execute("UPDATE events SET wall_s = t_s")
    with op.batch_alter_table("events") as batch:
        batch.alter_column("t_s", existing_type=sa.Float(), nullable=True)
    op.execute(
        "UPDATE events SET t_s = (SELECT s.t_s FROM samples s WHERE s.session_id = events.session_id"
        " AND s.wall_s IS NOT NULL AND s.wall_s <= events.wall_s ORDER BY s.wall_s DESC, s.idx DESC LIMIT 1)"
    )
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("segment", sa.Integer(), nullable=False, server_default="0"))
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("end_reason", sa.String(16), nullable=True))
        batch.add_column(sa.Column("owner", sa.String(120), nullable=True))
    op.execute("UPDATE sessions SET end_reason = 'stopped' WHERE ended_at_s IS NOT NULL")
    op.create_table(
        "quarantine",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("at_s", sa.Float(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=True),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("row", sa.Text(), nullable=False),
        sa.Column("error", sa.Text(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_quarantine"),
    )


def downgrade() -> None:
    op.drop_table("quarantine")
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("owner")
        batch.drop_column("end_reason")
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("segment")
    op.execute("UPDATE events SET t_s = wall_s")
    with op.batch_alter_table("events") as batch:
        batch.alter_column("t_s", existing_type=sa.Float(), nullable=False)
        batch.drop_column("wall_s")
