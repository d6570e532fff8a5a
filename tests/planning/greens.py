"""Analytic Green's functions of -Δ with Dirichlet walls (references for the Poisson tests)."""

from __future__ import annotations

import numpy as np


def _strip(w: np.ndarray, w0: complex, L: float) -> np.ndarray:
    """Green's function of the strip 0 < y < L (conformal map to the half plane)."""
    a = np.pi * (w - w0) / (2 * L)
    b = np.pi * (w - np.conj(w0)) / (2 * L)
    return -(np.log(np.abs(np.sinh(a))) - np.log(np.abs(np.sinh(b)))) / (2 * np.pi)


def green_square(x: np.ndarray, y: np.ndarray, src: tuple[float, float], L: float,
                 terms: int = 12) -> np.ndarray:
    """G for the square [0, L]^2: strip solution plus odd images in x with period 2L.

    The strip terms decay like exp(-pi |dx| / (2L)) ... the series with ``terms`` images on
    each side is exact to far below 1e-10."""
    w = np.asarray(x, dtype=float) + 1j * np.asarray(y, dtype=float)
    x0, y0 = src
    g = np.zeros(w.shape)
    for k in range(-terms, terms + 1):
        g += _strip(w, complex(x0 + 2 * k * L, y0), L)
        g -= _strip(w, complex(-x0 + 2 * k * L, y0), L)
    return g


def green_disk(x: np.ndarray, y: np.ndarray, src: tuple[float, float],
               center: tuple[float, float], R: float) -> np.ndarray:
    """G for the disk |x - center| < R (method of images)."""
    zx, zy = src[0] - center[0], src[1] - center[1]
    px, py = np.asarray(x) - center[0], np.asarray(y) - center[1]
    r2 = zx * zx + zy * zy
    sx, sy = zx * R * R / r2, zy * R * R / r2
    d = np.hypot(px - zx, py - zy)
    ds = np.hypot(px - sx, py - sy)
    return -(np.log(d) - np.log(np.sqrt(r2) / R * ds)) / (2 * np.pi)
