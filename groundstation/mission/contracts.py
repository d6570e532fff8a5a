"""The values that cross the mission's boundaries, all frozen and picklable:

- the jobs the executive submits to the planning worker and their results (one dataclass
  each; :class:`~groundstation.mission.brain.Brain` runs them, in this process or a child);
- the executive's phases and the transitions allowed between them;
- what a finished mission hands to whoever writes its report (the commands, the scorecard),
  so that the mission never imports the evaluation layer above it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from groundstation.planning.arena import Arena
from groundstation.planning.discovery.api import Decision, Estimate
from groundstation.planning.planner import PathPlan

__all__ = [
    "TRANSITIONS",
    "DecisionResult",
    "EstimateJob",
    "EstimateResult",
    "ExtractJob",
    "ExtractResult",
    "FirstJob",
    "Job",
    "JobResult",
    "JobRunner",
    "MissionRecord",
    "MissionReport",
    "Phase",
    "PhaseError",
    "PlacedSample",
    "PlanJob",
    "PlanResult",
    "RejectJob",
    "Reporter",
    "Result",
    "SamplesJob",
    "SamplesResult",
    "StatsJob",
    "StatsResult",
    "StopJob",
    "StopRecord",
    "XYTheta",
]


# ----------------------------------------------------------------------------- records
@dataclass(frozen=True)
class StopRecord:
    index: int
    t: float
    x: float
    y: float
    u: float
    sigma: float
    n: int
    saturated: float
    adc: float
    decision: str
    target: tuple[float, float] | None
    #: why the car measured here: the reason of the decision that led to this stop
    reason: str = ""


@dataclass
class MissionRecord:
    """Everything the report needs, appended as the mission runs."""

    path: list[tuple[float, float, float, float]] = field(default_factory=list)   # t, x, y, th
    samples: list[tuple[float, float, float, float, float, bool]] = field(default_factory=list)
    stops: list[StopRecord] = field(default_factory=list)
    replans: list[tuple[float, float, float, str]] = field(default_factory=list)  # t, x, y, why
    targets: list[tuple[float, float]] = field(default_factory=list)
    planned: list[np.ndarray] = field(default_factory=list)
    holds: list[tuple[float, str]] = field(default_factory=list)
    phases: list[tuple[float, str]] = field(default_factory=list)
    #: targets the mission could not use (no-stall rule): t, x, y, why
    rejected: list[tuple[float, float, float, str]] = field(default_factory=list)
    commands: int = 0
    min_clearance: float = math.inf


@dataclass(frozen=True)
class MissionReport:
    """A mission's outcome as the report draws it: ``summary`` (the JSON-able result dict),
    the ``record`` of poses, samples and stops, the ``arena`` the ground station saw, the
    final ``estimate``, the true ``source`` (x, y cm) when known and the discovery grid
    ``h_field`` (cm)."""

    summary: dict[str, Any]
    record: MissionRecord
    arena: Arena
    estimate: Estimate | None = None
    source: Sequence[float] | None = None
    h_field: float = 1.0


#: Called with the report of a finished mission (e.g. ``eval.report.write_mission_report``).
Reporter = Callable[[MissionReport], object]


# ------------------------------------------------------------------------------ phases
class Phase(enum.StrEnum):
    """The executive's phases (the values are what logs, records and summaries show)."""

    WAIT_POSE = "wait-pose"
    DECIDE = "decide"
    PLAN = "plan"
    DRIVE = "drive"
    MANEUVER = "maneuver"
    DWELL = "dwell"
    DONE = "done"
    FAILED = "failed"


#: The phases each phase may go to. Every phase may fail (time limit, a job's error); the
#: legs (plan, drive, maneuver) may also end mid-way when the strategy finds the source or
#: picks a new target from a sample job; ``done`` only fails when a late job raises.
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    Phase.WAIT_POSE: frozenset({Phase.DECIDE, Phase.FAILED}),
    Phase.DECIDE: frozenset({Phase.DONE, Phase.PLAN, Phase.MANEUVER, Phase.DWELL,
                             Phase.FAILED}),
    Phase.PLAN: frozenset({Phase.DRIVE, Phase.MANEUVER, Phase.DWELL, Phase.DONE,
                           Phase.FAILED}),
    Phase.DRIVE: frozenset({Phase.DWELL, Phase.DONE, Phase.PLAN, Phase.MANEUVER,
                            Phase.FAILED}),
    Phase.MANEUVER: frozenset({Phase.PLAN, Phase.DWELL, Phase.DONE, Phase.FAILED}),
    Phase.DWELL: frozenset({Phase.DECIDE, Phase.FAILED}),
    Phase.DONE: frozenset({Phase.FAILED}),
    Phase.FAILED: frozenset(),
}


class PhaseError(RuntimeError):
    """A transition the table does not allow: a bug in the executive, never an input."""


