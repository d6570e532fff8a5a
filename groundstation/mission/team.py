"""Several cars, one posterior (issue 19): the team's shared brain and the lockstep driver of
a team mission (``groundstation sim --cars N``).

- :class:`TeamBrain` is a :class:`~groundstation.mission.brain.Brain` whose strategy is the
  shared :class:`~groundstation.planning.discovery.team.TeamBayes` (one posterior fed by every
  car's samples and stops, targets chosen jointly) and whose HJ planner serves every car (a
  value function depends on the target only, so the cars share its cache).
- :class:`TeamWorker` runs that brain on one worker thread; :meth:`TeamWorker.runner` gives
  each car's executive its own :class:`~groundstation.mission.contracts.JobRunner`
  (:class:`CarRunner`), which tags the car's jobs with its index (:class:`CarJob`) and hands
  back only that car's results. Each car keeps its own executive, controller, link (and its
  0.5 s failsafe), tracker and phase machine: losing one car's link or tag holds that car only.
- :func:`simulate_team` runs N ``firmware-sim --lockstep`` processes (one per car) on one
  virtual clock, keeps the cars apart (:func:`~groundstation.control.separation.
  separation_holds`), ends every car's mission when the shared posterior is settled, and
  reports the team's time, the error and the separations measured from the true poses.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from groundstation.geometry import polyline_length, polyline_prefix
from groundstation.mission.brain import Brain, BrainSpec
from groundstation.mission.contracts import (
    EstimateJob,
    EstimateResult,
    Job,
    JobResult,
    RejectJob,
    Result,
    StatsJob,
    StatsResult,
)
from groundstation.mission.worker import Worker
from groundstation.planning.discovery.team import TeamBayes, TeamSettings

__all__ = ["CarJob", "CarRunner", "TeamBrain", "TeamSpec", "TeamWorker", "build_from_spec",
           "build_team_brain", "finish_team", "first_done",
           "reserved_path", "right_of_way", "simulate_team", "team_separation", "team_starts"]


def first_done(executives: Sequence[Any], now: float) -> tuple[float, int, str] | None:
    """(now, car index, reason) of the first car whose executive is done (its decision
    settled the shared posterior), else None. A car that ended by the no-stall rule (no
    target reachable from where it stands) ends only its own mission: it stands still,
    the others carry on (unless every car has ended)."""
    stalled = None
    for i, ex in enumerate(executives):
        if str(ex.phase) == "done":
            if not ex._finish_reason.startswith("no stall"):
                return (now, i, ex._finish_reason)
            stalled = stalled or (now, i, ex._finish_reason)
    if stalled is not None and all(ex.finished for ex in executives):
        return stalled
    return None


def finish_team(executives: Sequence[Any], now: float, done: tuple[float, int, str]) -> None:
    """End every car's mission with the deciding car's reason (``done`` from
    :func:`first_done`)."""
    for ex in executives:
        ex.finish(now, f"team: car {done[1]}'s decision ({done[2]})")


def reserved_path(ex: Any, horizon_cm: float = 250.0) -> np.ndarray | None:
    """What is left of the path car ``ex`` (an executive) follows, (m, 2) cm, up to
    ``horizon_cm`` of it: the controller's path from its closest node on, the segments of
    a Reeds-Shepp plan still ahead, or a maneuver's straight remainder; None when the car
    follows nothing (it reserves its position only)."""
    from groundstation.control.controller import Mode

    ctrl = ex.ctrl
    p = ex.poses.latest
    if ctrl.mode is Mode.FOLLOW and ctrl.path is not None:
        parts = [q for q in [ctrl.path[ctrl._idx:], *(seg[:, :2] for _d, seg in ex._segments)]
                 if len(q)]
        return polyline_prefix(np.vstack(parts), horizon_cm) if parts else None
    m = ctrl._maneuver
    if ctrl.mode is Mode.MANEUVER and m is not None and p is not None:
        rest = max(0.0, m.distance - ctrl._maneuver_done_dist)
        return np.array([[p.x + m.direction * rest * math.cos(p.theta),
                          p.y + m.direction * rest * math.sin(p.theta)]])
    return None


def _straight_clear(ex: Any, d: float, direction: int) -> bool:
    """Is the straight drive of ``d`` cm in ``direction`` from car ``ex``'s pose free of
    obstacles (the controller's clearance rule: the reference point ``clearance_min`` and
    the leading bumper ``bumper_clearance`` from them)?"""
    p = ex.poses.latest
    if p is None:
        return False
    s = ex.ctrl.s
    t = np.arange(0.0, d + 1e-9, 1.0) * direction
    c, sn = math.cos(p.theta), math.sin(p.theta)
    xs, ys = p.x + t * c, p.y + t * sn
    off = direction * 0.5 * s.car_length
    ref = np.asarray(ex.ctrl.clearance(xs, ys))
    bump = np.asarray(ex.ctrl.clearance(xs + off * c, ys + off * sn))
    # with a margin: the planner plans from poses clearance_min + 0.2 cm clear
    return bool(ref.min() >= s.clearance_min + 1.0 and bump.min() >= s.bumper_clearance + 0.5)


def team_separation(cars: Sequence[Any], now: float, reservations: Any, safety_cm: float,
                    hard_cm: float) -> list[str]:
    """Each car's separation hold at ``now`` ("" = free to drive), from the cars' latest
    poses (:func:`~groundstation.control.separation.separation_blockers`) and their
    reserved paths (:func:`reserved_path`): a
    :class:`~groundstation.control.separation.Reservations` ``reservations`` says which car
    makes room for which (backs off and waits until the other has passed:
    ``Executive.give_way``; or changes target: ``Executive.retarget``). A car has
    ``index``, ``direction`` and ``station.executive``; the lockstep and the real-time team
    loops share this."""
    from groundstation.control.separation import separation_blockers
    from groundstation.mission.executive import Phase

    poses: list[tuple[float, float, float] | None] = []
    dirs: list[int] = []
    for c in cars:
        ex = c.station.executive
        p = ex.poses.latest
        poses.append(None if p is None else (p.x, p.y, p.theta))
        m = ex.ctrl._maneuver
        # a car backing off faces the way it backs, from the maneuver's first tick on
        dirs.append(m.direction if ex.phase == Phase.MANEUVER and m is not None
                    else c.direction)
    exs = [c.station.executive for c in cars]
    blockers = separation_blockers(poses, safety_cm, hard_cm, dirs)
    holds, acts = reservations.update(
        now, poses, [reserved_path(ex) for ex in exs], blockers,
        [ex._target for ex in exs], [ex.phase not in (Phase.DRIVE, Phase.PLAN) for ex in exs],
        [ex.finished for ex in exs],
        lambda i, d, dr: _straight_clear(exs[i], d, dr), dirs)
    for c, act in zip(cars, acts, strict=True):
        if act is None:
            continue
        ex = c.station.executive
        why = right_of_way(act.other)
        if act.kind == "back":
            ex.give_way(now, act.distance, act.direction, why)
        else:
            ex.retarget(now, why, act.distance, act.direction, room_for=act.other)
    out = []
    for i, j in enumerate(holds):
        if j is None:
            out.append("")
        elif reservations.waiting[i] == j and blockers[i] != j:
            out.append(f"separation: waiting for car {j} to pass")
        else:
            out.append(f"separation: car {j} in the way")
    return out


def right_of_way(keeper: int) -> str:
    """Why a car makes room (a change of target's reason): car ``keeper`` has the right of
    way. The change of target's :class:`~groundstation.mission.contracts.RejectJob` carries
    ``room_for=keeper``; :class:`TeamBrain` tells the strategy
    (:meth:`~groundstation.planning.discovery.team.TeamBayes.make_room`)."""
    return f"car {keeper} has the right of way"


@dataclass(frozen=True)
class CarJob:
    """One car's job for the team brain."""

    car: int
    job: Job
    kind: ClassVar[str] = "car"

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", self.job.kind)   # the worker's statistics by kind


@dataclass(frozen=True)
class TeamStatsJob:
    """The team's counters (stops in all, per car)."""

    kind: ClassVar[str] = "team-stats"


@dataclass(frozen=True)
class TeamStatsResult:
    stops: int
    stops_per_car: tuple[int, ...]


class TeamBrain(Brain):
    """A brain whose strategy is a :class:`TeamBayes`: :meth:`run` takes :class:`CarJob`
    and :class:`TeamStatsJob`."""

    strategy: TeamBayes

    def run(self, job: Job | CarJob | TeamStatsJob) -> Result:
        if isinstance(job, TeamStatsJob):
            st = self.strategy
            return TeamStatsResult(  # type: ignore[return-value]
                len(st.stops), tuple(st.car_stops.get(i, 0) for i in range(st.team.cars)))
        if isinstance(job, CarJob):
            self.strategy.for_car(job.car)
            if isinstance(job.job, RejectJob) and job.job.room_for is not None:
                self.strategy.make_room(job.job.room_for)   # a change of target makes room
            return super().run(job.job)
        return super().run(job)


def build_team_brain(spec: BrainSpec, team: TeamSettings) -> TeamBrain:
    """The team's brain from a :class:`~groundstation.mission.brain.BrainSpec` (as
    :func:`~groundstation.mission.station.build_brain` builds one car's, with the Bayesian
    mode shared by the team)."""
    from calibration import load_calibration
    from calibration.floormap import load_floor
    from calibration.model import SignalModel
    from groundstation.mission.station import InputError, discovery_problem
    from groundstation.planning.arena import load_arena
    from groundstation.planning.discovery import BayesSettings
    from groundstation.planning.hj import warm_up
    from groundstation.planning.planner import HJPlanner

    settings = spec.settings
    if settings.algorithm != "bayes":
        raise InputError(f"--cars {team.cars}: a team shares the Bayesian posterior; "
                         f"--algorithm {settings.algorithm} has none")
    warm_up()
    arena = dataclasses.replace(load_arena(spec.arena_path), source=None)
    model = SignalModel(load_calibration(spec.cal_path), load_floor(spec.floor_path).map)
    planner = HJPlanner(arena, settings.planner)
    start = spec.start if spec.start is not None else (arena.width / 2, arena.height / 2, 0.0)
    planner.home = (float(start[0]), float(start[1]))
    problem = discovery_problem(arena, settings, model, planner, start)
    return TeamBrain(TeamBayes(problem, BayesSettings(confirm_cm=settings.bayes_confirm), team),
                     planner)


@dataclass(frozen=True)
class TeamSpec:
    """How the team's planning child builds its brain."""

    brain: BrainSpec
    team: TeamSettings


def build_from_spec(spec: TeamSpec) -> TeamBrain:
    return build_team_brain(spec.brain, spec.team)


class TeamWorker:
    """The team's brain on one worker: a thread in this process (``brain``, lockstep) or a
    child process (``spec``: :class:`TeamSpec`, real time, so that the estimator never holds
    the control loop's GIL); one :class:`CarRunner` per car. ``brain`` is None with a child
    (the strategy lives there)."""

    worker: Any

    def __init__(self, brain: TeamBrain | None, cars: int, spec: TeamSpec | None = None
                 ) -> None:
        self.brain = brain
        if spec is not None:
            from groundstation.mission.brain import ProcessWorker
            self.worker = ProcessWorker(spec, module="groundstation.mission.teamchild")
        else:
            assert brain is not None
            self.worker = Worker(name="team-planner", brain=brain)
        self._inbox: list[list[JobResult]] = [[] for _ in range(cars)]
        self._submitted = [0] * cars
        self._collected = [0] * cars
        self._lock = threading.Lock()

    def runner(self, car: int) -> CarRunner:
        return CarRunner(self, car)

    def _submit(self, car: int, job: Job, tag: Any, urgent: bool) -> None:
        with self._lock:
            self._submitted[car] += 1
        self.worker.submit(CarJob(car, job), tag=(car, tag), urgent=urgent)

    def _poll(self, car: int) -> list[JobResult]:
        with self._lock:
            for r in self.worker.poll():
                if not isinstance(r.tag, tuple):     # the child is gone: every car hears it
                    for box in self._inbox:
                        box.append(r)
                    continue
                c, tag = r.tag
                inner = r.job.job if isinstance(r.job, CarJob) else r.job
                self._inbox[c].append(JobResult(inner, r.value, r.error, tag))
            out, self._inbox[car] = self._inbox[car], []
            self._collected[car] += len(out)
            return out

    def pending(self, car: int) -> int:
        with self._lock:
            return self._submitted[car] - self._collected[car]

    def call(self, car: int, job: Job) -> Result:
        return self.worker.call(CarJob(car, job))

    def team_stats(self) -> TeamStatsResult:
        r = self.worker.call(TeamStatsJob())
        assert isinstance(r, TeamStatsResult)
        return r

    def close(self, wait_s: float = 5.0) -> None:
        self.worker.close(wait_s)


class CarRunner:
    """One car's view of the team worker (the executive's
    :class:`~groundstation.mission.contracts.JobRunner`)."""

    def __init__(self, team: TeamWorker, car: int) -> None:
        self.team = team
        self.car = car
        #: the team worker's own statistics (shared by the cars)
        self.busy_s: dict[str, float] = team.worker.busy_s
        self.max_s: dict[str, float] = team.worker.max_s

    @property
    def name(self) -> str:
        return self.team.worker.name

    @property
    def pending(self) -> int:
        return self.team.pending(self.car)

    def submit(self, job: Job, tag: Any = None, urgent: bool = False) -> None:
        self.team._submit(self.car, job, tag, urgent)

    def poll(self) -> list[JobResult]:
        return self.team._poll(self.car)

    def wait_idle(self, timeout: float | None = None) -> bool:
        return self.team.worker.wait_idle(timeout)

    def call(self, job: Job) -> Result:
        return self.team.call(self.car, job)

    def close(self, wait_s: float = 5.0) -> None:
        """The team worker is closed by its owner, once."""


# ------------------------------------------------------------------------------ starts
def team_starts(arena: Any, start: tuple[float, float, float], n: int,
                clearance_cm: float = 18.0, spacing_cm: float = 24.0, grid_cm: float = 2.0,
                spread: bool = False) -> list[tuple[float, float, float]]:
    """Start poses (x cm, y cm, theta DEGREES) of ``n`` cars, the first at ``start``.

    Launched together (default): each next car at the free point (``clearance_cm`` from
    walls and obstacles, on a ``grid_cm`` grid) nearest to ``start`` that is at least
    ``spacing_cm`` from every start chosen before, with ``start``'s heading: the team starts
    where one car would, so what it gains is parallel measuring, not a better place.
    ``spread``: each next car at the free point farthest from the starts chosen before,
    heading to the arena's centre (a team placed around the floor). Deterministic;
    ValueError when the cars do not fit."""
    from groundstation.planning.arena import clearance_at

    out = [(float(start[0]), float(start[1]), float(start[2]))]
    if n <= 1:
        return out
    xs = np.arange(clearance_cm, arena.width - clearance_cm + 1e-9, grid_cm)
    ys = np.arange(clearance_cm, arena.height - clearance_cm + 1e-9, grid_cm)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    pts = pts[clearance_at(arena, pts) >= clearance_cm]
    if spread:
        for _ in range(n - 1):
            d = np.full(pts.shape[0], np.inf)
            for sx, sy, _t in out:
                d = np.minimum(d, np.hypot(pts[:, 0] - sx, pts[:, 1] - sy))
            k = int(np.argmax(d))
            x, y = float(pts[k, 0]), float(pts[k, 1])
            th = math.degrees(math.atan2(arena.height / 2 - y, arena.width / 2 - x))
            out.append((x, y, round(th, 1)))
        return out
    order = np.argsort(np.hypot(pts[:, 0] - start[0], pts[:, 1] - start[1]), kind="stable")
    for k in order:
        if len(out) == n:
            break
        x, y = float(pts[k, 0]), float(pts[k, 1])
        if all(math.hypot(x - sx, y - sy) >= spacing_cm for sx, sy, _ in out):
            out.append((x, y, float(start[2])))
    if len(out) < n:
        raise ValueError(f"{n} cars do not fit {spacing_cm} cm apart in the free space")
    return out


# ---------------------------------------------------------------------------- lockstep
@dataclass
class _Car:
    index: int
    station: Any
    link: Any
    car_end: Any
    sim: Any
    frames: Any
    log: Any = None
    tx: bytes = b""
    truth: tuple[float, float, float] | None = None
    truth_pts: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    collisions: int = 0
    min_clear: float = math.inf
    lost_frames: int = 0
    stopping: int = 0
    direction: int = 0
    hold_s: float = 0.0


def simulate_team(*, arena: str | Path, source: tuple[float, float],
                  starts: Sequence[tuple[float, float, float]], strength: float = 1.0,
                  seed: int = 0, work: str | Path | None = None, testbed: str | Path | None = None,
                  settings: Any = None, team: TeamSettings | None = None,
                  say: Callable[[str], None] = print, cache: str | Path | None = None,
                  frame_every: int = 1, emulator_args: list[str] | None = None,
                  safety_cm: float = 20.0, hard_cm: float = 10.0,
                  log_path: str | Path | None = None, cross_window_cm: float = 60.0
                  ) -> dict[str, Any]:
    """One team mission in lockstep: ``len(starts)`` cars (x cm, y cm, theta degrees each),
    one ``firmware-sim --lockstep`` per car, one shared posterior. Returns the result dict:
    ``cars``, ``phase`` (done when the shared posterior was settled), ``estimate``,
    ``error_cm``, ``travel_s`` (the team's mission time, s: from the first command to the
    decision that ended it), ``collisions`` (with obstacles, from the emulators, plus contacts
    between car bodies from the true poses), ``car_contacts``, ``min_separation_cm``,
    ``min_clearance_cm``, ``stops``, ``travel_cm`` (all cars), ``per_car`` (with each car's
    ``separation_hold_s``: virtual s held for another car), ``yields`` (each back-off or
    change of target of :class:`~groundstation.control.separation.Reservations`: t, car,
    kind, for which car), ``success``.

    ``cross_window_cm``: a car whose new leg crosses another car's reserved path where
    the two would be within this much of the same distance along their paths changes
    target at once (:meth:`~groundstation.control.separation.Reservations.crosses`; 0:
    off).

    ``log_path``: one MCAP log of the whole team, each car's channels under ``/car<id>``
    (car ids 1..N: :class:`~groundstation.io.log.CarLog`) and the result on
    ``/team/summary``."""
    from groundstation.clock import VirtualClock
    from groundstation.control.separation import bodies_overlap, min_separation
    from groundstation.mission.lockstep import (
        _LOCKSTEP_IDS,
        DEFAULT_TESTBED,
        STEPS_PER_S,
        SUCCESS_CM,
        _adc_args,
        render_floor,
    )
    from groundstation.mission.station import InputError, MissionSettings, build_station
    from groundstation.planning.arena import clearance_at, load_arena
    from groundstation.sim.emucal import emulator_calibration
    from groundstation.sim.lockstep import LockstepClient
    from groundstation.vision.sources import FrameStats
    from groundstation.vision.testbed import load_testbed
    from protocol.transports import open_transport

    wall0 = time.perf_counter()
    n = len(starts)
    team = team or TeamSettings(cars=n)
    if team.cars != n:
        team = dataclasses.replace(team, cars=n)
    testbed = testbed or DEFAULT_TESTBED
    st_settings = settings or MissionSettings(algorithm="bayes")
    true_arena = load_arena(arena)
    if not (0 <= source[0] <= true_arena.width and 0 <= source[1] <= true_arena.height):
        raise InputError(f"--source {source[0]},{source[1]}: outside the arena")
    if clearance_at(true_arena, np.array([source]))[0] <= 0:
        raise InputError(f"--source {source[0]},{source[1]}: inside an obstacle of {arena}")
    tb = load_testbed(testbed)
    tmp: tempfile.TemporaryDirectory[str] | None = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="gs-team-")
        work_dir = Path(tmp.name)
    else:
        work_dir = Path(work)
        work_dir.mkdir(parents=True, exist_ok=True)
    cache_dir = Path(cache) if cache is not None else Path(tempfile.gettempdir()) / "gs-cache"
    cars: list[_Car] = []
    tw: TeamWorker | None = None
    log: Any = None
    try:
        floor = render_floor(arena, source, strength, work_dir / "floor")
        extra = list(emulator_args or [])
        cal = emulator_calibration(cache_dir, testbed, emulator_args=_adc_args(extra), say=say)
        clock = VirtualClock()
        if log_path is not None:
            from groundstation.io.log import LogWriter
            from groundstation.mission.lockstep import mission_metadata
            md = mission_metadata(mode="sim-team", algorithm="bayes", arena=arena, floor=floor,
                                  calibration=cal, testbed=testbed, start=starts[0],
                                  source=source)
            md["team_starts"] = json.dumps([list(s) for s in starts])
            log = LogWriter(log_path, clock, metadata=md)
        x0, y0, th0 = starts[0]
        car_settings = st_settings.for_car(tb.car)
        spec = BrainSpec(str(arena), str(floor), str(cal), (x0, y0, math.radians(th0)),
                         car_settings)
        tw = TeamWorker(build_team_brain(spec, team), n)
        for i, (x, y, th) in enumerate(starts):
            def car_say(s: str, i: int = i) -> None:
                say(f"car {i} {s}")
            from groundstation.io.log import CarLog
            car_log = None if log is None else CarLog(log, i + 1)
            station = build_station(arena_path=arena, floor_path=floor, cal_path=cal,
                                    testbed_path=testbed, start=(x, y, math.radians(th)),
                                    settings=st_settings, say=car_say, worker=tw.runner(i),
                                    log=car_log)
            url = f"memory://team-{id(station):x}-{next(_LOCKSTEP_IDS)}"
            car_end = open_transport(url, role="car")
            from groundstation.mission.ground import LinkSide
            link = LinkSide(station.executive, url, clock, log=car_log)
            args = ["--arena", str(arena), "--floor", str(floor), "--testbed", str(testbed),
                    "--start", f"{x},{y},{th}", "--seed", str(seed * 101 + i), *extra]
            sim = LockstepClient(args)
            cars.append(_Car(i, station, link, car_end, sim, FrameStats(car_log), car_log))
            cars[-1].tx = car_end.read(0.0)
        view = None
        if log is not None:     # the view's channels in the log: replay --view draws every car
            from groundstation.view import ViewConfig
            from groundstation.view.team import TeamLogView
            view = TeamLogView(log, clock, ViewConfig(
                arena=cars[0].station.arena, car_length=tb.car.length,
                car_width=2 * tb.car.half_width, algorithm="bayes", h=st_settings.discovery_h,
                source=(float(source[0]), float(source[1]))))
        result = _run_team(cars, tw, clock, frame_every, STEPS_PER_S, tb, safety_cm, hard_cm,
                           bodies_overlap, min_separation, clearance_at, true_arena,
                           cross_window_cm, view)
        est = result["estimate"]
        result["error_cm"] = float(math.hypot(est[0] - source[0], est[1] - source[1]))
        result["travel_cm"] = float(sum(polyline_length(c.truth_pts) for c in cars))
        if log is not None:
            log.register("/team/summary", {"title": "groundstation.TeamSummary",
                                           "type": "object", "additionalProperties": True})
            log.write("/team/summary", result)
    finally:
        if log is not None:
            log.close()
        for c in cars:
            c.sim.close()
            c.link.close()
            c.car_end.close()
        if tw is not None:
            tw.close()
        if tmp is not None:
            tmp.cleanup()
    result["source"] = [float(source[0]), float(source[1])]
    result["starts"] = [list(s) for s in starts]
    result["success"] = bool(result["phase"] == "done" and result["error_cm"] <= SUCCESS_CM
                             and result["collisions"] == 0)
    result["wall_s"] = time.perf_counter() - wall0
    result["seed"] = seed
    return result


