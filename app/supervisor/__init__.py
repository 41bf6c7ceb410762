"""The robot-mode state machine and safety supervisor (seed §3): pure logic, no web framework.

- :mod:`.table`: modes, events and the complete (mode × event) table, exportable as JSON and dot.
- :mod:`.regions`: forbidden regions, signed distances, risk, speed limit, active constraint.
- :mod:`.audit`: the append-only, hash-chained audit log.
- :mod:`.supervisor`: guards, alarms, events, ticks.
"""

from .audit import AuditLog, verify
from .regions import Box, Capsule, Margins, Mesh, Sphere, clearance, clip_motion
from .supervisor import (
    CalibrationInForce,
    Change,
    Outcome,
    PoseAgeBudget,
    RegistrationInForce,
    Supervisor,
    SupervisorConfig,
)
from .table import TABLE, Event, Mode, table_dot, table_json

__all__ = [
    "TABLE",
    "AuditLog",
    "Box",
    "CalibrationInForce",
    "Capsule",
    "Change",
    "Event",
    "Margins",
    "Mesh",
    "Mode",
    "Outcome",
    "PoseAgeBudget",
    "RegistrationInForce",
    "Sphere",
    "Supervisor",
    "SupervisorConfig",
    "clearance",
    "clip_motion",
    "table_dot",
    "table_json",
    "verify",
]
