"""The planning child process of real-time missions: ``python -m groundstation.mission.child``
(started by :class:`~groundstation.mission.brain.ProcessWorker`). It reads a
:class:`~groundstation.mission.brain.BrainSpec`, builds the same brain as the lockstep driver
(:func:`~groundstation.mission.station.build_brain`) and answers jobs until its stdin ends."""

from __future__ import annotations

from groundstation.mission.brain import serve_with
from groundstation.mission.station import build_brain

if __name__ == "__main__":   # pragma: no cover - runs in the child process
    serve_with(build_brain)
