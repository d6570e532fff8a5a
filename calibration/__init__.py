"""The sensor's ADC curve: fit, apply, the ``cal.toml`` file format and the ``calibrate`` CLI.

Public API (see docs/calibration.md)::

    from calibration import Calibration, SignalModel, load_calibration, save_calibration
    from calibration import fit_calibration, read_samples, CalibrationError
    from calibration.floormap import FloorMap, load_floor

The names are imported lazily, so that ``import calibration.floormap`` stays light (no scipy).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the real types for mypy; at run time they come from __getattr__
    from calibration.calfile import load_calibration, save_calibration
    from calibration.errors import CalibrationError
    from calibration.model import Calibration, PatchStat, SignalModel, fit_calibration
    from calibration.samples import Samples, read_samples

_EXPORTS = {
    "Calibration": "calibration.model",
    "PatchStat": "calibration.model",
    "SignalModel": "calibration.model",
    "fit_calibration": "calibration.model",
    "load_calibration": "calibration.calfile",
    "save_calibration": "calibration.calfile",
    "CalibrationError": "calibration.errors",
    "Samples": "calibration.samples",
    "read_samples": "calibration.samples",
}

__all__ = [
    "Calibration",
    "CalibrationError",
    "PatchStat",
    "Samples",
    "SignalModel",
    "fit_calibration",
    "load_calibration",
    "read_samples",
    "save_calibration",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'calibration' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
