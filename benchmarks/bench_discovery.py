"""Discovery: estimator update per sample, decision times, and the scorecard (harness).

Times are medians of several runs on the paper-like arena at a 1 cm grid; the baseline is one
Poisson solve (one adjoint problem (3)) measured in the same run. The scorecard below runs on
the algorithm-level harness (``groundstation/eval/scorecard.py``), then the Bayesian mode again in
whole lockstep missions (``groundstation bench-discovery --engine mission``;
``DISCOVERY_MISSION_SEEDS`` seeds, default 2, 0 to skip).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.eval.scorecard import (
    HarnessSettings,
    _geodesic_path,
    arena_start,
    build_world,
    fig3_adc,
    run_harness,
    run_scorecard,
    scorecard_arenas,
    scorecard_markdown,
    summary_rows,
)
from groundstation.planning.discovery import BayesSettings, GradientSettings, make_strategy

ROOT = Path(__file__).resolve().parents[1]


def _median_time(fn: Callable[[], object], repeats: int = 5) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _timings() -> list[tuple[str, str, float, float]]:
    w = build_world(ROOT / "arenas" / "paper-like.toml", HarnessSettings(h=1.0))
    start = (15.0, 15.0, math.radians(45.0))
    pts = _geodesic_path(w, (15.0, 15.0), (84.0, 60.0))
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    sd = np.arange(0.5, cum[-1], 0.5)
    path = np.stack([np.interp(sd, cum, pts[:, 0]), np.interp(sd, cum, pts[:, 1])], axis=1)
    rng = np.random.default_rng(0)
    u = w.u_true(path) * np.exp(rng.normal(0, 0.08, len(path)))
    su = 0.08 * u
    baseline = _median_time(lambda: w.solver.solve((70.0, 70.0)), 9)

    def per_sample(xy: np.ndarray, us: np.ndarray, sus: np.ndarray, sats: np.ndarray,
                   ts: np.ndarray) -> tuple[float, Any]:
        """Median over 3 runs (after a warm-up for numba) of the time per sample to feed
        these samples to a fresh Bayes strategy and fold them in; and the last strategy."""
        per: list[float] = []
        last: Any = None
        for rep in range(4):
            strat = make_strategy("bayes", w.problem(start), BayesSettings())
            strat._process()  # type: ignore[attr-defined]
            t0 = time.perf_counter()
            for k in range(len(xy)):
                strat.observe_sample(float(xy[k, 0]), float(xy[k, 1]), float(us[k]),
                                     float(sus[k]), bool(sats[k]), float(ts[k]))
            strat._process()  # type: ignore[attr-defined]
            if rep:
                per.append((time.perf_counter() - t0) / len(xy))
            last = strat
        return statistics.median(per), last

    t_sample, b = per_sample(path, u, su, np.zeros(len(path), dtype=bool),
                             np.arange(len(path)) / 30)

    def post() -> None:
        b._post = None
        b.region_area()

    # near the source: readings at or above the censoring level enter through the ADC
    # likelihood (one l-cell row per 2 cm bin); a circle of radius 6 cm around the source
    ang = np.linspace(0.0, 2 * math.pi, 76)[:-1]
    ring = np.stack([70.21 + 6.0 * np.cos(ang), 70.21 + 6.0 * np.sin(ang)], axis=1)
    adc_true = np.clip(
        np.rint(fig3_adc(np.rint(w.floormap.gray_from_u(w.u_true(ring))), w.settings)), 0, 1023
    )
    ur, sur, satr = w.signal.u_from_adc(adc_true + rng.normal(0, 12.0, len(ring)))
    t_near, _ = per_sample(ring, np.asarray(ur), np.asarray(sur), np.asarray(satr),
                           np.arange(len(ring), dtype=float))

    t_post = _median_time(post)
    t_decide = _median_time(lambda: b.next_target(), 3)
    t_init = _median_time(lambda: make_strategy("bayes", w.problem(start), BayesSettings()), 3)
    r = make_strategy("reciprocity", w.problem(start))
    zs = [(15.0 + 12 * k, 15.0) for k in range(5)]

    def stops() -> None:
        for z in zs:
            r.observe_stop(z[0], z[1], float(w.u_true(np.array([z]))[0]), 1e-4, False, 15)

    t_rec = _median_time(stops, 3) / len(zs)
    n = len(path)
    return [
        ("Poisson solve, one adjoint (3) (baseline)", "141 x 141, h = 1 cm", baseline, 1.0),
        (
            f"Bayes: update per sample (amortized over {n} path samples)",
            "h = 1 cm, 2 cm bins",
            t_sample,
            t_sample / baseline,
        ),
        (
            f"Bayes: update per sample near the source (ADC likelihood, {len(ring)} samples "
            "on a 6 cm circle)",
            "h = 1 cm, 2 cm bins",
            t_near,
            t_near / baseline,
        ),
        ("Bayes: posterior + 95 % region (stopping rule)", "h = 1 cm", t_post, t_post / baseline),
        (
            "Bayes: next-target decision (info gain + travel time)",
            "h = 1 cm",
            t_decide,
            t_decide / baseline,
        ),
        (
            "Bayes: construction (reachable mask, candidates, geodesic graph)",
            "h = 1 cm",
            t_init,
            t_init / baseline,
        ),
        (
            "Algorithm 1: one stop (solve, (7), (8), area, next point)",
            "h = 1 cm",
            t_rec,
            t_rec / baseline,
        ),
    ]


def algorithm2_paper_experiment(seeds: int) -> list[str]:
    """The paper's Algorithm 2 experiment on the harness: the paper-like arena from the
    paper's start (15, 15, 45 deg), sigma = 12 ADC, ``seeds`` seeds, for each preset of
    :meth:`GradientSettings.preset`. Target: <= 20 samplings and >= 90 % within 5 cm."""
    arena = ROOT / "arenas" / "paper-like.toml"
    w = build_world(arena)
    start = arena_start(arena)
    lines = [
        "| preset | seeds | within 5 cm | <= 20 samplings | both | median error cm | "
        "median samplings | max samplings |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("paper", "fast"):
        e, n = [], []
        for seed in range(seeds):
            r = run_harness(w, "gradient", start, seed, GradientSettings.preset(name))
            e.append(r.error_cm)
            n.append(r.stops)
        ea, na = np.array(e), np.array(n)
        lines.append(
            f"| {name} | {seeds} | {np.mean(ea <= 5):.0%} | {np.mean(na <= 20):.0%} | "
            f"{np.mean((ea <= 5) & (na <= 20)):.0%} | {np.median(ea):.2f} | "
            f"{np.median(na):.0f} | {na.max()} |"
        )
    return lines


def run() -> str:
    rows = _timings()
    lines = [
        "## Source discovery",
        "",
        "Estimator and decision times on the paper-like arena (median of several runs; ratio "
        "to one Poisson solve measured in the same run). Target: <= 2 ms per sample at 1 cm.",
        "",
        "| what | grid | median | ratio to baseline |",
        "|---|---|---|---|",
    ]
    for what, grid, t, ratio in rows:
        lines.append(f"| {what} | {grid} | {t * 1e3:.2f} ms | {ratio:.2f} |")
    seeds = int(os.environ.get("DISCOVERY_SEEDS", "10"))
    arenas = scorecard_arenas(ROOT / "arenas")
    res = run_scorecard(arenas, seeds, ("reciprocity", "gradient", "bayes"), "harness")
    summary = summary_rows(res)
    try:
        from groundstation.eval.figures_discovery import fig_scorecard

        fig_dir = Path(os.environ.get("BENCH_OUT_DIR", str(ROOT / "docs")))
        fig_scorecard([s for s in summary if s["arena"] != "all"],
                      fig_dir / "discovery-scorecard.png")
        fig_note = "Figure: `discovery-scorecard.png`, beside this file."
    except Exception as exc:  # the table matters more than the figure
        fig_note = f"(figure not written: {exc})"
    lines += [
        "",
        "### Discovery scorecard",
        "",
        scorecard_markdown(summary, "harness", seeds),
        "",
        fig_note,
    ]
    g_seeds = int(os.environ.get("DISCOVERY_GRADIENT_SEEDS", "40"))
    lines += [
        "",
        "### Algorithm 2, the paper's experiment (harness)",
        "",
        "Paper-like arena from the paper's start (15, 15, 45 deg), sigma = 12 ADC; a sampling "
        "is a stop (the paper: 8 signal measurements and 5 gradients, 18 samplings, 5.0 cm). "
        "Target: <= 20 samplings and >= 90 % within 5 cm.",
        "",
        *algorithm2_paper_experiment(g_seeds),
    ]
    # the same arenas in whole lockstep missions (emulated car, camera, tracker, calibration,
    # HJ planner, controller): the Bayesian mode and Algorithm 1, a few seeds (~25-45 s a
    # mission); the last column is the no-stall rule's check
    mseeds = int(os.environ.get("DISCOVERY_MISSION_SEEDS", "2"))
    malgs = tuple(os.environ.get("DISCOVERY_MISSION_ALGORITHMS", "bayes,reciprocity").split(","))
    if mseeds > 0:
        mres = run_scorecard(arenas, mseeds, malgs, "mission")
        lines += [
            "",
            f"### Discovery scorecard, whole missions ({', '.join(malgs)})",
            "",
            scorecard_markdown(summary_rows(mres), "mission", mseeds),
        ]
    return "\n".join(lines)
