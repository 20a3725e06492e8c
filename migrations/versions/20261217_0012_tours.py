"""360° tours: a site's stitched rig captures, one station per capture along the chainage

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-17 09:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

import models.base

revision: str = '0012'
down_revision: str | None = '0011'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _json() -> sa.types.TypeEngine:
    return sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql')


def upgrade() -> None:
    op.create_table(
        'tours',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('site_id', sa.Integer(), nullable=False),
        sa.Column('name', sa.String(length=120), nullable=False),
        sa.Column('status', sa.String(length=12), nullable=False),
        sa.Column('capture_ids', _json(), nullable=False),
        sa.Column('params', _json(), nullable=False),
        sa.Column('stats', _json(), nullable=True),
        sa.Column('job_id', sa.Integer(), nullable=True),
        sa.Column('error', sa.Text(), nullable=True),
        sa.Column('created_by', sa.String(length=120), nullable=True),
        sa.Column('created_at', models.base.UTCDateTime(timezone=True), nullable=False),
        sa.Column('finished_at', models.base.UTCDateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ['job_id'], ['jobs.id'], name=op.f('fk_tours_job_id_jobs'), ondelete='SET NULL'
        ),
        sa.ForeignKeyConstraint(
            ['site_id'], ['sites.id'], name=op.f('fk_tours_site_id_sites'), ondelete='CASCADE'
        ),
        sa.PrimaryKeyConstraint('id', name=op.f('pk_tours')),
    )
    with op.batch_alter_table('tours', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_tours_site_id'), ['site_id'], unique=False)

    op.create_table(
        'tour_stations',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('tour_id', sa.Integer(), nullable=False),
        sa.Column('index', sa.Integer(), nullable=False),
        sa.Column('capture_id', sa.Integer(), nullable=True),
        sa.Column('chainage_m', sa.Float(), nullable=False),
        sa.Column('position', _json(), nullable=False),
        sa.Column('R_world_from_rig', _json(), nullable=False),
        sa.Column('surface', sa.String(length=10), nullable=False),
        sa.Column('surface_detail', _json(), nullable=False),
        sa.Column('levels', _json(), nullable=False),
        sa.Column('photometry', _json(), nullable=False),
        sa.Column('coverage', sa.Float(), nullable=False),
        sa.Column('seams', _json(), nullable=False),
        sa.ForeignKeyConstraint(
            ['capture_id'],
            ['rig_captures.id'],
            name=op.f('fk_tour_stations_capture_id_rig_captures'),
            ondelete='SET NULL',
        ),
        sa.ForeignKeyConstraint(
            ['tour_id'],
            ['tours.id'],
            name=op.f('fk_tour_stations_tour_id_tours'),
            ondelete='CASCADE',
        ),
        sa.PrimaryKeyConstraint('id', name=op.f('pk_tour_stations')),
        sa.UniqueConstraint('tour_id', 'index', name=op.f('uq_tour_stations_tour_id_index')),
    )
    with op.batch_alter_table('tour_stations', schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f('ix_tour_stations_capture_id'), ['capture_id'], unique=False
        )
        batch_op.create_index(batch_op.f('ix_tour_stations_tour_id'), ['tour_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('tour_stations', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_tour_stations_tour_id'))
        batch_op.drop_index(batch_op.f('ix_tour_stations_capture_id'))
    op.drop_table('tour_stations')
    with op.batch_alter_table('tours', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_tours_site_id'))
    op.drop_table('tours')
