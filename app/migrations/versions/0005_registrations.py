"""registrations of the patient's anatomy (contract §9): bone models, registrations, model-frame regions

Revision ID: 0005
Revises: 0004
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "bone_models",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("robot_id", sa.String(length=64), nullable=False),
        sa.Column("name", sa.String(length=255), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("operator", sa.String(length=64), nullable=False),
        sa.Column("n_vertices", sa.Integer(), nullable=False),
        sa.Column("n_faces", sa.Integer(), nullable=False),
        sa.Column("bounds", sa.JSON(), nullable=False),
        sa.Column("mesh", sa.LargeBinary(), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("bone_models", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_bone_models_robot_id"), ["robot_id"], unique=False)
    op.create_table(
        "registrations",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("robot_id", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("operator", sa.String(length=64), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("decided_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("decided_by", sa.String(length=64), nullable=True),
        sa.Column("model_id", sa.Integer(), nullable=True),
        sa.Column("method", sa.String(length=32), nullable=False),
        sa.Column("n_fiducials", sa.Integer(), nullable=False),
        sa.Column("fre_mm", sa.Float(), nullable=False),
        sa.Column("fle_mm", sa.Float(), nullable=False),
        sa.Column("check_rms_mm", sa.Float(), nullable=True),
        sa.Column("answer", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(["model_id"], ["bone_models.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("registrations", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_registrations_robot_id"), ["robot_id"], unique=False)
    with op.batch_alter_table("regions", schema=None) as batch_op:
        # Every region so far was given in the camera frame.
        batch_op.add_column(sa.Column("frame", sa.String(length=16), server_default="camera", nullable=False))


def downgrade() -> None:
    op.execute("DELETE FROM regions WHERE frame != 'camera'")  # not placeable without the frame
    with op.batch_alter_table("regions", schema=None) as batch_op:
        batch_op.drop_column("frame")
    with op.batch_alter_table("registrations", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_registrations_robot_id"))
    op.drop_table("registrations")
    with op.batch_alter_table("bone_models", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_bone_models_robot_id"))
    op.drop_table("bone_models")
