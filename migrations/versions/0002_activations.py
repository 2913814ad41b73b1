"""The activations table, filled from the audit trail's ``calibration.activated`` records.

Until this revision the history of the active pointer lived only in the
audit trail; a lab that upgrades keeps every activation it made. Portable
SQL and Python only: the same revision runs on SQLite and PostgreSQL.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None

_audit = sa.table(
    'audit_records',
    sa.column('id', sa.Integer()),
    sa.column('at', sa.DateTime(timezone=True)),
    sa.column('actor', sa.String()),
    sa.column('action', sa.String()),
    sa.column('device', sa.String()),
    sa.column('subject', sa.String()),
    sa.column('reason', sa.Text()),
    sa.column('details', sa.JSON()),
)
_versions = sa.table('calibrations', sa.column('device_id', sa.String()), sa.column('version', sa.Integer()))


def upgrade() -> None:
    activations = op.create_table('activations',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('device_id', sa.String(length=64), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('activated_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('activated_by', sa.String(length=100), nullable=False),
    sa.Column('reason', sa.Text(), nullable=True),
    sa.Column('replaced_version', sa.Integer(), nullable=True),
    sa.ForeignKeyConstraint(['device_id'], ['devices.id'], ),
    sa.PrimaryKeyConstraint('id')
    )
    op.create_index('ix_activations_device_activated_at', 'activations', ['device_id', 'activated_at'], unique=False)
    bind = op.get_bind()
    existing = {(r.device_id, r.version) for r in bind.execute(sa.select(_versions.c.device_id, _versions.c.version))}
    records = bind.execute(
        sa.select(_audit).where(_audit.c.action == 'calibration.activated').order_by(_audit.c.id)
    ).all()
    # Only a record naming an existing version of its device was an activation
    # (the audit writes the version number as the subject); anything else is skipped.
    rows = [
        {
            'device_id': r.device,
            'version': int(r.subject),
            'activated_at': r.at,
            'activated_by': r.actor,
            'reason': r.reason,
            'replaced_version': (r.details or {}).get('previous'),
        }
        for r in records
        if r.subject and r.subject.isdigit() and (r.device, int(r.subject)) in existing
    ]
    if rows:
        op.bulk_insert(activations, rows)


def downgrade() -> None:
    op.drop_index('ix_activations_device_activated_at', table_name='activations')
    op.drop_table('activations')
