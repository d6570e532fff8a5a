"""The curve fit, working range, noise estimate, inverse and signal model on synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import PchipInterpolator

from calibration.errors import CalibrationError
from calibration.floormap import FloorMap
from calibration.model import Calibration, SignalModel, find_working_range, fit_calibration
from calibration.samples import Samples
from tests.calibration.synth import Curve, curve, draw, true_range


def _rms_in_range(cal: Calibration, hi: float, f: Curve) -> float:
    g = np.linspace(0.0, min(cal.range_max_gray, hi), 800)
    return float(np.sqrt(np.mean((cal.adc_from_gray(g) - f(g)) ** 2)))


@pytest.mark.parametrize("seed", range(5))
def test_fit_recovers_fig3_curve(seed: int) -> None:
    cal = fit_calibration(draw(seed))
    _, hi = true_range()
    assert abs(hi - 185.0) < 1.0  # the definition puts the paper's knee where the paper does
    assert _rms_in_range(cal, hi, curve()) < 2.0
    assert abs(cal.range_max_gray - 185.0) <= 5.0
    assert abs(cal.sigma_adc / 12.0 - 1.0) < 0.10
    assert cal.range_min_gray == 0.0
    assert cal.direction == 1
    assert cal.n_samples == 33 * 100 and len(cal.patches) == 33
    assert 11.0 < cal.rms_residual_adc < 13.0  # per-sample residual ~ sigma


@pytest.mark.parametrize(
    ("kind", "params"),
    [
        ("power", {"knee": 150.0, "exponent": 2.0}),
        ("power", {"knee": 200.0, "exponent": 1.2}),
        ("power", {"decreasing": True}),
        ("soft", {"softness": 0.5}),
        ("soft", {"knee": 170.0, "softness": 6.0}),
    ],
)
def test_fit_other_curves(kind: str, params: dict[str, float]) -> None:
    f = curve(kind, **params)
    cal = fit_calibration(draw(11, f))
    _lo, hi = true_range(f)
    assert abs(cal.range_max_gray - hi) <= 5.0
    if kind == "soft":  # a hard corner: the end lies past it by less than half the window
        knee = params.get("knee", 185.0)
        assert knee <= hi <= knee + cal.slope_window / 2
    assert _rms_in_range(cal, hi, f) < 2.0
    assert cal.direction == (-1 if params.get("decreasing") else 1)
    assert abs(cal.sigma_adc / 12.0 - 1.0) < 0.10


def test_sigma_is_pooled_within_patches_not_around_the_curve() -> None:
    # A per-patch offset (print variation) must not enter sigma: only repeats do.
    s = draw(3, sigma=5.0)
    offsets = np.random.default_rng(0).normal(0, 20, 33)[s.patch]
    cal = fit_calibration(Samples(s.gray, np.clip(s.adc + offsets, 0, 1023), s.patch))
    assert abs(cal.sigma_adc / 5.0 - 1.0) < 0.10


def test_clipped_patches_left_out_of_sigma() -> None:
    # The curve runs into the ADC's top: clipping there shrinks the spread.
    cal = fit_calibration(draw(5, curve(dark=600.0, bright=1040.0)))
    assert max(p.mean_adc for p in cal.patches) > 1015
    assert abs(cal.sigma_adc / 12.0 - 1.0) < 0.10


def test_inverse_inside_range_saturation_and_clamping() -> None:
    cal = fit_calibration(draw(1))
    g = np.linspace(0.0, cal.range_max_gray, 300)
    back, sat = cal.gray_from_adc(cal.adc_from_gray(g))
    assert np.max(np.abs(back - g)) < 1e-3
    assert not sat.any()
    top = cal.adc_at_range_max
    gray, sat = cal.gray_from_adc([top + 0.5, top + 40, 1023])
    assert sat.all() and np.allclose(gray, cal.range_max_gray)
    gray, sat = cal.gray_from_adc([0.0, cal.adc_at_range_min - 1])
    assert not sat.any() and np.allclose(gray, cal.range_min_gray)
    gray, sat = cal.gray_from_adc(np.array([[np.nan, 500.0]]))
    assert gray.shape == (1, 2) and math.isnan(gray[0, 0]) and not sat[0, 0]


def test_sigma_gray_grows_where_the_curve_flattens() -> None:
    cal = fit_calibration(draw(2))
    sg = cal.sigma_gray([10.0, 100.0, 170.0, cal.range_max_gray])
    assert np.all(np.diff(sg) > 0)
    assert sg[0] == pytest.approx(cal.sigma_adc / abs(float(cal.slope(10.0))))
    assert sg[-1] <= cal.sigma_adc / cal.slope_threshold + 1e-9


def test_signal_model_composes_with_the_floor_map() -> None:
    cal = fit_calibration(draw(4))
    fm = FloorMap(kind="log", u_lo=1e-3, u_hi=2.0)
    sm = SignalModel(cal, fm)
    g = np.array([20.0, 90.0, 160.0])
    adc = cal.adc_from_gray(g)
    u, su, sat = sm.u_from_adc(adc)
    assert not sat.any()
    assert np.allclose(u, fm.u_from_gray(g), rtol=1e-5)
    # sigma_u = sigma_adc * |d u / d adc|, the derivative taken numerically on the composition
    h = 1e-3
    du_dadc = (sm.u_from_adc(adc + h)[0] - sm.u_from_adc(adc - h)[0]) / (2 * h)
    assert np.allclose(su, cal.sigma_adc * np.abs(du_dadc), rtol=1e-3)
    assert sm.u_saturation == pytest.approx(float(fm.u_from_gray(np.asarray(cal.range_max_gray))))
    u2, su2, sat2 = sm.u_from_adc([cal.adc_at_range_max + 30])
    assert sat2[0] and u2[0] == pytest.approx(sm.u_saturation) and math.isfinite(su2[0])


@pytest.mark.parametrize(
    ("samples", "needle"),
    [
        (Samples(np.full(10, 50.0), np.arange(10.0) + 300, np.zeros(10, np.int64)), "one gray level"),
        (Samples(np.repeat([0.0, 100.0], 5), np.repeat([200.0, 600.0], 5),
                 np.repeat([0, 1], 5).astype(np.int64)), "noise is zero"),
        (Samples(np.array([0.0, 100.0]), np.array([200.0, 600.0]), np.array([0, 1])), "two samples"),
        (Samples(np.array([0.0, 100.0, 100.0]), np.array([200.0, 600.0, 610.0]),
                 np.array([0, 0, 1])), "several gray levels"),
        (Samples(np.repeat([0.0, 100.0], 5), np.full(10, 500.0) + np.tile([0, 1, 2, 3, 4], 2),
                 np.repeat([0, 1], 5).astype(np.int64)), "do not change with gray"),
    ],
)
def test_impossible_fits_raise(samples: Samples, needle: str) -> None:
    with pytest.raises(CalibrationError, match=needle):
        fit_calibration(samples)


def test_calibration_rejects_bad_knots() -> None:
    ok = {"knots_gray": (0.0, 100.0, 200.0), "knots_adc": (100.0, 500.0, 600.0),
          "range_min_gray": 0.0, "range_max_gray": 150.0, "sigma_adc": 12.0,
          "slope_threshold": 0.5}
    Calibration(**ok)  # type: ignore[arg-type]
    for change in ({"knots_adc": (100.0, 700.0, 600.0)}, {"knots_gray": (0.0, 200.0, 100.0)},
                   {"range_max_gray": 230.0}, {"sigma_adc": 0.0}, {"slope_threshold": -1.0}):
        with pytest.raises(ValueError):
            Calibration(**{**ok, **change})  # type: ignore[arg-type]


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    steps=st.lists(st.floats(0.0, 40.0), min_size=3, max_size=20),
    decreasing=st.booleans(),
    where=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=20),
)
def test_inverse_round_trip_on_any_monotone_curve(
    steps: list[float], decreasing: bool, where: list[float]
) -> None:
    if sum(steps) < 1.0:
        steps = [*steps, 5.0]
    adc = 100.0 + np.concatenate([[0.0], np.cumsum(steps)])
    if decreasing:
        adc = adc[::-1].copy()
    kg = np.linspace(0.0, 255.0, adc.size)
    curve = PchipInterpolator(kg, adc)
    lo, hi, thr = find_working_range(curve, 0.0, 255.0)
    cal = Calibration(tuple(kg), tuple(adc), lo, hi, 12.0, thr)
    g = lo + (hi - lo) * np.asarray(where)
    back, sat = cal.gray_from_adc(cal.adc_from_gray(g))
    # where the curve is strictly monotone the inverse is exact; on a flat piece inside the
    # range any gray of the piece is an answer, so compare readings, not grays
    assert np.allclose(cal.adc_from_gray(back), cal.adc_from_gray(g), atol=1e-6)
    assert not sat.any()
    assert np.all((back >= lo) & (back <= hi))
    assert np.all(cal.sigma_gray(g) > 0) and np.all(cal.sigma_gray(g) <= 12.0 / thr + 1e-9)
