"""Render the printed floor: solve (1) on the arena and map u to gray (lightest = strongest).

``render_floor`` is pure (arrays in, arrays out); :func:`groundstation.io.floorfile.
write_floor_files` writes the image and its ``floor.toml``.

The u <-> gray map is :func:`calibration.floormap.choose_log_map`: gray linear in log u,
black at the 5 % quantile of u over the free floor, and the sensor's saturation gray 185 at
the mean of u on a circle of ``ring_cm`` (5 cm) around the source; see ``docs/numerics.md``.
Obstacles are drawn as light-gray contours just inside their boundary (the paper's Fig. 1);
their interiors and the walls print black (u = 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calibration.floormap import FloorMap, choose_log_map
from groundstation.planning.arena import Arena, free_mask, obstacle_distance
from groundstation.planning.poisson import PoissonSolver, sample

__all__ = ["FloorImage", "FloorSettings", "render_floor"]


@dataclass(frozen=True)
class FloorSettings:
    """Rendering settings.

    Attributes:
        px_per_cm: image resolution (default 10 px/cm: 1400 x 1400 for the 140 cm floor).
        h: Poisson grid spacing, cm.
        ring_cm: distance from the source printed at ``gray_ring``.
        gray_ring: gray at ``ring_cm`` (the sensor saturates above ~185).
        lo_quantile: fraction of the free floor printed black.
        contour_gray: gray of the obstacle contours.
        contour_cm: width of the contours (drawn inside the obstacles), cm.
    """

    px_per_cm: float = 10.0
    h: float = 0.25
    ring_cm: float = 5.0
    gray_ring: float = 185.0
    lo_quantile: float = 0.05
    contour_gray: int = 200
    contour_cm: float = 0.4


@dataclass(frozen=True)
class FloorImage:
    """A rendered floor.

    Attributes:
        gray: (rows, cols) uint8, row 0 at y = H.
        u: (rows, cols) float, the signal at the pixel centres (0 off the free region).
        map: the u <-> gray map.
        size: (width, height) cm.
    """

    gray: np.ndarray
    u: np.ndarray
    map: FloorMap
    size: tuple[float, float]


def render_floor(arena: Arena, source: tuple[float, float], strength: float = 1.0,
                 settings: FloorSettings | None = None,
                 sources: Sequence[tuple[float, float, float]] | None = None) -> FloorImage:
    """Solve (1) for the source and render the floor image (see the module docstring).

    ``sources`` (x, y, c) instead of ``source``/``strength``: several sources at once; the
    signal is linear in them, so u is the sum of their solutions, and the print map's ring
    (``gray_ring`` at ``ring_cm``) is around the strongest.

    Raises ValueError if a source is not in the free region.
    """
    st = settings or FloorSettings()
    free = free_mask(arena, st.h)
    solver = PoissonSolver(free, st.h)
    srcs = list(sources) if sources else [(source[0], source[1], strength)]
    u_grid = np.sum([solver.solve((x, y), c) for x, y, c in srcs], axis=0)
    strongest = max(srcs, key=lambda t: t[2])
    source = (strongest[0], strongest[1])
    W, H = arena.size
    cols = max(round(W * st.px_per_cm), 1)
    rows = max(round(H * st.px_per_cm), 1)
    xc = (np.arange(cols) + 0.5) * (W / cols)
    yc = H - (np.arange(rows) + 0.5) * (H / rows)
    X, Y = np.meshgrid(xc, yc)
    pts = np.stack([X.ravel(), Y.ravel()], axis=1)
    u = np.maximum(sample(u_grid, st.h, pts).reshape(rows, cols), 0.0)
    dist = obstacle_distance(arena, X, Y)
    inside = dist <= 0.0
    walls = (X <= 0) | (Y <= 0) | (X >= W) | (Y >= H)
    u[inside | walls] = 0.0
    ang = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    ring = np.stack([source[0] + st.ring_cm * np.cos(ang), source[1] + st.ring_cm * np.sin(ang)], 1)
    u_ring = float(np.mean(sample(u_grid, st.h, ring)))
    fmap = choose_log_map(u_grid[free], u_ring, gray_ring=st.gray_ring, lo_quantile=st.lo_quantile)
    gray = np.rint(fmap.gray_from_u(u)).astype(np.uint8)
    # contours: the obstacle pixels that have a non-obstacle pixel within contour_cm
    band = max(math.ceil(st.contour_cm * st.px_per_cm), 1)
    near_out = np.zeros_like(inside)
    outside = ~inside
    for di in range(-band, band + 1):
        for dj in range(-band, band + 1):
            if di * di + dj * dj > band * band:
                continue
            near_out |= np.roll(np.roll(outside, di, axis=0), dj, axis=1)
    contour = inside & near_out
    gray[contour] = np.uint8(st.contour_gray)
    return FloorImage(gray=gray, u=u, map=fmap, size=(float(W), float(H)))
