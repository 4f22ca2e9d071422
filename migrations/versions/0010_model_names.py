"""BC models get a note and can be archived (hidden from the lists, still loadable)

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-17 14:00:00
"""

import sqlalchemy as sa
from alembic import op

revision = '0010'
down_revision = '0009'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('bc_model', schema=None) as batch_op:
        batch_op.add_column(sa.Column('note', sa.Text(), nullable=True))
        batch_op.add_column(
            sa.Column('archived', sa.Boolean(), server_default=sa.false(), nullable=False)
        )


def downgrade() -> None:
    with op.batch_alter_table('bc_model', schema=None) as batch_op:
        batch_op.drop_column('archived')
        batch_op.drop_column('note')
