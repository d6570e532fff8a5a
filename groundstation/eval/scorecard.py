"""The discovery scorecard and its fast algorithm-level harness.

The harness (:func:`build_world`, :func:`run_harness`) is for developing and tuning the
discovery strategies, not a replacement for the whole mission (``groundstation sim``):

* truth: the Poisson solution of (1) for the arena's ``[source]`` (on the strategy's grid, or
  on a grid ``truth_refine`` times finer, so that the strategy's model is not the truth);
* the floor: the renderer's log u <-> gray map (``calibration.floormap.choose_log_map`` with
  gray 185 on the 5 cm ring around the source); gray quantized to integers as printed;
* the sensor: a Fig. 3-like curve (ADC rises with gray, flat above gray 185), Gaussian ADC
  noise (``sigma_adc``), 10-bit rounding; the ground station's side is the project's
  :class:`calibration.model.SignalModel` built from that curve (a perfect calibration);
* travel: to a target along the 8-connected geodesic on the reachable mask, shortened by
  line-of-sight (the turning radius is ignored); maneuvers along their exact arcs; samples
  every ``speed / rate_hz`` cm; a ``done`` answer to a sample ends the leg there (the
  contract allows it; travel counts to that point and no stop is taken); ``stop_samples``
  samples averaged (in ADC) at every stop;
  optional Gaussian noise on the reported positions.

:func:`scorecard` runs arenas x seeds x algorithms and summarizes them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse.csgraph as csgraph

from calibration.floormap import FloorMap, choose_log_map
from calibration.model import Calibration, SignalModel
from groundstation import resources
from groundstation.planning.arena import Arena, clearance, free_mask, load_arena
from groundstation.planning.discovery import (
    AdcModel,
    BayesMultiSettings,
    BayesSettings,
    Decision,
    DiscoveryProblem,
    Estimate,
    GradientSettings,
    ReciprocitySettings,
    make_strategy,
)
from groundstation.planning.discovery.api import REPEAT_RADIUS_CM, REPEAT_TAG
from groundstation.planning.discovery.bayes.multi import match_sources
from groundstation.planning.discovery.common import (
    Geodesic,
    bilinear,
    earlier_nearby,
    integrate_primitive,
    primitive_points,
)
from groundstation.planning.discovery.nostall import RepeatGuard
from groundstation.planning.poisson import PoissonSolver

__all__ = [
    "HarnessSettings",
    "RunResult",
    "World",
    "build_world",
    "fig3_adc",
    "run_harness",
    "scorecard",
    "summarize",
]

ADC_MAX = 1023.0


@dataclass(frozen=True)
class HarnessSettings:
    """Harness settings (lengths cm, times s, ADC counts)."""

    h: float = 1.0
    truth_refine: int = 2
    sigma_adc: float = 12.0
    speed: float = 15.0
    rate_hz: float = 30.0
    stop_samples: int = 15
    stop_time_s: float = 1.0
    pose_noise: float = 0.3
    ring_cm: float = 5.0
    knee_gray: float = 185.0
    adc_dark: float = 92.0
    adc_bright: float = 870.0
    exponent: float = 1.5
    clearance_cm: float = 6.0
    half_width: float = 1.9
    max_decisions: int = 200
    success_cm: float = 5.0
    adc_model: bool = True


def fig3_adc(gray: np.ndarray, s: HarnessSettings) -> np.ndarray:
    """The harness's Fig. 3-like mean ADC for gray (any shape): rises from ``adc_dark`` at
    black to ``adc_bright`` at ``knee_gray``, ``1 - (1 - g/knee)^exponent`` in between,
    flat above."""
    r = np.clip(1.0 - np.asarray(gray, dtype=float) / s.knee_gray, 0.0, 1.0)
    return s.adc_dark + (s.adc_bright - s.adc_dark) * (1.0 - r**s.exponent)


def _calibration(s: HarnessSettings) -> Calibration:
    g = np.linspace(0.0, 255.0, 256)
    a = fig3_adc(g, s)
    slope = np.gradient(a, g)
    thr = 0.1 * float(slope.max())
    rng_max = float(g[slope >= thr].max())
    return Calibration(
        knots_gray=tuple(g),
        knots_adc=tuple(a),
        range_min_gray=0.0,
        range_max_gray=rng_max,
        sigma_adc=s.sigma_adc,
        slope_threshold=thr,
    )


@dataclass
class World:
    """Everything the harness knows: truth (never shown to the strategy) and the problem."""

    arena: Arena
    settings: HarnessSettings
    source: tuple[float, float]
    strength: float
    free: np.ndarray
    solver: PoissonSolver
    truth: np.ndarray
    truth_h: float
    floormap: FloorMap
    signal: SignalModel
    clearance: np.ndarray
    reachable: np.ndarray
    geodesic: Geodesic
    #: every true source (x cm, y cm, c); the first is ``source``, ``strength``
    sources: tuple[tuple[float, float, float], ...] = ()

    def adc_model(self) -> AdcModel:
        """The sensor through the floor as the ground station knows it (the calibration
        curve composed with the floor map), for ``DiscoveryProblem.adc_model``."""
        cal, fmap = self.signal.calibration, self.floormap
        return AdcModel(
            adc_mean=lambda u: cal.adc_from_gray(fmap.gray_from_u(np.asarray(u, dtype=float))),
            sigma_adc=float(cal.sigma_adc),
            adc_saturation=float(cal.adc_at_range_max),
        )

    def problem(self, start: tuple[float, float, float], strength: float = 1.0) -> DiscoveryProblem:
        """The strategy's view: free mask, solver, start, assumed strength, censoring, and
        (``settings.adc_model``) the sensor's ADC model."""
        return DiscoveryProblem(
            free=self.free,
            h=self.settings.h,
            green=self.solver,
            start=start,
            strength=strength,
            reachable=self.reachable,
            clearance_cm=self.settings.clearance_cm,
            u_saturation=self.signal.u_saturation,
            u_floor=self.floormap.u_lo,
            adc_model=self.adc_model() if self.settings.adc_model else None,
        )

    def u_true(self, pts: np.ndarray) -> np.ndarray:
        """True signal at points (m, 2) cm -> (m,)."""
        return np.asarray(bilinear(self.truth, self.truth_h, pts), dtype=float)


