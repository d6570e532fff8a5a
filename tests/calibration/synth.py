"""Synthetic sensor data drawn from Fig. 3-like curves (flat above a knee, Gaussian noise)."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np
import numpy.typing as npt
from scipy.interpolate import PchipInterpolator

from calibration.model import find_working_range
from calibration.samples import Samples

Curve = Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]]
LEVELS = [*range(0, 256, 8), 255]


def power_knee(
    gray: npt.ArrayLike,
    knee: float = 185.0,
    exponent: float = 1.5,
    dark: float = 95.0,
    bright: float = 870.0,
    decreasing: bool = False,
) -> npt.NDArray[np.float64]:
    """Rises from ``dark`` at gray 0 to ``bright`` at the knee, as ``1 - (1 - g/knee)^exponent``
    (its slope vanishes at the knee), flat beyond."""
    g = np.asarray(gray, dtype=np.float64)
    r = np.clip(1.0 - g / knee, 0.0, 1.0)
    shape = 1.0 - r**exponent
    return bright - (bright - dark) * shape if decreasing else dark + (bright - dark) * shape


def soft_knee(
    gray: npt.ArrayLike,
    knee: float = 185.0,
    softness: float = 3.0,
    black: float = 140.0,
    span: float = 760.0,
) -> npt.NDArray[np.float64]:
    """A concave rise whose slope stays large up to the knee, then a softplus corner of width
    ``softness`` gray levels to a flat top: a harder knee than :func:`power_knee`."""
    g = np.asarray(gray, dtype=np.float64)
    gk = knee - softness * np.logaddexp(0.0, (knee - g) / softness)
    return black + span * (1 - np.exp(-gk / 120.0)) / (1 - np.exp(-knee / 120.0))


def curve(kind: str = "power", **params: float) -> Curve:
    fn: Callable[..., npt.NDArray[np.float64]] = power_knee if kind == "power" else soft_knee
    return partial(fn, **params)


def draw(
    seed: int,
    f: Curve | None = None,
    *,
    levels: list[int] | None = None,
    n: int = 100,
    sigma: float = 12.0,
) -> Samples:
    """``n`` integer, clipped readings per level (one patch per level)."""
    rng = np.random.default_rng(seed)
    fn = f if f is not None else curve()
    lv = levels if levels is not None else LEVELS
    gray = np.repeat(np.asarray(lv, dtype=np.float64), n)
    adc = np.clip(np.round(fn(gray) + rng.normal(0.0, sigma, gray.size)), 0, 1023)
    patch = np.repeat(np.arange(len(lv), dtype=np.int64), n)
    return Samples(gray=gray, adc=adc, patch=patch)


def true_range(f: Curve | None = None) -> tuple[float, float]:
    """The working range of the noise-free curve by the fit's own definition, computed on a
    dense exact copy of the curve."""
    fn = f if f is not None else curve()
    g = np.linspace(0.0, 255.0, 4081)
    lo, hi, _ = find_working_range(PchipInterpolator(g, fn(g)), 0.0, 255.0)
    return lo, hi
