"""Several cars, one posterior (issue 19): the lockstep team scorecard.

Whole lockstep missions (``groundstation sim --cars N``: one ``firmware-sim --lockstep`` per
car, the real tracker on each car's rendered frames, one shared Bayesian posterior, targets
chosen jointly, separation holds) on the scorecard arenas, for N = 1, 2, 4 cars launched
beside the arena's start (24 cm apart). Reported per N: success (done, error <= 5 cm, no
collision with an obstacle or between cars), the median mission time and its ratio to one
car's (the baseline, measured in the same run), the minimum separation between cars (from
the true poses), the stops, the time the cars spent held for one another and the
back-offs, changes of target and crossing-leg changes of target of the path reservation. ``TEAM_SEEDS`` seeds per arena (default 1), ``TEAM_CARS``
(default ``1,2,4``).
"""

from __future__ import annotations

import math
import os
import statistics
from pathlib import Path
from typing import Any

from groundstation.eval.scorecard import arena_start, scorecard_arenas
from groundstation.mission.station import MissionSettings
from groundstation.mission.team import simulate_team, team_starts
from groundstation.planning.arena import load_arena

SUCCESS_CM = 5.0


def team_row(arena: Any, cars: int, seed: int, spread: bool = False) -> dict[str, Any]:
    """One team mission on ``arena`` (a path) as a row."""
    a = load_arena(arena)
    assert a.source is not None
    st = arena_start(arena)
    starts = team_starts(a, (st[0], st[1], math.degrees(st[2])), cars, spread=spread)
    r = simulate_team(arena=arena, settings=MissionSettings(algorithm="bayes", max_time=150.0),
                      source=(float(a.source.position[0]),
                                           float(a.source.position[1])),
                      starts=starts, strength=float(a.source.strength), seed=seed,
                      say=lambda _s: None)
    ok = r["phase"] == "done" and r["error_cm"] <= SUCCESS_CM and r["collisions"] == 0
    return {"arena": a.name, "cars": cars, "seed": seed, "phase": r["phase"], "spread": spread,
            "error_cm": r["error_cm"], "time_s": r["travel_s"], "stops": r["stops"],
            "collisions": r["collisions"], "car_contacts": r["car_contacts"],
            "min_separation_cm": r["min_separation_cm"],
            "min_clearance_cm": r["min_clearance_cm"], "success": ok, "wall_s": r["wall_s"],
            "hold_s": sum(p["separation_hold_s"] for p in r["per_car"]),
            "yields": len(r["yields"])}


def study(cars: list[int], seeds: int, say: Any = print, spread: bool = False
          ) -> list[dict[str, Any]]:
    rows = []
    for arena in scorecard_arenas():
        for seed in range(seeds):
            for n in cars:
                row = team_row(arena, n, seed, spread and n > 1)
                rows.append(row)
                say(f"[team] {row['arena']} N={n} seed {seed}: {row['phase']}, error "
                    f"{row['error_cm']:.2f} cm, {row['time_s']:.1f} s, {row['stops']} stops, "
                    f"min sep {row['min_separation_cm']}, collisions {row['collisions']}, "
                    f"wall {row['wall_s']:.0f} s")
    return rows