def _run_team(cars: list[_Car], tw: TeamWorker, clock: Any, frame_every: int, steps_per_s: int,
              tb: Any, safety_cm: float, hard_cm: float, bodies_overlap: Any, min_separation: Any, clearance_at: Any,
              true_arena: Any, cross_window_cm: float = 0.0,
              view: Any = None) -> dict[str, Any]:
    import cv2

    from groundstation.control.separation import Reservations

    give_way = Reservations(len(cars), safety_cm, cross_window_cm=cross_window_cm)
    k = 0
    t_prev = 0
    min_sep = math.inf
    contacts = 0
    touching: set[tuple[int, int]] = set()
    team_done: tuple[float, int, str] | None = None
    length, half_width = tb.car.length, tb.car.half_width
    while True:
        k += 1
        t_next = round(k * 1000 / steps_per_s)
        want_frame = (k % frame_every) == 0
        now = clock.monotonic()
        for c in cars:
            st = c.sim.step(t_next - t_prev, c.tx, frame=want_frame, truth=True)
            now = st.t_ms / 1000.0
            if st.truth is not None:
                tr = st.truth
                c.truth = (float(tr["x"]), float(tr["y"]), math.radians(float(tr["theta_deg"])))
                c.truth_pts.append((c.truth[0], c.truth[1]))
                cl = float(clearance_at(true_arena, np.array([[tr["x"], tr["y"]]]))[0])
                c.min_clear = min(c.min_clear, cl)
                c.collisions = int(tr["collisions"])
            ex = c.station.executive
            if st.jpeg:
                img = cv2.imdecode(np.frombuffer(st.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
                if img is not None:
                    t_cap = now if st.frame_t_ms is None else st.frame_t_ms / 1000.0
                    ex.pose_latency = c.frames.arrived(now, t_cap, st.frame_n)
                    res = c.station.tracker.process(img, t_cap)
                    if c.log is not None:
                        c.log.log_track(res)
                    if res.pose is not None:
                        ex.on_pose(res.pose)
                    else:
                        c.lost_frames += 1
            if st.radio:
                c.car_end.write(st.radio)
        t_prev = t_next
        if now > clock.monotonic():
            clock.jump_to(now)
        truths = [c.truth for c in cars if c.truth is not None]
        if len(truths) == len(cars):
            min_sep = min(min_sep, min_separation(truths))
            for a in range(len(cars)):
                for b in range(a + 1, len(cars)):
                    ta, tb_ = cars[a].truth, cars[b].truth
                    assert ta is not None and tb_ is not None
                    hit = bodies_overlap(ta, tb_, length, half_width)
                    if hit and (a, b) not in touching:
                        contacts += 1
                        touching.add((a, b))
                    elif not hit:
                        touching.discard((a, b))
        for c in cars:
            c.link.poll(0.0)
        tw.worker.wait_idle()
        if team_done is None:
            team_done = first_done([c.station.executive for c in cars], now)
        if team_done is not None:
            finish_team([c.station.executive for c in cars], now, team_done)
        holds = team_separation(cars, now, give_way, safety_cm, hard_cm)
        for c in cars:
            ex = c.station.executive
            if holds[c.index] and not ex.finished:
                c.hold_s += 1.0 / steps_per_s
            if ex.finished:
                c.stopping += 1
                c.link.command(0.0, 0.0)
                c.tx = c.car_end.read(0.0)
                continue
            kc, vc = ex.tick(now, link_ok=c.link.healthy, car_hold=holds[c.index])
            if vc != 0.0:      # held at 0: the way it was going
                c.direction = 1 if vc > 0 else -1
            ex.record.commands += 1
            tw.worker.wait_idle()
            c.link.command(kc, vc)
            c.tx = c.car_end.read(0.0)
        if view is not None:
            view.update(now, [c.station.executive for c in cars],
                        [c.link.link.snapshot() for c in cars],
                        "done" if team_done is not None else "running")
        if all(c.stopping > steps_per_s // 2 for c in cars):
            break
    finals = [c.sim.quit() for c in cars]
    per_car = []
    for c, fin in zip(cars, finals, strict=True):
        c.collisions = int(fin.get("collisions", c.collisions))
        s = c.station.executive.summary()
        per_car.append({
            "car": c.index, "phase": s["phase"], "stops": s["stops"],
            "travel_cm": polyline_length(c.truth_pts), "collisions": c.collisions,
            "min_clearance_cm": c.min_clear if math.isfinite(c.min_clear) else None,
            "holds": s["holds"], "separation_hold_s": round(c.hold_s, 3),
            "tracker_lost_frames": c.lost_frames,
            "error": s["error"]})
    est_r = tw.call(0, EstimateJob())
    assert isinstance(est_r, EstimateResult)
    est = est_r.estimate
    stats = tw.call(0, StatsJob())
    assert isinstance(stats, StatsResult)
    t0s = [c.station.executive.t0 for c in cars if c.station.executive.t0 is not None]
    t_first = min(t0s) if t0s else 0.0
    t_end = team_done[0] if team_done is not None else t_prev / 1000.0
    phases = {p["phase"] for p in per_car}
    phase = "done" if team_done is not None else ("failed" if "failed" in phases else
                                                  "unfinished")
    obstacle_hits = sum(c.collisions for c in cars)
    ts = tw.team_stats()
    return {
        "cars": len(cars),
        "phase": phase,
        "finish_reason": "" if team_done is None else team_done[2],
        "finished_by": None if team_done is None else team_done[1],
        "estimate": [float(est.position[0]), float(est.position[1])],
        "strength_estimate": float(est.strength),
        "region_area_cm2": float(est.region_area),
        "stops": ts.stops,
        "stops_per_car": list(ts.stops_per_car),
        "travel_s": float(t_end - t_first),
        "collisions": obstacle_hits + contacts,
        "obstacle_collisions": obstacle_hits,
        "car_contacts": contacts,
        "min_separation_cm": float(min_sep) if math.isfinite(min_sep) else None,
        "min_clearance_cm": min((p["min_clearance_cm"] for p in per_car
                                 if p["min_clearance_cm"] is not None), default=None),
        "hj_solves": stats.hj_solves,
        "yields": [{"t": t, "car": car, "kind": kind, "for": other}
                   for t, car, kind, other in give_way.log],
        "virtual_s": t_prev / 1000.0,
        "per_car": per_car,
    }



