"""experiments.env holds a user's task name (MODULE:ATTR or gym:ID): up to 255 characters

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
    with op.batch_alter_table("experiments", schema=None) as batch_op:
        batch_op.alter_column("env", existing_type=sa.String(length=64), type_=sa.String(length=255),
                              existing_nullable=True)


def downgrade() -> None:
    with op.batch_alter_table("experiments", schema=None) as batch_op:
        batch_op.alter_column("env", existing_type=sa.String(length=255), type_=sa.String(length=64),
                              existing_nullable=True)
