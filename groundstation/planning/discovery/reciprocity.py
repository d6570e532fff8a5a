"""Algorithm 1 of the paper: reciprocity-based source discovery, as written.

Per stop k at z_k with reading I_k:

* the adjoint solve (3): ``v_k = G(z_k, .)`` (one solve; ``c v_k(S) = u(z_k)`` by reciprocity),
* the imaging function (7): ``p_k(x) = exp(-(c v_k(x) - I_k)^2 / sigma_k^2)`` on the free nodes,
* (8): ``P_M = (1/M) sum_k p_k``,
* ``A = h^2 * #{free nodes with P_M >= epsilon}``; stop when ``0 < A < A_epsilon`` (the paper's
  text; its pseudo-code's ``while 0 <= A < A_eps`` is read as "while not yet below"),
* next ``z_{k+1}``: the reachable node nearest to z_k in ``{c v_k > I_k}`` at least ``d`` from
  every earlier z (ties within ``tie_tol`` broken by the largest P_M, compared in log space
  so that far below the level set, where every p_k underflows, the tie still goes to the
  node nearest the level sets); if that set is empty,
  the nearest reachable node at least ``d`` from every earlier z,
* estimate: ``argmax P_M`` over the free nodes.

No stall (not in the paper; ``docs/discovery.md``): when the mission cannot carry out
``z_{k+1}`` (the planner finds it unreachable, or a stop there would be the third within 2 cm),
:meth:`Reciprocity.reject_target` excludes the nodes within ``REJECT_RADIUS_CM`` of it and
takes the next node by the same rule (step 13 on what is left), so the paper's choice is kept
wherever it can be driven to; with nothing left the mission ends with that reason.

The strength c is the problem's assumed strength (the paper assumes it known).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.ndimage as ndi
from scipy.special import logsumexp

from groundstation.planning.discovery.api import (
    REJECT_RADIUS_CM,
    Decision,
    DiscoveryProblem,
    Estimate,
)
from groundstation.planning.discovery.common import away_from, node_xy, reachable_mask
from groundstation.planning.discovery.settings import ReciprocitySettings

__all__ = ["Reciprocity", "imaging_function", "region_area"]


def imaging_function(v: np.ndarray, intensity: float, sigma: float, free: np.ndarray) -> np.ndarray:
    """p_k of (7): ``exp(-(v - I)^2 / sigma^2)`` on ``free`` (ny, nx), 0 elsewhere.

    ``v`` (ny, nx) is the adjoint solution already multiplied by the assumed strength.
    """
    p = np.exp(-((v - intensity) ** 2) / (sigma * sigma))
    return np.where(free, p, 0.0)


def region_area(
    pm: np.ndarray, epsilon: float, free: np.ndarray, h: float
) -> tuple[float, np.ndarray]:
    """Area (cm^2) of ``{P_M >= epsilon}`` on the free nodes (each node counts h^2), and the
    region as an (ny, nx) bool mask."""
    region = free & (pm >= epsilon)
    return float(region.sum()) * h * h, region


class Reciprocity:
    """Algorithm 1 as a strategy (see :mod:`groundstation.planning.discovery.api`)."""

    name = "reciprocity"

    def __init__(self, problem: DiscoveryProblem, settings: ReciprocitySettings):
        self.problem = problem
        self.settings = settings
        self.free = np.asarray(problem.free, dtype=bool)
        self.h = float(problem.h)
        self.reachable = reachable_mask(problem)
        self.X, self.Y = node_xy(self.free.shape, self.h)
        self.points: list[tuple[float, float]] = []
        self.intensities: list[float] = []
        self.sigmas: list[float] = []
        self.saturated: list[bool] = []
        self.levels: list[np.ndarray] = []  # c * v_k, (ny, nx) each
        self._psum = np.zeros(self.free.shape)
        self._logp: list[np.ndarray] = []  # log p_k, (ny, nx) each
        self.pm = np.zeros(self.free.shape)
        self.area = math.inf
        self.region = np.zeros(self.free.shape, dtype=bool)
        self.pieces = 0  # connected pieces of the region
        self.next_point: tuple[float, float] | None = None
        self.rejected: list[tuple[float, float]] = []  # targets the mission could not use
        self.samples = 0
        self.pose = problem.start

    # -- protocol ---------------------------------------------------------------------------
    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        """z_1 is where the car stands: measure here."""
        self.pose = pose
        return Decision(done=False, maneuver=(), reason="z_1: measure at the start")

    def observe_pose(self, pose: tuple[float, float, float]) -> None:
        self.pose = pose

    def observe_sample(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, t_s: float
    ) -> Decision | None:
        """Algorithm 1 uses only the stops; samples along the path are ignored."""
        return None

    def sigma_for(self, u: float, sigma_u: float) -> float:
        """The sigma of (7) for a stop reading ``u`` with propagated ``sigma_u``."""
        s = self.settings
        if s.sigma is not None:
            return float(s.sigma)
        return max(s.sigma_scale * float(sigma_u), s.sigma_rel_floor * abs(float(u)), 1e-12)

    def observe_stop(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, n_samples: int
    ) -> Decision:
        s = self.settings
        z = (float(x), float(y))
        self.samples += int(n_samples)
        v = self.problem.green.solve_many(np.array([z]))[0] * self.problem.strength
        sig = self.sigma_for(u, sigma_u)
        self.points.append(z)
        self.intensities.append(float(u))
        self.sigmas.append(sig)
        self.saturated.append(bool(saturated))
        self.levels.append(v)
        self._psum += imaging_function(v, float(u), sig, self.free)
        self._logp.append(-((v - float(u)) ** 2) / (sig * sig))
        m = len(self.points)
        self.pm = self._psum / m
        self.area, self.region = region_area(self.pm, s.epsilon, self.free, self.h)
        self.pieces = int(ndi.label(self.region, structure=np.ones((3, 3)))[1])
        if 0.0 < self.area < s.area_tol and (self.pieces == 1 or not s.connected):
            self.next_point = None
            return Decision(done=True, reason=f"area {self.area:.1f} cm2 < A_eps after {m} stops")
        if m >= s.max_measurements:
            self.next_point = None
            return Decision(done=True, reason=f"budget: {m} stops")
        nxt = self.choose_next(v, float(u))
        self.next_point = nxt
        if nxt is None:
            return Decision(done=True, reason="no admissible next observing location")
        return Decision(done=False, target=nxt, reason=f"z_{m + 1}: nearest in {{v_k > I_k}}")

    def reject_target(self, point: tuple[float, float], why: str, repeat: bool = False
                      ) -> Decision:
        """No stall: ``point`` cannot be used (``why``); the next node by step 13's rule
        among those at least ``REJECT_RADIUS_CM`` from every rejected point, or ``done``."""
        self.rejected.append((float(point[0]), float(point[1])))
        m = len(self.points)
        if not self.levels:
            self.next_point = None
            return Decision(done=True, reason=f"{why}; no stop measured yet")
        nxt = self.choose_next(self.levels[-1], self.intensities[-1])
        self.next_point = nxt
        if nxt is None:
            return Decision(done=True, reason=f"{why}; no admissible observing location "
                            f"left ({len(self.rejected)} rejected)")
        return Decision(done=False, target=nxt,
                        reason=f"z_{m + 1}: next-best in {{v_k > I_k}} ({why})")

    def choose_next(self, v: np.ndarray, intensity: float) -> tuple[float, float] | None:
        """Step 13 of Algorithm 1 (see the module docstring). Returns (x, y) cm or None."""
        s = self.settings
        zk = self.points[-1]
        far = away_from(self.X, self.Y, self.points, s.d)
        far &= away_from(self.X, self.Y, self.rejected, REJECT_RADIUS_CM)
        dist = np.hypot(self.X - zk[0], self.Y - zk[1])
        for cand in (self.reachable & far & (v > intensity), self.reachable & far):
            if not cand.any():
                continue
            dmin = float(dist[cand].min())
            ties = cand & (dist <= dmin + s.tie_tol)
            if s.tie_break == "spread":
                spread = np.zeros(self.free.shape)
                for p in self.points:
                    spread += np.hypot(self.X - p[0], self.Y - p[1])
                key = spread
            elif s.tie_break == "heading":
                th = self.pose[2]
                key = -np.abs(
                    (np.arctan2(self.Y - zk[1], self.X - zk[0]) - th + np.pi) % (2 * np.pi) - np.pi
                )
            else:
                key = logsumexp(np.stack(self._logp), axis=0)
            score = np.where(ties, key - 1e-9 * dist, -np.inf)
            i, j = np.unravel_index(int(np.argmax(score)), score.shape)
            return (float(self.X[i, j]), float(self.Y[i, j]))
        return None

    def estimate(self) -> Estimate:
        if not self.points:
            x, y = self.pose[:2]
            return Estimate((float(x), float(y)), self.problem.strength, math.nan, 0, 0)
        pm = np.where(self.free, self.pm, -1.0)
        i, j = np.unravel_index(int(np.argmax(pm)), pm.shape)
        return Estimate(
            position=(float(self.X[i, j]), float(self.Y[i, j])),
            strength=float(self.problem.strength),
            region_area=float(self.area),
            stops=len(self.points),
            samples_used=self.samples,
            field=self.pm.copy(),
            field_kind="P_M",
            region=self.region.copy(),
        )
