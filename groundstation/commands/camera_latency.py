"""``groundstation camera-latency``: measure the camera's latency from the car's motion."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "camera-latency", help="measure the camera's latency: command a start and a stop, see "
                               "from the camera when the car really moved",
        description="Drive the car forward and back a few times (about 12 cm each way: leave "
                    "it room) and measure, from the frames' arrival times, how long after a "
                    "commanded stop the camera shows the car stopped. The result (the camera "
                    "latency, ms) goes into testbed.toml [camera] latency_ms with --write, "
                    "which groundstation run then uses to date frames that carry no capture "
                    "time stamp of their own.")
    p.add_argument("--link", required=True, metavar="URL")
    p.add_argument("--camera", required=True, metavar="URL")
    p.add_argument("--testbed", metavar="T.toml",
                   help="testbed description (default: config/testbed.toml)")
    p.add_argument("--camera-calibration", metavar="camera.toml",
                   help="lens calibration (default: testbed.toml camera.calibration)")
    p.add_argument("--key", metavar="FILE", help="the link's signing key")
    p.add_argument("--speed", type=float, default=10.0, help="cm/s (default 10)")
    p.add_argument("--runs", type=int, default=3, help="forward-and-back runs (default 3)")
    p.add_argument("--brake-lag-ms", type=float, default=0.0, metavar="MS",
                   help="the car's stopping lag, subtracted when known (default 0: the result "
                        "is then an upper bound by that lag)")
    p.add_argument("--write", action="store_true",
                   help="store the result as [camera] latency_ms in the testbed file")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from groundstation.commands.run import read_key
    from groundstation.errors import UsageError as CliError
    from groundstation.mission.lockstep import DEFAULT_TESTBED

    testbed = Path(args.testbed or DEFAULT_TESTBED)
    for path, flag in ((testbed, "--testbed"), (args.camera_calibration,
                                                "--camera-calibration")):
        if path is not None and not Path(path).is_file():
            raise CliError(f"{flag} {path}: file not found")
    if not 1.0 <= args.speed <= 30.0:
        raise CliError(f"--speed {args.speed}: must be in [1, 30] cm/s")
    if not 1 <= args.runs <= 20:
        raise CliError(f"--runs {args.runs}: must be 1..20")
    key = read_key(args.key) if args.key else None

    from groundstation.clock import RealClock
    from groundstation.io.link import LinkSettings
    from groundstation.mission.ground import LinkSide
    from groundstation.vision.latency import measure_latency, write_latency_to_testbed
    from groundstation.vision.sources import SourceError, open_source
    from groundstation.vision.testbed import load_calibration, load_testbed
    from groundstation.vision.tracker import TagTracker

    class _NoMission:
        def on_adc(self, t: float, samples: Any, dt: float) -> None:
            return

    try:
        tb = load_testbed(testbed)
        lens = args.camera_calibration or tb.camera.calibration
        tracker = TagTracker(tb, None if lens is None else load_calibration(lens))
        clock = RealClock()
        source = open_source(args.camera, clock)
    except (ValueError, SourceError) as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    side = LinkSide(_NoMission(), args.link, clock, LinkSettings(key=key))
    try:
        res = measure_latency(side, source, tracker, clock, speed=args.speed, runs=args.runs,
                              brake_lag_s=args.brake_lag_ms / 1000.0,
                              say=(lambda s: None) if args.json else print)
    except (RuntimeError, ValueError) as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    finally:
        side.close()
        source.close()
    if args.write:
        write_latency_to_testbed(testbed, res.latency_ms)
    if args.json:
        print(json.dumps(res.as_dict(), indent=1))
    else:
        print(f"camera latency {res.latency_ms:.0f} ms (median over {res.runs} stops: seen "
              f"{', '.join(f'{v:.0f}' for v in res.stop_ms)} ms after the command, minus "
              f"{res.radio_ms:.1f} ms radio, {res.brake_lag_ms:.0f} ms brake lag)"
              + ("" if res.stamped_ms is None else
                 f"; the frames' own capture stamps say {res.stamped_ms:.0f} ms")
              + (f"; wrote {testbed}" if args.write else ""))
    return 0