def build_world(
    arena: Arena | str | Path,
    settings: HarnessSettings | None = None,
    source: tuple[float, float] | None = None,
    strength: float | None = None,
    sources: Sequence[tuple[float, float, float]] | None = None,
) -> World:
    """Solve the truth and build the floor map and sensor for ``arena``'s (or the given)
    source; ``sources`` (x, y, c) instead: several at once, the truth their sum (the signal
    is linear in the sources), the floor map chosen around the first."""
    s = settings or HarnessSettings()
    a = arena if isinstance(arena, Arena) else load_arena(arena)
    if sources:
        srcs = tuple((float(x), float(y), float(cc)) for x, y, cc in sources)
    else:
        if source is None:
            if a.source is None:
                raise ValueError("the arena has no [source]; pass source=")
            source = (float(a.source.position[0]), float(a.source.position[1]))
        c0 = float(strength if strength is not None else (a.source.strength if a.source else 1.0))
        srcs = ((float(source[0]), float(source[1]), c0),)
    source = (srcs[0][0], srcs[0][1])
    c = srcs[0][2]
    free = free_mask(a, s.h)
    solver = PoissonSolver(free, s.h)
    tsolver = PoissonSolver(free_mask(a, s.h / s.truth_refine), s.h / s.truth_refine) \
        if s.truth_refine > 1 else solver
    th = s.h / s.truth_refine if s.truth_refine > 1 else s.h
    truth = np.sum([tsolver.solve((x, y), strength=cc) for x, y, cc in srcs], axis=0)
    ang = np.linspace(0, 2 * np.pi, 73)[:-1]
    ring = np.stack([source[0] + s.ring_cm * np.cos(ang), source[1] + s.ring_cm * np.sin(ang)], 1)
    u_ring = float(np.mean(bilinear(truth, th, ring)))
    fmap = choose_log_map(truth[truth > 0], u_ring)
    signal = SignalModel(_calibration(s), fmap)
    clr = clearance(a, s.h)
    reach = free & (clr > s.clearance_cm)
    return World(
        a, s, source, c, free, solver, truth, th, fmap, signal, clr, reach, Geodesic(reach, s.h),
        srcs,
    )


@dataclass
class RunResult:
    """One harness run (the fields of ``groundstation sim --json`` plus the trace)."""

    arena: str
    algorithm: str
    seed: int
    estimate: tuple[float, float]
    error_cm: float
    stops: int
    samples_used: int
    travel_cm: float
    travel_s: float
    collisions: int
    min_clearance_cm: float
    success: bool
    wall_s: float
    strength_estimate: float
    reason: str
    measurements: list[dict[str, float]] = field(default_factory=list)
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    final: Estimate | None = None
    decisions: list[Decision] = field(default_factory=list)
    strategy: Any = None
    stop_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    #: several sources: each estimate (x, y, c), P(K), each true source's error (cm; to its
    #: matched estimate when the number is right, else to the nearest), K right
    sources_estimate: list[tuple[float, float, float]] = field(default_factory=list)
    k_posterior: list[float] = field(default_factory=list)
    source_errors_cm: list[float] = field(default_factory=list)
    k_correct: bool = True

    def to_json(self) -> dict[str, Any]:
        return {
            "arena": self.arena,
            "algorithm": self.algorithm,
            "seed": self.seed,
            "estimate": list(self.estimate),
            "error_cm": self.error_cm,
            "stops": self.stops,
            "samples_used": self.samples_used,
            "travel_cm": self.travel_cm,
            "travel_s": self.travel_s,
            "collisions": self.collisions,
            "min_clearance_cm": self.min_clearance_cm,
            "success": self.success,
            "wall_s": self.wall_s,
            "strength_estimate": self.strength_estimate,
            "measurements": self.measurements,
            "reason": self.reason,
            "sources_estimate": [list(t) for t in self.sources_estimate],
            "k_posterior": self.k_posterior,
            "source_errors_cm": self.source_errors_cm,
            "k_correct": self.k_correct,
        }


