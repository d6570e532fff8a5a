"""The Bayesian mode's likelihood: the compiled updates of the posterior over (source node,
ln strength) from uncensored, censored and ADC-binned readings (see :mod:`.strategy` for the
model they implement).

Shapes: ``n`` free nodes, ``L`` ln-strength cells; the sums ``W``, ``S1`` (n,), ``S2`` (n,)
and the censored log-likelihood grid ``lc`` (L, n).
"""

from __future__ import annotations

import math

import numba
import numpy as np

#: smallest probability kept before a logarithm
_TINY = 1e-300

@numba.njit(cache=True, fastmath=False)
def _accumulate(
    rows: np.ndarray, wts: np.ndarray, lu: float, w: float, s1: np.ndarray, s2: np.ndarray
) -> None:  # pragma: no cover - compiled
    """S1 += w a, S2 += w a^2 with a = lu - ln(sum_k wts[k] rows[k]) over the n nodes."""
    n = s1.shape[0]
    for i in range(n):
        g = 0.0
        for k in range(rows.shape[0]):
            g += wts[k] * rows[k, i]
        if g < 1e-300:
            g = 1e-300
        a = lu - math.log(g)
        s1[i] += w * a
        s2[i] += w * a * a


@numba.njit(cache=True)
def _log_ndtr_scalar(z: float) -> float:  # pragma: no cover - compiled
    if z > -20.0:
        return math.log(0.5 * math.erfc(-z / math.sqrt(2.0)))
    # asymptotic expansion for the far lower tail
    return -0.5 * z * z - math.log(-z) - 0.5 * math.log(2.0 * math.pi)


