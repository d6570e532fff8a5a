"""The team's shared posterior (issue 19): one car decides as the single-car mode; a
candidate at another car's assigned stop is worth ~nothing more; targets stay apart."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.planning.discovery import BayesSettings, DiscoveryProblem
from groundstation.planning.discovery.bayes import Bayes
from groundstation.planning.discovery.team import TeamBayes, TeamSettings
from tests.planning.discovery.reference import DenseGreen, box_mask, sample

H = 2.0
SOURCE = (27.3, 25.1)


@pytest.fixture(scope="module")
def world() -> tuple[np.ndarray, DenseGreen]:
    free = box_mask(22, 24, block=(6, 12, 5, 9))
    return free, DenseGreen(free, H)


def _problem(free: np.ndarray, green: DenseGreen) -> DiscoveryProblem:
    return DiscoveryProblem(free=free, h=H, green=green, start=(6.0, 6.0, 0.0),
                            clearance_cm=2.5)


SETTINGS = BayesSettings(sample_lattice=None, candidate_spacing=8.0)


def _feed(b: Bayes, green: DenseGreen, pts: list[tuple[float, float]]) -> None:
    u = green.field(SOURCE, 1.0)
    for k, (x, y) in enumerate(pts):
        uz = sample(u, H, (x, y))
        b.observe_sample(x, y, uz, 0.05 * uz, False, k / 30)


def test_one_car_decides_as_the_single_car_mode(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    single = Bayes(_problem(free, green), SETTINGS)
    team = TeamBayes(_problem(free, green), SETTINGS, TeamSettings(cars=1))
    for b in (single, team):
        _feed(b, green, [(6.0 + k, 6.0 + 0.5 * k) for k in range(10)])
    d1 = single.observe_stop(16.0, 11.0, 0.1, 0.005, False, 30)
    d2 = team.observe_stop(16.0, 11.0, 0.1, 0.005, False, 30)
    assert d1 == d2


def test_information_is_conditioned_on_the_assigned_stops(
        world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    team = TeamBayes(_problem(free, green), SETTINGS, TeamSettings(cars=2))
    team.for_car(0)
    team.first_target((6.0, 6.0, 0.0))
    _feed(team, green, [(6.0 + k, 6.0 + 0.5 * k) for k in range(10)])
    team._process()
    alone = team.leg_information()
    best = int(np.argmax(alone))
    tx, ty = (float(v) for v in team.cand_xy[best])
    given = team.team_information([(tx, ty)])
    assert given.shape == alone.shape
    # the candidate another car will measure keeps only its leg's samples' worth
    assert given[best] < 0.5 * alone[best]
    # conditioning never adds information, and leaves far candidates mostly as they were
    assert np.all(given <= alone + 1e-9)
    far = np.hypot(team.cand_xy[:, 0] - tx, team.cand_xy[:, 1] - ty) > 25
    ratio = given / np.maximum(alone, 1e-12)
    print(f"at the assigned stop {ratio[best]:.2f}, far from it (median) "
          f"{np.median(ratio[far]):.2f}")
    assert np.median(ratio[far]) > ratio[best] + 0.1


def test_targets_keep_apart_from_the_other_cars(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    sep = 14.0
    team = TeamBayes(_problem(free, green), SETTINGS, TeamSettings(cars=2, separation_cm=sep))
    team.for_car(0)
    d0 = team.first_target((6.0, 6.0, 0.0))
    team.for_car(1)
    team.first_target((6.0, 30.0, 0.0))
    _feed(team, green, [(6.0 + k, 6.0 + 0.5 * k) for k in range(10)])
    u = green.field(SOURCE, 1.0)
    u0, u1 = sample(u, H, (6.0, 6.0)), sample(u, H, (6.0, 30.0))
    team.for_car(0)
    a = team.observe_stop(6.0, 6.0, u0, 0.05 * u0, False, 30)
    team.for_car(1)
    b = team.observe_stop(6.0, 30.0, u1, 0.05 * u1, False, 30)
    assert d0.maneuver == ()        # both measure at their starts first
    assert a.target is not None and b.target is not None
    assert team.assigned == {0: a.target, 1: b.target}
    assert math.dist(a.target, b.target) >= sep
    assert math.dist(b.target, team.car_poses[0][:2]) >= sep
    assert team.car_stops == {0: 1, 1: 1} and len(team.stops) == 2
    with pytest.raises(ValueError):
        team.for_car(2)


def test_a_rejected_target_is_never_offered_again_in_a_team(
        world: tuple[np.ndarray, DenseGreen]) -> None:
    """The no-stall rule holds for a team's car too: after ``reject_target`` the car's next
    target is elsewhere (REJECT_RADIUS_CM), and so is every later one."""
    from groundstation.planning.discovery.api import REJECT_RADIUS_CM

    free, green = world
    team = TeamBayes(_problem(free, green), SETTINGS, TeamSettings(cars=2))
    team.for_car(1)
    team.first_target((6.0, 30.0, 0.0))
    team.for_car(0)
    team.first_target((6.0, 6.0, 0.0))
    _feed(team, green, [(6.0 + k, 6.0 + 0.5 * k) for k in range(10)])
    u0 = sample(green.field(SOURCE, 1.0), H, (6.0, 6.0))
    first = team.observe_stop(6.0, 6.0, u0, 0.05 * u0, False, 30)
    assert first.target is not None
    again = team.reject_target(first.target, "unreachable (test)")
    assert again.target is not None and "unreachable (test)" in again.reason
    assert math.dist(again.target, first.target) >= REJECT_RADIUS_CM
    t, _why = team.next_target()
    assert t is not None and math.dist(t, first.target) >= REJECT_RADIUS_CM
