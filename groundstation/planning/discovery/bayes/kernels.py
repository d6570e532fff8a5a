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

__all__ = [
    "fit_tuples",
    "leg_bins",
    "legs_information",
    "pair_evidence",
    "triple_evidence",
    "uniform_interp",
]


@numba.njit(cache=True)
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
            b = math.floor((dist[buf[t]] + hop) / bin_cm)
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
            b = math.floor((dist[node] + hop) / bin_cm)
            step = hop if t == ln - 1 else dist[node] - dist[buf[t + 1]]
            if t == ln - 1 or b != prev:
                k += 1
                nodes[k] = node
            bins[k] += step / bin_cm
            prev = b
    return ptr, nodes, bins


@numba.njit(cache=True, fastmath=True)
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


@numba.njit(cache=True, fastmath=True)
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


@numba.njit(cache=True)
def _log_mass(chat: float, sd: float, lo: float, hi: float) -> float:  # pragma: no cover
    """log of the N(chat, sd^2) mass on [lo, hi]."""
    if sd <= 0.0:
        return 0.0 if lo <= chat <= hi else -700.0
    r2 = math.sqrt(2.0)
    m = 0.5 * (math.erfc((lo - chat) / (sd * r2)) - math.erfc((hi - chat) / (sd * r2)))
    return math.log(max(m, 1e-300))


@numba.njit(cache=True)
def _log_prior_c(c: float, log_range: float) -> float:  # pragma: no cover - compiled
    """log density of the log-uniform strength prior at c."""
    return -math.log(c) - log_range


@numba.njit(cache=True, inline="always")
def _pair_ll(
    Q: np.ndarray, v: np.ndarray, bb: float, i: int, j: int, c_lo: float, c_hi: float,
    ridge: float,
) -> float:  # pragma: no cover - compiled
    """The pair's log-likelihood at its strengths fitted and clipped to the box."""
    m11 = Q[i, i] + ridge
    m22 = Q[j, j] + ridge
    m12 = Q[i, j]
    det = m11 * m22 - m12 * m12
    if det < 1e-12 * m11 * m22:
        det = 1e-12 * m11 * m22
    c1 = min(max((m22 * v[i] - m12 * v[j]) / det, c_lo), c_hi)
    c2 = min(max((m11 * v[j] - m12 * v[i]) / det, c_lo), c_hi)
    r = bb - 2.0 * (c1 * v[i] + c2 * v[j]) + c1 * c1 * m11 + 2.0 * c1 * c2 * m12
    r += c2 * c2 * m22
    return -0.5 * max(r, 0.0)


