"""``station.toml``: the ground station's own settings for a testbed (speeds, clearances,
dwell, the camera's delay, discovery), instead of constants in code. What belongs to the car
(turning radius, top speed, the planner's inflation and the controller's minimum clearance,
the sensor's offset) is in ``testbed.toml`` ``[car]``.

Every field is optional; a missing one keeps the default of :class:`MissionSettings` (and of
:class:`~groundstation.control.controller.ControllerSettings` and
:class:`~groundstation.planning.planner.PlannerSettings`). Unknown tables or fields, wrong
types and values out of range are errors naming the file and the field (``drive.speed``).
``groundstation run`` / ``demo`` / ``sim`` take it with ``--station FILE``; the file's text is
copied into the MCAP log's metadata (``station_toml``). Documented in ``docs/testbed.md``::

    format = 1
    [drive]
    speed = 10.0            # cm/s, cruise speed on a leg (<= testbed [car] max_speed)
    maneuver_speed = 6.0    # cm/s, the short reversing manoeuvres
    dwell = 1.0             # s, standing still to measure at each stop
    settle = 0.3            # s, waited after stopping before the dwell starts
    [clearance]
    targets = 7.0           # cm, targets kept this far from obstacles and walls (>= the
                            # planner's inflation, testbed.toml [car] inflation)
    [camera]
    latency = 0.045         # s, exposure to arrival of a frame; poses are dated back by it
                            # (default: the measured one, else 45 ms)
    [discovery]
    algorithm = "bayes"     # reciprocity | gradient | bayes | bayes-multi
    gradient_preset = "paper"   # Algorithm 2's settings: paper | fast | fit (docs/discovery.md)
    bayes_confirm = 0.0     # cm, Bayesian mode: end mid-leg only once a sample came this close
                            # to the estimate (0: off; 6 fixes a saturated-top early stop
                            # at one stop more, docs/discovery.md)
    grid = 1.0              # cm, the strategies' Poisson grid
    strength = 1.0          # the source strength the strategies assume
    max_time = 600.0        # s, mission time limit
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundstation.errors import InputError
from groundstation.mission.station import MissionSettings

__all__ = ["ALGORITHMS", "StationConfig", "StationError", "load_station"]

ALGORITHMS = ("reciprocity", "gradient", "bayes", "bayes-multi")
#: Algorithm 2's named settings (``GradientSettings.preset``)
GRADIENT_PRESETS = ("paper", "fast", "fit")

#: table -> field -> (kind, low, high, low_inclusive): "float" fields are finite numbers in
#: [low, high] (or (low, high] when not low_inclusive); "str" fields are one of _CHOICES
_FIELDS: dict[str, dict[str, tuple[str, float, float, bool]]] = {
    "drive": {"speed": ("float", 0.0, 100.0, False),
              "maneuver_speed": ("float", 0.0, 100.0, False),
              "dwell": ("float", 0.0, 60.0, False),
              "settle": ("float", 0.0, 10.0, True)},
    "clearance": {"targets": ("float", 0.0, 50.0, True)},
    "camera": {"latency": ("float", 0.0, 2.0, True)},
    "discovery": {"algorithm": ("str", 0, 0, True),
                  "gradient_preset": ("str", 0, 0, True),
                  "bayes_confirm": ("float", 0.0, 100.0, True),
                  "grid": ("float", 0.25, 10.0, True),
                  "strength": ("float", 0.0, 1e6, False),
                  "max_time": ("float", 0.0, 86400.0, False)},
}


#: the values a "str" field may take
_CHOICES: dict[str, tuple[str, ...]] = {"algorithm": ALGORITHMS,
                                        "gradient_preset": GRADIENT_PRESETS}


class StationError(InputError):
    """A ``station.toml`` that cannot be used (one line naming the file and the field)."""


@dataclass(frozen=True)
class StationConfig:
    """What a ``station.toml`` says, resolved against the defaults.

    Attributes:
        settings: the mission's settings (drive, clearances, discovery).
        camera_latency_s: a camera frame's exposure-to-arrival delay, wall s (None: not in
            the file; the driver's default, measured by ``groundstation camera-latency``).
        text: the file's text ("" when no file was given), for the log.
        path: the file (None: defaults).
    """

    settings: MissionSettings = field(default_factory=MissionSettings)
    camera_latency_s: float | None = None
    text: str = ""
    path: str | None = None


def _check(path: str, table: str, name: str, v: Any) -> Any:
    kind, lo, hi, lo_incl = _FIELDS[table][name]
    where = f"{path}: field '{table}.{name}'"
    if kind == "str":
        if v not in _CHOICES[name]:
            raise StationError(f"{where} must be one of {', '.join(_CHOICES[name])}, got {v!r}")
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise StationError(f"{where} must be a finite number, got {v!r}")
    if not ((v >= lo if lo_incl else v > lo) and v <= hi):
        lo_s = "[" if lo_incl else "("
        raise StationError(f"{where} must be in {lo_s}{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def load_station(path: str | Path | None, *, max_speed: float | None = None,
                 inflation: float | None = None,
                 base: MissionSettings | None = None) -> StationConfig:
    """Read and validate ``path`` (None: the defaults). ``max_speed`` (cm/s) and
    ``inflation`` (cm), the testbed's ``[car]`` values, bound ``drive.speed`` and
    ``clearance.targets``; ``base`` are the settings the file's fields replace (default
    :class:`MissionSettings`)."""
    settings = base or MissionSettings()
    if path is None:
        return StationConfig(settings=settings)
    p = str(path)
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise StationError(f"{p}: cannot read ({exc.strerror or exc})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise StationError(f"{p}: not valid TOML: {exc}") from None
    if doc.get("format", 1) != 1:
        raise StationError(f"{p}: field 'format' must be 1, got {doc.get('format')!r}")
    vals: dict[str, dict[str, Any]] = {}
    for table, body in doc.items():
        if table == "format":
            continue
        if table not in _FIELDS:
            raise StationError(f"{p}: unknown table '{table}' (known: {', '.join(_FIELDS)})")
        if not isinstance(body, dict):
            raise StationError(f"{p}: field '{table}' must be a table")
        for name, v in body.items():
            if name not in _FIELDS[table]:
                raise StationError(f"{p}: unknown field '{table}.{name}' (known: "
                                   f"{', '.join(_FIELDS[table])})")
            vals.setdefault(table, {})[name] = _check(p, table, name, v)
    drive = vals.get("drive", {})
    clear = vals.get("clearance", {})
    disc = vals.get("discovery", {})
    if max_speed is not None:
        for name in ("speed", "maneuver_speed"):
            if name in drive and drive[name] > max_speed:
                raise StationError(f"{p}: field 'drive.{name}' = {drive[name]:g} cm/s is above "
                                   f"the car's max_speed {max_speed:g} cm/s (testbed.toml)")
    ctrl = dataclasses.replace(
        settings.controller,
        **{k: drive[k] for k in ("speed", "maneuver_speed", "dwell", "settle") if k in drive})
    new = dataclasses.replace(
        settings, controller=ctrl,
        **({"target_clearance": clear["targets"]} if "targets" in clear else {}),
        **({"algorithm": disc["algorithm"]} if "algorithm" in disc else {}),
        **({"gradient_preset": disc["gradient_preset"]} if "gradient_preset" in disc else {}),
        **({"bayes_confirm": disc["bayes_confirm"]} if "bayes_confirm" in disc else {}),
        **({"discovery_h": disc["grid"]} if "grid" in disc else {}),
        **({"strength": disc["strength"]} if "strength" in disc else {}),
        **({"max_time": disc["max_time"]} if "max_time" in disc else {}))
    infl = new.planner.inflation if inflation is None else inflation
    if "targets" in clear and new.target_clearance < infl:
        raise StationError(f"{p}: field 'clearance.targets' ({new.target_clearance:g} cm) must "
                           f"be >= the planner's inflation ({infl:g} cm, testbed.toml [car]): "
                           "a target the planner cannot reach")
    latency = vals.get("camera", {}).get("latency")
    return StationConfig(settings=new, camera_latency_s=None if latency is None else
                         float(latency), text=text, path=p)
