"""The sensor model: a monotone curve ADC = f(gray), its working range, noise and inverse.

Fit (:func:`fit_calibration`):

1. group the samples by patch; each patch gives a mean, a standard deviation and a count;
2. sigma_adc is the pooled within-patch standard deviation
   ``sqrt(sum_p (n_p - 1) s_p^2 / sum_p (n_p - 1))``; patches whose mean lies within
   3 standard deviations of the ADC's ends (0 or 1023) are left out when others exist,
   since clipping there shrinks their spread;
3. the patch means are pooled per gray level (weighted by count) and made monotone by
   weighted isotonic regression (pool-adjacent-violators) in the direction of the data
   (increasing or decreasing ADC with gray); these are the curve's knots;
4. the curve is the monotone piecewise-cubic Hermite interpolant (PCHIP) through the knots,
   held constant outside the knots' span;
5. the working range is the longest gray interval on which the curve's slope magnitude is at
   least ``slope_threshold = slope_fraction * max slope`` (default fraction 0.06), the slope
   taken as the secant over a window of ``slope_window`` gray levels (default 16, two patch
   steps of the default strip) centred on each gray level, which averages the patch means'
   noise. The range's upper end ``range_max_gray`` is where the sensor stops telling grays
   apart (about 185 in the paper). On a noise-free paper-like curve whose slope vanishes as
   ``(knee - g)^0.5`` at the knee 185 this puts the end at 185.8; on a curve with a hard
   corner the end lies past the corner by less than half the window.

Apply: :meth:`Calibration.gray_from_adc` inverts the curve inside the working range;
readings beyond the curve's value at ``range_max_gray`` are flagged saturated (returned as
``range_max_gray``); readings beyond the value at ``range_min_gray`` are clamped there.
:class:`SignalModel` composes this with the floor's u <-> gray map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from scipy.interpolate import PchipInterpolator
from scipy.optimize import isotonic_regression

from calibration.errors import CalibrationError
from calibration.samples import ADC_MAX, Samples

FloatArray = npt.NDArray[np.float64]

DEFAULT_SLOPE_FRACTION = 0.06
DEFAULT_SLOPE_WINDOW = 16.0
_GRID_STEP = 0.125  # gray levels between evaluation points for the range search and inverse


@dataclass(frozen=True)
class PatchStat:
    """Summary of the repeated readings on one patch."""

    patch: int
    gray: float
    mean_adc: float
    std_adc: float  # sample standard deviation (ddof=1); 0 when n == 1
    n: int


@dataclass(frozen=True)
class Calibration:
    """One car's fitted sensor curve. Immutable; build it with :func:`fit_calibration` or
    :func:`calibration.calfile.load_calibration`.

    Gray levels are 0 (black) .. 255 (white); ADC values raw 10-bit counts.
    """

    knots_gray: tuple[float, ...]  # strictly increasing
    knots_adc: tuple[float, ...]  # monotone (non-strictly), same length
    range_min_gray: float
    range_max_gray: float
    sigma_adc: float
    slope_threshold: float  # ADC counts per gray level
    slope_window: float = DEFAULT_SLOPE_WINDOW
    car_id: str = "unknown"
    date: str = ""
    n_samples: int = 0
    rms_residual_adc: float = float("nan")
    patches: tuple[PatchStat, ...] = ()
    _curve: Any = field(init=False, repr=False, compare=False)
    _inv_adc: Any = field(init=False, repr=False, compare=False)
    _inv_gray: Any = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        kg = np.asarray(self.knots_gray, dtype=np.float64)
        ka = np.asarray(self.knots_adc, dtype=np.float64)
        if kg.ndim != 1 or kg.shape != ka.shape or kg.size < 2:
            raise ValueError("knots_gray and knots_adc need the same length >= 2")
        if not (np.all(np.isfinite(kg)) and np.all(np.isfinite(ka))):
            raise ValueError("knots must be finite")
        if np.any(np.diff(kg) <= 0):
            raise ValueError("knots_gray must be strictly increasing")
        d = np.diff(ka)
        if not (np.all(d >= 0) or np.all(d <= 0)):
            raise ValueError("knots_adc must be monotone")
        if not kg[0] <= self.range_min_gray < self.range_max_gray <= kg[-1]:
            raise ValueError("working range must lie inside the knots' span")
        if not (self.sigma_adc > 0 and math.isfinite(self.sigma_adc)):
            raise ValueError("sigma_adc must be positive and finite")
        if not (self.slope_threshold > 0 and math.isfinite(self.slope_threshold)):
            raise ValueError("slope_threshold must be positive and finite")
        curve = PchipInterpolator(kg, ka, extrapolate=False)
        object.__setattr__(self, "_curve", curve)
        # Inverse table over the working range, made strictly monotone in the curve's
        # direction so that np.interp is well defined even across a flat piece.
        n = max(2, math.ceil((self.range_max_gray - self.range_min_gray) / _GRID_STEP) + 1)
        g = np.linspace(self.range_min_gray, self.range_max_gray, n)
        v = self.direction * np.asarray(curve(g), dtype=np.float64)
        v = np.maximum.accumulate(v) + 1e-9 * np.arange(n)
        object.__setattr__(self, "_inv_adc", v)
        object.__setattr__(self, "_inv_gray", g)

    # -- the curve ---------------------------------------------------------------------
    @property
    def direction(self) -> int:
        """+1 when ADC grows with gray, -1 when it falls."""
        return 1 if self.knots_adc[-1] >= self.knots_adc[0] else -1

    def _clip_gray(self, gray: npt.ArrayLike) -> FloatArray:
        g = np.asarray(gray, dtype=np.float64)
        return np.clip(g, self.knots_gray[0], self.knots_gray[-1])

    def adc_from_gray(self, gray: npt.ArrayLike) -> FloatArray:
        """The fitted mean reading f(gray); gray outside the knots' span is held at the end."""
        return np.asarray(self._curve(self._clip_gray(gray)), dtype=np.float64)

    def slope(self, gray: npt.ArrayLike) -> FloatArray:
        """df/dgray in ADC per gray level (signed)."""
        return np.asarray(self._curve(self._clip_gray(gray), 1), dtype=np.float64)

    @property
    def adc_at_range_max(self) -> float:
        """The reading at the working range's upper end: the saturation level."""
        return float(self.adc_from_gray(self.range_max_gray))

    @property
    def adc_at_range_min(self) -> float:
        return float(self.adc_from_gray(self.range_min_gray))

    def gray_from_adc(self, adc: npt.ArrayLike) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Invert the curve: ``(gray, saturated)``, arrays of the input's shape.

        Inside the working range gray = f^-1(adc). Readings beyond f(range_max_gray) are
        saturated: gray is ``range_max_gray`` and the mask is True. Readings beyond
        f(range_min_gray) are clamped to ``range_min_gray`` (mask False). NaN stays NaN.
        """
        a = np.asarray(adc, dtype=np.float64)
        gray = np.interp(self.direction * a, self._inv_adc, self._inv_gray)
        # Two Newton steps on the spline itself make the table's answer exact to rounding.
        lo, hi = self.range_min_gray, self.range_max_gray
        inside = (gray > lo) & (gray < hi)
        for _ in range(2):
            d = np.asarray(self._curve(gray, 1), dtype=np.float64)
            step = np.where(
                inside & (np.abs(d) > 1e-12),
                (np.asarray(self._curve(gray), dtype=np.float64) - a) / np.where(d == 0, 1.0, d),
                0.0,
            )
            gray = np.clip(gray - np.nan_to_num(step), lo, hi)
        saturated = self.direction * (a - self.adc_at_range_max) > 0
        gray = np.where(np.isnan(a), np.nan, gray)
        return np.asarray(gray, dtype=np.float64), np.asarray(saturated, dtype=np.bool_)

    def sigma_gray(self, gray: npt.ArrayLike) -> FloatArray:
        """Standard deviation of a single reading's inverse, in gray levels:
        ``sigma_adc / |f'(gray)|``, the slope floored at ``slope_threshold``."""
        s = np.maximum(np.abs(self.slope(gray)), self.slope_threshold)
        return np.asarray(self.sigma_adc / s, dtype=np.float64)


