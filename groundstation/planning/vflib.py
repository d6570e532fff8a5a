"""Value-function library: the paper's mode of precomputing phi for a lattice of targets.

The paper precomputes the value function (13)-(14) for targets on a lattice of free points
about 12.7 cm apart and, at run time, snaps a requested target to the nearest lattice point.
Our default ("on demand") solves for the exact target instead (``groundstation.planning.hj``, ~0.15-0.2 s);
this module provides the paper's mode for comparison and for slow machines.

Storage: ``np.savez_compressed`` with phi quantized to uint16 in steps of ``QUANT`` cm (0.01 cm;
65535 = unreached), about 2 bytes per node before compression. A library file holds the grid,
the settings and the lattice points.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.planning.hj import HJSettings, ValueFunction, solve_value_function

__all__ = ["QUANT", "ValueLibrary", "build_library", "lattice_points", "text_progress"]

#: Quantization step of the stored values, cm.
QUANT = 0.01
_UNREACHED = np.uint16(65535)


def lattice_points(free: np.ndarray, h: float, spacing: float = 12.7) -> np.ndarray:
    """Free grid nodes nearest to a square lattice of ``spacing`` cm (offset by half a
    spacing from the origin): (m, 2) cm. Lattice points whose nearest node, or a node within
    2 h of it, is not free are dropped (the target disk must be free)."""
    ny, nx = free.shape
    W, H = (nx - 1) * h, (ny - 1) * h
    xs = np.arange(spacing / 2, W, spacing)
    ys = np.arange(spacing / 2, H, spacing)
    pts = []
    r = 2
    for y in ys:
        for x in xs:
            i, j = round(y / h), round(x / h)
            if i - r < 0 or j - r < 0 or i + r >= ny or j + r >= nx:
                continue
            if free[i - r:i + r + 1, j - r:j + r + 1].all():
                pts.append((j * h, i * h))
    return np.array(pts, dtype=float).reshape(-1, 2)


def text_progress(done: int, total: int) -> None:
    """A one-line progress bar on stderr."""
    width = 30
    filled = int(width * done / max(total, 1))
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total}")
    if done >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


@dataclass(frozen=True)
class ValueLibrary:
    """Precomputed value functions.

    Attributes:
        points: (m, 2) target points, cm.
        phi_q: (m, ntheta, ny, nx) uint16, phi / QUANT rounded (65535 = unreached).
        free: (ny, nx) bool mask the solves used.
        h: grid spacing, cm.
        settings: the HJSettings of every solve.
        build_s: total solve time, s.
    """

    points: np.ndarray
    phi_q: np.ndarray
    free: np.ndarray
    h: float
    settings: HJSettings
    build_s: float = 0.0

    def nearest(self, target: tuple[float, float]) -> int:
        """Index of the library point nearest to ``target``."""
        d = np.hypot(self.points[:, 0] - target[0], self.points[:, 1] - target[1])
        return int(np.argmin(d))

    def value_function(self, index: int) -> ValueFunction:
        """The stored solution for point ``index`` (values dequantized)."""
        q = self.phi_q[index]
        phi = np.where(q == _UNREACHED, self.settings.big, q.astype(np.float64) * QUANT)
        phi.setflags(write=False)
        r_t = self.settings.target_radius if self.settings.target_radius is not None else 2 * self.h
        p = self.points[index]
        return ValueFunction(phi=phi, h=self.h, dtheta=2 * math.pi / self.settings.ntheta,
                             target=(float(p[0]), float(p[1])), target_radius=float(r_t),
                             free=self.free, settings=self.settings, passes=0, converged=True)

    def snap(self, target: tuple[float, float]) -> ValueFunction:
        """The paper's mode: the value function of the lattice point nearest to ``target``."""
        return self.value_function(self.nearest(target))

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the library (``.npz``, compressed) atomically."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        st = self.settings
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".npz", dir=p.parent)
        os.close(fd)
        try:
            np.savez_compressed(
                tmp, points=self.points, phi_q=self.phi_q, free=self.free, h=self.h,
                rho=st.rho, dtheta_deg=st.dtheta_deg, scheme=st.scheme,
                target_radius=np.nan if st.target_radius is None else st.target_radius,
                tol=st.tol, big=st.big, build_s=self.build_s,
            )
            os.replace(tmp, p)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ValueLibrary:
        """Read a library written by :meth:`save`; ValueError naming the file if malformed."""
        try:
            with np.load(path, allow_pickle=False) as z:
                tr = float(z["target_radius"])
                st = HJSettings(rho=float(z["rho"]), dtheta_deg=float(z["dtheta_deg"]),
                                scheme=str(z["scheme"]),
                                target_radius=None if math.isnan(tr) else tr,
                                tol=float(z["tol"]), big=float(z["big"]))
                return cls(points=z["points"], phi_q=z["phi_q"], free=z["free"].astype(bool),
                           h=float(z["h"]), settings=st, build_s=float(z["build_s"]))
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a value-function library: {exc}") from exc


def build_library(
    free: np.ndarray,
    h: float,
    settings: HJSettings | None = None,
    spacing: float = 12.7,
    progress: Callable[[int, int], None] | None = text_progress,
) -> ValueLibrary:
    """Solve (13)-(14) for every lattice point (see :func:`lattice_points`); ``progress(done,
    total)`` is called after each solve (None: silent)."""
    st = settings or HJSettings()
    if st.reverse:
        raise ValueError("a value-function library holds forward-only value functions "
                         "(reverse=False)")
    pts = lattice_points(free, h, spacing)
    ntheta = st.ntheta
    ny, nx = free.shape
    phi_q = np.empty((len(pts), ntheta, ny, nx), dtype=np.uint16)
    t0 = time.perf_counter()
    if progress is not None:
        progress(0, len(pts))
    for k, p in enumerate(pts):
        vf = solve_value_function(free, h, (float(p[0]), float(p[1])), st)
        reached = vf.reached()
        q = np.clip(np.rint(vf.phi / QUANT), 0, 65534).astype(np.uint16)
        q[~reached] = _UNREACHED
        phi_q[k] = q
        if progress is not None:
            progress(k + 1, len(pts))
    fr = np.asarray(free, dtype=bool).copy()
    fr.setflags(write=False)
    return ValueLibrary(points=pts, phi_q=phi_q, free=fr, h=float(h), settings=st,
                        build_s=time.perf_counter() - t0)
