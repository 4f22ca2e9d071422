"""episode mode info: what the controller's mode chose (diversion sizes, prior, BC model)

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15 02:20:00
"""

from alembic import op
import sqlalchemy as sa


revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('episode', schema=None) as batch_op:
        batch_op.add_column(sa.Column('mode_info', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('episode', schema=None) as batch_op:
        batch_op.drop_column('mode_info')
