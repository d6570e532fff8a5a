"""The mission executive end to end on a virtual clock, with the real Poisson solver and the
real discovery strategies; the fakes are only at the true boundaries: the car (a unicycle with
a speed lag), its floor sensor (a linear ADC curve with noise) and a straight-line planner
standing in for the HJ planner (its own tests live with it)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from groundstation.control.controller import (
    Controller,
    ControllerSettings,
)
from groundstation.geometry import ClearanceMap, Pose, arc_points
from groundstation.mission.brain import Brain
from groundstation.mission.executive import Executive
from groundstation.mission.worker import Worker
from groundstation.planning.arena import Arena, Polygon, free_mask
from groundstation.planning.arena import clearance as arena_clearance
from groundstation.planning.discovery import (
    Decision,
    DiscoveryProblem,
    Estimate,
    ReciprocitySettings,
    make_strategy,
)
from groundstation.planning.planner import HJPlanner, PathPlan, PlannerSettings
from groundstation.planning.poisson import PoissonSolver, sample

H = 2.0
SOURCE = (80.0, 70.0)
DT = 0.05


class LinearSensor:
    """adc = 100 + 1500 u (the fake car's sensor) and its exact inverse with sigma."""

    sigma_adc = 3.0

    def u_from_adc(self, adc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = np.asarray(adc, dtype=np.float64)
        u = (a - 100.0) / 1500.0
        return u, np.full_like(u, self.sigma_adc / 1500.0), a >= 1023


class OpenFloorPlanner:
    """A feasible forward path on an open floor: straight on while the target lies inside a
    turning circle, else turn towards it at full lock, then straight (a Dubins-like curve)."""

    rho = 15.0
    solves = 0
    solve_s = 0.0

    def prepare(self, target: tuple[float, float]) -> tuple[float, float]:
        return target

    def traps(self, target: tuple[float, float], plan: PathPlan) -> bool:
        return False

    def backoff(self, prepared: tuple[float, float], pose: tuple[float, float, float],
                clearance_min: float = 4.2, two_stage: bool = True) -> None:
        return None

    def extract(self, prepared: tuple[float, float], pose: tuple[float, float, float]
                ) -> PathPlan:
        x, y, th = pose
        tx, ty = prepared
        pts = [(x, y, th)]
        for _ in range(2000):
            d = math.hypot(tx - x, ty - y)
            if d < 1.0:
                break
            alpha = (math.atan2(ty - y, tx - x) - th + math.pi) % (2 * math.pi) - math.pi
            side = 1.0 if alpha > 0 else -1.0
            cx, cy = x - side * self.rho * math.sin(th), y + side * self.rho * math.cos(th)
            inside = math.hypot(tx - cx, ty - cy) < self.rho + 0.5
            k = 0.0 if inside or abs(alpha) < 0.02 else side / self.rho
            p = arc_points(x, y, th, k, 0.5, step=0.5)[-1]
            x, y, th = float(p[0]), float(p[1]), th + k * 0.5
            pts.append((x, y, th))
        poses = np.array(pts)
        length = float(np.sum(np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))))
        return PathPlan(poses, length, 10.0, prepared)


@pytest.fixture(scope="module")
def world() -> tuple[np.ndarray, PoissonSolver, np.ndarray]:
    arena = Arena(name="open", size=(140.0, 140.0))
    free = free_mask(arena, H)
    solver = PoissonSolver(free, H)
    u = solver.solve(SOURCE)
    return free, solver, u


