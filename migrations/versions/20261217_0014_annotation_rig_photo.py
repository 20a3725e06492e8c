"""annotations: the rig capture photo a tour pin was marked on (issue 16 §2)

A tour pin is marked on a panorama stitched from a rig capture; the capture photo that sees it
best is a rig_capture_photos row, not a camera's photos row, so annotations.photo_id cannot
hold it.

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-17 15:45:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0014"
down_revision: str | None = "0013"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("annotations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("rig_photo_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            batch_op.f("fk_annotations_rig_photo_id_rig_capture_photos"),
            "rig_capture_photos",
            ["rig_photo_id"],
            ["id"],
            ondelete="SET NULL",
        )


def downgrade() -> None:
    with op.batch_alter_table("annotations", schema=None) as batch_op:
        batch_op.drop_constraint(
            batch_op.f("fk_annotations_rig_photo_id_rig_capture_photos"), type_="foreignkey"
        )
        batch_op.drop_column("rig_photo_id")
