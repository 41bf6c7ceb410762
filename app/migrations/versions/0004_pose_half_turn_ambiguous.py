"""a pose's half_turn_ambiguous flag (contract §7)

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("poses") as batch:
        batch.add_column(sa.Column("half_turn_ambiguous", sa.Boolean(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("poses") as batch:
        batch.drop_column("half_turn_ambiguous")
