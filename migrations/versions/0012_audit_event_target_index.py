"""An index on the audit trail's target (with the id), for the tablet's polls

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-16 18:10:00
"""

from alembic import op

revision = "0012"
down_revision = "0011"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_audit_event_target", "audit_event", ["target", "id"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_audit_event_target", table_name="audit_event")
