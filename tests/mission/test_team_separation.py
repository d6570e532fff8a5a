"""Two cars that meet head-on, end to end on a virtual clock: two real executives (each its
own controller, worker and brain), the team loop's :func:`~groundstation.mission.team.
team_separation` with its :class:`~groundstation.control.separation.Reservations`; the fakes
are the cars (unicycles with a speed lag), their sensors and a straight-line planner, as in
``test_executive.py``. The old rule (both cars backed off 12 cm and planned the same leg
again) repeated this meeting until the time limit."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from groundstation.control.controller import Controller, ControllerSettings
from groundstation.control.separation import Reservations, bodies_overlap, min_separation
from groundstation.geometry import ClearanceMap, Pose, arc_points
from groundstation.mission.brain import Brain
from groundstation.mission.executive import Executive
from groundstation.mission.team import team_separation
from groundstation.mission.worker import Worker
from groundstation.planning.arena import Arena, free_mask
from groundstation.planning.discovery import Decision, Estimate
from tests.mission.test_executive import LinearSensor, OpenFloorPlanner

H = 2.0
DT = 0.1


class Route:
    """Drives to ``target``; when that is handed back (a change of target), to ``instead``;
    done after the stop there."""

    name = "route"

    def __init__(self, target: tuple[float, float], instead: tuple[float, float]) -> None:
        self.target, self.instead = target, instead
        self.stops = 0
        self.rejected: list[tuple[float, float]] = []

    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        return Decision(done=False, target=self.target, reason="the route")

    def observe_pose(self, pose: tuple[float, float, float]) -> None:
        pass

    def observe_stop(self, x: float, y: float, u: float, sigma: float, saturated: bool,
                     n: int) -> Decision:
        self.stops += 1
        return Decision(done=True, reason="measured there")

    def observe_sample(self, x: float, y: float, u: float, sigma: float, saturated: bool,
                       t: float) -> Decision | None:
        return None

    def estimate(self) -> Estimate:
        return Estimate(position=self.target, strength=1.0, region_area=1.0, stops=self.stops,
                        samples_used=0)

    def reject_target(self, point: tuple[float, float], why: str, repeat: bool = False
                      ) -> Decision:
        self.rejected.append(point)
        return Decision(done=False, target=self.instead, reason=f"instead: {why}")


@dataclass
class _Station:
    executive: Executive


@dataclass
class _TeamCar:
    index: int
    station: _Station
    direction: int = 0


def _say(lines: list[str], i: int) -> Callable[[str], None]:
    return lambda s: lines.append(f"car {i} {s}")


def test_two_cars_meeting_head_on_make_room_once_and_both_end_done() -> None:
    arena = Arena(name="open", size=(140.0, 140.0))
    clearance = ClearanceMap.from_free_mask(free_mask(arena, H), H)
    starts = [(20.0, 70.0, 0.0), (120.0, 71.0, math.pi)]
    routes = [Route((125.0, 70.0), (20.0, 120.0)), Route((15.0, 71.0), (70.0, 125.0))]
    cars: list[_TeamCar] = []
    workers: list[Worker] = []
    lines: list[str] = []
    for i, r in enumerate(routes):
        w = Worker(brain=Brain(r, OpenFloorPlanner()))
        workers.append(w)
        ex = Executive(controller=Controller(ControllerSettings(dwell=0.5), clearance),
                       model=LinearSensor(), worker=w, max_time=120.0, clearance=clearance,
                       say=_say(lines, i))
        cars.append(_TeamCar(i, _Station(ex)))
    res = Reservations(2, 20.0)
    state = [[*s, 0.0] for s in starts]          # x, y, theta, actual speed
    cmd = [(0.0, 0.0), (0.0, 0.0)]
    sep, contact, t = math.inf, False, 0.0
    try:
        while not all(c.station.executive.finished for c in cars) and t < 120.0:
            t += DT
            for c, st, (k, v) in zip(cars, state, cmd, strict=True):
                st[3] += (v - st[3]) * min(1.0, DT / 0.1)
                p = arc_points(st[0], st[1], st[2], k, st[3] * DT, step=0.2)[-1]
                st[0], st[1], st[2] = float(p[0]), float(p[1]), st[2] + k * st[3] * DT
                c.station.executive.on_pose(Pose(x=st[0], y=st[1], theta=st[2], t=t))
                c.station.executive.on_adc(t, [100], DT)
            poses = [(s[0], s[1], s[2]) for s in state]
            sep = min(sep, min_separation(poses))
            contact |= bodies_overlap(poses[0], poses[1], 7.0, 1.9)
            for w in workers:
                w.wait_idle(60.0)
            holds = team_separation(cars, t, res, 20.0, 10.0)
            for c in cars:
                k, v = c.station.executive.tick(t, car_hold=holds[c.index])
                if v != 0.0:
                    c.direction = 1 if v > 0 else -1
                cmd[c.index] = (k, v)
    finally:
        for w in workers:
            w.close()
    log = "\n".join(lines)
    assert [str(c.station.executive.phase) for c in cars] == ["done", "done"], log
    assert t < 60.0, log
    # car 1 (lower priority) backed off and changed target once; car 0 kept its route
    assert [(car, kind, other) for _t, car, kind, other in res.log] == [(1, "retarget", 0)], log
    assert routes[1].rejected == [(15.0, 71.0)] and routes[0].rejected == []
    assert any("making room" in ln for ln in lines) and any("changing target" in ln
                                                            for ln in lines)
    assert routes[0].stops == 1 and routes[1].stops == 1
    stops = [c.station.executive.record.stops[-1] for c in cars]
    assert math.hypot(stops[0].x - 125.0, stops[0].y - 70.0) < 4.0
    assert math.hypot(stops[1].x - 70.0, stops[1].y - 125.0) < 4.0
    assert not contact and sep >= 12.0, sep
    print(f"min separation {sep:.1f} cm, {t:.1f} s")
