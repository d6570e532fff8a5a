"""The mission planner's dead-end check (:meth:`HJPlanner.traps`) on the scorecard's pocket: a
U-shaped pocket 34 cm tall inside, too narrow for the car (15 cm turning radius, 6 cm
inflation) to turn in."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.planning.arena import load_arena
from groundstation.planning.planner import HJPlanner, PathPlan, PlannerSettings

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def planner() -> HJPlanner:
    p = HJPlanner(load_arena(ROOT / "arenas" / "score-pocket.toml"), PlannerSettings())
    p.home = (20.0, 120.0)
    return p


def _arrive(x: float, y: float, theta_deg: float) -> PathPlan:
    th = math.radians(theta_deg)
    poses = np.array([[x - 5 * math.cos(th), y - 5 * math.sin(th), th], [x, y, th]])
    return PathPlan(poses, 5.0, 10.0, (x, y))


def test_a_pose_with_no_way_out_is_a_trap_and_its_target_unreachable(planner: HJPlanner
                                                                     ) -> None:
    # nose up, across the middle of the pocket: no room to turn ahead, behind or in reverse
    assert planner.traps((84.0, 60.0), _arrive(84.0, 52.0, 90.0))
    tt = planner.travel_time(15.0)
    out = tt((20.0, 120.0, 0.0), np.array([[84.0, 60.0], [84.0, 52.0]]))  # type: ignore[operator]
    assert math.isinf(out[0]) and math.isfinite(out[1])


def test_nose_in_along_the_pocket_or_facing_out_is_not_a_trap(planner: HJPlanner) -> None:
    assert not planner.traps((84.0, 52.0), _arrive(88.0, 55.0, 0.0))     # drives out
    assert not planner.traps((30.0, 110.0), _arrive(30.0, 110.0, 90.0))  # open floor
    # nose-in along the axis: out in reverse, straight, then round (two stages)
    assert not planner.traps((84.0, 52.0), _arrive(88.0, 55.0, 180.0))
    home = planner.prepare((20.0, 120.0))
    pose = (88.0, 55.0, math.pi)
    assert planner.backoff(home, pose, two_stage=False) is None
    back = planner.backoff(home, pose)
    assert back is not None and back[0] == 0.0 and back[1] >= 8.0    # straight back first
    # where a mission spent 7 of its 12 stops before the two-stage reverse
    assert not planner.traps((84.0, 60.0), _arrive(85.1, 58.5, 127.0))


def test_without_a_home_nothing_is_a_trap() -> None:
    p = HJPlanner(load_arena(ROOT / "arenas" / "score-pocket.toml"), PlannerSettings())
    assert not p.traps((84.0, 60.0), _arrive(85.1, 58.5, 127.0))
