"""scada_iec104_links: a site's IEC 60870-5-104 links (host, port, mapped double points)

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-17 05:45:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql
import models.base

revision: str = '0009'
down_revision: str | None = '0008'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('scada_iec104_links',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('site_id', sa.Integer(), nullable=False),
    sa.Column('host', sa.String(length=253), nullable=False),
    sa.Column('port', sa.Integer(), nullable=False),
    sa.Column('points', sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql'), nullable=False),
    sa.Column('enabled', sa.Boolean(), nullable=False),
    sa.Column('created_at', models.base.UTCDateTime(timezone=True), nullable=False),
    sa.Column('updated_at', models.base.UTCDateTime(timezone=True), nullable=False),
    sa.CheckConstraint('port BETWEEN 1 AND 65535', name=op.f('ck_scada_iec104_links_port')),
    sa.ForeignKeyConstraint(['site_id'], ['sites.id'], name=op.f('fk_scada_iec104_links_site_id_sites'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_scada_iec104_links')),
    sa.UniqueConstraint('host', 'port', name=op.f('uq_scada_iec104_links_host_port'))
    )
    with op.batch_alter_table('scada_iec104_links', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_scada_iec104_links_site_id'), ['site_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('scada_iec104_links', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_scada_iec104_links_site_id'))
    op.drop_table('scada_iec104_links')