def table(rows: list[dict[str, Any]], cars: list[int], seeds: int, spread: bool = False
          ) -> str:
    base: dict[tuple[str, int], float] = {(r["arena"], r["seed"]): r["time_s"]
                                          for r in rows if r["cars"] == 1}
    lines = [
        "### " + ("Placed around the floor" if spread else "Launched together"),
        "",
        f"Whole lockstep missions on the scorecard arenas, {seeds} seed(s) each; "
        + ("car 0 at the arena's start, each other car at the free point farthest from the "
           "cars placed before (heading to the centre)" if spread else
           "the cars launched beside the arena's start, 24 cm apart") + ". Mission time: "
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
    lines += ["", "| arena | cars | seed | error cm | time s | stops | min separation cm "
              "| held for another car s (all cars) | back-offs + changes of target + crossings |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        ms = r["min_separation_cm"]
        lines.append(f"| {r['arena']} | {r['cars']} | {r['seed']} | {r['error_cm']:.2f} "
                     f"| {r['time_s']:.1f} | {r['stops']} | {'-' if ms is None else f'{ms:.1f}'} "
                     f"| {r['hold_s']:.1f} | {r['yields']} |")
    return "\n".join(lines)


def latency(cars: int, work: Path, shared: bool = True) -> dict[str, Any]:
    """A real-time team mission of ``cars`` cars over a Zenoh router (one ``firmware-sim``
    each; ``shared``: one ``firmware-sim camera`` that sees every car, each car with its own
    roof tag, else each car with its own camera): the summary of
    :func:`~groundstation.mission.teamrealtime.run_team_mission`."""
    from groundstation.mission.lockstep import DEFAULT_TESTBED, render_floor
    from groundstation.mission.station import MissionSettings
    from groundstation.mission.teamrealtime import run_team_mission
    from groundstation.sim.emucal import emulator_calibration
    from groundstation.sim.fleet import Fleet

    arena = Path(__file__).resolve().parents[1] / "arenas" / "paper-like.toml"
    a = load_arena(arena)
    assert a.source is not None
    floor = render_floor(arena, (float(a.source.position[0]), float(a.source.position[1])),
                         1.0, work / "floor")
    cal = emulator_calibration(work / "cache", DEFAULT_TESTBED, say=lambda _s: None)
    starts = team_starts(a, (15.0, 15.0, 45.0), cars)
    from groundstation.vision.testbed import load_testbed

    first_tag = load_testbed(DEFAULT_TESTBED).roof_tag.id if shared else None
    with open(work / f"emu-{cars}.err", "w") as err, Fleet(
            ["--arena", str(arena), "--floor", str(floor)], starts,
            prefix=f"bench{os.getpid()}/car", first_tag=first_tag).start(stderr=err) as fl:
        return run_team_mission(
            links=fl.links, cameras=fl.cameras, arena=arena, floor=floor, calibration=cal,
            testbed=DEFAULT_TESTBED, settings=MissionSettings(algorithm="bayes", max_time=60.0),
            starts=[(x, y, math.radians(t)) for x, y, t in starts], say=lambda _s: None,
            tags=fl.tags)


def latency_table(work: Path) -> str:
    lines = ["### ADC-to-command latency with several cars (real time, over a Zenoh router)",
             "",
             "The real-time team mission on the paper-like arena (cars launched beside "
             "(15, 15), one `firmware-sim` each, all on one router); from the link manager's "
             "read of a frame holding an ADC batch to the write of the command computed after "
             "it, over all cars' batches. Camera \"shared\": one `firmware-sim camera` at "
             "30 fps sees every car (each its own roof tag), the ground station tracks every "
             "tag in it (one decode per frame); \"per car\": each car's own 30 fps camera "
             "(the ground station decodes and tracks N streams). 1 car and the per-car "
             "cameras are the baselines of the same run; frames: camera frames with the "
             "car's tag found, summed over the cars.", "",
             "| cars | camera | batches | p50 ms | p99 ms | frames with the tag | mission s "
             "| phase |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for n, shared in ((1, True), (4, True), (4, False)):
        s = latency(n, work, shared)
        q = s["adc_to_command_ms"]
        ts = s["travel_s"]
        frames = sum(int(c["camera_frames"] or 0) for c in s["per_car"])
        lines.append(f"| {n} | {'shared' if shared else 'per car'} | {q['n']} "
                     f"| {q['p50']:.2f} | {q['p99']:.2f} | {frames} "
                     f"| {'-' if ts is None else f'{ts:.1f}'} | {s['phase']} |")
    return "\n".join(lines)


def run() -> str:
    import tempfile

    seeds = int(os.environ.get("TEAM_SEEDS", "1"))
    cars = [int(c) for c in os.environ.get("TEAM_CARS", "1,2,4").split(",")]
    parts = ["## Several cars, one posterior (issue 19)\n\n`python -m benchmarks --only team` "
             "(`TEAM_SEEDS`, `TEAM_CARS`, `TEAM_LAYOUTS=together,spread`, `TEAM_LATENCY=0` "
             "to skip the real-time part)."]
    layouts = os.environ.get("TEAM_LAYOUTS", "together,spread").split(",")
    if seeds > 0:
        for lay in layouts:
            rows = study(cars, seeds, spread=lay == "spread")
            parts.append(table(rows, cars, seeds, spread=lay == "spread"))
    else:
        parts.append("## Several cars, one posterior\n\nscorecard skipped (TEAM_SEEDS=0)")
    if os.environ.get("TEAM_LATENCY", "1") != "0":
        with tempfile.TemporaryDirectory(prefix="bench-team-") as d:
            parts.append(latency_table(Path(d)))
    return "\n\n".join(parts)


if __name__ == "__main__":
    print(run())
