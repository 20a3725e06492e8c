"""streamed point clouds: E57 scans, the chainage-tile plan and the tiles done

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-17 06:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision: str = '0010'
down_revision: str | None = '0009'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _json() -> sa.types.TypeEngine:
    return sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql')


def upgrade() -> None:
    with op.batch_alter_table('point_clouds', schema=None) as batch_op:
        batch_op.add_column(sa.Column('scans', _json(), nullable=True))
        batch_op.add_column(sa.Column('tiling', _json(), nullable=True))
        batch_op.add_column(sa.Column('tiles_total', sa.Integer(), nullable=True))
        batch_op.add_column(
            sa.Column('tiles_done', sa.Integer(), server_default=sa.text('0'), nullable=False)
        )


def downgrade() -> None:
    with op.batch_alter_table('point_clouds', schema=None) as batch_op:
        batch_op.drop_column('tiles_done')
        batch_op.drop_column('tiles_total')
        batch_op.drop_column('tiling')
        batch_op.drop_column('scans')