def _drive(ex: Executive, ctrl: Controller, worker: Worker, u_true: np.ndarray,
           start: tuple[float, float, float], t_max: float = 900.0,
           sensor_offset: tuple[float, float] | None = None,
           truth: list[tuple[float, float, float, float]] | None = None) -> float:
    """The car (first-order speed lag, exact arcs) and its sensor around ``ex`` until it is
    finished; returns the virtual time. ``sensor_offset`` (forward, left) cm: the sensor sits
    there on the car (the emulator's convention, ``firmware_sim.world``) and samples halfway
    between two poses (the executive must interpolate); ``truth`` then gets each sample's
    (t s, true sensor x, y cm, commanded speed cm/s)."""
    rng = np.random.default_rng(1)
    x, y, th = start
    v_act = 0.0
    k, v = 0.0, 0.0
    t = 0.0
    try:
        while not ex.finished and t < t_max:
            v_act += (v - v_act) * min(1.0, DT / 0.1)
            if sensor_offset is not None:    # the sample halfway along this step
                h = arc_points(x, y, th, k, v_act * DT / 2, step=0.1)[-1]
                hth = th + k * v_act * DT / 2
                fwd, left = sensor_offset
                sx = float(h[0]) + fwd * math.cos(hth) - left * math.sin(hth)
                sy = float(h[1]) + fwd * math.sin(hth) + left * math.cos(hth)
                t_s = t + DT / 2
            p = arc_points(x, y, th, k, v_act * DT, step=0.2)[-1]
            x, y, th = float(p[0]), float(p[1]), th + k * v_act * DT
            t += DT
            ex.on_pose(Pose(x=x, y=y, theta=th, t=t))
            if sensor_offset is None:
                sx, sy, t_s = x, y, t
            elif truth is not None:
                truth.append((t_s, sx, sy, v))
            u = float(sample(u_true, H, np.array([[sx, sy]]))[0])
            adc = int(np.clip(round(100 + 1500 * u + rng.normal(0, 3.0)), 0, 1023))
            ex.on_adc(t_s, [adc], DT)
            worker.wait_idle(60.0)
            k, v = ex.tick(t)
            assert abs(k) <= 1 / 15 + 1e-9 and abs(v) <= ctrl.s.speed + 1e-9
    finally:
        worker.close()
    return t


@pytest.mark.parametrize("algorithm", ["gradient"])
def test_mission_finds_the_source_on_a_virtual_clock(world, algorithm: str) -> None:
    free, solver, u_true = world
    start = (50.0, 50.0, math.radians(45.0))
    problem = DiscoveryProblem(free=free, h=H, green=solver, start=start, strength=1.0,
                               speed=10.0, u_saturation=(1023 - 100) / 1500.0)
    strategy = make_strategy(algorithm, problem)
    clearance = ClearanceMap.from_free_mask(free, H)
    ctrl = Controller(ControllerSettings(dwell=0.5), clearance)
    worker = Worker(brain=Brain(strategy, OpenFloorPlanner()))
    lines: list[str] = []
    ex = Executive(controller=ctrl, model=LinearSensor(), worker=worker, say=lines.append,
                   max_time=900.0, clearance=clearance)
    _drive(ex, ctrl, worker, u_true, start)
    s = ex.summary()
    assert ex.phase == "done", "\n".join(lines[:40])
    err = math.hypot(s["estimate"][0] - SOURCE[0], s["estimate"][1] - SOURCE[1])
    assert err < 8.0, (s, "\n".join(lines[:60]))
    assert s["stops"] >= 2 and len(s["measurements"]) == s["stops"]
    assert s["travel_cm"] > 20.0
    assert s["min_clearance_cm"] > 0.0
    assert any("stop 1 at" in ln for ln in lines)


