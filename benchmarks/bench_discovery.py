"""Discovery: estimator update per sample (and its growth with the grid), decision times
(beside the former Python decision), the multi-source mode, and the scorecards (harness).

Times are medians of several runs on the paper-like arena at a 1 cm grid; the baseline is one
Poisson solve (one adjoint problem (3)) measured in the same run. The scorecard below runs on
the algorithm-level harness (``groundstation/eval/scorecard.py``), then the Bayesian mode again in
whole lockstep missions (``groundstation bench-discovery --engine mission``;
``DISCOVERY_MISSION_SEEDS`` seeds, default 2, 0 to skip).
"""

from __future__ import annotations

import functools
import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.eval.scorecard import (
    HarnessSettings,
    _geodesic_path,
    arena_start,
    build_world,
    fig3_adc,
    multi_scorecard_markdown,
    multi_summary_rows,
    run_harness,
    run_multi_scorecard,
    run_scorecard,
    scorecard_arenas,
    scorecard_markdown,
    summary_rows,
)
from groundstation.planning.discovery import (
    BayesMultiSettings,
    BayesSettings,
    GradientSettings,
    make_strategy,
)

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

    def decide() -> None:
        b._tree_cache = None  # a decision at a new pose: its Dijkstra tree included
        b.next_target()

    decide()
    t_decide = _median_time(decide, 5)
    t_decide_py = _median_time(lambda: _decision_python(b), 3)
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
            "Bayes: the same decision, the former Python loop (a leg and a pairwise bound "
            "per candidate, no pruning)",
            "h = 1 cm",
            t_decide_py,
            t_decide_py / baseline,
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


def _decision_python(b: Any) -> tuple[float, float]:
    """The Bayesian decision as it was before the compiled kernels (the reference the
    benchmark compares with): two Dijkstra runs, each candidate's leg walked in Python and
    its pairwise information bound computed by :func:`pairwise_information`; returns the
    best target."""
    import scipy.sparse.csgraph as csgraph

    from groundstation.planning.discovery.bayes import pairwise_information

    s = b.settings
    x, y, th = b.pose
    geo = b.geo.from_point((x, y))
    ci = np.rint(b.cand_xy[:, 1] / b.h).astype(np.int64)
    cj = np.rint(b.cand_xy[:, 0] / b.h).astype(np.int64)
    bearing = np.arctan2(b.cand_xy[:, 1] - y, b.cand_xy[:, 0] - x)
    turn = np.abs((bearing - th + np.pi) % (2 * np.pi) - np.pi)
    tt = (geo[ci, cj] + 0.5 * b.problem.turning_radius * turn) / b.problem.speed + s.stop_time_s
    g = b.geo
    k = g.nearest_node(b.pose[:2])
    dist, pred = csgraph.dijkstra(g.graph, directed=False, indices=k, return_predecessors=True)
    fi, fj = b._geo_ij
    hop = math.hypot(fj[k] * b.h - x, fi[k] * b.h - y)
    legs = []
    for node in b._cand_node:
        chain, v = [], int(node)
        while v >= 0:
            chain.append(v)
            if v == k:
                break
            v = int(pred[v])
        if node < 0 or v != k:
            legs.append((np.zeros(0, dtype=np.int64), np.zeros(0)))
            continue
        ch = np.array(chain[::-1], dtype=np.int64)
        step = np.empty(ch.size)
        step[0] = hop
        step[1:] = dist[ch[1:]] - dist[ch[:-1]]
        bb = np.floor((dist[ch] + hop) / s.bin_cm).astype(np.int64)
        first = np.concatenate([[True], bb[1:] != bb[:-1]])
        legs.append((ch[first], np.add.reduceat(step, np.flatnonzero(first)) / s.bin_cm))
    ends = b._cand_node
    used = np.unique(np.concatenate([ends[ends >= 0], *[nd for nd, _ in legs]]))
    pos = np.full(fi.size, -1, dtype=np.int64)
    pos[used] = np.arange(used.size)
    f, w, var_model, noise = b._predicted(used)
    n_bin = max(1.0, s.bin_cm / (b.problem.speed / s.sample_rate_hz))
    var_move, var_stop = noise / n_bin + var_model, noise / s.stop_samples + var_model
    ig = np.zeros(len(legs))
    for c, (nodes, bins) in enumerate(legs):
        pts = np.append(pos[nodes], pos[ends[c]])
        prec = np.append(bins / var_move[pos[nodes]], 1.0 / var_stop[pos[ends[c]]])
        ig[c] = pairwise_information(f[pts], prec, w)
    near = np.hypot(b.cand_xy[:, 0] - x, b.cand_xy[:, 1] - y) < s.min_target_distance
    rate = np.where(np.isfinite(tt) & ~near, ig / tt, -np.inf)
    j = int(np.argmax(rate))
    return float(b.cand_xy[j, 0]), float(b.cand_xy[j, 1])


