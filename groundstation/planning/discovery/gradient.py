"""Algorithm 2 of the paper: gradient ascent with bang-bang steering, as written.

States (each ends with a stop measurement):

* ``explore``: while the reading ``I_{k,1} < I_min``, the next z_{k+1,1} is the reachable node
  nearest to z_k at least ``d`` from every earlier exploration point (ties within 1.5 cm
  broken by the smallest turn from the current heading);
* ``probe``: at a strong enough z_{k,1}, two local samples: "a little in reverse" (straight,
  ``probe`` cm) to z_{k,2}, then "a little forward and to the side" (full lock, ``probe`` cm,
  to the side that stays reachable) to z_{k,3}; the plane through the three readings gives
  the linear gradient approximation;
* ``step``: of the six bang-bang actions (full left, straight, full right; forward and
  reverse; ``step`` cm each), the one whose displacement points nearest to the gradient
  (among those that stay reachable); its end point is z_{k+1,1}.

Stop when a z_{k,1} reading reaches ``I_max`` (or is saturated); the estimate is that point.

The signal-model fit (not in the paper; ``GradientSettings.preset("fit")``,
``docs/discovery.md``): :meth:`Gradient.fit_source` fits the source point to the stops' ADC
readings through the arena's Green's function and the problem's ``adc_model``; with
``gradient_mode = "fit"`` the steps go up the fitted field's gradient, and with ``refine``
the estimate is the fit near the stop where the I_max test fired (the readings saturate
within ~6 cm of the source, so the stop alone lands anywhere in that disk), after at most
``refine_stops`` extra stops where the plausible fits disagree most.

No stall (not in the paper; ``docs/discovery.md``): :meth:`Gradient.reject_target` (the
mission cannot reach the point, or a stop there would be the third within 2 cm) excludes the
points within ``REJECT_RADIUS_CM`` of an unreachable point: an unreachable step takes the
next-best of the six actions, a probe the other probe, an exploration point the next one, and
with nothing left the search ends with that reason. A repeating step or probe is kept and its
reason says ``repeat`` (the ascent circles the maximum it can resolve, as the paper's does).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import log_ndtr

from groundstation.planning.discovery.api import (
    REJECT_RADIUS_CM,
    Decision,
    DiscoveryProblem,
    Estimate,
    Primitive,
)
from groundstation.planning.discovery.common import (
    away_from,
    bilinear,
    integrate_primitive,
    node_xy,
    primitive_free,
    reachable_mask,
)
from groundstation.planning.discovery.settings import GradientSettings

__all__ = ["Gradient", "bang_bang_actions", "plane_gradient"]


def plane_gradient(points: np.ndarray, values: np.ndarray) -> np.ndarray | None:
    """Gradient (2,) of the plane through three points (3, 2) cm with ``values`` (3,) (units
    of u per cm); None when the points are (nearly) collinear."""
    p = np.asarray(points, dtype=float)
    a = p[1:] - p[0]
    b = np.asarray(values, dtype=float)[1:] - float(values[0])
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    if abs(det) < 1e-6 * max(1e-12, float(np.sum(a * a))):
        return None
    return np.asarray(np.linalg.solve(a, b), dtype=float)


def bang_bang_actions(turning_radius: float, step: float) -> tuple[Primitive, ...]:
    """The six actions of the bang-bang principle: curvature -1/rho, 0, +1/rho, forward and
    reverse, each ``step`` cm."""
    k = 1.0 / turning_radius
    return tuple(Primitive(c, s, step) for s in (1, -1) for c in (k, 0.0, -k))


class Gradient:
    """Algorithm 2 as a strategy (see :mod:`groundstation.planning.discovery.api`)."""

    name = "gradient"

    def __init__(self, problem: DiscoveryProblem, settings: GradientSettings):
        self.problem = problem
        self.settings = settings
        self.h = float(problem.h)
        self.free = np.asarray(problem.free, dtype=bool)
        self.reachable = reachable_mask(problem)
        self.X, self.Y = node_xy(self.free.shape, self.h)
        s = settings
        usat = problem.u_saturation
        if s.i_max is not None:
            self.i_max = float(s.i_max)
        elif usat is not None:
            self.i_max = float(usat)
        else:
            self.i_max = s.i_max_fallback * problem.strength
        if s.i_min is not None:
            self.i_min = float(s.i_min)
        else:
            self.i_min = s.i_min_fraction * (usat if usat is not None else self.i_max)
        self.pose = problem.start
        self.state = "start"
        self.explore_points: list[tuple[float, float]] = []
        self.stops: list[tuple[float, float, float, str]] = []  # x, y, u, state
        self.gradients: list[tuple[float, float, float, float]] = []  # x, y, gx, gy
        self._probe: list[tuple[float, float, float]] = []
        self._pending: Primitive | None = None
        self.final: tuple[float, float] | None = None
        #: points the mission could not reach, each with the radius it excludes (cm)
        self.rejected: list[tuple[float, float, float]] = []
        self.samples = 0
        #: per stop: saturated, samples averaged (the fit's censoring and noise)
        self._stop_sat: list[bool] = []
        self._stop_n: list[int] = []
        #: Green's function rows G(z_k, .) (ny, nx) of the stops the fit uses, by stop index
        self._rows: dict[int, np.ndarray] = {}
        #: the step length the fit chose (cm), else None: ``step_length``
        self._fit_step: float | None = None
        #: the source points the fit gave (x, y cm), for the record
        self.fits: list[tuple[float, float]] = []
        #: ``refine``: the stop where the I_max test fired (x, y cm), extra stops left
        self._refine_center: tuple[float, float] | None = None
        self._refine_left = 0
        #: the last fit's candidate nodes (C, 2) cm and their log-likelihood (C,)
        self._last_fit: tuple[np.ndarray, np.ndarray] | None = None

    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        self.pose = pose
        self.state = "measure1"
        return Decision(done=False, maneuver=(), reason="z_1,1: measure at the start")

    def observe_pose(self, pose: tuple[float, float, float]) -> None:
        self.pose = pose
        self._pending = None

    def observe_sample(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, t_s: float
    ) -> Decision | None:
        """Algorithm 2 uses only the stops; samples along the path are ignored."""
        return None

    def _update_pose(self, x: float, y: float) -> None:
        """Dead-reckon the heading of a maneuver the mission did not report a pose for."""
        if self._pending is not None:
            th = integrate_primitive(self.pose, self._pending)[2]
            self.pose = (x, y, th)
            self._pending = None
        else:
            px, py, th = self.pose
            if math.hypot(x - px, y - py) > 1.0 and self.state == "explore":
                th = math.atan2(y - py, x - px)
            self.pose = (x, y, th)

    def observe_stop(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, n_samples: int
    ) -> Decision:
        s = self.settings
        x, y, u = float(x), float(y), float(u)
        self.samples += int(n_samples)
        self._update_pose(x, y)
        self.stops.append((x, y, u, self.state))
        self._stop_sat.append(bool(saturated))
        self._stop_n.append(max(1, int(n_samples)))
        if self.state == "refine":
            return self._refine(f"refine stop: I = {u:.4g}")
        if len(self.stops) >= s.max_stops:
            self.final = (x, y)
            return Decision(done=True, reason=f"budget: {len(self.stops)} stops")
        strong = u >= self.i_max or (
            saturated
            and self.problem.u_saturation is not None
            and self.i_max >= self.problem.u_saturation
        )
        if strong and (self.state in ("measure1", "explore", "step") or s.stop_at_any_stop):
            self.final = (x, y)
            reason = f"I = {u:.4g} >= I_max"
            if s.refine and self.problem.adc_model is not None:
                self._refine_center = (x, y)
                self._refine_left = s.refine_stops
                return self._refine(reason)
            return Decision(done=True, reason=reason)
        if self.state in ("measure1", "explore", "step"):
            if u < self.i_min:
                self.explore_points.append((x, y))
                return self._explore()
            self._probe = [(x, y, u)]
            return self._probe_reverse()
        if self.state == "probe2":
            self._probe.append((x, y, u))
            return self._probe_side()
        if self.state == "probe3":
            self._probe.append((x, y, u))
            pts = np.array([p[:2] for p in self._probe])
            vals = np.array([p[2] for p in self._probe])
            g = plane_gradient(pts, vals)
            x1, y1 = self._probe[0][:2]
            if g is None or not np.all(np.isfinite(g)) or float(np.hypot(*g)) == 0.0:
                g = np.array([math.cos(self.pose[2]), math.sin(self.pose[2])])
            why = "bang-bang step up the gradient"
            self._fit_step = None
            if s.gradient_mode == "fit":
                fg = self._fit_gradient()
                if fg is not None:
                    g, self._fit_step = fg
                    why = "bang-bang step up the fitted field's gradient"
            self.gradients.append((x1, y1, float(g[0]), float(g[1])))
            return self._step(g, why)
        raise RuntimeError(f"observe_stop in state {self.state!r}")

    def _probe_reverse(self) -> Decision:
        """z_{k,2}: "a little in reverse" (straight, else at full lock)."""
        s = self.settings
        k = 1.0 / self.problem.turning_radius
        first = self._first_free([Primitive(c, -1, s.probe) for c in (0.0, k, -k)])
        if first is None:  # no room to back up: explore instead
            self.explore_points.append(self._probe[0][:2])
            return self._explore()
        self.state = "probe2"
        self._pending = first
        return Decision(done=False, maneuver=(first,), reason="z_k,2: a little in reverse")

    def _probe_side(self) -> Decision:
        """z_{k,3}: "a little forward and to the side" (full lock, ``probe_side`` cm)."""
        s = self.settings
        k = 1.0 / self.problem.turning_radius
        side_len = s.probe if s.probe_side is None else s.probe_side
        side = self._first_free([Primitive(c, d, side_len) for d in (1, -1) for c in (k, -k)])
        if side is None:  # boxed in: explore instead
            self.explore_points.append(self._probe[0][:2])
            return self._explore()
        self.state = "probe3"
        self._pending = side
        return Decision(done=False, maneuver=(side,), reason="z_k,3: forward and to the side")

    def _step(self, g: np.ndarray, reason: str) -> Decision:
        """z_{k+1,1}: the bang-bang action up the gradient ``g`` (2,) (units of u per cm)."""
        x, y, _ = self.pose
        step = self._best_action(g)
        if step is None:
            self.final = (x, y)
            return Decision(done=True, reason="no bang-bang action stays reachable")
        self.state = "step"
        self._pending = step
        return Decision(done=False, maneuver=(step,), reason=reason)

    def step_length(self, g: np.ndarray) -> float:
        """The step's arc length, cm: ``step``, or with ``step_mode = "scaled"`` the distance
        to a free-space point source of the assumed strength c with that gradient,
        ``c / (2 pi |g|)``, times ``step_gain``, within [``step_min``, ``step_max``]."""
        s = self.settings
        if self._fit_step is not None:
            return self._fit_step
        if s.step_mode == "fixed":
            return float(s.step)
        gn = float(np.hypot(g[0], g[1]))
        if not gn > 0:
            return float(s.step)
        r = self.problem.strength / (2.0 * math.pi * gn)
        return float(min(max(s.step_gain * r, s.step_min), s.step_max))

    def _refine(self, reason: str) -> Decision:
        """``refine``: the estimate is the best fit within ``refine_radius`` of the stop where
        the I_max test fired. While ``refine_stops`` extra stops are left and the source
        points that fit nearly as well (log-likelihood within ``PLAUSIBLE_LL`` of the best)
        spread more than ``refine_spread`` cm (rms, weighted by their likelihood) around
        it, measure where their predicted readings differ most (see ``_refine_target``; the
        HJ planner drives there) and fit again."""
        s = self.settings
        x, y = self.stops[-1][:2]
        p = self.fit_source(center=self._refine_center, radius=s.refine_radius)
        if p is None:
            self.final = (x, y)
            return Decision(done=True, reason=reason)
        self.final = p
        reason += f"; the best fit of {len(self._rows)} stops: ({p[0]:.1f}, {p[1]:.1f})"
        if self._refine_left <= 0 or len(self.stops) >= s.max_stops:
            return Decision(done=True, reason=reason)
        assert self._last_fit is not None
        pts, ll = self._last_fit
        keep = ll >= float(ll.max()) - self.PLAUSIBLE_LL
        wts = np.exp(ll[keep] - float(ll.max()))
        wts /= wts.sum()
        src = pts[keep]
        spread = math.sqrt(float(np.sum(wts * ((src[:, 0] - p[0]) ** 2
                                                + (src[:, 1] - p[1]) ** 2))))
        if spread <= s.refine_spread:
            return Decision(done=True, reason=f"{reason} (spread {spread:.1f} cm)")
        t = self._refine_target(p, src, wts)
        if t is None:
            return Decision(done=True, reason=reason)
        self._refine_left -= 1
        self.state = "refine"
        return Decision(done=False, target=t,
                        reason=f"{reason}, spread {spread:.1f} cm; measure where the fits "
                               f"differ most")

    #: log-likelihood below the best within which a source point counts as plausible
    PLAUSIBLE_LL = 4.6

    def _refine_target(self, p: tuple[float, float], src: np.ndarray,
                       wts: np.ndarray) -> tuple[float, float] | None:
        """The refine stop: of the reachable points on rings of 6-18 cm around the fit ``p``
        (and ``p`` itself), away from the earlier stops, the one where the readings the
        plausible source points ``src`` (n, 2) cm with weights ``wts`` (n,) predict vary the
        most (their weighted ADC variance); None when no point is left."""
        am = self.problem.adc_model
        assert am is not None
        ang = np.linspace(0.0, 2 * math.pi, 17)[:-1]
        ring = [np.array([p])] + [
            np.stack([p[0] + r * np.cos(ang), p[1] + r * np.sin(ang)], axis=1)
            for r in (6.0, 10.0, 14.0, 18.0)]
        cand = np.concatenate(ring)
        i = np.rint(cand[:, 1] / self.h).astype(int)
        j = np.rint(cand[:, 0] / self.h).astype(int)
        ok = (i >= 0) & (i < self.free.shape[0]) & (j >= 0) & (j < self.free.shape[1])
        cand, i, j = cand[ok], i[ok], j[ok]
        ok = self.reachable[i, j]
        ok &= np.array([self._allowed(cx, cy) for cx, cy in cand], dtype=bool)
        for sx, sy, *_ in self.stops:
            ok &= np.hypot(cand[:, 0] - sx, cand[:, 1] - sy) > 2.0
        cand = cand[ok]
        if not len(cand):
            return None
        rows = np.asarray(self.problem.green.solve_many(cand), dtype=float)  # (m, ny, nx)
        pred = np.asarray(am.adc_mean(np.maximum(
            self.problem.strength * bilinear(rows, self.h, src), 1e-12)), dtype=float)  # (m, n)
        mean = pred @ wts
        var = ((pred - mean[:, None]) ** 2) @ wts
        k = int(np.argmax(var))
        return (float(cand[k, 0]), float(cand[k, 1]))

    def _fit_stops(self) -> list[int]:
        """Indices of the stops the fit uses: readings of at least I_min, or saturated."""
        return [k for k, st in enumerate(self.stops)
                if st[2] >= self.i_min or self._stop_sat[k]]

    def fit_source(self, center: tuple[float, float] | None = None,
                   radius: float | None = None) -> tuple[float, float] | None:
        """The source point (x, y) cm whose field ``c G(., s)`` best fits the stops'
        readings (not in the paper; ``docs/discovery.md``, "Algorithm 2"), or None without
        the problem's ``adc_model`` or enough readings.

        The readings of at least I_min (and the saturated ones) are compared in ADC through
        the problem's :class:`AdcModel`: a stop's mean ADC is ``adc_mean(c G(z_k, s))`` plus
        Gaussian noise of sd ``sqrt(sigma_adc^2 / n + (e * d ADC / d ln u)^2)`` (e =
        ``fit_model_error``); a saturated stop says only ``ADC >= adc_saturation`` (a
        censored term, ``log Phi``). By reciprocity G(z_k, s) = G(s, z_k), so one adjoint
        solve per stop gives its prediction for every s. The log-likelihood is maximized over
        the free nodes (within ``radius`` of ``center`` when given), then on a 0.25 cm
        lattice within one node of the best (bilinear in the rows)."""
        am = self.problem.adc_model
        if am is None:
            return None
        idx = self._fit_stops()
        if not idx:
            return None
        new = [k for k in idx if k not in self._rows]
        if new:
            rows = self.problem.green.solve_many(np.array([self.stops[k][:2] for k in new]))
            for k, r in zip(new, rows, strict=True):
                self._rows[k] = np.asarray(r, dtype=float)
        rows = np.stack([self._rows[k] for k in idx])          # (m, ny, nx)
        cand = self.free.copy()
        if center is not None and radius is not None:
            cand &= np.hypot(self.X - center[0], self.Y - center[1]) <= radius
        if not cand.any():
            return None
        pts = np.stack([self.X[cand], self.Y[cand]], axis=1)  # (C, 2)
        ll = self._fit_loglik(idx, rows[:, cand])
        self._last_fit = (pts, ll)
        best = pts[int(np.argmax(ll))]
        d = np.arange(-self.h, self.h + 1e-9, 0.25)
        gx, gy = np.meshgrid(best[0] + d, best[1] + d)
        fine = np.stack([gx.ravel(), gy.ravel()], axis=1)
        if center is not None and radius is not None:
            fine = fine[np.hypot(fine[:, 0] - center[0], fine[:, 1] - center[1]) <= radius]
        if len(fine):
            llf = self._fit_loglik(idx, bilinear(rows, self.h, fine))
            if float(llf.max()) > float(ll.max()):
                best = fine[int(np.argmax(llf))]
        p = (float(best[0]), float(best[1]))
        self.fits.append(p)
        return p

    def _fit_loglik(self, idx: list[int], g: np.ndarray) -> np.ndarray:
        """Log-likelihood (C,) of the stops ``idx`` (m) for the candidate sources whose
        Green's function values at the stops are ``g`` (m, C)."""
        am = self.problem.adc_model
        assert am is not None
        c = float(self.problem.strength)
        usat = self.problem.u_saturation if self.problem.u_saturation is not None else self.i_max
        sign = 1.0 if float(am.adc_mean(np.array([usat]))[0]) >= float(
            am.adc_mean(np.array([1e-3 * usat]))[0]) else -1.0
        pred = sign * np.asarray(am.adc_mean(np.maximum(c * g, 1e-12)), dtype=float)
        ll = np.zeros(g.shape[1])
        e = self.settings.fit_model_error
        for row, k in enumerate(idx):
            u, n = self.stops[k][2], self._stop_n[k]
            sd0 = float(am.sigma_adc) / math.sqrt(n)
            if self._stop_sat[k]:
                ll += log_ndtr((pred[row] - sign * float(am.adc_saturation)) / sd0)
                continue
            lo, obs, hi = (sign * np.asarray(am.adc_mean(np.array([u * 0.99, u, u / 0.99])),
                                             dtype=float))
            slope = (hi - lo) / (2 * math.log(1 / 0.99))
            sd = math.sqrt(sd0 * sd0 + (e * slope) ** 2)
            ll -= 0.5 * ((pred[row] - obs) / sd) ** 2
        return ll

    def _fit_gradient(self) -> tuple[np.ndarray, float] | None:
        """``gradient_mode = "fit"``: the gradient (2,) at the pose of the field of the
        best-fitting source point s (one more adjoint solve: G(s, .)) and the step length,
        the distance to s within [``step_min``, ``step_max``] cm; None before
        ``fit_min_stops`` readings or without an ``adc_model``."""
        s = self.settings
        if len(self._fit_stops()) < s.fit_min_stops:
            return None
        p = self.fit_source()
        if p is None:
            return None
        x, y, _ = self.pose
        dist = math.hypot(p[0] - x, p[1] - y)
        field = np.asarray(self.problem.green.solve_many(np.array([p]))[0], dtype=float)
        e = 0.5 * self.h
        q = np.array([[x + e, y], [x - e, y], [x, y + e], [x, y - e]])
        v = bilinear(field, self.h, q)
        g = np.array([v[0] - v[1], v[2] - v[3]]) / (2 * e)
        if not np.all(np.isfinite(g)) or float(np.hypot(*g)) == 0.0:
            if dist == 0.0:
                return None
            g = np.array([p[0] - x, p[1] - y])
        return g, float(min(max(dist, s.step_min), s.step_max))

    def reject_target(self, point: tuple[float, float], why: str, repeat: bool = False
                      ) -> Decision:
        """No stall (see the module docstring). A repeating step or probe is kept and says so
        (``repeat: ...``): near the source the paper's ascent circles the maximum it can
        resolve, and every way of cutting that short measured worse (harness, paper-like,
        seeds 0-19: the strongest stop as the estimate 20 % within 5 cm, the next-best action
        30 %, keeping the paper's move 52 % over seeds 0-39; docs/discovery.md). An
        unreachable step takes the next-best action, a probe the other probe, anything else
        the next exploration point."""
        if repeat and self._pending is not None:
            return Decision(done=False, maneuver=(self._pending,),
                            reason=f"repeat: {why}; the paper's ascent circles its maximum")
        self.rejected.append((float(point[0]), float(point[1]), REJECT_RADIUS_CM))
        self._pending = None
        if self.state == "refine":  # the estimate stands (the fit)
            return Decision(done=True, reason=f"{why}; the estimate is the fit")
        d: Decision | None = None
        state = self.state
        if state == "step" and self.gradients:
            d = self._step(np.array(self.gradients[-1][2:]), f"next-best bang-bang step ({why})")
        elif state == "probe2" and self._probe:
            self._probe = self._probe[:1]
            d = self._probe_reverse()
        elif state == "probe3" and len(self._probe) >= 2:
            self._probe = self._probe[:2]
            d = self._probe_side()
        if d is not None and d.maneuver is not None and self.state == state:
            return d
        x, y, _ = self.pose
        if not self.explore_points or math.hypot(x - self.explore_points[-1][0],
                                                 y - self.explore_points[-1][1]) > 1e-6:
            self.explore_points.append((x, y))
        d = self._explore()
        if d.done:
            return Decision(done=True, reason=f"{why}; {d.reason}")
        return Decision(done=False, target=d.target, reason=f"{d.reason} ({why})")

    def _allowed(self, x: float, y: float) -> bool:
        """Is (x, y) cm outside the radius of every rejected point?"""
        return all((x - px) ** 2 + (y - py) ** 2 >= r * r for px, py, r in self.rejected)

    def _first_free(self, prims: list[Primitive]) -> Primitive | None:
        """The first of ``prims`` whose arc from the current pose stays reachable."""
        for p in prims:
            ex, ey, _ = integrate_primitive(self.pose, p)
            if self._allowed(ex, ey) and primitive_free(self.reachable, self.h, self.pose, p):
                return p
        return None

    def _best_action(self, g: np.ndarray) -> Primitive | None:
        """The bang-bang action whose displacement is nearest in direction to ``g``."""
        gdir = math.atan2(float(g[1]), float(g[0]))
        best: tuple[float, Primitive] | None = None
        for prim in bang_bang_actions(self.problem.turning_radius, self.step_length(g)):
            if not primitive_free(self.reachable, self.h, self.pose, prim):
                continue
            ex, ey, _ = integrate_primitive(self.pose, prim)
            if not self._allowed(ex, ey):
                continue
            ang = math.atan2(ey - self.pose[1], ex - self.pose[0])
            dev = abs((ang - gdir + math.pi) % (2 * math.pi) - math.pi)
            if best is None or dev < best[0]:
                best = (dev, prim)
        return None if best is None else best[1]

    def _explore(self) -> Decision:
        s = self.settings
        self.state = "explore"
        x, y, th = self.pose
        far = away_from(self.X, self.Y, self.explore_points, s.d)
        for px, py, r in self.rejected:
            far &= away_from(self.X, self.Y, [(px, py)], r)
        cand = self.reachable & far
        if not cand.any():
            self.final = (x, y)
            return Decision(done=True, reason="nothing left to explore")
        dist = np.hypot(self.X - x, self.Y - y)
        dmin = float(dist[cand].min())
        ties = cand & (dist <= dmin + 1.5)
        turn = np.abs((np.arctan2(self.Y - y, self.X - x) - th + np.pi) % (2 * np.pi) - np.pi)
        score = np.where(ties, -turn, -np.inf)
        i, j = np.unravel_index(int(np.argmax(score)), score.shape)
        return Decision(
            done=False,
            target=(float(self.X[i, j]), float(self.Y[i, j])),
            reason="explore: weak signal",
        )

    def estimate(self) -> Estimate:
        pos = (
            self.final
            if self.final is not None
            else ((self.stops[-1][0], self.stops[-1][1]) if self.stops else self.pose[:2])
        )
        n_stops = len(self.stops)
        return Estimate(
            position=(float(pos[0]), float(pos[1])),
            strength=float(self.problem.strength),
            region_area=math.nan,
            stops=n_stops,
            samples_used=self.samples,
        )
