"""study members: owner / experimenter / viewer per study; old studies' creators become owners

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-17 10:00:00
"""

from alembic import op
import sqlalchemy as sa


revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'study_member',
        sa.Column('study_id', sa.Integer(), nullable=False),
        sa.Column('user_id', sa.Integer(), nullable=False),
        sa.Column('role', sa.String(length=20), nullable=False),
        sa.Column('added_at', sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "role IN ('owner', 'experimenter', 'viewer')", name='ck_study_member_role'
        ),
        sa.ForeignKeyConstraint(['study_id'], ['study.id'], ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['user_id'], ['user_account.id'], ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('study_id', 'user_id'),
    )
    with op.batch_alter_table('study_member', schema=None) as batch_op:
        batch_op.create_index('ix_study_member_user_id', ['user_id'], unique=False)
    _owners_from_audit_trail()


def _owners_from_audit_trail() -> None:
    """A study created before this revision gets its creator as owner: the actor of its
    ``study_created`` audit event, where that names an account. Studies whose creator was no
    account (the CLI, a script) and published studies (read-only to everyone) get no members:
    admins still see and manage them."""
    conn = op.get_bind()
    users = dict(conn.execute(sa.text('SELECT username, id FROM user_account')).all())
    own = {
        row[0]
        for row in conn.execute(sa.text('SELECT id FROM study WHERE source IS NULL')).all()
    }
    events = conn.execute(
        sa.text(
            "SELECT actor, target, at FROM audit_event WHERE action = 'study_created' "
            "ORDER BY id"
        ).columns(
            sa.column('actor', sa.String()),
            sa.column('target', sa.String()),
            sa.column('at', sa.DateTime(timezone=True)),
        )
    ).all()
    now = sa.func.now()
    table = sa.table(
        'study_member',
        sa.column('study_id', sa.Integer()),
        sa.column('user_id', sa.Integer()),
        sa.column('role', sa.String()),
        sa.column('added_at', sa.DateTime(timezone=True)),
    )
    done: set[int] = set()
    for actor, target, at in events:
        prefix, _, sid = (target or '').partition(':')
        if prefix != 'study' or not sid.isdigit():
            continue
        study_id = int(sid)
        if study_id in done or study_id not in own or actor not in users:
            continue
        done.add(study_id)
        conn.execute(
            table.insert().values(
                study_id=study_id,
                user_id=users[actor],
                role='owner',
                added_at=at if at is not None else now,
            )
        )


def downgrade() -> None:
    with op.batch_alter_table('study_member', schema=None) as batch_op:
        batch_op.drop_index('ix_study_member_user_id')
    op.drop_table('study_member')
