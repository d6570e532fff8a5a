"""Independent brute-force reference for obstacle arenas: a fine lattice search over arcs and
segments (Dijkstra/A* in continuous pose with a fine closed-cell lattice, "hybrid A*").

From the start pose, every expansion drives one primitive of length ``step``: a left arc, a
right arc (radius rho) or a straight segment, each exactly, collision-checked every 0.1 cm on
a fine raster of the exact clearance. Each lattice cell (``cell`` cm, ``nth`` headings) is
expanded once, by its cheapest arrival. Near the target, the exact CS shot to the point is
tried (collision-checked the same way), derived here from the tangent construction in world
coordinates. With a tolerance ``tol`` > 0, a path also ends where any of its collision-checked
samples comes within ``tol`` of the target (the solver's target disk). The search is A* with
the Euclidean heuristic and
stops when the cheapest open f exceeds the best complete path: the result is a feasible path
length, an upper bound that approaches the optimum as the lattice is refined. Shares no code
with groundstation.planning.hj or groundstation.planning.paths.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numba import njit

from groundstation.planning.arena import Arena, clearance_at


def clearance_raster(arena: Arena, res: float) -> np.ndarray:
    """Exact clearance (cm) at the nodes of a grid of spacing ``res``: (ny, nx)."""
    nx = int(arena.width / res) + 1
    ny = int(arena.height / res) + 1
    X, Y = np.meshgrid(np.arange(nx) * res, np.arange(ny) * res)
    return clearance_at(arena, np.stack([X.ravel(), Y.ravel()], 1)).reshape(ny, nx)


@njit(cache=True)
def _ok(clear, res, margin, x, y):
    j = int(x / res + 0.5)
    i = int(y / res + 0.5)
    if i < 0 or j < 0 or i >= clear.shape[0] or j >= clear.shape[1]:
        return False
    # nearest raster node, made conservative by half a raster diagonal
    return clear[i, j] > margin + 0.71 * res


@njit(cache=True)
def _move(x, y, th, u, s, rho):
    """Drive ``s`` cm with steering ``u`` (-1 right, 0 straight, +1 left): a rotation of the
    car's position about its turning centre (straight: a translation)."""
    if u == 0:
        return x + s * math.cos(th), y + s * math.sin(th), th
    cx = x - u * rho * math.sin(th)          # the centre lies rho to the side the car turns
    cy = y + u * rho * math.cos(th)
    phi = math.atan2(y - cy, x - cx) + u * s / rho
    return cx + rho * math.cos(phi), cy + rho * math.sin(phi), th + u * s / rho


@njit(cache=True)
def _cs_shot(x, y, th, tx, ty, rho, clear, res, margin):
    """Length of the shorter collision-free CS path (turn at radius rho, then straight) to the
    point, or inf.

    Derived here in world coordinates from the tangent construction: for each side the
    turning circle's centre C, the two points P where a line from the target touches the
    circle (angles atan2(T - C) +- acos(rho / |T - C|) about C), and of these the one where
    the car, going round the circle in its turning sense, heads towards the target.
    """
    best = np.inf
    for u in (1, -1):
        cx = x - u * rho * math.sin(th)
        cy = y + u * rho * math.cos(th)
        d = math.hypot(tx - cx, ty - cy)
        if d < rho:
            continue
        beta = math.acos(min(rho / d, 1.0))
        to_t = math.atan2(ty - cy, tx - cx)
        phi0 = math.atan2(y - cy, x - cx)
        for sgn in (1.0, -1.0):
            phi = to_t + sgn * beta
            px = cx + rho * math.cos(phi)
            py = cy + rho * math.sin(phi)
            # heading on the circle at P in the turning sense: the radius turned by u * 90 deg
            hx = -u * math.sin(phi)
            hy = u * math.cos(phi)
            if (tx - px) * hx + (ty - py) * hy < -1e-9:
                continue
            turned = (u * (phi - phi0)) % (2 * math.pi)
            if turned > 2 * math.pi - 1e-9:
                turned = 0.0
            straight = math.hypot(tx - px, ty - py)
            length = rho * turned + straight
            if length >= best:
                continue
            ok = True
            n_arc = int(rho * turned / 0.1) + 1
            for q in range(1, n_arc + 1):
                a = phi0 + u * turned * q / n_arc
                if not _ok(clear, res, margin, cx + rho * math.cos(a), cy + rho * math.sin(a)):
                    ok = False
                    break
            if ok:
                n_s = int(straight / 0.1) + 1
                for q in range(1, n_s + 1):
                    f = q / n_s
                    if not _ok(clear, res, margin, px + f * (tx - px), py + f * (ty - py)):
                        ok = False
                        break
            if ok:
                best = length
    return best


