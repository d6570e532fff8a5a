"""Algorithm 2: the three-point gradient, the bang-bang actions and the probe sequence."""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np
import pytest

from groundstation.planning.discovery import (
    AdcModel,
    Decision,
    DiscoveryProblem,
    GradientSettings,
    Primitive,
    make_strategy,
)
from groundstation.planning.discovery.common import bilinear, integrate_primitive
from groundstation.planning.discovery.gradient import Gradient, bang_bang_actions, plane_gradient
from tests.planning.discovery.reference import DenseGreen, box_mask


def test_plane_gradient_is_exact_for_a_plane() -> None:
    pts = np.array([[10.0, 10.0], [7.0, 9.5], [9.0, 14.0]])
    vals = 2.0 + 0.3 * pts[:, 0] - 0.7 * pts[:, 1]
    g = plane_gradient(pts, vals)
    assert g is not None
    np.testing.assert_allclose(g, np.array([0.3, -0.7]), rtol=1e-12)
    assert plane_gradient(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]), vals) is None


def test_six_actions_and_arcs() -> None:
    acts = bang_bang_actions(15.0, 5.0)
    assert len(acts) == 6 and len(set(acts)) == 6
    assert {a.direction for a in acts} == {1, -1}
    assert {round(a.curvature * 15.0) for a in acts} == {-1, 0, 1}
    # a quarter circle to the left from heading 0
    x, y, th = integrate_primitive((0.0, 0.0, 0.0), Primitive(1 / 15.0, 1, 15.0 * math.pi / 2))
    assert (x, y, th) == pytest.approx((15.0, 15.0, math.pi / 2))
    # reverse straight
    assert integrate_primitive((1.0, 2.0, 0.0), Primitive(0.0, -1, 3.0))[:2] == pytest.approx(
        (-2.0, 2.0)
    )


def _strategy(d: float = 15.0) -> Gradient:
    free = box_mask(40, 40)
    green = DenseGreen(box_mask(5, 5), 1.0)  # unused by Algorithm 2
    prob = DiscoveryProblem(
        free=free, h=2.0, green=green, start=(20.0, 20.0, 0.0), u_saturation=1.0, clearance_cm=4.0
    )
    s = make_strategy("gradient", prob, GradientSettings(i_min=0.1, step=4.0, probe=3.0, d=d))
    assert isinstance(s, Gradient)
    return s


def test_probe_sequence_then_a_step_up_the_gradient() -> None:
    s = _strategy()

    def field(x: float, y: float) -> float:  # a plane rising towards +y
        return 0.2 + 0.01 * y

    pose = (40.0, 40.0, 0.0)
    d = s.first_target(pose)
    assert d.maneuver == ()
    d = s.observe_stop(pose[0], pose[1], field(*pose[:2]), 0.001, False, 10)
    assert (
        d.maneuver is not None and d.maneuver[0].direction == -1 and d.maneuver[0].curvature == 0.0
    )
    pose = integrate_primitive(pose, d.maneuver[0])
    d = s.observe_stop(pose[0], pose[1], field(*pose[:2]), 0.001, False, 10)
    assert (
        d.maneuver is not None and d.maneuver[0].direction == 1 and d.maneuver[0].curvature != 0.0
    )
    pose = integrate_primitive(pose, d.maneuver[0])
    d = s.observe_stop(pose[0], pose[1], field(*pose[:2]), 0.001, False, 10)
    gx, gy = s.gradients[-1][2:]
    assert math.atan2(gy, gx) == pytest.approx(math.pi / 2, abs=1e-6)
    assert d.maneuver is not None
    step = d.maneuver[0]
    end = integrate_primitive(pose, step)
    # of the six actions the chosen one moves most nearly along +y
    best = max(
        bang_bang_actions(15.0, 4.0),
        key=lambda a: math.cos(
            math.atan2(*(np.array(integrate_primitive(pose, a)[1::-1]) - np.array(pose[1::-1])))
            - math.pi / 2
        ),
    )
    assert step == best
    assert end[1] > pose[1]
    # reaching I_max ends the search at that point
    d = s.observe_stop(end[0], end[1], 1.0, 0.001, True, 10)
    assert d.done
    assert s.estimate().position == pytest.approx(end[:2])


def test_weak_signal_explores_d_apart() -> None:
    s = _strategy(d=10.0)
    pts = [(20.0, 20.0)]
    s.first_target((20.0, 20.0, 0.0))
    for _ in range(5):
        d = s.observe_stop(pts[-1][0], pts[-1][1], 0.01, 0.001, False, 10)
        assert d.target is not None
        for p in pts:
            assert math.hypot(d.target[0] - p[0], d.target[1] - p[1]) >= 10.0 - 1e-9
        pts.append(d.target)


@functools.lru_cache(maxsize=1)
def _box_green() -> DenseGreen:
    return DenseGreen(box_mask(31, 31), 2.0)