@numba.njit(cache=True)
def pair_evidence(
    Q: np.ndarray,
    v: np.ndarray,
    bb: float,
    cxy: np.ndarray,
    min_sep2: float,
    c_lo: float,
    c_hi: float,
    ridge: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:  # pragma: no cover
    """Every pair of cells at least ``sqrt(min_sep2)`` apart as two sources, under the
    linear-Gaussian likelihood ``-1/2 |b - a(x1) c1 - a(x2) c2|^2`` (``Q = A^T A`` (n, n),
    ``v = A^T b`` (n,), ``bb = b^T b``): the strengths fitted in the box [c_lo, c_hi] and
    integrated out (Laplace with the box's Gaussian mass per source, the log-uniform prior
    at the fit, capped at 0: a likelihood ratio integrated over a normalized prior never
    exceeds its maximum).

    Args:
        cxy: (n, 2) cell positions, cm.

    Returns:
        (pairs (P, 2) int cell indices, log evidence (P,), log-likelihood at the fit (P,),
        c1 (P,), c2 (P,)), for the pairs whose log-likelihood is within 80 of the best
        pair's (the rest weigh less than e^-80 of it: their Laplace factors are <= 0, the
        best's is not below -80 in practice), and the number of valid pairs.
    """
    n = Q.shape[0]
    # pass 1: the log-likelihood at the fit alone (cheap); pairs more than `cut` below the
    # best cannot matter (their Laplace factor is <= 0) and are left out
    cut = 80.0
    best = -np.inf
    for i in range(n):
        for j in range(i + 1, n):
            dx = cxy[i, 0] - cxy[j, 0]
            dy = cxy[i, 1] - cxy[j, 1]
            if dx * dx + dy * dy < min_sep2:
                continue
            ll = _pair_ll(Q, v, bb, i, j, c_lo, c_hi, ridge)
            if ll > best:
                best = ll
    cnt = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx = cxy[i, 0] - cxy[j, 0]
            dy = cxy[i, 1] - cxy[j, 1]
            if dx * dx + dy * dy >= min_sep2 and _pair_ll(
                Q, v, bb, i, j, c_lo, c_hi, ridge
            ) >= best - cut:
                cnt += 1
    pairs = np.empty((cnt, 2), dtype=np.int64)
    lev = np.empty(cnt)
    lls = np.empty(cnt)
    c1s = np.empty(cnt)
    c2s = np.empty(cnt)
    lr = math.log(c_hi / c_lo)
    k = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx = cxy[i, 0] - cxy[j, 0]
            dy = cxy[i, 1] - cxy[j, 1]
            if dx * dx + dy * dy < min_sep2:
                continue
            if _pair_ll(Q, v, bb, i, j, c_lo, c_hi, ridge) < best - cut:
                continue
            m11 = Q[i, i] + ridge
            m22 = Q[j, j] + ridge
            m12 = Q[i, j]
            det = m11 * m22 - m12 * m12
            if det < 1e-12 * m11 * m22:
                det = 1e-12 * m11 * m22
            a1 = (m22 * v[i] - m12 * v[j]) / det
            a2 = (m11 * v[j] - m12 * v[i]) / det
            c1 = min(max(a1, c_lo), c_hi)
            c2 = min(max(a2, c_lo), c_hi)
            r = bb - 2.0 * (c1 * v[i] + c2 * v[j]) + c1 * c1 * m11 + 2.0 * c1 * c2 * m12
            r += c2 * c2 * m22
            ll = -0.5 * max(r, 0.0)
            lf = math.log(2.0 * math.pi) - 0.5 * math.log(det)
            lf += _log_mass(a1, math.sqrt(m22 / det), c_lo, c_hi)
            lf += _log_mass(a2, math.sqrt(m11 / det), c_lo, c_hi)
            lf += _log_prior_c(c1, lr) + _log_prior_c(c2, lr)
            pairs[k, 0] = i
            pairs[k, 1] = j
            lev[k] = ll + min(lf, 0.0)
            lls[k] = ll
            c1s[k] = c1
            c2s[k] = c2
            k += 1
    nvalid = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx = cxy[i, 0] - cxy[j, 0]
            dy = cxy[i, 1] - cxy[j, 1]
            if dx * dx + dy * dy >= min_sep2:
                nvalid += 1
    return pairs, lev, lls, c1s, c2s, nvalid


@numba.njit(cache=True)
def triple_evidence(
    Q: np.ndarray,
    v: np.ndarray,
    bb: float,
    cells: np.ndarray,
    cxy: np.ndarray,
    min_sep2: float,
    c_lo: float,
    c_hi: float,
    ridge: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """As :func:`pair_evidence` for the triples of ``cells`` (indices into Q): (triples
    (P, 3), log evidence (P,), log-likelihood (P,), strengths (P, 3))."""
    nc = cells.shape[0]
    cnt = nc * (nc - 1) * (nc - 2) // 6
    tr = np.empty((cnt, 3), dtype=np.int64)
    lev = np.empty(cnt)
    lls = np.empty(cnt)
    cs = np.empty((cnt, 3))
    lr = math.log(c_hi / c_lo)
    M = np.empty((3, 3))
    vv = np.empty(3)
    idx = np.empty(3, dtype=np.int64)
    k = 0
    for a in range(nc):
        for b in range(a + 1, nc):
            for c in range(b + 1, nc):
                idx[0], idx[1], idx[2] = cells[a], cells[b], cells[c]
                ok = True
                for p in range(3):
                    for q in range(p + 1, 3):
                        dx = cxy[idx[p], 0] - cxy[idx[q], 0]
                        dy = cxy[idx[p], 1] - cxy[idx[q], 1]
                        if dx * dx + dy * dy < min_sep2:
                            ok = False
                if not ok:
                    continue
                for p in range(3):
                    vv[p] = v[idx[p]]
                    for q in range(3):
                        M[p, q] = Q[idx[p], idx[q]]
                    M[p, p] += ridge
                det = np.linalg.det(M)
                scale = M[0, 0] * M[1, 1] * M[2, 2]
                if det < 1e-12 * scale:
                    for p in range(3):
                        M[p, p] *= 1.0 + 1e-6
                    det = max(np.linalg.det(M), 1e-12 * scale)
                Mi = np.linalg.inv(M)
                ahat = Mi @ vv
                cc = np.empty(3)
                for p in range(3):
                    cc[p] = min(max(ahat[p], c_lo), c_hi)
                r = float(bb - 2.0 * (cc @ vv) + cc @ (M @ cc))
                ll = -0.5 * max(r, 0.0)
                lf = 1.5 * math.log(2.0 * math.pi) - 0.5 * math.log(det)
                for p in range(3):
                    lf += _log_mass(ahat[p], math.sqrt(max(Mi[p, p], 0.0)), c_lo, c_hi)
                    lf += _log_prior_c(cc[p], lr)
                tr[k, 0], tr[k, 1], tr[k, 2] = idx[0], idx[1], idx[2]
                lev[k] = ll + min(lf, 0.0)
                lls[k] = ll
                cs[k, 0], cs[k, 1], cs[k, 2] = cc[0], cc[1], cc[2]
                k += 1
    return tr[:k], lev[:k], lls[:k], cs[:k]


@numba.njit(cache=True)
def _log_ndtr1(z: float) -> float:  # pragma: no cover - compiled
    """log Phi(z), with the asymptotic expansion in the far lower tail."""
    if z > -20.0:
        return math.log(0.5 * math.erfc(-z / math.sqrt(2.0)))
    return -0.5 * z * z - math.log(-z) - 0.5 * math.log(2.0 * math.pi)


@numba.njit(cache=True)
def _tuple_terms(
    GT: np.ndarray, nodes: np.ndarray, lc: np.ndarray, kind: np.ndarray, pa: np.ndarray,
    pb: np.ndarray, pc: np.ndarray, tab: np.ndarray, x0: float, dx: float,
    grad: np.ndarray, hess: np.ndarray, gn: np.ndarray,
) -> float:  # pragma: no cover - compiled
    """The exact log-likelihood of sources at ``nodes`` with ln strengths ``lc`` (K,), and
    its gradient ``grad`` (K,), Hessian ``hess`` (K, K) and Gauss-Newton part ``gn`` (K, K)
    in ``lc`` (filled in place). See :func:`fit_tuples` for the bins."""
    K = nodes.shape[0]
    B = kind.shape[0]
    c = np.empty(K)
    wk = np.empty(K)
    for k in range(K):
        c[k] = math.exp(lc[k])
        grad[k] = 0.0
        for m in range(K):
            hess[k, m] = 0.0
            gn[k, m] = 0.0
    nt = tab.shape[1]
    ll = 0.0
    for i in range(B):
        pred = 0.0
        for k in range(K):
            wk[k] = c[k] * GT[nodes[k], i]
            pred += wk[k]
        if pred < 1e-300:
            pred = 1e-300
        eta = math.log(pred)
        for k in range(K):
            wk[k] /= pred
        kd = kind[i]
        if kd == 0:  # uncensored, log-normal: pa = ln u, pb = tau
            r = (pa[i] - eta) / pb[i]
            li = -0.5 * r * r
            g = r / pb[i]
            h = -1.0 / (pb[i] * pb[i])
        elif kd == 1:  # censored at pa with tau pb on side pc
            z = pc[i] * (eta - pa[i]) / pb[i]
            li = _log_ndtr1(z)
            lam = math.exp(-0.5 * z * z - 0.5 * math.log(2.0 * math.pi) - li)
            g = pc[i] * lam / pb[i]
            h = -lam * (z + lam) / (pb[i] * pb[i])
        else:  # ADC bin: tabulated in eta (row pc of tab: value, d/deta, d2/deta2)
            # second-order Taylor from the nearest grid point (held beyond the ends)
            row = int(pc[i])
            t = (eta - x0) / dx
            if t <= 0.0:
                li, g, h = tab[3 * row, 0], 0.0, 0.0
            elif t >= nt - 1:
                li, g, h = tab[3 * row, nt - 1], 0.0, 0.0
            else:
                j = int(t + 0.5)
                dl = (t - j) * dx
                d1, d2 = tab[3 * row + 1, j], tab[3 * row + 2, j]
                li = tab[3 * row, j] + dl * (d1 + 0.5 * dl * d2)
                g = d1 + dl * d2
                h = d2
        ll += li
        hn = h if h < 0.0 else 0.0
        for k in range(K):
            grad[k] += g * wk[k]
            for m in range(K):
                gn[k, m] += hn * wk[k] * wk[m]
                hess[k, m] += h * wk[k] * wk[m] - g * wk[k] * wk[m]
            hess[k, k] += g * wk[k]
    return ll


@numba.njit(cache=True)
def _neg_definite(M: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Whether the symmetric M (K <= 3) is negative definite (Sylvester on -M)."""
    K = M.shape[0]
    if -M[0, 0] <= 0.0:
        return False
    if K >= 2 and M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0] <= 0.0:
        return False
    return K < 3 or -np.linalg.det(M) > 0.0


@numba.njit(cache=True)
def fit_tuples(
    GT: np.ndarray, kind: np.ndarray, pa: np.ndarray, pb: np.ndarray, pc: np.ndarray,
    tab: np.ndarray, x0: float, dx: float, hyps: np.ndarray, l0: np.ndarray, l_lo: float,
    l_hi: float, iters: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Every hypothesis' exact log-likelihood, its ln strengths fitted in the box, and its
    log evidence with the strengths integrated out.

    The bins (B of them): ``kind`` 0, uncensored, ``-1/2 ((pa - eta) / pb)^2`` (pa = mean
    ln u, pb = tau); 1, censored, ``log Phi(pc (eta - pa) / pb)`` (pa = level, pb = tau,
    pc = +1 above / -1 below); 2, an ADC bin, rows ``3 pc .. 3 pc + 2`` of ``tab`` (its
    log-likelihood and two derivatives on the uniform eta grid x0 + dx j), with
    ``eta = ln sum_k c_k G(z_i, x_k)``.

    Args:
        GT: (n, B) G(z_i, node) node-major.
        hyps: (P, K) free-node indices of each hypothesis' sources.
        l0: (P, K) starting ln strengths.
        l_lo, l_hi: the box of ln c (the prior is uniform on it per source).
        iters: Newton iterations (damped, projected on the box).

    Returns:
        (log-likelihood at the fit (P,), log evidence (P,): the fit plus the Laplace factor
        ``K/2 ln 2 pi - 1/2 ln det(-H) + sum_k ln(box mass_k) - K ln(l_hi - l_lo)`` capped at
        0, fitted ln c (P, K)).
    """
    P, K = hyps.shape
    lls = np.empty(P)
    lev = np.empty(P)
    lout = np.empty((P, K))
    grad = np.empty(K)
    hess = np.empty((K, K))
    gn = np.empty((K, K))
    g2 = np.empty(K)
    h2 = np.empty((K, K))
    gn2 = np.empty((K, K))
    lr = l_hi - l_lo
    for p in range(P):
        nd = hyps[p]
        lc = np.empty(K)
        for k in range(K):
            lc[k] = min(max(l0[p, k], l_lo), l_hi)
        ll = _tuple_terms(GT, nd, lc, kind, pa, pb, pc, tab, x0, dx, grad, hess, gn)
        for _ in range(iters):
            M = -hess if _neg_definite(hess) else -gn
            for k in range(K):
                M[k, k] += 1e-9 + 1e-6 * abs(M[k, k])
            step = np.linalg.solve(M, grad)
            done = False
            for _half in range(8):
                trial = np.empty(K)
                moved = 0.0
                for k in range(K):
                    trial[k] = min(max(lc[k] + step[k], l_lo), l_hi)
                    moved = max(moved, abs(trial[k] - lc[k]))
                if moved < 1e-7:
                    done = True
                    break
                l2 = _tuple_terms(GT, nd, trial, kind, pa, pb, pc, tab, x0, dx, g2, h2, gn2)
                if l2 >= ll:
                    ll = l2
                    for k in range(K):
                        lc[k] = trial[k]
                        grad[k] = g2[k]
                        for m in range(K):
                            hess[k, m] = h2[k, m]
                            gn[k, m] = gn2[k, m]
                    break
                for k in range(K):
                    step[k] *= 0.5
            if done:
                break
        M = -hess if _neg_definite(hess) else -gn
        for k in range(K):
            M[k, k] += 1e-9 + 1e-6 * abs(M[k, k])
        det = np.linalg.det(M)
        if det < 1e-300:
            det = 1e-300
        Mi = np.linalg.inv(M)
        lf = 0.5 * K * math.log(2.0 * math.pi) - 0.5 * math.log(det) - K * math.log(lr)
        for k in range(K):
            lf += _log_mass(lc[k], math.sqrt(max(Mi[k, k], 0.0)), l_lo, l_hi)
        lls[p] = ll
        lev[p] = ll + min(lf, 0.0)
        for k in range(K):
            lout[p, k] = lc[k]
    return lls, lev, lout
