"""rating source: who gave each rating (tablet token or experimenter account); episode end

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 09:40:00
"""

from alembic import op
import sqlalchemy as sa


revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('rating', schema=None) as batch_op:
        # Ratings stored before this revision were all audited as the tablet's.
        batch_op.add_column(
            sa.Column('source', sa.String(length=20), nullable=False, server_default='tablet')
        )
        batch_op.add_column(sa.Column('source_ref', sa.String(length=120), nullable=True))
    with op.batch_alter_table('episode', schema=None) as batch_op:
        batch_op.add_column(sa.Column('ended_at', sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('episode', schema=None) as batch_op:
        batch_op.drop_column('ended_at')
    with op.batch_alter_table('rating', schema=None) as batch_op:
        batch_op.drop_column('source_ref')
        batch_op.drop_column('source')
