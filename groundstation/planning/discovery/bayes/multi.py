"""The Bayesian mode over an unknown number of sources (``bayes-multi``): K = 1..3 sources,
each with its own unknown strength, a posterior per K with its evidence.

Model. The signal is linear in the sources, ``u(z) = sum_k c_k G(S_k, z)``, so the adjoint
solves at the sample points (reciprocity: one row ``G(z, .)`` per bin, as in the
single-source mode) give every term. A bin's reading (the mean of the samples within
``bin_cm``, noise ``tau`` relative as in :class:`.strategy.Bayes`) is taken as Gaussian in u
with standard deviation ``tau * u_obs``: then for fixed source positions the
log-likelihood is quadratic in the strengths, ``-1/2 |b - A c|^2`` with
``a_i(x) = G(z_i, x) / (tau_i u_i)``, ``b_i = 1 / tau_i``, and all of it is in
``Q = A^T A``, ``v = A^T b`` over the position cells. Readings at or below the darkest print
(``u <= L``) enter softly as ``u ~ N(L / 2, L^2)`` (flat below L, a penalty above), those at
or above the censoring level below saturation (``u >= L``) exactly as a censored reading
``log Phi((ln u_pred - ln L) / tau)`` at the fitted strengths, for the best hypotheses
(stage two) and in the refinement.

Evidence. Positions are cells of a ``cell_cm`` lattice of the free nodes (a uniform prior
over cells, pairs at least ``min_separation`` apart, triples of the ``triple_cells`` best
cells); strengths are log-uniform on ``strength_range`` times the problem's strength and
integrated out per hypothesis (the fit in the box, a Laplace factor with each strength's
Gaussian mass in the box). ``log Z_K`` is the log-sum over K's hypotheses minus the log of
their number (the position prior), plus a discretization correction: the best hypothesis
of each K is refined on the grid's nodes by coordinate descent (no solves: the bins' rows
are on every node) and its log-likelihood gain added to ``log Z_K``, so that one source
between cells does not look like two. ``P(K) ~ Z_K`` (uniform prior over K).

Decisions. As in :class:`.strategy.Bayes` (whose machinery this class reuses): the
candidate whose leg has the largest expected information gain per second, the hypotheses
now drawn from the joint posterior over (K, positions, strengths), so a leg that tells one
source from two counts as much as one that narrows a position. Stop once ``P(K_map) >=
k_confidence`` and each of its sources' position posterior has an rms radius below
``spread_cm`` (after ``min_stops`` stops).
"""

from __future__ import annotations

import itertools
import math
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.special import log_ndtr, logsumexp, ndtr

from groundstation.planning.discovery.api import Decision, DiscoveryProblem, Estimate
from groundstation.planning.discovery.bayes.kernels import pair_evidence, triple_evidence
from groundstation.planning.discovery.bayes.likelihood import _TINY
from groundstation.planning.discovery.bayes.strategy import SOLVE_CHUNK, Bayes
from groundstation.planning.discovery.settings import BayesMultiSettings

__all__ = ["BayesMulti", "MultiFit", "match_sources"]

#: stage two (the censored readings) runs on this many best pairs / triples
STAGE_TWO = 20000


