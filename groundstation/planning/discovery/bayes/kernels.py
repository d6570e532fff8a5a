"""Compiled kernels of the Bayesian mode's decision: the legs to every candidate cut into
bins (from one Dijkstra tree), the predicted readings on a uniform table, and the pairwise
information bound of every candidate's leg at once.

Shapes: ``N`` drivable nodes (the geodesic graph's), ``m`` candidates, ``U`` nodes used by
the legs, ``K`` hypotheses, ``T`` leg points over all candidates (flattened with ``ptr``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["leg_bins", "legs_information", "uniform_interp"]


@numba.njit(cache=False)
def leg_bins(
    pred: np.ndarray, dist: np.ndarray, hop: float, ends: np.ndarray, root: int, bin_cm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Every candidate's leg along the shortest-path tree, cut into ``bin_cm`` bins.

    Args:
        pred: (N,) int, predecessor of each node in the Dijkstra tree from ``root`` (< 0: none).
        dist: (N,) cm, geodesic distance from ``root``.
        hop: cm, from the car to ``root``.
        ends: (m,) int, each candidate's node (< 0: none).
        root: the car's nearest node.
        bin_cm: bin length, cm.

    Returns:
        (ptr (m+1,), nodes (T,), bins (T,)): candidate c's leg is ``nodes[ptr[c]:ptr[c+1]]``,
        the first node of each bin from the car to the candidate, with ``bins`` the bin's
        share of the leg (its steps' length / ``bin_cm``); empty when unreachable.
    """
    m = ends.shape[0]
    n = pred.shape[0]
    buf = np.empty(max(n, 1), dtype=np.int64)
    counts = np.zeros(m, dtype=np.int64)
    lens = np.zeros(m, dtype=np.int64)
    for c in range(m):
        e = ends[c]
        if e < 0 or not np.isfinite(dist[e]):
            continue
        ln = 0
        v = e
        while v >= 0:
            buf[ln] = v
            ln += 1
            if v == root:
                break
            v = pred[v]
        if v != root:
            continue
        nb = 0
        prev = -1
        for t in range(ln - 1, -1, -1):
            b = int(math.floor((dist[buf[t]] + hop) / bin_cm))
            if t == ln - 1 or b != prev:
                nb += 1
            prev = b
        counts[c] = nb
        lens[c] = ln
    ptr = np.zeros(m + 1, dtype=np.int64)
    for c in range(m):
        ptr[c + 1] = ptr[c] + counts[c]
    nodes = np.empty(ptr[m], dtype=np.int64)
    bins = np.zeros(ptr[m], dtype=np.float64)
    for c in range(m):
        if counts[c] == 0:
            continue
        ln = lens[c]
        v = ends[c]
        for t in range(ln):
            buf[t] = v
            v = pred[v]
        k = ptr[c] - 1
        prev = -1
        for t in range(ln - 1, -1, -1):
            node = buf[t]
            b = int(math.floor((dist[node] + hop) / bin_cm))
            step = hop if t == ln - 1 else dist[node] - dist[buf[t + 1]]
            if t == ln - 1 or b != prev:
                k += 1
                nodes[k] = node
            bins[k] += step / bin_cm
            prev = b
    return ptr, nodes, bins


@numba.njit(cache=False, fastmath=True)
def uniform_interp(
    x: np.ndarray, x0: float, dx: float, tab: np.ndarray
) -> np.ndarray:  # pragma: no cover - compiled
    """Linear interpolation of the uniform table ``tab`` (x0, step dx; held at the ends) at
    every entry of the 2-d array ``x``: same shape."""
    out = np.empty_like(x)
    n = tab.shape[0]
    for a in range(x.shape[0]):
        for b in range(x.shape[1]):
            t = (x[a, b] - x0) / dx
            if t <= 0.0:
                out[a, b] = tab[0]
            elif t >= n - 1:
                out[a, b] = tab[n - 1]
            else:
                k = int(t)
                f = t - k
                out[a, b] = tab[k] * (1.0 - f) + tab[k + 1] * f
    return out


@numba.njit(cache=False, fastmath=True)
def legs_information(
    f: np.ndarray,
    ptr: np.ndarray,
    pts: np.ndarray,
    prec: np.ndarray,
    w: np.ndarray,
    order: np.ndarray,
    keep: int,
    tt: np.ndarray,
    exponent: float,
) -> np.ndarray:  # pragma: no cover - compiled
    """The pairwise information bound (:func:`.information.pairwise_information`) of every
    candidate's readings, in ``order``, skipping those that cannot enter the best ``keep``.

    Args:
        f: (U, K) predicted reading of each used node under each hypothesis.
        ptr: (m+1,) candidate c's readings are ``pts[ptr[c]:ptr[c+1]]`` (rows of ``f``)
            with precisions ``prec[ptr[c]:ptr[c+1]]``.
        pts, prec: (T,) int rows and (T,) inverse variances.
        w: (K,) hypothesis weights (sum 1).
        order: candidates to evaluate, best first by the bound ``H(w) / tt``
            (i.e. by increasing ``tt``).
        keep: branch and bound: a candidate is evaluated only while ``H(w) / tt**exponent``
            (the largest information any leg can give, per time) can still beat the
            ``keep``-th best rate found so far; 0 evaluates all.
        tt: (m,) travel times, s (for the bound).
        exponent: the rate is information / tt**exponent.

    Returns:
        (m,) nats; NaN for the candidates not evaluated (their rate cannot be in the best
        ``keep``).
    """
    m = ptr.shape[0] - 1
    K = w.shape[0]
    out = np.full(m, np.nan)
    ent = 0.0
    for i in range(K):
        if w[i] > 0:
            ent -= w[i] * math.log(w[i])
    best = np.full(max(keep, 1), -np.inf)  # the best rates, ascending
    nmax = 1
    for c in range(m):
        nmax = max(nmax, ptr[c + 1] - ptr[c])
    g = np.empty((K, nmax))  # the candidate's readings, hypothesis-major, scaled by sqrt(prec)
    s = np.empty(K)
    for oc in range(order.shape[0]):
        c = order[oc]
        if keep > 0 and best[0] > -np.inf and ent / tt[c] ** exponent <= best[0]:
            break
        a, P = ptr[c], ptr[c + 1] - ptr[c]
        for q in range(P):
            sp = math.sqrt(prec[a + q])
            p = pts[a + q]
            for i in range(K):
                g[i, q] = f[p, i] * sp
        for i in range(K):
            s[i] = w[i]
        for i in range(K):
            gi = g[i]
            for j in range(i + 1, K):
                gj = g[j]
                dd = 0.0
                for q in range(P):
                    t = gi[q] - gj[q]
                    dd += t * t
                x = dd * 0.125
                if x < 40.0:
                    e = math.exp(-x)
                    s[i] += w[j] * e
                    s[j] += w[i] * e
        v = 0.0
        for i in range(K):
            v -= w[i] * math.log(s[i])
        v = max(0.0, v)
        out[c] = v
        if keep > 0:
            r = v / tt[c] ** exponent
            if r > best[0]:
                best[0] = r
                k = 0
                while k + 1 < best.shape[0] and best[k] > best[k + 1]:
                    best[k], best[k + 1] = best[k + 1], best[k]
                    k += 1
    return out
