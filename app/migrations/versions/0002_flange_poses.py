"""flange poses (contract §8): T_base_flange, joint values optional

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("poses", schema=None) as batch_op:
        batch_op.add_column(sa.Column("T_base_flange", sa.JSON(), nullable=True))
        batch_op.alter_column("q_serial", existing_type=sa.JSON(), nullable=True)
        batch_op.alter_column("q_parallel", existing_type=sa.JSON(), nullable=True)


def downgrade() -> None:
    op.execute("DELETE FROM poses WHERE q_serial IS NULL OR q_parallel IS NULL")  # flange poses have no joints
    with op.batch_alter_table("poses", schema=None) as batch_op:
        batch_op.alter_column("q_parallel", existing_type=sa.JSON(), nullable=False)
        batch_op.alter_column("q_serial", existing_type=sa.JSON(), nullable=False)
        batch_op.drop_column("T_base_flange")
