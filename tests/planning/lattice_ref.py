"""Independent brute-force reference for obstacle arenas: a fine lattice search over arcs and
segments (Dijkstra/A* in continuous pose with a fine closed-cell lattice, "hybrid A*").

From the start pose, every expansion drives one primitive of length ``step``: a left arc, a
right arc (radius rho) or a straight segment, each exactly, collision-checked every 0.1 cm on
a fine raster of the exact clearance. Each lattice cell (``cell`` cm, ``nth`` headings) is
expanded once, by its cheapest arrival. Near the target, the exact CS shot to the point is
tried (collision-checked the same way). The search is A* with the Euclidean heuristic and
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
    if u == 0:
        return x + s * math.cos(th), y + s * math.sin(th), th
    th2 = th + u * s / rho
    return x + u * rho * (math.sin(th2) - math.sin(th)), y - u * rho * (math.cos(th2) - math.cos(th)), th2


@njit(cache=True)
def _cs_shot(x, y, th, tx, ty, rho, clear, res, margin):
    """Length of the shorter collision-free CS path to the point, or inf."""
    dx = tx - x
    dy = ty - y
    lx = math.cos(th) * dx + math.sin(th) * dy
    ly = -math.sin(th) * dx + math.cos(th) * dy
    best = np.inf
    for side in (1, -1):
        yy = side * ly
        dc = math.hypot(lx, yy - rho)
        if dc < rho:
            continue
        straight = math.sqrt(max(dc * dc - rho * rho, 0.0))
        psi = math.atan2(yy - rho, lx) - math.acos(min(rho / dc, 1.0))
        alpha = (psi + math.pi / 2) % (2 * math.pi)
        length = rho * alpha + straight
        if length >= best:
            continue
        ok = True
        n_arc = int(rho * alpha / 0.1) + 1
        px, py, pt = x, y, th
        for q in range(1, n_arc + 1):
            px, py, pt = _move(x, y, th, side, rho * alpha * q / n_arc, rho)
            if not _ok(clear, res, margin, px, py):
                ok = False
                break
        if ok:
            n_s = int(straight / 0.1) + 1
            for q in range(1, n_s + 1):
                sx = px + straight * q / n_s * math.cos(pt)
                sy = py + straight * q / n_s * math.sin(pt)
                if not _ok(clear, res, margin, sx, sy):
                    ok = False
                    break
        if ok:
            best = length
    return best


@njit(cache=True)
def _search(sx, sy, sth, tx, ty, rho, clear, res, margin, step, cell, nth, shot_r, max_exp):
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
        for u in (-1, 0, 1):
            ok = True
            for q in range(1, nsub + 1):
                px, py, _pt = _move(x, y, th, u, step * q / nsub, rho)
                if not _ok(clear, res, margin, px, py):
                    ok = False
                    break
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
                   shot_r: float = 40.0, max_exp: int = 6_000_000) -> float:
    """Shortest forward path length (cm) found from ``start`` (x, y, theta rad) to the point
    ``target`` keeping clearance > ``margin`` cm; inf if none."""
    if clear is None:
        clear = clearance_raster(arena, res)
    best, _ = _search(float(start[0]), float(start[1]), float(start[2]), float(target[0]),
                      float(target[1]), float(rho), clear, float(res), float(margin),
                      float(step), float(cell), int(nth), float(shot_r), int(max_exp))
    return float(best)