@numba.njit(cache=True)
def _gauss_logpost(
    s1: np.ndarray, s2: np.ndarray, W: float, l_lo: float, l_hi: float, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """-0.5 (S2 - S1^2/W) + log(Phi(zb) - Phi(za)) per node (the l prior integrated)."""
    sw = math.sqrt(W)
    for i in range(s1.shape[0]):
        mu = s1[i] / W
        r = s2[i] - s1[i] * mu
        if r < 0.0:
            r = 0.0
        za = (l_lo - mu) * sw
        zb = (l_hi - mu) * sw
        if zb < 0.0:
            la, lb = _log_ndtr_scalar(za), _log_ndtr_scalar(zb)
        else:
            la, lb = _log_ndtr_scalar(-zb), _log_ndtr_scalar(-za)
        d = la - lb
        if d > -1e-16:
            d = -1e-16
        out[i] = -0.5 * r + lb + math.log1p(-math.exp(d))


@numba.njit(cache=True)
def _cell_logmass(mu: float, sw: float, e0: float, e1: float) -> float:  # pragma: no cover
    """log of the N(mu, 1/sw^2) mass on [e0, e1] (up to the Gaussian's constant)."""
    if (e1 - mu) < 0.0:
        la, lb = _log_ndtr_scalar((e0 - mu) * sw), _log_ndtr_scalar((e1 - mu) * sw)
    else:
        la, lb = _log_ndtr_scalar(-(e1 - mu) * sw), _log_ndtr_scalar(-(e0 - mu) * sw)
    d = la - lb
    if d > -1e-16:
        d = -1e-16
    return lb + math.log1p(-math.exp(d))


@numba.njit(cache=True)
def _censored_logpost(
    s1: np.ndarray, s2: np.ndarray, W: float, edges: np.ndarray, lc: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """Per node: log sum_j [Gaussian part integrated over l cell j] * exp(Lc[j]) (fused).

    A cell's Gaussian mass is at most ``0.5 exp(-a^2 / 2)``, ``a`` the distance in sd from
    the mean to the cell's nearer edge (1 inside it): cells whose bound with their Lc lies
    more than 40 below the best cell's exact term are left out (relative error < 32 e^-40),
    so most nodes cost a few normal tails instead of one per cell edge."""
    nl = edges.shape[0] - 1
    sw = math.sqrt(W) if W > 0 else 0.0
    width = edges[1] - edges[0]
    ub = np.empty(nl)
    tmp = np.empty(nl)
    for i in range(s1.shape[0]):
        mu = s1[i] / W if W > 0 else 0.0
        r = s2[i] - s1[i] * mu if W > 0 else 0.0
        if r < 0.0:
            r = 0.0
        if W <= 0:
            m = -1e300
            for j in range(nl):
                v = math.log(width) + lc[j, i]
                tmp[j] = v
                if v > m:
                    m = v
            acc = 0.0
            for j in range(nl):
                acc += math.exp(tmp[j] - m)
            out[i] = -0.5 * r + m + math.log(acc)
            continue
        jb = 0
        for j in range(nl):
            if mu < edges[j]:
                a = (edges[j] - mu) * sw
            elif mu > edges[j + 1]:
                a = (mu - edges[j + 1]) * sw
            else:
                a = 0.0
            ub[j] = (-0.6931471805599453 - 0.5 * a * a if a > 0.0 else 0.0) + lc[j, i]
            if ub[j] > ub[jb]:
                jb = j
        m = _cell_logmass(mu, sw, edges[jb], edges[jb + 1]) + lc[jb, i]
        cut = m - 40.0
        for j in range(nl):
            if j == jb:
                tmp[j] = m
            elif ub[j] > cut:
                tmp[j] = _cell_logmass(mu, sw, edges[j], edges[j + 1]) + lc[j, i]
            else:
                tmp[j] = -1e300
        mm = m
        for j in range(nl):
            if tmp[j] > mm:
                mm = tmp[j]
        acc = 0.0
        for j in range(nl):
            if tmp[j] > -1e299:
                acc += math.exp(tmp[j] - mm)
        out[i] = -0.5 * r + mm + math.log(acc)


@numba.njit(cache=True)
def _censored_update(
    rows: np.ndarray,
    wts: np.ndarray,
    l_mid: np.ndarray,
    level: float,
    tau: float,
    side: int,
    lc: np.ndarray,
) -> None:  # pragma: no cover
    """Lc[j, i] += log Phi(side * (l_j + ln g_i - level) / tau), g = sum_k wts[k] rows[k]."""
    for i in range(rows.shape[1]):
        g = 0.0
        for k in range(rows.shape[0]):
            g += wts[k] * rows[k, i]
        if g < 1e-300:
            g = 1e-300
        lg = math.log(g)
        for j in range(l_mid.shape[0]):
            lc[j, i] += _log_ndtr_scalar(side * (l_mid[j] + lg - level) / tau)


@numba.njit(cache=True)
def _interp_uniform(x: float, x0: float, dx: float, tab: np.ndarray) -> float:  # pragma: no cover
    """Linear interpolation on a uniform table starting at x0 with step dx (held at the ends)."""
    t = (x - x0) / dx
    if t <= 0.0:
        return tab[0]
    n = tab.shape[0]
    if t >= n - 1:
        return tab[n - 1]
    k = int(t)
    f = t - k
    return tab[k] * (1.0 - f) + tab[k + 1] * f


@numba.njit(cache=True)
def _table_update(
    rows: np.ndarray, l_mid: np.ndarray, x0: float, dx: float, lltab: np.ndarray, lc: np.ndarray
) -> None:  # pragma: no cover - compiled
    """Lc[j, i] += lltab(l_mid[j] + ln G_i): a bin's log-likelihood that depends on the
    source only through x = ln(c G(z, x)), tabulated on a uniform x grid (x0, dx)."""
    for i in range(rows.shape[1]):
        g = rows[0, i]
        if g < 1e-300:
            g = 1e-300
        lg = math.log(g)
        for j in range(l_mid.shape[0]):
            lc[j, i] += _interp_uniform(l_mid[j] + lg, x0, dx, lltab)
