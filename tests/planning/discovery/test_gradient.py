"""Algorithm 2: the three-point gradient, the bang-bang actions and the probe sequence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.planning.discovery import (
    DiscoveryProblem,
    GradientSettings,
    Primitive,
    make_strategy,
)
from groundstation.planning.discovery.common import integrate_primitive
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
