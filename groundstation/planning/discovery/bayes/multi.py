"""The Bayesian mode over an unknown number of sources (``bayes-multi``): K = 1..3 sources,
each with its own unknown strength, a posterior per K with its evidence.

Model. The signal is linear in the sources, ``u(z) = sum_k c_k G(S_k, z)``, and the
likelihood is the single-source mode's (:class:`.strategy.Bayes`) for that sum: the same bins
(the single-source posterior runs beside this one and this class keeps each bin's row
``G(z_i, .)``, one exact solve per bin, by reciprocity): uncensored bins log-normal,
``-1/2 ((ln u_i - ln sum_k c_k G_ik) / tau_i)^2``; censored bins ``log Phi``; near the flat
top of the sensor curve (with an ``adc_model``) the ADC bins' own likelihood (Gaussian in ADC,
saturated readings censored there), tabulated per bin in ``ln sum_k c_k G_ik``.

Evidence. Positions are uniform over the free nodes, strengths log-uniform on
``strength_range`` times the problem's strength, integrated out per hypothesis (Laplace in
ln c with each strength's mass in the box, :func:`.kernels.fit_tuples`). The sum over
positions runs in three stages: (1) cells of a ``cell_cm`` lattice, every cell, every pair
at least ``min_separation`` apart and the triples of the ``triple_cells`` best cells, under a
linear surrogate (Gaussian in u, so the strengths have a closed form: ``Q = A^T A``,
``v = A^T b``); (2) the best of each K under the exact likelihood, at the cells' centres;
(3) the cell tuples that hold ``fine_mass`` of each K's mass split into the nodes of their
footprints, so that their evidence is the sum over nodes (a peak narrower than a cell is
neither missed nor over-counted) and the estimate lies on the nodes. ``P(K) ~ Z_K
exp(-k_penalty (K - 1))``; the sources of one hypothesis are ``min_separation`` apart and
within 1:``max_ratio`` in strength (a far weak source is the K - 1 hypothesis again).

Decisions. As in :class:`.strategy.Bayes` (whose machinery this class reuses): the
candidate whose leg has the largest expected information gain per second, the hypotheses
drawn from the joint posterior over (K, positions, strengths) and their readings predicted
in ADC space, so a leg that tells one source from two counts as much as one that narrows a
position; each K next to the most probable one is raised to ``k_floor`` of their mass
before normalizing (half of it its best fit), so the legs test K +- 1 too. Stop once ``P(K_map) >=
k_confidence`` and each of its sources' position posterior has an rms radius below
``spread_cm`` (after ``min_stops`` stops) and some sample has come within ``confirm_cm`` of
each (else the car goes there first); with K = 1 the single-source posterior's own estimate
and 95 % region answer. Rival pairs: the pairs around the K = 1 estimate (every pair of
cells within ``local_cm`` of it goes to the exact stage) that fit within ``rival_nats`` of
the best hypothesis (likelihood, no Occam factor), other than the best pair, join the
decisions' hypotheses with ``rival_share`` of the weight and block a stop with K <= 2 while
one is left: near a pair 15-30 cm apart the readings are on the flat top and one source
between them fits as well, so the legs must go where the two models' contours differ.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.special import logsumexp

from groundstation.planning.discovery.api import (
    REJECT_RADIUS_CM,
    Decision,
    DiscoveryProblem,
    Estimate,
)
from groundstation.planning.discovery.bayes.kernels import (
    fit_tuples,
    pair_evidence,
    triple_evidence,
    uniform_interp,
)
from groundstation.planning.discovery.bayes.likelihood import _TINY
from groundstation.planning.discovery.bayes.strategy import Bayes
from groundstation.planning.discovery.settings import BayesMultiSettings

__all__ = ["BayesMulti", "MultiFit", "match_sources"]


def _top(x: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest entries of ``x``, largest first."""
    if x.size > k:
        idx = np.argpartition(x, x.size - k)[x.size - k :]
    else:
        idx = np.arange(x.size)
    return idx[np.argsort(x[idx])[::-1]]


class MultiFit:
    """The posterior at one moment. Per K (lists of length k_max): the hypotheses' sources
    as free-node indices ``nodes`` (P, K), their fitted strengths ``strengths`` (P, K),
    log weights ``logw`` (P,) normalized over all K, ``coarse`` (P,) (True: a cell's
    centre standing for its cell, False: a node of the fine stage), the best hypothesis'
    index ``best`` and its sources' rms radius ``spread`` (K,) cm; ``log_z`` and ``pk``
    (k_max,)."""

    def __init__(self) -> None:
        self.nodes: list[np.ndarray] = []
        self.strengths: list[np.ndarray] = []
        self.logw: list[np.ndarray] = []
        self.coarse: list[np.ndarray] = []
        self.best: list[int] = []
        self.spread: list[np.ndarray] = []
        self.polished: list[tuple[np.ndarray, np.ndarray]] = []
        self.rivals: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.log_z = np.zeros(0)
        self.pk = np.zeros(0)


