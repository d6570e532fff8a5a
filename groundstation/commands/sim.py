"""``groundstation sim``: a whole mission in lockstep with the emulated car on a virtual clock."""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("sim", help="a whole mission in lockstep with the emulated car on a virtual clock", description="A whole mission in lockstep with the emulated car on a virtual clock.")

    p.add_argument("--arena", required=True, metavar="A.toml")
    p.add_argument("--source", required=True, action="append", metavar="X,Y[,C]",
                   help="a true source at (X, Y) cm of strength C (default --strength); "
                        "repeat for several (the floor prints the sum of their signals; "
                        "use --algorithm bayes-multi to find them all)")
    p.add_argument("--strength", type=float, default=1.0, metavar="C",
                   help="strength of the sources given without C (default 1)")
    p.add_argument("--start", required=True, metavar="X,Y,THETA_DEG")
    p.add_argument("--algorithm", default=None,
                   choices=["reciprocity", "gradient", "bayes", "bayes-multi"],
                   help="discovery algorithm (default: station.toml's, else bayes; "
                        "bayes-multi: an unknown number of sources, K = 1..3)")
    p.add_argument("--station", metavar="station.toml", default=None,
                   help="the ground station's settings (docs/testbed.md)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--faults", metavar="F.toml")
    p.add_argument("--json", metavar="OUT", help="write the result as JSON ('-' for stdout)")
    p.add_argument("--work", metavar="DIR",
                   help="keep the rendered floor and the log here (default: a temporary folder)")
    p.add_argument("--log", metavar="OUT.mcap", help="write the mission's MCAP log (with --cars: every car's "
                   "channels under /car<id> and the live view's channels of the team; "
                   "groundstation replay and replay --view read it)")
    p.add_argument("--report", metavar="DIR", help="write the mission figures and summary here")
    p.add_argument("--quiet", action="store_true", help="do not print the mission's progress")
    p.add_argument("--camera-model", metavar="ideal|webcam|FILE.toml",
                   help="the emulated camera's imperfections (firmware-sim --camera-model)")
    p.add_argument("--camera-jpeg", action="store_true",
                   help="the emulator sends its camera frames JPEG-encoded, as a real "
                   "camera's MJPEG (default: the rendered pixels raw, which is faster)")
    p.add_argument("--testbed", metavar="T.toml",
                   help="testbed description for both sides (default: config/testbed.toml)")
    p.add_argument("--camera-calibration", metavar="camera.toml",
                   help="lens calibration for the tracker (calibrate camera fit)")
    p.add_argument("--cars", type=int, default=1, metavar="N",
                   help="a team of N cars (one firmware-sim each) sharing one posterior "
                        "(Bayesian mode; docs/mission.md, 'Several cars'); default 1")
    p.add_argument("--team-start", action="append", default=None, metavar="X,Y,THETA_DEG",
                   help="with --cars: car 1's, 2's, ... start (repeat; default: beside "
                        "--start, 24 cm apart)")
    p.set_defaults(run=run)