def _growth() -> list[tuple[str, str, float, float]]:
    """The Bayesian update per sample against the number of grid cells (h = 2, 1, 0.5 cm),
    each beside one Poisson solve on the same grid."""
    out = []
    for h in (2.0, 1.0, 0.5):
        w = build_world(ROOT / "arenas" / "paper-like.toml", HarnessSettings(h=h, truth_refine=1))
        start = (15.0, 15.0, math.radians(45.0))
        pts = _geodesic_path(w, (15.0, 15.0), (84.0, 60.0))
        seg = np.hypot(*np.diff(pts, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        sd = np.arange(0.5, cum[-1], 0.5)
        path = np.stack([np.interp(sd, cum, pts[:, 0]), np.interp(sd, cum, pts[:, 1])], axis=1)
        u = w.u_true(path) * np.exp(np.random.default_rng(0).normal(0, 0.08, len(path)))
        base = _median_time(functools.partial(w.solver.solve, (70.0, 70.0)), 5)
        per = []
        for rep in range(3):
            strat = make_strategy("bayes", w.problem(start), BayesSettings())
            strat._process()  # type: ignore[attr-defined]
            t0 = time.perf_counter()
            for k in range(len(path)):
                strat.observe_sample(float(path[k, 0]), float(path[k, 1]), float(u[k]),
                                     0.08 * float(u[k]), False, k / 30)
            strat._process()  # type: ignore[attr-defined]
            if rep:
                per.append((time.perf_counter() - t0) / len(path))
        t = statistics.median(per)
        out.append((f"Bayes growth: update per sample, {int(w.free.sum())} free cells",
                    f"{w.free.shape[1]} x {w.free.shape[0]}, h = {h:g} cm", t, t / base))
    return out


def _multi_timings() -> list[tuple[str, str, float, float]]:
    """bayes-multi on the two-source paper-like world after four stops: one posterior over
    K = 1..3 (cells, exact, fine sites, polish) and one decision."""
    from groundstation.eval.scorecard import run_harness, source_pair

    arena = ROOT / "arenas" / "paper-like.toml"
    w = build_world(arena, sources=source_pair(arena, 2))
    base = _median_time(lambda: w.solver.solve((70.0, 70.0)), 9)
    settings = BayesMultiSettings(base=replace(BayesMultiSettings().base, max_stops=4))
    r = run_harness(w, "bayes-multi", (15.0, 15.0, math.radians(45.0)), 0, settings)
    b = r.strategy

    def fit() -> None:
        b._fit_cache = None
        b.fit()

    def decide() -> None:
        b._tree_cache = None
        b.next_target()

    t_fit = _median_time(fit, 3)
    t_dec = _median_time(decide, 3)
    return [
        ("bayes-multi: posterior over K = 1..3 (cells, exact, fine sites, polish)",
         f"h = 1 cm, {b.cell_node.size} cells", t_fit, t_fit / base),
        ("bayes-multi: next-target decision", "h = 1 cm", t_dec, t_dec / base),
    ]


#: Algorithm 2's presets in the tables below (``GradientSettings.preset``)
GRADIENT_PRESETS = ("paper", "fast", "fit")


def algorithm2_paper_experiment(seeds: int) -> list[str]:
    """The paper's Algorithm 2 experiment on the harness: the paper-like arena from the
    paper's start (15, 15, 45 deg), sigma = 12 ADC, for each preset of
    :meth:`GradientSettings.preset`, on seeds 0 .. seeds-1 (the ones the presets were
    tuned on) and the held-out seeds .. 2 seeds-1. Target: <= 20 samplings and >= 90 %
    within 5 cm."""
    arena = ROOT / "arenas" / "paper-like.toml"
    w = build_world(arena)
    start = arena_start(arena)
    lines = [
        "| preset | seeds | within 5 cm | <= 20 samplings | both | median error cm | "
        "median samplings | max samplings |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in GRADIENT_PRESETS:
        for lo in (0, seeds):
            e, n = [], []
            for seed in range(lo, lo + seeds):
                r = run_harness(w, "gradient", start, seed, GradientSettings.preset(name))
                e.append(r.error_cm)
                n.append(r.stops)
            ea, na = np.array(e), np.array(n)
            lines.append(
                f"| {name} | {lo}-{lo + seeds - 1} | {np.mean(ea <= 5):.0%} | "
                f"{np.mean(na <= 20):.0%} | {np.mean((ea <= 5) & (na <= 20)):.0%} | "
                f"{np.median(ea):.2f} | {np.median(na):.0f} | {na.max()} |"
            )
    return lines


def algorithm2_other_arenas(seeds: int) -> list[str]:
    """Algorithm 2's presets on the other scorecard arenas (harness, each arena's start,
    seeds 0 .. seeds-1): within 5 cm and the median stops."""
    lines = [
        "| arena | " + " | ".join(f"{p}: within 5 cm, median stops" for p in GRADIENT_PRESETS)
        + " |",
        "|---|" + "---|" * len(GRADIENT_PRESETS),
    ]
    for arena in scorecard_arenas(ROOT / "arenas"):
        if arena.name == "paper-like.toml":
            continue
        w = build_world(arena)
        start = arena_start(arena)
        cells = []
        for name in GRADIENT_PRESETS:
            rs = [run_harness(w, "gradient", start, seed, GradientSettings.preset(name))
                  for seed in range(seeds)]
            cells.append(f"{np.mean([r.error_cm <= 5 for r in rs]):.0%}, "
                         f"{np.median([r.stops for r in rs]):.0f}")
        lines.append(f"| {arena.stem} | " + " | ".join(cells) + " |")
    return lines


def run() -> str:
    rows = _timings() + _growth() + _multi_timings()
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
    # several sources: the multi-source mode on the harness, two sources and one
    multi_seeds = int(os.environ.get("DISCOVERY_MULTI_SEEDS", "10"))
    if multi_seeds > 0:
        mrows = run_multi_scorecard(
            arenas, multi_seeds, (2, 1),
            workers=int(os.environ.get("DISCOVERY_MULTI_WORKERS", "1")))
        lines += [
            "",
            "### Several sources (bayes-multi), harness",
            "",
            multi_scorecard_markdown(multi_summary_rows(mrows), multi_seeds),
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
        "",
        "The other scorecard arenas (harness, seeds 0-"
        f"{int(os.environ.get('DISCOVERY_GRADIENT_OTHER_SEEDS', '6')) - 1}):",
        "",
        *algorithm2_other_arenas(int(os.environ.get("DISCOVERY_GRADIENT_OTHER_SEEDS", "6"))),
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


def multi_study(argv: list[str] | None = None) -> int:
    """``python benchmarks/bench_discovery.py --seeds A-B [--k 2,1] [--workers N] [--json
    OUT]``: the multi-source study alone (``run_multi_scorecard`` on every scorecard arena,
    seeds A..B inclusive): one line per run as it finishes, then the Markdown table."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="bench_discovery.py", description=multi_study.__doc__)
    p.add_argument("--seeds", default="0-9", help="A-B: seeds A..B (inclusive)")
    p.add_argument("--k", default="2,1", help="true numbers of sources, comma-separated")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--json", default=None, help="write the rows here")
    a = p.parse_args(argv)
    try:
        lo, hi = (int(x) for x in a.seeds.split("-"))
        ks = tuple(int(k) for k in a.k.split(","))
    except ValueError:
        p.error(f"--seeds {a.seeds!r} / --k {a.k!r}: expected A-B and a list like 2,1")
    seeds = list(range(lo, hi + 1))
    rows = run_multi_scorecard(scorecard_arenas(ROOT / "arenas"), seeds, ks, say=print,
                               workers=a.workers)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, default=str))
    print(multi_scorecard_markdown(multi_summary_rows(rows), f"{len(seeds)} ({a.seeds})"))
    return 0


if __name__ == "__main__":
    raise SystemExit(multi_study())
