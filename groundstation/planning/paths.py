"""Optimal paths (16)-(17): follow the characteristics of the value function from a start pose.

From the start pose the car drives forward with an arc-length step ``ds``; at each step the
steering is ``theta' = -sign(phi_theta) / rho`` (16), where ``phi`` and ``phi_theta`` come from
the cubic (Catmull-Rom, tricubic) interpolant of the grid values. The sign is evaluated as
the best of the three bang-bang/straight moves over the step: the move (exact arc or
segment of length ``ds``) whose end pose has the least interpolated ``phi``. This is (16) with
``sign(phi_theta)`` taken from a centred difference of the interpolant over the step, and it
chooses "straight" on singular arcs where ``phi_theta`` vanishes, so that the path does not
chatter. Near obstacles, where the 4 x 4 x 4 cubic stencil touches unreached nodes, the
interpolation falls back to trilinear.

Near the unreachable region (obstacles, and poses that cannot avoid them) the follower is
kept on the solver's reachable set: moves whose end lies nearest to a reached node are
preferred, and phi is extended by a barrier (:func:`extended_phi`) over the first unreached
layers so that its gradient pushes away from them. The path is integrated with step h
first; if it does not arrive, a best-first search over the same three moves (ordered by
travelled length + phi, each (x, y, theta) cell expanded once, every move checked against a
lower bound of the exact clearance) finds it through gaps a node or two wide and around
concave corners, where following the interpolated value stalls; then h/4, then h/4 on the
barrier alone. An arrival must keep ``PathSettings.margin`` of clearance on samples every
h/4 (see ``extract_path``). Where the value is finite but no attempt arrives, the path's
``value`` is ``big`` and its ``reason`` says why (the solved value stays in
``solver_value``): the value function is finite at some poses along walls with no path
(docs/numerics.md), and a caller must not take such a value for a way to the target.

Terminal phase: the value function is solved for a small disk around the target. Once within
``finish_radius`` (2 rho) of the target the exact shortest forward path to the point (turn,
then straight: CS) is tried from the current pose; if it is collision-free on the free mask and
not longer than the remaining value plus a slack, it is appended and the path ends on the
target exactly. Otherwise the characteristics are followed until within ``tol``.

Poses are (x cm, y cm, theta rad). Pure: numpy and numba.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from groundstation.planning.hj import ValueFunction, _cell, _trilinear

__all__ = ["Path", "PathSettings", "cs_to_point", "extract_path", "extract_path_rs", "value_cubic"]


@dataclass(frozen=True)
class PathSettings:
    """Settings of the path integration.

    Attributes:
        step: arc-length step ds, cm; ``None`` = the grid spacing h (why: docs/numerics.md,
            "Measurements behind the choices").
        tol: the path has reached the target when within this distance, cm; ``None`` = the
            value function's own arrival radius (``vf.arrival_radius``: its target disk
            widened by one cell, 3 h by default, the tolerance the value was solved for, so
            that every finite value can be followed; a mission's ``reach_tolerance`` of 6 cm
            at h = 2 cm, docs/numerics.md).
        finish_radius: distance from the target within which the exact CS completion is
            tried, cm; ``None`` = 2 rho.
        max_length_factor: give up after this many times phi(start) (plus 50 cm).
        margin: with a ``clearance`` callable, every point of an accepted path (sampled every
            h/4 along it) must have a clearance above this, cm (e.g. the car's half width when
            the callable is the exact distance to the obstacles; 0 when the callable already
            subtracts what must be kept). A start closer than that is allowed its own
            clearance less h/2.
        search_weight: the fallback search orders poses by ``g + search_weight * phi``
            (> 1 is greedier: fewer expansions, paths at most that factor longer).
        search_expansions: bound on the fallback search's expanded poses.
    """

    step: float | None = None
    tol: float | None = 1.0
    finish_radius: float | None = None
    max_length_factor: float = 3.0
    margin: float = 0.0
    search_weight: float = 1.02
    search_expansions: int = 200_000

    def __post_init__(self) -> None:
        if (self.step is not None and not self.step > 0) or (self.tol is not None
                                                              and not self.tol > 0):
            raise ValueError("step and tol must be > 0")
        if not (self.margin >= 0 and self.search_weight >= 1 and self.search_expansions > 0):
            raise ValueError("margin must be >= 0, search_weight >= 1, search_expansions > 0")


@dataclass(frozen=True)
class Path:
    """A path from a start pose.

    Attributes:
        poses: (N, 3) float: x cm, y cm, theta rad, spaced ``step`` cm along the path (the
            exact CS completion, if used, is sampled at about the same spacing).
        length: arc length, cm.
        value: phi at the start pose (trilinear), cm, as the extraction vouches for it:
            ``big`` if unreached, and also where the value function is finite but no
            collision-free path follows it (``reason`` says so; the value function's state
            constraint is lenient along walls, docs/numerics.md).
        min_clearance: least clearance along the poses, cm (exact geometric distance when an
            arena was given, else the distance to the nearest non-free node), ``inf`` if the
            path has no poses.
        reached: whether the path ends within ``tol`` of the target.
        directions: (N,) int, +1 forward / -1 reverse: the direction of the move arriving at
            each pose (the first repeats the first move's); None = all forward.
        solver_value: phi at the start pose as solved (trilinear), cm; ``big`` if unreached.
            Differs from ``value`` only where no path follows a finite value.
        reason: why the path does not reach the target ("" when it does).
    """

    poses: np.ndarray
    length: float
    value: float
    min_clearance: float
    reached: bool
    directions: np.ndarray | None = None
    solver_value: float = math.nan
    reason: str = ""

    @property
    def switches(self) -> int:
        """Changes of direction along the path."""
        if self.directions is None or len(self.directions) < 2:
            return 0
        return int(np.count_nonzero(np.diff(self.directions)))


@njit(cache=True)
def _trilinear_renorm(phi, h, dth, x, y, th, big, strict=True):
    """Trilinear interpolation renormalized over the reached nodes of the cell; ``big`` when
    none is reached or (``strict``) when the node nearest to the point is unreached."""
    inside, i0, j0, k0, tx, ty, tt = _cell(phi.shape, h, dth, x, y, th)
    if not inside:
        return big
    ntheta = phi.shape[0]
    kn = (k0 + 1) % ntheta if tt >= 0.5 else k0
    jn = j0 + 1 if tx >= 0.5 else j0
    iN = i0 + 1 if ty >= 0.5 else i0
    if strict and phi[kn, iN, jn] >= 0.5 * big:
        return big
    num = 0.0
    den = 0.0
    for dk in range(2):
        kk = k0 if dk == 0 else (k0 + 1) % ntheta
        wk = 1.0 - tt if dk == 0 else tt
        for di in range(2):
            wi = 1.0 - ty if di == 0 else ty
            for dj in range(2):
                wj = 1.0 - tx if dj == 0 else tx
                val = phi[kk, i0 + di, j0 + dj]
                if val < 0.5 * big:
                    w = wk * wi * wj
                    num += w * val
                    den += w
    if den <= 0.0:
        return big
    return num / den


@njit(cache=True)
def _cr_weights(t):  # Catmull-Rom weights for nodes -1, 0, 1, 2
    t2 = t * t
    t3 = t2 * t
    return (0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2),
            0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2))


@njit(cache=True)
def _tricubic(phi, h, dth, x, y, th, big):
    """Tricubic Catmull-Rom interpolation of phi (ntheta, ny, nx), theta periodic; falls
    back to trilinear where the 64-node stencil leaves the grid or touches unreached nodes."""
    ntheta, ny, nx = phi.shape
    fx = x / h
    fy = y / h
    j0 = int(math.floor(fx))  # noqa: RUF046 (numba)
    i0 = int(math.floor(fy))  # noqa: RUF046 (numba)
    if j0 < 1 or i0 < 1 or j0 + 2 > nx - 1 or i0 + 2 > ny - 1:
        return _trilinear(phi, h, dth, x, y, th, big)
    tx = fx - j0
    ty = fy - i0
    ft = th / dth
    k0 = int(math.floor(ft))  # noqa: RUF046 (numba)
    tt = ft - k0
    wx = _cr_weights(tx)
    wy = _cr_weights(ty)
    wt = _cr_weights(tt)
    v = 0.0
    for a in range(4):
        kk = (k0 - 1 + a) % ntheta
        for b in range(4):
            ii = i0 - 1 + b
            for c in range(4):
                val = phi[kk, ii, j0 - 1 + c]
                if val >= 0.5 * big:
                    return _trilinear(phi, h, dth, x, y, th, big)
                v += wt[a] * wy[b] * wx[c] * val
    return v


def value_cubic(vf: ValueFunction, poses: np.ndarray) -> np.ndarray:
    """phi at poses (m, 3) by tricubic interpolation (trilinear near unreached nodes): (m,)."""
    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    return np.array([_tricubic(vf.phi, vf.h, vf.dtheta, q[0], q[1], q[2], vf.big) for q in p])


_EXT_CACHE: dict[int, tuple[ValueFunction, np.ndarray]] = {}


def extended_phi(vf: ValueFunction, penalty: float | None = None, layers: int = 3) -> np.ndarray:
    """phi (ntheta, ny, nx) with a barrier: each of the first ``layers`` layers of unreached
    nodes around the reached set gets the least reached neighbour value (in x, y or theta)
    plus ``penalty`` (default 5 h), so that the interpolated value rises steeply into the
    region from which the target cannot be reached and a path following it is pushed away
    from there instead of sliding in. Cached per value function (read-only result)."""
    key = id(vf)
    hit = _EXT_CACHE.get(key)
    if hit is not None and hit[0] is vf:
        return hit[1]
    pen = 5.0 * vf.h if penalty is None else penalty
    big = vf.big
    phi = np.array(vf.phi, dtype=float)
    for _ in range(layers):
        reached = phi < 0.5 * big
        best = np.full(phi.shape, np.inf)
        for axis in (0, 1, 2):
            for shift in (1, -1):
                if axis == 0:
                    nb = np.roll(phi, shift, axis=0)
                    ok = np.roll(reached, shift, axis=0)
                else:
                    nb = np.full(phi.shape, big)
                    ok = np.zeros(phi.shape, dtype=bool)
                    src = [slice(None)] * 3
                    dst = [slice(None)] * 3
                    if shift == 1:
                        src[axis], dst[axis] = slice(0, -1), slice(1, None)
                    else:
                        src[axis], dst[axis] = slice(1, None), slice(0, -1)
                    nb[tuple(dst)] = phi[tuple(src)]
                    ok[tuple(dst)] = reached[tuple(src)]
                best = np.where(ok & (nb < best), nb, best)
        grow = ~reached & np.isfinite(best)
        phi[grow] = best[grow] + pen
    phi.setflags(write=False)
    if len(_EXT_CACHE) > 8:
        _EXT_CACHE.clear()
    _EXT_CACHE[key] = (vf, phi)
    return phi


def _move(x: float, y: float, th: float, u: int, ds: float, rho: float) -> tuple[float, float, float]:
    """Exact motion over arc length ds with steering u in {-1, 0, 1} (right, straight, left)."""
    if u == 0:
        return x + ds * math.cos(th), y + ds * math.sin(th), th
    th2 = th + u * ds / rho
    return (x + u * rho * (math.sin(th2) - math.sin(th)),
            y - u * rho * (math.cos(th2) - math.cos(th)), th2)


def cs_to_point(pose: tuple[float, float, float], target: tuple[float, float], rho: float
                ) -> tuple[float, int, float] | None:
    """The shorter CS path (turn at radius rho, then straight) from ``pose`` to the point.

    Returns (length cm, turn side +1 left / -1 right, turned angle rad), or None if the target
    lies inside both turning circles."""
    length, side, alpha = _cs_numba(pose[0], pose[1], pose[2], target[0], target[1], rho)
    if not math.isfinite(length):
        return None
    return float(length), int(side), float(alpha)


def _sample_cs(pose: tuple[float, float, float], target: tuple[float, float], rho: float,
               side: int, alpha: float, ds: float) -> np.ndarray:
    """Poses (n, 3) along the CS path every ~ds cm, ending exactly on the target."""
    x, y, th = pose
    out = []
    n_arc = max(math.ceil(rho * alpha / ds), 1) if alpha > 1e-12 else 0
    for q in range(1, n_arc + 1):
        out.append(_move(x, y, th, side, rho * alpha * q / n_arc, rho))
    if n_arc:
        x, y, th = out[-1]
    d = math.hypot(target[0] - x, target[1] - y)
    n_s = max(math.ceil(d / ds), 1)
    for q in range(1, n_s + 1):
        out.append((x + d * q / n_s * math.cos(th), y + d * q / n_s * math.sin(th), th))
    return np.array(out, dtype=float).reshape(-1, 3)


def _free_at(free: np.ndarray, h: float, pts: np.ndarray) -> bool:
    """All points (n, 2) have their 4 surrounding grid nodes free."""
    ny, nx = free.shape
    fx, fy = pts[:, 0] / h, pts[:, 1] / h
    j0, i0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    if (j0 < 0).any() or (i0 < 0).any() or (j0 + 1 >= nx).any() or (i0 + 1 >= ny).any():
        return False
    return bool((free[i0, j0] & free[i0 + 1, j0] & free[i0, j0 + 1] & free[i0 + 1, j0 + 1]).all())


def extract_path(
    vf: ValueFunction,
    start: tuple[float, float, float],
    settings: PathSettings | None = None,
    clearance: object | None = None,
) -> Path:
    """The optimal path from ``start`` = (x cm, y cm, theta rad) to ``vf.target``.

    Args:
        vf: a solved value function.
        start: start pose.
        settings: integration settings.
        clearance: optional callable ``points (n, 2) -> clearance (n,)`` cm (e.g.
            ``functools.partial(groundstation.planning.arena.clearance_at, arena)``) for the exact
            minimum clearance; without it the distance to the nearest non-free node is used.
    """
    st = settings or PathSettings()
    rho = vf.settings.rho
    ds = st.step if st.step is not None else vf.h
    tol = st.tol if st.tol is not None else vf.arrival_radius
    tgt = vf.target
    big = vf.big
    finish = st.finish_radius if st.finish_radius is not None else 2.0 * rho
    x, y, th = float(start[0]), float(start[1]), float(start[2]) % (2 * math.pi)
    v0 = float(vf.value_at(np.array([[x, y, th]]))[0])
    phi_e = extended_phi(vf)

    def integrate(ds: float, x: float, y: float, th: float, strict: bool
                  ) -> tuple[list[tuple[float, float, float]], bool]:
        poses: list[tuple[float, float, float]] = [(x, y, th)]
        reached = False
        if v0 < 0.5 * big:
            max_steps = int((st.max_length_factor * v0 + 50.0) / ds) + 1
            for _ in range(max_steps):
                d = math.hypot(tgt[0] - x, tgt[1] - y)
                if d <= tol:
                    reached = True
                    break
                if d <= finish:
                    remaining = _tricubic(phi_e, vf.h, vf.dtheta, x, y, th, big)
                    cs = cs_to_point((x, y, th), tgt, rho)
                    if cs is not None and cs[0] <= remaining + max(1.0, 0.05 * remaining):
                        seg = _sample_cs((x, y, th), tgt, rho, cs[1], cs[2], ds)
                        if _free_at(vf.free, vf.h, seg[:, :2]):
                            poses.extend((float(q[0]), float(q[1]), float(q[2])) for q in seg)
                            reached = True
                            break
                # moves whose end pose has a reached nearest node come first (the solver's own
                # state constraint); among them, the least tricubic value of the barrier-extended
                # phi. If no move of length ds qualifies, moves of ds/4 are tried; without any,
                # the least extended value (grazing an obstacle).
                best: tuple[float, float, float, float] | None = None
                best_rank = 2
                for step in (ds, 0.25 * ds):
                    for u in (0, 1, -1):  # straight first: ties go straight (singular arcs)
                        nx_, ny_, nt_ = _move(x, y, th, u, step, rho)
                        nt_ %= 2 * math.pi
                        val = _tricubic(phi_e, vf.h, vf.dtheta, nx_, ny_, nt_, big)
                        ok = _trilinear_renorm(vf.phi, vf.h, vf.dtheta, nx_, ny_, nt_, big, True)
                        rank = 0 if (ok < 0.5 * big or not strict) else 1
                        if rank < best_rank or (rank == best_rank and best is not None
                                                and val < best[0] - 1e-9):
                            best = (val, nx_, ny_, nt_)
                            best_rank = rank
                    if best_rank == 0:
                        break
                assert best is not None
                if best[0] >= 0.5 * big:
                    break
                _, x, y, th = best
                poses.append((x, y, th))
            else:
                reached = math.hypot(tgt[0] - x, tgt[1] - y) <= tol
        return poses, reached

    # Attempts, first success wins: the characteristics at step h with the solver's state
    # constraint; then the search over the same moves (finds the way whenever the follower
    # stalls: narrow gaps, concave corners); then the follower at h/4, and at h/4 on the
    # barrier alone. A success must not collide (see ``valid``).
    margin = st.margin
    if clearance is not None and callable(clearance):
        c0 = float(np.asarray(clearance(np.array([[x, y]])), dtype=float)[0])
        margin = max(0.0, min(margin, c0 - 0.5 * vf.h))

    def valid(ps: list[tuple[float, float, float]]) -> bool:
        """With ``clearance``: every point on the chords between the poses, every h/4, keeps
        a clearance above ``margin``. Without: no pose lies in a cell whose four nodes are
        all non-free (grazing the mask's rim is allowed)."""
        q = np.array(ps, dtype=float)
        if clearance is not None and callable(clearance):
            return bool(np.asarray(clearance(_dense(q, 0.25 * vf.h)), dtype=float).min() > margin)
        ny, nx = vf.free.shape
        j = np.clip(np.floor(q[:, 0] / vf.h).astype(int), 0, nx - 2)
        i = np.clip(np.floor(q[:, 1] / vf.h).astype(int), 0, ny - 2)
        f = vf.free
        return bool((f[i, j] | f[i + 1, j] | f[i, j + 1] | f[i + 1, j + 1]).all())

    poses, reached = integrate(ds, x, y, th, True)
    if v0 < 0.5 * big and not (reached and valid(poses)):
        cr, r = _clearance_raster(vf, clearance)
        found = _search(vf, phi_e, cr, r, margin if clearance is not None else 0.0,
                        (x, y, th), ds, tol, finish, st.search_weight, st.search_expansions)
        if found is not None and valid(found):
            poses, reached = found, True
        else:
            for step_, strict_ in ((0.25 * ds, True), (0.25 * ds, False)):
                poses2, reached2 = integrate(step_, x, y, th, strict_)
                if reached2 and valid(poses2):
                    poses, reached = poses2, reached2
                    break
            else:
                reached = reached and valid(poses)
    arr = np.array(poses, dtype=float)
    length = float(_arc_lengths(arr, rho).sum()) if len(arr) > 1 else 0.0
    if clearance is not None and callable(clearance):
        cl = np.asarray(clearance(arr[:, :2]), dtype=float)
        min_cl = float(cl.min()) if cl.size else math.inf
    else:
        min_cl = _grid_clearance(vf.free, vf.h, arr[:, :2])
    value, reason = _verdict(v0, reached, big, tol, clearance is not None and callable(clearance),
                             margin)
    return Path(poses=arr, length=length, value=value, min_clearance=min_cl, reached=reached,
                solver_value=v0, reason=reason)


def _verdict(v0: float, reached: bool, big: float, tol: float, exact: bool, margin: float
             ) -> tuple[float, str]:
    """The value an extraction vouches for and why the path does not reach: (value cm,
    reason). A finite value that no attempt could follow becomes ``big`` (the value function's
    state constraint lets characteristics slide along walls, so it is finite at some poses
    with no path; docs/numerics.md): a caller never sees a finite value without a path."""
    if reached:
        return v0, ""
    if not v0 < 0.5 * big:
        return big, "unreachable: the value function is not finite at the start"
    kept = f"keeping {margin:g} cm of clearance" if exact else "on the free mask"
    return big, (f"no path: the value function is {v0:.1f} cm at the start but no "
                 f"collision-free path {kept} follows it to within {tol:g} cm of the target")


def _dense(poses: np.ndarray, spacing: float) -> np.ndarray:
    """Points (m, 2) on the chords between consecutive poses (n, 3), at most ``spacing`` cm
    apart, both ends included."""
    if len(poses) < 2:
        return np.asarray(poses[:, :2], dtype=float)
    a, b = poses[:-1, :2], poses[1:, :2]
    n = np.maximum(np.ceil(np.hypot(*(b - a).T) / spacing).astype(int), 1)
    seg = np.repeat(np.arange(len(a)), n)
    t = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    pts = a[seg] + t[:, None] * (b[seg] - a[seg])
    return np.vstack([pts, poses[-1:, :2]])


_RASTER_CACHE: dict[int, tuple[ValueFunction, object, np.ndarray, float]] = {}


def _clearance_raster(vf: ValueFunction, clearance: object | None) -> tuple[np.ndarray, float]:
    """The clearance (n, m) cm at the nodes of a raster of spacing r over the value
    function's grid, and r: the ``clearance`` callable at r = h/2, or without one the
    distance to the nearest non-free node at r = h. Cached per value function and callable."""
    hit = _RASTER_CACHE.get(id(vf))
    if hit is not None and hit[0] is vf and hit[1] == clearance:
        return hit[2], hit[3]
    ny, nx = vf.free.shape
    if clearance is not None and callable(clearance):
        r = 0.5 * vf.h
        X, Y = np.meshgrid(np.arange(2 * nx - 1) * r, np.arange(2 * ny - 1) * r)
        pts = np.stack([X.ravel(), Y.ravel()], axis=1)
        cr = np.asarray(clearance(pts), dtype=float).reshape(X.shape)
    else:
        from scipy.ndimage import distance_transform_edt

        r = vf.h
        cr = np.asarray(distance_transform_edt(vf.free), dtype=float) * vf.h
    if len(_RASTER_CACHE) > 8:
        _RASTER_CACHE.clear()
    _RASTER_CACHE[id(vf)] = (vf, clearance, cr, r)
    return cr, r


def _search(vf: ValueFunction, phi_e: np.ndarray, cr: np.ndarray, r: float, margin: float,
            start: tuple[float, float, float], ds: float, tol: float, finish: float,
            weight: float, max_exp: int) -> list[tuple[float, float, float]] | None:
    """The fallback search from ``start``: the poses to the target (CS completion sampled
    every ~ds), or None if it found none within ``max_exp`` expansions."""
    _, goal, side, alpha, xs, ys, ths, parent = _search_kernel(
        phi_e, vf.h, vf.dtheta, vf.big, cr, r, margin, start[0], start[1], start[2],
        vf.target[0], vf.target[1], vf.settings.rho, ds, tol, finish, weight, max_exp)
    if goal < 0:
        return None
    chain = []
    a = int(goal)
    while a >= 0:
        chain.append(a)
        a = int(parent[a])
    chain.reverse()
    poses = [(float(xs[q]), float(ys[q]), float(ths[q])) for q in chain]
    if side != 0:
        seg = _sample_cs(poses[-1], vf.target, vf.settings.rho, int(side), float(alpha), ds)
        poses.extend((float(q[0]), float(q[1]), float(q[2])) for q in seg)
    return poses


def _arc_lengths(poses: np.ndarray, rho: float) -> np.ndarray:
    """Length of each step between consecutive poses: chord for straight steps, arc for turns
    (recovered from the chord and the heading change)."""
    chord = np.hypot(np.diff(poses[:, 0]), np.diff(poses[:, 1]))
    dth = np.abs((np.diff(poses[:, 2]) + np.pi) % (2 * np.pi) - np.pi)
    with np.errstate(invalid="ignore", divide="ignore"):
        arc = np.where(dth > 1e-12, chord * (dth / 2) / np.sin(dth / 2), chord)
    return np.asarray(arc)


def _grid_clearance(free: np.ndarray, h: float, pts: np.ndarray) -> float:
    """Distance from the points (n, 2) to the nearest non-free node, cm (brute force over
    the non-free nodes near the points' bounding box)."""
    if len(pts) == 0:
        return math.inf
    ny, nx = free.shape
    lo = np.maximum(np.floor(pts.min(axis=0) / h).astype(int) - 20, 0)
    hi = np.minimum(np.ceil(pts.max(axis=0) / h).astype(int) + 20, [nx - 1, ny - 1])
    sub = ~free[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    ii, jj = np.nonzero(sub)
    if ii.size == 0:
        return 20.0 * h
    ox = (jj + lo[0]) * h
    oy = (ii + lo[1]) * h
    best = math.inf
    for q in range(0, len(pts), 256):
        p = pts[q:q + 256]
        d2 = (p[:, 0:1] - ox[None]) ** 2 + (p[:, 1:2] - oy[None]) ** 2
        best = min(best, float(np.sqrt(d2.min())))
    return best


# -- the search fallback -------------------------------------------------------------------
#
# Following the characteristics can stall where the value function is finite but the
# interpolated value misleads the follower (a gap of one or two nodes, the rim of a concave
# corner). Then a best-first search over the same moves finds the path: states are poses,
# children the three exact moves of length ds, the order g + w phi (phi the barrier-extended
# value, trilinear), each (x, y, theta) cell of (ds/2, ds/2, dtheta/2) expanded once, every
# move checked against a lower bound of the exact clearance. With a good phi it expands
# little more than the optimal path; where phi misleads it backs up and tries the next best.


@njit(cache=True)
def _lower_clearance(cr, r, x, y):
    """A lower bound of the clearance at (x, y) from its values ``cr`` (n, m) at the nodes of
    a raster of spacing ``r``: clearance is 1-Lipschitz, so it is at least the value at a
    corner of the point's cell less the distance to that corner (the best corner counts).
    -1 outside the raster."""
    fx = x / r
    fy = y / r
    if fx < 0.0 or fy < 0.0 or fx > cr.shape[1] - 1 or fy > cr.shape[0] - 1:
        return -1.0
    j = min(int(fx), cr.shape[1] - 2)
    i = min(int(fy), cr.shape[0] - 2)
    best = -1.0
    for di in range(2):
        for dj in range(2):
            c = cr[i + di, j + dj] - r * math.hypot(fx - (j + dj), fy - (i + di))
            if c > best:
                best = c
    return best


@njit(cache=True)
def _arc_point(x, y, th, u, s, rho):
    """Pose after arc length s with steering u in {-1, 0, 1} (numba twin of _move)."""
    if u == 0:
        return x + s * math.cos(th), y + s * math.sin(th), th
    t2 = th + u * s / rho
    return (x + u * rho * (math.sin(t2) - math.sin(th)),
            y - u * rho * (math.cos(t2) - math.cos(th)), t2)


@njit(cache=True)
def _clear_move(cr, r, margin, x, y, th, u, length, rho):
    """Whether the move (u, length) from the pose keeps the clearance lower bound above
    ``margin`` + the Lipschitz allowance between its samples (spaced <= r / 2)."""
    n = max(math.ceil(length / (0.5 * r)), 1)
    step = length / n
    for q in range(1, n + 1):
        px, py, _ = _arc_point(x, y, th, u, step * q, rho)
        if _lower_clearance(cr, r, px, py) <= margin + 0.5 * step:
            return False
    return True


@njit(cache=True)
def _cs_numba(x, y, th, tx, ty, rho):
    """The shorter CS path of :func:`cs_to_point` (which calls it): (length, side, alpha),
    length inf if the target lies inside both turning circles."""
    dx = tx - x
    dy = ty - y
    lx = math.cos(th) * dx + math.sin(th) * dy
    ly = -math.sin(th) * dx + math.cos(th) * dy
    best_len = math.inf
    best_side = 0
    best_alpha = 0.0
    for side in (1, -1):
        yy = side * ly
        dc = math.hypot(lx, yy - rho)
        if dc < rho:
            continue
        straight = math.sqrt(max(dc * dc - rho * rho, 0.0))
        psi = math.atan2(yy - rho, lx) - math.acos(min(rho / dc, 1.0))
        alpha = (psi + math.pi / 2) % (2 * math.pi)
        length = rho * alpha + straight
        if length < best_len:
            best_len = length
            best_side = side
            best_alpha = alpha
    return best_len, best_side, best_alpha


@njit(cache=True)
def _search_kernel(phi_e, h, dth, big, cr, r, margin, sx, sy, sth, tx, ty, rho, ds, tol,
                   finish, weight, max_exp):
    """Best-first search (see the section comment). Returns (n_nodes, goal_index, cs_side,
    cs_alpha, xs, ys, ths, parent): the tree's poses, the goal node (-1 if none) and the CS
    completion from it (side 0 = none, the goal lies within ``tol``)."""
    two_pi = 2.0 * math.pi
    ntheta = phi_e.shape[0]
    cell = 0.5 * ds
    ncx = int(phi_e.shape[2] * h / cell) + 2
    ncy = int(phi_e.shape[1] * h / cell) + 2
    nct = 2 * ntheta
    closed = np.zeros((nct, ncy, ncx), dtype=np.bool_)
    cap = 3 * max_exp + 1
    xs = np.empty(cap)
    ys = np.empty(cap)
    ths = np.empty(cap)
    gs = np.empty(cap)
    parent = np.empty(cap, dtype=np.int64)
    xs[0] = sx
    ys[0] = sy
    ths[0] = sth % two_pi
    gs[0] = 0.0
    parent[0] = -1
    n = 1
    heap = [(0.0, 0)]
    expanded = 0
    while len(heap) > 0 and expanded < max_exp:
        _, a = heapq.heappop(heap)
        x = xs[a]
        y = ys[a]
        th = ths[a]
        ci = int(y / cell)
        cj = int(x / cell)
        ck = int(th / (0.5 * dth)) % nct
        if ci < 0 or cj < 0 or ci >= ncy or cj >= ncx or closed[ck, ci, cj]:
            continue
        closed[ck, ci, cj] = True
        expanded += 1
        d = math.hypot(tx - x, ty - y)
        if d <= tol:
            return n, a, 0, 0.0, xs, ys, ths, parent
        if d <= finish:
            rem = _trilinear_renorm(phi_e, h, dth, x, y, th, big, False)
            cl, side, alpha = _cs_numba(x, y, th, tx, ty, rho)
            if cl < math.inf and cl <= rem + max(1.0, 0.05 * rem):
                ok = True
                if alpha > 1e-12 and not _clear_move(cr, r, margin, x, y, th, side,
                                                     rho * alpha, rho):
                    ok = False
                if ok:
                    ax, ay, at = _arc_point(x, y, th, side, rho * alpha, rho)
                    dd = math.hypot(tx - ax, ty - ay)
                    if dd > 1e-9 and not _clear_move(cr, r, margin, ax, ay, at, 0, dd, rho):
                        ok = False
                if ok:
                    return n, a, side, alpha, xs, ys, ths, parent
        for u in (0, 1, -1):
            if not _clear_move(cr, r, margin, x, y, th, u, ds, rho):
                continue
            nx_, ny_, nt_ = _arc_point(x, y, th, u, ds, rho)
            nt_ %= two_pi
            hv = _trilinear_renorm(phi_e, h, dth, nx_, ny_, nt_, big, False)
            g = gs[a] + ds
            xs[n] = nx_
            ys[n] = ny_
            ths[n] = nt_
            gs[n] = g
            parent[n] = a
            heapq.heappush(heap, (g + weight * hv, n))
            n += 1
    return n, -1, 0, 0.0, xs, ys, ths, parent


# -- the Reeds-Shepp car ---------------------------------------------------------------------
#
# With ``vf.gears`` (a value function solved with ``HJSettings(reverse=True)``) the state is
# the pose and the gear the car drives in. Every step compares the three moves of ds in the
# present gear (cost ds) and in the other one (cost ds + the switch cost) by the step's cost
# plus that gear's interpolated value at the move's end, the same rule as (16) with the
# minimum taken over the sign of the speed too; ties keep the gear and go straight. Moves
# whose end has an unreached nearest node (the solver's state constraint) are not taken.
# Within 2 rho of the target the exact CS to the point in the present gear (forward, or
# backwards: the forward CS of the flipped heading) ends the path when it is free and not
# longer than the remaining value (+5 %).


@njit(cache=True)
def _gear_value(gears, g, h, dth, x, y, th, big):
    """Value in gear ``g`` (0 forward, 1 reverse) at a pose: tricubic, trilinear near
    unreached nodes, ``big`` if the node nearest to the pose is unreached."""
    phi = gears[g]
    if _trilinear_renorm(phi, h, dth, x, y, th, big, True) >= 0.5 * big:
        return big
    v = _tricubic(phi, h, dth, x, y, th, big)
    if v >= 0.5 * big:
        return _trilinear_renorm(phi, h, dth, x, y, th, big, False)
    return v


@njit(cache=True)
def _rs_follow(gears, h, dth, big, free, sx, sy, sth, tx, ty, rho, ds, tol, finish, cost,
               max_steps):
    """The Reeds-Shepp follower (see the section comment). Returns (poses (n, 3), gears
    (n,) of the move arriving at each pose (+1 forward, -1 reverse; the first repeats the
    first move's), reached, cs_side, cs_alpha, cs_gear): when cs_side != 0 the CS
    completion from the last pose (in gear cs_gear) is still to be appended."""
    two_pi = 2.0 * math.pi
    xs = np.empty(max_steps + 1)
    ys = np.empty(max_steps + 1)
    ts = np.empty(max_steps + 1)
    gs = np.empty(max_steps + 1, dtype=np.int64)
    x = sx
    y = sy
    th = sth % two_pi
    v_f = _gear_value(gears, 0, h, dth, x, y, th, big)
    v_b = _gear_value(gears, 1, h, dth, x, y, th, big)
    g = 0 if v_f <= v_b else 1
    xs[0] = x
    ys[0] = y
    ts[0] = th
    gs[0] = 1 - 2 * g
    n = 1
    for _ in range(max_steps):
        d = math.hypot(tx - x, ty - y)
        if d <= tol:
            return xs[:n], ys[:n], ts[:n], gs[:n], True, 0, 0.0, 0
        if d <= finish:
            rem = _gear_value(gears, g, h, dth, x, y, th, big)
            hd = th if g == 0 else th + math.pi
            cl, side, alpha = _cs_numba(x, y, hd, tx, ty, rho)
            if cl < math.inf and cl <= rem + max(1.0, 0.05 * rem):
                ok = True
                m = max(int(math.ceil(cl / (0.25 * h))), 1)  # noqa: RUF046 (numba)
                for q in range(1, m + 1):
                    s = cl * q / m
                    if s <= rho * alpha:
                        px, py, _ = _arc_point(x, y, hd, side, s, rho)
                    else:
                        ax, ay, at = _arc_point(x, y, hd, side, rho * alpha, rho)
                        px = ax + (s - rho * alpha) * math.cos(at)
                        py = ay + (s - rho * alpha) * math.sin(at)
                    fx = px / h
                    fy = py / h
                    j0 = int(fx)
                    i0 = int(fy)
                    if (fx < 0.0 or fy < 0.0 or j0 + 1 >= free.shape[1]
                            or i0 + 1 >= free.shape[0]):
                        ok = False
                        break
                    if not (free[i0, j0] and free[i0 + 1, j0] and free[i0, j0 + 1]
                            and free[i0 + 1, j0 + 1]):
                        ok = False
                        break
                if ok:
                    return xs[:n], ys[:n], ts[:n], gs[:n], True, side, alpha, 1 - 2 * g
        best = big
        bx = 0.0
        by = 0.0
        bt = 0.0
        bg = -1
        for gg in (g, 1 - g):
            sgn = 1.0 if gg == 0 else -1.0
            for u in (0, 1, -1):
                nx_, ny_, nt_ = _arc_point(x, y, th, u, sgn * ds, rho)
                nt_ %= two_pi
                val = _gear_value(gears, gg, h, dth, nx_, ny_, nt_, big)
                if val >= 0.5 * big:
                    continue
                c = ds + val + (cost if gg != g else 0.0)
                if c < best - 1e-9:
                    best = c
                    bx = nx_
                    by = ny_
                    bt = nt_
                    bg = gg
        if bg < 0:
            break
        x = bx
        y = by
        th = bt
        g = bg
        xs[n] = x
        ys[n] = y
        ts[n] = th
        gs[n] = 1 - 2 * g
        n += 1
    return xs[:n], ys[:n], ts[:n], gs[:n], False, 0, 0.0, 0


def _search_rs(vf: ValueFunction, cr: np.ndarray, r: float, margin: float,
               start: tuple[float, float, float], ds: float, tol: float, finish: float,
               weight: float, max_exp: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The Reeds-Shepp fallback search from ``start`` (best-first in ``g + weight * phi``
    over (pose, gear): ``g`` the length driven plus ``switch_cost`` per change of direction,
    ``phi`` that gear's barrier-extended value (:func:`extended_phi`) at the move's end; the
    three moves of ``ds`` in either gear,
    each checked against the clearance raster ``cr`` (spacing ``r``) with ``margin``; each
    (gear, x, y, theta) cell of (h/2, h/2, dtheta/2) expanded once; the CS to the point,
    in either gear, tried within ``finish`` of the target). Returns (poses (n, 3),
    directions (n,)) or None if nothing arrives within ``max_exp`` expansions."""
    import dataclasses
    import heapq

    assert vf.gears is not None
    # each gear's value with the barrier of extended_phi: a start or a move a little inside
    # the unreached rim (the car closer to a wall than the inflation) still has a value, and
    # the value rises steeply into the unreachable region
    gears = np.stack([extended_phi(dataclasses.replace(vf, phi=vf.gears[q], gears=None))
                      for q in (0, 1)])
    h, dth, big = vf.h, vf.dtheta, vf.big
    rho = vf.settings.rho
    cost = float(vf.settings.switch_cost)
    tx, ty = vf.target
    two_pi = 2.0 * math.pi
    xs: list[float] = [float(start[0])]
    ys: list[float] = [float(start[1])]
    ts: list[float] = [float(start[2]) % two_pi]
    gs: list[int] = []
    par: list[int] = [-1]
    gc: list[float] = [0.0]
    v0 = [_gear_value(gears, q, h, dth, xs[0], ys[0], ts[0], big) for q in (0, 1)]
    g0 = 0 if v0[0] <= v0[1] else 1
    gs.append(g0)
    heap: list[tuple[float, int]] = [(weight * min(v0), 0)]
    # the start may stand in either gear: its twin costs nothing
    xs.append(xs[0])
    ys.append(ys[0])
    ts.append(ts[0])
    gs.append(1 - g0)
    par.append(-1)
    gc.append(0.0)
    heap.append((weight * v0[1 - g0], 1))
    heapq.heapify(heap)
    closed: set[tuple[int, int, int, int]] = set()
    cell, cth = 0.5 * h, 0.5 * dth
    goal = -1
    finish_cs: tuple[int, int, float, int] | None = None
    expanded = 0
    while heap and expanded < max_exp:
        _, a = heapq.heappop(heap)
        x, y, th, g = xs[a], ys[a], ts[a], gs[a]
        key = (g, int(x // cell), int(y // cell), int(th // cth))
        if key in closed:
            continue
        closed.add(key)
        expanded += 1
        d = math.hypot(tx - x, ty - y)
        if d <= tol:
            goal = a
            break
        if d <= finish:
            hd = th if g == 0 else th + math.pi
            cl, side, alpha = _cs_numba(x, y, hd, tx, ty, rho)
            if cl < math.inf:
                ax, ay, at = _arc_point(x, y, hd, side, rho * alpha, rho)
                if (alpha <= 0.0 or _clear_move(cr, r, margin, x, y, hd, side, rho * alpha, rho)) \
                        and (cl - rho * alpha <= 0.0
                             or _clear_move(cr, r, margin, ax, ay, at, 0, cl - rho * alpha, rho)):
                    goal, finish_cs = a, (a, int(side), float(alpha), 1 - 2 * g)
                    break
        for gg in (g, 1 - g):
            sgn = 1.0 if gg == 0 else -1.0
            extra = ds + (cost if gg != g else 0.0)
            for u in (0, 1, -1):
                if gg == 0:
                    ok = _clear_move(cr, r, margin, x, y, th, u, ds, rho)
                else:
                    ok = _clear_move(cr, r, margin, x, y, th + math.pi, -u, ds, rho)
                if not ok:
                    continue
                nx_, ny_, nt_ = _arc_point(x, y, th, u, sgn * ds, rho)
                nt_ %= two_pi
                val = _gear_value(gears, gg, h, dth, nx_, ny_, nt_, big)
                if val >= 0.5 * big:
                    continue
                nk = (gg, int(nx_ // cell), int(ny_ // cell), int(nt_ // cth))
                if nk in closed:
                    continue
                xs.append(nx_)
                ys.append(ny_)
                ts.append(nt_)
                gs.append(gg)
                par.append(a)
                gc.append(gc[a] + extra)
                heapq.heappush(heap, (gc[-1] + weight * val, len(xs) - 1))
    if goal < 0:
        return None
    chain = []
    q = goal
    while q >= 0:
        chain.append(q)
        q = par[q]
    chain.reverse()
    poses = np.array([[xs[q], ys[q], ts[q]] for q in chain])
    dirs = np.array([1 - 2 * gs[q] for q in chain], dtype=np.int64)
    if len(dirs) > 1:
        dirs[0] = dirs[1]
    if finish_cs is not None:
        _, side, alpha, direction = finish_cs
        p = poses[-1]
        flip = math.pi if direction < 0 else 0.0
        seg = _sample_cs((float(p[0]), float(p[1]), float(p[2]) + flip), vf.target, rho,
                         side, alpha, ds)
        seg[:, 2] = (seg[:, 2] - flip) % two_pi
        if len(poses) == 1:
            dirs[0] = direction
        poses = np.vstack([poses, seg])
        dirs = np.concatenate([dirs, np.full(len(seg), direction, dtype=np.int64)])
    return poses, dirs


def extract_path_rs(
    vf: ValueFunction,
    start: tuple[float, float, float],
    settings: PathSettings | None = None,
    clearance: object | None = None,
) -> Path:
    """The optimal path of the Reeds-Shepp car (``vf.gears`` required) from ``start`` to
    ``vf.target``: :class:`Path` with ``directions`` (+1 forward, -1 reverse per pose, the
    gear of the move arriving there). ``reached`` requires the clearance ``settings.margin``
    along the chords every h/4 when ``clearance`` is given (as :func:`extract_path`)."""
    if vf.gears is None:
        raise ValueError("extract_path_rs needs a value function solved with reverse=True")
    st = settings or PathSettings()
    rho = vf.settings.rho
    ds = st.step if st.step is not None else vf.h
    tol = st.tol if st.tol is not None else vf.arrival_radius
    finish = st.finish_radius if st.finish_radius is not None else 2.0 * rho
    x, y, th = float(start[0]), float(start[1]), float(start[2]) % (2 * math.pi)
    v0 = float(vf.value_at(np.array([[x, y, th]]))[0])
    if not v0 < 0.5 * vf.big:    # next to unreached nodes: the interpolation renormalized
        v0 = min(float(_gear_value(vf.gears, q, vf.h, vf.dtheta, x, y, th, vf.big))
                 for q in (0, 1))
    max_steps = int((st.max_length_factor * min(v0, 1e4) + 50.0) / ds) + 1
    xs, ys, ts, gs, reached, side, alpha, cs_gear = _rs_follow(
        vf.gears, vf.h, vf.dtheta, vf.big, np.ascontiguousarray(vf.free), x, y, th,
        vf.target[0], vf.target[1], rho, ds, tol, finish, float(vf.settings.switch_cost),
        max_steps if v0 < 0.5 * vf.big else 0)
    poses = np.stack([xs, ys, ts], axis=1)
    dirs = np.asarray(gs, dtype=np.int64)
    if len(dirs) > 1:
        dirs[0] = dirs[1]
    if side != 0:
        p = poses[-1]
        flip = math.pi if cs_gear < 0 else 0.0
        seg = _sample_cs((float(p[0]), float(p[1]), float(p[2]) + flip), vf.target, rho,
                         int(side), float(alpha), ds)
        seg[:, 2] = (seg[:, 2] - flip) % (2 * math.pi)
        poses = np.vstack([poses, seg])
        dirs = np.concatenate([dirs, np.full(len(seg), int(cs_gear))])
        if len(dirs) == len(seg) + 1:
            dirs[0] = int(cs_gear)
    margin = st.margin
    if clearance is not None and callable(clearance):
        c0 = float(np.asarray(clearance(np.array([[x, y]])), dtype=float)[0])
        margin = max(0.0, min(margin, c0 - 0.5 * vf.h))
    if reached and clearance is not None and callable(clearance):
        reached = bool(np.asarray(clearance(_dense(poses, 0.25 * vf.h)), dtype=float).min()
                       > margin)
    length = float(_arc_lengths(poses, rho).sum()) if len(poses) > 1 else 0.0
    cost = float(vf.settings.switch_cost)
    switches = int(np.count_nonzero(np.diff(dirs))) if len(dirs) > 1 else 0
    known = v0 < 0.5 * vf.big
    if not reached or (known and length + cost * switches > 1.25 * v0 + 2.0 * cost + 2.0):
        # the greedy follower stalled (or dithered between the gears, where the value lets
        # a characteristic slide past a corner), or the start lies next to unreached nodes
        # (a car closer to a wall than the planner's inflation): the best-first search over
        # the same moves (a short one from such a start)
        cr, r = _clearance_raster(vf, clearance)
        found = _search_rs(vf, cr, r, margin if clearance is not None else 0.5 * vf.h,
                           (x, y, th), max(ds, vf.h), tol, finish, st.search_weight,
                           min(st.search_expansions, 50_000 if known else 5_000))
        if found is not None:
            poses, dirs = found
            reached = True
            length = float(_arc_lengths(poses, rho).sum()) if len(poses) > 1 else 0.0
    if clearance is not None and callable(clearance):
        cl = np.asarray(clearance(poses[:, :2]), dtype=float)
        min_cl = float(cl.min()) if cl.size else math.inf
    else:
        min_cl = _grid_clearance(vf.free, vf.h, poses[:, :2])
    value, reason = _verdict(v0, reached, vf.big, tol, clearance is not None and callable(clearance),
                             margin)
    return Path(poses=poses, length=length, value=value, min_clearance=min_cl, reached=reached,
                directions=dirs, solver_value=v0, reason=reason)
