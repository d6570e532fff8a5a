"""Controller: pure logic driven by a small unicycle integrator (the car is the boundary)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.control.controller import (
    Controller,
    ControllerSettings,
    Dwell,
    Maneuver,
    Mode,
)
from groundstation.geometry import ClearanceMap, Pose, arc_points

DT = 0.05


def open_floor(size: float = 140.0, h: float = 1.0) -> ClearanceMap:
    n = int(size / h) + 1
    return ClearanceMap.from_free_mask(np.ones((n, n), dtype=bool), h)


def drive(pose: Pose, k: float, v: float, dt: float = DT) -> Pose:
    p = arc_points(pose.x, pose.y, pose.theta, k, v * dt, step=0.1)[-1]
    return Pose(x=float(p[0]), y=float(p[1]), theta=pose.theta + k * v * dt, t=pose.t + dt)


def test_clearance_map_of_open_floor_is_distance_to_the_wall() -> None:
    c = open_floor()
    got = c(np.array([70.0, 5.0, 0.0, -1.0]), np.array([70.0, 70.0, 3.0, 3.0]))
    assert got[0] == pytest.approx(70.5, abs=0.6)
    assert got[1] == pytest.approx(5.5, abs=0.6)
    assert got[2] <= 0.5
    assert got[3] == 0.0


def test_arc_points_follow_a_circle_of_the_given_curvature() -> None:
    pts = arc_points(0.0, 0.0, 0.0, 1 / 15, math.pi * 15)   # half circle, left
    r = np.hypot(pts[:, 0], pts[:, 1] - 15.0)
    assert np.allclose(r, 15.0, atol=1e-9)
    assert pts[-1] == pytest.approx([0.0, 30.0], abs=1e-9)
    back = arc_points(0.0, 0.0, 0.0, 0.0, -5.0)
    assert back[-1] == pytest.approx([-5.0, 0.0])


def run_follow(ctrl: Controller, pose: Pose, path: np.ndarray, steps: int = 2000,
               replans: list[Pose] | None = None) -> tuple[Pose, list[float], bool]:
    ctrl.follow(path)
    ks: list[float] = []
    for _ in range(steps):
        out = ctrl.update(pose.t, pose)
        assert abs(out.curvature) <= 1 / ctrl.s.rho + 1e-12
        ks.append(out.curvature)
        if out.arrived:
            return pose, ks, True
        if out.replan and replans is not None:
            replans.append(pose)
            ctrl.follow(path)   # the same path, re-extracted
        pose = drive(pose, out.curvature, out.speed)
    return pose, ks, False


def test_follows_an_l_shaped_path_and_arrives_at_its_end() -> None:
    ctrl = Controller(ControllerSettings(), open_floor())
    leg1 = np.stack([np.linspace(20, 80, 61), np.full(61, 30.0)], axis=1)
    ang = np.linspace(-math.pi / 2, 0, 30)
    turn = np.stack([80 + 20 * np.cos(ang), 50 + 20 * np.sin(ang)], axis=1)
    leg2 = np.stack([np.full(41, 100.0), np.linspace(50, 90, 41)], axis=1)
    path = np.concatenate([leg1, turn, leg2])
    replans: list[Pose] = []
    end, _, arrived = run_follow(ctrl, Pose(x=20.0, y=30.0, theta=0.0, t=0.0), path, replans=replans)
    assert arrived
    assert math.hypot(end.x - 100.0, end.y - 90.0) <= ctrl.s.overshoot_tolerance
    travelled = ctrl.travel
    # re-extraction every replan_distance of travel (the blue circles)
    assert len(replans) >= int(travelled / ctrl.s.replan_distance) - 1
    assert len(replans) <= int(travelled / ctrl.s.replan_distance) + 2


def test_strays_trigger_a_replan() -> None:
    ctrl = Controller(ControllerSettings(), open_floor())
    path = np.stack([np.linspace(20, 100, 81), np.full(81, 30.0)], axis=1)
    ctrl.follow(path)
    out = ctrl.update(0.0, Pose(x=20.0, y=30.0 + 4.0, theta=0.0, t=0.0))
    assert out.replan and out.replan_reason == "strayed"
    # asked once until a new path is given
    assert not ctrl.update(0.05, Pose(x=20.5, y=34.0, theta=0.0, t=0.05)).replan


def test_stale_pose_and_degraded_link_stop_the_car() -> None:
    ctrl = Controller(ControllerSettings(), open_floor())
    path = np.stack([np.linspace(20, 100, 81), np.full(81, 30.0)], axis=1)
    ctrl.follow(path)
    p = Pose(x=20.0, y=30.0, theta=0.0, t=10.0)
    assert ctrl.update(10.0, p).speed > 0
    assert ctrl.update(10.29, p).speed > 0
    out = ctrl.update(10.31, p)
    assert (out.speed, out.hold) == (0.0, "stale-pose")
    assert ctrl.update(10.31, None).speed == 0.0
    out = ctrl.update(10.0, p, link_ok=False)
    assert (out.speed, out.hold) == (0.0, "link")


def test_never_commands_an_arc_into_an_obstacle() -> None:
    free = np.ones((141, 141), dtype=bool)
    free[:, 60:70] = False                      # a wall across the floor at x in [60, 69]
    clearance = ClearanceMap.from_free_mask(free, 1.0)
    ctrl = Controller(ControllerSettings(), clearance)
    path = np.stack([np.linspace(20, 120, 101), np.full(101, 30.0)], axis=1)  # through it
    pose = Pose(x=20.0, y=30.0, theta=0.0, t=0.0)
    ctrl.follow(path)
    held = 0
    for _ in range(600):
        out = ctrl.update(pose.t, pose)
        if out.replan:
            ctrl.follow(path)
        if out.speed != 0.0:
            assert ctrl.arc_clear(pose, out.curvature, out.speed) >= ctrl.s.clearance_min
        else:
            held += 1
        pose = drive(pose, out.curvature, out.speed)
        assert float(clearance(np.array([pose.x]), np.array([pose.y]))[0]) > 1.9
    assert held > 0
    assert pose.x < 60.0 - 1.9


def test_maneuver_reverse_then_done() -> None:
    ctrl = Controller(ControllerSettings(), open_floor())
    ctrl.maneuver(Maneuver(curvature=0.0, direction=-1, distance=5.0))
    pose = Pose(x=70.0, y=70.0, theta=0.0, t=0.0)
    for _ in range(200):
        out = ctrl.update(pose.t, pose)
        if out.maneuver_done:
            break
        assert out.speed < 0
        pose = drive(pose, out.curvature, out.speed)
    else:
        raise AssertionError("maneuver never finished")
    assert 70.0 - pose.x == pytest.approx(5.0, abs=0.5)
    assert ctrl.mode is Mode.IDLE


def test_dwell_averages_samples_in_its_window_only() -> None:
    d = Dwell(t_start=1.0, duration=1.0)
    assert not d.add(0.9, 100.0, 1.0, False, 0, 0, 0)
    for i in range(10):
        assert d.add(1.0 + i * 0.1, 2.0 + (i % 2), 1.0, i == 0, 5.0, 6.0, 500.0)
    assert not d.add(2.01, 100.0, 1.0, False, 0, 0, 0)
    r = d.result()
    assert r is not None
    assert r.n == 10 and r.u == pytest.approx(2.5)
    assert r.sigma == pytest.approx(1 / math.sqrt(10))
    assert r.saturated == pytest.approx(0.1)
    ctrl = Controller(ControllerSettings(dwell=1.0, settle=0.3), open_floor())
    ctrl.start_dwell(5.0)
    assert not ctrl.update(6.2, None).dwell_done
    out = ctrl.update(6.31, None)
    assert out.dwell_done and out.speed == 0.0


def test_follows_a_path_behind_the_car_in_reverse() -> None:
    """``follow(path, direction=-1)``: the car backs along an arc behind it, the speed
    negative all the way, within 1 cm of the path, and arrives at its end with the path's
    heading there."""
    ctrl = Controller(ControllerSettings(), open_floor())
    # 40 cm backwards from (100, 70) heading 0 at curvature 1/30 cm
    path = arc_points(100.0, 70.0, 0.0, 1 / 30, -40.0, step=0.5)
    ctrl.follow(path, direction=-1)
    assert ctrl.direction == -1
    pose = Pose(x=100.0, y=70.0, theta=0.0, t=0.0)
    speeds, dev = [], []
    for _ in range(400):
        out = ctrl.update(pose.t, pose)
        if out.arrived:
            break
        speeds.append(out.speed)
        dev.append(float(np.min(np.hypot(path[:, 0] - pose.x, path[:, 1] - pose.y))))
        pose = drive(pose, out.curvature, out.speed)
    else:
        raise AssertionError("did not arrive")
    assert max(speeds) < 0 and min(speeds) >= -ctrl.s.speed
    assert max(dev) < 1.0                                  # stays on the path
    assert math.hypot(pose.x - path[-1, 0], pose.y - path[-1, 1]) <= 2.0
    # it backed up: the heading is the path's (turned by -40/30 rad), not its reverse
    assert abs(math.remainder(pose.theta + 40.0 / 30.0, 2 * math.pi)) < 0.15
    with pytest.raises(ValueError, match="direction"):
        ctrl.follow(path, direction=0)