def _flat_top_problem(sigma_adc: float) -> tuple[DiscoveryProblem, np.ndarray, tuple[float, float]]:
    """A 60 cm box (h = 2 cm) with a source off the nodes and a sensor that saturates
    within 6 cm of it (ADC linear in ln u, flat above the mean u on the 6 cm ring)."""
    green = _box_green()
    h, free = green.h, green.free
    src = (31.3, 28.6)
    f = green.field(src)
    ang = np.linspace(0.0, 2 * np.pi, 36, endpoint=False)
    ring = np.stack([src[0] + 6 * np.cos(ang), src[1] + 6 * np.sin(ang)], axis=1)
    usat = float(np.mean(bilinear(f, h, ring)))

    def adc_mean(u: np.ndarray) -> np.ndarray:
        uu = np.clip(np.asarray(u, dtype=float), 1e-9, usat)
        return np.asarray(900.0 + 120.0 * np.log(uu / usat))

    am = AdcModel(adc_mean=adc_mean, sigma_adc=sigma_adc, adc_saturation=900.0)
    prob = DiscoveryProblem(free=free, h=h, green=green, start=(10.0, 10.0, 0.5),
                            u_saturation=usat, clearance_cm=4.0, adc_model=am)
    return prob, f, src


def _feed(s: Gradient, f: np.ndarray, points: list[tuple[float, float]]) -> Decision:
    """Noise-free stops at ``points``: the reading is the field clipped at saturation."""
    usat = s.problem.u_saturation
    assert usat is not None
    s.first_target((10.0, 10.0, 0.5))
    d = Decision(done=True)
    for x, y in points:
        u = float(bilinear(f, s.h, np.array([[x, y]]))[0])
        d = s.observe_stop(x, y, min(u, usat), 1e-3, u >= usat, 15)
    return d


#: an approach from the south-west: six readings outside the saturated disk (7-20 cm from
#: the source), then one 4.4 cm from it, inside the disk (saturated)
APPROACH = [(14.0, 18.0), (16.0, 14.0), (20.0, 17.0), (22.0, 21.0), (19.0, 24.0),
            (25.0, 23.0), (28.3, 25.5)]


def test_fit_finds_the_source_inside_the_flat_top_disk() -> None:
    prob, f, src = _flat_top_problem(sigma_adc=6.0)
    # paper-exact: the estimate is the saturated stop, anywhere in the disk
    s = make_strategy("gradient", prob, GradientSettings.preset("paper"))
    assert isinstance(s, Gradient)
    d = _feed(s, f, APPROACH)
    assert d.done and s.estimate().position == pytest.approx(APPROACH[-1])
    assert math.dist(s.estimate().position, src) > 4.0
    # the fit: the readings outside the disk place the source within 0.5 cm
    s = make_strategy("gradient", prob, GradientSettings.preset("fit"))
    assert isinstance(s, Gradient)
    d = _feed(s, f, APPROACH)
    assert d.done and "best fit of 7 stops" in d.reason
    assert math.dist(s.estimate().position, src) < 0.5
    assert math.dist(s.fit_source() or (0.0, 0.0), src) < 0.5
    # the fitted field's gradient steered the steps (the plane's gradients are still kept)
    assert len(s.fits) >= 3 and len(s.gradients) == 2


def test_refine_stop_where_the_plausible_fits_disagree() -> None:
    # noisier readings: the fits that explain them nearly as well spread over > 1.5 cm, so
    # one more stop is taken where their predictions differ most, then the fit is final
    prob, f, src = _flat_top_problem(sigma_adc=40.0)
    s = make_strategy("gradient", prob, GradientSettings.preset("fit"))
    assert isinstance(s, Gradient)
    d = _feed(s, f, APPROACH)
    assert not d.done and d.target is not None and "differ most" in d.reason
    assert s.reachable[round(d.target[1] / s.h), round(d.target[0] / s.h)]
    assert all(math.dist(d.target, p) > 2.0 for p in APPROACH)
    before = math.dist(s.estimate().position, src)
    u = float(bilinear(f, s.h, np.array([d.target]))[0])
    assert prob.u_saturation is not None
    d = s.observe_stop(d.target[0], d.target[1], min(u, prob.u_saturation), 1e-3,
                       u >= prob.u_saturation, 15)
    assert d.done and "refine stop" in d.reason and s.estimate().stops == len(APPROACH) + 1
    assert math.dist(s.estimate().position, src) <= max(before, 1.0)
    # without the ADC model the preset falls back to the stop itself
    s = make_strategy("gradient", replace(prob, adc_model=None), GradientSettings.preset("fit"))
    assert isinstance(s, Gradient)
    d = _feed(s, f, APPROACH)
    assert d.done and s.estimate().position == pytest.approx(APPROACH[-1])
