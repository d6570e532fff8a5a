"""The mission report: ``summary.json`` and PNG figures (matplotlib, Agg backend).

- ``mission.png``: the arena (obstacles), the estimator's field as background (the posterior
  for the Bayesian mode, P_M for Algorithm 1), the driven path (blue), the points where the
  path was re-extracted (blue circles), the measurement stops (red circles, numbered), the
  targets (black crosses), the estimate (magenta diamond) and, when known, the true source
  (green star);
- ``signal.png``: the calibrated signal along the mission, the stops' averages marked.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.mission.contracts import MissionReport

__all__ = ["draw_mission", "draw_signal", "jsonable", "write_mission_report", "write_report"]


def jsonable(v: Any) -> Any:
    """Plain JSON values (non-finite floats -> None, numpy -> lists)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, np.generic):
        return jsonable(v.item())
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    return v


def _obstacles(ax: Any, arena: Any) -> None:
    from matplotlib.patches import Circle as CircleP
    from matplotlib.patches import Polygon as PolygonP

    for o in arena.obstacles:
        if hasattr(o, "points"):
            ax.add_patch(PolygonP(np.asarray(o.points), closed=True, fc="0.55", ec="0.2",
                                  lw=0.8, zorder=2))
        else:
            ax.add_patch(CircleP(o.center, o.radius, fc="0.55", ec="0.2", lw=0.8, zorder=2))
    ax.add_patch(PolygonP(np.array([[0, 0], [arena.width, 0], [arena.width, arena.height],
                                    [0, arena.height]]), closed=True, fill=False, ec="k",
                          lw=1.2, zorder=2))


def draw_mission(path: str | Path, *, arena: Any, record: Any, estimate: Any,
                 summary: dict[str, Any], source: Sequence[float] | None = None,
                 h_field: float = 1.0, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 7.0), dpi=110)
    field = getattr(estimate, "field", None) if estimate is not None else None
    if field is not None:
        f = np.asarray(field, dtype=float)
        label = "P_M"
        if getattr(estimate, "field_kind", "") == "posterior":
            # the posterior is sharply peaked: show it on a log scale (6 decades)
            fmax = float(np.nanmax(f)) if np.isfinite(np.nanmax(f)) and np.nanmax(f) > 0 else 1.0
            f = np.log10(np.clip(f / fmax, 1e-6, None))
            label = "log10 posterior / max"
        ny, nx = f.shape
        im = ax.imshow(f, origin="lower", extent=(-h_field / 2, (nx - 0.5) * h_field,
                                             -h_field / 2, (ny - 0.5) * h_field),
                  cmap="viridis", alpha=0.85, zorder=1)
        fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02, label=label)
        region = getattr(estimate, "region", None)
        if region is not None and np.any(region):
            xs = np.arange(nx) * h_field
            ys = np.arange(ny) * h_field
            ax.contour(xs, ys, np.asarray(region, dtype=float), levels=[0.5], colors="white",
                       linewidths=1.0, zorder=3)
    _obstacles(ax, arena)
    for p in record.planned:
        ax.plot(p[:, 0], p[:, 1], color="0.3", lw=0.5, alpha=0.5, zorder=3)
    if record.path:
        pa = np.asarray(record.path)
        ax.plot(pa[:, 1], pa[:, 2], color="tab:blue", lw=1.6, zorder=4, label="driven path")
    if record.replans:
        rp = np.asarray([(x, y) for _, x, y, _ in record.replans])
        ax.scatter(rp[:, 0], rp[:, 1], s=28, facecolors="none", edgecolors="tab:blue", lw=1.0,
                   zorder=5, label="path re-extracted")
    if record.targets:
        tg = np.asarray(record.targets)
        ax.scatter(tg[:, 0], tg[:, 1], marker="x", color="k", s=30, zorder=5, label="targets")
    for s in record.stops:
        ax.scatter([s.x], [s.y], s=60, facecolors="none", edgecolors="red", lw=1.6, zorder=6)
        ax.annotate(str(s.index), (s.x, s.y), xytext=(4, 4), textcoords="offset points",
                    color="red", fontsize=8, zorder=7)
    est = summary.get("estimate")
    if est is not None:
        ax.scatter([est[0]], [est[1]], marker="D", color="magenta", s=60, zorder=8,
                   edgecolors="k", label="estimate")
    if source is not None:
        ax.scatter([source[0]], [source[1]], marker="*", color="lime", s=120, zorder=8,
                   edgecolors="k", label="true source")
    ax.set_xlim(-2, arena.width + 2)
    ax.set_ylim(-2, arena.height + 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    err = summary.get("error_cm")
    ax.set_title(title or (f"{summary.get('algorithm', '')}: {summary.get('stops', 0)} stops, "
                           f"{summary.get('travel_cm', 0):.0f} cm"
                           + (f", error {err:.1f} cm" if isinstance(err, float) else "")))
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def draw_signal(path: str | Path, *, record: Any) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.0, 3.2), dpi=110)
    t0 = record.path[0][0] if record.path else 0.0
    if record.samples:
        sa = np.asarray([(t, u) for t, _, _, u, _, _ in record.samples])
        ax.plot(sa[:, 0] - t0, sa[:, 1], ".", ms=2, color="0.4", label="samples")
    for s in record.stops:
        ax.errorbar([s.t - t0], [s.u], yerr=[s.sigma], fmt="o", color="red", ms=4)
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("signal u")
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.set_title("calibrated signal along the mission (red: stop averages)")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def write_report(folder: str | Path, *, summary: dict[str, Any], record: Any, arena: Any,
                 estimate: Any = None, source: Sequence[float] | None = None,
                 h_field: float = 1.0) -> list[Path]:
    """Write ``summary.json``, ``mission.png`` and ``signal.png`` into ``folder``."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "summary.json"]
    files[0].write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    files.append(draw_mission(out / "mission.png", arena=arena, record=record,
                              estimate=estimate, summary=summary, source=source,
                              h_field=h_field))
    files.append(draw_signal(out / "signal.png", record=record))
    return files


def write_mission_report(folder: str | Path, report: MissionReport) -> list[Path]:
    """:func:`write_report` of a :class:`~groundstation.mission.contracts.MissionReport`."""
    return write_report(folder, summary=report.summary, record=report.record,
                        arena=report.arena, estimate=report.estimate, source=report.source,
                        h_field=report.h_field)