class _Car:
    """The harness's car: moves along polylines/arcs, samples the sensor, records."""

    def __init__(
        self,
        world: World,
        pose: tuple[float, float, float],
        rng: np.random.Generator,
        strategy: Any,
    ):
        self.w = world
        self.s = world.settings
        self.pose = pose
        self.rng = rng
        self.strat = strategy
        self.path: list[tuple[float, float]] = [pose[:2]]
        self.travel = 0.0
        self.t = 0.0
        self.early: Decision | None = None
        self.n_samples = 0

    def _adc(self, pts: np.ndarray) -> np.ndarray:
        u = self.w.u_true(pts)
        gray = np.rint(self.w.floormap.gray_from_u(u))
        adc = fig3_adc(gray, self.s) + self.rng.normal(0.0, self.s.sigma_adc, len(pts))
        return np.clip(np.rint(adc), 0.0, ADC_MAX)

    def _reported(self, pts: np.ndarray) -> np.ndarray:
        if self.s.pose_noise > 0:
            return pts + self.rng.normal(0.0, self.s.pose_noise, pts.shape)
        return pts

    def drive(self, pts: np.ndarray) -> None:
        """Drive along the polyline ``pts`` (m, 2), sampling every speed/rate cm."""
        if len(pts) < 2:
            return
        seg = np.hypot(*np.diff(pts, axis=0).T)
        total = float(seg.sum())
        if total <= 0:
            return
        ds = self.s.speed / self.s.rate_hz
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        sd = np.arange(ds, total + 1e-9, ds)
        xs = np.interp(sd, cum, pts[:, 0])
        ys = np.interp(sd, cum, pts[:, 1])
        q = np.stack([xs, ys], axis=1)
        adc = self._adc(q)
        u, su, sat = self.w.signal.u_from_adc(adc)
        rep = self._reported(q)
        for k in range(len(q)):
            self.t += 1.0 / self.s.rate_hz
            self.n_samples += 1
            d = self.strat.observe_sample(
                float(rep[k, 0]), float(rep[k, 1]), float(u[k]), float(su[k]), bool(sat[k]), self.t
            )
            if d is not None and d.done and self.early is None:
                # the contract lets the mission stop at once: the leg ends here
                self.early = d
                self.path.extend(map(tuple, pts[1:][cum[1:] < sd[k]]))
                self.path.append((float(q[k, 0]), float(q[k, 1])))
                self.travel += float(sd[k])
                prev = np.array(self.path[-2])
                step = q[k] - prev
                th = math.atan2(step[1], step[0]) if np.hypot(*step) > 1e-9 else self.pose[2]
                self.pose = (float(q[k, 0]), float(q[k, 1]), th)
                return
        self.path.extend(map(tuple, pts[1:]))
        self.travel += total
        last = pts[-1] - pts[-2]
        th = math.atan2(last[1], last[0]) if np.hypot(*last) > 1e-9 else self.pose[2]
        self.pose = (float(pts[-1, 0]), float(pts[-1, 1]), th)

    def stop(self) -> tuple[float, float, float, float, bool, int]:
        n = self.s.stop_samples
        p = np.repeat(np.array([self.pose[:2]]), n, axis=0)
        adc = self._adc(p)
        u, su, sat = self.w.signal.u_from_adc(adc)
        rep = self._reported(p)
        for k in range(n):
            self.t += 1.0 / self.s.rate_hz
            self.n_samples += 1
            self.strat.observe_sample(
                float(rep[k, 0]), float(rep[k, 1]), float(u[k]), float(su[k]), bool(sat[k]), self.t
            )
        um, sm, satm = self.w.signal.u_from_adc(np.array([adc.mean()]))
        self.t += max(0.0, self.s.stop_time_s - n / self.s.rate_hz)
        rx, ry = rep.mean(axis=0)
        return float(rx), float(ry), float(um[0]), float(sm[0]) / math.sqrt(n), bool(satm[0]), n