def _jsonable(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


def _write_json(dest: str | None, result: dict[str, Any]) -> None:
    """The result as JSON to ``dest`` (``-``: stdout; None: nowhere)."""
    text = json.dumps(_jsonable(result), indent=2)
    if dest == "-":
        print(text)
    elif dest:
        Path(dest).write_text(text + "\n")


def run(args: argparse.Namespace) -> int:
    from groundstation.commands.arena import parse_source
    from groundstation.errors import UsageError as CliError
    from groundstation.mission.station import InputError, parse_pose, parse_xy

    if not (args.strength > 0 and math.isfinite(args.strength)):
        raise CliError(f"--strength {args.strength}: must be > 0")
    try:
        sources = [parse_source(t, "--source", args.strength) for t in args.source]
        source = parse_xy(",".join(args.source[0].split(",")[:2]), "--source")
        start = parse_pose(args.start, "--start")
    except InputError as exc:
        raise CliError(str(exc)) from None
    for path, flag in ((args.arena, "--arena"), (args.faults, "--faults"),
                       (args.testbed, "--testbed"),
                       (args.camera_calibration, "--camera-calibration")):
        if path is not None and not Path(path).is_file():
            raise CliError(f"{flag} {path}: file not found")
    from groundstation.commands import check_output_file

    check_output_file(args.json, "--json")     # before the mission, not after it
    check_output_file(args.log, "--log")
    from groundstation.eval.report import write_mission_report
    from groundstation.mission.lockstep import DEFAULT_TESTBED, simulate
    from groundstation.mission.stationfile import load_station
    from groundstation.planning.arena import ArenaError
    from groundstation.sim.lockstep import LockstepError
    from groundstation.vision.testbed import load_testbed

    tb = load_testbed(DEFAULT_TESTBED)
    station = load_station(args.station, max_speed=tb.max_speed, inflation=tb.car.inflation)
    algorithm = args.algorithm or station.settings.algorithm
    say = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    if args.cars != 1 or args.team_start:
        return _run_team(args, source, start, station, algorithm, say)
    try:
        result = simulate(arena=args.arena, source=source, start=start,
                          sources=sources if len(sources) > 1 else None,
                          settings=station.settings,
                          metadata={"station_toml": station.text} if station.text else None,
                          algorithm=algorithm, strength=sources[0][2], seed=args.seed,
                          faults=args.faults, work=args.work, log_path=args.log, say=say,
                          report=None if not args.report else functools.partial(
                              write_mission_report, args.report),
                          camera_calibration=args.camera_calibration,
                          jpeg_frames=args.camera_jpeg,
                          **({"testbed": args.testbed} if args.testbed else {}),
                          emulator_args=(["--camera-model", args.camera_model]
                                         if args.camera_model else None))
    except (InputError, ArenaError) as exc:
        raise CliError(str(exc)) from None
    except LockstepError as exc:
        raise CliError(f"emulator: {exc}") from None
    _write_json(args.json, result)
    if not args.quiet and result.get("sources_estimate"):
        pk = ", ".join(f"P(K={k})={p:.3f}" for k, p in enumerate(result["k_posterior"], 1))
        errs = result.get("source_errors_cm") or []
        for k, e in enumerate(result["sources_estimate"]):
            print(f"source {k + 1}: ({e[0]:.2f}, {e[1]:.2f}) cm, strength {e[2]:.3g}",
                  file=sys.stderr if args.json == "-" else sys.stdout)
        print(f"{pk}; each true source's error: "
              f"{', '.join(f'{v:.2f}' for v in errs)} cm",
              file=sys.stderr if args.json == "-" else sys.stdout)
    if not args.quiet:
        est = result["estimate"]
        print(f"estimate ({est[0]:.2f}, {est[1]:.2f}) cm, error {result['error_cm']:.2f} cm, "
              f"{result['stops']} stops, travel {result['travel_cm']:.0f} cm in "
              f"{result['travel_s']:.1f} s, collisions {result['collisions']}, "
              f"{'success' if result['success'] else 'FAILED'} (wall {result['wall_s']:.1f} s)",
              file=sys.stderr if args.json == "-" else sys.stdout)
    return 0 if result["phase"] == "done" else 1


def _run_team(args: argparse.Namespace, source: tuple[float, float],
              start: tuple[float, float, float], station: Any, algorithm: str,
              say: Any) -> int:
    """``sim --cars N``: a team mission (groundstation.mission.team.simulate_team)."""
    import dataclasses

    import numpy as np

    from groundstation.errors import UsageError as CliError
    from groundstation.mission.station import InputError, parse_pose
    from groundstation.mission.team import simulate_team, team_starts
    from groundstation.planning.arena import ArenaError, load_arena
    from groundstation.sim.lockstep import LockstepError

    if not 1 <= args.cars <= 8:
        raise CliError(f"--cars {args.cars}: must be 1..8")
    if algorithm != "bayes":
        raise CliError(f"--cars {args.cars}: a team shares the Bayesian posterior; "
                       f"--algorithm {algorithm} has none")
    for flag in ("faults", "report", "camera_jpeg", "camera_calibration"):
        if getattr(args, flag):
            raise CliError(f"--{flag.replace('_', '-')} is not supported with --cars yet")
    if len(args.source) > 1:
        raise CliError(f"--source given {len(args.source)} times: a team mission has one "
                       "source (several sources: --algorithm bayes-multi, one car)")
    try:
        arena = load_arena(args.arena)
        if args.team_start:
            if len(args.team_start) != args.cars - 1:
                raise CliError(f"--team-start given {len(args.team_start)} times for "
                               f"--cars {args.cars}: need {args.cars - 1}")
            starts = [start] + [parse_pose(t, "--team-start") for t in args.team_start]
            from groundstation.planning.arena import clearance_at

            for (x, y, _t), flag in zip(starts, ["--start"] + ["--team-start"] * len(
                    args.team_start), strict=True):
                if not (0 <= x <= arena.width and 0 <= y <= arena.height) or \
                        clearance_at(arena, np.array([[x, y]]))[0] <= 0:
                    raise CliError(f"{flag} {x:g},{y:g}: outside the arena or in an obstacle")
        else:
            try:
                starts = team_starts(arena, start, args.cars)
            except ValueError as exc:
                raise CliError(f"--cars {args.cars}: {exc}") from None
        result = simulate_team(
            arena=args.arena, source=source, starts=starts, strength=args.strength,
            seed=args.seed, work=args.work, say=say, log_path=args.log,
            settings=dataclasses.replace(station.settings, algorithm=algorithm),
            **({"testbed": args.testbed} if args.testbed else {}),
            emulator_args=(["--camera-model", args.camera_model] if args.camera_model
                           else None))
    except (InputError, ArenaError) as exc:
        raise CliError(str(exc)) from None
    except LockstepError as exc:
        raise CliError(f"emulator: {exc}") from None
    _write_json(args.json, result)
    if not args.quiet:
        est = result["estimate"]
        ms = result["min_separation_cm"]
        print(f"{result['cars']} cars: estimate ({est[0]:.2f}, {est[1]:.2f}) cm, error "
              f"{result['error_cm']:.2f} cm, {result['stops']} stops "
              f"({'+'.join(str(k) for k in result['stops_per_car'])}), mission "
              f"{result['travel_s']:.1f} s, collisions {result['collisions']}, min separation "
              f"{'-' if ms is None else f'{ms:.1f}'} cm, "
              f"{'success' if result['success'] else 'FAILED'} (wall {result['wall_s']:.1f} s)",
              file=sys.stderr if args.json == "-" else sys.stdout)
    return 0 if result["phase"] == "done" else 1