@njit(cache=True)
def _search(sx, sy, sth, tx, ty, rho, clear, res, margin, step, cell, nth, shot_r, max_exp,
            tol):
    ny = int(clear.shape[0] * res / cell) + 2
    nx = int(clear.shape[1] * res / cell) + 2
    closed = np.zeros((nth, ny, nx), dtype=np.bool_)
    heap = [(math.hypot(tx - sx, ty - sy), 0.0, sx, sy, sth)]
    best = np.inf
    n_exp = 0
    nsub = max(int(step / 0.1), 1)
    while len(heap) > 0 and n_exp < max_exp:
        f, g, x, y, th = heapq.heappop(heap)
        if f >= best:
            break
        k = int((th % (2 * math.pi)) / (2 * math.pi) * nth + 0.5) % nth
        i = int(y / cell + 0.5)
        j = int(x / cell + 0.5)
        if closed[k, i, j]:
            continue
        closed[k, i, j] = True
        n_exp += 1
        d = math.hypot(tx - x, ty - y)
        if d <= shot_r:
            c = _cs_shot(x, y, th, tx, ty, rho, clear, res, margin)
            if g + c < best:
                best = g + c
        if d <= tol and g < best:
            best = g
        for u in (-1, 0, 1):
            ok = True
            for q in range(1, nsub + 1):
                px, py, _pt = _move(x, y, th, u, step * q / nsub, rho)
                if not _ok(clear, res, margin, px, py):
                    ok = False
                    break
                if math.hypot(tx - px, ty - py) <= tol and g + step * q / nsub < best:
                    best = g + step * q / nsub
            if not ok:
                continue
            nx2, ny2, nt2 = _move(x, y, th, u, step, rho)
            nt2 = nt2 % (2 * math.pi)
            k2 = int(nt2 / (2 * math.pi) * nth + 0.5) % nth
            i2 = int(ny2 / cell + 0.5)
            j2 = int(nx2 / cell + 0.5)
            if closed[k2, i2, j2]:
                continue
            g2 = g + step
            heapq.heappush(heap, (g2 + math.hypot(tx - nx2, ty - ny2), g2, nx2, ny2, nt2))
    return best, n_exp


def lattice_length(arena: Arena, start: tuple[float, float, float], target: tuple[float, float],
                   rho: float, margin: float, *, clear: np.ndarray | None = None,
                   res: float = 0.25, step: float = 0.5, cell: float = 0.5, nth: int = 144,
                   shot_r: float = 40.0, max_exp: int = 6_000_000, tol: float = 0.0) -> float:
    """Shortest forward path length (cm) found from ``start`` (x, y, theta rad) to the point
    ``target`` (or to within ``tol`` cm of it) keeping clearance > ``margin`` cm; inf if
    none."""
    if clear is None:
        clear = clearance_raster(arena, res)
    best, _ = _search(float(start[0]), float(start[1]), float(start[2]), float(target[0]),
                      float(target[1]), float(rho), clear, float(res), float(margin),
                      float(step), float(cell), int(nth), float(shot_r), int(max_exp),
                      float(tol))
    return float(best)
