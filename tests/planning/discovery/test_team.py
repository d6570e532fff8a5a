"""The team's shared posterior (issue 19): one car decides as the single-car mode; a
candidate at another car's assigned stop is worth ~nothing more; targets stay apart."""

from __future__ import annotations

import dataclasses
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


def _two_cars(free: np.ndarray, green: DenseGreen, pose1: tuple[float, float, float],
              keep_clear: bool = True) -> TeamBayes:
    """Car 1 measuring at ``pose1``, car 0 at (6, 6) after one leg's samples and its stop
    there (not yet decided); separation 10 cm."""
    team = TeamBayes(_problem(free, green), SETTINGS,
                     TeamSettings(cars=2, separation_cm=10.0, keep_clear=keep_clear))
    team.for_car(1)
    team.first_target(pose1)
    team.for_car(0)
    team.first_target((6.0, 6.0, 0.0))
    _feed(team, green, [(6.0 + k, 6.0 + 0.5 * k) for k in range(10)])
    return team


def test_the_best_target_goes_to_the_car_that_gets_there_first(
        world: tuple[np.ndarray, DenseGreen]) -> None:
    """Car 0 asks first; car 1, measuring at its start, is nearer car 0's best candidate:
    that one is claimed for car 1 (car 0 is sent elsewhere, its choice conditioned on the
    claim), and car 1 takes it when it asks."""
    free, green = world
    u = green.field(SOURCE, 1.0)
    u0 = sample(u, H, (6.0, 6.0))
    far = _two_cars(free, green, (6.0, 38.0, 0.0), keep_clear=False)   # car 1 out of the way
    best = far.observe_stop(6.0, 6.0, u0, 0.05 * u0, False, 30).target
    assert best is not None and far.claims == {}
    p1 = (best[0], best[1] - 12.0, math.pi / 2)         # 12 cm below it, facing it
    # (keep_clear would not offer car 0 a candidate this close to car 1 at all)
    kept = _two_cars(free, green, p1)
    k = kept.observe_stop(6.0, 6.0, u0, 0.05 * u0, False, 30)
    assert k.target is not None and math.dist(k.target, p1[:2]) >= TeamSettings().room_cm
    assert kept.claims == {} and "clear of the other cars" in k.reason
    team = _two_cars(free, green, p1, keep_clear=False)
    i = int(np.argmin(np.hypot(team.cand_xy[:, 0] - best[0], team.cand_xy[:, 1] - best[1])))
    assert team._travel_times_from(p1)[i] + 1.0 < team.travel_times()[i]
    a = team.observe_stop(6.0, 6.0, u0, 0.05 * u0, False, 30)
    assert a.target is not None and math.dist(a.target, best) >= 10.0
    assert team.claims == {1: best} and "nearer car(s) 1 first" in a.reason
    u1 = sample(u, H, p1[:2])
    team.for_car(1)
    b = team.observe_stop(p1[0], p1[1], u1, 0.05 * u1, False, 30)
    assert b.target == best and team.claims == {}
    assert team.assigned == {0: a.target, 1: best}


