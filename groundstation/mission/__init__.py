"""The mission executive and its drivers.

- :mod:`~groundstation.mission.executive`: the phase machine (poses, samples, discovery,
  planner, controller), driven by a clock from outside;
- :mod:`~groundstation.mission.ground`: the link's bytes <-> the executive, logged;
- :mod:`~groundstation.mission.worker`: the planning thread;
- :mod:`~groundstation.mission.lockstep`: ``simulate(...)``, a whole mission in lockstep with
  ``firmware-sim --lockstep`` on a virtual clock (``groundstation sim``);
- :mod:`~groundstation.mission.realtime`: the same mission against a live link and camera
  (``groundstation run`` and ``demo``).
"""

from __future__ import annotations

from typing import Any

__all__ = ["simulate"]


def simulate(**kwargs: Any) -> dict[str, Any]:
    """A whole mission in lockstep with the emulator; see :func:`groundstation.mission.lockstep.simulate`."""
    from groundstation.mission.lockstep import simulate as _simulate

    return _simulate(**kwargs)
