"""The no-stall rule at the strategies: ``reject_target`` gives the next-best decision, away
from every rejected point, and ends with a reason when nothing is left."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.eval.scorecard import RunResult, repeat_stops
from groundstation.planning.discovery import Decision, DiscoveryProblem, make_strategy
from groundstation.planning.discovery.api import REJECT_RADIUS_CM, REPEAT_TAG
from groundstation.planning.discovery.common import earlier_nearby
from groundstation.planning.discovery.gradient import Gradient
from groundstation.planning.discovery.nostall import landed_repeat
from groundstation.planning.discovery.reciprocity import Reciprocity
from tests.planning.discovery.reference import DenseGreen, box_mask, sample

H = 2.0
SOURCE = (23.3, 27.1)


@pytest.fixture(scope="module")
def world() -> tuple[np.ndarray, DenseGreen]:
    free = box_mask(22, 24, block=(6, 12, 5, 9))
    return free, DenseGreen(free, H)


def _problem(free: np.ndarray, green: DenseGreen) -> DiscoveryProblem:
    return DiscoveryProblem(free=free, h=H, green=green, start=(6.0, 6.0, 0.0), clearance_cm=2.5)


def test_earlier_nearby_counts_earlier_stops_within_the_radius() -> None:
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.5], [10.0, 0.0], [0.5, 0.5]])
    np.testing.assert_array_equal(earlier_nearby(pts, 2.0), [0, 1, 2, 0, 3])
    assert earlier_nearby(np.zeros((0, 2)), 2.0).shape == (0,)


def test_a_stop_that_lands_as_a_third_at_a_point_gets_a_logged_repeat_reason() -> None:
    """The executive's check on where a stop was really measured: the third within 2 cm
    (strictly, as ``earlier_nearby``) gets a ``repeat`` reason naming the place and the
    decision's reason; a second, a stop 2 cm away, or one already tagged gets none."""
    stops = [(10.0, 10.0), (11.0, 10.0), (30.0, 30.0)]
    why = landed_repeat(stops, 10.5, 11.0, "z_3: nearest in {v_k > I_k}")
    assert why is not None and why.startswith(f"{REPEAT_TAG}: the stop landed at (10.5, 11.0)")
    assert "2 earlier stops" in why and "z_3: nearest" in why
    assert earlier_nearby(np.array([*stops, (10.5, 11.0)]), 2.0)[-1] == 2
    assert landed_repeat(stops, 12.0, 10.0, "step") is None        # 2.0 cm from (10, 10)
    assert landed_repeat(stops, 30.5, 30.0, "step") is None        # a second stop there
    assert landed_repeat(stops, 10.5, 10.0, f"{REPEAT_TAG}: probe") is None


def test_harness_counts_third_stops_at_a_point_without_a_repeat_reason() -> None:
    pts = np.array([[10.0, 10.0], [10.5, 10.0], [30.0, 30.0], [10.0, 11.0], [10.2, 10.4]])
    reasons = ["start", "a", "b", "c", "repeat: on purpose"]
    r = RunResult(arena="a", algorithm="x", seed=0, estimate=(0.0, 0.0), error_cm=0.0,
                  stops=5, samples_used=0, travel_cm=0.0, travel_s=0.0, collisions=0,
                  min_clearance_cm=1.0, success=True, wall_s=0.0, strength_estimate=1.0,
                  reason="", stop_points=pts,
                  decisions=[Decision(done=False, maneuver=(), reason=t) for t in reasons])
    assert repeat_stops(r) == 1        # the 4th stop; the 5th says why


def test_reciprocity_rejected_targets_give_the_next_nearest_then_done(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    free, green = world
    u = green.field(SOURCE, 1.0)
    s = make_strategy("reciprocity", _problem(free, green))
    assert isinstance(s, Reciprocity)
    s.first_target((6.0, 6.0, 0.0))
    z = (6.0, 6.0)
    d = s.observe_stop(*z, sample(u, H, z), 1e-4, False, 15)
    assert d.target is not None
    rejected = [d.target]
    first_dist = math.dist(d.target, z)
    for _ in range(400):
        d = s.reject_target(d.target, "unreachable in this test")
        if d.done:
            break
        assert d.target is not None and "next-best" in d.reason
        # every later choice keeps away from every rejected point and from z_1 by d ...
        assert all(math.dist(d.target, r) >= REJECT_RADIUS_CM - 1e-9 for r in rejected)
        assert math.dist(d.target, z) >= s.settings.d - 1e-9
        # ... and is at least as far as the rejected ones (nearest first)
        assert math.dist(d.target, z) >= first_dist - s.settings.tie_tol - 1e-9
        rejected.append(d.target)
    assert d.done and "no admissible observing location left" in d.reason
    assert len(rejected) > 3


def test_gradient_rejected_exploration_point_gives_another(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    free, green = world
    s = make_strategy("gradient", _problem(free, green))
    assert isinstance(s, Gradient)
    s.first_target((6.0, 6.0, 0.0))
    d = s.observe_stop(6.0, 6.0, 1e-9, 1e-10, False, 15)   # weak: explore
    assert d.target is not None
    d2 = s.reject_target(d.target, "unreachable in this test")
    assert d2.target is not None and "unreachable in this test" in d2.reason
    assert math.dist(d2.target, d.target) >= REJECT_RADIUS_CM - 1e-9
    assert math.dist(d2.target, (6.0, 6.0)) >= s.settings.d - 1e-9


def test_bayes_rejected_target_is_never_chosen_again(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    free, green = world
    u = green.field(SOURCE, 1.0)
    s = make_strategy("bayes", _problem(free, green))
    d = s.first_target((6.0, 6.0, 0.0))
    d = s.observe_stop(6.0, 6.0, sample(u, H, (6.0, 6.0)), 1e-3, False, 15)
    assert d.target is not None
    seen = [d.target]
    for _ in range(3):
        d = s.reject_target(d.target, "unreachable in this test")
        if d.done:
            break
        assert d.target is not None
        assert all(math.dist(d.target, r) >= REJECT_RADIUS_CM - 1e-9 for r in seen)
        seen.append(d.target)
    assert len(seen) >= 2
