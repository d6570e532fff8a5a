"""``groundstation run``: the ground station against the real testbed."""

from __future__ import annotations

import argparse
import math
import signal
import threading
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("run", help="the ground station against the real testbed", description="The ground station against the real testbed.")

    p.add_argument("--link", required=True, metavar="URL")
    p.add_argument("--camera", required=True, metavar="URL")
    p.add_argument("--arena", required=True, metavar="A.toml")
    p.add_argument("--calibration", required=True, metavar="CAL.toml")
    p.add_argument("--floor", required=True, metavar="floor.toml")
    p.add_argument("--key", metavar="FILE")
    p.add_argument("--log", metavar="OUT.mcap")
    p.add_argument("--algorithm", default=None, choices=["reciprocity", "gradient", "bayes"],
                   help="discovery algorithm (default: station.toml's, else bayes)")
    p.add_argument("--station", metavar="station.toml", default=None,
                   help="the ground station's settings: speeds, clearances, dwell, camera "
                        "delay, discovery (see docs/testbed.md; default: built-in values)")
    p.add_argument("--testbed", default=None, metavar="T.toml",
                   help="testbed description (default: config/testbed.toml)")
    p.add_argument("--report", metavar="DIR", help="write the summary and figures here")
    p.add_argument("--start", metavar="X,Y,THETA_DEG",
                   help="expected start pose (the Bayesian prior's centre; default: the "
                        "arena's centre)")
    p.add_argument("--camera-calibration", metavar="camera.toml",
                   help="lens calibration (calibrate camera fit); default: testbed.toml "
                        "camera.calibration, else none")
    p.add_argument("--camera-latency-ms", type=float, metavar="MS",
                   help="exposure -> arrival of a frame (default: testbed.toml "
                        "camera.latency_ms, from groundstation camera-latency, else 45)")
    p.add_argument("--speedup", type=float, default=1.0, help=argparse.SUPPRESS)
    from groundstation.commands.viewargs import add_view_args

    add_view_args(p)
    p.set_defaults(run=run)


def read_key(path: str) -> bytes:
    from groundstation.errors import UsageError as CliError

    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise CliError(f"--key {path}: cannot read ({exc.strerror})") from None
    if len(raw) == 32:
        return raw
    try:
        key = bytes.fromhex(raw.strip().decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != 32:
        raise CliError(f"--key {path}: must be 32 raw bytes or 64 hex digits")
    return key


def check_files(arena_path: str, floor_path: str, cal_path: str, testbed_path: str,
                start: tuple[float, float, float] | None) -> None:
    """Read and cross-check the mission's files before the link is opened: the floor made for
    this arena and of its size, the start pose free; each reader names its file and field."""
    from calibration import load_calibration
    from calibration.floormap import load_floor
    from groundstation.errors import InputError
    from groundstation.planning.arena import is_free_point, load_arena
    from groundstation.vision.testbed import load_testbed

    arena = load_arena(arena_path)
    floor = load_floor(floor_path)
    load_calibration(cal_path)
    load_testbed(testbed_path)
    if floor.arena != arena.name:
        raise InputError(f"{floor_path}: arena: the floor was made for {floor.arena!r}, "
                         f"{arena_path} is {arena.name!r}")
    if any(abs(a - b) > 1e-6 * max(1.0, b) for a, b in zip(floor.size, arena.size,
                                                            strict=True)):
        raise InputError(f"{floor_path}: size: {floor.size[0]:g} x {floor.size[1]:g} cm, "
                         f"{arena_path} is {arena.size[0]:g} x {arena.size[1]:g} cm")
    if start is not None and not is_free_point(arena, (start[0], start[1])):
        raise InputError(f"--start: ({start[0]:g}, {start[1]:g}) is outside the arena or "
                         f"inside an obstacle of {arena_path}")


def run(args: argparse.Namespace) -> int:
    from groundstation.errors import UsageError as CliError
    from groundstation.mission.lockstep import DEFAULT_TESTBED
    from groundstation.mission.station import InputError, parse_pose

    testbed = args.testbed or str(DEFAULT_TESTBED)
    for path, flag in ((args.arena, "--arena"), (args.calibration, "--calibration"),
                       (args.floor, "--floor"), (testbed, "--testbed"),
                       (args.camera_calibration, "--camera-calibration")):
        if path is None:
            continue
        if not Path(path).is_file():
            raise CliError(f"{flag} {path}: file not found")
    start = None
    if args.start:
        try:
            x, y, th = parse_pose(args.start, "--start")
        except InputError as exc:
            raise CliError(str(exc)) from None
        start = (x, y, math.radians(th))
    key = read_key(args.key) if args.key else None
    from groundstation.commands.viewargs import view_options

    view = view_options(args)
    import dataclasses

    from groundstation.mission.realtime import RealtimeOptions, run_mission
    from groundstation.mission.stationfile import load_station
    from groundstation.vision.testbed import load_testbed

    tb = load_testbed(testbed)
    station_cfg = load_station(args.station, max_speed=tb.max_speed, inflation=tb.car.inflation)
    settings = station_cfg.settings
    if args.algorithm is not None:
        settings = dataclasses.replace(settings, algorithm=args.algorithm)
    # the camera's delay: --camera-latency-ms, else station.toml's, else testbed.toml's
    latency_s = (args.camera_latency_ms / 1000.0 if args.camera_latency_ms is not None
                 else station_cfg.camera_latency_s)
    options = RealtimeOptions(camera_latency_s=latency_s)
    metadata = {"station_toml": station_cfg.text} if station_cfg.text else None
    from groundstation.commands import check_output_file

    check_output_file(args.log, "--log")
    check_files(args.arena, args.floor, args.calibration, testbed, start)

    stop = threading.Event()

    def _stop(signum: int, frame: Any) -> None:
        stop.set()

    import sys

    from groundstation.mission.keys import HELP, TerminalKeys

    old = signal.signal(signal.SIGTERM, _stop)
    old_int = signal.signal(signal.SIGINT, _stop)
    keys = TerminalKeys.open_if_tty(sys.stdin)
    if keys is not None:
        print(HELP, flush=True)
    try:
        summary, record, station = run_mission(
            link_url=args.link, camera_url=args.camera, arena=args.arena, floor=args.floor,
            calibration=args.calibration, testbed=testbed,
            settings=settings, log_path=args.log, key=key, options=options,
            metadata=metadata,
            start=start, stop_event=stop, speedup=args.speedup, return_state=True,
            say=lambda s: print(s, flush=True), camera_calibration=args.camera_calibration,
            keys=keys, view=view)
    finally:
        if keys is not None:
            keys.close()
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)
    if args.report:
        from groundstation.eval.report import write_report
        write_report(args.report, summary=summary, record=record, arena=station.arena,
                     estimate=station.executive.last_estimate)
    est = summary["estimate"]
    print(f"run: {summary['phase']}: estimate ({est[0]:.2f}, {est[1]:.2f}) cm, "
          f"{summary['stops']} stops, travel {summary['travel_cm']:.0f} cm")
    return 0 if summary["phase"] == "done" else 1