def test_a_car_making_room_is_not_sent_past_the_other(
        world: tuple[np.ndarray, DenseGreen]) -> None:
    """The path reservation's change of target (a ``RejectJob`` with ``room_for=keeper``
    and the reason ``right_of_way(keeper)``, through the team's brain): car 0's next target is one whose
    geodesic leg keeps ``room_cm`` from car 1 and that ends ``room_cm`` off car 1's way
    (here a straight line to its target); the plain rejection sends car 0 right past car 1."""
    from groundstation.mission.contracts import DecisionResult, RejectJob
    from groundstation.mission.team import CarJob, TeamBrain, right_of_way

    free, green = world
    u0 = sample(green.field(SOURCE, 1.0), H, (6.0, 6.0))
    keeper, way_to = (30.0, 8.0), (12.0, 4.0)
    out = {}
    for why in ("unreachable (test)", right_of_way(1)):
        # (keep_clear off: the plain rejection would keep clear of car 1's way too)
        team = _two_cars(free, green, (*keeper, math.pi), keep_clear=False)
        team.assigned[1] = way_to                         # car 1 drives west to (12, 4)
        first = team.observe_stop(6.0, 6.0, u0, 0.05 * u0, False, 30).target
        assert first is not None
        room_for = 1 if why == right_of_way(1) else None
        r = TeamBrain(team, None).run(CarJob(0, RejectJob(first, why, room_for=room_for)))
        assert isinstance(r, DecisionResult) and r.decision.target is not None
        tgt = r.decision.target
        team.for_car(0)
        c = int(np.argmin(np.hypot(team.cand_xy[:, 0] - tgt[0], team.cand_xy[:, 1] - tgt[1])))
        nodes, _bins = team.legs()[1][c]
        fi_fj = team._geo_ij
        leg = np.column_stack([fi_fj[1][nodes] * H, fi_fj[0][nodes] * H])
        off_way = min(math.dist(tgt, (keeper[0] + f * (way_to[0] - keeper[0]),
                                      keeper[1] + f * (way_to[1] - keeper[1])))
                      for f in np.linspace(0.0, 1.0, 50))
        out[why] = (float(np.hypot(*(leg - keeper).T).min()), off_way, r.decision.reason)
        if room_for is None:      # the no-stall rule: dropped for good, for every car
            assert team.rejected == [first] and team.set_aside == {}
        else:                     # making room: set aside for car 0 only, until it measures
            assert team.rejected == [] and team.set_aside == {0: [first]}
            ut = sample(green.field(SOURCE, 1.0), H, tgt)
            team.observe_stop(tgt[0], tgt[1], ut, 0.05 * ut, False, 30)
            assert team.set_aside == {}
    plain, room = out["unreachable (test)"], out[right_of_way(1)]
    print(out)
    assert plain[0] < 10.0                       # past car 1 (the bug this guards)
    room_cm = TeamSettings().room_cm
    assert room[0] >= room_cm and room[1] >= room_cm
    assert "clear of car 1's way" in room[2]


def test_each_cars_samples_are_binned_on_their_own(world: tuple[np.ndarray, DenseGreen]
                                                    ) -> None:
    """Two cars' leg samples arriving interleaved (batches of 2) give the team's posterior
    the bins of each car's samples taken in a row (the single-car mode fed car by car);
    binned as they came, each stretch would be cut into more bins and its model error,
    which does not average down, counted more often (more weight W, a smaller region)."""
    free, green = world
    u = green.field(SOURCE, 1.0)
    legs = [[(6.0 + 0.4 * k, 6.0) for k in range(24)],
            [(6.0 + 0.4 * k, 34.0) for k in range(24)]]

    def feed(b: Bayes, order: list[tuple[int, int]]) -> None:
        for car, k in order:
            if isinstance(b, TeamBayes):
                b.for_car(car)
            x, y = legs[car][k]
            uz = sample(u, H, (x, y))
            b.observe_sample(x, y, uz, 0.05 * uz, False, k / 30)
        b._process()

    interleaved = [(c, k) for k0 in range(0, 24, 2) for c in (0, 1) for k in (k0, k0 + 1)]
    grouped = [(c, k) for c in (0, 1) for k in range(24)]
    once = dataclasses.replace(SETTINGS, check_every=100)   # one _process, at the end
    team = TeamBayes(_problem(free, green), once, TeamSettings(cars=2))
    feed(team, interleaved)
    ref = Bayes(_problem(free, green), once)
    feed(ref, grouped)
    naive = Bayes(_problem(free, green), once)
    feed(naive, interleaved)
    assert len(team._obs) == len(ref._obs)
    assert abs(team.W - ref.W) <= 1e-12 * ref.W
    assert len(naive._obs) > 1.5 * len(ref._obs) and naive.W > 1.2 * ref.W
    assert team.region_area() == pytest.approx(ref.region_area(), rel=1e-9)