def _top(x: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest entries of ``x``, largest first."""
    if x.size > k:
        idx = np.argpartition(x, x.size - k)[x.size - k :]
    else:
        idx = np.arange(x.size)
    return idx[np.argsort(x[idx])[::-1]]


class MultiFit:
    """The posterior at one moment: per K its hypotheses (cells (P, K) into the cell list,
    strengths (P, K), log weights (P,) normalized over all K), ``log_z`` (k_max,) and
    ``pk`` (k_max,), the refined best hypothesis of each K (free-node indices (K,),
    strengths (K,))."""

    def __init__(self) -> None:
        self.cells: list[np.ndarray] = []
        self.strengths: list[np.ndarray] = []
        self.logw: list[np.ndarray] = []
        self.log_z = np.zeros(0)
        self.pk = np.zeros(0)
        self.best_nodes: list[np.ndarray] = []
        self.best_c: list[np.ndarray] = []
        self.spread: list[np.ndarray] = []  # per K: rms radius of each source (K,), cm


class BayesMulti(Bayes):
    """The multi-source Bayesian mode as a strategy (see the module docstring)."""

    name = "bayes-multi"

    def __init__(self, problem: DiscoveryProblem, settings: BayesMultiSettings):
        if not 1 <= settings.k_max <= 3:
            raise ValueError(f"k_max must be 1, 2 or 3, not {settings.k_max}")
        super().__init__(problem, settings.base)
        self.msettings = settings
        ms = settings
        self.c_lo = problem.strength * settings.base.strength_range[0]
        self.c_hi = problem.strength * settings.base.strength_range[1]
        # position cells: free nodes on a cell_cm lattice
        step = max(1, round(ms.cell_cm / self.h))
        lat = np.zeros(self.shape, dtype=bool)
        lat[step // 2 :: step, step // 2 :: step] = True
        lat &= self.free
        self._node_index = np.full(self.shape, -1, dtype=np.int64)
        self._node_index[self.fi, self.fj] = np.arange(self.n)
        ci, cj = np.nonzero(lat)
        self.cell_node = self._node_index[ci, cj]  # (nc,) free-node index of each cell
        self.cell_xy = self.nodes[self.cell_node]
        self.cell_var = (step * self.h) ** 2 / 6.0  # a cell's own spread, cm^2 (two axes)
        # bins: uncensored (x, y, ln u, tau), low (x, y, level), high (x, y, level, tau)
        self._ub: list[tuple[float, float, float, float]] = []
        self._lb: list[tuple[float, float, float]] = []
        self._hb: list[tuple[float, float, float, float]] = []
        self._urows: list[np.ndarray] = []
        self._lrows: list[np.ndarray] = []
        self._hrows_c: list[np.ndarray] = []
        self._mtaus: list[float] = []
        self._fit_cache: MultiFit | None = None
        self._sys_cache: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._uref: np.ndarray | None = None  # the reference u of the uncensored bins' sd
        self._cell_fields: OrderedDict[int, np.ndarray] = OrderedDict()
        # the multi-source likelihood's own right-censoring level
        usat, ufl = problem.u_saturation, problem.u_floor
        self._m_hi = self._lc_hi
        if usat is not None and ufl is not None and settings.base.print_levels and usat > ufl:
            step_l = (math.log(usat) - math.log(ufl)) / settings.base.print_levels
            self._m_hi = math.log(usat) - settings.multi_censor_gray_hi * step_l

    # -- data -------------------------------------------------------------------------------
    def _process(self) -> None:
        """Bin the queued samples (uncensored, low, high; each bin one exact solve)."""
        if not self._queue:
            return
        q = list(self._queue)
        # the single-source posterior on the same samples (K = 1's estimate and region)
        Bayes._process(self)
        self._queue = []  # (the single-source mode counted samples_used)
        s = self.settings
        bins: list[tuple[int, list[tuple[float, float, float, float]]]] = []
        for x, y, u, sigma_u, saturated in q:
            if not u > 0 or not self._point_free(np.array([[x, y]]))[0]:
                continue
            lu = math.log(u)
            rel = float(sigma_u) / u
            hi = bool(saturated) or (self._m_hi is not None and lu >= self._m_hi)
            lo = not hi and self._lc_lo is not None and lu <= self._lc_lo
            kind = 1 if hi else (-1 if lo else 0)
            if bins and bins[-1][0] == kind and math.hypot(
                x - bins[-1][1][0][0], y - bins[-1][1][0][1]
            ) <= s.bin_cm:
                bins[-1][1].append((x, y, lu, rel * rel))
            else:
                bins.append((kind, [(x, y, lu, rel * rel)]))
        if not bins:
            return
        pts = np.array([[np.mean([b[0] for b in bb]), np.mean([b[1] for b in bb])]
                        for _, bb in bins])
        rows = self._solve(pts)  # (m, n) float32
        for (kind, bb), p, row in zip(bins, pts, rows, strict=True):
            arr = np.array(bb)
            n = len(bb)
            x, y = float(p[0]), float(p[1])
            if kind == 0:
                lu = float(arr[:, 2].mean())
                tau = self._tau(math.exp(lu), float(arr[:, 3].mean()), n)
                self._ub.append((x, y, lu, tau))
                self._urows.append(row)
                self._mtaus.append(math.sqrt(float(arr[:, 3].mean())))
            elif kind < 0:
                level = self._lc_lo if self._lc_lo is not None else float(arr[:, 2].mean())
                self._lb.append((x, y, float(level)))
                self._lrows.append(row)
            else:
                level = self._m_hi if self._m_hi is not None else float(arr[:, 2].mean())
                tau = self._tau(math.exp(level), float(arr[:, 3].mean()), n)
                self._hb.append((x, y, float(level), tau))
                self._hrows_c.append(row)
        self._fit_cache = None
        self._sys_cache = None
        self._uref = None
        self._post = None
        self._refined = None

    def observe_sample(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, t_s: float
    ) -> Decision | None:
        """Queue the sample (the posterior is brought up to date at the stops)."""
        self._queue.append((float(x), float(y), float(u), float(sigma_u), bool(saturated)))
        self.path_pts.append((float(x), float(y)))
        return None

    # -- the linear-Gaussian system ---------------------------------------------------------
    def _system(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A (B, n) float64 over the free nodes, b (B,), high rows (Bh, n), high (Bh, 2):
        level and tau): the uncensored bins and the soft low bins (centre L/2, sd L); the
        high bins enter only through their censored term (a soft term there would pull the
        strengths down to the level). Cached until new bins arrive."""
        if self._sys_cache is not None:
            return self._sys_cache
        a_rows, b = [], []
        uref = self._uref if self._uref is not None and self._uref.size == len(self._ub) \
            else np.exp([u[2] for u in self._ub])
        for (_, _, lu, tau), row, ur in zip(self._ub, self._urows, uref, strict=True):
            # sd tau * u_ref: u_ref = u_obs on the first pass, then the geometric mean of the
            # reading and the best fit's prediction (IRLS towards the log-normal likelihood)
            a_rows.append(row / (tau * ur))
            b.append(math.exp(lu) / (tau * ur))
        for (_, _, level), row in zip(self._lb, self._lrows, strict=True):
            a_rows.append(row / math.exp(level))
            b.append(0.5)
        A = np.array(a_rows, dtype=np.float64).reshape(-1, self.n)
        H = np.array(self._hrows_c, dtype=np.float64).reshape(-1, self.n)
        hl = np.array([[h[2], h[3]] for h in self._hb], dtype=float).reshape(-1, 2)
        self._sys_cache = (A, np.array(b, dtype=float), H, hl)
        # node-major copies for the refinement's column look-ups
        self._AT = np.ascontiguousarray(A.T)
        self._HT = np.ascontiguousarray(H.T)
        return self._sys_cache

    def _high_term(self, hl: np.ndarray, pred_h: np.ndarray) -> np.ndarray:
        """Censored log-likelihood of the high bins for predictions ``pred_h`` (Bh, P)
        (u at the high bins' points under P hypotheses): (P,)."""
        if not hl.shape[0]:
            return np.zeros(pred_h.shape[1])
        z = (np.log(np.maximum(pred_h, _TINY)) - hl[:, 0][:, None]) / hl[:, 1][:, None]
        return np.asarray(log_ndtr(z).sum(axis=0))

    def tuple_loglik(self, nodes: np.ndarray) -> tuple[float, float, np.ndarray]:
        """The log-likelihood of sources at the free nodes ``nodes`` (K,), the strengths
        fitted in the box and integrated out: (log-likelihood at the fit, log evidence
        given the positions, strengths (K,)). The slow exact reference of the kernels."""
        _, b, _, hl = self._system()
        cols = self._AT[nodes].T
        M = cols.T @ cols
        ridge = 1e-9 * float(np.mean(np.diag(M))) + 1e-300
        M = M + ridge * np.eye(len(nodes))
        v = cols.T @ b
        ahat = np.linalg.solve(M, v)
        c = np.clip(ahat, self.c_lo, self.c_hi)
        r = float(b @ b - 2 * c @ v + c @ M @ c)
        ll = -0.5 * max(r, 0.0)
        if hl.shape[0]:
            ll += float(self._high_term(hl, (c @ self._HT[nodes])[:, None])[0])
        Mi = np.linalg.inv(M)
        sd = np.sqrt(np.maximum(np.diag(Mi), 0.0))
        mass = ndtr((self.c_hi - ahat) / sd) - ndtr((self.c_lo - ahat) / sd)
        lr = math.log(self.c_hi / self.c_lo)
        lf = (0.5 * len(nodes) * math.log(2 * math.pi) - 0.5 * math.log(np.linalg.det(M))
              + float(np.log(np.maximum(mass, 1e-300)).sum()) - float(np.log(c).sum())
              - len(nodes) * lr)
        return ll, ll + min(lf, 0.0), c

    def exact_loglik(self, nodes: np.ndarray, c0: np.ndarray) -> tuple[float, np.ndarray]:
        """The log-likelihood of sources at the free nodes ``nodes`` (K,) in the model's own
        terms -- uncensored bins log-normal, ``-1/2 ((ln u_i - ln sum_k c_k G_ik) / tau_i)^2``,
        low bins soft, high bins censored -- maximized over the strengths in the box from
        ``c0`` (L-BFGS-B in ln c): (log-likelihood, strengths (K,))."""
        from scipy.optimize import minimize

        nd = np.asarray(nodes, dtype=np.int64)
        gu = np.array([r[nd] for r in self._urows], dtype=float).reshape(-1, nd.size)
        lu = np.array([b[2] for b in self._ub], dtype=float)
        tu = np.array([b[3] for b in self._ub], dtype=float)
        gl = np.array([r[nd] for r in self._lrows], dtype=float).reshape(-1, nd.size)
        ll_lo = np.exp(np.array([b[2] for b in self._lb], dtype=float))
        gh = np.array([r[nd] for r in self._hrows_c], dtype=float).reshape(-1, nd.size)
        hl = np.array([[b[2], b[3]] for b in self._hb], dtype=float).reshape(-1, 2)

        def negll(lc: np.ndarray) -> float:
            c = np.exp(lc)
            out = 0.0
            if gu.size:
                pred = np.maximum(gu @ c, _TINY)
                out += 0.5 * float(np.sum(((lu - np.log(pred)) / tu) ** 2))
            if gl.size:
                out += 0.5 * float(np.sum(((gl @ c - 0.5 * ll_lo) / ll_lo) ** 2))
            if gh.size:
                z = (np.log(np.maximum(gh @ c, _TINY)) - hl[:, 0]) / hl[:, 1]
                out -= float(log_ndtr(z).sum())
            return out

        x0 = np.log(np.clip(c0, self.c_lo, self.c_hi))
        bounds = [(math.log(self.c_lo), math.log(self.c_hi))] * nd.size
        res = minimize(negll, x0, method="L-BFGS-B", bounds=bounds)
        x = res.x if res.fun <= negll(x0) else x0
        return -float(min(res.fun, negll(x0))), np.exp(x)

    def _refine_nodes(self, nodes: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        """Coordinate descent of the positions on the grid's nodes from ``nodes`` (K,)
        (``refine_window`` nodes each side, two sweeps): (nodes, log-likelihood, c)."""
        w = self.msettings.refine_window
        ny, nx = self.shape
        best = np.array(nodes, dtype=np.int64)
        ll, _, c = self.tuple_loglik(best)
        for _ in range(2):
            moved = False
            for k in range(best.size):
                i0, j0 = int(self.fi[best[k]]), int(self.fj[best[k]])
                ii, jj = np.mgrid[max(0, i0 - w) : min(ny, i0 + w + 1),
                                  max(0, j0 - w) : min(nx, j0 + w + 1)]
                cand = self._node_index[ii.ravel(), jj.ravel()]
                for nd in cand[cand >= 0]:
                    if nd == best[k]:
                        continue
                    trial = best.copy()
                    trial[k] = nd
                    if best.size > 1:
                        others = np.delete(self.nodes[trial], k, axis=0)
                        if np.min(np.hypot(*(others - self.nodes[nd]).T)) < (
                            self.msettings.min_separation
                        ):
                            continue
                    l2, _, c2 = self.tuple_loglik(trial)
                    if l2 > ll + 1e-9:
                        best, ll, c, moved = trial, l2, c2, True
            if not moved:
                break
        return best, ll, c

    # -- the posterior over K and positions -------------------------------------------------
    def fit(self) -> MultiFit:
        """The posterior over (K, positions, strengths) from every bin so far (cached); with
        ``irls`` two passes, the second with each uncensored bin's sd at the geometric mean of its reading
        and the first pass's best prediction (one IRLS step towards the log-normal
        likelihood: with the reading alone as the scale, a prediction 10x too high costs 15x
        what it costs in ln u and one 10x too low a sixth)."""
        self._process()
        if self._fit_cache is not None:
            return self._fit_cache
        self._uref = None
        first = self._fit_once()
        if (self.msettings.irls and self._ub and first.log_z.size
                and np.isfinite(first.log_z).any()):
            k = int(np.argmax(first.pk)) + 1
            nd, c = first.best_nodes[k - 1], first.best_c[k - 1]
            pred = np.array([float(r[nd] @ c) for r in self._urows])
            uobs = np.exp([u[2] for u in self._ub])
            self._uref = np.sqrt(uobs * np.clip(pred, 1e-3 * uobs, 1e3 * uobs))
            self._sys_cache = None
            first = self._fit_once()
        self._fit_cache = first
        return first

    def _fit_once(self) -> MultiFit:
        """One pass of :meth:`fit` with the current reference scales."""
        ms = self.msettings
        out = MultiFit()
        A, b, H, hl = self._system()
        cn = self.cell_node
        nc = cn.size
        if A.shape[0] == 0:
            # nothing measured: the prior (K uniform, positions uniform)
            for k in range(1, ms.k_max + 1):
                cells = np.arange(nc)[:, None].repeat(k, axis=1) if k == 1 else np.zeros(
                    (0, k), dtype=np.int64)
                out.cells.append(cells)
                out.strengths.append(np.full(cells.shape, math.sqrt(self.c_lo * self.c_hi)))
                out.logw.append(np.full(cells.shape[0], -math.log(max(nc, 1))))
                out.best_nodes.append(cn[:k].copy())
                out.best_c.append(np.ones(k))
                out.spread.append(np.full(k, np.inf))
            out.log_z = np.array([0.0] + [-np.inf] * (ms.k_max - 1))
            out.pk = np.exp(out.log_z - logsumexp(out.log_z))
            self._fit_cache = out
            return out
        Ac = A[:, cn]
        Q = Ac.T @ Ac
        v = Ac.T @ b
        bb = float(b @ b)
        ridge = 1e-9 * float(np.mean(np.diag(Q))) + 1e-300
        Hc = H[:, cn]
        lr = math.log(self.c_hi / self.c_lo)
        log_z: list[float] = []
        per_k: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]] = []
        # K = 1: every cell
        m1 = np.diag(Q) + ridge
        a1 = v / m1
        c1 = np.clip(a1, self.c_lo, self.c_hi)
        ll1 = -0.5 * np.maximum(bb - 2 * c1 * v + c1 * c1 * m1, 0.0)
        sd1 = 1.0 / np.sqrt(m1)
        mass = ndtr((self.c_hi - a1) / sd1) - ndtr((self.c_lo - a1) / sd1)
        lf = (0.5 * math.log(2 * math.pi) - 0.5 * np.log(m1) + np.log(np.maximum(mass, 1e-300))
              - np.log(c1) - lr)
        ll1 = ll1 + self._high_term(hl, Hc * c1[None, :])
        lev1 = ll1 + np.minimum(lf, 0.0)
        per_k.append((np.arange(nc)[:, None], c1[:, None], lev1, ll1, float(nc)))
        if ms.k_max >= 2:
            pairs, lev2, ll2, p1, p2, n2 = pair_evidence(
                Q, v, bb, self.cell_xy, ms.min_separation**2, self.c_lo, self.c_hi, ridge
            )
            if pairs.shape[0]:
                top = _top(lev2, STAGE_TWO)
                pairs, lev2, ll2 = pairs[top], lev2[top], ll2[top]
                cs = np.stack([p1[top], p2[top]], axis=1)
                if Hc.shape[0]:
                    pred = Hc[:, pairs[:, 0]] * cs[:, 0] + Hc[:, pairs[:, 1]] * cs[:, 1]
                    t = self._high_term(hl, pred)
                    lev2, ll2 = lev2 + t, ll2 + t
                per_k.append((pairs, cs, lev2, ll2, float(n2)))
        if ms.k_max >= 3:
            # the best cells by their marginal under K = 1 and 2
            score = np.full(nc, -np.inf)
            score = np.maximum(score, lev1)
            if len(per_k) > 1 and per_k[1][0].shape[0]:
                pr, lv = per_k[1][0], per_k[1][2]
                np.maximum.at(score, pr[:, 0], lv)
                np.maximum.at(score, pr[:, 1], lv)
            cells = np.argsort(score)[::-1][: ms.triple_cells]
            tr, lev3, ll3, c3 = triple_evidence(
                Q, v, bb, cells.astype(np.int64), self.cell_xy, ms.min_separation**2,
                self.c_lo, self.c_hi, ridge,
            )
            if tr.shape[0]:
                top = _top(lev3, STAGE_TWO)
                tr, lev3, ll3, c3 = tr[top], lev3[top], ll3[top], c3[top]
                if Hc.shape[0]:
                    pred = sum(Hc[:, tr[:, k]] * c3[:, k] for k in range(3))
                    t = self._high_term(hl, pred)
                    lev3, ll3 = lev3 + t, ll3 + t
                # all valid triples of all cells, for the position prior
                frac = (per_k[1][4] / max(1, nc * (nc - 1) // 2)) if len(per_k) > 1 else 1.0
                n3 = max(1.0, math.comb(nc, 3) * frac**3)
                per_k.append((tr, c3, lev3, ll3, n3))
        for k, (cells_k, cs_k, lev_k, ll_k, count) in enumerate(per_k, start=1):
            if not lev_k.size:
                log_z.append(-np.inf)
                out.cells.append(cells_k)
                out.strengths.append(cs_k)
                out.logw.append(lev_k)
                out.best_nodes.append(np.zeros(k, dtype=np.int64))
                out.best_c.append(np.ones(k))
                continue
            lz = float(logsumexp(lev_k)) - math.log(count)
            b0 = int(np.argmax(lev_k))
            nodes, _, c_lin = self._refine_nodes(cn[cells_k[b0]])
            ll_ref, c_ref = self.exact_loglik(nodes, c_lin)
            # the correction: the refined best's exact (log-normal) log-likelihood in place
            # of its cell's linearized one (the grid gives the Occam factors; K is chosen on
            # the exact fit: the Gaussian in u forgives a prediction far below a reading)
            lz += ll_ref - float(ll_k[b0])
            log_z.append(lz)
            out.cells.append(cells_k)
            out.strengths.append(cs_k)
            out.logw.append(lev_k - float(logsumexp(lev_k)) + lz)
            out.best_nodes.append(nodes)
            out.best_c.append(c_ref)
        while len(log_z) < ms.k_max:
            k = len(log_z) + 1
            log_z.append(-np.inf)
            out.cells.append(np.zeros((0, k), dtype=np.int64))
            out.strengths.append(np.zeros((0, k)))
            out.logw.append(np.zeros(0))
            out.best_nodes.append(np.zeros(k, dtype=np.int64))
            out.best_c.append(np.ones(k))
        out.log_z = np.array(log_z)
        tot = float(logsumexp(out.log_z))
        out.pk = np.exp(out.log_z - tot)
        out.logw = [lw - tot for lw in out.logw]
        out.spread = [self._spread(out, k) for k in range(1, ms.k_max + 1)]
        self._fit_cache = out
        return out

    def _spread(self, fit: MultiFit, k: int) -> np.ndarray:
        """rms radius (K,) cm of each source of K's best hypothesis over K's posterior (the
        hypotheses' sources matched to the best's by the cheapest assignment), with the
        cells' own spread."""
        cells, lw = fit.cells[k - 1], fit.logw[k - 1]
        if not lw.size:
            return np.full(k, np.inf)
        w = np.exp(lw - lw.max())
        keep = w > 1e-6
        cells, w = cells[keep], w[keep] / w[keep].sum()
        ref = self.nodes[fit.best_nodes[k - 1]]  # (K, 2)
        xy = self.cell_xy[cells]  # (P, K, 2)
        best_perm = np.tile(np.arange(k), (len(w), 1))
        best_cost = np.full(len(w), np.inf)
        for perm in itertools.permutations(range(k)):
            d = np.sum((xy[:, list(perm), :] - ref[None]) ** 2, axis=2).sum(axis=1)
            better = d < best_cost
            best_cost = np.where(better, d, best_cost)
            best_perm[better] = np.array(perm)
        matched = np.take_along_axis(xy, best_perm[:, :, None], axis=1)  # (P, K, 2)
        mean = np.einsum("p,pkd->kd", w, matched)
        var = np.einsum("p,pk->k", w, np.sum((matched - mean[None]) ** 2, axis=2))
        return np.asarray(np.sqrt(var + self.cell_var))

    def k_posterior(self) -> np.ndarray:
        """P(K = 1..k_max) (k_max,)."""
        return self.fit().pk

    def sources(self) -> list[tuple[float, float, float]]:
        """The most probable K's refined sources (x cm, y cm, c), strongest first."""
        f = self.fit()
        k = int(np.argmax(f.pk)) + 1
        if k == 1:
            x, y, c, _ = Bayes.refine(self)
            return [(float(x), float(y), float(c))]
        xy = self.nodes[f.best_nodes[k - 1]]
        out = [(float(p[0]), float(p[1]), float(c)) for p, c in
               zip(xy, f.best_c[k - 1], strict=True)]
        return sorted(out, key=lambda t: -t[2])

    # -- decisions --------------------------------------------------------------------------
    def hypotheses(self) -> tuple[np.ndarray, np.ndarray]:
        """``n_hypotheses`` systematic draws from the joint posterior: (indices into the
        concatenated (K, hypothesis) list (H,), weights (H,)); see :meth:`_hyp_list`."""
        lw = np.concatenate(self.fit().logw)
        p = np.exp(lw - lw.max())
        k = min(self.settings.n_hypotheses, p.size)
        c = np.cumsum(p)
        idx = np.searchsorted(c, (np.arange(k) + 0.5) / k * c[-1])
        nodes, count = np.unique(np.minimum(idx, p.size - 1), return_counts=True)
        return nodes, count / count.sum()

    def _hyp_list(self, idx: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """(cells (K,), strengths (K,)) of the concatenated hypotheses ``idx``."""
        f = self.fit()
        sizes = np.cumsum([0] + [lw.size for lw in f.logw])
        out = []
        for i in idx:
            k = int(np.searchsorted(sizes, i, side="right")) - 1
            j = int(i - sizes[k])
            out.append((f.cells[k][j], f.strengths[k][j]))
        return out

    def _cell_field(self, cells: list[int]) -> dict[int, np.ndarray]:
        """G(cell, .) at the drivable nodes for these cells (float32, cached, batched)."""
        missing = [c for c in dict.fromkeys(cells) if c not in self._cell_fields]
        gi, gj = self._geo_ij
        for a in range(0, len(missing), SOLVE_CHUNK):
            ks = missing[a : a + SOLVE_CHUNK]
            fields = self.problem.green.solve_many(self.cell_xy[ks])
            for k, f in zip(ks, fields, strict=True):
                self._cell_fields[k] = np.asarray(f[gi, gj], dtype=np.float32)
        for c in cells:
            self._cell_fields.move_to_end(c)
        while len(self._cell_fields) > max(self.settings.row_cache, 3 * len(cells)):
            self._cell_fields.popitem(last=False)
        return {c: self._cell_fields[c] for c in cells}

    def _predicted(self, used: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """ln u that each hypothesis (K sources) predicts at the drivable nodes ``used``,
        clipped at the censoring levels (U, H); weights; model variance; noise variance."""
        s = self.settings
        idx, w = self.hypotheses()
        hyps = self._hyp_list(idx)
        flds = self._cell_field([int(c) for cells, _ in hyps for c in cells])
        f = np.empty((used.size, len(hyps)))
        for h, (cells, cs) in enumerate(hyps):
            u = np.zeros(used.size)
            for c, st in zip(cells, cs, strict=True):
                u += st * flds[int(c)][used]
            f[:, h] = np.log(np.maximum(u, _TINY))
        hi = self._m_hi if self._m_hi is not None else math.inf
        lo = self._lc_lo if self._lc_lo is not None else -math.inf
        f = np.clip(f, lo, hi)
        tau_s = float(np.median(self._mtaus)) if self._mtaus else s.tau_guess
        var_model = np.full(used.size, s.model_error**2)
        return f, w, var_model, tau_s**2

    def _decide(self) -> Decision:
        s, ms = self.settings, self.msettings
        if self.done:
            return Decision(done=True, reason=self.last_reason)
        f = self.fit()
        k = int(np.argmax(f.pk)) + 1
        spread = f.spread[k - 1]
        if k == 1:
            # one source: the single-source mode's own stopping rule on its 95 % region
            area = Bayes.region_area(self)
            small = area < self.area_tol
            spread = np.array([math.sqrt(area * 2.0 / (math.pi * 5.991))])
        else:
            small = bool(np.all(spread <= ms.spread_cm))
        if len(self.stops) >= ms.min_stops and f.pk[k - 1] >= ms.k_confidence and small:
            self.done = True
            self.last_reason = (f"K = {k} with P = {f.pk[k - 1]:.3f}, rms radius "
                                f"{float(spread.max()):.1f} cm < {ms.spread_cm:g} cm")
            return Decision(done=True, reason=self.last_reason)
        if len(self.stops) >= s.max_stops:
            self.done = True
            self.last_reason = f"budget: {len(self.stops)} stops"
            return Decision(done=True, reason=self.last_reason)
        self._leg_start = len(self.path_pts)
        tgt, why = self.next_target()
        if tgt is None:
            self.done = True
            self.last_reason = why
            return Decision(done=True, reason=why)
        return Decision(done=False, target=tgt, reason=why)

    def posterior_grid(self) -> np.ndarray:
        """The most probable K's source density on the grid (ny, nx): each hypothesis'
        sources at their cells, weighted, normalized to 1 (0 off the free region)."""
        f = self.fit()
        k = int(np.argmax(f.pk)) + 1
        cells, lw = f.cells[k - 1], f.logw[k - 1]
        out = np.zeros(self.shape)
        if lw.size:
            w = np.exp(lw - lw.max())
            dens = np.zeros(self.cell_node.size)
            for j in range(k):
                np.add.at(dens, cells[:, j], w)
            nd = self.cell_node
            out[self.fi[nd], self.fj[nd]] = dens / dens.sum()
        return out

    def estimate(self) -> Estimate:
        f = self.fit()
        k = int(np.argmax(f.pk)) + 1
        src = self.sources()
        spread = float(np.max(f.spread[k - 1]))
        # a 95 % disk of a circular Gaussian with that rms radius: pi * 5.99 * r^2 / 2
        area = math.pi * 5.991 * spread * spread / 2.0
        if k == 1:
            area = Bayes.region_area(self)
        return Estimate(
            position=(src[0][0], src[0][1]),
            strength=src[0][2],
            region_area=area,
            stops=len(self.stops),
            samples_used=self.samples_used,
            field=self.posterior_grid(),
            field_kind="posterior",
            strength_std=float("nan"),
            region=None,
            sources=tuple(src),
            k_posterior=tuple(float(p) for p in f.pk),
        )

    def summary(self) -> dict[str, Any]:
        """The estimate as plain data: each source (x, y, c) and P(K)."""
        f = self.fit()
        return {
            "sources": [list(s) for s in self.sources()],
            "k_posterior": [float(p) for p in f.pk],
            "k": int(np.argmax(f.pk)) + 1,
        }


def match_sources(
    truth: Sequence[tuple[float, ...]] | Sequence[list[float]],
    est: Sequence[tuple[float, ...]] | Sequence[list[float]],
) -> list[float]:
    """Each true source's error, cm (len(truth),): to its estimate under the assignment with
    the smallest total distance when there are as many estimates, else to the nearest."""
    t = np.array([p[:2] for p in truth], dtype=float).reshape(-1, 2)
    e = np.array([p[:2] for p in est], dtype=float).reshape(-1, 2)
    if not len(e):
        return [math.inf] * len(t)
    d = np.hypot(t[:, None, 0] - e[None, :, 0], t[:, None, 1] - e[None, :, 1])
    if len(t) != len(e):
        return [float(x) for x in d.min(axis=1)]
    best = min(itertools.permutations(range(len(e))),
               key=lambda p: float(sum(d[i, j] for i, j in enumerate(p))))
    return [float(d[i, j]) for i, j in enumerate(best)]
