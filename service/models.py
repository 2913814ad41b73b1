"""Every table, imported in one place so that ``Base.metadata`` is complete (migrations, tests)."""

from .audit.models import AuditRecord
from .auth.models import ApiKey
from .calibrations.models import ActivationRow, CalibrationVersion
from .calibrators.models import CalibratorRow
from .db import Base
from .devices.models import DeviceRow
from .jobs.models import JobRow
from .sessions.models import RecordingRow, SessionRow

metadata = Base.metadata

__all__ = [
    "ActivationRow", "ApiKey", "AuditRecord", "CalibrationVersion", "CalibratorRow", "DeviceRow", "JobRow", "RecordingRow",
    "SessionRow", "metadata",
]
