"""PNG figures for source discovery (matplotlib, Agg): Fig. 4-like snapshots of Algorithm 1,
a Fig. 5-like path of Algorithm 2, the Bayesian posterior and the scorecard summary.

Outside the pure ``groundstation.planning.discovery`` package on purpose (plotting is I/O).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from groundstation.planning.discovery.reciprocity import Reciprocity, region_area

__all__ = ["fig4_reciprocity", "fig5_gradient", "fig_posterior", "fig_scorecard"]


def _extent(shape: tuple[int, int], h: float) -> tuple[float, float, float, float]:
    ny, nx = shape
    return (-0.5 * h, (nx - 0.5) * h, -0.5 * h, (ny - 0.5) * h)


def _obstacles(ax: Any, free: np.ndarray, h: float) -> None:
    ax.imshow(
        np.where(free, np.nan, 1.0),
        origin="lower",
        extent=_extent(free.shape, h),
        cmap="Greys",
        vmin=0,
        vmax=1.5,
        interpolation="nearest",
    )


def reciprocity_snapshot(
    strat: Reciprocity, k: int
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """P_k after the first k stops (1-based): (P_k (ny, nx), c v_k (ny, nx), I_k, region)."""
    free = strat.free
    ps = np.zeros(free.shape)
    for v, i, sg in zip(strat.levels[:k], strat.intensities[:k], strat.sigmas[:k], strict=True):
        ps += np.where(free, np.exp(-((v - i) ** 2) / (sg * sg)), 0.0)
    pm = ps / k
    _, region = region_area(pm, strat.settings.epsilon, free, strat.h)
    return pm, strat.levels[k - 1], strat.intensities[k - 1], region


def fig4_reciprocity(
    result: Any,
    out: str | Path,
    steps: Sequence[int] | None = None,
    source: tuple[float, float] | None = None,
) -> Path:
    """Fig. 4-like panels of an Algorithm 1 run (``result.strategy`` a Reciprocity).

    Background P_M (8), black level set v_k = I_k, white boundary of {P_M >= eps}, blue path,
    red measurement points, black cross the next point, magenta diamond the estimate.
    """
    strat: Reciprocity = result.strategy
    m = len(strat.points)
    if steps is None:
        steps = sorted({1, min(2, m), max(1, m - 1), m})
    fig, axes = plt.subplots(1, len(steps), figsize=(4.2 * len(steps), 4.4), squeeze=False)
    ext = _extent(strat.free.shape, strat.h)
    X, Y = strat.X, strat.Y
    path = np.asarray(result.path)
    pts = np.array(strat.points)
    for ax, k in zip(axes[0], steps, strict=True):
        pm, v, ik, region = reciprocity_snapshot(strat, k)
        ax.imshow(
            np.where(strat.free, pm, np.nan), origin="lower", extent=ext, cmap="jet", vmin=0, vmax=1
        )
        _obstacles(ax, strat.free, strat.h)
        ax.contour(X, Y, np.where(strat.free, v, np.nan), levels=[ik], colors="k", linewidths=1.2)
        if region.any():
            ax.contour(X, Y, region.astype(float), levels=[0.5], colors="w", linewidths=1.2)
        zk = pts[:k]
        # the path up to the k-th stop
        near = np.where(np.hypot(path[:, 0] - zk[-1, 0], path[:, 1] - zk[-1, 1]) < 1e-6)[0]
        upto = int(near[0]) + 1 if len(near) else len(path)
        ax.plot(path[:upto, 0], path[:upto, 1], "b-", lw=1.2)
        ax.plot(zk[:, 0], zk[:, 1], "o", mfc="none", mec="r", ms=7, mew=1.5)
        if k < m:
            ax.plot(pts[k, 0], pts[k, 1], "kx", ms=9, mew=2)
        else:
            i, j = np.unravel_index(int(np.argmax(np.where(strat.free, pm, -1))), pm.shape)
            ax.plot(X[i, j], Y[i, j], "D", color="m", ms=8)
        if source is not None:
            ax.plot(*source, "+", color="w", ms=10)
        ax.set_title(f"step {k}")
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_aspect("equal")
    fig.suptitle("Algorithm 1 (reciprocity): P_M, level set v_k = I_k (black), region (white)")
    fig.tight_layout()
    return _save(fig, out)


def fig5_gradient(
    result: Any,
    truth: np.ndarray,
    h: float,
    out: str | Path,
    source: tuple[float, float] | None = None,
) -> Path:
    """Fig. 5-like path of an Algorithm 2 run over the signal in gray."""
    strat = result.strategy
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    ext = _extent(truth.shape, h)
    with np.errstate(divide="ignore"):
        ax.imshow(
            np.log(np.maximum(truth, 1e-12)),
            origin="lower",
            extent=ext,
            cmap="gray",
            vmin=np.log(max(truth.max(), 1e-12)) - 10,
        )
    path = np.asarray(result.path)
    ax.plot(path[:, 0], path[:, 1], "g-", lw=1.5, label="path")
    st = np.array(
        [(x, y) for x, y, _u, state in strat.stops if state in ("measure1", "explore", "step")]
    )
    if len(st):
        ax.plot(st[:, 0], st[:, 1], "o", mfc="none", mec="m", ms=6, label="signal measured")
    for x, y, gx, gy in strat.gradients:
        n = math.hypot(gx, gy) or 1.0
        ax.plot(x, y, "o", mfc="none", mec="r", ms=6)
        ax.arrow(x, y, 6 * gx / n, 6 * gy / n, color="r", head_width=1.5, length_includes_head=True)
    ex, ey = result.estimate
    ax.plot(ex, ey, "D", color="m", ms=8, label="estimate")
    if source is not None:
        ax.plot(*source, "+", color="c", ms=12, mew=2, label="source")
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_aspect("equal")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(f"Algorithm 2 (gradient): {result.stops} stops, error {result.error_cm:.1f} cm")
    fig.tight_layout()
    return _save(fig, out)


def fig_posterior(result: Any, out: str | Path, source: tuple[float, float] | None = None) -> Path:
    """The Bayesian mode's final position posterior (log scale), 95 % region, path, stops."""
    est = result.final
    post = est.field
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    strat = result.strategy
    ext = _extent(post.shape, strat.h)
    with np.errstate(divide="ignore"):
        lp = np.log10(np.where(strat.free, np.maximum(post, 1e-30), np.nan))
    im = ax.imshow(lp, origin="lower", extent=ext, cmap="viridis", vmin=np.nanmax(lp) - 8)
    fig.colorbar(im, ax=ax, shrink=0.8, label="log10 posterior")
    _obstacles(ax, strat.free, strat.h)
    if est.region is not None and est.region.any():
        ax.contour(
            strat.X, strat.Y, est.region.astype(float), levels=[0.5], colors="w", linewidths=1
        )
    path = np.asarray(result.path)
    ax.plot(path[:, 0], path[:, 1], "r-", lw=1.2, label="path (every sample used)")
    sp = np.asarray(result.stop_points)
    if len(sp):
        ax.plot(sp[:, 0], sp[:, 1], "o", mfc="none", mec="orange", ms=7, label="stops")
    ax.plot(*est.position, "D", color="m", ms=8, label="estimate")
    if source is not None:
        ax.plot(*source, "+", color="w", ms=12, mew=2, label="source")
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_aspect("equal")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(
        fontsize=9,
        label=f"Bayesian mode: error {result.error_cm:.1f} cm, 95% region "
        f"{est.region_area:.0f} cm2, c = {est.strength:.3f}",
    )
    fig.tight_layout()
    return _save(fig, out)