class MidLegStrategy:
    """Measures at the start, sends the car 70 cm away, and says ``done`` on the 40th sample
    of that leg (what the Bayesian mode does when its region gets small on the way)."""

    name = "scripted"

    def __init__(self) -> None:
        self.stops = 0
        self.leg_samples = 0

    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        return Decision(done=False, maneuver=(), reason="measure at the start")

    def observe_pose(self, pose: tuple[float, float, float]) -> None:
        pass

    def observe_stop(self, x: float, y: float, u: float, sigma: float, saturated: bool,
                     n: int) -> Decision:
        self.stops += 1
        return Decision(done=False, target=(100.0, 100.0), reason="far target")

    def observe_sample(self, x: float, y: float, u: float, sigma: float, saturated: bool,
                       t: float) -> Decision | None:
        if self.stops == 0:
            return None
        self.leg_samples += 1
        return Decision(done=True, reason="region small mid-leg") \
            if self.leg_samples >= 40 else None

    def estimate(self) -> Estimate:
        return Estimate(position=SOURCE, strength=1.0, region_area=1.0, stops=self.stops,
                        samples_used=self.leg_samples)

    def reject_target(self, point: tuple[float, float], why: str, repeat: bool = False
                      ) -> Decision:
        return Decision(done=True, reason=why)


def test_a_mid_leg_done_ends_the_leg_there(world) -> None:
    free, _solver, u_true = world
    start = (50.0, 50.0, math.radians(45.0))
    clearance = ClearanceMap.from_free_mask(free, H)
    ctrl = Controller(ControllerSettings(dwell=0.5), clearance)
    strategy = MidLegStrategy()
    worker = Worker(brain=Brain(strategy, OpenFloorPlanner()))
    lines: list[str] = []
    ex = Executive(controller=ctrl, model=LinearSensor(), worker=worker, say=lines.append,
                   max_time=900.0, clearance=clearance)
    _drive(ex, ctrl, worker, u_true, start)
    s = ex.summary()
    assert ex.phase == "done", "\n".join(lines)
    assert any("mid-leg: region small mid-leg" in ln for ln in lines), "\n".join(lines)
    # one stop (the start), no stop at the leg's end, and the car stopped well short of it
    assert s["stops"] == 1 and strategy.stops == 1
    assert 40 <= strategy.leg_samples < 80
    assert 5.0 < s["travel_cm"] < 0.5 * math.hypot(100.0 - 50.0, 100.0 - 50.0)


@pytest.fixture
def idle_worker() -> Iterator[Worker]:
    """A worker with no brain, for executives that never submit a job; its thread is closed
    after the test (it used to be left running)."""
    w = Worker(brain=None)
    try:
        yield w
    finally:
        w.close()


def test_adc_table_gives_the_models_values_for_every_count(idle_worker: Worker) -> None:
    """The executive's table of the 10-bit counts holds exactly what the model computes for a
    batch (a fitted calibration curve and a log print map), and other readings go to the
    model."""
    from calibration.floormap import FloorMap
    from calibration.model import SignalModel, fit_calibration
    from tests.calibration.synth import draw

    model = SignalModel(fit_calibration(draw(4)), FloorMap(kind="log", u_lo=1e-3, u_hi=2.0))
    ex = Executive(controller=Controller(ControllerSettings(), ClearanceMap(
        np.full((8, 8), 50.0), 20.0)), model=model,
        worker=idle_worker)
    rng = np.random.default_rng(1)
    saturated = 0
    for _ in range(300):
        adcs = tuple(int(a) for a in rng.integers(0, 1024, int(rng.integers(1, 9))))
        got = ex._calibrated(adcs)
        want = model.u_from_adc(np.asarray(adcs, dtype=np.float64))
        saturated += int(np.sum(want[2]))
        for g, w in zip(got, want, strict=True):
            assert np.array_equal(np.asarray(g), np.asarray(w))
    assert 0 < saturated < 300 * 4          # both sides of the working range were drawn
    odd = (1030, 5)          # outside the 10-bit range: the model decides
    want = model.u_from_adc(np.asarray(odd, dtype=np.float64))
    assert np.array_equal(np.asarray(ex._calibrated(odd)[0]), want[0])