# -------------------------------------------------------------------------------- jobs
#: A pose as the strategies and the planner take it: x cm, y cm, theta rad.
XYTheta = tuple[float, float, float]
#: One calibrated sample placed at the sensor: x cm, y cm, u, sigma_u, saturated, t s.
PlacedSample = tuple[float, float, float, float, bool, float]


@dataclass(frozen=True)
class FirstJob:
    """The strategy's first decision from the first pose."""

    pose: XYTheta
    kind: ClassVar[str] = "first"


@dataclass(frozen=True)
class SamplesJob:
    """Samples taken while the car moved, in time order."""

    batch: tuple[PlacedSample, ...]
    kind: ClassVar[str] = "sample"


@dataclass(frozen=True)
class StopJob:
    """The averaged measurement of a stop at (x, y) cm; ``pose`` the car's pose there."""

    x: float
    y: float
    u: float
    sigma: float
    saturated: bool
    n: int
    pose: XYTheta | None
    kind: ClassVar[str] = "stop"


@dataclass(frozen=True)
class PlanJob:
    """Solve (or fetch) the value function of ``target`` and the path from ``pose``; when none
    exists, the reverse back-off whose swept points keep ``clearance_min`` cm."""

    target: tuple[float, float]
    pose: XYTheta | None
    clearance_min: float
    kind: ClassVar[str] = "plan"


@dataclass(frozen=True)
class ExtractJob:
    """The path to the (prepared) ``target`` again, from ``pose``."""

    target: tuple[float, float]
    pose: XYTheta
    kind: ClassVar[str] = "extract"


@dataclass(frozen=True)
class RejectJob:
    """The last decision cannot be carried out at ``point`` (x, y cm; ``why`` says why: the
    target is unreachable, or a stop there would repeat earlier ones): the strategy's
    next-best decision (``Strategy.reject_target``; the no-stall rule). ``room_for``: a
    team's change of target that makes room for that car (it has the right of way; the team
    strategy keeps the next choice clear of its way), None otherwise."""

    point: tuple[float, float]
    why: str
    repeat: bool = False
    room_for: int | None = None
    kind: ClassVar[str] = "reject"


@dataclass(frozen=True)
class EstimateJob:
    """The strategy's current estimate."""

    kind: ClassVar[str] = "estimate"


@dataclass(frozen=True)
class StatsJob:
    """The planner's counters."""

    kind: ClassVar[str] = "stats"


Job = (FirstJob | SamplesJob | StopJob | PlanJob | ExtractJob | RejectJob | EstimateJob
       | StatsJob)


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class DecisionResult:
    """What a first, stop or sample job decided (a sample job only when the strategy found
    the source mid-leg) and the estimate after it."""

    decision: Decision
    estimate: Estimate
    #: the decisions the brain handed back to the strategy before this one because their
    #: stop would have repeated earlier ones (the no-stall rule): (point, why) each
    rejected: tuple[tuple[tuple[float, float], str], ...] = ()


@dataclass(frozen=True)
class SamplesResult:
    """A samples job's answer: ``found`` when one of its samples made the strategy done."""

    found: DecisionResult | None


@dataclass(frozen=True)
class PlanResult:
    """``plan`` None when the target is unreachable from the pose (or would trap the car);
    ``backoff`` (curvature 1/cm, distance cm) the reverse to try first, if any."""

    target: tuple[float, float]
    plan: PathPlan | None
    backoff: tuple[float, float] | None


@dataclass(frozen=True)
class ExtractResult:
    plan: PathPlan | None


@dataclass(frozen=True)
class EstimateResult:
    estimate: Estimate


@dataclass(frozen=True)
class StatsResult:
    hj_solves: int
    hj_solve_s: float


Result = DecisionResult | SamplesResult | PlanResult | ExtractResult | EstimateResult | StatsResult


@dataclass(frozen=True)
class JobResult:
    """A finished job: its ``value``, or the ``error`` it raised; ``tag`` as submitted.
    ``job`` is None only for the error that reports a planning process gone."""

    job: Job | None
    value: Result | None
    error: BaseException | None = None
    tag: Any = None

    @property
    def kind(self) -> str:
        return "brain" if self.job is None else self.job.kind


class JobRunner(Protocol):
    """What the executive needs of a worker (:class:`~groundstation.mission.worker.Worker`
    in this process, :class:`~groundstation.mission.brain.ProcessWorker` in a child)."""

    busy_s: dict[str, float]
    max_s: dict[str, float]

    @property
    def name(self) -> str: ...

    @property
    def pending(self) -> int: ...

    def submit(self, job: Job, tag: Any = None, urgent: bool = False) -> None: ...

    def poll(self) -> list[JobResult]: ...

    def wait_idle(self, timeout: float | None = None) -> bool: ...

    def call(self, job: Job) -> Result: ...

    def close(self, wait_s: float = 5.0) -> None: ...
