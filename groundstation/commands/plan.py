"""``groundstation plan``: one HJ value-function solve and the optimal path from each start."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

#: Half of the car's width (config/testbed.toml [car] half_width), cm: the planner keeps the
#: car's reference point this far from obstacles and walls, plus h/2 for the solver's state
#: constraint, which is lenient by about half a grid cell (docs/numerics.md).
CAR_HALF_WIDTH = 1.9

#: The most (x, y, theta) nodes a ``--grid`` may ask for: the value function and its work
#: arrays take ~40 bytes a node (the default 1 cm x 5 deg grid of the testbed is 1.4e6).
MAX_GRID_NODES = 2e7


def register(sub: Any) -> None:
    p = sub.add_parser("plan", help="one HJ value-function solve and the optimal path from each start", description="One HJ value-function solve and the optimal path from each start. A path "
                       "reaches the target within the value function's arrival radius (its "
                       "target disk of 2 H widened by one cell: 3 H); a start whose value is "
                       "finite but which no collision-free path leaves reports value null and "
                       "the reason.")

    p.add_argument("--arena", required=True, metavar="A.toml")
    p.add_argument("--target", required=True, metavar="X,Y")
    p.add_argument("--start", required=True, action="append", metavar="X,Y,THETA_DEG")
    p.add_argument("--rho", type=float, default=15.0, metavar="R", help="min turning radius, cm")
    p.add_argument("--grid", default="1,5", metavar="H,DTHETA_DEG")
    p.add_argument("--scheme", default=None, metavar="NAME")
    p.add_argument("--reverse", action="store_true",
                   help="the car may also drive backwards (Reeds-Shepp value function; each "
                        "change of direction costs --switch-cost)")
    p.add_argument("--switch-cost", type=float, default=10.0, metavar="CM",
                   help="with --reverse: cost of each change of direction, cm of travel "
                        "(default 10)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(run=run)


def _floats(text: str, n: int, flag: str, what: str) -> list[float]:
    from groundstation.errors import UsageError as CliError

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise CliError(f"{flag}: expected {what}, got {text!r}")
    return vals


def run(args: argparse.Namespace) -> int:
    import functools

    import numpy as np

    from groundstation.errors import UsageError as CliError
    from groundstation.planning.arena import (
        ArenaError,
        clearance_at,
        inflate,
        is_free_point,
        load_arena,
    )
    from groundstation.planning.hj import SCHEMES, HJSettings, solve_value_function, warm_up
    from groundstation.planning.paths import PathSettings, extract_path, extract_path_rs

    try:
        arena = load_arena(args.arena)
    except ArenaError as exc:
        raise CliError(str(exc)) from exc
    tx, ty = _floats(args.target, 2, "--target", "X,Y in cm")
    if not is_free_point(arena, (tx, ty)):
        raise CliError(f"--target: ({tx:g}, {ty:g}) is outside the arena or inside an obstacle "
                       f"of {args.arena}")
    starts = []
    for s in args.start:
        sx, sy, sdeg = _floats(s, 3, "--start", "X,Y,THETA_DEG")
        if not is_free_point(arena, (sx, sy)):
            raise CliError(f"--start: ({sx:g}, {sy:g}) is outside the arena or inside an "
                           f"obstacle of {args.arena}")
        starts.append((sx, sy, sdeg))
    h, dth = _floats(args.grid, 2, "--grid", "H,DTHETA_DEG")
    scheme = args.scheme or "semi-lagrangian"
    if scheme not in SCHEMES:
        raise CliError(f"--scheme: must be one of {', '.join(SCHEMES)}, got {scheme!r}")
    if not (args.rho > 0 and math.isfinite(args.rho)):
        raise CliError("--rho: must be finite and > 0")
    if not h > 0 or h > min(arena.size) / 4:
        raise CliError(f"--grid: H must be > 0 and at most a quarter of the arena, got {h:g}")
    if not (dth > 0 and math.isfinite(dth)):
        raise CliError(f"--grid: DTHETA_DEG must be finite and > 0, got {dth:g}")
    nodes = (arena.size[0] / h + 1) * (arena.size[1] / h + 1) * (360.0 / dth)
    if nodes > MAX_GRID_NODES:
        raise CliError(f"--grid {args.grid}: {nodes:.3g} grid nodes, at most "
                       f"{MAX_GRID_NODES:.0e} (a coarser H or DTHETA_DEG)")
    if not (args.switch_cost >= 0 and math.isfinite(args.switch_cost)):
        raise CliError(f"--switch-cost: must be finite and >= 0, got {args.switch_cost:g}")
    try:
        settings = HJSettings(rho=args.rho, dtheta_deg=dth, scheme=scheme,
                              reverse=bool(args.reverse), switch_cost=float(args.switch_cost))
    except ValueError as exc:
        raise CliError(f"--grid: {exc}") from exc
    free = inflate(arena, h, CAR_HALF_WIDTH + 0.5 * h)
    jit_s = warm_up()  # compile or load the kernels, so that solve_s is the solve alone
    try:
        vf = solve_value_function(free, h, (tx, ty), settings)
    except ValueError as exc:
        raise CliError(f"--target: {exc} (closer than {CAR_HALF_WIDTH:g} cm to an obstacle "
                       "or wall?)") from exc
    cl = functools.partial(clearance_at, arena)
    results = []
    for sx, sy, sdeg in starts:
        # paths keep the car's half width from every obstacle and wall (samples every h/4)
        # and end within the value function's own arrival radius
        extract = extract_path_rs if args.reverse else extract_path
        p = extract(vf, (sx, sy, math.radians(sdeg)),
                    PathSettings(margin=CAR_HALF_WIDTH, tol=None), clearance=cl)
        reachable = p.value < 0.5 * vf.big
        path = [[round(float(q[0]), 4), round(float(q[1]), 4),
                 round(math.degrees(float(q[2])) % 360.0, 3)] for q in p.poses]
        results.append({
            "start": [sx, sy, sdeg],
            "value": round(p.value, 4) if reachable else None,
            "path": path,
            "path_length": round(p.length, 4),
            "min_clearance": round(p.min_clearance, 4) if np.isfinite(p.min_clearance) else None,
            "reached": bool(p.reached),
            **({"reason": p.reason} if p.reason else {}),
            **({"directions": [int(d) for d in p.directions], "switches": p.switches}
               if p.directions is not None else {}),
        })
    out = {"solve_s": round(vf.solve_s, 4), "jit_s": round(jit_s, 3), "passes": vf.passes,
           "grid": [h, dth],
           "scheme": scheme, "rho": args.rho, "target": [tx, ty], "reverse": bool(args.reverse),
           **({"switch_cost": float(args.switch_cost)} if args.reverse else {}),
           "results": results}
    if args.json:
        json.dump(out, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(f"solve {vf.solve_s:.3f} s, {vf.passes} passes, {scheme}, grid {h:g} cm x {dth:g} deg")
        for r in results:
            v = "unreachable" if r["value"] is None else f"{r['value']:.2f} cm"
            sw = f", {r['switches']} changes of direction" if "switches" in r else ""
            print(f"start {r['start']}: value {v}, path {r['path_length']:.2f} cm, "
                  f"min clearance {r['min_clearance']}, reached {r['reached']}{sw}"
                  + (f" ({r['reason']})" if "reason" in r else ""))
    return 0
