"""``groundstation demo``: the whole mission against the emulator on this machine (no hardware)."""

from __future__ import annotations

import argparse
import functools
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from groundstation import resources

PAPER_ARENA = resources.arena("paper-like")
PAPER_SOURCE = (70.21, 70.21)
PAPER_START = (15.0, 15.0, 45.0)



def _out_folder(path: str) -> Path:
    """``--out``, created if missing (a one-line error when it cannot be)."""
    from groundstation.errors import UsageError as CliError

    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    return out

def register(sub: Any) -> None:
    p = sub.add_parser("demo", help="the whole mission against the emulator on this machine (no hardware)", description="The whole mission against the emulator on this machine (no hardware).")

    p.add_argument("--out", default="report", help="report folder (figures, MCAP log, summary)")
    p.add_argument("--link", default="zenoh", choices=["zenoh", "pty"],
                   help="how the emulator process is reached")
    p.add_argument("--algorithm", default="bayes", choices=["reciprocity", "gradient", "bayes"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--speedup", type=float, default=1.0, metavar="K",
                   help="run the emulator and the ground station's clock K times real time")
    p.add_argument("--faults", metavar="F.toml", help="emulator fault profile")
    from groundstation.commands.viewargs import add_view_args

    add_view_args(p)
    p.add_argument("--station", metavar="station.toml", default=None,
                   help="the ground station's settings (see docs/testbed.md)")
    p.add_argument("--cars", type=int, default=1, metavar="N",
                   help="a team of N emulated cars on one Zenoh router, one posterior; "
                        "the live view and the log show every car (docs/mission.md, "
                        "'Several cars'); default 1")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from groundstation.errors import UsageError as CliError

    if not (args.speedup > 0 and math.isfinite(args.speedup)):
        raise CliError(f"--speedup {args.speedup}: must be > 0")
    if args.faults is not None and not Path(args.faults).is_file():
        raise CliError(f"--faults {args.faults}: file not found")
    from groundstation.commands.viewargs import view_options

    view = view_options(args, PAPER_SOURCE)
    if args.cars != 1:
        return _run_team_demo(args, view)
    out = _out_folder(args.out)
    t0 = time.perf_counter()
    stop = threading.Event()

    def _stop(signum: int, frame: Any) -> None:
        stop.set()

    # SIGTERM and SIGINT end the mission through its normal path: the car is stopped, the log
    # closed and the summary written
    old = signal.signal(signal.SIGTERM, _stop)
    old_int = signal.signal(signal.SIGINT, _stop)
    try:
        result = run_demo(out=out, link=args.link, algorithm=args.algorithm, seed=args.seed,
                          speedup=args.speedup, faults=args.faults, stop_event=stop, view=view,
                          station_path=args.station)
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)
    if result.get("error"):
        print(f"demo: mission ended: {result['error']}", flush=True)
    est = result["estimate"]
    print(f"demo: estimate ({est[0]:.2f}, {est[1]:.2f}) cm, error {result['error_cm']:.2f} cm, "
          f"{result['stops']} stops, travel {result['travel_cm']:.0f} cm, "
          f"{'success' if result['success'] else 'FAILED'}; report in {out}/ "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0 if result["success"] else 1


def run_demo(*, out: Path, link: str = "zenoh", algorithm: str = "bayes", seed: int = 0,
             speedup: float = 1.0, faults: str | None = None, arena: Path = PAPER_ARENA,
             source: tuple[float, float] = PAPER_SOURCE,
             start: tuple[float, float, float] = PAPER_START,
             say: Any = None, view: Any = None,
             station_path: str | None = None,
             stop_event: threading.Event | None = None) -> dict[str, Any]:
    """Render the floor, calibrate the emulated car (cached), start ``firmware-sim`` as its own
    process, run the mission over the link and the emulator's camera stream, write the report.

    The emulator is watched: if it exits, the mission ends within ~0.1 s (the summary's
    ``error`` says so, with the exit status) and only ``summary.json`` is written (``replay``
    redraws the figures from the log). ``stop_event`` ends the mission early (the signals)."""
    from groundstation.eval.report import jsonable, write_report
    from groundstation.mission.lockstep import DEFAULT_TESTBED, mission_metadata, render_floor
    from groundstation.mission.realtime import RealtimeOptions, run_mission
    from groundstation.mission.stationfile import load_station
    from groundstation.sim.emucal import emulator_calibration
    from groundstation.sim.emuproc import EmulatorProcess
    from groundstation.vision.testbed import load_testbed

    def _say(s: str) -> None:
        print(s, flush=True)

    say = say or _say
    say(f"demo: arena {arena.name}, source hidden from the ground station, start "
        f"({start[0]:.0f}, {start[1]:.0f}, {start[2]:.0f} deg), algorithm {algorithm}, "
        f"link {link}")
    tb = load_testbed(DEFAULT_TESTBED)
    station_cfg = load_station(station_path, max_speed=tb.max_speed, inflation=tb.car.inflation)
    floor = render_floor(arena, source, 1.0, out / "floor")
    cal = emulator_calibration(out / "cache", DEFAULT_TESTBED, say=say)
    truth = out / "truth.jsonl"
    emu_args = ["--arena", str(arena), "--floor", str(floor), "--testbed", str(DEFAULT_TESTBED),
                "--start",
                f"{start[0]},{start[1]},{start[2]}", "--seed", str(seed),
                "--truth-log", str(truth), "--speedup", str(speedup)]
    if faults is not None:
        emu_args += ["--faults", str(faults)]
    log_path = out / "mission.mcap"
    with open(out / "firmware-sim.log", "w") as err:
        emu = EmulatorProcess(link, emu_args)
        emu.start(stderr=err)
        try:
            say(f"demo: firmware-sim up: link {emu.ground_link}, camera {emu.camera_url}")
            import dataclasses

            settings = dataclasses.replace(station_cfg.settings, algorithm=algorithm)
            md = mission_metadata(mode="demo", algorithm=algorithm, arena=arena, floor=floor,
                                  calibration=cal, testbed=DEFAULT_TESTBED, start=start,
                                  source=source)
            if station_cfg.text:
                md["station_toml"] = station_cfg.text
            import sys

            from groundstation.mission.keys import HELP, TerminalKeys

            keys = TerminalKeys.open_if_tty(sys.stdin)
            if keys is not None:
                say(HELP)
            try:
                summary, record, station = run_mission(
                    link_url=emu.ground_link, camera_url=emu.camera_url, arena=arena,
                    floor=floor, calibration=cal, testbed=DEFAULT_TESTBED, settings=settings,
                    log_path=log_path, start=(start[0], start[1], math.radians(start[2])),
                    say=say, speedup=speedup, metadata=md, return_state=True, keys=keys, view=view,
                    stop_event=stop_event, watch=functools.partial(_emulator_gone, emu),
                    options=(RealtimeOptions() if station_cfg.camera_latency_s is None else
                             RealtimeOptions(camera_latency_s=station_cfg.camera_latency_s)))
            finally:
                if keys is not None:
                    keys.close()
        finally:
            emu_gone = _emulator_gone(emu)
            emu.stop()
    # a mission cut short (the emulator gone) may have no estimate: the summary still says why
    summary.setdefault("phase", "failed")
    summary.setdefault("stops", 0)
    summary.setdefault("travel_cm", 0.0)
    est = summary.setdefault("estimate", [math.nan, math.nan])
    summary["error_cm"] = float(math.hypot(est[0] - source[0], est[1] - source[1]))
    summary["source"] = list(source)
    final = _last_truth(truth)
    summary["collisions"] = int(final.get("collisions", 0)) if final else None
    summary["success"] = bool(summary["phase"] == "done" and summary["error_cm"] <= 6.0
                              and not summary["collisions"])
    summary["emulator_exit"] = emu_gone
    if emu_gone is not None:
        summary.setdefault("error", emu_gone)
    (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    if emu_gone is None:
        write_report(out, summary=summary, record=record, arena=station.arena,
                     estimate=station.executive.last_estimate, source=source,
                     h_field=settings.discovery_h)
    return summary


def _emulator_gone(emu: Any) -> str | None:
    """Why the emulator process is gone ("the emulator (firmware-sim) exited with status
    -9"), or None while it runs."""
    rc = None if emu.proc is None else emu.proc.poll()
    if rc is None:
        return None
    return f"the emulator (firmware-sim) exited with status {rc}"


def _last_truth(path: Path) -> dict[str, Any] | None:
    last: dict[str, Any] | None = None
    try:
        with open(path) as fh:
            for line in fh:
                line = line.strip()
                if not line:
                    continue
                try:
                    d = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if "collisions" in d:
                    last = d
    except OSError:
        return None
    return last


if __name__ == "__main__":  # pragma: no cover
    sys.exit(0)


def _run_team_demo(args: argparse.Namespace, view: Any = None) -> int:
    """``demo --cars N``: a router, N emulators (one process each), the team mission."""
    import dataclasses

    from groundstation.errors import UsageError as CliError
    from groundstation.eval.report import jsonable
    from groundstation.mission.lockstep import DEFAULT_TESTBED, mission_metadata, render_floor
    from groundstation.mission.stationfile import load_station
    from groundstation.mission.team import team_starts
    from groundstation.mission.teamrealtime import run_team_mission
    from groundstation.planning.arena import load_arena
    from groundstation.sim.emucal import emulator_calibration
    from groundstation.sim.fleet import Fleet
    from groundstation.vision.testbed import load_testbed

    if not 1 <= args.cars <= 8:
        raise CliError(f"--cars {args.cars}: must be 1..8")
    if args.algorithm != "bayes":
        raise CliError(f"--cars {args.cars}: a team shares the Bayesian posterior; "
                       f"--algorithm {args.algorithm} has none")
    if args.link != "zenoh" or args.faults:
        raise CliError(f"--cars {args.cars}: a team runs over Zenoh, without --faults")
    out = _out_folder(args.out)
    t0 = time.perf_counter()
    tb = load_testbed(DEFAULT_TESTBED)
    station_cfg = load_station(args.station, max_speed=tb.max_speed, inflation=tb.car.inflation)
    starts = team_starts(load_arena(PAPER_ARENA), PAPER_START, args.cars)
    print(f"demo: {args.cars} cars on arena {PAPER_ARENA.stem} from "
          + ", ".join(f"({x:.0f}, {y:.0f})" for x, y, _ in starts), flush=True)
    floor = render_floor(PAPER_ARENA, PAPER_SOURCE, 1.0, out / "floor")
    cal = emulator_calibration(out / "cache", DEFAULT_TESTBED, say=print)
    md = mission_metadata(mode="demo-team", algorithm="bayes", arena=PAPER_ARENA, floor=floor,
                          calibration=cal, testbed=DEFAULT_TESTBED, start=starts[0],
                          source=PAPER_SOURCE)
    md["team_starts"] = json.dumps([list(st) for st in starts])
    stop = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    old_int = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        with open(out / "firmware-sim.log", "w") as err, Fleet(
                ["--arena", str(PAPER_ARENA), "--floor", str(floor), "--testbed",
                 str(DEFAULT_TESTBED), "--speedup", str(args.speedup)], starts,
                truth_dir=out, seed=args.seed, first_tag=tb.roof_tag.id
                ).start(stderr=err) as fleet:
            print(f"demo: router {fleet.router.endpoint}; links "
                  + ", ".join(fleet.links), flush=True)
            s = run_team_mission(
                links=fleet.links, cameras=fleet.cameras, arena=PAPER_ARENA, floor=floor,
                calibration=cal, testbed=DEFAULT_TESTBED,
                settings=dataclasses.replace(station_cfg.settings, algorithm="bayes"),
                starts=[(x, y, math.radians(t)) for x, y, t in starts],
                say=lambda line: print(line, flush=True), speedup=args.speedup,
                stop_event=stop, tags=fleet.tags, log_path=out / "mission.mcap", view=view,
                metadata=md)
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)
    est = s["estimate"]
    s["error_cm"] = float(math.hypot(est[0] - PAPER_SOURCE[0], est[1] - PAPER_SOURCE[1]))
    finals = [_last_truth(out / f"truth-car{i + 1}.jsonl") for i in range(args.cars)]
    s["collisions"] = sum(int(f.get("collisions", 0)) for f in finals if f)
    s["success"] = bool(s["phase"] == "done" and s["error_cm"] <= 6.0 and not s["collisions"])
    (out / "summary.json").write_text(json.dumps(jsonable(s), indent=2) + "\n")
    print(f"demo: {args.cars} cars: estimate ({est[0]:.2f}, {est[1]:.2f}) cm, error "
          f"{s['error_cm']:.2f} cm, {s['stops']} stops, mission {s['travel_s'] or 0:.1f} s, "
          f"ADC-to-command p99 {s['adc_to_command_ms']['p99'] or 0:.2f} ms, "
          f"{'success' if s['success'] else 'FAILED'}; summary and log in {out}/ "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0 if s["success"] else 1