def test_a_sample_newer_than_every_pose_waits_for_the_next_one(idle_worker: Worker) -> None:
    """The camera lags the radio: a sample taken after the newest pose is placed by
    interpolation once a pose after it arrives, not at the newest pose (behind a moving car);
    one newer than every pose by more than ``poses_wait_s`` has no pose and is dropped."""
    from calibration.floormap import FloorMap
    from calibration.model import SignalModel, fit_calibration
    from tests.calibration.synth import draw

    model = SignalModel(fit_calibration(draw(4)), FloorMap(kind="log", u_lo=1e-3, u_hi=2.0))
    ex = Executive(controller=Controller(ControllerSettings(), ClearanceMap(
        np.full((8, 8), 50.0), 20.0)), model=model,
        worker=idle_worker)
    ex.on_pose(Pose(x=10.0, y=20.0, theta=0.0, t=1.0))           # the car drives +x at 10 cm/s
    ex.on_adc(1.05, (500, 501), 0.05)                # taken at 1.05 and 1.10 s
    assert ex.record.samples == []                   # no pose after them yet
    ex.on_pose(Pose(x=11.0, y=20.0, theta=0.0, t=1.1))
    xs = [round(s[1], 9) for s in ex.record.samples]
    assert xs == [10.5, 11.0]                        # interpolated (was 10.0, 10.0)
    ex.on_adc(1.5, (502,), 0.05)                     # 0.4 s past the newest pose
    assert len(ex.record.samples) == 2


class FencedPlanner(OpenFloorPlanner):
    """The open-floor planner that finds no path to any target left of ``x_min`` (and no
    back-off): the targets a lane or a dead end makes unreachable. ``short``: it returns a
    1 cm path there instead (what a path tracer that gives up returns)."""

    def __init__(self, x_min: float, short: bool = False) -> None:
        self.x_min = x_min
        self.short = short

    def extract(self, prepared: tuple[float, float],  # type: ignore[override]
                pose: tuple[float, float, float]) -> PathPlan | None:
        if prepared[0] < self.x_min:
            if not self.short:
                return None
            x, y, th = pose
            poses = np.array([[x, y, th], [x + math.cos(th), y + math.sin(th), th]])
            return PathPlan(poses, 1.0, 10.0, prepared)
        return super().extract(prepared, pose)


def _reciprocity_mission(world, planner: OpenFloorPlanner) -> tuple[Executive, list[str]]:
    free, solver, u_true = world
    start = (50.0, 50.0, math.radians(45.0))
    problem = DiscoveryProblem(free=free, h=H, green=solver, start=start, strength=1.0,
                               speed=10.0, u_saturation=(1023 - 100) / 1500.0)
    # three stops are enough to see what happens after an unreachable target
    strategy = make_strategy("reciprocity", problem, ReciprocitySettings(max_measurements=3))
    clearance = ClearanceMap.from_free_mask(free, H)
    ctrl = Controller(ControllerSettings(dwell=0.5), clearance)
    worker = Worker(brain=Brain(strategy, planner))
    lines: list[str] = []
    ex = Executive(controller=ctrl, model=LinearSensor(), worker=worker, say=lines.append,
                   max_time=900.0, clearance=clearance)
    _drive(ex, ctrl, worker, u_true, start)
    return ex, lines


@pytest.mark.parametrize("short", [False, True])
def test_an_unreachable_target_gives_the_next_best_not_a_repeat_stop(world, short: bool
                                                                       ) -> None:
    ex, lines = _reciprocity_mission(world, FencedPlanner(x_min=52.0, short=short))
    s = ex.summary()
    assert ex.phase == "done", "\n".join(lines)
    assert s["rejected_targets"] >= 1, "\n".join(lines)
    assert any("asking the strategy for its next-best choice" in ln for ln in lines)
    assert any("short of the target" in ln for ln in lines) == short
    assert s["repeat_stops_unexplained"] == 0
    # every stop after the first is at a target the planner could reach, each a new place
    xs = [m["x"] for m in s["measurements"]]
    assert all(x >= 52.0 - 2.0 for x in xs[1:]), s["measurements"]
    assert all(r[1] < 52.0 for r in ex.record.rejected)
    pts = np.array([[m["x"], m["y"]] for m in s["measurements"]])
    d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    assert np.all(d[np.triu_indices(len(pts), 1)] > 2.0), s["measurements"]
    assert all(m["reason"] for m in s["measurements"])