def _geodesic_path(world: World, a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
    g = world.geodesic
    ka, kb = g.nearest_node(a), g.nearest_node(b)
    _, pred = csgraph.dijkstra(g.graph, directed=False, indices=ka, return_predecessors=True)
    fi, fj = np.nonzero(g.mask)
    if ka != kb and pred[kb] < 0:
        raise RuntimeError(f"target {b} unreachable from {a}")
    chain = [kb]
    while chain[-1] != ka:
        chain.append(int(pred[chain[-1]]))
    chain.reverse()
    nodes = np.stack([fj[chain] * g.h, fi[chain] * g.h], axis=1)
    pts = np.vstack([[a], nodes, [b]])
    # line-of-sight shortening on the reachable mask
    out = [pts[0]]
    i = 0
    while i < len(pts) - 1:
        j = len(pts) - 1
        while j > i + 1 and not _visible(world, pts[i], pts[j]):
            j -= 1
        out.append(pts[j])
        i = j
    return np.array(out)


def _visible(world: World, p: np.ndarray, q: np.ndarray) -> bool:
    n = max(2, int(np.hypot(*(q - p)) / (0.5 * world.settings.h)) + 1)
    t = np.linspace(0, 1, n)[:, None]
    pts = p[None, :] * (1 - t) + q[None, :] * t
    h = world.settings.h
    i = np.rint(pts[:, 1] / h).astype(int)
    j = np.rint(pts[:, 0] / h).astype(int)
    return bool(np.all(world.reachable[i, j]))


def run_harness(
    world: World,
    algorithm: str,
    start: tuple[float, float, float],
    seed: int = 0,
    strategy_settings: ReciprocitySettings | GradientSettings | BayesSettings
    | BayesMultiSettings | None = None,
    assumed_strength: float = 1.0,
) -> RunResult:
    """One discovery run on the harness; ``start`` = (x, y, theta rad)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    strat = make_strategy(algorithm, world.problem(start, assumed_strength), strategy_settings)
    car = _Car(world, start, rng, strat)
    guard = RepeatGuard(strat)      # the mission's no-stall check of every decision
    d = strat.first_target(start)
    decisions = [d]
    meas: list[dict[str, float]] = []
    reason = ""
    for _ in range(world.settings.max_decisions):
        if d.done:
            reason = d.reason
            break
        if d.target is not None:
            pts = _geodesic_path(world, car.pose[:2], d.target)
            car.drive(pts)
        elif d.maneuver:
            for prim in d.maneuver:
                pts = primitive_points(car.pose, prim)
                end = integrate_primitive(car.pose, prim)
                car.drive(pts)
                car.pose = end
        if car.early is not None:
            d = car.early
            decisions.append(d)
            reason = d.reason
            break
        strat.observe_pose(car.pose)
        x, y, u, su, sat, n = car.stop()
        meas.append({"x": x, "y": y, "u": u, "sigma_u": su, "saturated": float(sat)})
        guard.add_stop(x, y)
        d = guard.check(strat.observe_stop(x, y, u, su, sat, n), car.pose)
        decisions.append(d)
    else:
        reason = "harness: decision budget"
    est = strat.estimate()
    err = math.hypot(est.position[0] - world.source[0], est.position[1] - world.source[1])
    truth_src = world.sources or ((world.source[0], world.source[1], world.strength),)
    est_src = list(est.sources) or [(est.position[0], est.position[1], est.strength)]
    src_err = match_sources(truth_src, est_src)
    k_ok = len(est_src) == len(truth_src)
    if est.sources or len(truth_src) > 1:
        err = max(src_err) if k_ok else math.inf
    path = np.array(car.path)
    clr = bilinear(world.clearance, world.settings.h, path) if len(path) else np.array([np.inf])
    min_clr = float(clr.min())
    collisions = int(
        np.sum(np.diff(np.concatenate([[0], (clr <= world.settings.half_width).astype(int)])) == 1)
    )
    return RunResult(
        arena=world.arena.name,
        algorithm=algorithm,
        seed=seed,
        estimate=est.position,
        error_cm=err,
        stops=est.stops,
        samples_used=est.samples_used,
        travel_cm=car.travel,
        travel_s=car.t,
        collisions=collisions,
        min_clearance_cm=min_clr,
        success=err <= world.settings.success_cm,
        wall_s=time.perf_counter() - t0,
        strength_estimate=est.strength,
        reason=reason,
        measurements=meas,
        path=path,
        final=est,
        decisions=decisions,
        strategy=strat,
        stop_points=np.array([[m["x"], m["y"]] for m in meas]).reshape(-1, 2),
        sources_estimate=[tuple(map(float, t)) for t in est_src],  # type: ignore[misc]
        k_posterior=list(est.k_posterior),
        source_errors_cm=src_err,
        k_correct=k_ok,
    )


def arena_start(path: str | Path) -> tuple[float, float, float]:
    """The documented start pose of a scorecard arena: a ``# start = [x, y, theta_deg]``
    comment line in the file (the paper-like arena: (15, 15, 45 deg))."""
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        t = line.strip().lstrip("#").strip()
        if t.startswith("start") and "=" in t:
            vals = t.split("=", 1)[1].strip().strip("[]").split(",")
            x, y, th = (float(v) for v in vals[:3])
            return (x, y, math.radians(th))
    return (15.0, 15.0, math.radians(45.0))


def summarize(results: Sequence[RunResult]) -> dict[str, float]:
    """Success rate, median/95th-percentile error, median stops/travel over ``results``."""
    e = np.array([r.error_cm for r in results])
    return {
        "runs": float(len(results)),
        "success": float(np.mean([r.success for r in results])) if results else math.nan,
        "within_6cm": float(np.mean(e <= 6.0)) if results else math.nan,
        "median_error_cm": float(np.median(e)) if results else math.nan,
        "p95_error_cm": float(np.percentile(e, 95)) if results else math.nan,
        "median_stops": float(np.median([r.stops for r in results])) if results else math.nan,
        "median_travel_cm": float(np.median([r.travel_cm for r in results]))
        if results
        else math.nan,
        "collisions": float(sum(r.collisions for r in results)),
    }


def scorecard(
    arenas: Sequence[str | Path],
    seeds: int = 10,
    algorithms: Sequence[str] = ("reciprocity", "gradient", "bayes"),
    settings: HarnessSettings | None = None,
) -> list[RunResult]:
    """arenas x seeds x algorithms on the harness; each arena's start from its file."""
    s = settings or HarnessSettings()
    out: list[RunResult] = []
    for a in arenas:
        world = build_world(a, s)
        start = arena_start(a)
        for alg in algorithms:
            for seed in range(seeds):
                out.append(run_harness(world, alg, start, seed))
    return out


def with_settings(s: HarnessSettings, **kw: Any) -> HarnessSettings:
    """``dataclasses.replace`` for harness settings."""
    return replace(s, **kw)


# -- the scorecard proper (harness or whole lockstep missions) ---------------------------

#: Scorecard success: estimate within this many cm (the Bayesian acceptance is 5 cm).
SUCCESS_CM = 5.0


def scorecard_arenas(folder: str | Path | None = None) -> list[Path]:
    """The scorecard's arenas: ``paper-like.toml`` and every ``score-*.toml`` in ``folder``
    (default: the arenas the package ships)."""
    f = Path(folder) if folder is not None else resources.arena("paper-like").parent
    out = [f / "paper-like.toml"] if (f / "paper-like.toml").exists() else []
    return out + sorted(f.glob("score-*.toml"))


def repeat_stops(r: RunResult) -> int:
    """Stops of a harness run that measured a point for the third time or more (within
    ``REPEAT_RADIUS_CM`` of two earlier stops) without their decision's reason saying so
    (the no-stall rule; a mission's summary counts the same as ``repeat_stops_unexplained``).
    ``r.decisions[k]`` led to stop k."""
    near = earlier_nearby(r.stop_points, REPEAT_RADIUS_CM)
    return int(sum(1 for k, n in enumerate(near)
                   if n >= 2 and REPEAT_TAG not in r.decisions[k].reason))


def mission_available() -> bool:
    """Is the mission engineer's whole-mission ``groundstation.mission.simulate`` there?"""
    try:
        from groundstation.mission import simulate  # noqa: F401
    except ImportError:
        return False
    return True


def run_one(
    arena: str | Path,
    algorithm: str,
    seed: int,
    engine: str = "harness",
    world: World | None = None,
    say: Any = None,
    reverse: bool = True,
) -> dict[str, Any]:
    """One scorecard run as a row dict (arena, algorithm, seed, error_cm, stops, travel_cm,
    collisions, min_clearance_cm, strength_estimate, wall_s, engine, reverse).

    ``reverse`` (missions only): the mission's planner falls back to reversing
    (``PlannerSettings.reverse_fallback``, the default); False drives forwards only, the
    baseline of the reversing comparison in ``docs/discovery.md``. The harness drives
    geodesics and ignores it."""
    start = arena_start(arena)
    if engine == "mission":
        from groundstation.mission import simulate
        from groundstation.mission.station import MissionSettings
        from groundstation.planning.arena import load_arena as _load
        from groundstation.planning.planner import PlannerSettings

        a = _load(arena)
        assert a.source is not None, f"{arena} has no [source]"
        src = (float(a.source.position[0]), float(a.source.position[1]))
        res = simulate(
            arena=arena,
            source=src,
            start=(start[0], start[1], math.degrees(start[2])),
            algorithm=algorithm,
            strength=float(a.source.strength),
            seed=seed,
            say=say or (lambda _m: None),
            settings=MissionSettings(algorithm=algorithm,
                                     planner=PlannerSettings(reverse_fallback=reverse)),
        )
        return {
            "arena": a.name,
            "algorithm": algorithm,
            "seed": seed,
            "engine": engine,
            "error_cm": float(res["error_cm"]),
            "stops": int(res.get("stops", 0)),
            "travel_cm": float(res.get("travel_cm", math.nan)),
            "collisions": int(res.get("collisions", 0)),
            "min_clearance_cm": float(res.get("min_clearance_cm", math.nan)),
            "strength_estimate": float(res.get("strength_estimate") or math.nan),
            "wall_s": float(res.get("wall_s", math.nan)),
            "phase": str(res.get("phase", "")),
            "repeat_stops": int(res.get("repeat_stops_unexplained", 0)),
            "reverse": reverse,
            "reverse_plans": int(res.get("reverse_plans", 0)),
        }
    w = world or build_world(arena)
    r = run_harness(w, algorithm, start, seed)
    return {
        "arena": r.arena,
        "algorithm": algorithm,
        "seed": seed,
        "engine": engine,
        "error_cm": r.error_cm,
        "stops": r.stops,
        "travel_cm": r.travel_cm,
        "collisions": r.collisions,
        "min_clearance_cm": r.min_clearance_cm,
        "strength_estimate": r.strength_estimate,
        "wall_s": r.wall_s,
        "phase": r.reason,
        "repeat_stops": repeat_stops(r),
    }


_WORLDS: dict[str, World] = {}


def _job(arena: str, algorithm: str, seed: int, engine: str, reverse: bool = True
         ) -> dict[str, Any]:
    """One run in a worker process (pool or Dask): the harness world is built once per
    arena and process, as the serial loop builds it once per arena."""
    world = None
    if engine == "harness":
        world = _WORLDS.get(arena)
        if world is None:
            world = _WORLDS[arena] = build_world(arena)
    return run_one(arena, algorithm, seed, engine, world, reverse=reverse)


def run_scorecard(
    arenas: Sequence[str | Path],
    seeds: int,
    algorithms: Sequence[str],
    engine: str = "harness",
    say: Any = None,
    workers: int = 1,
    dask_address: str | None = None,
    reverse: bool = True,
) -> list[dict[str, Any]]:
    """arenas x seeds x algorithms; rows as :func:`run_one` (``reverse`` as there), in that
    order.

    ``workers`` > 1 spreads the runs over a process pool on this machine, ``dask_address``
    (a scheduler address, e.g. ``tcp://10.0.0.5:8786``) over a Dask cluster (needs
    ``dask[distributed]``). Every run depends on its seed only, so the rows are the same as
    the serial run's (apart from ``wall_s``) and come back in the serial order; ``say`` gets
    one progress line per finished run, ``[k/n]`` in the order they finish."""
    jobs = [(str(a), alg, seed) for a in arenas for alg in algorithms for seed in range(seeds)]

    def report(k: int, row: dict[str, Any]) -> None:
        if say is not None:
            say(
                f"[{k}/{len(jobs)}] {row['arena']} {row['algorithm']} seed {row['seed']}: "
                f"error {row['error_cm']:.2f} cm, {row['stops']} stops, "
                f"travel {row['travel_cm']:.0f} cm"
            )

    if dask_address is not None:
        from dask.distributed import Client, as_completed

        with Client(dask_address) as client:
            futures = [client.submit(_job, a, alg, seed, engine, reverse, pure=False)
                       for a, alg, seed in jobs]
            for k, fut in enumerate(as_completed(futures), 1):
                report(k, fut.result())
            return [f.result() for f in futures]
    if workers > 1:
        import concurrent.futures as cf
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futs = [pool.submit(_job, a, alg, seed, engine, reverse) for a, alg, seed in jobs]
            for k, fut in enumerate(cf.as_completed(futs), 1):
                report(k, fut.result())
            return [f.result() for f in futs]
    rows = []
    worlds: dict[str, World] = {}
    for k, (a, alg, seed) in enumerate(jobs, 1):
        world = None
        if engine == "harness":
            world = worlds.get(a)
            if world is None:
                world = worlds[a] = build_world(a)
        row = run_one(a, alg, seed, engine, world, reverse=reverse)
        rows.append(row)
        report(k, row)
    return rows


# -- several sources: the two-source scorecard -------------------------------------------

#: the two-source study's pairs: separation (cm) and strength ratio ranges
PAIR_SEPARATION = (15.0, 60.0)
PAIR_RATIO = (1.0 / 3.0, 3.0)


def source_pair(arena: str | Path, seed: int, margin: float = 10.0) -> list[tuple[float, float, float]]:
    """Two true sources for ``arena`` and ``seed`` (deterministic): the arena's own source
    (strength 1) and a second one 15-60 cm away in a uniform direction, strength ratio
    log-uniform in 1:3..3:1, both at least ``margin`` cm from walls and obstacles."""
    a = load_arena(arena)
    assert a.source is not None, f"{arena} has no [source]"
    x0, y0 = float(a.source.position[0]), float(a.source.position[1])
    rng = np.random.default_rng(10_000 + seed)
    for _ in range(10_000):
        d = rng.uniform(*PAIR_SEPARATION)
        ang = rng.uniform(0.0, 2 * math.pi)
        x1, y1 = x0 + d * math.cos(ang), y0 + d * math.sin(ang)
        if not (margin <= x1 <= a.width - margin and margin <= y1 <= a.height - margin):
            continue
        from groundstation.planning.arena import clearance_at

        if clearance_at(a, np.array([[x1, y1]]))[0] < margin:
            continue
        ratio = math.exp(rng.uniform(math.log(PAIR_RATIO[0]), math.log(PAIR_RATIO[1])))
        return [(x0, y0, 1.0), (x1, y1, ratio)]
    raise ValueError(f"{arena}: no free second source found")


def run_multi_one(arena: str | Path, k_true: int, seed: int,
                  world: World | None = None,
                  settings: BayesMultiSettings | None = None) -> dict[str, Any]:
    """One run of the multi-source mode on the harness: ``k_true`` = 1 (the arena's source)
    or 2 (:func:`source_pair`); a row dict (arena, k_true, seed, k_estimate, k_correct,
    source_errors_cm, error_cm (the largest; inf when K is wrong), stops, travel_cm,
    collisions, p_k, wall_s, phase (why it stopped), stop_points)."""
    srcs = source_pair(arena, seed) if k_true == 2 else None
    w = world if (world is not None and k_true == 1) else build_world(arena, sources=srcs)
    r = run_harness(w, "bayes-multi", arena_start(arena), seed, settings)
    return {
        "arena": r.arena, "algorithm": "bayes-multi", "k_true": k_true, "seed": seed,
        "sources": [list(t) for t in w.sources],
        "k_estimate": len(r.sources_estimate), "k_correct": r.k_correct,
        "sources_estimate": [list(t) for t in r.sources_estimate],
        "source_errors_cm": r.source_errors_cm, "error_cm": r.error_cm, "stops": r.stops,
        "travel_cm": r.travel_cm, "collisions": r.collisions, "p_k": r.k_posterior,
        "wall_s": r.wall_s, "phase": r.reason,
        "stop_points": [list(map(float, p)) for p in r.stop_points],
    }


def _multi_job(arena: str, k: int, seed: int,
               settings: BayesMultiSettings | None) -> dict[str, Any]:
    """:func:`run_multi_one` in a worker process (one world per process and arena)."""
    w1 = None
    if k == 1:
        w1 = _WORLDS.get(arena)
        if w1 is None:
            w1 = _WORLDS[arena] = build_world(arena)
    return run_multi_one(arena, k, seed, w1, settings)


def run_multi_scorecard(arenas: Sequence[str | Path], seeds: int | Sequence[int],
                        k_values: Sequence[int] = (1, 2), say: Any = None, workers: int = 1,
                        settings: BayesMultiSettings | None = None) -> list[dict[str, Any]]:
    """arenas x K x seeds of :func:`run_multi_one`; ``seeds``: a count (0..seeds-1) or the
    seeds themselves. ``workers`` > 1 spreads the runs over a process pool (each run depends
    on its seed only: the same rows as the serial run's apart from ``wall_s``, in the serial
    order); ``say`` gets one line per finished run."""
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    jobs = [(str(a), k, seed) for a in arenas for k in k_values for seed in seed_list]

    def report(row: dict[str, Any]) -> None:
        if say is not None:
            say(f"{row['arena']} K={row['k_true']} seed {row['seed']}: K est "
                f"{row['k_estimate']}, errors "
                f"{', '.join(f'{e:.1f}' for e in row['source_errors_cm'])} cm, "
                f"{row['stops']} stops")

    if workers > 1:
        import concurrent.futures as cf
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futs = [pool.submit(_multi_job, a, k, seed, settings) for a, k, seed in jobs]
            for fut in cf.as_completed(futs):
                report(fut.result())
            return [f.result() for f in futs]
    rows = []
    for a, k, seed in jobs:
        row = _multi_job(a, k, seed, settings)
        rows.append(row)
        report(row)
    return rows


def multi_summary_rows(rows: Sequence[dict[str, Any]], success_cm: float = SUCCESS_CM
                       ) -> list[dict[str, Any]]:
    """Per (arena, K) and over all arenas: runs, K right, all sources within
    ``success_cm`` and K right, median and p95 of the per-source errors, median stops."""
    out = []
    keys = list(dict.fromkeys((r["arena"], r["k_true"]) for r in rows))
    ks = list(dict.fromkeys(r["k_true"] for r in rows))
    for arena, k in [*keys, *[("all", k) for k in ks]]:
        sel = [r for r in rows if r["k_true"] == k and (arena == "all" or r["arena"] == arena)]
        errs = np.array([e for r in sel for e in r["source_errors_cm"]])
        ok = [r["k_correct"] and max(r["source_errors_cm"]) <= success_cm for r in sel]
        out.append({
            "arena": arena, "k_true": k, "runs": len(sel),
            "k_correct": float(np.mean([r["k_correct"] for r in sel])),
            "success": float(np.mean(ok)),
            "median_error_cm": float(np.median(errs)),
            "p95_error_cm": float(np.percentile(errs, 95)),
            "median_stops": float(np.median([r["stops"] for r in sel])),
            "collisions": int(sum(r["collisions"] for r in sel)),
        })
    return out


def multi_scorecard_markdown(summary: Sequence[dict[str, Any]], seeds: int | str) -> str:
    """The multi-source scorecard table (Markdown); ``seeds``: how many per arena and K (or
    which, e.g. ``"10 (10-19)"``)."""
    lines = [
        f"Engine: the algorithm-level harness, `bayes-multi`; {seeds} seeds per arena and K; "
        f"K = 2: the arena's source and a second one {PAIR_SEPARATION[0]:g}-"
        f"{PAIR_SEPARATION[1]:g} cm away, strength ratio 1:3..3:1 (`source_pair`); success = "
        f"K right and every source within {SUCCESS_CM:g} cm.",
        "",
        "| arena | true K | runs | K right | success | median error cm | p95 error cm | "
        "median stops | collisions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['arena']} | {s['k_true']} | {s['runs']} | {s['k_correct']:.0%} | "
            f"{s['success']:.0%} | {s['median_error_cm']:.2f} | {s['p95_error_cm']:.2f} | "
            f"{s['median_stops']:.1f} | {s['collisions']} |"
        )
    return "\n".join(lines)


def summary_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (arena, algorithm) and per algorithm over all arenas ("all"): success rate
    (<= SUCCESS_CM), fraction within 6 cm, median and 95th-percentile error, median stops
    and travel, collisions."""
    out = []
    keys = list(dict.fromkeys((r["arena"], r["algorithm"]) for r in rows))
    algs = list(dict.fromkeys(r["algorithm"] for r in rows))
    for arena, alg in [*keys, *[("all", a) for a in algs]]:
        sel = [r for r in rows if r["algorithm"] == alg and (arena == "all" or r["arena"] == arena)]
        e = np.array([r["error_cm"] for r in sel])
        out.append(
            {
                "arena": arena,
                "algorithm": alg,
                "runs": len(sel),
                "success": float(np.mean(e <= SUCCESS_CM)),
                "within_6cm": float(np.mean(e <= 6.0)),
                "median_error_cm": float(np.median(e)),
                "p95_error_cm": float(np.percentile(e, 95)),
                "median_stops": float(np.median([r["stops"] for r in sel])),
                "median_travel_cm": float(np.median([r["travel_cm"] for r in sel])),
                "collisions": int(sum(r["collisions"] for r in sel)),
                "repeat_runs": int(sum(1 for r in sel if r.get("repeat_stops", 0) > 0)),
            }
        )
    return out


def scorecard_markdown(summary: Sequence[dict[str, Any]], engine: str, seeds: int) -> str:
    """The scorecard table (Markdown)."""
    what = (
        "whole lockstep missions (`groundstation sim`)"
        if engine == "mission"
        else "the algorithm-level harness (groundstation/eval/scorecard.py), NOT whole missions"
    )
    lines = [
        f"Engine: {what}; {seeds} seeds per arena and algorithm; success = error <= "
        f"{SUCCESS_CM:g} cm.",
        "",
        "| arena | algorithm | runs | success | <= 6 cm | median error cm | p95 error cm | "
        "median stops | median travel cm | collisions | runs with unexplained repeat stops |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summary:
        lines.append(
            f"| {s['arena']} | {s['algorithm']} | {s['runs']} | {s['success']:.0%} | "
            f"{s['within_6cm']:.0%} | {s['median_error_cm']:.2f} | {s['p95_error_cm']:.2f} | "
            f"{s['median_stops']:.1f} | {s['median_travel_cm']:.0f} | {s['collisions']} | "
            f"{s.get('repeat_runs', 0)} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m groundstation.eval.scorecard --arena A.toml --algorithm NAME --seeds N``: one
    arena and algorithm on the harness, from the arena's documented start; prints the runs
    and the summary."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m groundstation.eval.scorecard", description=main.__doc__)
    p.add_argument("--arena", default=str(resources.arena("paper-like")))
    p.add_argument("--algorithm", default="bayes", choices=["reciprocity", "gradient", "bayes"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--h", type=float, default=1.0)
    a = p.parse_args(argv)
    w = build_world(a.arena, HarnessSettings(h=a.h))
    st = arena_start(a.arena)
    rs = []
    for seed in range(a.seeds):
        r = run_harness(w, a.algorithm, st, seed)
        rs.append(r)
        print(
            f"seed {seed}: error {r.error_cm:.2f} cm, {r.stops} stops, travel "
            f"{r.travel_cm:.0f} cm, strength {r.strength_estimate:.3f}, {r.reason}"
        )
    s = summarize(rs)
    ok10 = float(np.mean([r.error_cm <= 6.0 and r.stops <= 10 for r in rs]))
    print({k: round(v, 3) for k, v in s.items()} | {"within_6cm_in_10_stops": round(ok10, 3)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