class GrayMap(Protocol):
    """What :class:`SignalModel` needs of the floor's print map (``calibration.floormap``)."""

    def u_from_gray(self, gray: Any) -> Any: ...

    def du_dgray(self, gray: Any) -> Any: ...


@dataclass(frozen=True)
class SignalModel:
    """ADC reading -> signal u, composing a car's :class:`Calibration` with the floor's map.

    ``sigma_u = sigma_adc * |dgray/dADC| * |du/dgray|``, which grows where the curve flattens.
    """

    calibration: Calibration
    floormap: GrayMap

    @property
    def u_saturation(self) -> float:
        """The censoring threshold: the signal at the working range's upper end. A saturated
        reading says only that u is at or beyond this level."""
        return float(np.asarray(self.floormap.u_from_gray(self.calibration.range_max_gray)))

    def u_from_adc(
        self, adc: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
        """``(u, sigma_u, saturated)`` for readings ``adc`` (any shape, output same shape).

        For saturated readings u is ``u_saturation`` and sigma_u the value at the range's
        end (finite); treat them as censored (u >= u_saturation), not as measurements.
        """
        gray, saturated = self.calibration.gray_from_adc(adc)
        u = np.asarray(self.floormap.u_from_gray(gray), dtype=np.float64)
        dudg = np.abs(np.asarray(self.floormap.du_dgray(gray), dtype=np.float64))
        sigma_u = self.calibration.sigma_gray(gray) * dudg
        return u, np.asarray(sigma_u, dtype=np.float64), saturated


# -- fitting ----------------------------------------------------------------------------


def patch_stats(samples: Samples) -> tuple[PatchStat, ...]:
    """Per-patch mean, std and count, ordered by (gray, patch)."""
    out: list[PatchStat] = []
    for p in np.unique(samples.patch):
        sel = samples.patch == p
        grays = np.unique(samples.gray[sel])
        if grays.size != 1:
            raise CalibrationError(
                f"patch {int(p)} has samples of several gray levels "
                f"({', '.join(f'{g:g}' for g in grays[:4])})"
            )
        a = samples.adc[sel]
        std = float(np.std(a, ddof=1)) if a.size > 1 else 0.0
        out.append(PatchStat(int(p), float(grays[0]), float(np.mean(a)), std, int(a.size)))
    out.sort(key=lambda s: (s.gray, s.patch))
    return tuple(out)


def pooled_sigma(stats: tuple[PatchStat, ...], adc_max: float = ADC_MAX) -> float:
    """Pooled within-patch standard deviation; clipped patches excluded when possible."""
    usable = [s for s in stats if s.n >= 2]
    if not usable:
        raise CalibrationError("no patch has two samples or more: cannot estimate the noise")
    first = _pool(usable)
    unclipped = [s for s in usable if 3 * first <= s.mean_adc <= adc_max - 3 * first]
    sigma = _pool(unclipped) if unclipped else first
    if not sigma > 0:
        raise CalibrationError("every patch's readings are identical: the noise is zero")
    return sigma


def _pool(stats: list[PatchStat]) -> float:
    dof = sum(s.n - 1 for s in stats)
    return math.sqrt(sum((s.n - 1) * s.std_adc**2 for s in stats) / dof)


def find_working_range(
    curve: PchipInterpolator,
    lo: float,
    hi: float,
    slope_fraction: float = DEFAULT_SLOPE_FRACTION,
    window: float = DEFAULT_SLOPE_WINDOW,
) -> tuple[float, float, float]:
    """``(range_min, range_max, slope_threshold)`` of a monotone curve on [lo, hi].

    The slope at g is the secant ``|f(g + w/2) - f(g - w/2)| / w`` (the window shrunk at the
    ends); the range is the longest interval where it is >= ``slope_fraction`` times its
    maximum, its ends refined by linear interpolation of the slope between grid points.
    """
    n = max(3, math.ceil((hi - lo) / _GRID_STEP) + 1)
    g = np.linspace(lo, hi, n)
    a = np.clip(g - window / 2, lo, hi)
    b = np.clip(g + window / 2, lo, hi)
    s = np.abs(np.asarray(curve(b)) - np.asarray(curve(a))) / (b - a)
    smax = float(np.max(s))
    if not smax > 0:
        raise CalibrationError("the readings do not change with gray: no working range")
    thr = slope_fraction * smax
    ok = s >= thr
    # longest run of True
    best = (0, 0)
    start = None
    for i, flag in enumerate(np.append(ok, False)):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    i0, i1 = best[0], best[1] - 1

    def cross(i_in: int, i_out: int) -> float:
        # gray between grid points i_in (slope >= thr) and i_out (slope < thr) where s == thr
        s_in, s_out = s[i_in], s[i_out]
        t = (s_in - thr) / (s_in - s_out) if s_in != s_out else 0.0
        return float(g[i_in] + t * (g[i_out] - g[i_in]))

    rmin = float(g[i0]) if i0 == 0 else cross(i0, i0 - 1)
    rmax = float(g[i1]) if i1 == n - 1 else cross(i1, i1 + 1)
    if not rmax > rmin:
        raise CalibrationError("the working range is empty")
    return rmin, rmax, thr


def fit_calibration(
    samples: Samples,
    *,
    car_id: str = "unknown",
    date: str = "",
    slope_fraction: float = DEFAULT_SLOPE_FRACTION,
    slope_window: float = DEFAULT_SLOPE_WINDOW,
) -> Calibration:
    """Fit the curve, the working range and the noise to ``samples`` (see the module doc)."""
    stats = patch_stats(samples)
    grays = np.unique(samples.gray)
    if grays.size < 2:
        raise CalibrationError(
            f"samples of one gray level only ({grays[0]:g}); need two patches or more"
        )
    sigma = pooled_sigma(stats)
    means = np.array([np.mean(samples.adc[samples.gray == g]) for g in grays])
    counts = np.array([np.count_nonzero(samples.gray == g) for g in grays], dtype=np.float64)
    increasing = bool(np.polyfit(grays, means, 1, w=np.sqrt(counts))[0] >= 0)
    iso = np.asarray(isotonic_regression(means, weights=counts, increasing=increasing).x)
    curve = PchipInterpolator(grays, iso, extrapolate=False)
    rmin, rmax, thr = find_working_range(
        curve, float(grays[0]), float(grays[-1]), slope_fraction, slope_window
    )
    resid = samples.adc - np.asarray(curve(samples.gray))
    return Calibration(
        knots_gray=tuple(float(x) for x in grays),
        knots_adc=tuple(float(x) for x in iso),
        range_min_gray=rmin,
        range_max_gray=rmax,
        sigma_adc=sigma,
        slope_threshold=thr,
        slope_window=slope_window,
        car_id=car_id,
        date=date,
        n_samples=len(samples),
        rms_residual_adc=float(np.sqrt(np.mean(resid**2))),
        patches=stats,
    )