def test_nothing_reachable_ends_the_mission_with_the_reason(world) -> None:
    ex, lines = _reciprocity_mission(world, FencedPlanner(x_min=1e9))
    s = ex.summary()
    assert ex.phase == "done", "\n".join(lines)
    assert s["stops"] == 1, "\n".join(lines)          # the start, never measured again
    assert "no stall" in s["finish_reason"] and "unreachable" in s["finish_reason"]
    assert s["rejected_targets"] == ex.max_rejects + 1


class MeasureHere:
    """A strategy that only ever asks to measure where the car stands (and cannot choose
    anything else): the stall the no-stall rule stops."""

    name = "here"

    def __init__(self, reason: str = "measure here") -> None:
        self.reason = reason
        self.stops = 0

    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        return Decision(done=False, maneuver=(), reason=self.reason)

    def observe_pose(self, pose: tuple[float, float, float]) -> None:
        pass

    def observe_stop(self, x: float, y: float, u: float, sigma: float, saturated: bool,
                     n: int) -> Decision:
        self.stops += 1
        if self.stops >= 6:
            return Decision(done=True, reason="six stops")
        return Decision(done=False, maneuver=(), reason=self.reason)

    def observe_sample(self, x: float, y: float, u: float, sigma: float, saturated: bool,
                       t: float) -> Decision | None:
        return None

    def estimate(self) -> Estimate:
        return Estimate(position=SOURCE, strength=1.0, region_area=1.0, stops=self.stops,
                        samples_used=0)


@pytest.mark.parametrize("reason", ["measure here", "repeat: on purpose"])
def test_a_third_stop_at_one_point_needs_a_reason(world, reason: str) -> None:
    free, _solver, u_true = world
    start = (50.0, 50.0, math.radians(45.0))
    clearance = ClearanceMap.from_free_mask(free, H)
    ctrl = Controller(ControllerSettings(dwell=0.5), clearance)
    # deliberately without reject_target: the brain must end the mission itself
    worker = Worker(brain=Brain(MeasureHere(reason), OpenFloorPlanner()))  # type: ignore[arg-type]
    lines: list[str] = []
    ex = Executive(controller=ctrl, model=LinearSensor(), worker=worker, say=lines.append,
                   max_time=900.0, clearance=clearance)
    _drive(ex, ctrl, worker, u_true, start)
    s = ex.summary()
    assert ex.phase == "done", "\n".join(lines)
    assert s["repeat_stops_unexplained"] == 0
    if reason.startswith("repeat"):
        assert s["stops"] == 6 and s["finish_reason"] == "six stops"
    else:
        assert s["stops"] == 2, "\n".join(lines)
        assert "would be number 3 within 2 cm" in s["finish_reason"]
        assert "no other choice" in s["finish_reason"]
        assert len(ex.record.rejected) == 1 and "within 2 cm" in ex.record.rejected[0][3]
        assert any("no stall:" in ln for ln in lines)


class GoThere:
    """Sends the car to one target and is done after the stop there."""

    name = "go-there"

    def __init__(self, target: tuple[float, float]) -> None:
        self.target = target
        self.stops = 0

    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        return Decision(done=False, target=self.target, reason="out of the lane")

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
        return Decision(done=True, reason=f"rejected: {why}")


def _lane() -> Arena:
    """A dead-end lane 1.5 turning radii (22.5 cm) wide, 120 cm long, from x = 40 cm to the
    east wall: too long for the executive's back-off (straight, at most 60 cm, then one arc)."""
    w = 0.75 * 15.0

    def rect(x0: float, y0: float, x1: float, y1: float) -> Polygon:
        return Polygon(((x0, y0), (x1, y0), (x1, y1), (x0, y1)))

    return Arena("dead-end-lane", (160.0, 100.0),
                 (rect(40, 0, 160, 50 - w), rect(40, 50 + w, 160, 100)))


