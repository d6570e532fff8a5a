"""The team's planning child process: ``python -m groundstation.mission.teamchild`` (started
by :class:`~groundstation.mission.team.TeamWorker` with ``process=True``). It reads a
:class:`~groundstation.mission.team.TeamSpec`, builds the team's brain
(:func:`~groundstation.mission.team.build_team_brain`) and answers
:class:`~groundstation.mission.team.CarJob` jobs until its stdin ends."""

from __future__ import annotations

from groundstation.mission.brain import serve_with
from groundstation.mission.team import build_from_spec

if __name__ == "__main__":   # pragma: no cover - runs in the child process
    serve_with(build_from_spec)  # type: ignore[arg-type]