def fig_scorecard(rows: Sequence[dict[str, Any]], out: str | Path) -> Path:
    """Bars per arena and algorithm of median error, success rate, median stops and median
    travel; ``rows`` have keys arena, algorithm, median_error_cm, success, and (optional)
    median_stops, median_travel_cm."""
    arenas = list(dict.fromkeys(r["arena"] for r in rows))
    algs = list(dict.fromkeys(r["algorithm"] for r in rows))
    panels = [("median_error_cm", "median error (cm)"), ("success", "success rate (<= 5 cm)")]
    panels += [(k, t) for k, t in (("median_stops", "median stops"),
                                   ("median_travel_cm", "median travel (cm)"))
               if any(k in r for r in rows)]
    nr = 2 if len(panels) > 2 else 1
    fig, axs = plt.subplots(nr, 2, figsize=(11, 4 * nr), squeeze=False)
    axes = list(axs.ravel())[:len(panels)]
    w = 0.8 / max(1, len(algs))
    for k, alg in enumerate(algs):
        xs = np.arange(len(arenas)) + k * w
        for ax, (key, _t) in zip(axes, panels, strict=True):
            vals = [next((r.get(key, np.nan) for r in rows
                          if r["arena"] == a and r["algorithm"] == alg), np.nan) for a in arenas]
            ax.bar(xs, vals, w, label=alg)
    for ax, (key, t) in zip(axes, panels, strict=True):
        ax.set_xticks(np.arange(len(arenas)) + 0.4 - w / 2)
        ax.set_xticklabels(arenas, rotation=20, fontsize=8)
        ax.set_title(t)
        if key in ("median_error_cm", "median_stops"):
            ax.set_yscale("log")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out)


def _save(fig: Any, out: str | Path) -> Path:
    p = Path(out)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def write_example_figures(arena: str | Path, out: str | Path, seed: int = 0) -> list[Path]:
    """Run the three strategies once on the harness from the arena's documented start and
    write ``discovery-fig4-reciprocity.png``, ``discovery-fig5-gradient.png`` and
    ``discovery-posterior-bayes.png`` into ``out``."""
    from groundstation.eval.scorecard import arena_start, build_world, run_harness

    w = build_world(arena)
    st = arena_start(arena)
    o = Path(out)
    return [
        fig4_reciprocity(
            run_harness(w, "reciprocity", st, seed),
            o / "discovery-fig4-reciprocity.png",
            source=w.source,
        ),
        fig5_gradient(
            run_harness(w, "gradient", st, seed),
            w.truth,
            w.truth_h,
            o / "discovery-fig5-gradient.png",
            source=w.source,
        ),
        fig_posterior(
            run_harness(w, "bayes", st, seed), o / "discovery-posterior-bayes.png", source=w.source
        ),
    ]
