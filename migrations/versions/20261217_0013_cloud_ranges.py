"""streamed point clouds: the point ranges (per-point work shared by workers) and how many
are done

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-17 09:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013"
down_revision: str | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("point_clouds", schema=None) as batch_op:
        batch_op.add_column(sa.Column("ranges_total", sa.Integer(), nullable=True))
        batch_op.add_column(
            sa.Column("ranges_done", sa.Integer(), server_default=sa.text("0"), nullable=False)
        )


def downgrade() -> None:
    with op.batch_alter_table("point_clouds", schema=None) as batch_op:
        batch_op.drop_column("ranges_done")
        batch_op.drop_column("ranges_total")
