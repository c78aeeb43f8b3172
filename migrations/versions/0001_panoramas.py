"""The panoramas table.

Revision ID: 0001
Revises:
Create Date: 2024-01-01
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from app.models import UTCDateTime

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "panoramas",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False, server_default="0"),
        sa.Column("lat", sa.Float(), nullable=False),
        sa.Column("lon", sa.Float(), nullable=False),
        sa.Column("heading_deg", sa.Float(), nullable=True),
        sa.Column("captured_at", sa.Date(), nullable=True),
        sa.Column("external_id", sa.String(255), nullable=True),
        sa.Column("image_path", sa.String(512), nullable=False),
        sa.Column("image_format", sa.String(16), nullable=False),
        sa.Column("width_px", sa.Integer(), nullable=False),
        sa.Column("height_px", sa.Integer(), nullable=False),
        sa.Column("lease_owner", sa.String(128), nullable=True),
        sa.Column("lease_expires_at", UTCDateTime(), nullable=True),
        sa.Column("descriptor_path", sa.String(512), nullable=True),
        sa.Column("model_fingerprint", sa.String(64), nullable=True),
        sa.Column("created_at", UTCDateTime(), nullable=False),
        sa.Column("updated_at", UTCDateTime(), nullable=False),
        sa.UniqueConstraint("sha256", name="uq_panoramas_sha256"),
        sqlite_autoincrement=True,
    )
    op.create_index("ix_panoramas_status", "panoramas", ["status"])
    op.create_index("ix_panoramas_external_id", "panoramas", ["external_id"])


def downgrade() -> None:
    op.drop_index("ix_panoramas_external_id", table_name="panoramas")
    op.drop_index("ix_panoramas_status", table_name="panoramas")
    op.drop_table("panoramas")
