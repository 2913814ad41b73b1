"""megcal_core: calibrate a MEG helmet's sensor geometry from a coil calibrator's recordings.

Room of the house: the engine's front door. The public API is what
``__all__`` names, plus the one entry point ``megcal_core.calibrate.calibrate``
(its module shares its name, so it is not re-exported here: the attribute
``megcal_core.calibrate`` is that module). Everything else is reached through
its module and may change. Names are loaded on first use (PEP 562), so that
importing the contract alone (as the service does) does not import the
solvers.

Units are SI throughout: m, T, A m^2, rad, Hz, s.
"""

from __future__ import annotations

import importlib

_PUBLIC = {
    "calibrate_amplitudes": "calibrate",
    "CalibrationResult": "calibrate",
    "Calibrator": "contract",
    "Channel": "contract",
    "Coil": "contract",
    "Device": "contract",
    "GeometryDocument": "contract",
    "Session": "contract",
    "SessionError": "errors",
    "QualityLimits": "quality",
    "Fit": "solvers.fit",
    "FitStatus": "solvers.fit",
    "angle_between": "frames",
    "fit_sphere": "initial",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'megcal_core' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)


def __dir__() -> list[str]:
    return __all__