class BayesMulti(Bayes):
    """The multi-source Bayesian mode as a strategy (see the module docstring)."""

    name = "bayes-multi"

    def __init__(self, problem: DiscoveryProblem, settings: BayesMultiSettings):
        if not 1 <= settings.k_max <= 3:
            raise ValueError(f"k_max must be 1, 2 or 3, not {settings.k_max}")
        # the bins of the single-source posterior, with their rows (filled by _solve_pending)
        self._mkind: list[int] = []
        self._mpar: list[tuple[float, float, float]] = []
        self._mrows: list[np.ndarray] = []
        self._mtabs: list[np.ndarray] = []
        self._mlin: list[tuple[float, float] | None] = []  # ADC bins: (ln u, sd) or None
        self._stash_adc = False
        super().__init__(problem, settings.base)
        self.msettings = settings
        ms = settings
        self.c_lo = problem.strength * settings.base.strength_range[0]
        self.c_hi = problem.strength * settings.base.strength_range[1]
        # position cells: free nodes on a cell_cm lattice; each stands for the nodes of its
        # step x step footprint (the fine stage's nodes)
        step = max(1, round(ms.cell_cm / self.h))
        self._step = step
        lat = np.zeros(self.shape, dtype=bool)
        lat[step // 2 :: step, step // 2 :: step] = True
        lat &= self.free
        self._node_index = np.full(self.shape, -1, dtype=np.int64)
        self._node_index[self.fi, self.fj] = np.arange(self.n)
        ci, cj = np.nonzero(lat)
        self.cell_node = self._node_index[ci, cj]  # (nc,) free-node index of each cell
        self.cell_xy = self.nodes[self.cell_node]
        self.cell_var = (step * self.h) ** 2 / 6.0  # a cell's own spread, cm^2 (two axes)
        ny, nx = self.shape
        fstep = max(1, min(step, round(ms.fine_cm / self.h)))
        off = np.arange(0, step, fstep) - step // 2 + fstep // 2
        fp = np.full((ci.size, off.size * off.size), -1, dtype=np.int64)
        for a, (di, dj) in enumerate(itertools.product(off, off)):
            ii, jj = ci + di, cj + dj
            ok = (ii >= 0) & (ii < ny) & (jj >= 0) & (jj < nx)
            fp[ok, a] = self._node_index[ii[ok], jj[ok]]
        self._footprint = fp  # (nc, sites) free-node indices of the fine sites (-1: none)
        cgrid = np.full(((ny + step - 1) // step, (nx + step - 1) // step), -1, dtype=np.int64)
        cgrid[ci // step, cj // step] = np.arange(ci.size)
        self._cell_of_node = cgrid[self.fi // step, self.fj // step]  # (n,) -1: none
        self._fit_cache: MultiFit | None = None
        self._nbins_fit = -1

    # -- data: the single-source mode's bins, their rows kept ---------------------------------
    def _apply_pending_adc(self) -> None:
        self._stash_adc = True
        try:
            super()._apply_pending_adc()
        finally:
            self._stash_adc = False

    def _solve_pending(self, pend: list[Any]) -> tuple[list[Any], np.ndarray]:
        """As :meth:`Bayes._solve_pending`, keeping every bin and its row for the
        multi-source likelihood: uncensored (kind 0: ln u, tau), censored (1: level, tau,
        side) and ADC bins (2: their log-likelihood tabulated in ln u)."""
        kept, rows = super()._solve_pending(pend)
        for p, row in zip(kept, rows, strict=True):
            if self._stash_adc:
                self._add_adc_bin(p)
            elif int(p[4]) == 0:
                self._mkind.append(0)
                self._mpar.append((float(p[2]), float(p[3]), 0.0))
                self._mlin.append(None)
            else:
                self._mkind.append(1)
                self._mpar.append((float(p[2]), float(p[3]), float(p[4])))
                self._mlin.append(None)
            self._mrows.append(np.asarray(row, dtype=np.float32))
        return kept, rows

    def _add_adc_bin(self, obs: tuple[float, float, int, float, int]) -> None:
        """An ADC bin: its log-likelihood and two derivatives on the ADC table's ln u grid
        (the same term as the single-source mode's, of ``ln(sum_k c_k G)``), and for the
        linear first stage its reading in ln u with an sd (None when its readings are on
        the flat top)."""
        assert self._adc is not None
        x0, dx, tab, slope, sigma, _, _ = self._adc
        grid = x0 + dx * np.arange(tab.size)
        ll = self._adc_loglik(grid, np.zeros(1), [obs])[0]
        d1 = np.gradient(ll, dx)
        d2 = np.gradient(d1, dx)
        self._mkind.append(2)
        self._mpar.append((0.0, 0.0, float(len(self._mtabs))))
        self._mtabs.append(np.stack([ll, d1, d2]))
        n_u, mean = int(obs[2]), float(obs[3])
        lin = None
        if n_u > 0:
            j = int(np.searchsorted(tab, mean))
            if 0 < j < tab.size and slope[j] > 0:
                xa = float(grid[j])
                v = sigma * sigma / n_u + float(slope[j]) ** 2 * float(
                    self._adc_rel2(np.array([xa]))[0])
                sd = math.sqrt(v) / float(slope[j])
                if sd < self.msettings.lin_adc_sd:
                    lin = (xa, sd)
        self._mlin.append(lin)

    def _process(self) -> None:
        Bayes._process(self)
        if len(self._mkind) != self._nbins_fit:
            self._fit_cache = None

    def observe_sample(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, t_s: float
    ) -> Decision | None:
        """Queue the sample (the posterior is brought up to date at the stops)."""
        self._queue.append((float(x), float(y), float(u), float(sigma_u), bool(saturated)))
        self.path_pts.append((float(x), float(y)))
        return None

    def _bins(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                             np.ndarray]:
        """(GT (n, B) float32 node-major, kind (B,), pa, pb, pc (B,), tables (3 Ba, T))."""
        B = len(self._mkind)
        GT = (np.ascontiguousarray(np.stack(self._mrows, axis=1)) if B
              else np.zeros((self.n, 0), dtype=np.float32))
        par = np.array(self._mpar, dtype=float).reshape(-1, 3)
        tabs = (np.ascontiguousarray(np.concatenate(self._mtabs, axis=0)) if self._mtabs
                else np.zeros((3, 2)))
        return (GT, np.array(self._mkind, dtype=np.int64), np.ascontiguousarray(par[:, 0]),
                np.ascontiguousarray(par[:, 1]), np.ascontiguousarray(par[:, 2]), tabs)

    def _linear_system(self) -> tuple[np.ndarray, np.ndarray]:
        """The first stage's surrogate, Gaussian in u: (A (B', n), b (B',)) with rows
        ``G(z_i, .) / (s_i u_i)`` and ``b_i = 1 / s_i`` (s_i the bin's sd in ln u): the
        uncensored bins, the ADC bins off the flat top (their reading inverted through the
        curve), the low bins softly (``u ~ N(L / 2, L^2)``). The censored high bins and the
        flat-top ADC bins enter only the exact second stage."""
        a_rows, b = [], []
        for kd, (pa, pb, pc), lin, row in zip(self._mkind, self._mpar, self._mlin,
                                               self._mrows, strict=True):
            if kd == 0:
                a_rows.append(row / (pb * math.exp(pa)))
                b.append(1.0 / pb)
            elif kd == 1 and pc < 0:
                a_rows.append(row / math.exp(pa))
                b.append(0.5)
            elif kd == 2 and lin is not None:
                a_rows.append(row / (lin[1] * math.exp(lin[0])))
                b.append(1.0 / lin[1])
        A = np.array(a_rows, dtype=np.float64).reshape(-1, self.n)
        return A, np.array(b, dtype=float)

    def _exact(self, data: tuple[np.ndarray, ...], hyps: np.ndarray, l0: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`.kernels.fit_tuples` on the bins ``data`` (from :meth:`_bins`)."""
        GT, kind, pa, pb, pc, tabs = data
        x0, dx = (self._adc[0], self._adc[1]) if self._adc is not None else (0.0, 1.0)
        return fit_tuples(GT, kind, pa, pb, pc, tabs, float(x0), float(dx),
                          np.ascontiguousarray(hyps, dtype=np.int64),
                          np.ascontiguousarray(l0, dtype=np.float64), float(self.l_lo),
                          float(self.l_hi), int(self.msettings.newton_iters))

    def tuple_loglik(self, nodes: np.ndarray, c0: np.ndarray | None = None
                     ) -> tuple[float, float, np.ndarray]:
        """Sources at the free nodes ``nodes`` (K,) under the exact likelihood: (log-
        likelihood at the fitted strengths, log evidence given the positions, strengths
        (K,)), fitted from ``c0`` (default: the geometric middle of the box)."""
        nd = np.asarray(nodes, dtype=np.int64)[None, :]
        l0 = (np.full(nd.shape, 0.5 * (self.l_lo + self.l_hi)) if c0 is None
              else np.log(np.asarray(c0, dtype=float))[None, :])
        ll, lev, lc = self._exact(self._bins(), nd, l0)
        return float(ll[0]), float(lev[0]), np.exp(lc[0])

    # -- the posterior over K and positions -------------------------------------------------
    def fit(self) -> MultiFit:
        """The posterior over (K, positions, strengths) from every bin so far (cached).

        Three stages: (1) every cell, pair of cells and triple of the best cells under the
        linear surrogate (:meth:`_linear_system`; strengths in closed form); (2) the best of
        each K under the exact likelihood (:func:`.kernels.fit_tuples`: log-normal
        uncensored bins, censored bins, the ADC bins' own likelihood), strengths fitted in
        ln c and integrated out (Laplace); (3) the cell tuples holding most of each K's
        mass split into their footprints' nodes (exact likelihood again), so each such
        cell's evidence is the average over its nodes and the estimate is on the nodes.
        ``log Z_K`` is the log-sum of K's weights under the uniform position prior."""
        self._process()
        if self._fit_cache is not None:
            return self._fit_cache
        ms = self.msettings
        out = MultiFit()
        cn, nc = self.cell_node, self.cell_node.size
        self._nbins_fit = len(self._mkind)
        A, b = self._linear_system()
        if not self._mkind or A.shape[0] == 0:
            # nothing measured: the prior (K = 1, positions uniform)
            for k in range(1, ms.k_max + 1):
                nodes = cn[:, None] if k == 1 else np.zeros((0, k), dtype=np.int64)
                out.nodes.append(nodes)
                out.strengths.append(np.full(nodes.shape, math.sqrt(self.c_lo * self.c_hi)))
                out.logw.append(np.full(nodes.shape[0], -math.log(max(nc, 1))))
                out.coarse.append(np.ones(nodes.shape[0], dtype=bool))
                out.best.append(0)
                out.spread.append(np.full(k, np.inf))
                out.polished.append((cn[:k].copy(), np.ones(k)))
            out.log_z = np.array([0.0] + [-np.inf] * (ms.k_max - 1))
            out.pk = np.exp(out.log_z - logsumexp(out.log_z))
            self._fit_cache = out
            return out
        data = self._bins()
        Ac = A[:, cn]
        Q = Ac.T @ Ac
        v = Ac.T @ b
        bb = float(b @ b)
        ridge = 1e-9 * float(np.mean(np.diag(Q))) + 1e-300
        # stage 1: K = 1 every cell, pairs, triples of the best cells (linear surrogate)
        m1 = np.diag(Q) + ridge
        c1 = np.clip(v / m1, self.c_lo, self.c_hi)
        ll1 = -0.5 * np.maximum(bb - 2 * c1 * v + c1 * c1 * m1, 0.0)
        stage1: list[tuple[np.ndarray, np.ndarray, float]] = [
            (np.arange(nc)[:, None], c1[:, None], float(nc))]
        lin_score = [ll1]
        if ms.k_max >= 2:
            pairs, lev2, _, p1, p2, n_pairs = pair_evidence(
                Q, v, bb, self.cell_xy, ms.min_separation**2, self.c_lo, self.c_hi, ridge)
            top = _top(lev2, ms.stage_two[1])
            stage1.append((pairs[top], np.stack([p1[top], p2[top]], axis=1), float(n_pairs)))
            lin_score.append(lev2[top])
        if ms.k_max >= 3:
            score = ll1.copy()
            if len(stage1) > 1 and stage1[1][0].shape[0]:
                pr, lv = stage1[1][0], lin_score[1]
                np.maximum.at(score, pr[:, 0], lv)
                np.maximum.at(score, pr[:, 1], lv)
            cells = np.argsort(score)[::-1][: ms.triple_cells]
            tr, lev3, _, c3 = triple_evidence(
                Q, v, bb, cells.astype(np.int64), self.cell_xy, ms.min_separation**2,
                self.c_lo, self.c_hi, ridge)
            top = _top(lev3, ms.stage_two[2])
            n2 = stage1[1][2] if len(stage1) > 1 else 1.0
            frac = n2 / max(1, nc * (nc - 1) // 2)
            n3 = max(1.0, math.comb(nc, 3) * frac**3)
            stage1.append((tr[top], c3[top], n3))
        lfp = math.log(self._footprint.shape[1])
        local: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        for k, (cells_k, cs_k, count) in enumerate(stage1, start=1):
            if not cells_k.shape[0]:
                out.nodes.append(np.zeros((0, k), dtype=np.int64))
                out.strengths.append(np.zeros((0, k)))
                out.logw.append(np.zeros(0))
                out.coarse.append(np.zeros(0, dtype=bool))
                out.polished.append((np.zeros(k, dtype=np.int64), np.ones(k)))
                continue
            if k == 2 and ms.local_cm > 0:
                # the pairs around the best single source: near two sources 15-30 cm apart
                # the readings are on the flat top, which the linear surrogate leaves out,
                # so it ranks the true pair low; every pair of cells within local_cm of the
                # K = 1 estimate goes to the exact stage too
                cells_k, cs_k = self._with_local_pairs(cells_k, cs_k, out.polished[0])
            # stage 2: the exact likelihood at the cells' centres
            ll_k, lev_k, lc_k = self._exact(data, cn[cells_k], np.log(cs_k))
            if k == 2:
                local = (cells_k, ll_k, lc_k)
            lev_k = self._ratio_prior(lev_k, lc_k)
            lw_k = lev_k - math.log(count)
            # stage 3: the tuples with most of the mass, on their footprints' nodes
            order = np.argsort(lw_k)[::-1]
            w = np.exp(lw_k[order] - lw_k[order[0]])
            cum = np.cumsum(w) / w.sum()
            nsel = min(int(np.searchsorted(cum, ms.fine_mass)) + 1, ms.fine_tuples[k - 1])
            sel = order[:nsel]
            fine = [self._sites(data, cells_k[t], lc_k[t]) for t in sel]
            done = {tuple(cells_k[t]) for t in sel}
            keep = np.ones(cells_k.shape[0], dtype=bool)
            keep[sel] = False
            # the best site tuple polished on the nodes; when it lands in cells not yet split
            # (the search's stages missed its mode), those are split too and it goes again
            pol: tuple[np.ndarray, np.ndarray] = (cn[cells_k[order[0]]], np.exp(lc_k[order[0]]))
            for _ in range(3):
                allf = [(fn, fev, flc) for fn, fev, flc in fine if fn.shape[0]]
                if not allf:
                    break
                fn = np.concatenate([f_[0] for f_ in allf])
                fev = np.concatenate([f_[1] for f_ in allf])
                flc = np.concatenate([f_[2] for f_ in allf])
                j = int(np.argmax(fev))
                pol = self._polish(data, fn[j], flc[j])
                pc = self._cell_of_node[pol[0]]
                key = tuple(int(c) for c in np.sort(pc))
                if (pc < 0).any() or key in done:
                    break
                done.add(key)
                same = np.all(np.sort(cells_k, axis=1) == np.array(key)[None, :], axis=1)
                keep &= ~same
                fine.append(self._sites(data, np.array(key), np.log(pol[1])))
            fn = np.concatenate([f_[0] for f_ in fine]) if fine else np.zeros((0, k), np.int64)
            fev = np.concatenate([f_[1] for f_ in fine]) if fine else np.zeros(0)
            flc = np.concatenate([f_[2] for f_ in fine]) if fine else np.zeros((0, k))
            out.nodes.append(np.concatenate([cn[cells_k[keep]], fn]))
            out.strengths.append(np.exp(np.concatenate([lc_k[keep], flc])))
            out.logw.append(np.concatenate([lw_k[keep], fev - math.log(count) - k * lfp]))
            out.coarse.append(np.concatenate([np.ones(int(keep.sum()), dtype=bool),
                                              np.zeros(fn.shape[0], dtype=bool)]))
            out.polished.append(pol)
        if local is not None:
            out.rivals = self._rivals(data, *local, out.polished[0], out.polished[1])
        # the prior on K: each source beyond the first costs k_penalty nats
        out.logw = [lw - ms.k_penalty * k for k, lw in enumerate(out.logw)]
        log_z = [float(logsumexp(lw)) if lw.size else -np.inf for lw in out.logw]
        while len(log_z) < ms.k_max:
            k = len(log_z) + 1
            log_z.append(-np.inf)
            out.nodes.append(np.zeros((0, k), dtype=np.int64))
            out.strengths.append(np.zeros((0, k)))
            out.logw.append(np.zeros(0))
            out.coarse.append(np.zeros(0, dtype=bool))
            out.polished.append((np.zeros(k, dtype=np.int64), np.ones(k)))
        out.log_z = np.array(log_z)
        tot = float(logsumexp(out.log_z))
        out.pk = np.exp(out.log_z - tot)
        out.logw = [lw - tot for lw in out.logw]
        out.best = [int(np.argmax(lw)) if lw.size else 0 for lw in out.logw]
        out.spread = [self._spread(out, k)[0] for k in range(1, ms.k_max + 1)]
        self._fit_cache = out
        return out

    def _with_local_pairs(self, cells: np.ndarray, cs: np.ndarray,
                          single: tuple[np.ndarray, np.ndarray]
                          ) -> tuple[np.ndarray, np.ndarray]:
        """The K = 2 cell pairs ``cells`` (P, 2) with strengths ``cs`` (P, 2) and every pair
        of cells within ``local_cm`` of the K = 1 estimate ``single`` (its node (1,) and
        strength (1,)), ``min_separation`` apart, not yet among them (each source starting
        at half the single source's strength)."""
        ms = self.msettings
        xy = self.nodes[single[0][0]]
        near = np.nonzero(np.hypot(self.cell_xy[:, 0] - xy[0], self.cell_xy[:, 1] - xy[1])
                          <= ms.local_cm)[0]
        if near.size < 2:
            return cells, cs
        a, b = np.triu_indices(near.size, 1)
        pa, pb = near[a], near[b]
        d2 = np.sum((self.cell_xy[pa] - self.cell_xy[pb]) ** 2, axis=1)
        ok = d2 >= ms.min_separation**2
        loc = np.stack([pa[ok], pb[ok]], axis=1)
        if not loc.size:
            return cells, cs
        have = {(int(i), int(j)) for i, j in np.sort(cells, axis=1)}
        new = np.array([(i, j) not in have for i, j in loc], dtype=bool)
        loc = loc[new]
        c0 = np.full(loc.shape, 0.5 * float(single[1][0]))
        return (np.concatenate([cells, loc]).astype(np.int64),
                np.concatenate([cs, np.clip(c0, self.c_lo, self.c_hi)]))

    def _rivals(self, data: tuple[np.ndarray, ...], cells: np.ndarray, ll: np.ndarray,
                lc: np.ndarray, single: tuple[np.ndarray, np.ndarray],
                pair: tuple[np.ndarray, np.ndarray]
                ) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """The pairs that fit the data about as well as the best hypothesis and could have
        merged into the single source ``single`` (its node (1,) and strength (1,)): cell
        pairs ``cells`` (P, 2) with both sources within ``local_cm`` of it, ``rival_sep``
        apart, strengths within 1:``max_ratio``, other than the best pair ``pair`` (nodes
        (2,), strengths (2,)), whose log-likelihood (``ll`` (P,) at the cells' centres, ln
        strengths ``lc`` (P, 2); maximized over the strengths, no Occam factor) is within
        ``rival_nats`` of the better of ``single`` and ``pair`` once polished on the nodes;
        at most ``rivals`` of them (``3 rivals`` polished at most), none within 1.5 cells of
        another: [(nodes (2,), strengths (2,), log-likelihood minus the better one's)],
        best first. Near two sources 15-30 cm apart every reading is on the flat top and
        one source between them fits as well as the pair: only readings where their
        contours differ tell them apart, and while such a rival is left the data have not."""
        ms = self.msettings
        if ms.rivals <= 0 or not cells.shape[0]:
            return []
        ll1 = float(self._exact(data, np.asarray(single[0])[None, :],
                                np.log(np.asarray(single[1]))[None, :])[0][0])
        ll2 = float(self._exact(data, np.asarray(pair[0])[None, :],
                                np.log(np.asarray(pair[1]))[None, :])[0][0])
        ref = max(ll1, ll2)
        best2 = self.nodes[np.asarray(pair[0])]
        xy = self.cell_xy[cells]  # (P, 2, 2)
        s0 = self.nodes[single[0][0]]
        dist = np.hypot(xy[..., 0] - s0[0], xy[..., 1] - s0[1]).max(axis=1)
        sep = np.hypot(*(xy[:, 0] - xy[:, 1]).T)
        ok = ((dist <= ms.local_cm) & (sep >= ms.rival_sep)
              & (np.abs(lc[:, 0] - lc[:, 1]) <= math.log(ms.max_ratio))
              & (ll >= ref - ms.rival_nats - 2.0))
        out: list[tuple[np.ndarray, np.ndarray, float]] = []
        tries = 0
        for j in np.nonzero(ok)[0][np.argsort(-ll[ok])]:
            if len(out) >= ms.rivals or tries >= 3 * ms.rivals:
                break
            if (self._same_pair(best2, self.cell_node[cells[j]])
                    or any(self._same_pair(self.cell_xy[cells[j]], nd) for nd, _, _ in out)):
                continue
            tries += 1
            nd, cs = self._polish(data, self.cell_node[cells[j]], lc[j])
            if (self._same_pair(best2, nd)
                    or any(self._same_pair(self.nodes[nd], o) for o, _, _ in out)):
                continue
            if max(cs) > ms.max_ratio * min(cs):
                continue
            llp = float(self._exact(data, nd[None, :], np.log(cs)[None, :])[0][0])
            if llp >= ref - ms.rival_nats:
                out.append((nd, cs, llp - ref))
        return out

    def _same_pair(self, xy: np.ndarray, nodes: np.ndarray) -> bool:
        """Whether the pair at ``xy`` (2, 2) cm and the pair at the free nodes ``nodes``
        (2,) are the same up to 1.5 cells (either order)."""
        q = self.nodes[nodes]
        d = min(float(np.hypot(*(q - xy[::o]).T).max()) for o in (1, -1))
        return d < 1.5 * self.msettings.cell_cm

    def _sites(self, data: tuple[np.ndarray, ...], cells: np.ndarray, lc: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stage three for one cell tuple (K,): every combination of its cells' fine sites
        (sources ``min_separation`` apart) under the exact likelihood from ln strengths
        ``lc`` (K,): (nodes (S, K), log evidence (S,), ln strengths (S, K))."""
        ms = self.msettings
        k = cells.size
        fp = self._footprint
        combos = np.array(list(itertools.product(*[fp[c] for c in cells])),
                          dtype=np.int64).reshape(-1, k)
        combos = combos[(combos >= 0).all(axis=1)]
        if k > 1 and combos.size:
            xy = self.nodes[combos]
            ok = np.ones(combos.shape[0], dtype=bool)
            for a, bq in itertools.combinations(range(k), 2):
                ok &= np.sum((xy[:, a] - xy[:, bq]) ** 2, axis=1) >= ms.min_separation**2
            combos = combos[ok]
        _, fev, flc = self._exact(data, combos, np.repeat(np.asarray(lc)[None, :],
                                                          combos.shape[0], axis=0))
        return combos, self._ratio_prior(fev, flc), flc

    def _ratio_prior(self, lev: np.ndarray, lc: np.ndarray) -> np.ndarray:
        """The prior on the strengths of one hypothesis' sources: within 1:``max_ratio``
        of each other (a source much weaker than the others, where nothing was measured, is
        the same hypothesis as K - 1 and would only blur the K posterior and the legs that
        test it). Log evidence ``lev`` (P,) with the hypotheses whose fitted ln strengths
        ``lc`` (P, K) break it pushed down by 1e6 nats (their order kept)."""
        if lc.shape[1] < 2 or not lev.size:
            return lev
        bad = (lc.max(axis=1) - lc.min(axis=1)) > math.log(self.msettings.max_ratio)
        return np.where(bad, lev - 1e6, lev)

    def _polish(self, data: tuple[np.ndarray, ...], nodes: np.ndarray, lc: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Coordinate descent of the best hypothesis' sources on the grid's nodes
        (``polish_window`` nodes each side, sweeps until no source moves, at most 10; exact
        likelihood):
        (free-node indices (K,), strengths (K,))."""
        ms = self.msettings
        w = ms.polish_window
        ny, nx = self.shape
        best, bl = np.array(nodes, dtype=np.int64), np.array(lc, dtype=float)
        ll = float(self._exact(data, best[None, :], bl[None, :])[0][0])
        for _ in range(10):
            moved = False
            for k in range(best.size):
                i0, j0 = int(self.fi[best[k]]), int(self.fj[best[k]])
                ii, jj = np.mgrid[max(0, i0 - w) : min(ny, i0 + w + 1),
                                  max(0, j0 - w) : min(nx, j0 + w + 1)]
                cand = self._node_index[ii.ravel(), jj.ravel()]
                cand = cand[(cand >= 0) & (cand != best[k])]
                if best.size > 1 and cand.size:
                    others = np.delete(self.nodes[best], k, axis=0)
                    d2 = np.min(np.sum((self.nodes[cand][:, None] - others[None]) ** 2, axis=2),
                                axis=1)
                    cand = cand[d2 >= ms.min_separation**2]
                if not cand.size:
                    continue
                trial = np.repeat(best[None, :], cand.size, axis=0)
                trial[:, k] = cand
                lls, _, lcs = self._exact(data, trial, np.repeat(bl[None, :], cand.size, 0))
                j = int(np.argmax(lls))
                if lls[j] > ll + 1e-9:
                    best, bl, ll, moved = trial[j], lcs[j], float(lls[j]), True
            if not moved:
                break
        return best, np.exp(bl)

    def _matched(self, fit: MultiFit, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                        np.ndarray]:
        """K's hypotheses with their sources matched to the best hypothesis' (the cheapest
        assignment): (positions (P, K, 2) cm, ln strengths (P, K), weights (P,) summing to
        1, coarse (P,)), hypotheses below 1e-6 of the best left out."""
        lw = fit.logw[k - 1]
        w = np.exp(lw - lw.max())
        keep = w > 1e-6
        xy = self.nodes[fit.nodes[k - 1][keep]]
        ls = np.log(fit.strengths[k - 1][keep])
        w, coarse = w[keep] / w[keep].sum(), fit.coarse[k - 1][keep]
        ref = self.nodes[fit.nodes[k - 1][fit.best[k - 1]]]  # (K, 2)
        best_perm = np.tile(np.arange(k), (len(w), 1))
        best_cost = np.full(len(w), np.inf)
        for perm in itertools.permutations(range(k)):
            d = np.sum((xy[:, list(perm), :] - ref[None]) ** 2, axis=2).sum(axis=1)
            better = d < best_cost
            best_cost = np.where(better, d, best_cost)
            best_perm[better] = np.array(perm)
        xy = np.take_along_axis(xy, best_perm[:, :, None], axis=1)
        ls = np.take_along_axis(ls, best_perm, axis=1)
        return xy, ls, w, coarse

    def _spread(self, fit: MultiFit, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rms radius (K,) cm of each source over K's posterior, with the coarse cells' own
        spread; the estimate: each source's posterior mean (K, 2) over the hypotheses whose
        sources all lie within ``estimate_radius`` of the best's, and its strength (K,))."""
        if not fit.logw[k - 1].size:
            return np.full(k, np.inf), np.zeros((k, 2)), np.ones(k)
        xy, ls, w, coarse = self._matched(fit, k)
        mean = np.einsum("p,pkd->kd", w, xy)
        var = np.einsum("p,pk->k", w, np.sum((xy - mean[None]) ** 2, axis=2))
        var = var + float(w[coarse].sum()) * self.cell_var
        ref = self.nodes[fit.nodes[k - 1][fit.best[k - 1]]]
        near = np.all(np.sum((xy - ref[None]) ** 2, axis=2)
                      <= self.settings.estimate_radius**2, axis=1)
        wn = w[near] / w[near].sum()
        est = np.einsum("p,pkd->kd", wn, xy[near])
        return np.asarray(np.sqrt(var)), est, np.exp(wn @ ls[near])

    def k_posterior(self) -> np.ndarray:
        """P(K = 1..k_max) (k_max,)."""
        return self.fit().pk

    def sources(self) -> list[tuple[float, float, float]]:
        """The most probable K's sources (x cm, y cm, c), strongest first: for K = 1 the
        single-source mode's refined estimate, else each source's local posterior mean."""
        f = self.fit()
        k = int(np.argmax(f.pk)) + 1
        if k == 1:
            x, y, c, _ = Bayes.refine(self)
            return [(float(x), float(y), float(c))]
        nd, cs = f.polished[k - 1]
        out = [(float(p[0]), float(p[1]), float(c)) for p, c in
               zip(self.nodes[nd], cs, strict=True)]
        return sorted(out, key=lambda t: -t[2])

    # -- decisions --------------------------------------------------------------------------
    def hypotheses(self) -> tuple[np.ndarray, np.ndarray]:
        """``n_hypotheses`` systematic draws from the joint posterior with each K next to the
        most probable one raised to ``k_floor`` of the mass before normalizing (so that the legs are
        chosen to tell K from K +- 1 too, not only to narrow the positions of the most
        probable K): (indices into the concatenated (K, hypothesis) list (H,), weights (H,));
        see :meth:`_hyp_list`."""
        f = self.fit()
        kmap = int(np.argmax(f.pk))
        floor = self.msettings.k_floor
        parts = []
        for k, lwk in enumerate(f.logw):
            if not lwk.size:
                parts.append(lwk)
                continue
            lzk = float(logsumexp(lwk))
            if (abs(k - kmap) == 1 and math.isfinite(lzk) and f.pk[k] < floor
                    and not (kmap == 0 and self.msettings.rivals > 0)):
                lwk = lwk - lzk + math.log(floor)
            parts.append(lwk)
        lw = np.concatenate(parts)
        p = np.exp(lw - lw.max())
        k = min(self.settings.n_hypotheses, p.size)
        c = np.cumsum(p)
        idx = np.searchsorted(c, (np.arange(k) + 0.5) / k * c[-1])
        nodes, count = np.unique(np.minimum(idx, p.size - 1), return_counts=True)
        return nodes, count / count.sum()

    def _hyp_list(self, idx: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """(free-node indices (K,), strengths (K,)) of the concatenated hypotheses ``idx``."""
        f = self.fit()
        sizes = np.cumsum([0] + [lw.size for lw in f.logw])
        out = []
        for i in idx:
            k = int(np.searchsorted(sizes, i, side="right")) - 1
            j = int(i - sizes[k])
            out.append((f.nodes[k][j], f.strengths[k][j]))
        return out

    def _predicted(self, used: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The readings each hypothesis (K sources) predicts at the drivable nodes ``used``
        (U, H): in ADC with an ``adc_model`` (clipped at saturation; the variance from the
        curve's slope), else ln u clipped at the censoring levels; weights (H,); model
        variance (U,); noise variance of one sample (as :meth:`Bayes._predicted`)."""
        s = self.settings
        idx, w = self.hypotheses()
        hyps = self._hyp_list(idx)
        # the best (polished) hypothesis of each K next to the most probable one, with half
        # of that K's floor: its posterior draws alone are mostly the most probable K's
        # sources plus a weak one where nothing was measured, which no leg tells apart; the
        # best fit of K +- 1 (two sources merged into one, or one split in two) is what a
        # leg must test
        f = self.fit()
        kmap = int(np.argmax(f.pk))
        extra = [f.polished[k] for k in range(len(f.pk))
                 if abs(k - kmap) == 1 and f.pk[k] < self.msettings.k_floor
                 and f.logw[k].size]
        if extra:
            share = 0.5 * self.msettings.k_floor
            hyps = hyps + [(np.asarray(nd), np.asarray(cs)) for nd, cs in extra]
            w = np.concatenate([w * (1.0 - share * len(extra)), np.full(len(extra), share)])
        if f.rivals and kmap <= 1:
            # the pairs that fit as well as the single source and could have merged into it
            # (their readings on the flat top): the legs must tell them from it
            rw = np.exp(np.array([d for _, _, d in f.rivals]))
            rw = self.msettings.rival_share * rw / rw.sum()
            hyps = hyps + [(nd, cs) for nd, cs, _ in f.rivals]
            w = np.concatenate([w * (1.0 - self.msettings.rival_share), rw])
        uniq = np.unique(np.concatenate([nd for nd, _ in hyps]))
        rows = self._hypothesis_rows(uniq)[:, used]
        where = {int(nd): r for r, nd in enumerate(uniq)}
        u = np.zeros((used.size, len(hyps)))
        for h, (nd, cs) in enumerate(hyps):
            for node, c in zip(nd, cs, strict=True):
                u[:, h] += c * rows[where[int(node)]]
        lng = np.log(np.maximum(u, _TINY))
        lvar = self.msettings.strength_var
        if self._adc is not None:
            x0, dx, tab, slope, sigma, adc_sat, model_rel = self._adc
            f = np.minimum(uniform_interp(lng, x0, dx, tab), adc_sat)
            var_model = (uniform_interp(lng, x0, dx, slope) ** 2 @ w) * (model_rel**2 + lvar)
            return f, w, var_model, float(sigma * sigma)
        tau_s = float(np.median(self.taus)) if self.taus else s.tau_guess
        hi = self._lc_hi if self._lc_hi is not None else math.inf
        lo = self._lc_lo if self._lc_lo is not None else -math.inf
        var_model = np.full(used.size, s.model_error**2 + lvar)
        return np.clip(lng, lo, hi), w, var_model, tau_s**2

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
        if k <= 2 and f.rivals:
            # a pair that fits as well and could have merged into the single source is not
            # excluded yet
            small = False
        confirm: tuple[float, float] | None = None
        if len(self.stops) >= ms.min_stops and f.pk[k - 1] >= ms.k_confidence and small:
            confirm = self._unconfirmed()
        if (len(self.stops) >= ms.min_stops and f.pk[k - 1] >= ms.k_confidence and small
                and confirm is None):
            self.done = True
            self.last_reason = (f"K = {k} with P = {f.pk[k - 1]:.3f}, rms radius "
                                f"{float(spread.max()):.1f} cm < {ms.spread_cm:g} cm")
            return Decision(done=True, reason=self.last_reason)
        if len(self.stops) >= s.max_stops:
            self.done = True
            self.last_reason = f"budget: {len(self.stops)} stops"
            return Decision(done=True, reason=self.last_reason)
        self._leg_start = len(self.path_pts)
        if confirm is not None:
            return Decision(done=False, target=confirm, reason=(
                f"K = {k} with P = {f.pk[k - 1]:.3f}: confirm a source no sample has been "
                f"within {ms.confirm_cm:g} cm of"))
        tgt, why = self.next_target()
        if tgt is None:
            self.done = True
            self.last_reason = why
            return Decision(done=True, reason=why)
        return Decision(done=False, target=tgt, reason=why)

    def _unconfirmed(self) -> tuple[float, float] | None:
        """The confirmation rule: the reachable candidate nearest to the first of the most
        probable K's estimated sources that no sample (on a leg or at a stop) has come within
        ``confirm_cm`` of (x, y cm), or None when every source has one, or when no candidate
        is nearer to it than the nearest sample (the car cannot get closer): every source
        reported has been measured near. (Two sources 15-20 cm apart fitted as one between
        them are not refuted by it: near them the readings are on the sensor's flat top.)"""
        ms = self.msettings
        if ms.confirm_cm <= 0:
            return None
        pts = np.array(self.path_pts + [(x, y) for x, y, _ in self.stops],
                       dtype=float).reshape(-1, 2)
        ok: np.ndarray | None = None
        for sx, sy, _ in self.sources():
            near = float(np.min(np.hypot(pts[:, 0] - sx, pts[:, 1] - sy))) if pts.size else math.inf
            if near <= ms.confirm_cm:
                continue
            if ok is None:
                x, y, _ = self.pose
                ok = np.isfinite(self.travel_times()) & (
                    np.hypot(self.cand_xy[:, 0] - x, self.cand_xy[:, 1] - y)
                    >= self.settings.min_target_distance)
                for rx, ry in self.rejected:
                    ok &= (np.hypot(self.cand_xy[:, 0] - rx, self.cand_xy[:, 1] - ry)
                           >= REJECT_RADIUS_CM)
            if not ok.any():
                continue
            d = np.where(ok, np.hypot(self.cand_xy[:, 0] - sx, self.cand_xy[:, 1] - sy), np.inf)
            b = int(np.argmin(d))
            if d[b] < near - 1.0:
                return float(self.cand_xy[b, 0]), float(self.cand_xy[b, 1])
        return None

    def posterior_grid(self) -> np.ndarray:
        """The most probable K's source density on the grid (ny, nx): each hypothesis'
        sources at their nodes, weighted, normalized to 1 (0 off the free region)."""
        f = self.fit()
        k = int(np.argmax(f.pk)) + 1
        nodes, lw = f.nodes[k - 1], f.logw[k - 1]
        out = np.zeros(self.shape)
        if lw.size:
            w = np.exp(lw - lw.max())
            dens = np.zeros(self.n)
            for j in range(k):
                np.add.at(dens, nodes[:, j], w)
            out[self.fi, self.fj] = dens / dens.sum()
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
