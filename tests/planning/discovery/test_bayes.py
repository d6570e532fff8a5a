"""The Bayesian mode: normalization, shrinkage, censoring, strength, against brute force."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.special import log_ndtr

from groundstation.planning.discovery import (
    AdcModel,
    BayesSettings,
    Decision,
    DiscoveryProblem,
    make_strategy,
)
from groundstation.planning.discovery.bayes import (
    Bayes,
    hpd_region,
    mutual_information,
    pairwise_information,
)
from tests.planning.discovery.reference import DenseGreen, box_mask, sample

H = 2.0
SOURCE = (27.3, 25.1)


@pytest.fixture(scope="module")
def world() -> tuple[np.ndarray, DenseGreen]:
    free = box_mask(22, 24, block=(6, 12, 5, 9))
    return free, DenseGreen(free, H)


def _bayes(free: np.ndarray, green: DenseGreen, u_sat: float | None = None, **kw: object) -> Bayes:
    s = BayesSettings(sample_lattice=None, candidate_spacing=8.0, **kw)  # type: ignore[arg-type]
    prob = DiscoveryProblem(
        free=free, h=H, green=green, start=(6.0, 6.0, 0.0), clearance_cm=2.5, u_saturation=u_sat
    )
    b = make_strategy("bayes", prob, s)
    assert isinstance(b, Bayes)
    return b


def _path(n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([6.0 + 30.0 * t, 6.0 + 4.0 * np.sin(3 * t) + 28.0 * t**2], axis=1)


def test_posterior_is_normalized_and_shrinks(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    b = _bayes(free, green)
    u = green.field(SOURCE, 1.0)
    rng = np.random.default_rng(3)
    areas, ents = [], []
    for k, (x, y) in enumerate(_path(60)):
        uz = sample(u, H, (x, y)) * math.exp(rng.normal(0, 0.05))
        b.observe_sample(x, y, uz, 0.05 * uz, False, k / 30)
        if k % 15 == 14:
            p = b.posterior()
            assert p.min() >= 0.0
            assert p.sum() == pytest.approx(1.0, abs=1e-12)
            g = b.posterior_grid()
            assert g.sum() == pytest.approx(1.0, abs=1e-12) and not g[~free].any()
            areas.append(b.region_area())
            ents.append(float(-(p[p > 0] * np.log(p[p > 0])).sum()))
    assert all(a2 <= a1 for a1, a2 in itertools.pairwise(areas))
    assert all(e2 < e1 for e1, e2 in itertools.pairwise(ents))
    assert areas[-1] < 0.5 * areas[0]
    ex, ey = b.point_estimate()
    assert math.hypot(ex - SOURCE[0], ey - SOURCE[1]) < 4.0


def _brute_log_post(
    free: np.ndarray,
    green: DenseGreen,
    obs: list[tuple[float, float, float, float, bool]],
    l_lo: float,
    l_hi: float,
    u_sat: float,
) -> np.ndarray:
    """Posterior over free nodes by quadrature over l = ln c on a fine grid (uniform prior)."""
    ls = np.linspace(l_lo, l_hi, 4001)
    rows = [green.solve_many(np.array([[x, y]]))[0][free] for x, y, *_ in obs]
    lp = np.zeros((ls.size, int(free.sum())))
    for (_x, _y, uu, tau, sat), g in zip(obs, rows, strict=True):
        pred = ls[:, None] + np.log(g)[None, :]
        if sat:
            lp += log_ndtr((pred - math.log(u_sat)) / tau)
        else:
            lp += -0.5 * ((math.log(uu) - pred) / tau) ** 2
    m = lp.max()
    post = np.exp(lp - m).sum(axis=0)
    return post / post.sum()


def test_posterior_matches_brute_force_with_censoring(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    u = green.field(SOURCE, 1.3)
    z_sat = (25.0, 28.0)
    u_sat = 0.8 * sample(u, H, z_sat)
    b = _bayes(free, green, u_sat=u_sat, model_error=0.0, model_error_log=0.0, n_strength=400)
    obs = []
    for x, y in [(8.0, 30.0), (36.0, 8.0), (40.0, 36.0), (20.0, 14.0)]:
        uz = sample(u, H, (x, y)) * 1.03
        obs.append((x, y, uz, 0.1, False))
        b.observe_sample(x, y, uz, 0.1 * uz, False, 0.0)
    obs.append((z_sat[0], z_sat[1], u_sat, 0.1, True))
    b.observe_sample(z_sat[0], z_sat[1], u_sat, 0.1 * u_sat, True, 0.0)
    p = b.posterior()
    ref = _brute_log_post(free, green, obs, b.l_lo, b.l_hi, u_sat)
    assert b.n_censored == 1
    np.testing.assert_allclose(p, ref, atol=2e-3 * ref.max())
    # the censored reading rules out nodes whose field at z_sat cannot reach u_sat
    g = green.solve_many(np.array([z_sat]))[0][free]
    impossible = math.exp(b.l_hi) * g < 0.5 * u_sat
    assert impossible.any() and p[impossible].sum() < 1e-6


def test_censored_reading_moves_mass_towards_it(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    u = green.field(SOURCE, 1.0)
    z = (26.0, 24.0)
    u_sat = 0.9 * sample(u, H, z)
    b = _bayes(free, green, u_sat=u_sat)
    p0 = b.posterior().copy()
    b.observe_sample(z[0], z[1], u_sat, 0.05 * u_sat, True, 0.0)
    p1 = b.posterior()
    near = np.hypot(b.nodes[:, 0] - z[0], b.nodes[:, 1] - z[1]) < 8.0
    assert p1[near].sum() > 3 * p0[near].sum()


def test_strength_recovered_within_ten_percent(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    c = 2.2
    u = green.field(SOURCE, c)
    b = _bayes(free, green)
    rng = np.random.default_rng(11)
    for k, (x, y) in enumerate(_path(90)):
        uz = sample(u, H, (x, y)) * math.exp(rng.normal(0, 0.05))
        b.observe_sample(x, y, uz, 0.05 * uz, False, k / 30)
    est = b.estimate()
    assert est.strength == pytest.approx(c, rel=0.10)
    assert 0 < est.strength_std < 0.5 * c
    assert est.field_kind == "posterior" and est.region is not None


def test_hpd_region_and_mutual_information() -> None:
    p = np.array([0.5, 0.1, 0.3, 0.1])
    assert hpd_region(p, 0.75).tolist() == [True, False, True, False]
    # two well separated hypotheses: one reading tells them apart, ln 2 nats
    mi = mutual_information(
        np.array([[0.0, 5.0], [0.0, 0.0]]), np.array([0.5, 0.5]), 0.1, -math.inf, math.inf
    )
    assert mi[0] == pytest.approx(math.log(2), rel=1e-3)
    assert mi[1] == pytest.approx(0.0, abs=1e-9)
    # censoring: both above the saturation level, indistinguishable
    mi = mutual_information(np.array([[3.0, 5.0]]), np.array([0.5, 0.5]), 0.1, -math.inf, 1.0)
    assert mi[0] == pytest.approx(0.0, abs=1e-6)


def test_decides_a_reachable_target_and_stops(world: tuple[np.ndarray, DenseGreen]) -> None:
    free, green = world
    b = _bayes(free, green, area_tol=40.0)
    d = b.first_target((6.0, 6.0, 0.0))
    assert d.maneuver == ()
    u = green.field(SOURCE)
    d = b.observe_stop(6.0, 6.0, sample(u, H, (6.0, 6.0)), 0.01, False, 15)
    assert d.target is not None
    tx, ty = d.target
    assert b.reachable[round(ty / H), round(tx / H)]
    for k, (x, y) in enumerate(_path(90)):
        r = b.observe_sample(x, y, sample(u, H, (x, y)), 0.02 * sample(u, H, (x, y)), False, k)
        if r is not None:
            assert r.done
            break
    else:
        pytest.fail("the credible region never got below 40 cm2")


def _adc_curve(u_sat: float) -> AdcModel:
    """A flat-topped sensor seen through the floor: ADC = 100 + 700 (1 - exp(-2 u / u_sat))."""
    return AdcModel(
        adc_mean=lambda u: 100.0 + 700.0 * (1.0 - np.exp(-2.0 * np.asarray(u) / u_sat)),
        sigma_adc=12.0,
        adc_saturation=100.0 + 700.0 * (1.0 - math.exp(-2.0)),
    )


def test_adc_likelihood_matches_brute_force(world: tuple[np.ndarray, DenseGreen]) -> None:
    """Readings at or above the censoring level enter through their ADC likelihood (the
    unsaturated ones as Gaussian ADC readings, the saturated ones censored in ADC); the
    posterior equals quadrature over ln c of that likelihood times the ln u one of the
    others."""
    free, green = world
    u = green.field(SOURCE, 1.3)
    z_hi = [(25.0, 28.0), (30.0, 22.0)]
    u_sat = 1.1 * max(sample(u, H, z) for z in z_hi)
    am = _adc_curve(u_sat)
    s = BayesSettings(
        sample_lattice=None,
        model_error=0.0,
        model_error_log=0.0,
        n_strength=400,
        print_levels=None,
    )
    prob = DiscoveryProblem(
        free=free,
        h=H,
        green=green,
        start=(6.0, 6.0, 0.0),
        clearance_cm=2.5,
        u_saturation=u_sat,
        adc_model=am,
    )
    b = make_strategy("bayes", prob, s)
    assert isinstance(b, Bayes)
    low = [(8.0, 30.0), (36.0, 8.0), (40.0, 36.0), (20.0, 14.0)]
    for x, y in low:
        uz = sample(u, H, (x, y)) * 1.03
        b.observe_sample(x, y, uz, 0.1 * uz, False, 0.0)
    # print_levels=None: the censoring level is u_sat itself; at z_hi[0] a reading 2 %
    # above it (not saturated in ADC terms here, as a test of the branch) and a saturated
    # one at z_hi[1]; ADC of the first: its mean curve value
    ua = 1.02 * u_sat
    b.observe_sample(*z_hi[0], ua, 0.1 * ua, False, 0.0)
    b.observe_sample(*z_hi[1], u_sat, 0.1 * u_sat, True, 0.0)
    p = b.posterior()
    assert b.n_censored == 2 and len(b._adc_obs) == 2
    # brute force
    ls = np.linspace(b.l_lo, b.l_hi, 4001)
    lp = np.zeros((ls.size, int(free.sum())))
    for x, y in low:
        g = green.solve_many(np.array([[x, y]]))[0][free]
        uz = sample(u, H, (x, y)) * 1.03
        lp += -0.5 * ((math.log(uz) - ls[:, None] - np.log(g)[None, :]) / 0.1) ** 2
    a_obs = float(am.adc_mean(np.array([ua]))[0])
    g0 = green.solve_many(np.array([z_hi[0]]))[0][free]
    f0 = am.adc_mean(np.exp(ls[:, None]) * g0[None, :])
    lp += -0.5 * ((a_obs - f0) / 12.0) ** 2
    g1 = green.solve_many(np.array([z_hi[1]]))[0][free]
    f1 = am.adc_mean(np.exp(ls[:, None]) * g1[None, :])
    lp += log_ndtr((f1 - am.adc_saturation) / 12.0)
    ref = np.exp(lp - lp.max()).sum(axis=0)
    ref /= ref.sum()
    np.testing.assert_allclose(p, ref, atol=3e-3 * ref.max())
    # and the same data without the ADC model differ (the reading above u_sat is censored)
    b2 = make_strategy("bayes", replace(prob, adc_model=None), s)
    assert isinstance(b2, Bayes)
    for x, y in low:
        uz = sample(u, H, (x, y)) * 1.03
        b2.observe_sample(x, y, uz, 0.1 * uz, False, 0.0)
    b2.observe_sample(*z_hi[0], ua, 0.1 * ua, False, 0.0)
    b2.observe_sample(*z_hi[1], u_sat, 0.1 * u_sat, True, 0.0)
    assert np.abs(b2.posterior() - ref).max() > 10 * np.abs(p - ref).max()


def test_pairwise_information_bounds_and_monotone() -> None:
    w = np.array([0.5, 0.3, 0.2])
    h = float(-(w * np.log(w)).sum())
    far = np.array([[0.0, 100.0, 200.0]])
    assert pairwise_information(far, np.ones(1), w) == pytest.approx(h, rel=1e-9)
    assert pairwise_information(np.zeros((4, 3)), np.ones(4), w) == pytest.approx(0.0, abs=1e-12)
    # one reading: below the exact (binned) mutual information, and not far below it
    means = np.array([[0.0, 1.0, 2.5]])
    exact = mutual_information(means.T.reshape(1, 3), w, 1.0, -math.inf, math.inf, 400)[0]
    est = pairwise_information(means, np.ones(1), w)
    assert 0.5 * exact < est <= exact
    # more readings never decrease it, and it saturates at the entropy (not a sum of gains)
    rng = np.random.default_rng(0)
    m = rng.normal(0.0, 0.5, (20, 3))
    vals = [pairwise_information(m[:k], np.ones(k), w) for k in range(1, 21)]
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(vals))
    assert vals[-1] <= h + 1e-12 and sum(vals) > 3 * h


def test_leg_information_counts_the_samples_on_the_way(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    free, green = world
    u = green.field(SOURCE)
    b = _bayes(free, green)
    b.first_target((6.0, 6.0, 0.0))
    b.observe_stop(6.0, 6.0, sample(u, H, (6.0, 6.0)), 0.02 * sample(u, H, (6.0, 6.0)), False, 15)
    stop_only = _bayes(free, green, leg_samples=False)
    stop_only.first_target((6.0, 6.0, 0.0))
    stop_only.observe_stop(
        6.0, 6.0, sample(u, H, (6.0, 6.0)), 0.02 * sample(u, H, (6.0, 6.0)), False, 15
    )
    dist, legs = b.legs()
    leg, end = b.leg_information(legs), stop_only.leg_information()
    _, wts = b.hypotheses()
    ent = float(-(wts * np.log(wts)).sum())
    assert np.all(leg >= end - 1e-9) and np.all(leg <= ent + 1e-9)
    far = int(np.argmax(dist))
    assert leg[far] > end[far] + 0.1  # the longest leg gathers much on its way
    # each leg runs from the car's node to its candidate's, one node per bin_cm bin
    k = b.geo.nearest_node((6.0, 6.0))
    for c, (nodes, bins) in enumerate(legs):
        assert nodes[0] == k and nodes[-1] == b._cand_node[c]
        assert bins.sum() * b.settings.bin_cm == pytest.approx(dist[c])
        assert bins.max() <= (b.settings.bin_cm + H * math.sqrt(2)) / b.settings.bin_cm + 1e-9


def test_rerank_skips_targets_the_planner_cannot_reach(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    """Candidates the travel-time oracle calls unreachable (inf) are never chosen, even when
    all of the first ``rerank`` are: the next few are tried."""
    free, green = world
    u = green.field(SOURCE)
    blocked: set[tuple[float, float]] = set()

    def tt(pose: tuple[float, float, float], targets: np.ndarray) -> np.ndarray:
        return np.array([math.inf if (float(x), float(y)) in blocked
                         else math.hypot(x - pose[0], y - pose[1]) / 15.0
                         for x, y in targets])

    def decide() -> tuple[float, float]:
        s = BayesSettings(sample_lattice=None, candidate_spacing=8.0, rerank=3)
        prob = DiscoveryProblem(free=free, h=H, green=green, start=(6.0, 6.0, 0.0),
                                clearance_cm=2.5, travel_time=tt)
        b = make_strategy("bayes", prob, s)
        b.first_target((6.0, 6.0, 0.0))
        d = b.observe_stop(6.0, 6.0, sample(u, H, (6.0, 6.0)), 0.01, False, 15)
        assert d.target is not None
        return (float(d.target[0]), float(d.target[1]))

    first = decide()
    blocked.add(first)
    second = decide()
    assert second != first
    # block the first three choices at once (a whole re-rank batch): a fourth is taken
    blocked.add(second)
    third = decide()
    assert third not in (first, second)
    blocked.add(third)
    fourth = decide()
    assert fourth not in blocked


def test_legs_run_on_the_drivable_space(world: tuple[np.ndarray, DenseGreen]) -> None:
    """With ``drivable`` wider than ``reachable``, candidates behind a gap that only the
    drivable space passes get finite travel times (the maze's slots): legs run where the car
    can drive, stops stay where it may stop."""
    free, green = world
    # reachable: the left half only (a wall of unreachable columns at j = 10..13)
    reach = free.copy()
    reach[:, 10:14] = False
    prob = DiscoveryProblem(free=free, h=H, green=green, start=(6.0, 6.0, 0.0),
                            reachable=reach)
    b = make_strategy("bayes", prob, BayesSettings(sample_lattice=None, candidate_spacing=4.0))
    assert isinstance(b, Bayes)
    right = b.cand_xy[:, 0] > 14 * H
    assert right.any()
    assert not np.isfinite(b.travel_times()[right]).any()
    prob2 = replace(prob, drivable=free)
    b2 = make_strategy("bayes", prob2, BayesSettings(sample_lattice=None, candidate_spacing=4.0))
    assert isinstance(b2, Bayes)
    assert np.array_equal(b2.cand_xy, b.cand_xy)        # the same stops ...
    assert np.isfinite(b2.travel_times()[right]).all()  # ... now reached through the gap
    with pytest.raises(ValueError, match="drivable has shape"):
        make_strategy("bayes", replace(prob, drivable=free[:-1]), BayesSettings())


def test_a_stops_mean_counts_unless_its_samples_came_one_by_one(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    """The mission feeds the leg's samples one by one and the stop as its mean; the harness
    feeds the stop's samples one by one too. The mean must count in the first case (it was
    dropped whenever the leg had >= n/2 samples) and not twice in the second."""
    free, green = world
    u = green.field(SOURCE)
    leg = _path(40)[:30]
    end = (float(leg[-1, 0]) + 6.0, float(leg[-1, 1]))     # the stop, 6 cm past the leg

    def run(stop_samples_one_by_one: bool) -> int:
        """samples_used gained from the stop (its samples and/or its mean)."""
        b = _bayes(free, green)
        b.first_target((6.0, 6.0, 0.0))
        b.observe_stop(6.0, 6.0, sample(u, H, (6.0, 6.0)), 0.01, False, 1)
        for k, (x, y) in enumerate(leg):
            b.observe_sample(x, y, sample(u, H, (x, y)), 0.02, False, k)
        b.estimate()                                # processes the queue
        before = b.samples_used
        uz = sample(u, H, end)
        if stop_samples_one_by_one:
            for k in range(30):
                b.observe_sample(end[0], end[1], uz, 0.05 * uz, False, 100 + k)
        b.observe_stop(end[0], end[1], uz, 0.01 * uz, False, 30)
        b.estimate()
        return b.samples_used - before

    assert run(False) == 30          # the mean counted, as 30 samples (was 0: dropped)
    assert run(True) == 30           # the 30 samples, and not the mean again


def test_stops_only_once_a_sample_came_near_the_estimate(
    world: tuple[np.ndarray, DenseGreen],
) -> None:
    """The confirmation rule (``confirm_cm``): a small region around a spot no sample came
    within 6 cm of does not end the search mid-leg (the score-pocket mission ended so, 10.7
    cm off); the leg's stop may. The strength rule (``strength_rel_sd``, on by default)
    does the same while the strength is undetermined, as it is here. With ``confirm_stops`` the stop's decision is the candidate
    nearest to the estimate, and a stop there ends it."""
    free, green = world
    u = green.field(SOURCE)
    leg = [(44.0 - 0.2 * k, 6.0 + 0.1 * k) for k in range(40)]   # 20-25 cm from the source

    def run(**kw: object) -> tuple[Bayes, int | None, Decision | None]:
        """(strategy, the leg sample that ended the search or None, the stop's decision)"""
        b = _bayes(free, green, area_tol=60.0, **kw)  # type: ignore[arg-type]
        b.first_target((6.0, 6.0, 0.0))
        uz = sample(u, H, (6.0, 6.0))
        b.observe_stop(6.0, 6.0, uz, 0.005 * uz, False, 15)
        for k, (x, y) in enumerate(leg):
            uz = sample(u, H, (x, y))
            d = b.observe_sample(x, y, uz, 0.02 * uz, False, k)
            if d is not None:
                assert d.done
                return b, k, None
        x, y = leg[-1]
        b.pose = (x, y, 0.0)
        uz = sample(u, H, (x, y))
        return b, None, b.observe_stop(x, y, uz, 0.005 * uz, False, 15)

    b, ended, _ = run(strength_rel_sd=0.0)
    assert ended is not None                 # without either rule: done mid-leg ...
    c, c_sd = b.strength_posterior()
    assert c_sd > 0.3 * c                    # ... with the strength undetermined (sd 0.6 c)
    # the strength rule (the default, strength_rel_sd = 0.3): the leg goes on to its stop,
    # whose decision the region makes as before
    b, ended, d = run()
    assert ended is None and not b._strength_settled()
    assert d is not None and d.done and b.region_area() < 60.0
    b, ended, d = run(confirm_cm=6.0)
    assert ended is None and b.region_area() < 60.0
    ex, ey = b.point_estimate()
    assert math.hypot(ex - SOURCE[0], ey - SOURCE[1]) < 6.0
    assert min(math.hypot(ex - x, ey - y) for x, y in [*leg, (6.0, 6.0)]) > 6.0
    assert d is not None and d.done
    b, ended, d = run(confirm_cm=6.0, confirm_stops=True)
    assert ended is None
    assert d is not None and not d.done and d.target is not None and "confirm" in d.reason
    tx, ty = d.target
    ex, ey = b.point_estimate()
    assert math.hypot(tx - ex, ty - ey) < 6.0
    b.pose = (tx, ty, 0.0)
    uz = sample(u, H, (tx, ty))
    assert b.observe_stop(tx, ty, uz, 0.005 * uz, False, 15).done