@pytest.mark.parametrize("fallback", [True, False])
def test_a_mission_starting_nose_in_in_a_dead_end_lane_backs_out(fallback: bool) -> None:
    """The real HJ planner: no forward path leaves the lane (it is too narrow to turn in), so
    the planner hands over its Reeds-Shepp plan and the controller drives its reverse
    segment (negative speeds) out of the lane to the target. Without the fallback the target
    is unreachable (the back-off finds no way out) and the mission ends saying so.

    The car's sensor sits off its tag (3 cm ahead, 2 cm right) on a sloped floor and samples
    between poses: every sample, reversing or not, is placed at the true sensor point (a
    heading taken from the motion, flipped when reversing, would put the reversing ones
    ~7 cm off; an offset ignored, ~3.6 cm)."""
    arena = _lane()
    start, target = (135.0, 50.0, 0.0), (15.0, 30.0)
    planner = HJPlanner(arena, PlannerSettings(reverse_fallback=fallback))
    clearance = ClearanceMap(arena_clearance(arena, 1.0), 1.0)
    ctrl = Controller(ControllerSettings(dwell=0.3), clearance)
    worker = Worker(brain=Brain(GoThere(target), planner))
    lines: list[str] = []
    offset = (3.0, -2.0)
    ex = Executive(controller=ctrl, model=LinearSensor(), worker=worker, say=lines.append,
                   max_time=300.0, clearance=clearance, sensor_offset=offset)
    gy, gx = np.mgrid[0:round(100 / H) + 1, 0:round(160 / H) + 1] * H
    u = 0.002 * gx + 0.002 * gy                  # (51, 81) a slope: 0.002 per cm in x and y
    truth: list[tuple[float, float, float, float]] = []
    _drive(ex, ctrl, worker, u, start, t_max=300.0, sensor_offset=offset, truth=truth)
    tr = {round(t, 6): (sx, sy, v) for t, sx, sy, v in truth}
    placed = [(s[1] - tr[round(s[0], 6)][0], s[2] - tr[round(s[0], 6)][1],
               tr[round(s[0], 6)][2]) for s in ex.record.samples]
    err = np.array([math.hypot(dx, dy) for dx, dy, _ in placed])
    rev = np.array([v < 0 for _, _, v in placed])
    assert err.size > 0 and err.max() < 0.05, err.max()
    s = ex.summary()
    log = "\n".join(lines)
    assert ex.phase == "done", log
    if not fallback:
        assert s["stops"] == 0 and "rejected" in s["finish_reason"], log
        assert planner.reverse_plans == 0 and s["reverse_plans"] == 0 and s["travel_cm"] < 1.0
        return
    assert s["stops"] == 1 and s["finish_reason"] == "measured there", log
    m = s["measurements"][0]
    assert math.hypot(m["x"] - target[0], m["y"] - target[1]) <= 6.0, log
    assert planner.reverse_plans >= 1 and "reversing where it pays" in log
    assert 1 <= s["reverse_plans"] <= planner.reverse_plans, log
    # the car really drove backwards: displacement against its heading, out of the lane
    p = np.array([q[1:] for q in ex.record.path])
    step = np.diff(p[:, :2], axis=0)
    back = np.einsum("ij,ij->i", step, np.c_[np.cos(p[:-1, 2]), np.sin(p[:-1, 2])]) < -1e-3
    assert np.hypot(step[back, 0], step[back, 1]).sum() > 20.0
    assert err.size > 100 and rev.sum() > 20 and err[rev].max() < 0.05, err[rev].max()
    assert s["min_clearance_cm"] > 3.0 and s["holds"] == 0, log
