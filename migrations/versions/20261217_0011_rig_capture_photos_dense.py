"""rig_capture_photos (each rig camera's photo of a capture) and dense_reconstructions
(SGBM pairs fused into a site cloud), issue 16

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-17 09:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql
import models.base

revision: str = '0011'
down_revision: str | None = '0010'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('dense_reconstructions',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('rig_id', sa.Integer(), nullable=False),
    sa.Column('capture_ids', sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql'), nullable=False),
    sa.Column('params', sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql'), nullable=False),
    sa.Column('status', sa.String(length=12), nullable=False),
    sa.Column('job_id', sa.Integer(), nullable=True),
    sa.Column('point_cloud_id', sa.Integer(), nullable=True),
    sa.Column('pairs', sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql'), nullable=True),
    sa.Column('counts', sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), 'postgresql'), nullable=True),
    sa.Column('error', sa.Text(), nullable=True),
    sa.Column('created_by', sa.String(length=120), nullable=True),
    sa.Column('created_at', models.base.UTCDateTime(timezone=True), nullable=False),
    sa.Column('finished_at', models.base.UTCDateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_dense_reconstructions_job_id_jobs'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['point_cloud_id'], ['point_clouds.id'], name=op.f('fk_dense_reconstructions_point_cloud_id_point_clouds'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['rig_id'], ['rigs.id'], name=op.f('fk_dense_reconstructions_rig_id_rigs'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_dense_reconstructions'))
    )
    with op.batch_alter_table('dense_reconstructions', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_dense_reconstructions_rig_id'), ['rig_id'], unique=False)

    op.create_table('rig_capture_photos',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('rig_capture_id', sa.Integer(), nullable=False),
    sa.Column('camera_index', sa.Integer(), nullable=False),
    sa.Column('storage_key', sa.String(length=255), nullable=False),
    sa.Column('content_type', sa.String(length=40), nullable=False),
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('width', sa.Integer(), nullable=False),
    sa.Column('height', sa.Integer(), nullable=False),
    sa.Column('bytes', sa.BigInteger(), nullable=False),
    sa.Column('exposure', sa.Float(), nullable=True),
    sa.Column('hdr_set_id', sa.Integer(), nullable=True),
    sa.Column('uploaded_by', sa.String(length=120), nullable=True),
    sa.Column('created_at', models.base.UTCDateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['hdr_set_id'], ['hdr_sets.id'], name=op.f('fk_rig_capture_photos_hdr_set_id_hdr_sets'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['rig_capture_id'], ['rig_captures.id'], name=op.f('fk_rig_capture_photos_rig_capture_id_rig_captures'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_rig_capture_photos')),
    sa.UniqueConstraint('rig_capture_id', 'camera_index', name=op.f('uq_rig_capture_photos_rig_capture_id_camera_index'))
    )
    with op.batch_alter_table('rig_capture_photos', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_rig_capture_photos_rig_capture_id'), ['rig_capture_id'], unique=False)



def downgrade() -> None:
    with op.batch_alter_table('rig_capture_photos', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_rig_capture_photos_rig_capture_id'))

    op.drop_table('rig_capture_photos')
    with op.batch_alter_table('dense_reconstructions', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_dense_reconstructions_rig_id'))

    op.drop_table('dense_reconstructions')
