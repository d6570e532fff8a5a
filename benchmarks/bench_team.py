"""Several cars, one posterior (issue 19): the lockstep team scorecard.

Whole lockstep missions (``groundstation sim --cars N``: one ``firmware-sim --lockstep`` per
car, the real tracker on each car's rendered frames, one shared Bayesian posterior, targets
chosen jointly, separation holds) on the scorecard arenas, for N = 1, 2, 4 cars launched
beside the arena's start (24 cm apart). Reported per N: success (done, error <= 5 cm, no
collision with an obstacle or between cars), the median mission time and its ratio to one
car's (the baseline, measured in the same run), the minimum separation between cars (from
the true poses) and the stops. ``TEAM_SEEDS`` seeds per arena (default 1), ``TEAM_CARS``
(default ``1,2,4``).
"""

from __future__ import annotations

import math
import os
import statistics
from typing import Any

from groundstation.eval.scorecard import arena_start, scorecard_arenas
from groundstation.mission.team import simulate_team, team_starts
from groundstation.planning.arena import load_arena

SUCCESS_CM = 5.0


def team_row(arena: Any, cars: int, seed: int) -> dict[str, Any]:
    """One team mission on ``arena`` (a path) as a row."""
    a = load_arena(arena)
    assert a.source is not None
    st = arena_start(arena)
    starts = team_starts(a, (st[0], st[1], math.degrees(st[2])), cars)
    r = simulate_team(arena=arena, source=(float(a.source.position[0]),
                                           float(a.source.position[1])),
                      starts=starts, strength=float(a.source.strength), seed=seed,
                      say=lambda _s: None)
    ok = r["phase"] == "done" and r["error_cm"] <= SUCCESS_CM and r["collisions"] == 0
    return {"arena": a.name, "cars": cars, "seed": seed, "phase": r["phase"],
            "error_cm": r["error_cm"], "time_s": r["travel_s"], "stops": r["stops"],
            "collisions": r["collisions"], "car_contacts": r["car_contacts"],
            "min_separation_cm": r["min_separation_cm"],
            "min_clearance_cm": r["min_clearance_cm"], "success": ok, "wall_s": r["wall_s"]}


def study(cars: list[int], seeds: int, say: Any = print) -> list[dict[str, Any]]:
    rows = []
    for arena in scorecard_arenas():
        for seed in range(seeds):
            for n in cars:
                row = team_row(arena, n, seed)
                rows.append(row)
                say(f"[team] {row['arena']} N={n} seed {seed}: {row['phase']}, error "
                    f"{row['error_cm']:.2f} cm, {row['time_s']:.1f} s, {row['stops']} stops, "
                    f"min sep {row['min_separation_cm']}, collisions {row['collisions']}, "
                    f"wall {row['wall_s']:.0f} s")
    return rows


def table(rows: list[dict[str, Any]], cars: list[int], seeds: int) -> str:
    base: dict[tuple[str, int], float] = {(r["arena"], r["seed"]): r["time_s"]
                                          for r in rows if r["cars"] == 1}
    lines = [
        "## Several cars, one posterior (lockstep team scorecard)",
        "",
        f"`python -m benchmarks --only team`: whole lockstep missions on the scorecard arenas, "
        f"{seeds} seed(s) each, the cars launched beside the arena's start. Mission time: "
        "from the first command to the decision that ended the mission (virtual s). Ratio: "
        "the median over missions of (team time / one car's time on the same arena and "
        "seed, measured in the same run).",
        "",
        "| cars | missions | success (<= 5 cm, no collision) | median error cm | median time s "
        "| time ratio vs 1 car | median stops | collisions | min separation cm |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for n in cars:
        rs = [r for r in rows if r["cars"] == n]
        if not rs:
            continue
        ratios = [r["time_s"] / base[(r["arena"], r["seed"])] for r in rs
                  if (r["arena"], r["seed"]) in base and base[(r["arena"], r["seed"])] > 0]
        seps = [r["min_separation_cm"] for r in rs if r["min_separation_cm"] is not None]
        lines.append(
            f"| {n} | {len(rs)} | {sum(r['success'] for r in rs)}/{len(rs)} "
            f"| {statistics.median(r['error_cm'] for r in rs):.2f} "
            f"| {statistics.median(r['time_s'] for r in rs):.1f} "
            f"| {statistics.median(ratios):.2f} "
            f"| {statistics.median(r['stops'] for r in rs):.0f} "
            f"| {sum(r['collisions'] for r in rs)} "
            f"| {min(seps):.1f} |" if seps else f"| {n} | {len(rs)} | - | - | - | - | - | - | - |")
    lines += ["", "| arena | cars | seed | error cm | time s | stops | min separation cm |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        ms = r["min_separation_cm"]
        lines.append(f"| {r['arena']} | {r['cars']} | {r['seed']} | {r['error_cm']:.2f} "
                     f"| {r['time_s']:.1f} | {r['stops']} | {'-' if ms is None else f'{ms:.1f}'} |")
    return "\n".join(lines)


def run() -> str:
    seeds = int(os.environ.get("TEAM_SEEDS", "1"))
    cars = [int(c) for c in os.environ.get("TEAM_CARS", "1,2,4").split(",")]
    if seeds <= 0:
        return "## Several cars, one posterior\n\nskipped (TEAM_SEEDS=0)"
    rows = study(cars, seeds)
    return table(rows, cars, seeds)


if __name__ == "__main__":
    print(run())
