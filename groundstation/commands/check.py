"""``groundstation check``: the pre-flight check of the testbed (camera, markers, tag, link,
the car's status and signing, calibrations) before a mission."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "check", help="pre-flight check of camera, markers, tag, link and car",
        description="Watch the camera and the car for a few seconds (never driving it) and "
        "check: frames (fps, resolution, delay), the four corner markers and the "
        "homography's residual in mm, the roof tag's pose, the link (Hello, Status, round "
        "trip, loss), signing against --key, the car's status (failsafe, emergency stop, "
        "collision, battery), that --calibration is this car's and --camera-calibration is "
        "for this resolution; write the floor image warped onto a camera frame (--warp). "
        "Exit 0 only when every check passes; each failure is named (exit 1). See "
        "docs/testbed.md.")
    p.add_argument("--link", required=True, metavar="URL")
    p.add_argument("--camera", required=True, metavar="URL")
    p.add_argument("--testbed", default=None, metavar="T.toml",
                   help="testbed description (default: config/testbed.toml)")
    p.add_argument("--arena", default=None, metavar="A.toml",
                   help="the arena (its size must match the testbed's floor)")
    p.add_argument("--floor", default=None, metavar="floor.toml",
                   help="the printed floor, drawn onto the camera frame in --warp")
    p.add_argument("--calibration", default=None, metavar="CAL.toml",
                   help="the sensor calibration to use: must be this car's")
    p.add_argument("--camera-calibration", default=None, metavar="CAMERA.toml",
                   help="lens calibration: must be for the camera's resolution")
    p.add_argument("--key", default=None, metavar="FILE", help="signing key of the link")
    p.add_argument("--station", default=None, metavar="station.toml",
                   help="ground station settings (the configured camera delay)")
    p.add_argument("--warp", default="check-warp.png", metavar="OUT.png",
                   help="where to write the warped floor (default check-warp.png)")
    p.add_argument("--duration", type=float, default=3.0, metavar="S",
                   help="seconds to watch the camera and the link (default 3)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import math

    from groundstation.commands.run import read_key
    from groundstation.errors import UsageError
    from groundstation.mission.preflight import PreflightSettings, run_checks
    from groundstation.mission.stationfile import load_station
    from groundstation.vision.testbed import DEFAULT_TESTBED, load_calibration, load_testbed

    if not (math.isfinite(args.duration) and 0.5 <= args.duration <= 60):
        raise UsageError(f"--duration {args.duration}: must be in [0.5, 60] s")
    testbed = load_testbed(args.testbed or DEFAULT_TESTBED)
    cam_cal = None
    if args.camera_calibration is not None:
        try:
            cam_cal = load_calibration(args.camera_calibration)
        except OSError as exc:
            raise UsageError(f"--camera-calibration {args.camera_calibration}: cannot read "
                             f"({exc.strerror})") from None
    cal = None
    if args.calibration is not None:
        from calibration import CalibrationError
        from calibration import load_calibration as load_car_cal

        try:
            cal = load_car_cal(args.calibration)
        except CalibrationError as exc:
            raise UsageError(str(exc).splitlines()[0]) from None
    floor_gray = floor_size = None
    if args.floor is not None:
        import cv2

        from calibration import CalibrationError
        from calibration.floormap import load_floor

        try:
            spec = load_floor(args.floor)
        except (CalibrationError, OSError, ValueError) as exc:
            raise UsageError(f"--floor {args.floor}: {str(exc).splitlines()[0]}") from None
        img = cv2.imread(str(spec.image), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise UsageError(f"--floor {args.floor}: cannot read its image {spec.image}")
        floor_gray, floor_size = img, (float(spec.size[0]), float(spec.size[1]))
    if args.arena is not None:
        from groundstation.planning.arena import load_arena

        arena = load_arena(args.arena)
        if (abs(arena.width - testbed.floor_size[0]) > 1e-6
                or abs(arena.height - testbed.floor_size[1]) > 1e-6):
            raise UsageError(f"--arena {args.arena}: {arena.width:g} x {arena.height:g} cm, "
                             f"the testbed's floor is {testbed.floor_size[0]:g} x "
                             f"{testbed.floor_size[1]:g} cm")
    station = load_station(args.station, max_speed=testbed.max_speed,
                           inflation=testbed.car.inflation)
    key = read_key(args.key) if args.key else None
    results = run_checks(link_url=args.link, camera_url=args.camera, testbed=testbed, key=key,
                         camera_calibration=cam_cal, calibration=cal, floor_gray=floor_gray,
                         floor_size=floor_size, warp_out=Path(args.warp) if args.warp else None,
                         station_latency_s=station.camera_latency_s,
                         settings=PreflightSettings(duration_s=args.duration))
    failed = [r for r in results if r.state == "fail"]
    if args.json:
        print(json.dumps({"ok": not failed, "failed": [r.name for r in failed],
                          "checks": [{"name": r.name, "state": r.state, "detail": r.detail,
                                      **({"values": r.values} if r.values else {})}
                                     for r in results]}, indent=2))
    else:
        for r in results:
            print(f"{r.state.upper():4}  {r.name:<18} {r.detail}")
        print("check: all passed" if not failed else
              f"check: FAILED: {', '.join(r.name for r in failed)}")
    return 0 if not failed else 1
