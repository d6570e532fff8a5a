"""Our Bayesian, information-driven mode: the strategy (:class:`Bayes`).

Model. The source S is one of the free nodes x of the grid (uniform prior); its strength c is
unknown with a log-uniform prior on ``strength_range`` times the problem's strength. A reading
at z is ``ln u = ln c + ln G(z, x) + e``, ``e ~ N(0, tau^2)``, with
``tau^2 = (sigma_u / u)^2 + model_error^2``: the calibration's sigma_u (which grows where the
sensor curve flattens) relative to u, since the log floor map makes gray noise a relative
noise on u, plus a relative model error. Saturated readings are right-censored
(``ln u >= ln u_saturation``: likelihood ``Phi((ln c + ln G - ln u_sat) / tau)``); readings at
or below the floor's darkest print ``u_floor`` are left-censored the same way.

Censoring is Tobit-style at fixed thresholds: every reading at or above the level
``censor_gray_hi`` print levels below saturation (saturated or not) counts only as
``u >= that level``, every reading at or below ``censor_gray_lo`` levels above the darkest
print as ``u <= that level``. Near the flat top of the sensor curve the inverse is steep and
skewed and the noisier readings are cut off as saturated, so keeping the rest would bias them
low (see docs/discovery.md, "Measurements behind the choices"); a threshold on the reading itself keeps the kept ones unbiased. Consecutive samples within
``bin_cm`` are merged into one measurement (their sensor noise averages, the model errors --
constant, print quantization, optional distance-growing -- do not).

Inference. With ``l = ln c`` the uncensored log-likelihood is quadratic in l for every x, so
three running sums carry all of it: ``W = sum w_i``, ``S1(x) = sum w_i a_i(x)``,
``S2(x) = sum w_i a_i(x)^2`` with ``w_i = 1/tau_i^2`` and ``a_i(x) = ln u_i - ln G(z_i, x)``.
The prior on l is integrated analytically (a truncated Gaussian). Censored readings are
accumulated on a grid of l values (``n_strength`` cells, the Gaussian part integrated over
each cell exactly). One update costs O(n) for the n free nodes, plus one Green's function
row per new sample-lattice node: rows G(z, .) are computed on a lattice of spacing
``sample_lattice`` (bilinear in z; cached, batched).

Decisions. The next target maximizes expected information gain per second: for each
candidate (a lattice of ``candidate_spacing`` over the reachable region) the mutual
information between the position/strength hypotheses (systematic draws from the posterior)
and the readings of the whole leg to it -- one per ``bin_cm`` bin along the geodesic, and the
stop at its end -- predicted from the hypotheses' own fields (reciprocity) and bounded by the
pairwise estimate of :func:`pairwise_information`, divided by the travel time (8-connected
geodesic distance on the reachable mask plus a turning penalty rho * |heading change| / 2,
over the speed, plus ``stop_time_s``), re-ranked by ``problem.travel_time`` (e.g. the HJ value
function) for the best few when it is given. Stop when the ``credible`` highest-posterior-
density region is smaller than ``area_tol``, at a stop or mid-leg; mid-leg only once some
sample has come within ``confirm_cm`` of the point estimate (else the leg goes on to its stop;
with ``confirm_stops`` a stop, too, first drives to the candidate nearest to it).
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from typing import Any

import numpy as np
import scipy.sparse.csgraph as csgraph
from scipy.special import log_ndtr, ndtr

from groundstation.planning.discovery.api import (
    REJECT_RADIUS_CM,
    Decision,
    DiscoveryProblem,
    Estimate,
)
from groundstation.planning.discovery.bayes.information import (
    hpd_region,
)
from groundstation.planning.discovery.bayes.kernels import (
    leg_bins,
    legs_information,
    uniform_interp,
)
from groundstation.planning.discovery.bayes.likelihood import (
    _TINY,
    _accumulate,
    _censored_logpost,
    _censored_update,
    _gauss_logpost,
    _table_update,
)
from groundstation.planning.discovery.common import Geodesic, bilinear, node_xy, reachable_mask
from groundstation.planning.discovery.settings import BayesSettings

__all__ = ["Bayes"]

#: right-hand sides per call of the factored solver (SuperLU's per-RHS cost is lowest for
#: small blocks; see docs/discovery.md)
SOLVE_CHUNK = 4


class Bayes:
    """The Bayesian mode as a strategy (see :mod:`groundstation.planning.discovery.api`)."""

    name = "bayes"

    def __init__(self, problem: DiscoveryProblem, settings: BayesSettings):
        self.problem = problem
        self.settings = settings
        s = settings
        self.h = float(problem.h)
        self.free = np.asarray(problem.free, dtype=bool)
        self.shape = self.free.shape
        self.reachable = reachable_mask(problem)
        self.rejected: list[tuple[float, float]] = []  # targets the mission could not use
        X, Y = node_xy(self.shape, self.h)
        self.X, self.Y = X, Y
        self.fi, self.fj = np.nonzero(self.free)
        self.nodes = np.stack([self.fj * self.h, self.fi * self.h], axis=1)  # (n, 2)
        self.n = self.fi.size
        c0 = math.log(problem.strength)
        self.l_lo = c0 + math.log(s.strength_range[0])
        self.l_hi = c0 + math.log(s.strength_range[1])
        # strength cells for censored readings and for the strength estimate
        self.l_edges = np.linspace(self.l_lo, self.l_hi, s.n_strength + 1)
        self.l_mid = 0.5 * (self.l_edges[1:] + self.l_edges[:-1])
        # running sums
        self.W = 0.0
        self.S1 = np.zeros(self.n)
        self.S2 = np.zeros(self.n)
        self.Lc = np.zeros((s.n_strength, self.n))  # censored log-likelihood per strength cell
        self.n_censored = 0
        self.samples_used = 0
        self.taus: list[float] = []
        # Green's rows on the sample lattice
        self.lattice = float(s.sample_lattice) if s.sample_lattice else self.h
        self._rows: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._queue: list[tuple[float, float, float, float, bool]] = []
        self._obs: list[tuple[float, float, float, float]] = []  # x, y, ln u, weight
        self._pending: list[tuple[float, float, float, float, int]] = []
        self._cens_obs: list[tuple[float, float, float, float, float]] = []
        self._refined: tuple[float, float, float, float] | None = None
        self._quant = self._quantization()
        self._lc_hi, self._lc_lo = self._censor_levels()
        self._adc = self._adc_table()
        self.area_tol = (
            float(s.area_tol)
            if s.area_tol is not None
            else (30.0 if self._adc is not None else 16.0)
        )
        self._pending_adc: list[tuple[float, float, int, float, int]] = []
        self._adc_obs: list[tuple[float, float, int, float, int]] = []
        self._since_check = 0
        self._last_area = math.inf  # the region's area at the last check
        # candidate targets
        step = max(1, round(s.candidate_spacing / self.h))
        cand = np.zeros(self.shape, dtype=bool)
        off = step // 2
        cand[off::step, off::step] = True
        cand &= self.reachable
        ci, cj = np.nonzero(cand)
        self.cand_xy = np.stack([cj * self.h, ci * self.h], axis=1)
        # legs run where the car can drive (candidates, a subset, are where it may stop)
        drive = self.reachable.copy()
        if problem.drivable is not None:
            dm = np.asarray(problem.drivable, dtype=bool)
            if dm.shape != self.shape:
                raise ValueError(f"drivable has shape {dm.shape}, free {self.shape}")
            drive |= dm & self.free
        self.geo = Geodesic(drive, self.h)
        self._geo_ij = np.nonzero(self.geo.mask)
        self._hrows: OrderedDict[int, np.ndarray] = OrderedDict()  # hypotheses' fields
        self._cand_node = (
            self.geo.index[
                np.rint(self.cand_xy[:, 1] / self.h).astype(np.int64),
                np.rint(self.cand_xy[:, 0] / self.h).astype(np.int64),
            ]
            if self.cand_xy.shape[0]
            else np.zeros(0, dtype=np.int64)
        )
        self.pose = problem.start
        self.stops: list[tuple[float, float, float]] = []
        self.path_pts: list[tuple[float, float]] = []
        self._leg_start = 0  # index into path_pts of the first sample since the last decision
        self.done = False
        self._post: np.ndarray | None = None
        self.last_reason = ""
        self._tree_cache: tuple[tuple[float, float], Any] | None = None

    # -- Green's rows -----------------------------------------------------------------------
    def _solve(self, pts: np.ndarray) -> np.ndarray:
        """G(p, .) on the free nodes for points (m, 2): (m, n) float32, solved in blocks."""
        out = np.zeros((len(pts), self.n), dtype=np.float32)
        for a in range(0, len(pts), SOLVE_CHUNK):
            out[a : a + SOLVE_CHUNK] = self.problem.green.solve_many(pts[a : a + SOLVE_CHUNK])[
                :, self.free
            ]
        return out

    def _lattice_corners(self, x: float, y: float) -> list[tuple[tuple[int, int], float]]:
        L = self.lattice
        fx, fy = x / L, y / L
        j0, i0 = math.floor(fx), math.floor(fy)
        tx, ty = fx - j0, fy - i0
        return [
            ((i0, j0), (1 - tx) * (1 - ty)),
            ((i0, j0 + 1), tx * (1 - ty)),
            ((i0 + 1, j0), (1 - tx) * ty),
            ((i0 + 1, j0 + 1), tx * ty),
        ]

    def _ensure_rows(self, keys: list[tuple[int, int]]) -> None:
        missing = [k for k in dict.fromkeys(keys) if k not in self._rows]
        if missing:
            L = self.lattice
            pts = np.array([[k[1] * L, k[0] * L] for k in missing], dtype=float)
            ok = self._point_free(pts)
            rows = np.zeros((len(missing), self.n), dtype=np.float32)
            if ok.any():
                rows[ok] = self._solve(pts[ok])
            for k, r in zip(missing, rows, strict=True):
                self._rows[k] = r
        for k in keys:
            self._rows.move_to_end(k)
        while len(self._rows) > self.settings.row_cache:
            self._rows.popitem(last=False)

    def _point_free(self, pts: np.ndarray) -> np.ndarray:
        ny, nx = self.shape
        j = np.clip(np.rint(pts[:, 0] / self.h).astype(np.int64), 0, nx - 1)
        i = np.clip(np.rint(pts[:, 1] / self.h).astype(np.int64), 0, ny - 1)
        inside = (
            (pts[:, 0] >= 0)
            & (pts[:, 1] >= 0)
            & (pts[:, 0] <= (nx - 1) * self.h)
            & (pts[:, 1] <= (ny - 1) * self.h)
        )
        return inside & self.free[i, j]

    def green_row(self, x: float, y: float) -> np.ndarray:
        """G((x, y), .) on the free nodes (n,), bilinear on the sample lattice."""
        corners = self._lattice_corners(x, y)
        self._ensure_rows([k for k, _ in corners])
        g = np.zeros(self.n)
        for k, w in corners:
            if w > 0:
                g += w * self._rows[k]
        return g

    # -- data -------------------------------------------------------------------------------
    def _quantization(self) -> float:
        """Std of the floor print's gray quantization in ln u: one gray level spans
        ``ln(u_saturation / u_floor) / print_levels`` (uniform error, / sqrt 12)."""
        usat, ufl = self.problem.u_saturation, self.problem.u_floor
        if self.settings.print_levels is None or usat is None or ufl is None or not usat > ufl:
            return 0.0
        return math.log(usat / ufl) / self.settings.print_levels / math.sqrt(12.0)

    def _censor_levels(self) -> tuple[float | None, float | None]:
        """ln u thresholds of the right and left censoring: ``censor_gray_hi`` print levels
        below the saturation level and ``censor_gray_lo`` above the darkest print."""
        s = self.settings
        usat, ufl = self.problem.u_saturation, self.problem.u_floor
        hi = math.log(usat) if usat is not None else None
        lo = math.log(ufl) if ufl is not None else None
        if hi is not None and lo is not None and s.print_levels and hi > lo:
            step = (hi - lo) / s.print_levels
            return hi - s.censor_gray_hi * step, lo + s.censor_gray_lo * step
        return hi, lo

    def _adc_table(self) -> tuple[float, float, np.ndarray, np.ndarray, float, float, float] | None:
        """(x0, dx, adc(ln u), d adc / d ln u, sigma_adc, adc_saturation, model_rel) of the
        problem's :class:`AdcModel` on a uniform ln u table, in the direction in which the
        ADC grows with u (so saturated means above ``adc_saturation``); None without one."""
        am, usat = self.problem.adc_model, self.problem.u_saturation
        if am is None or usat is None:
            return None
        hi = math.log(usat)
        lo = math.log(self.problem.u_floor) if self.problem.u_floor else hi - 12.0
        lo = min(lo, hi - 1.0)
        dx = 0.005
        grid = np.arange(lo - 1.0, hi + 8.0 + dx, dx)
        tab = np.asarray(am.adc_mean(np.exp(grid)), dtype=float)
        sign = 1.0 if tab[-1] >= tab[0] else -1.0
        self._adc_sign = sign
        tab = sign * tab
        slope = np.gradient(tab, dx)
        model_rel = math.sqrt(self.settings.model_error**2 + self._quant**2)
        return (
            float(grid[0]),
            dx,
            np.ascontiguousarray(tab),
            np.ascontiguousarray(slope),
            float(am.sigma_adc),
            sign * float(am.adc_saturation),
            model_rel,
        )

    def _adc_loglik(
        self,
        lg: np.ndarray,
        ells: np.ndarray,
        bins: list[tuple[float, float, int, float, int]] | None = None,
    ) -> np.ndarray:
        """ADC log-likelihood of the ADC bins (default: all observed ones) for ln G at their
        points ``lg`` (B,) and ln c = ``ells`` (L,), summed over the bins: (L,). With one bin,
        ``lg`` may be any grid of ln G values; then ``[0]`` is the (B,) table over it.

        A bin of ``n_u`` unsaturated readings of mean ADC ``a`` and ``k`` saturated ones under
        x = l + ln G: predicted ADC f = tab(x), ``-(a - f)^2 / 2v - ln(v) / 2`` with
        ``v = sigma^2 / n_u + f'^2 rel2(x)``, plus ``k log Phi((f - adc_sat) /
        sqrt(sigma^2 + f'^2 rel2(x)))``, rel2 from :meth:`_adc_rel2`."""
        assert self._adc is not None
        x0, dx, tab, slope, sigma, adc_sat, _ = self._adc
        obs = self._adc_obs if bins is None else bins
        ob = np.array([[o[2], o[3], o[4]] for o in obs], dtype=float)
        if bins is not None and len(bins) == 1:
            # tabulation: one bin over a grid of ln G values
            x = ells[:, None] + lg[None, :]
            f = np.interp(x, x0 + dx * np.arange(tab.size), tab)
            sm2 = np.interp(x, x0 + dx * np.arange(tab.size), slope) ** 2 * self._adc_rel2(x)
            n_u, mean, k = ob[0]
            v = sigma * sigma / max(n_u, 1.0) + sm2
            ll = -0.5 * (mean - f) ** 2 / v - 0.5 * np.log(v) if n_u > 0 else np.zeros_like(f)
            if k > 0:
                ll = ll + k * log_ndtr((f - adc_sat) / np.sqrt(sigma * sigma + sm2))
            return np.asarray(ll)
        grid = x0 + dx * np.arange(tab.size)
        x = ells[:, None] + lg[None, :]
        f = np.interp(x, grid, tab)
        sm2 = np.interp(x, grid, slope) ** 2 * self._adc_rel2(x)
        n_u, mean, k = ob[:, 0], ob[:, 1], ob[:, 2]
        v = sigma * sigma / np.maximum(n_u, 1.0) + sm2
        ll = np.where(n_u > 0, -0.5 * (mean - f) ** 2 / v - 0.5 * np.log(v), 0.0)
        ll = ll + k * log_ndtr((f - adc_sat) / np.sqrt(sigma * sigma + sm2))
        return np.asarray(ll.sum(axis=1))

    def _adc_rel2(self, x: np.ndarray) -> np.ndarray:
        """Squared relative model error of an ADC bin whose predicted ln u is ``x`` (any
        shape): the constant and quantization terms and, as in :meth:`_tau`, the one growing
        with ln(u_saturation / u) (without it bins far below the flat top were 3x more
        certain in ADC space than the same readings in u)."""
        assert self._adc is not None
        model_rel = self._adc[6]
        usat = self.problem.u_saturation
        far = np.maximum(0.0, math.log(usat) - x) if usat else np.zeros_like(x)
        return np.asarray(model_rel**2 + (self.settings.model_error_log * far) ** 2)

    def _flush_adc(self, b: list[tuple[float, float, float]]) -> None:
        """Add one ADC bin: samples (x, y, adc or nan when saturated) within ``bin_cm``."""
        if not b:
            return
        arr = np.array(b, dtype=float)
        sat = np.isnan(arr[:, 2])
        n_u = int((~sat).sum())
        mean = float(arr[~sat, 2].mean()) if n_u else 0.0
        x, y = float(arr[:, 0].mean()), float(arr[:, 1].mean())
        self._pending_adc.append((x, y, n_u, mean, int(sat.sum())))

    def _tau(self, u: float, rel2: float, n: int = 1) -> float:
        """Relative noise of the mean of ``n`` readings near ``u`` with mean squared relative
        sigma ``rel2``: measurement noise (averages down), plus model errors that do not:
        a constant one, the print's quantization, and one growing with ln(u_saturation / u)
        (the discretization error of G compounds with the distance, e.g. along corridors)."""
        s = self.settings
        ref = self.problem.u_saturation
        far = math.log(ref / u) if (ref is not None and u > 0 and u < ref) else 0.0
        return math.sqrt(
            rel2 / n + s.model_error**2 + self._quant**2 + (s.model_error_log * far) ** 2
        )

    def _flush_censored(self, b: list[tuple[float, float, float, float, int]]) -> None:
        """Add one binned censored measurement: samples (x, y, ln u, rel^2, side) within
        ``bin_cm``, all censored on the same side (+1: above ``_lc_hi``, -1: below
        ``_lc_lo``); like a binned uncensored one, its noise averages, its model error not."""
        if not b:
            return
        arr = np.array([r[:4] for r in b])
        n, side = len(b), b[0][4]
        x, y = float(arr[:, 0].mean()), float(arr[:, 1].mean())
        level = self._lc_hi if side > 0 else self._lc_lo
        if level is None:
            level = float(arr[:, 2].mean())
        tau = self._tau(math.exp(level), float(arr[:, 3].mean()), n)
        self._pending.append((x, y, float(level), tau, int(side)))

    def _flush_bin(self, b: list[tuple[float, float, float, float]]) -> None:
        """Add one binned measurement: samples (x, y, ln u, rel^2) taken within ``bin_cm``."""
        if not b:
            return
        arr = np.array(b)
        n = len(b)
        x, y = float(arr[:, 0].mean()), float(arr[:, 1].mean())
        lu = float(arr[:, 2].mean())
        tau = self._tau(math.exp(lu), float(arr[:, 3].mean()), n)
        self._pending.append((x, y, lu, tau, 0))
        self.taus.append(math.sqrt(float(arr[:, 3].mean())))

    def _solve_pending(self, pend: list[Any]) -> tuple[list[Any], np.ndarray]:
        """The pending bins (tuples starting with x, y cm) whose point is free, and their
        Green's function rows (one batched solve): (kept bins, (k, n))."""
        if not pend:
            return [], np.zeros((0, self.n))
        pts = np.array([[p[0], p[1]] for p in pend])
        ok = self._point_free(pts)
        kept = [p for p, k in zip(pend, ok, strict=True) if k]
        if not kept:
            return [], np.zeros((0, self.n))
        return kept, self._solve(pts[ok])

    def _apply_pending(self) -> None:
        """Solve G(z, .) exactly at every pending bin's point (one batched solve) and add
        the bins: side 0 uncensored (ln u, tau), +1/-1 censored at that level."""
        self._apply_pending_adc()
        pend, rows = self._solve_pending(self._pending)
        self._pending = []
        one = np.ones(1)
        for (x, y, level, tau, side), row in zip(pend, rows, strict=True):
            r2 = row[None, :]
            if side == 0:
                w = 1.0 / (tau * tau)
                _accumulate(r2, one, level, w, self.S1, self.S2)
                self._obs.append((x, y, level, w))
                self.W += w
            else:
                _censored_update(r2, one, self.l_mid, level, tau, side, self.Lc)
                self._cens_obs.append((x, y, level, tau, float(side)))
                self.n_censored += 1

    def _apply_pending_adc(self) -> None:
        """Solve G(z, .) at every pending ADC bin's point and add its ADC log-likelihood."""
        pend, self._pending_adc = self._pending_adc, []
        if self._adc is None:
            return
        pend, rows = self._solve_pending(pend)
        x0, dx, tab = self._adc[0], self._adc[1], self._adc[2]
        grid = x0 + dx * np.arange(tab.size)
        for (x, y, n_u, mean, k_sat), row in zip(pend, rows, strict=True):
            self._adc_obs.append((x, y, n_u, mean, k_sat))
            # the bin's ADC log-likelihood as a function of x = ln(c G) on the table's grid,
            # then one interpolation per node and strength cell
            lltab = np.ascontiguousarray(
                self._adc_loglik(grid, np.zeros(1), [self._adc_obs[-1]])[0]
            )
            _table_update(row[None, :], self.l_mid, x0, dx, lltab, self.Lc)
            self.n_censored += 1

    def _process(self) -> None:
        if not self._queue:
            return
        q, self._queue = self._queue, []
        open_bin: list[tuple[float, float, float, float]] = []
        cens_bin: list[tuple[float, float, float, float, int]] = []
        adc_bin: list[tuple[float, float, float]] = []
        am = self.problem.adc_model if self._adc is not None else None
        for x, y, u, sigma_u, saturated in q:
            sat = saturated
            if not u > 0 or not self._point_free(np.array([[x, y]]))[0]:
                continue
            lu = math.log(u)
            rel = float(sigma_u) / u
            # Tobit censoring at fixed thresholds below the saturation level and above the
            # darkest print (a threshold on the reading itself keeps the kept readings
            # unbiased; near the flat top of the sensor curve they would not be otherwise)
            sat = bool(sat) or (self._lc_hi is not None and lu >= self._lc_hi)
            low = not sat and self._lc_lo is not None and lu <= self._lc_lo
            self.samples_used += 1
            if sat and am is not None:
                # near the flat top: the reading's own ADC likelihood (saturated: censored
                # in ADC at the working range's end), not a censored u
                adc = (
                    math.nan
                    if saturated
                    else self._adc_sign * float(np.asarray(am.adc_mean(np.array([u])))[0])
                )
                if (
                    adc_bin
                    and math.hypot(x - adc_bin[0][0], y - adc_bin[0][1]) > self.settings.bin_cm
                ):
                    self._flush_adc(adc_bin)
                    adc_bin = []
                adc_bin.append((x, y, adc))
                continue
            if not sat and not low:
                if (
                    open_bin
                    and math.hypot(x - open_bin[0][0], y - open_bin[0][1]) > self.settings.bin_cm
                ):
                    self._flush_bin(open_bin)
                    open_bin = []
                open_bin.append((x, y, lu, rel * rel))
                continue
            side = 1 if sat else -1
            if cens_bin and (
                cens_bin[0][4] != side
                or math.hypot(x - cens_bin[0][0], y - cens_bin[0][1]) > self.settings.bin_cm
            ):
                self._flush_censored(cens_bin)
                cens_bin = []
            cens_bin.append((x, y, lu, rel * rel, side))
        self._flush_bin(open_bin)
        self._flush_censored(cens_bin)
        self._flush_adc(adc_bin)
        self._apply_pending()
        self._post = None
        self._refined = None

    def observe_pose(self, pose: tuple[float, float, float]) -> None:
        self.pose = pose

    def observe_sample(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, t_s: float
    ) -> Decision | None:
        self._queue.append((float(x), float(y), float(u), float(sigma_u), bool(saturated)))
        self.path_pts.append((float(x), float(y)))
        self._since_check += 1
        s = self.settings
        near = self._last_area < s.near_factor * self.area_tol
        every = s.check_every_near if near else s.check_every
        if self._since_check >= every and not self.done:
            self._since_check = 0
            self._process()
            self._last_area = self.region_area()
            if self._last_area < self.area_tol and self._confirmed() and self._strength_settled():
                self.done = True
                self.last_reason = "credible region small (mid-leg)"
                return Decision(done=True, reason=self.last_reason)
        return None

    def observe_stop(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, n_samples: int
    ) -> Decision:
        self.stops.append((float(x), float(y), float(u)))
        self.pose = (float(x), float(y), self.pose[2])
        # when the samples taken at the stop already came through observe_sample (the
        # harness), the average would count them twice; count it only when they did not (the
        # mission feeds the stop's mean alone): fewer than half of them were observed within
        # bin_cm of the stop since the last decision (the leg's own samples do not count)
        r2 = max(self.settings.bin_cm, 2.0) ** 2
        at_stop = sum(1 for px, py in self.path_pts[self._leg_start :]
                      if (px - x) ** 2 + (py - y) ** 2 <= r2)
        if at_stop < max(1, n_samples // 2):
            n = max(1, int(n_samples))
            # the stop's sigma_u is already a standard error; model error still applies
            self._queue.append((float(x), float(y), float(u), float(sigma_u), bool(saturated)))
            self.samples_used += n - 1
        self._process()
        return self._decide()

    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        """Measure at the start when nothing was observed yet (``first_stop``), else decide."""
        self.pose = pose
        self._process()
        if self.settings.first_stop and self.samples_used == 0:
            return Decision(done=False, maneuver=(), reason="measure at the start")
        return self._decide()

    # -- posterior --------------------------------------------------------------------------
    def _gauss_part(self) -> tuple[np.ndarray, np.ndarray]:
        """(log marginal over l of the uncensored part per node, posterior mean of l)."""
        if self.W <= 0:
            return np.zeros(self.n), np.full(self.n, 0.5 * (self.l_lo + self.l_hi))
        out = np.empty(self.n)
        _gauss_logpost(self.S1, self.S2, self.W, self.l_lo, self.l_hi, out)
        return out, np.clip(self.S1 / self.W, self.l_lo, self.l_hi)

    def _cell_logmass(self) -> np.ndarray:
        """(n_strength, n): log of the uncensored likelihood integrated over each l cell
        (up to a constant), for the censored combination and the strength estimate."""
        if self.W <= 0:
            return np.zeros((self.settings.n_strength, self.n))
        W = self.W
        mu = self.S1 / W
        resid = np.maximum(self.S2 - self.S1 * mu, 0.0)
        z = (self.l_edges[:, None] - mu[None, :]) * math.sqrt(W)
        c = ndtr(z)
        mass = np.diff(c, axis=0)
        # far tails: fall back to the density at the cell centre times its width
        dens = -0.5 * ((self.l_mid[:, None] - mu[None, :]) ** 2) * W
        width = self.l_edges[1] - self.l_edges[0]
        lm = np.where(
            mass > 1e-280,
            np.log(np.maximum(mass, 1e-300)),
            dens + math.log(width * math.sqrt(W / (2 * math.pi))),
        )
        return -0.5 * resid[None, :] + lm

    def log_posterior(self) -> np.ndarray:
        """Unnormalized log posterior over the free nodes (n,), strength integrated out."""
        self._process()
        if self.n_censored == 0:
            return self._gauss_part()[0]
        out = np.empty(self.n)
        _censored_logpost(self.S1, self.S2, self.W, self.l_edges, self.Lc, out)
        return out

    def posterior(self) -> np.ndarray:
        """Normalized posterior over the free nodes (n,)."""
        self._process()
        if self._post is None:
            lp = self.log_posterior()
            p = np.exp(lp - lp.max())
            self._post = p / p.sum()
        return self._post

    def posterior_grid(self) -> np.ndarray:
        """The position posterior on the grid (ny, nx), 0 off the free region, sums to 1."""
        out = np.zeros(self.shape)
        out[self.fi, self.fj] = self.posterior()
        return out

    def region_area(self) -> float:
        """Area (cm^2) of the ``credible`` highest-posterior-density region."""
        p = self.posterior()
        return float(hpd_region(p, self.settings.credible).sum()) * self.h * self.h

    def strength_posterior(self) -> tuple[float, float]:
        """Posterior mean and standard deviation of c."""
        p = self.posterior()
        top = p > p.max() * 1e-6
        lm = self._cell_logmass()[:, top] + self.Lc[:, top]
        lm = lm - lm.max(axis=0, keepdims=True)
        q = np.exp(lm)
        q /= q.sum(axis=0, keepdims=True)
        if self.n_censored == 0 and self.W > 0:
            lmean = self._gauss_part()[1][top]
            lvar = np.full(lmean.shape, 1.0 / self.W)
        else:
            lmean = q.T @ self.l_mid
            lvar = q.T @ (self.l_mid**2) - lmean**2
        cm = np.exp(lmean + 0.5 * lvar)
        c2 = np.exp(2 * lmean + 2 * lvar)
        w = p[top] / p[top].sum()
        mean = float(w @ cm)
        var = float(w @ c2) - mean * mean
        return mean, math.sqrt(max(var, 0.0))

    def point_estimate(self) -> tuple[float, float]:
        """The posterior mean over the nodes within ``estimate_radius`` of the MAP node."""
        p = self.posterior()
        k = int(np.argmax(p))
        d2 = np.sum((self.nodes - self.nodes[k]) ** 2, axis=1)
        near = d2 <= self.settings.estimate_radius**2
        w = p[near] / p[near].sum()
        xy = w @ self.nodes[near]
        return float(xy[0]), float(xy[1])

    def refine(self) -> tuple[float, float, float, float]:
        """Sub-grid refinement of the estimate: (x, y, c, sd of ln c).

        The posterior lives on the nodes; a source between nodes is fitted by its nearest
        node with a biased strength. Around the most probable node, candidate positions on two
        nested 7 x 7 patterns (spacing h/3, then h/12) are scored by the log-likelihood of all
        bins (uncensored: ``-1/2 sum w_i (ln u_i - l - ln G(z_i, x))^2``; censored: ``sum
        log Phi``), maximized over l, with G(., x) from one solve per candidate (reciprocity);
        the best gives position and strength.
        """
        self._process()
        if self._refined is not None:
            return self._refined
        p = self.posterior()
        k = int(np.argmax(p))
        cx, cy = float(self.nodes[k, 0]), float(self.nodes[k, 1])
        if not self._obs or self.W <= 0:
            self._refined = (cx, cy, math.exp(0.5 * (self.l_lo + self.l_hi)), math.nan)
            return self._refined
        obs = np.array(self._obs)
        zs, lu, w = obs[:, :2], obs[:, 2], obs[:, 3]
        cens = np.array(self._cens_obs).reshape(-1, 5)  # x, y, level, tau, side
        best = (-math.inf, cx, cy, 0.0)
        for step in (self.h / 3.0, self.h / 12.0):
            offs = np.arange(-3, 4) * step
            bx, by = best[1], best[2]
            pts = np.array([[bx + dx, by + dy] for dy in offs for dx in offs])
            pts = pts[self._point_free(pts)]
            if not len(pts):
                break
            fields = np.concatenate(
                [
                    self.problem.green.solve_many(pts[a : a + SOLVE_CHUNK])
                    for a in range(0, len(pts), SOLVE_CHUNK)
                ]
            )
            for q, f in zip(pts, fields, strict=True):
                g = bilinear(f, self.h, zs)
                if np.any(g <= 0):
                    continue
                a = lu - np.log(g)
                ell0 = float(w @ a) / self.W
                ells = np.clip(ell0 + np.linspace(-0.5, 0.5, 41), self.l_lo, self.l_hi)
                ll = -0.5 * (float(w @ (a - ell0) ** 2) + self.W * (ells - ell0) ** 2)
                if self._adc_obs:
                    adc_pts = np.array([[o[0], o[1]] for o in self._adc_obs])
                    ga = np.log(np.maximum(bilinear(f, self.h, adc_pts), _TINY))
                    ll = ll + self._adc_loglik(ga, ells)
                if len(cens):
                    gc = np.log(np.maximum(bilinear(f, self.h, cens[:, :2]), _TINY))
                    zc = cens[:, 4][None, :] * (ells[:, None] + gc[None, :] - cens[:, 2][None, :])
                    ll = ll + log_ndtr(zc / cens[:, 3][None, :]).sum(axis=1)
                j = int(np.argmax(ll))
                if ll[j] > best[0]:
                    best = (float(ll[j]), float(q[0]), float(q[1]), float(ells[j]))
        if not math.isfinite(best[0]):
            self._refined = (cx, cy, math.exp(0.5 * (self.l_lo + self.l_hi)), math.nan)
        else:
            self._refined = (best[1], best[2], math.exp(best[3]), 1.0 / math.sqrt(self.W))
        return self._refined

    # -- decisions --------------------------------------------------------------------------
    def _decide(self) -> Decision:
        s = self.settings
        if self.done:
            return Decision(done=True, reason=self.last_reason)
        area = self.region_area()
        self._last_area = area
        confirm: tuple[float, float] | None = None
        if area < self.area_tol:
            confirm = self._confirm_target() if s.confirm_stops else None
            if confirm is None:
                self.done = True
                self.last_reason = f"credible region {area:.1f} cm2 < A_eps"
                return Decision(done=True, reason=self.last_reason)
        if len(self.stops) >= s.max_stops:
            self.done = True
            self.last_reason = f"budget: {len(self.stops)} stops"
            return Decision(done=True, reason=self.last_reason)
        self._leg_start = len(self.path_pts)
        self._since_check = 0
        if confirm is not None:
            ex, ey = self.point_estimate()
            return Decision(done=False, target=confirm, reason=(
                f"credible region {area:.1f} cm2 < A_eps, but no sample within "
                f"{s.confirm_cm:g} cm of the estimate ({ex:.1f}, {ey:.1f}): confirm it"))
        tgt, why = self.next_target()
        if tgt is None:
            self.done = True
            self.last_reason = why
            return Decision(done=True, reason=why)
        return Decision(done=False, target=tgt, reason=why)

    def _measured_near(self, x: float, y: float) -> float:
        """Distance (cm) from (x, y) to the nearest measurement: a sample on a leg or a
        stop (inf before any)."""
        pts = np.array(self.path_pts + [(sx, sy) for sx, sy, _ in self.stops],
                       dtype=float).reshape(-1, 2)
        if not pts.size:
            return math.inf
        return float(np.min(np.hypot(pts[:, 0] - x, pts[:, 1] - y)))

    def _confirmed(self) -> bool:
        """The confirmation rule holds: some sample (on a leg or at a stop) has come within
        ``confirm_cm`` of the point estimate (always with ``confirm_cm`` <= 0)."""
        cc = self.settings.confirm_cm
        return cc <= 0 or self._measured_near(*self.point_estimate()) <= cc

    def _strength_settled(self) -> bool:
        """The mid-leg stop's strength rule holds: the posterior sd of c is at most
        ``strength_rel_sd`` times its mean (always with ``strength_rel_sd`` <= 0).

        Why: on the sensor's flat top a stronger source farther from the path predicts the
        same near-saturated readings, so the strength is then undetermined, and the position
        region, though small, rests on ADC differences of a count or two, the size of the
        station's curve error (docs/discovery.md: the pocket mission that stopped 10.7 cm
        off had sd/mean 0.42, every correct mid-leg stop of the scorecard but one 0.07-0.15)."""
        r = self.settings.strength_rel_sd
        if r <= 0:
            return True
        c, c_sd = self.strength_posterior()
        return c_sd <= r * c

    def _confirm_target(self) -> tuple[float, float] | None:
        """Where to confirm the estimate before stopping: None when the confirmation rule
        holds (:meth:`_confirmed`) or when no usable candidate is nearer to the point
        estimate than the nearest measurement already is (the car cannot get closer), else
        the usable candidate nearest to it (x, y cm; reachable, ``min_target_distance`` from
        the car, not rejected).

        Why: near the source the readings sit on the sensor's flat top, where a stronger
        source farther away predicts the same saturated readings along a leg; the region can
        then be small around a spot no sample came near (docs/discovery.md)."""
        s = self.settings
        if self._confirmed():
            return None
        ex, ey = self.point_estimate()
        near = self._measured_near(ex, ey)
        x, y, _ = self.pose
        ok = np.isfinite(self.travel_times()) & (
            np.hypot(self.cand_xy[:, 0] - x, self.cand_xy[:, 1] - y) >= s.min_target_distance)
        for rx, ry in self.rejected:
            ok &= np.hypot(self.cand_xy[:, 0] - rx, self.cand_xy[:, 1] - ry) >= REJECT_RADIUS_CM
        if not ok.any():
            return None
        d = np.where(ok, np.hypot(self.cand_xy[:, 0] - ex, self.cand_xy[:, 1] - ey), np.inf)
        b = int(np.argmin(d))
        if d[b] < near - 1.0:
            return float(self.cand_xy[b, 0]), float(self.cand_xy[b, 1])
        return None

    def travel_times(self) -> np.ndarray:
        """Proxy travel time (s) from the current pose to each candidate (m,)."""
        s = self.settings
        x, y, th = self.pose
        tdist, _, hop, _ = self._tree()
        cn = self._cand_node
        dist = np.where(cn >= 0, tdist[np.maximum(cn, 0)] + hop, np.inf)
        bearing = np.arctan2(self.cand_xy[:, 1] - y, self.cand_xy[:, 0] - x)
        turn = np.abs((bearing - th + np.pi) % (2 * np.pi) - np.pi)
        return (
            dist + 0.5 * self.problem.turning_radius * turn
        ) / self.problem.speed + s.stop_time_s

    def hypotheses(self) -> tuple[np.ndarray, np.ndarray]:
        """The posterior's representative hypotheses for planning: ``n_hypotheses``
        systematic draws from the posterior over the nodes (duplicates merged), so that a
        broad posterior (a ring after one reading) is represented across its whole extent
        rather than by its heaviest few nodes. Returns (node indices (K,), weights (K,))."""
        p = self.posterior()
        k = min(self.settings.n_hypotheses, self.n)
        c = np.cumsum(p)
        idx = np.searchsorted(c, (np.arange(k) + 0.5) / k * c[-1])
        nodes, count = np.unique(np.minimum(idx, self.n - 1), return_counts=True)
        return nodes, count / count.sum()

    def _tree(self) -> tuple[np.ndarray, np.ndarray, float, int]:
        """The Dijkstra tree from the car's nearest drivable node (cached per pose):
        (dist (N,) cm, predecessors (N,), hop from the car to the root cm, root)."""
        key = (float(self.pose[0]), float(self.pose[1]))
        if self._tree_cache is not None and self._tree_cache[0] == key:
            return self._tree_cache[1]
        g = self.geo
        k = g.nearest_node(self.pose[:2])
        dist, pred = csgraph.dijkstra(g.graph, directed=False, indices=k, return_predecessors=True)
        fi, fj = self._geo_ij
        hop = math.hypot(fj[k] * self.h - self.pose[0], fi[k] * self.h - self.pose[1])
        val = (dist, pred.astype(np.int64), hop, int(k))
        self._tree_cache = (key, val)
        return val

    def _legs_flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`legs` flattened: (distances (m,) cm, ptr (m+1,), nodes (T,), bins (T,))."""
        dist, pred, hop, k = self._tree()
        ptr, nodes, bins = leg_bins(
            pred, dist, hop, self._cand_node.astype(np.int64), k, float(self.settings.bin_cm)
        )
        d = np.where(self._cand_node >= 0, dist[np.maximum(self._cand_node, 0)] + hop, np.inf)
        return d, ptr, nodes, bins

    def legs(self) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
        """The leg from the car to every candidate along the 8-connected geodesic on the
        reachable mask, cut into the posterior's ``bin_cm`` bins: (distances (m,) cm, per
        candidate (nodes (P,), bins (P,))), the nodes (indices into the reachable nodes,
        ``geo.mask`` order, from the car to the candidate) one per bin, and how many bins
        each stands for (its share of the leg's length / ``bin_cm``)."""
        d, ptr, nodes, bins = self._legs_flat()
        return d, [(nodes[ptr[c] : ptr[c + 1]], bins[ptr[c] : ptr[c + 1]])
                   for c in range(ptr.size - 1)]

    def _hypothesis_rows(self, hyp: np.ndarray) -> np.ndarray:
        """G(x_k, .) at the reachable nodes for hypothesis nodes ``hyp`` (free-node indices):
        (K, n_reach) float32, one solve per node not seen before (by reciprocity, the
        reading at any point z of a leg under hypothesis x_k is ``c G(x_k, z)``; cached)."""
        missing = [int(k) for k in hyp if int(k) not in self._hrows]
        fi, fj = self._geo_ij
        for a in range(0, len(missing), SOLVE_CHUNK):
            ks = missing[a : a + SOLVE_CHUNK]
            fields = self.problem.green.solve_many(self.nodes[ks])
            for k, f in zip(ks, fields, strict=True):
                self._hrows[k] = np.asarray(f[fi, fj], dtype=np.float32)
        for k in hyp:
            self._hrows.move_to_end(int(k))
        while len(self._hrows) > max(self.settings.row_cache, 2 * len(hyp)):
            self._hrows.popitem(last=False)
        return np.stack([self._hrows[int(k)] for k in hyp])

    def _predicted(self, used: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The readings the hypotheses predict at the drivable nodes ``used`` (U,): (f (U, K)
        in ADC with an ``adc_model`` (clipped at saturation), else ln u (clipped at the
        censoring levels); the weights (K,); the model variance per node (U,); the noise
        variance of one sample)."""
        s = self.settings
        hyp, w = self.hypotheses()
        if self.W > 0:
            lmean = self._gauss_part()[1][hyp]
            lvar = 1.0 / self.W
        else:
            lmean = np.full(hyp.size, 0.5 * (self.l_lo + self.l_hi))
            lvar = (self.l_hi - self.l_lo) ** 2 / 12.0
        rows = self._hypothesis_rows(hyp)[:, used]  # (K, nodes on the legs)
        lng = np.log(np.maximum(rows, _TINY)).T + lmean[None, :]  # (nodes, K) ln u
        if self._adc is not None:
            x0, dx, tab, slope, sigma, adc_sat, model_rel = self._adc
            f = np.minimum(uniform_interp(lng, x0, dx, tab), adc_sat)
            var_model = (uniform_interp(lng, x0, dx, slope) ** 2 @ w) * (model_rel**2 + lvar)
            noise = sigma * sigma
        else:
            tau_s = float(np.median(self.taus)) if self.taus else s.tau_guess
            hi = self._lc_hi if self._lc_hi is not None else math.inf
            lo = self._lc_lo if self._lc_lo is not None else -math.inf
            f = np.clip(lng, lo, hi)
            var_model = np.full(lng.shape[0], s.model_error**2 + lvar)
            noise = tau_s**2
        return f, w, var_model, float(noise)

    def leg_information(
        self,
        legs: list[tuple[np.ndarray, np.ndarray]] | None = None,
        tt: np.ndarray | None = None,
        keep: int = 0,
    ) -> np.ndarray:
        """Expected information gain (nats) of each candidate's whole leg (m,): the samples
        taken on the way and the stop at its end, jointly.

        The readings of a leg given a hypothesis (a node x, its fitted ln c) are Gaussian:
        one per ``bin_cm`` bin of the leg (the posterior's own bins, each the mean of
        ``bin_cm / (speed / sample_rate_hz)`` samples, plus a model error that does not
        average) and, at the end, the stop's mean of ``stop_samples`` samples; their means
        are ``c G(x, z)`` at the leg's nodes z (exact fields of the hypotheses, by
        reciprocity), in ADC with an ``adc_model`` (clipped at the saturation level, the
        variance from the curve's slope), else in ln u (clipped at the censoring levels).
        The mutual information between the hypothesis mixture and that vector has no closed
        form; :func:`pairwise_information` bounds it from below. Unlike a sum of per-point
        gains it saturates at the hypotheses' entropy: a long leg through ground that
        repeats what is known is worth little more than a short one, so its time counts.

        With travel times ``tt`` (m,) s and ``keep`` > 0, candidates are evaluated in order
        of increasing ``tt`` and the rest skipped (NaN) once even the largest information
        of any leg, the hypotheses' entropy, over their time cannot beat the ``keep``-th
        best rate found (branch and bound: the best ``keep`` are exact). Candidates with a
        non-finite ``tt`` are then skipped too. The bound of all candidates is one compiled
        call (:func:`.kernels.legs_information`)."""
        s = self.settings
        m = self.cand_xy.shape[0]
        if legs is None:
            _, ptr, lnodes, lbins = self._legs_flat()
        else:
            ptr = np.zeros(m + 1, dtype=np.int64)
            ptr[1:] = np.cumsum([nd.size for nd, _ in legs])
            lnodes = np.concatenate([np.zeros(0, np.int64), *[nd for nd, _ in legs]])
            lbins = np.concatenate([np.zeros(0), *[bn for _, bn in legs]])
        ends = self._cand_node
        used = np.unique(np.concatenate([ends[ends >= 0], lnodes]).astype(np.int64))
        pos = np.full(self._geo_ij[0].size, -1, dtype=np.int64)  # reachable node -> row
        pos[used] = np.arange(used.size)
        f, w, var_model, noise = self._predicted(used)
        n_bin = max(1.0, s.bin_cm / (self.problem.speed / s.sample_rate_hz))
        var_move = noise / n_bin + var_model  # one bin while driving, per node
        var_stop = noise / s.stop_samples + var_model
        # every candidate's readings, flattened: its leg's bins then its stop
        valid = ends >= 0
        nleg = np.diff(ptr) if s.leg_samples else np.zeros(m, dtype=np.int64)
        cnt = np.where(valid, nleg + 1, 0)
        cptr = np.zeros(m + 1, dtype=np.int64)
        cptr[1:] = np.cumsum(cnt)
        pts = np.empty(int(cptr[-1]), dtype=np.int64)
        prec = np.empty(int(cptr[-1]))
        if s.leg_samples and lnodes.size:
            src = np.repeat(np.arange(m), np.diff(ptr))  # candidate of each leg bin
            ok = valid[src]
            off = np.arange(lnodes.size) - ptr[src]  # position inside its leg
            dst = cptr[src[ok]] + off[ok]
            ln_ = pos[lnodes[ok]]
            pts[dst] = ln_
            prec[dst] = lbins[ok] / var_move[ln_]
        last = cptr[1:][valid] - 1
        pe = pos[ends[valid]]
        pts[last] = pe
        prec[last] = 1.0 / var_stop[pe]
        if tt is not None and keep > 0:
            good = np.flatnonzero(np.isfinite(tt) & valid)
            order = good[np.argsort(tt[good], kind="stable")]
            ttb = np.where(np.isfinite(tt), tt, np.inf)
        else:
            order = np.flatnonzero(valid)
            keep = 0
            ttb = np.ones(m)
        out = legs_information(
            np.ascontiguousarray(f, dtype=np.float64), cptr, pts, prec,
            np.ascontiguousarray(w, dtype=np.float64), order.astype(np.int64), int(keep),
            ttb.astype(np.float64), float(s.time_exponent),
        )
        if keep == 0:
            out[~valid] = 0.0
        return out

    def reject_target(self, point: tuple[float, float], why: str, repeat: bool = False
                      ) -> Decision:
        """No stall (``api.Strategy.reject_target``): candidates within ``REJECT_RADIUS_CM``
        of ``point`` are dropped for good, and the next-best target is chosen."""
        self.rejected.append((float(point[0]), float(point[1])))
        d = self._decide()
        return dataclasses.replace(d, reason=f"{d.reason} ({why})")

    def next_target(self) -> tuple[tuple[float, float] | None, str]:
        """The candidate whose leg (samples on the way and the stop at its end) has the
        largest expected information gain per second, and why."""
        s = self.settings
        if self.cand_xy.shape[0] == 0:
            return None, "no candidate targets"
        tt = self.travel_times()
        x, y, _ = self.pose
        near = np.hypot(self.cand_xy[:, 0] - x, self.cand_xy[:, 1] - y) < s.min_target_distance
        for rx, ry in self.rejected:   # the no-stall rule (reject_target)
            near |= np.hypot(self.cand_xy[:, 0] - rx, self.cand_xy[:, 1] - ry) < REJECT_RADIUS_CM
        ok = np.isfinite(tt) & ~near
        if not ok.any():
            return None, "no reachable candidate"
        tt_ok = np.where(ok, tt, np.inf)
        rerank = self.problem.travel_time is not None
        # branch and bound: only the best `keep` rates need to be exact
        ig = self.leg_information(tt=tt_ok, keep=s.rerank if rerank else 1)
        rate = np.where(ok & np.isfinite(ig), ig / tt**s.time_exponent, -np.inf)
        if rerank:
            # re-rank the best few by the planner's travel time; targets it cannot reach
            # (inf) drop out, and the next few are tried
            order = np.argsort(rate)[::-1]
            order = order[np.isfinite(rate[order])]
            b = int(order[0])
            travel_time = self.problem.travel_time
            assert travel_time is not None
            k0, full = 0, False
            while k0 < order.size:
                if k0 >= s.rerank and not full:
                    # past the exact best few: evaluate every candidate (the best few stay
                    # the same, so the walk goes on where it was)
                    full = True
                    ig = self.leg_information()
                    rate = np.where(ok, ig / tt**s.time_exponent, -np.inf)
                    order = np.argsort(rate)[::-1]
                    order = order[np.isfinite(rate[order])]
                best = order[k0 : k0 + s.rerank]
                k0 += s.rerank
                t2 = np.asarray(
                    travel_time(self.pose, self.cand_xy[best]), dtype=float
                )
                if not np.isfinite(t2).any():
                    continue
                r2 = np.where(np.isfinite(t2), ig[best] / (t2 + s.stop_time_s) ** s.time_exponent,
                              -np.inf)
                b = int(best[int(np.argmax(r2))])
                break
        else:
            b = int(np.argmax(rate))
        tx, ty = self.cand_xy[b]
        return (float(tx), float(ty)), f"max info gain/s: {ig[b]:.2f} nats in {tt[b]:.1f} s"

    def estimate(self) -> Estimate:
        self._process()
        c, c_sd = self.strength_posterior()
        position = self.point_estimate()
        if self.settings.refine:
            rx, ry, rc, rsd = self.refine()
            position = (rx, ry)
            if math.isfinite(rsd):
                c, c_sd = rc, math.hypot(c_sd, rc * rsd)
        p = self.posterior()
        region = hpd_region(p, self.settings.credible)
        rg = np.zeros(self.shape, dtype=bool)
        rg[self.fi, self.fj] = region
        return Estimate(
            position=position,
            strength=c,
            region_area=float(region.sum()) * self.h * self.h,
            stops=len(self.stops),
            samples_used=self.samples_used,
            field=self.posterior_grid(),
            field_kind="posterior",
            strength_std=c_sd,
            region=rg,
        )
