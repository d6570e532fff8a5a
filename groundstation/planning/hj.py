"""The Hamilton-Jacobi value function (13)-(14) of a forward-only car with turning radius rho.

``phi(x, y, theta)`` is the least travel length (unit speed, so also time) from the pose
``(x, y, theta)`` to a target point, driving forward with curvature at most ``1/rho`` and
staying in the free region (obstacles are state constraints). It solves

    -1 = cos(theta) phi_x + sin(theta) phi_y - |phi_theta| / rho,      phi = 0 at the target,

on a uniform grid: nodes ``(k, i, j)`` at ``theta = k * dtheta``, ``y = i * h``, ``x = j * h``
(arrays of shape ``(ntheta, ny, nx)``, theta periodic, lengths in cm, theta in radians).

Two discretizations share one Gauss-Seidel kernel (every scheme writes each node's update as
``phi = min over controls a in {right, straight, left} of tau_a + sum_n w_an phi(foot_an)``
with nonnegative weights summing to 1, so both are monotone and converge from above):

``"semi-lagrangian"`` (default): exact motion. Straight: travel until the next grid line
    (``tau = h / max(|cos|, |sin|)``), linear interpolation on that line. Turning: follow the
    exact arc of length ``rho * dtheta``, which lands on the neighbouring theta plane, and
    interpolate bilinearly there (accuracy: docs/numerics.md).
``"upwind"``: the paper's monotone upwind finite differences of (13) (one-sided differences
    in x, y and theta downstream of the motion). First order with strong numerical diffusion
    in theta when rho is large; kept for comparison (see docs/numerics.md, "Measurements behind the choices").

Sweeps: every pass visits every theta plane (alternately ascending and descending, so that
right and left turns propagate all around the circle in one pass); each plane is swept line
by line across its dominant direction of motion, in the direction of motion (so straight
motion is resolved in one sweep; the nodes of a line do not depend on each other). Passes
repeat until no value changes by more than ``tol`` (0.01 cm; 19 passes on the paper-like
arena). Once few nodes still change, the passes are banded: only the dependents of nodes
that changed are updated (``band_frac``, ``band_eps``; 10.7 instead of 19 updates a node).
On one thread the full passes of the semi-Lagrangian scheme run vectorized
(``sweep_kernel="vector"``, :func:`_gs_vector`): the planes swept column by column are stored
transposed for the solve, so every line is contiguous and its nodes' candidates are one SIMD
loop (the same floats, passes and updates as the scalar kernel, ``sweep_kernel="scalar"``).
``threads = 2`` splits the theta circle into two arcs (:func:`_gauss_seidel_split`): each
thread sweeps its own arc, in the opposite direction to the other's, in its own copy of the
values, and the planes at the arcs' ends (with the band's marks on them) are exchanged once
per pass at a barrier: the same values from run to run, within 0.011 cm of one thread's, in
17 passes instead of 19. ``thread_mode="wavefront"`` instead keeps the serial order exactly
(the same values bit for bit; :func:`_gs_wavefront`), synchronizing on every plane. Both are
off by default: on the loaded 2-core machine neither was faster (docs/numerics.md).

Target (14): a small disk of radius ``r_t >= 2h`` (never a single node). Its nodes whose
heading points into the target's half plane (``cos(theta - bearing) >= 0``) are fixed at
``phi = |x - x_t|`` (the remaining straight distance), the others are solved for like any
node, so ``phi`` approximates the travel to the *point* rather than to the disk's rim.
Nodes within ``3 r_t`` whose shortest path to the point is a short turn and then straight
are fixed at that exact length too (``exact_radius``): this removes most of the error of
interpolating the cone-shaped value near the target (median 0.42 -> 0.22 cm).

Obstacles (state constraints): non-free nodes hold +inf in the kernel. A candidate move
counts when the node nearest to its foot is viable and interpolates over its viable terms
(renormalized); nodes from which no move qualifies are removed first by a worklist pass
(``_viability``: heading into a wall too closely) and hold +inf too. This rule is lenient by
about h/2 (the foot's cell may overlap the obstacle), so callers inflate the obstacles by an
extra h/2; along walls it lets characteristics slide by up to h/2 a step (finite values
without a path, docs/numerics.md). ``foot_rule="level-set"`` also judges the foot's own
position: a level-set viability function (``_level_viability``: the least over the controls
of the greatest signed distance to the free region's boundary along the future path,
``LV_PASSES`` passes) dooms the nodes where it is >= 0 and a move counts only where its
interpolation at the foot is < 0. Unreached nodes (and all non-free nodes) hold the large finite value
``settings.big`` in the result.

Reeds-Shepp (``reverse=True``): the car may also drive backwards, each change of direction
costing ``switch_cost`` cm. The state gains the gear, (2 ntheta) planes: forward, then
reverse, where a reverse plane of heading theta moves like a forward plane of heading
theta + pi; every node also has the candidate ``switch_cost + phi`` of its twin in the other
gear (the Hamiltonian minimizes over the sign of the speed). ``ValueFunction.gears`` holds
both, ``phi`` their minimum.

Pure: numpy and numba; the kernel is compiled with ``cache=True`` (first call in a fresh
environment compiles, see :func:`warm_up`).
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.ndimage as ndi
from numba import njit

from groundstation.planning._atomics import cpu_relax, cpu_yield, load_acquire, store_release

__all__ = [
    "SCHEMES",
    "HJSettings",
    "ValueFunction",
    "solve_value_function",
    "warm_up",
]

SCHEMES = ("semi-lagrangian", "upwind")
FOOT_RULES = ("nearest", "level-set")
SWEEP_KERNELS = ("vector", "scalar")
THREAD_MODES = ("split", "wavefront")


@dataclass(frozen=True)
class HJSettings:
    """Settings of one value-function solve.

    Attributes:
        rho: minimum turning radius, cm.
        dtheta_deg: heading spacing, degrees (360 / dtheta_deg must be an integer).
        scheme: ``"semi-lagrangian"`` (default) or ``"upwind"``.
        target_radius: radius of the target disk, cm; ``None`` = 2 h.
        tol: stop when no value changes by more than this in a pass, cm.
        max_passes: bound on the number of passes.
        big: value of unreached and non-free nodes, cm.
        exact_radius: nodes up to this distance from the target whose shortest path to it
            is a short turn and then straight are fixed at that exact length, cm (see
            ``_exact_nodes``); ``None`` = 3 r_t; <= r_t: none.
        exact_angle: the longest such turn, radians.
        band_eps: a change that marks the node's dependents for the banded passes, cm;
            ``None`` = tol / 2 (see :func:`_gauss_seidel`).
        band_frac: the passes are banded once a pass changes fewer than this fraction of the
            nodes it updates by more than ``band_eps`` (0: never).
        reverse: the Reeds-Shepp car: it may also drive backwards (see the module docstring).
        switch_cost: with ``reverse``, the cost of each change of direction (a stop and a
            gear change), cm of travel.
        foot_rule: the state constraint of the semi-Lagrangian scheme: ``"nearest"``
            (default: a move counts when the node nearest to its foot is viable) or
            ``"level-set"`` (also the level-set viability function < 0 at the foot's own
            position; fewer finite values without a path, slower first solve on a mask and
            some real paths closed, see docs/numerics.md).
        threads: sweep on this many threads (see ``thread_mode``; 1: the serial kernels).
        sweep_kernel: one thread, semi-Lagrangian: ``"vector"`` (default: the full passes
            vectorized over the nodes of a line, :func:`_gs_vector`) or ``"scalar"`` (the
            former kernel); the same values bit for bit.
        thread_mode: with ``threads > 1``: ``"split"`` (default: each thread sweeps its own
            arc of the theta circle, the boundary planes exchanged once per pass; values
            within a few times ``tol`` of one thread's, the same from run to run; see
            :func:`_gauss_seidel_split`) or ``"wavefront"`` (the serial order over the
            planes: one thread's values bit for bit, a wait per plane; see
            :func:`_gs_wavefront`).
    """

    rho: float = 15.0
    dtheta_deg: float = 5.0
    scheme: str = "semi-lagrangian"
    target_radius: float | None = None
    tol: float = 1e-2
    max_passes: int = 1000
    big: float = 1e6
    exact_radius: float | None = None
    exact_angle: float = 0.35
    reverse: bool = False
    switch_cost: float = 10.0
    band_eps: float | None = None
    band_frac: float = 0.3
    foot_rule: str = "nearest"
    threads: int = 1
    sweep_kernel: str = "vector"
    thread_mode: str = "split"

    def __post_init__(self) -> None:
        if not (self.rho > 0 and math.isfinite(self.rho)):
            raise ValueError("rho must be finite and > 0")
        if not self.dtheta_deg > 0:
            raise ValueError("dtheta must be > 0")
        n = 360.0 / self.dtheta_deg
        if abs(n - round(n)) > 1e-6 or round(n) < 8:
            raise ValueError("360 / dtheta must be an integer >= 8")
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, not {self.scheme!r}")
        if self.target_radius is not None and not self.target_radius > 0:
            raise ValueError("target_radius must be > 0")
        if not (0.0 <= self.band_frac <= 1.0):
            raise ValueError("band_frac must be in [0, 1]")
        if self.band_eps is not None and not self.band_eps >= 0:
            raise ValueError("band_eps must be >= 0")
        if self.reverse and round(n) % 2:
            raise ValueError("reverse needs an even number of headings (360 / dtheta)")
        if not (self.switch_cost >= 0 and math.isfinite(self.switch_cost)):
            raise ValueError("switch_cost must be finite and >= 0")
        if self.foot_rule not in FOOT_RULES:
            raise ValueError(f"foot_rule must be one of {FOOT_RULES}, not {self.foot_rule!r}")
        if self.foot_rule == "level-set" and self.scheme != "semi-lagrangian":
            raise ValueError("foot_rule 'level-set' needs the semi-Lagrangian scheme")
        if not (isinstance(self.threads, int) and self.threads >= 1):
            raise ValueError("threads must be an integer >= 1")
        if self.sweep_kernel not in SWEEP_KERNELS:
            raise ValueError(f"sweep_kernel must be one of {SWEEP_KERNELS}, "
                             f"not {self.sweep_kernel!r}")
        if self.thread_mode not in THREAD_MODES:
            raise ValueError(f"thread_mode must be one of {THREAD_MODES}, "
                             f"not {self.thread_mode!r}")

    @property
    def ntheta(self) -> int:
        return round(360.0 / self.dtheta_deg)


@dataclass(frozen=True)
class ValueFunction:
    """A solved value function.

    Attributes:
        phi: (ntheta, ny, nx) float64, cm; ``big`` where unreached or not free.
        h: grid spacing, cm.
        dtheta: heading spacing, radians.
        target: target point (x, y), cm.
        target_radius: radius of the target disk, cm.
        free: (ny, nx) bool, the free mask the solve used.
        settings: the HJSettings.
        passes: number of Gauss-Seidel passes made.
        converged: whether the last pass changed no value by more than ``tol``.
        solve_s: wall time of the kernels, s (viability + sweeps; not JIT compilation).
        stats: timings and counts of the solve's stages.
        gears: with ``settings.reverse``: (2, ntheta, ny, nx) float64, the value in forward
            gear (index 0) and in reverse gear (1), cm; ``phi`` is their minimum (a standing
            car picks its gear freely). None for the forward-only car.
    """

    phi: np.ndarray
    h: float
    dtheta: float
    target: tuple[float, float]
    target_radius: float
    free: np.ndarray
    settings: HJSettings
    passes: int
    converged: bool
    solve_s: float = field(default=0.0, compare=False)
    stats: dict[str, float] = field(default_factory=dict, compare=False)
    gears: np.ndarray | None = field(default=None, compare=False)

    @property
    def ntheta(self) -> int:
        return int(self.phi.shape[0])

    @property
    def big(self) -> float:
        return self.settings.big

    @property
    def arrival_radius(self) -> float:
        """The distance from the target within which a pose counts as arrived for this value
        function, cm: the target disk ``target_radius`` widened by one cell ``h``, as the
        interpolation of a foot between a disk node and its neighbour reaches it (a turn that
        passes 2.6 cm from the target has a finite value with r_t = 2 cm at h = 1;
        docs/numerics.md). At the mission's h = 2 cm it is 6 cm, the mission's
        ``reach_tolerance``. ``PathSettings(tol=None)`` uses it."""
        return self.target_radius + self.h

    def reached(self) -> np.ndarray:
        """(ntheta, ny, nx) bool: nodes from which the target is reachable."""
        return self.phi < 0.5 * self.settings.big

    def value_at(self, poses: np.ndarray) -> np.ndarray:
        """phi at poses (m, 3) = (x cm, y cm, theta rad) by trilinear interpolation: (m,).

        Returns ``big`` where any of the 8 surrounding nodes is unreached."""
        return _trilinear_many(self.phi, self.h, self.dtheta, np.asarray(poses, float).reshape(-1, 3),
                               self.settings.big)


# -- stencils ----------------------------------------------------------------------------

#: Each control a in (right, straight, left) of plane k: up to NT terms (plane, di, dj, w).
NT = 4
#: Gauss-Seidel passes of the level-set viability (:func:`_level_viability`): a finite
#: horizon, as the infinite one erodes the viable set by interpolation diffusion
#: (docs/numerics.md); the doomed set changes by < 1 % after 30.
LV_PASSES = 30
#: Rows per block when a plane is swept column by column (cache blocking).
BLOCK = 16


@functools.lru_cache(maxsize=16)
def _stencils(ntheta: int, h: float, rho: float, scheme: str):
    """Per plane and control: cost tau (ntheta, 3), term planes (ntheta, 3, NT), term offsets
    di, dj (ntheta, 3, NT) in nodes, weights (ntheta, 3, NT) summing to 1. Cached: callers
    must not modify the arrays."""
    dth = 2 * np.pi / ntheta
    tau = np.zeros((ntheta, 3))
    tk = np.zeros((ntheta, 3, NT), dtype=np.int64)
    tdi = np.zeros((ntheta, 3, NT), dtype=np.int64)
    tdj = np.zeros((ntheta, 3, NT), dtype=np.int64)
    tw = np.zeros((ntheta, 3, NT))
    for k in range(ntheta):
        th = k * dth
        c, s = math.cos(th), math.sin(th)
        if abs(c) < 1e-12:
            c = 0.0
        if abs(s) < 1e-12:
            s = 0.0
        tk[k, :, :] = k
        if scheme == "semi-lagrangian":
            # straight: to the next grid line, linear interpolation along it
            if abs(c) >= abs(s):
                t = h / abs(c)
                dj = int(np.sign(c))
                fy = t * s / h
                i0 = math.floor(fy)
                if i0 == 1:  # fy == 1 exactly
                    i0 = 0
                ty = fy - i0
                tau[k, 1] = t
                tdi[k, 1, 0], tdj[k, 1, 0], tw[k, 1, 0] = i0, dj, 1 - ty
                tdi[k, 1, 1], tdj[k, 1, 1], tw[k, 1, 1] = i0 + 1, dj, ty
            else:
                t = h / abs(s)
                di = int(np.sign(s))
                fx = t * c / h
                j0 = math.floor(fx)
                if j0 == 1:
                    j0 = 0
                tx = fx - j0
                tau[k, 1] = t
                tdi[k, 1, 0], tdj[k, 1, 0], tw[k, 1, 0] = di, j0, 1 - tx
                tdi[k, 1, 1], tdj[k, 1, 1], tw[k, 1, 1] = di, j0 + 1, tx
            # turns: exact arc of angle dth onto plane k +- 1, bilinear there
            for a, sgn in ((0, -1), (2, 1)):
                th2 = th + sgn * dth
                dx = sgn * rho * (math.sin(th2) - math.sin(th))
                dy = -sgn * rho * (math.cos(th2) - math.cos(th))
                fx, fy = dx / h, dy / h
                j0, i0 = math.floor(fx), math.floor(fy)
                tx, ty = fx - j0, fy - i0
                tau[k, a] = rho * dth
                tk[k, a, :] = (k + sgn) % ntheta
                corners = ((0, 0, (1 - tx) * (1 - ty)), (0, 1, tx * (1 - ty)),
                           (1, 0, (1 - tx) * ty), (1, 1, tx * ty))
                for n, (ddi, ddj, w) in enumerate(corners):
                    tdi[k, a, n], tdj[k, a, n], tw[k, a, n] = i0 + ddi, j0 + ddj, w
        else:
            # upwind: f = (c, s, a/rho); phi = (1 + sum |f_d| phi_nb / D_d) / sum |f_d| / D_d
            for a, sgn in ((0, -1), (1, 0), (2, 1)):
                coef = []
                if c != 0.0:
                    coef.append((k, 0, int(np.sign(c)), abs(c) / h))
                if s != 0.0:
                    coef.append((k, int(np.sign(s)), 0, abs(s) / h))
                if sgn != 0:
                    coef.append(((k + sgn) % ntheta, 0, 0, 1.0 / (rho * dth)))
                tot = sum(q[3] for q in coef)
                tau[k, a] = 1.0 / tot
                for n, (kk, ddi, ddj, q) in enumerate(coef):
                    tk[k, a, n], tdi[k, a, n], tdj[k, a, n], tw[k, a, n] = kk, ddi, ddj, q / tot
    tw[np.abs(tw) < 1e-14] = 0.0
    # Merge duplicate terms, drop zero weights, then pad to NT terms by splitting the largest
    # weight, so that every weight is > 0 (0 * inf would be nan in the kernel).
    for k in range(ntheta):
        for a in range(3):
            merged: dict[tuple[int, int, int], float] = {}
            for n in range(NT):
                if tw[k, a, n] > 0:
                    key = (int(tk[k, a, n]), int(tdi[k, a, n]), int(tdj[k, a, n]))
                    merged[key] = merged.get(key, 0.0) + float(tw[k, a, n])
            keys = sorted(merged, key=lambda q: -merged[q])
            ws = [merged[q] for q in keys]
            nearest = keys[0]
            while len(keys) < NT:
                m = max(range(len(ws)), key=lambda q: ws[q])
                ws[m] /= 2
                keys.append(keys[m])
                ws.append(ws[m])
            tot = sum(ws)
            # term 0 is the node nearest to the foot (largest weight): the state constraint
            order = sorted(range(NT), key=lambda q: keys[q] != nearest)
            for n, q in enumerate(order):
                tk[k, a, n], tdi[k, a, n], tdj[k, a, n] = keys[q]
                tw[k, a, n] = ws[q] / tot
    return tau, tk, tdi, tdj, tw


@njit(cache=True)
def _candidate_slow(f, idx, t, o0, o1, o2, o3, w0, w1, w2, w3, allowed):
    """One candidate near obstacles: +inf unless ``allowed`` (the foot itself is viable, see
    :func:`_foot_flags`), else the interpolation renormalized over the viable (finite)
    terms; +inf if none is."""
    if not allowed:
        return np.inf
    num = 0.0
    den = 0.0
    a = f[idx + o0]
    if a < np.inf:
        num = w0 * a
        den = w0
    a = f[idx + o1]
    if a < np.inf:
        num += w1 * a
        den += w1
    a = f[idx + o2]
    if a < np.inf:
        num += w2 * a
        den += w2
    a = f[idx + o3]
    if a < np.inf:
        num += w3 * a
        den += w3
    if den == 0.0:
        return np.inf
    return t + num / den


@njit(cache=True)
def _viability(f, fixed, off, tk, strict, deps, xoff):
    """In place on ``f`` (nplanes, nyp, nxp), finite = viable, +inf = not.

    A node stays viable while some control's foot has a viable nearest node (term 0;
    ``strict``) or while any stencil term is viable (not ``strict``), or (``xoff[k] != 0``,
    reversing) while its twin in the other gear at flat offset ``xoff[k]`` is viable;
    ``fixed`` (target) nodes stay viable. ``deps[k]`` lists the planes whose stencils may
    use plane k. Worklist algorithm: each node counts its viable term slots; a node whose
    count drops to 0 dies and decrements the nodes that use it. O(nodes * terms). Returns
    the number of nodes removed."""
    ntheta, nyp, nxp = f.shape
    v = f.reshape(ntheta * nyp * nxp)
    fx = fixed.reshape(ntheta * nyp * nxp)
    plane = nyp * nxp
    n = v.size
    mterms = 1 if strict else 4
    count = np.zeros(n, dtype=np.int32)
    stack = np.empty(n, dtype=np.int64)
    top = 0
    for k in range(ntheta):
        xo = xoff[k]
        for idx in range(k * plane, (k + 1) * plane):
            if v[idx] == np.inf or fx[idx]:
                continue
            c = 0
            for a in range(3):
                for m in range(mterms):
                    if v[idx + off[k, a, m]] < np.inf:
                        c += 1
            if xo != 0 and v[idx + xo] < np.inf:
                c += 1
            count[idx] = c
            if c == 0:
                stack[top] = idx
                top += 1
    for q in range(top):  # mark only after all counts are taken (no double decrement)
        v[stack[q]] = np.inf
    removed = top
    while top > 0:
        top -= 1
        x = stack[top]
        kx = x // plane
        for dq in range(deps.shape[1]):
            k = deps[kx, dq]
            for a in range(3):
                for m in range(mterms):
                    if tk[k, a, m] != kx:
                        continue
                    dep = x - off[k, a, m]
                    if dep < 0 or dep >= n or dep // plane != k:
                        continue
                    if v[dep] == np.inf or fx[dep]:
                        continue
                    count[dep] -= 1
                    if count[dep] == 0:
                        v[dep] = np.inf
                        stack[top] = dep
                        top += 1
                        removed += 1
        xo = xoff[kx]
        if xo != 0:
            dep = x + xo       # the twin uses x (the switch is symmetric)
            if v[dep] < np.inf and not fx[dep]:
                count[dep] -= 1
                if count[dep] == 0:
                    v[dep] = np.inf
                    stack[top] = dep
                    top += 1
                    removed += 1
    return removed


@njit(cache=True)
def _level_viability(w, fixed, off, tw, cs, sn, xoff, tol, max_passes):
    """In place on ``w`` (nplanes, nyp, nxp), cm: the level-set viability function, the
    least over the controls of the greatest ``g`` along the future path (Bokanowski, Forcadel
    and Zidani's formulation of state constraints), by Gauss-Seidel passes of

        w = max(g, min_a sum_n tw[a, n] w(foot_an)),   and the twin's w when reversing,

    from ``w = g`` on entry (g < 0 in the free region: minus the distance to its boundary;
    > 0 outside). A node is viable when ``w < 0``: some path from it keeps ``g < 0``
    forever or reaches a ``fixed`` (target) node, which keeps its ``g``. ``w`` is
    continuous, so its interpolation at a foot judges the foot's own position (no node
    rule, no renormalization). Nodes with ``g >= 0`` keep ``g``. ``cs``, ``sn`` (nplanes,)
    the direction of motion (sweep order). Passes alternate the plane order until no value
    rises by more than ``tol``; returns the number of passes."""
    nplanes, nyp, nxp = w.shape
    v = w.reshape(nplanes * nyp * nxp)
    fx = fixed.reshape(nplanes * nyp * nxp)
    plane = nyp * nxp
    todo = np.zeros(v.size, dtype=np.bool_)
    for idx in range(v.size):
        todo[idx] = v[idx] < 0.0 and not fx[idx]
    p = 0
    for p in range(max_passes):
        change = 0.0
        for kk in range(nplanes):
            k = kk if p % 2 == 0 else nplanes - 1 - kk
            xo = xoff[k]
            i_first, i_step = (nyp - 1, -1) if sn[k] > 0 else (0, 1)
            j_first, j_step = (nxp - 1, -1) if cs[k] > 0 else (0, 1)
            for ii in range(nyp):
                row = k * plane + (i_first + i_step * ii) * nxp
                for jj in range(nxp):
                    idx = row + j_first + j_step * jj
                    if not todo[idx]:
                        continue
                    best = np.inf
                    for a in range(3):
                        q = 0.0
                        for m in range(4):
                            q += tw[k, a, m] * v[idx + off[k, a, m]]
                        if q < best:
                            best = q
                    if xo != 0 and v[idx + xo] < best:
                        best = v[idx + xo]
                    old = v[idx]
                    if best > old:
                        v[idx] = best
                        if best - old > change:
                            change = best - old
        if change <= tol:
            break
    return p + 1


@njit(cache=True)
def _foot_flags(w, phi, active, off, tw, level):
    """In place: for the nodes of class 2 (``active``), the bits 4, 8, 16 are set when the
    right, straight, left move may be taken: the node nearest to its foot is viable (finite
    in ``phi``, (nplanes, nyp, nxp)) and (``level``) the level-set function ``w`` (same
    shape), interpolated at the foot's own position, is < 0. Nodes of class 1 need none
    (all their terms are viable, so are their feet)."""
    nplanes, nyp, nxp = phi.shape
    v = w.reshape(w.size)
    f = phi.reshape(nplanes * nyp * nxp)
    act = active.reshape(nplanes * nyp * nxp)
    plane = nyp * nxp
    for k in range(nplanes):
        for idx in range(k * plane, (k + 1) * plane):
            if act[idx] != 2:
                continue
            c = 2
            for a in range(3):
                if f[idx + off[k, a, 0]] == np.inf:
                    continue
                if level:
                    q = 0.0
                    for m in range(4):
                        q += tw[k, a, m] * v[idx + off[k, a, m]]
                    if q >= 0.0:
                        continue
                c |= 4 << a
            act[idx] = c


@njit(cache=True)
def _classify(f, active, off):
    """In place: ``active`` 1 -> 2 where some stencil term of the node is not viable (the
    slow, renormalizing update is needed there)."""
    ntheta, nyp, nxp = f.shape
    v = f.reshape(ntheta * nyp * nxp)
    act = active.reshape(ntheta * nyp * nxp)
    plane = nyp * nxp
    for k in range(ntheta):
        for idx in range(k * plane, (k + 1) * plane):
            if act[idx] != 1:
                continue
            for a in range(3):
                for m in range(4):
                    if v[idx + off[k, a, m]] == np.inf:
                        act[idx] = 2


@njit(cache=True, inline="always")
def _plane_terms(k, tau, off, tw, sw, soff):
    """Plane k's stencil as tuples for :func:`_update`: (costs (3,), term offsets (12,),
    term weights (12,), merged straight weights (2,), second straight offset)."""
    return ((tau[k, 0], tau[k, 1], tau[k, 2]),
            (off[k, 0, 0], off[k, 0, 1], off[k, 0, 2], off[k, 0, 3],
             off[k, 1, 0], off[k, 1, 1], off[k, 1, 2], off[k, 1, 3],
             off[k, 2, 0], off[k, 2, 1], off[k, 2, 2], off[k, 2, 3]),
            (tw[k, 0, 0], tw[k, 0, 1], tw[k, 0, 2], tw[k, 0, 3],
             tw[k, 1, 0], tw[k, 1, 1], tw[k, 1, 2], tw[k, 1, 3],
             tw[k, 2, 0], tw[k, 2, 1], tw[k, 2, 2], tw[k, 2, 3]),
            (sw[k, 0], sw[k, 1]), soff[k])


@njit(cache=True)
def _plane_order(k, cs, sn, nyp, nxp, pad):
    """The sweep order of plane k (see :func:`_gauss_seidel`): (n_outer, n_inner, o_mult,
    s_inner, o_first, o_step, inner0, bsize, rows_down). Lines ``o_first + o_step * oo``
    (times ``o_mult``) for oo in range(n_outer), their nodes ``inner0 + q * s_inner``, q in
    blocks of ``bsize``; ``rows_down``: the plane's rows (y) are visited from the top down.
    The straight foot lies on the next grid line across the dominant direction of motion; the
    turning feet lie in other planes. Lines across that direction are therefore independent:
    sweep them in the direction of motion (outer loop) and update each line's nodes without
    a dependency chain (inner loop; also downstream, for the upwind scheme's same-plane
    terms). Lines across x (columns) are strided in memory: they are processed in blocks of
    BLOCK rows so that the working set of the three planes stays in cache."""
    ny_in = nyp - 2 * pad
    nx_in = nxp - 2 * pad
    if abs(cs[k]) >= abs(sn[k]):
        n_outer, n_inner = nx_in, ny_in
        o_mult, s_inner = 1, nxp
        o_down, i_down = cs[k] > 0, sn[k] > 0
        o_lo, o_hi, i_lo, i_hi = pad, nxp - 1 - pad, pad, nyp - 1 - pad
        rows_down = i_down
    else:
        n_outer, n_inner = ny_in, nx_in
        o_mult, s_inner = nxp, 1
        o_down, i_down = sn[k] > 0, cs[k] > 0
        o_lo, o_hi, i_lo, i_hi = pad, nyp - 1 - pad, pad, nxp - 1 - pad
        rows_down = o_down
    if o_down:
        o_first, o_step = o_hi, -1
    else:
        o_first, o_step = o_lo, 1
    if i_down:
        inner0, s_inner = i_hi * s_inner, -s_inner
    else:
        inner0 = i_lo * s_inner
    bsize = BLOCK if o_mult == 1 else n_inner
    return n_outer, n_inner, o_mult, s_inner, o_first, o_step, inner0, bsize, rows_down


@njit(cache=True)
def _lines(f, act, mark, base, o_first, o_step, o_mult, inner0, s_inner, oa, ob, b0, b1,
           banded, track, tt, oo, ww, uu, q11, strict, xcost, xo, ro, band_eps, rowmark, nxp):
    """Lines oa .. ob - 1 of a plane's sweep (:func:`_plane_order`; line ``l`` starts at the
    flat index ``base + (o_first + o_step * l) * o_mult + inner0``), nodes q in [b0, b1)
    of each (at ``q * s_inner``), each by the node rule: the one update of every sweep.
    ``rowmark`` (nplanes * nyp,) uint8, or a dummy (1,) array: the grid rows (flat index //
    nxp) holding a marked node (set with the marks; a banded pass skips the rows without,
    i.e. the row planes' lines and the column planes' blocks of rows without a mark: the
    same updates). Returns (max change, number changed by more than ``band_eps``, number
    updated)."""
    t0, t1, t2 = tt
    o00, o01, o02, o03, o10, o11, o12, o13, o20, o21, o22, o23 = oo
    w00, w01, w02, w03, w10, w11, w12, w13, w20, w21, w22, w23 = ww
    u10, u11 = uu
    rev = xcost < np.inf
    nr = ro.shape[0]
    change = 0.0
    nchanged = 0
    nupd = 0
    rows = rowmark.size > 1
    if banded and rows and o_mult == 1:
        # a block of rows of a column plane: skipped unless one of its rows has a mark
        r0 = (base + inner0 + b0 * s_inner) // nxp
        r1 = (base + inner0 + (b1 - 1) * s_inner) // nxp
        hit = False
        for r in range(min(r0, r1), max(r0, r1) + 1):
            if rowmark[r] != 0:
                hit = True
                rowmark[r] = 0
        if not hit:
            return change, nchanged, nupd
    for ln in range(oa, ob):
        line = base + (o_first + o_step * ln) * o_mult + inner0
        if banded and rows and o_mult != 1:
            if rowmark[line // nxp] == 0:
                continue
            rowmark[line // nxp] = 0
        for q in range(b0, b1):
            idx = line + q * s_inner
            c = act[idx]
            if c == 0:
                continue
            if banded:
                if mark[idx] == 0:
                    continue
                mark[idx] = 0
            nupd += 1
            old = f[idx]
            if c == 1:
                v0 = (t0 + w00 * f[idx + o00] + w01 * f[idx + o01]
                      + w02 * f[idx + o02] + w03 * f[idx + o03])
                v1 = t1 + u10 * f[idx + o10] + u11 * f[idx + q11]
                v2 = (t2 + w20 * f[idx + o20] + w21 * f[idx + o21]
                      + w22 * f[idx + o22] + w23 * f[idx + o23])
            else:
                v0 = _candidate_slow(f, idx, t0, o00, o01, o02, o03, w00, w01, w02, w03, c & 4)
                v1 = _candidate_slow(f, idx, t1, o10, o11, o12, o13, w10, w11, w12, w13, c & 8)
                v2 = _candidate_slow(f, idx, t2, o20, o21, o22, o23, w20, w21, w22, w23, c & 16)
            best = min(v0, v1, v2)
            if rev:
                best = min(best, xcost + f[idx + xo])
            if best < old:
                f[idx] = best
                d = old - best
                if d > change:
                    change = d
                if d > band_eps:
                    nchanged += 1
                    if track:
                        for r in range(nr):
                            if ro[r] != 0:
                                mark[idx + ro[r]] = 1
                                if rows:
                                    rowmark[(idx + ro[r]) // nxp] = 1
    return change, nchanged, nupd


@njit(cache=True)
def _gauss_seidel(phi, active, tau, off, tw, sw, soff, cs, sn, pad, strict, tol, max_passes,
                  xoff, xcost, roff, band_eps, band_frac):
    """In-place Gauss-Seidel passes over the padded ``phi`` (ntheta, ny + 2 pad, nx + 2 pad).

    ``phi`` holds +inf at non-free and non-viable nodes, the finite ``big`` at nodes not yet
    reached. ``active`` is 0 for nodes not updated (inf, target), 1 where every stencil term
    is viable (fast update), 2 near obstacles (:func:`_candidate_slow`). ``off`` (ntheta, 3,
    NT) are flat index offsets (plane and node) of the stencil terms relative to the node
    updated, ``tw`` their weights (all > 0, summing to 1). The straight move has at most two
    distinct terms: ``sw`` (ntheta, 2) their merged weights, the first at ``off[k, 1, 0]``,
    the second at ``soff`` (ntheta,), used by the fast update. Reversing (``xcost`` finite):
    one more candidate, ``xcost + phi`` of the node's twin in the other gear at flat offset
    ``xoff[k]`` (the change of direction). Planes in order (ascending in even passes,
    descending in odd ones), each in the order of :func:`_plane_order`; the node rule is
    :func:`_update`.

    The band: once a pass changes fewer than ``band_frac`` of the updated nodes by more than
    ``band_eps``, the next pass marks the dependents of every node it changes by more than
    ``band_eps`` (the nodes whose stencil uses it, at flat offsets ``roff[k]`` from a node of
    plane k; 0 = none) and the passes after it update only marked nodes (a node marked
    ahead of the sweep is updated in the same pass). Returns (passes, max change in the last
    pass, node updates)."""
    return _gs_resume(phi, active, tau, off, tw, sw, soff, cs, sn, pad, strict, tol, max_passes,
                      xoff, xcost, roff, band_eps, band_frac, 0, False, False,
                      np.zeros(1, dtype=np.uint8), np.zeros(1, dtype=np.uint8), 0)


@njit(cache=True)
def _lines_plane(k, f, act, mark, rowmark, tau, off, tw, sw, soff, cs, sn, nyp, nxp, pad,
                 strict, xcost, xoff, roff, band_eps, banded, track):
    """One sweep of plane k in the order of :func:`_plane_order` by :func:`_lines` (flat
    ``f``, ``act`` in the usual layout; the other arguments as in :func:`_gs_resume`).
    Returns (max change, number changed by more than ``band_eps``, number updated)."""
    tt, to, ww, uu, q11 = _plane_terms(k, tau, off, tw, sw, soff)
    (n_outer, n_inner, o_mult, s_inner, o_first, o_step, inner0, bsize,
     _) = _plane_order(k, cs, sn, nyp, nxp, pad)
    base = k * nyp * nxp
    change = 0.0
    nchanged = 0
    nupd = 0
    for b0 in range(0, n_inner, bsize):
        b1 = min(b0 + bsize, n_inner)
        ch, nc, nu = _lines(f, act, mark, base, o_first, o_step, o_mult, inner0, s_inner, 0,
                            n_outer, b0, b1, banded, track, tt, to, ww, uu, q11, strict, xcost,
                            xoff[k], roff[k], band_eps, rowmark, nxp)
        if ch > change:
            change = ch
        nchanged += nc
        nupd += nu
    return change, nchanged, nupd


@njit(cache=True)
def _gs_resume(phi, active, tau, off, tw, sw, soff, cs, sn, pad, strict, tol, max_passes,
               xoff, xcost, roff, band_eps, band_frac, p0, track0, banded0, mark0, rowmark0,
               updates0):
    """:func:`_gauss_seidel` from pass ``p0`` on, the passes before it having made
    ``updates0`` node updates and decided ``track0`` (this pass marks dependents) and
    ``banded0`` (it updates marked nodes only; ``mark0`` (nodes,) uint8 the marks, or a
    dummy (1,) array while there are none; ``rowmark0`` the rows with marks, see
    :func:`_lines`): so that :func:`_gs_vector`'s full passes hand
    over to the banded ones. Returns what :func:`_gauss_seidel` returns."""
    ntheta, nyp, nxp = phi.shape
    f = phi.reshape(ntheta * nyp * nxp)
    act = active.reshape(ntheta * nyp * nxp)
    change = 0.0
    p = p0
    mark = mark0
    rowmark = rowmark0
    track = track0      # this pass marks dependents
    banded = banded0    # this pass updates marked nodes only
    updates = updates0
    for p in range(p0, max_passes):
        change = 0.0
        nchanged = 0
        nupd = 0
        if track and mark.size == 1:
            mark = np.zeros(f.size, dtype=np.uint8)
            rowmark = np.zeros(ntheta * nyp, dtype=np.uint8)
        for kk in range(ntheta):
            k = kk if p % 2 == 0 else ntheta - 1 - kk
            ch, nc, nu = _lines_plane(k, f, act, mark, rowmark, tau, off, tw, sw, soff, cs, sn,
                                      nyp, nxp, pad, strict, xcost, xoff, roff, band_eps,
                                      banded, track)
            if ch > change:
                change = ch
            nchanged += nc
            nupd += nu
        updates += nupd
        if change <= tol:
            return p + 1, change, updates
        banded = track
        if not track and nchanged < band_frac * nupd:
            track = True
    return p + 1, change, updates


@njit(cache=True)
def _vec_lines(f, act, buf, tb, ts, base, stride, o_first, o_step, n_outer, lo, n, tt, oo, ww, uu,
               q11, xcost, xo, band_eps, cross, k, tposed, tk, tdi, tdj, nyp, nxp, track, mark,
               ro, span, rowmark):
    """Lines ``o_first + o_step * l`` (l < n_outer) of plane k in the mixed layout
    (:func:`_gs_vector`; line o's run starts at flat ``base + o * stride + lo``, ``n`` nodes
    contiguous), each by the node rule of :func:`_lines` (full pass). The fast update's
    candidates of a run are computed first for all its nodes into ``buf`` by a loop that
    only reads (other lines and planes: unsigned indices, so LLVM vectorizes it; the same
    operations in the same order as :func:`_lines`, so the same floats); then the class-2
    nodes by :func:`_candidate_slow` and the writes. ``cross``: the turn feet lie on a
    plane of the other layout (strided there), their flat indices from ``tk``, ``tdi``,
    ``tdj`` (into ``tb``, ``ts`` (8,) int64: first index and stride). ``track``: mark the
    dependents of a node changed by more than ``band_eps`` in ``mark`` (nodes,), which is in
    the usual layout (flat offsets ``ro``, see :func:`_gauss_seidel`). ``span`` (lines, 2)
    int64: the first and one past the last node of line o's run that is updated (class >
    0; the rest are skipped). Returns (max change, number changed by more than
    ``band_eps``, number updated)."""
    plane = nyp * nxp
    t0, t1, t2 = tt
    o00, o01, o02, o03, o10, o11, o12, o13, o20, o21, o22, o23 = oo
    w00, w01, w02, w03, w10, w11, w12, w13, w20, w21, w22, w23 = ww
    u10, u11 = uu
    change = 0.0
    nchanged = 0
    nupd = 0
    for ln in range(n_outer):
        o = o_first + o_step * ln
        q0, q1 = span[o, 0], span[o, 1]
        if q1 <= q0:
            continue
        start = base + o * stride + lo + q0
        n = q1 - q0
        if cross:
            # the turn terms of this run: flat index tb[r] + q * ts[r] (stride 1 on a plane of
            # this layout, a line's stride on the other one)
            i, j = (lo + q0, o) if tposed[k] else (o, lo + q0)
            for a in range(2):
                for m in range(4):
                    r = 4 * a + m
                    kt = tk[k, 2 * a, m]
                    ii = i + tdi[k, 2 * a, m]
                    jj = j + tdj[k, 2 * a, m]
                    if tposed[kt]:
                        tb[r] = kt * plane + jj * nyp + ii
                        ts[r] = 1 if tposed[k] else nyp
                    else:
                        tb[r] = kt * plane + ii * nxp + jj
                        ts[r] = nxp if tposed[k] else 1
            for q in range(n):
                idx = start + q
                v0 = (t0 + w00 * f[tb[0] + q * ts[0]] + w01 * f[tb[1] + q * ts[1]]
                      + w02 * f[tb[2] + q * ts[2]] + w03 * f[tb[3] + q * ts[3]])
                v1 = t1 + u10 * f[idx + o10] + u11 * f[idx + q11]
                v2 = (t2 + w20 * f[tb[4] + q * ts[4]] + w21 * f[tb[5] + q * ts[5]]
                      + w22 * f[tb[6] + q * ts[6]] + w23 * f[tb[7] + q * ts[7]])
                buf[q] = min(min(v0, v1, v2), xcost + f[idx + xo])
        else:
            a0 = np.uint64(start + o00)
            a1 = np.uint64(start + o01)
            a2 = np.uint64(start + o02)
            a3 = np.uint64(start + o03)
            s0 = np.uint64(start + o10)
            s1 = np.uint64(start + q11)
            c0 = np.uint64(start + o20)
            c1 = np.uint64(start + o21)
            c2 = np.uint64(start + o22)
            c3 = np.uint64(start + o23)
            x0 = np.uint64(start + xo)
            for q in range(n):
                u = np.uint64(q)
                v0 = t0 + w00 * f[a0 + u] + w01 * f[a1 + u] + w02 * f[a2 + u] + w03 * f[a3 + u]
                v1 = t1 + u10 * f[s0 + u] + u11 * f[s1 + u]
                v2 = t2 + w20 * f[c0 + u] + w21 * f[c1 + u] + w22 * f[c2 + u] + w23 * f[c3 + u]
                buf[u] = min(min(v0, v1, v2), xcost + f[x0 + u])
        for q in range(n):
            idx = start + q
            c = act[idx]
            if c == 0:
                continue
            nupd += 1
            best = buf[q]
            if c != 1:
                if cross:
                    v0 = _candidate_slow(f, 0, t0, tb[0] + q * ts[0], tb[1] + q * ts[1],
                                         tb[2] + q * ts[2], tb[3] + q * ts[3],
                                         w00, w01, w02, w03, c & 4)
                    v2 = _candidate_slow(f, 0, t2, tb[4] + q * ts[4], tb[5] + q * ts[5],
                                         tb[6] + q * ts[6], tb[7] + q * ts[7],
                                         w20, w21, w22, w23, c & 16)
                else:
                    v0 = _candidate_slow(f, idx, t0, o00, o01, o02, o03, w00, w01, w02, w03,
                                         c & 4)
                    v2 = _candidate_slow(f, idx, t2, o20, o21, o22, o23, w20, w21, w22, w23,
                                         c & 16)
                v1 = _candidate_slow(f, idx, t1, o10, o11, o12, o13, w10, w11, w12, w13, c & 8)
                best = min(min(v0, v1, v2), xcost + f[idx + xo])
            old = f[idx]
            if best < old:
                f[idx] = best
                d = old - best
                if d > change:
                    change = d
                if d > band_eps:
                    nchanged += 1
                    if track:
                        if tposed[k]:
                            nidx = k * plane + (lo + q0 + q) * nxp + o
                        else:
                            nidx = k * plane + o * nxp + lo + q0 + q
                        for r in range(ro.shape[0]):
                            if ro[r] != 0:
                                mark[nidx + ro[r]] = 1
                                rowmark[(nidx + ro[r]) // nxp] = 1
    return change, nchanged, nupd


@njit(cache=True)
def _spans(act, tposed, nyp, nxp, pad):
    """(nplanes, max(nyp, nxp), 2) int64: per plane and line of the mixed layout
    (:func:`_gs_vector`), the first and one past the last node of its run (inner coordinates
    from ``pad``) that is updated (class > 0)."""
    nplanes = tposed.shape[0]
    plane = nyp * nxp
    span = np.zeros((nplanes, max(nyp, nxp), 2), dtype=np.int64)
    for k in range(nplanes):
        stride = nyp if tposed[k] else nxp
        for o in range(plane // stride):
            first = stride
            last = -1
            for q in range(stride - 2 * pad):
                if act[k * plane + o * stride + pad + q] != 0:
                    if first == stride:
                        first = q
                    last = q
            span[k, o, 0] = first
            span[k, o, 1] = last + 1
    return span


@njit(cache=True)
def _vec_plane(k, f, act, buf, tb, ts, nyp, nxp, tau, offm, tw, sw, soffm, cs, sn, pad, xoffm,
               xcost, band_eps, tposed, cross, tk, tdi, tdj, roff, mark, rowmark, span, track):
    """One full sweep of plane k in the mixed layout by :func:`_vec_lines` (the arguments as
    in :func:`_gs_vector`; ``buf`` (max(nyp, nxp),), ``tb``, ``ts`` (8,) int64 scratch;
    ``span`` from :func:`_spans`). Whole lines: the scalar kernel's blocks of rows
    (column-swept planes) give the same values, as a node's straight foot lies in its block
    or in one swept before. Returns (max change, number changed by more than ``band_eps``,
    number updated)."""
    tt, to, ww, uu, q11 = _plane_terms(k, tau, offm, tw, sw, soffm)
    n_outer, n_inner, _, _, o_first, o_step, _, _, _ = _plane_order(k, cs, sn, nyp, nxp, pad)
    stride = nyp if tposed[k] else nxp
    return _vec_lines(f, act, buf, tb, ts, k * nyp * nxp, stride, o_first, o_step, n_outer, pad,
                      n_inner, tt, to, ww, uu, q11, xcost, xoffm[k], band_eps, cross[k], k,
                      tposed, tk, tdi, tdj, nyp, nxp, track, mark, roff[k], span[k], rowmark)


@njit(cache=True)
def _gs_vector(f, act, nyp, nxp, tau, offm, tw, sw, soffm, cs, sn, pad, tol, max_passes, xoffm,
               xcost, band_eps, band_frac, tposed, cross, tk, tdi, tdj, roff, mark, rowmark):
    """The full (unbanded) passes of :func:`_gauss_seidel` for the semi-Lagrangian scheme,
    vectorized: the same updates in the same order, so the same values bit for bit.

    ``f``, ``act`` (nplanes * nyp * nxp,): values and classes in the *mixed layout*: a plane
    swept column by column (``tposed[k]``, |cos| >= |sin|) is stored transposed (flat
    ``k * nyp * nxp + j * nyp + i``), the others as usual (``... + i * nxp + j``), so that
    every line (a row, or a column's run of BLOCK rows) is contiguous and its nodes'
    candidates are computed by one vectorized loop (:func:`_vec_lines`). ``offm``,
    ``soffm``, ``xoffm``: the offsets in that layout (valid where the term's plane has the
    plane's layout); ``cross[k]``: plane k's turn feet lie on a plane of the other layout
    (the pairs of planes at the diagonals), their indices computed per node from ``tk``,
    ``tdi``, ``tdj``. Runs passes until converged (``change <= tol``)
    or until the banded passes would start (:func:`_gauss_seidel`'s rule; the pass before
    them, which marks the dependents in ``mark`` (nodes,) uint8 zeros in the usual layout,
    and their rows in ``rowmark`` (see :func:`_lines`), is made here too). Returns (passes made, max change of the last, node updates, whether
    the banded passes start with the next pass)."""
    nplanes = tau.shape[0]
    buf = np.empty(max(nyp, nxp))
    tb = np.zeros(8, dtype=np.int64)
    ts = np.zeros(8, dtype=np.int64)
    span = _spans(act, tposed, nyp, nxp, pad)
    change = 0.0
    updates = 0
    track = False
    p = 0
    for p in range(max_passes):
        change = 0.0
        nchanged = 0
        nupd = 0
        for kk in range(nplanes):
            k = kk if p % 2 == 0 else nplanes - 1 - kk
            ch, nc, nu = _vec_plane(k, f, act, buf, tb, ts, nyp, nxp, tau, offm, tw, sw, soffm,
                                    cs, sn, pad, xoffm, xcost, band_eps, tposed, cross, tk, tdi,
                                    tdj, roff, mark, rowmark, span, track)
            if ch > change:
                change = ch
            nchanged += nc
            nupd += nu
        updates += nupd
        if change <= tol:
            return p + 1, change, updates, False
        if track:
            return p + 1, change, updates, True
        if nchanged < band_frac * nupd:
            track = True
    return p + 1, change, updates, False


def _mixed_layout(off: np.ndarray, soff: np.ndarray, xoff: np.ndarray, tk: np.ndarray,
                  tdi: np.ndarray, tdj: np.ndarray, cs: np.ndarray, sn: np.ndarray, nyp: int,
                  nxp: int) -> tuple[np.ndarray, ...]:
    """For :func:`_gs_vector`: which planes are stored transposed (nplanes,) bool, which
    have turn terms on a plane of the other layout (nplanes,) bool, and the offsets ``off``
    (nplanes, 3, NT), ``soff``, ``xoff`` (nplanes,) in the mixed layout."""
    nplanes = off.shape[0]
    plane = nyp * nxp
    tposed = np.abs(cs) >= np.abs(sn)
    ks = np.arange(nplanes)[:, None, None]
    inplane = np.where(tposed[:, None, None], tdj * nyp + tdi, tdi * nxp + tdj)
    offm = ((tk - ks) * plane + inplane).astype(np.int64)
    cross = (tposed[tk] != tposed[:, None, None]).any(axis=(1, 2))
    if (tposed[tk[:, 1]] != tposed[:, None]).any():
        raise AssertionError("a straight move leaves its plane")
    soffm = np.empty_like(soff)
    for k in range(nplanes):
        m = int(np.flatnonzero(off[k, 1] == soff[k])[0])
        soffm[k] = offm[k, 1, m]
    xoffm = xoff.copy()   # the twin gear's plane has the same layout (|cos|, |sin| alike)
    if (xoff != 0).any():
        tw_k = (np.arange(nplanes) + xoff // plane)
        if (tposed[tw_k] != tposed).any():
            raise AssertionError("a twin plane of the other layout")
    return tposed, cross, offm, soffm, xoffm


def _to_mixed(a: np.ndarray, tposed: np.ndarray) -> np.ndarray:
    """(nplanes, nyp, nxp) -> flat (nplanes * nyp * nxp,) in the mixed layout."""
    out = np.empty(a.shape, dtype=a.dtype)
    out[~tposed] = a[~tposed]
    flat = out.reshape(a.shape[0], -1)
    for k in np.flatnonzero(tposed):
        flat[k] = a[k].T.reshape(-1)
    return out.reshape(-1)


def _from_mixed(m: np.ndarray, out: np.ndarray, tposed: np.ndarray) -> None:
    """Flat mixed layout -> ``out`` (nplanes, nyp, nxp), in place."""
    nplanes, nyp, nxp = out.shape
    flat = m.reshape(nplanes, -1)
    out[~tposed] = flat[~tposed].reshape(-1, nyp, nxp)
    for k in np.flatnonzero(tposed):
        out[k] = flat[k].reshape(nxp, nyp).T


#: Spins (x86 ``pause``, ~20-50 ns each) before a waiting thread yields its core: on the
#: loaded machine 1000 cost 1.3x the CPU time of 0 and 100 the same as 0 (docs/numerics.md).
SPINS = 100


@njit(cache=True, nogil=True)
def _wait(counters, i, value, spins):
    """Wait until ``counters[i] >= value`` (int64, acquire): spin ``spins`` times, then yield
    the core between looks (the other thread may have been descheduled). Returns the number
    of yields."""
    for _ in range(spins):
        if load_acquire(counters, i) >= value:
            return 0
        cpu_relax()
    n = 0
    while load_acquire(counters, i) < value:
        cpu_yield()
        n += 1
    return n


@njit(cache=True, nogil=True)
def _gs_wavefront(tid, nthreads, phi, active, tau, off, tw, sw, soff, cs, sn, pad, strict,
                  tol, max_passes, xoff, xcost, roff, band_eps, band_frac, reach, mark, prog,
                  done, pstats, spins):
    """One thread's share of :func:`_gauss_seidel` on ``nthreads`` threads, in the serial
    order: the planes of a pass are taken in turn (sweep position s by thread s % nthreads)
    and each plane's nodes are updated only once the plane before it in the pass has
    finished every row within ``reach`` rows (the largest row offset of a stencil term) of
    them. A node of the plane at position s reads the planes at positions s - 1 and s + 1
    (its arcs' feet) and planes that no thread sweeps at that time (the twin gear, the
    periodic wrap), and the plane at s + 1 waits for it in turn, so it sees the new values
    of s - 1 and the old values of s + 1 exactly as in the serial order; the band's marks
    as well (same nodes, same order). The values, passes and updates are those of the
    serial solve, bit for bit. No deadlock: position s waits only for s - 1, whose thread
    waits only for s - 2, which that thread has finished.

    ``mark`` (nodes,) uint8 zeros; ``prog`` (nplanes,) int64 zeros: plane position s has
    finished ``prog[s] - p (ny + 1)`` rows in pass p (acquire/release); ``done``
    (nthreads,) int64 zeros: passes finished per thread (the barrier between passes);
    ``pstats`` (2, nthreads, 3) float64: per pass parity and thread, (max change, changed,
    updated), from which every thread takes the same decision. Returns (passes, max change
    in the last pass, node updates, this thread's waits: the times it yielded its core)."""
    nplanes, nyp, nxp = phi.shape
    f = phi.reshape(nplanes * nyp * nxp)
    act = active.reshape(nplanes * nyp * nxp)
    plane = nyp * nxp
    ny = nyp - 2 * pad
    change = 0.0
    p = 0
    track = False
    banded = False
    updates = 0
    my_yields = 0
    no_rows = np.zeros(1, dtype=np.uint8)   # no row flags: the threads share the marks
    for p in range(max_passes):
        my_change = 0.0
        my_changed = 0
        my_upd = 0
        stamp = p * (ny + 1)
        for s in range(tid, nplanes, nthreads):
            k = s if p % 2 == 0 else nplanes - 1 - s
            kp = s - 1 if p % 2 == 0 else nplanes - s      # the plane before it in the pass
            tt, to, ww, uu, q11 = _plane_terms(k, tau, off, tw, sw, soff)
            xo = xoff[k]
            ro = roff[k]
            (n_outer, n_inner, o_mult, s_inner, o_first, o_step, inner0, bsize,
             rows_down) = _plane_order(k, cs, sn, nyp, nxp, pad)
            prev_down = False
            if s > 0:
                prev_down = _plane_order(kp, cs, sn, nyp, nxp, pad)[8]
            base = k * plane
            for b0 in range(0, n_inner, bsize):
                b1 = min(b0 + bsize, n_inner)
                for oo in range(n_outer):
                    if s > 0 and (oo == 0 or o_mult != 1):
                        # the rows [r0, r1] (unpadded) about to be updated: this block's
                        # (columns swept in blocks of rows) or this line's (rows swept)
                        if o_mult == 1:
                            r0, r1 = (ny - b1, ny - 1 - b0) if rows_down else (b0, b1 - 1)
                        else:
                            r0 = r1 = (ny - 1 - oo) if rows_down else oo
                        lo = max(r0 - reach, 0)
                        hi = min(r1 + reach, ny - 1)
                        need = ny - lo if prev_down else hi + 1
                        my_yields += _wait(prog, s - 1, stamp + need, spins)
                    ch, nc, nu = _lines(f, act, mark, base, o_first, o_step, o_mult, inner0,
                                        s_inner, oo, oo + 1, b0, b1, banded, track, tt, to,
                                        ww, uu, q11, strict, xcost, xo, ro, band_eps, no_rows,
                                        nxp)
                    if ch > my_change:
                        my_change = ch
                    my_changed += nc
                    my_upd += nu
                    if o_mult != 1:
                        store_release(prog, s, stamp + oo + 1)
                if o_mult == 1:
                    store_release(prog, s, stamp + b1)
            store_release(prog, s, stamp + ny)
        # barrier: every thread's statistics of this pass, then the same decision
        par = p % 2
        pstats[par, tid, 0] = my_change
        pstats[par, tid, 1] = my_changed
        pstats[par, tid, 2] = my_upd
        store_release(done, tid, p + 1)
        for t in range(nthreads):
            my_yields += _wait(done, t, p + 1, spins)
        change = 0.0
        nchanged = 0
        nupd = 0
        for t in range(nthreads):
            change = max(change, pstats[par, t, 0])
            nchanged += int(pstats[par, t, 1])
            nupd += int(pstats[par, t, 2])
        updates += nupd
        if change <= tol:
            return p + 1, change, updates, my_yields
        banded = track
        if not track and nchanged < band_frac * nupd:
            track = True
    return p + 1, change, updates, my_yields


def _gauss_seidel_vector(phi: np.ndarray, active: np.ndarray, gs_args: tuple[Any, ...],
                         tk: np.ndarray, tdi: np.ndarray, tdj: np.ndarray
                         ) -> tuple[int, float, int]:
    """:func:`_gauss_seidel` for the semi-Lagrangian scheme (``gs_args``: its arguments after
    ``active``), the full passes vectorized in the mixed layout (:func:`_gs_vector`), the
    banded ones (a fraction of the nodes each) by :func:`_gs_resume`: the same values,
    passes and updates bit for bit."""
    (tau, off, tw, sw, soff, cs, sn, pad, _, tol, max_passes, xoff, xcost, roff, band_eps,
     band_frac) = gs_args
    nyp, nxp = phi.shape[1:]
    tposed, cross, offm, soffm, xoffm = _mixed_layout(off, soff, xoff, tk, tdi, tdj, cs, sn,
                                                      nyp, nxp)
    f = _to_mixed(phi, tposed)
    act = _to_mixed(active, tposed)
    mark = np.zeros(phi.size, dtype=np.uint8)
    rowmark = np.zeros(phi.shape[0] * nyp, dtype=np.uint8)
    passes, change, updates, band = _gs_vector(f, act, nyp, nxp, tau, offm, tw, sw, soffm, cs,
                                               sn, pad, tol, max_passes, xoffm, xcost, band_eps,
                                               band_frac, tposed, cross, tk, tdi, tdj, roff, mark,
                                               rowmark)
    _from_mixed(f, phi, tposed)
    if band and passes < max_passes:
        resume: Any = _gs_resume
        passes, change, updates = resume(phi, active, *gs_args, passes, True, True, mark,
                                         rowmark, updates)
    return int(passes), float(change), int(updates)


def _gauss_seidel_threads(nthreads: int, phi: np.ndarray, active: np.ndarray, *args: object,
                          reach: int, spins: int = SPINS) -> tuple[int, float, int, int]:
    """:func:`_gauss_seidel` (same arguments after ``active``) on ``nthreads`` threads (this
    one and ``nthreads - 1`` started for the solve), by :func:`_gs_wavefront`: the same
    values, passes and updates; also the waits of all threads (yields)."""
    nplanes = phi.shape[0]
    mark = np.zeros(phi.size, dtype=np.uint8)
    prog = np.zeros(nplanes, dtype=np.int64)
    done = np.zeros(nthreads, dtype=np.int64)
    pstats = np.zeros((2, nthreads, 3))
    out: list[tuple[int, float, int, int] | BaseException | None] = [None] * nthreads
    kernel: Any = _gs_wavefront

    def run(tid: int) -> None:
        try:
            out[tid] = kernel(tid, nthreads, phi, active, *args, reach, mark, prog, done,
                              pstats, spins)
        except BaseException as e:   # re-raised in the caller's thread
            out[tid] = e

    helpers = [threading.Thread(target=run, args=(t,), daemon=True) for t in range(1, nthreads)]
    for th in helpers:
        th.start()
    run(0)
    for th in helpers:
        th.join()
    for r in out:
        if isinstance(r, BaseException):
            raise r
    res = out[0]
    assert isinstance(res, tuple)
    waits = sum(int(r[3]) for r in out if isinstance(r, tuple))
    return int(res[0]), float(res[1]), int(res[2]), waits


@njit(cache=True, nogil=True)
def _copy_planes(dst, src, planes, plane):
    """``dst[k] = src[k]`` for the planes ``planes`` (int64) of flat (nplanes * plane,)
    arrays."""
    for q in range(planes.size):
        k = planes[q]
        dst[k * plane:(k + 1) * plane] = src[k * plane:(k + 1) * plane]


@njit(cache=True, nogil=True)
def _publish(tid, par, f, nyp, plane, pub_k, slot, pub, mark, rowmark, mout_k, mslot, pubm,
             pubr):
    """The end of a pass of one thread of the split (:func:`_gauss_seidel_split`; flat ``f``,
    ``mark`` (nodes,), ``rowmark`` (nplanes * nyp,)): the values of its planes that other
    threads read (``pub_k``) into ``pub[par, slot[k]]`` ((2, slots, plane) float64), its
    marks on other threads' planes (``mout_k``) into ``pubm``, ``pubr[par, tid, mslot[k]]``
    ((2, nthreads, slots, plane) and (..., nyp) uint8), which it then clears. ``par``: the
    pass parity (double buffering: a buffer is written again two passes later, after the
    barrier of the pass between, so after every reader has taken it)."""
    for q in range(pub_k.size):
        k = pub_k[q]
        pub[par, slot[k], :] = f[k * plane:(k + 1) * plane]
    for q in range(mout_k.size):
        k = mout_k[q]
        s = mslot[k]
        pubm[par, tid, s, :] = mark[k * plane:(k + 1) * plane]
        mark[k * plane:(k + 1) * plane] = 0
        pubr[par, tid, s, :] = rowmark[k * nyp:(k + 1) * nyp]
        rowmark[k * nyp:(k + 1) * nyp] = 0


@njit(cache=True, nogil=True)
def _receive(tid, par, f, nyp, plane, get_k, slot, pub, mark, rowmark, min_k, mslot, pubm,
             pubr):
    """After the barrier: the other threads' planes this thread reads (``get_k``) from
    ``pub[par]`` into ``f``, and their marks on its planes (``min_k``) ORed into ``mark``,
    ``rowmark`` (see :func:`_publish`)."""
    for q in range(get_k.size):
        k = get_k[q]
        f[k * plane:(k + 1) * plane] = pub[par, slot[k], :]
    for q in range(min_k.size):
        k = min_k[q]
        s = mslot[k]
        for t in range(pubm.shape[1]):
            if t == tid:
                continue
            for i in range(plane):
                mark[k * plane + i] |= pubm[par, t, s, i]
            for i in range(nyp):
                rowmark[k * nyp + i] |= pubr[par, t, s, i]


@njit(cache=True, nogil=True)
def _split_vector_pass(tid, p, recv, f, act, nyp, nxp, tau, offm, tw, sw, soffm, cs, sn, pad,
                       xoffm, xcost, band_eps, tposed, cross, tk, tdi, tdj, roff, mark,
                       rowmark, span, track, mine, pub_k, get_k, slot, pub, pstats, buf, tb,
                       ts):
    """Pass p of :func:`_gs_vector` on one thread of the split: (``recv``: first take the
    other threads' planes of pass p - 1, :func:`_receive`) the full sweep of its own planes
    ``mine`` (int64, ascending; swept ascending in even passes, descending in odd ones) in
    its own copy ``f`` (mixed layout), then :func:`_publish` and its counts into ``pstats[p
    % 2, tid]`` (max change, changed, updated). The marks of a ``track`` pass stay in its
    ``mark`` (the caller merges them)."""
    plane = nyp * nxp
    none = np.zeros(0, dtype=np.int64)
    nom = np.zeros((2, 1, 1, 1), dtype=np.uint8)
    if recv:
        _receive(tid, (p - 1) % 2, f, nyp, plane, get_k, slot, pub, mark, rowmark, none, slot,
                 nom, nom)
    change = 0.0
    nchanged = 0
    nupd = 0
    m = mine.size
    for kk in range(m):
        k = mine[kk] if (p + tid) % 2 == 0 else mine[m - 1 - kk]
        ch, nc, nu = _vec_plane(k, f, act, buf, tb, ts, nyp, nxp, tau, offm, tw, sw, soffm, cs,
                                sn, pad, xoffm, xcost, band_eps, tposed, cross, tk, tdi, tdj,
                                roff, mark, rowmark, span, track)
        if ch > change:
            change = ch
        nchanged += nc
        nupd += nu
    _publish(tid, p % 2, f, nyp, plane, pub_k, slot, pub, mark, rowmark, none, slot, nom, nom)
    pstats[p % 2, tid, 0] = change
    pstats[p % 2, tid, 1] = nchanged
    pstats[p % 2, tid, 2] = nupd


@njit(cache=True, nogil=True)
def _split_lines_pass(tid, p, recv, f, act, tau, off, tw, sw, soff, cs, sn, nyp, nxp, pad,
                      strict, xcost, xoff, roff, band_eps, banded, track, mark, rowmark, mine,
                      pub_k, get_k, slot, pub, mout_k, min_k, mslot, pubm, pubr, pstats):
    """Pass p of :func:`_gs_resume` on one thread of the split: as
    :func:`_split_vector_pass` in the usual layout by :func:`_lines_plane`, the band's marks
    in its own ``mark`` (nodes,), ``rowmark`` (nplanes * nyp,) uint8; the marks it sets on
    other threads' planes are handed over with the values (their nodes are updated from the
    next pass on)."""
    plane = nyp * nxp
    if recv:
        _receive(tid, (p - 1) % 2, f, nyp, plane, get_k, slot, pub, mark, rowmark, min_k, mslot,
                 pubm, pubr)
    change = 0.0
    nchanged = 0
    nupd = 0
    m = mine.size
    for kk in range(m):
        k = mine[kk] if (p + tid) % 2 == 0 else mine[m - 1 - kk]
        ch, nc, nu = _lines_plane(k, f, act, mark, rowmark, tau, off, tw, sw, soff, cs, sn, nyp,
                                  nxp, pad, strict, xcost, xoff, roff, band_eps, banded, track)
        if ch > change:
            change = ch
        nchanged += nc
        nupd += nu
    _publish(tid, p % 2, f, nyp, plane, pub_k, slot, pub, mark, rowmark, mout_k, mslot, pubm,
             pubr)
    pstats[p % 2, tid, 0] = change
    pstats[p % 2, tid, 1] = nchanged
    pstats[p % 2, tid, 2] = nupd


def _run_threads(nthreads: int, fn: Any, barrier: threading.Barrier | None = None) -> list[Any]:
    """``fn(tid)`` for tid < ``nthreads``: tid 0 on this thread, the others on threads
    started for it (numba ``nogil`` kernels run at once); their results. An exception in
    one breaks ``barrier`` (so the others stop waiting) and is re-raised here."""
    out: list[Any] = [None] * nthreads

    def run(tid: int) -> None:
        try:
            out[tid] = fn(tid)
        except BaseException as e:   # re-raised in the caller's thread
            out[tid] = e
            if barrier is not None:
                barrier.abort()

    helpers = [threading.Thread(target=run, args=(t,), daemon=True) for t in range(1, nthreads)]
    for th in helpers:
        th.start()
    run(0)
    for th in helpers:
        th.join()
    errors = [r for r in out if isinstance(r, BaseException)]
    if errors:
        raise next((e for e in errors if not isinstance(e, threading.BrokenBarrierError)),
                   errors[0])
    return out


@dataclass(frozen=True)
class _Split:
    """The split of the planes between threads (:func:`_split_plan`): ``owner`` (nplanes,)
    int64; per thread ``mine`` (its planes, ascending), ``pub_k`` (its planes that other
    threads read), ``get_k`` (other threads' planes it reads), ``mout_k`` (other threads'
    planes holding dependents of its nodes), ``min_k`` (its planes holding dependents of
    other threads' nodes), all int64; ``slot`` / ``mslot`` (nplanes,) int64: a published
    plane's index in the value / mark buffers (-1: none), ``nslot`` / ``nmslot`` their
    counts."""

    owner: np.ndarray
    mine: tuple[np.ndarray, ...]
    pub_k: tuple[np.ndarray, ...]
    get_k: tuple[np.ndarray, ...]
    mout_k: tuple[np.ndarray, ...]
    min_k: tuple[np.ndarray, ...]
    slot: np.ndarray
    mslot: np.ndarray
    nslot: int
    nmslot: int


def _split_plan(nthreads: int, active: np.ndarray, tk: np.ndarray, xoff: np.ndarray,
                roff: np.ndarray) -> _Split:
    """Contiguous arcs of the theta circle, one per thread, balanced by the number of
    updated nodes (``active`` (nplanes, nyp, nxp) > 0; both gears of a heading go to the
    same thread, so the twin is always local), and the planes the threads exchange."""
    nplanes = active.shape[0]
    ngear = 2 if (xoff != 0).any() else 1
    nt = nplanes // ngear
    work = np.count_nonzero(active.reshape(ngear, nt, -1), axis=2).sum(axis=0).astype(float)
    mid = np.cumsum(work) - 0.5 * work
    arc = np.minimum((mid * nthreads / max(work.sum(), 1.0)).astype(np.int64), nthreads - 1)
    if np.bincount(arc, minlength=nthreads).min() < 2:      # degenerate: equal arcs
        arc = (np.arange(nt) * nthreads) // nt
    owner = np.tile(arc, ngear).astype(np.int64)
    return _split_sets(nthreads, owner.tobytes(), tk.tobytes(), tk.shape, xoff.tobytes(),
                       roff.tobytes(), roff.shape, active.shape[1] * active.shape[2])


@functools.lru_cache(maxsize=8)
def _split_sets(nthreads: int, owner_b: bytes, tk_b: bytes, tk_shape: tuple[int, ...],
                xoff_b: bytes, roff_b: bytes, roff_shape: tuple[int, ...], plane: int) -> _Split:
    """:func:`_split_plan`'s exchanged planes for the owners ``owner_b`` (the arrays as
    bytes, for the cache): the planes another thread's stencils read (``tk`` (nplanes, 3,
    NT), the twin at ``xoff``) and those holding dependents (``roff``, :func:`_dependents`)
    of another thread's nodes."""
    owner = np.frombuffer(owner_b, dtype=np.int64)
    tk = np.frombuffer(tk_b, dtype=np.int64).reshape(tk_shape)
    xoff = np.frombuffer(xoff_b, dtype=np.int64)
    roff = np.frombuffer(roff_b, dtype=np.int64).reshape(roff_shape)
    nplanes = owner.size
    reads: list[set[int]] = [set() for _ in range(nthreads)]
    deps: list[set[int]] = [set() for _ in range(nthreads)]
    for k in range(nplanes):
        t = int(owner[k])
        q = {int(x) for x in tk[k].ravel()}
        if xoff[k] != 0:
            q.add(k + int(xoff[k]) // plane)
        reads[t] |= {x for x in q if owner[x] != t}
        d = {k + round(int(r) / plane) for r in roff[k] if r != 0}
        deps[t] |= {x for x in d if owner[x] != t}

    def slots(sets: list[set[int]]) -> tuple[np.ndarray, int]:
        every = sorted(set().union(*sets))
        s = np.full(nplanes, -1, dtype=np.int64)
        s[every] = np.arange(len(every))
        s.setflags(write=False)
        return s, len(every)

    def arr(q: Any) -> np.ndarray:
        a = np.array(sorted(q), dtype=np.int64)
        a.setflags(write=False)
        return a

    slot, nslot = slots(reads)
    mslot, nmslot = slots(deps)
    own = np.array(owner)
    own.setflags(write=False)
    return _Split(owner=own, mine=tuple(arr(np.flatnonzero(owner == t)) for t in range(nthreads)),
                  pub_k=tuple(arr(k for k in np.flatnonzero(slot >= 0) if owner[k] == t)
                              for t in range(nthreads)),
                  get_k=tuple(arr(q) for q in reads), mout_k=tuple(arr(q) for q in deps),
                  min_k=tuple(arr(k for k in np.flatnonzero(mslot >= 0) if owner[k] == t)
                              for t in range(nthreads)),
                  slot=slot, mslot=mslot, nslot=nslot, nmslot=nmslot)


def _gauss_seidel_split(nthreads: int, phi: np.ndarray, active: np.ndarray,
                        gs_args: tuple[Any, ...], tk: np.ndarray, tdi: np.ndarray,
                        tdj: np.ndarray, vector: bool, big: float) -> tuple[int, float, int]:
    """:func:`_gauss_seidel` (``gs_args``: its arguments after ``active``) on ``nthreads``
    threads, each sweeping Gauss-Seidel over its own arc of the theta circle
    (:func:`_split_plan`) in its own copy of the values; the planes at the arcs' ends and
    the band's marks on them are exchanged once per pass, at a barrier
    (``threading.Barrier``: a waiting thread sleeps and leaves its core to the others), so
    the values do not depend on the timing, and every thread takes the same stop and band
    decisions from all threads' counts. With ``vector`` (semi-Lagrangian) the full passes
    run the vectorized kernel (:func:`_split_vector_pass`, mixed layout), the banded ones
    the line kernel (:func:`_split_lines_pass`), as on one thread. Not the serial order: a
    plane next to another thread's arc reads that arc's values of the pass before (as plane 0
    reads plane 71 in an ascending serial pass), so the values differ from one thread's by
    about the tolerance and the passes may be more. Returns (passes, max change in the last
    pass, node updates)."""
    (tau, off, tw, sw, soff, cs, sn, pad, strict, tol, max_passes, xoff, xcost, roff, band_eps,
     band_frac) = gs_args
    nplanes, nyp, nxp = phi.shape
    plane = nyp * nxp
    sp = _split_plan(nthreads, active, tk, xoff, roff)
    pstats = np.zeros((2, nthreads, 3))
    pub = np.empty((2, max(sp.nslot, 1), plane))
    barrier = threading.Barrier(nthreads)
    priv = [np.empty(0)] + [np.empty(phi.size) for _ in range(1, nthreads)]
    ms = [np.zeros(phi.size, dtype=np.uint8) for _ in range(nthreads)]
    rs = [np.zeros(nplanes * nyp, dtype=np.uint8) for _ in range(nthreads)]

    def passes_of(tid: int, shared: np.ndarray, sweep: Any, p0: int, updates: int, track: bool,
                  banded: bool) -> tuple[int, float, int, bool]:
        """Thread tid's passes from p0 (its copy from ``shared`` and back); returns (passes,
        max change of the last, updates, whether the banded passes start next: vector)."""
        f = shared if tid == 0 else priv[tid]
        if tid:
            _copy_planes(f, shared, sp.mine[tid], plane)
        change = math.inf
        p = p0
        band = False
        for p in range(p0, max_passes):
            sweep(tid, p, p > p0, f, track, banded)
            barrier.wait()
            s = pstats[p % 2]
            change = float(s[:, 0].max())
            nchanged, nupd = float(s[:, 1].sum()), int(s[:, 2].sum())
            updates += nupd
            if change <= tol:
                break
            if vector and not banded:      # _gs_vector's rule
                if track:
                    band = True
                    break
            else:                          # _gs_resume's rule
                banded = track
            if not track and change < 0.5 * big and nchanged < band_frac * nupd:
                track = True
        if tid:
            _copy_planes(shared, f, sp.mine[tid], plane)
        return p + 1, change, updates, band

    passes, change, updates = 0, math.inf, 0
    track = banded = False
    if vector:
        tposed, cross, offm, soffm, xoffm = _mixed_layout(off, soff, xoff, tk, tdi, tdj, cs, sn,
                                                          nyp, nxp)
        fm = _to_mixed(phi, tposed)
        act = _to_mixed(active, tposed)
        span = _spans(act, tposed, nyp, nxp, pad)
        for t in range(1, nthreads):
            _copy_planes(priv[t], fm, sp.get_k[t], plane)
        scratch = [(np.empty(max(nyp, nxp)), np.zeros(8, dtype=np.int64),
                    np.zeros(8, dtype=np.int64)) for _ in range(nthreads)]
        vpass: Any = _split_vector_pass

        def vsweep(tid: int, p: int, recv: bool, f: np.ndarray, track: bool, banded: bool) -> None:
            vpass(tid, p, recv, f, act, nyp, nxp, tau, offm, tw, sw, soffm, cs, sn, pad, xoffm,
                  xcost, band_eps, tposed, cross, tk, tdi, tdj, roff, ms[tid], rs[tid], span,
                  track, sp.mine[tid], sp.pub_k[tid], sp.get_k[tid], sp.slot, pub, pstats,
                  *scratch[tid])

        out = _run_threads(nthreads, lambda t: passes_of(t, fm, vsweep, 0, 0, False, False),
                           barrier)
        passes, change, updates, band = out[0]
        _from_mixed(fm, phi, tposed)
        if not band or passes >= max_passes:
            return passes, change, updates
        track = banded = True
        # the last full pass's marks: each thread's on its own planes, from all threads
        m2 = [m.reshape(nplanes, plane) for m in ms]
        r2 = [r.reshape(nplanes, nyp) for r in rs]
        for t in range(nthreads):
            for u in range(nthreads):
                if u != t:
                    m2[t][sp.min_k[t]] |= m2[u][sp.min_k[t]]
                    r2[t][sp.min_k[t]] |= r2[u][sp.min_k[t]]
        for t in range(nthreads):
            m2[t][sp.mout_k[t]] = 0
            r2[t][sp.mout_k[t]] = 0
    f0 = phi.reshape(-1)
    for t in range(1, nthreads):
        _copy_planes(priv[t], f0, sp.get_k[t], plane)
    pubm = np.zeros((2, nthreads, max(sp.nmslot, 1), plane), dtype=np.uint8)
    pubr = np.zeros((2, nthreads, max(sp.nmslot, 1), nyp), dtype=np.uint8)
    act_flat = active.reshape(-1)
    lpass: Any = _split_lines_pass

    def lsweep(tid: int, p: int, recv: bool, f: np.ndarray, track: bool, banded: bool) -> None:
        lpass(tid, p, recv, f, act_flat, tau, off, tw, sw, soff, cs, sn, nyp, nxp, pad, strict,
              xcost, xoff, roff, band_eps, banded, track, ms[tid], rs[tid], sp.mine[tid],
              sp.pub_k[tid], sp.get_k[tid], sp.slot, pub, sp.mout_k[tid], sp.min_k[tid],
              sp.mslot, pubm, pubr, pstats)

    p0, u0 = passes, updates
    out = _run_threads(nthreads, lambda t: passes_of(t, f0, lsweep, p0, u0, track, banded),
                       barrier)
    passes, change, updates, _ = out[0]
    return passes, change, updates


@njit(cache=True)
def _cell(shape, h, dth, x, y, th):
    """The (x, y, theta) grid cell of a pose: (inside, i0, j0, k0, tx, ty, tt), the lower
    corner's indices and the fractions within the cell (theta periodic)."""
    ntheta, ny, nx = shape
    fx = x / h
    fy = y / h
    if fx < 0.0 or fy < 0.0 or fx > nx - 1 or fy > ny - 1:
        return False, 0, 0, 0, 0.0, 0.0, 0.0
    j0 = min(int(fx), nx - 2)
    i0 = min(int(fy), ny - 2)
    ft = (th / dth) % ntheta
    k0 = int(ft) % ntheta
    return True, i0, j0, k0, fx - j0, fy - i0, ft - int(ft)


@njit(cache=True)
def _trilinear(phi, h, dth, x, y, th, big):
    inside, i0, j0, k0, tx, ty, tt = _cell(phi.shape, h, dth, x, y, th)
    if not inside:
        return big
    k1 = (k0 + 1) % phi.shape[0]
    v = 0.0
    for dk in range(2):
        kk = k0 if dk == 0 else k1
        wk = 1.0 - tt if dk == 0 else tt
        for di in range(2):
            wi = 1.0 - ty if di == 0 else ty
            for dj in range(2):
                wj = 1.0 - tx if dj == 0 else tx
                w = wk * wi * wj
                val = phi[kk, i0 + di, j0 + dj]
                if val >= 0.5 * big:
                    if w > 1e-12:
                        return big
                else:
                    v += w * val
    return v


@njit(cache=True)
def _trilinear_many(phi, h, dth, poses, big):
    out = np.empty(poses.shape[0])
    for m in range(poses.shape[0]):
        out[m] = _trilinear(phi, h, dth, poses[m, 0], poses[m, 1], poses[m, 2], big)
    return out


def _target_nodes(free: np.ndarray, h: float, ntheta: int, target: tuple[float, float],
                  r_t: float) -> tuple[np.ndarray, np.ndarray]:
    """The fixed nodes as indices (m, 3) = (k, i, j) and their values (m,), the distance to
    the target, cm.

    Fixed: the free nodes within ``r_t`` of the target whose heading points into the
    target's half plane (and the target node for every heading), at ``phi = distance``.
    Requiring the exact CS value instead (the target outside a turning circle) leaves too
    few (node, heading) pairs for the scheme to converge (see docs/numerics.md, "Measurements behind the choices")."""
    ny, nx = free.shape
    # only the disk's bounding box
    j0 = max(math.floor((target[0] - r_t) / h), 0)
    j1 = min(math.ceil((target[0] + r_t) / h), nx - 1)
    i0 = max(math.floor((target[1] - r_t) / h), 0)
    i1 = min(math.ceil((target[1] + r_t) / h), ny - 1)
    if j1 < j0 or i1 < i0:
        return np.zeros((0, 3), dtype=np.int64), np.zeros(0)
    X, Y = np.meshgrid(np.arange(j0, j1 + 1) * h, np.arange(i0, i1 + 1) * h)
    dx, dy = target[0] - X, target[1] - Y
    d = np.hypot(dx, dy)
    disk = (d <= r_t) & free[i0:i1 + 1, j0:j1 + 1]
    th = np.arange(ntheta) * (2 * np.pi / ntheta)
    facing = (np.cos(th)[:, None, None] * dx[None] + np.sin(th)[:, None, None] * dy[None]) >= 0.0
    k, i, j = np.nonzero(disk[None] & (facing | (d[None] < 1e-9)))
    return np.stack([k, i + i0, j + j0], axis=1).astype(np.int64), d[i, j]


def _exact_nodes(free: np.ndarray, h: float, ntheta: int, target: tuple[float, float],
                 r_t: float, r_x: float, rho: float, alpha_max: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The nodes fixed at their exact value near the target, as indices (m, 3) = (k, i, j),
    and those values (m,): the free nodes with ``r_t < distance <= r_x`` whose shortest path to the
    point is a short turn towards it (turned angle <= ``alpha_max``, target outside that
    turning circle) and then straight (CS; its length, cm). This removes most of the cone's
    interpolation error near the target (as exact initialization around a point source does
    for the eikonal equation; docs/numerics.md). None are fixed unless the whole disk of
    radius ``r_x + h`` around the target is free (the CS paths stay in free space)."""
    ny, nx = free.shape
    none = np.zeros((0, 3), dtype=np.int64), np.zeros(0)
    if r_x <= r_t:
        return none
    R = r_x + h
    j0, j1 = math.floor((target[0] - R) / h), math.ceil((target[0] + R) / h)
    i0, i1 = math.floor((target[1] - R) / h), math.ceil((target[1] + R) / h)
    if j0 < 0 or i0 < 0 or j1 > nx - 1 or i1 > ny - 1:
        return none
    X, Y = np.meshgrid(np.arange(j0, j1 + 1) * h, np.arange(i0, i1 + 1) * h)
    dx, dy = target[0] - X, target[1] - Y
    d = np.hypot(dx, dy)
    if not free[i0:i1 + 1, j0:j1 + 1][d <= R].all():
        return none
    th = (np.arange(ntheta) * (2 * np.pi / ntheta))[:, None, None]
    lx = np.cos(th) * dx[None] + np.sin(th) * dy[None]         # ahead, cm
    ly = np.abs(-np.sin(th) * dx[None] + np.cos(th) * dy[None])  # to the side turned to
    dc = np.hypot(lx, ly - rho)
    ok = (dc >= rho) & (lx > 0) & ((d > r_t) & (d <= r_x))[None]
    with np.errstate(invalid="ignore", divide="ignore"):
        straight = np.sqrt(np.maximum(dc * dc - rho * rho, 0.0))
        psi = np.arctan2(ly - rho, lx) - np.arccos(np.minimum(rho / dc, 1.0))
    alpha = np.mod(psi + np.pi / 2, 2 * np.pi)
    ok &= alpha <= alpha_max
    k, i, j = np.nonzero(ok)
    return (np.stack([k, i + i0, j + j0], axis=1).astype(np.int64),
            (rho * alpha + straight)[k, i, j])


_VIABLE: OrderedDict[tuple[object, ...], tuple[np.ndarray, np.ndarray, int, int]] = OrderedDict()
_VIABLE_LOCK = threading.Lock()


def _boundary_distance(free_p: np.ndarray, h: float) -> np.ndarray:
    """``g`` (nyp, nxp) cm of the padded free mask: minus the distance from a free node to the
    boundary of the free region, plus that distance from a non-free node, the boundary
    taken halfway between a free and a non-free node (Euclidean distance transforms)."""
    d_in = ndi.distance_transform_edt(free_p)
    d_out = ndi.distance_transform_edt(~free_p)
    return np.where(free_p, 0.5 - d_in, d_out - 0.5) * h


def _doomed(free: np.ndarray, fixed_p: np.ndarray, off: np.ndarray, tk: np.ndarray,
            tw: np.ndarray, cs: np.ndarray, sn: np.ndarray, strict: bool, pad: int,
            nplanes: int, big: float, deps: np.ndarray, xoff: np.ndarray, h: float,
            level: bool) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Start values, classes, doomed nodes and level-set passes (0: none) for the fixed
    nodes ``fixed_p`` (padded bool, kept viable); see :func:`_viable_start`."""
    ny, nx = free.shape
    nyp, nxp = ny + 2 * pad, nx + 2 * pad
    phi = np.full((nplanes, nyp, nxp), np.inf)
    phi[:, pad:pad + ny, pad:pad + nx] = np.where(free, big, np.inf)[None]
    passes = 0
    w = np.zeros((1, 1, 1))
    if level:
        free_p = np.zeros((nyp, nxp), dtype=bool)
        free_p[pad:pad + ny, pad:pad + nx] = free
        w = np.ascontiguousarray(np.broadcast_to(_boundary_distance(free_p, h),
                                                 (nplanes, nyp, nxp)))
        passes = _level_viability(w, fixed_p, off, tw, cs, sn, xoff, 1e-3 * h, LV_PASSES)
        doomed = (w >= 0.0) & np.isfinite(phi) & ~fixed_p
        phi[doomed] = np.inf
        removed = int(np.count_nonzero(doomed))
    else:
        removed = 0
    removed += int(_viability(phi, fixed_p, off, tk, strict, deps, xoff))
    active = (np.isfinite(phi) & ~fixed_p).view(np.uint8).copy()
    _classify(phi, active, off)
    if strict:
        _foot_flags(w, phi, active, off, tw, level)
    else:
        active[active == 2] = 2 | 4 | 8 | 16
    return phi, active, removed, passes


def _viable_start(free: np.ndarray, fix_flat: np.ndarray, off: np.ndarray, tk: np.ndarray,
                  tw: np.ndarray, cs: np.ndarray, sn: np.ndarray, strict: bool, pad: int,
                  nplanes: int, big: float, deps: np.ndarray, xoff: np.ndarray, h: float,
                  level: bool = False) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The padded start values (nplanes, ny + 2 pad, nx + 2 pad) float64 (+inf at non-free
    and doomed nodes, ``big`` elsewhere), the node classes (uint8: 0 not updated, 1 fast,
    else near obstacles: 2 | 4, 8, 16 when the right, straight, left move may be taken), the
    number of doomed nodes and the level-set passes, for the fixed nodes ``fix_flat`` (flat
    padded indices; the caller sets their values and class 0).

    Semi-Lagrangian (``strict``): the worklist :func:`_viability` dooms the nodes from which
    no move's nearest foot node is viable, and a move may be taken when that node is viable;
    with ``level`` (``foot_rule="level-set"``) also where the level-set viability function
    (:func:`_level_viability`) is >= 0, and a move only when it is < 0 at its foot. Upwind:
    the worklist with any viable term, every move may be taken.

    Viability does not depend on the target as long as its fixed nodes survive without being
    fixed (then the greatest viable set with them fixed is the same one), so it is computed
    once per mask and stencil and copied afterwards (two masks kept)."""
    key = (free.shape, free.tobytes(), off.tobytes(), tw.tobytes(), xoff.tobytes(), strict,
           big, h, level)
    with _VIABLE_LOCK:
        hit = _VIABLE.get(key)
        if hit is not None:
            _VIABLE.move_to_end(key)
    if hit is None:
        hit = _doomed(free, np.zeros((nplanes, free.shape[0] + 2 * pad, free.shape[1] + 2 * pad),
                                     dtype=np.bool_), off, tk, tw, cs, sn, strict, pad, nplanes,
                      big, deps, xoff, h, level)
        with _VIABLE_LOCK:
            _VIABLE[key] = hit
            while len(_VIABLE) > 2:
                _VIABLE.popitem(last=False)
    phi0, act0, removed, passes = hit
    if np.all(np.isfinite(phi0.reshape(-1)[fix_flat])):
        return phi0.copy(), act0.copy(), removed, passes
    # a fixed node is doomed without being fixed (a target close to a wall): from scratch
    fixed_p = np.zeros(phi0.shape, dtype=np.bool_)
    fixed_p.reshape(-1)[fix_flat] = True
    return _doomed(free, fixed_p, off, tk, tw, cs, sn, strict, pad, nplanes, big, deps, xoff, h,
                   level)


def _dependents(off: np.ndarray, tk: np.ndarray, xoff: np.ndarray) -> np.ndarray:
    """(nplanes, R) int64: the flat offsets, from a node of plane k, of the nodes whose
    stencil uses it (its twin too when reversing); 0 pads."""
    nplanes = off.shape[0]
    sets: list[set[int]] = [set() for _ in range(nplanes)]
    for ky in range(nplanes):
        for a in range(3):
            for m in range(off.shape[2]):
                sets[int(tk[ky, a, m])].add(-int(off[ky, a, m]))
    for k in range(nplanes):
        if xoff[k] != 0:
            sets[k].add(int(xoff[k]))
        sets[k].discard(0)
    width = max(len(q) for q in sets)
    out = np.zeros((nplanes, width), dtype=np.int64)
    for k, q in enumerate(sets):
        out[k, :len(q)] = sorted(q)
    return out


def _gear_stencils(ntheta: int, h: float, rho: float, scheme: str, reverse: bool):
    """:func:`_stencils` for the planes of the solve: forward only (``ntheta`` planes), or
    forward then reverse gear (``2 ntheta``). A reverse-gear plane of body heading theta
    moves like a forward plane of heading theta + pi (its stencil, with the term planes
    rotated back by pi into the reverse gear). Also the direction of motion (cos, sin) per
    plane, the planes each plane's stencil may use (the worklist's dependents) and the flat
    twin offsets (0 without reverse) are derived by the caller."""
    tau, tk, tdi, tdj, tw = _stencils(ntheta, h, rho, scheme)
    th = np.arange(ntheta) * (2 * np.pi / ntheta)
    mc, ms = np.cos(th), np.sin(th)
    if not reverse:
        return tau, tk, tdi, tdj, tw, mc, ms
    half = ntheta // 2
    src = (np.arange(ntheta) + half) % ntheta
    tk_b = ntheta + (tk[src] - half) % ntheta
    return (np.concatenate([tau, tau[src]]), np.concatenate([tk, tk_b]),
            np.concatenate([tdi, tdi[src]]), np.concatenate([tdj, tdj[src]]),
            np.concatenate([tw, tw[src]]), np.concatenate([mc, -mc]), np.concatenate([ms, -ms]))


def solve_value_function(
    free: np.ndarray,
    h: float,
    target: tuple[float, float],
    settings: HJSettings | None = None,
) -> ValueFunction:
    """Solve (13)-(14) for the target point on the free mask (ny, nx) of spacing ``h`` cm
    (with ``settings.reverse``: the Reeds-Shepp car, see the module docstring).

    Raises ValueError if the target's disk holds no free node.
    """
    st = settings or HJSettings()
    free = np.asarray(free, dtype=bool)
    ny, nx = free.shape
    ntheta = st.ntheta
    r_t = st.target_radius if st.target_radius is not None else 2.0 * h
    if r_t < 2.0 * h - 1e-12:
        raise ValueError("target_radius must be >= 2 h")
    rev = bool(st.reverse)
    tau, tk, tdi, tdj, tw, cs, sn = _gear_stencils(ntheta, h, st.rho, st.scheme, rev)
    nplanes = tau.shape[0]
    fix_a, g_a = _target_nodes(free, h, ntheta, target, r_t)
    r_x = st.exact_radius if st.exact_radius is not None else 3.0 * r_t
    fix_b, g_b = _exact_nodes(free, h, ntheta, target, r_t, r_x, st.rho, st.exact_angle)
    if not len(fix_a):
        raise ValueError(f"target ({target[0]:g}, {target[1]:g}) has no free node within "
                         f"{r_t:g} cm")
    fix = np.concatenate([fix_a, fix_b])
    g_fix = np.concatenate([g_a, g_b])
    if rev:   # the reverse gear's fixed nodes: those of the forward plane of heading + pi
        fb = fix.copy()
        fb[:, 0] = ntheta + (fix[:, 0] - ntheta // 2) % ntheta
        fix = np.concatenate([fix, fb])
        g_fix = np.concatenate([g_fix, g_fix])
    # pad by the stencil's reach with non-free (+inf) nodes: no bounds checks in the kernel
    pad = int(max(np.abs(tdi).max(), np.abs(tdj).max())) + 1
    nyp, nxp = ny + 2 * pad, nx + 2 * pad
    plane = nyp * nxp
    inner = (slice(None), slice(pad, pad + ny), slice(pad, pad + nx))
    ks = np.arange(nplanes)[:, None, None]
    off = ((tk - ks) * plane + tdi * nxp + tdj).astype(np.int64)
    cs[np.abs(cs) < 1e-12] = 0.0
    sn[np.abs(sn) < 1e-12] = 0.0
    kk = np.arange(nplanes)
    gear0 = (kk // ntheta) * ntheta
    kl = kk % ntheta
    deps = np.stack([gear0 + (kl - 1) % ntheta, kk, gear0 + (kl + 1) % ntheta], axis=1)
    xoff = np.zeros(nplanes, dtype=np.int64)
    if rev:
        xoff[:ntheta] = ntheta * plane
        xoff[ntheta:] = -ntheta * plane
    # viability: nodes from which no control's foot lies nearest to a viable node are doomed
    # (heading into a wall or obstacle too closely): they are +inf like obstacles; every other
    # free node starts at the finite ``big`` and decreases to its value (or stays ``big``).
    fix_flat = (fix[:, 0] * nyp + fix[:, 1] + pad) * nxp + fix[:, 2] + pad
    t0 = time.perf_counter()
    strict = st.scheme == "semi-lagrangian"
    phi_p, active, removed, lv_passes = _viable_start(free, fix_flat, off, tk, tw, cs, sn, strict,
                                                      pad, nplanes, float(st.big), deps, xoff,
                                                      float(h), st.foot_rule == "level-set")
    phi_p.reshape(-1)[fix_flat] = g_fix
    active.reshape(-1)[fix_flat] = 0
    t1 = time.perf_counter()
    # the straight move's (at most) two distinct terms, merged, for the fast update
    sw = np.zeros((nplanes, 2))
    soff = np.zeros(nplanes, dtype=np.int64)
    for k in range(nplanes):
        o0 = off[k, 1, 0]
        sw[k, 0] = tw[k, 1][off[k, 1] == o0].sum()
        others = off[k, 1][off[k, 1] != o0]
        soff[k] = others[0] if others.size else o0
        sw[k, 1] = 1.0 - sw[k, 0]
    xcost = float(st.switch_cost) if rev else math.inf
    roff = _dependents(off, tk, xoff)
    band_eps = 0.5 * st.tol if st.band_eps is None else float(st.band_eps)
    gs_args = (tau, off, tw, sw, soff, cs, sn, pad, strict, float(st.tol), int(st.max_passes),
               xoff, xcost, roff, band_eps, float(st.band_frac))
    nthreads = max(min(st.threads, nplanes // 4), 1)
    waits = 0
    if nthreads > 1 and st.thread_mode == "split":
        passes, change, updates = _gauss_seidel_split(
            nthreads, phi_p, active, gs_args, tk, tdi, tdj, strict and st.sweep_kernel == "vector",
            float(st.big))
    elif nthreads > 1:
        passes, change, updates, waits = _gauss_seidel_threads(
            nthreads, phi_p, active, *gs_args, reach=int(np.abs(tdi).max()))
    elif strict and st.sweep_kernel == "vector":
        passes, change, updates = _gauss_seidel_vector(phi_p, active, gs_args, tk, tdi, tdj)
    else:
        passes, change, updates = _gauss_seidel(phi_p, active, *gs_args)
    t2 = time.perf_counter()
    dt = t2 - t0
    stats = {"viability_s": t1 - t0, "doomed_nodes": float(removed),
             "viability_passes": float(lv_passes), "sweeps_s": t2 - t1,
             "node_updates": float(updates),
             "active_nodes": float(np.count_nonzero(active)), "threads": float(nthreads),
             "thread_waits": float(waits)}
    both = np.asarray(phi_p[inner], dtype=np.float64)
    both[~(both < 0.5 * st.big)] = st.big
    gears = None
    if rev:
        gears = np.ascontiguousarray(both.reshape(2, ntheta, ny, nx))
        phi = np.minimum(gears[0], gears[1])
        gears.setflags(write=False)
    else:
        phi = np.ascontiguousarray(both)
    phi.setflags(write=False)
    fr = free.copy()
    fr.setflags(write=False)
    return ValueFunction(phi=phi, h=float(h), dtheta=2 * np.pi / ntheta,
                         target=(float(target[0]), float(target[1])), target_radius=float(r_t),
                         free=fr, settings=st, passes=int(passes),
                         converged=bool(change <= st.tol), solve_s=dt, stats=stats,
                         gears=gears)


def warm_up() -> float:
    """Compile (or load from numba's cache) the kernels on a tiny grid; returns seconds."""
    t0 = time.perf_counter()
    free = np.zeros((12, 12), dtype=bool)
    free[1:-1, 1:-1] = True
    for scheme in SCHEMES:
        vf = solve_value_function(free, 1.0, (5.0, 5.0), HJSettings(rho=2.0, dtheta_deg=45.0,
                                                                     scheme=scheme))
        vf.value_at(np.array([[6.0, 6.0, 0.3]]))
    return time.perf_counter() - t0

