"""The virtual fixture's commanded wrench in every sample (issue 20).

Per master (the MTM driving PSM1 / PSM2), in ``samples``:

- ``psm{1,2}_force_x`` / ``_y`` / ``_z`` (float, N): the force published to the master, in its reference frame;
- ``psm{1,2}_force_n`` (float, N): its magnitude;
- ``psm{1,2}_force_state`` (text, at most 12 characters): ``active`` or why the force was zero (``outside``,
  ``stale``, ``no_data``, ``uncalibrated``, ``no_direction``, ``disabled``, ``watchdog``, ``disconnected``).

Old rows keep NULL: what the surgeon felt was not recorded then (a force output may have run), and writing
"0 N, disabled" into them would be an invented record.

Revision ID: 0005
Revises: 0004 (haptic modalities)
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

ARMS = ("psm1", "psm2")
COMPONENTS = ("x", "y", "z", "n")


def upgrade() -> None:
    with op.batch_alter_table("samples") as batch:
        for arm in ARMS:
            for c in COMPONENTS:
                batch.add_column(sa.Column(f"{arm}_force_{c}", sa.Float(), nullable=True))
            batch.add_column(sa.Column(f"{arm}_force_state", sa.String(12), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("samples") as batch:
        for arm in reversed(ARMS):
            batch.drop_column(f"{arm}_force_state")
            for c in reversed(COMPONENTS):
                batch.drop_column(f"{arm}_force_{c}")
