"""tablet links shown again and last seen; a changed rating supersedes the earlier row

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-17 12:00:00
"""

from alembic import op
import sqlalchemy as sa


revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('tablet_token', schema=None) as batch_op:
        batch_op.add_column(sa.Column('link_nonce', sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column('last_seen_at', sa.DateTime(timezone=True), nullable=True))
    with op.batch_alter_table('rating', schema=None) as batch_op:
        batch_op.add_column(sa.Column('supersedes_id', sa.Integer(), nullable=True))
        batch_op.create_unique_constraint('uq_rating_supersedes_id', ['supersedes_id'])
        batch_op.create_foreign_key(
            'fk_rating_supersedes_id', 'rating', ['supersedes_id'], ['id'], ondelete='SET NULL'
        )


def downgrade() -> None:
    with op.batch_alter_table('rating', schema=None) as batch_op:
        batch_op.drop_constraint('fk_rating_supersedes_id', type_='foreignkey')
        batch_op.drop_constraint('uq_rating_supersedes_id', type_='unique')
        batch_op.drop_column('supersedes_id')
    with op.batch_alter_table('tablet_token', schema=None) as batch_op:
        batch_op.drop_column('last_seen_at')
        batch_op.drop_column('link_nonce')
