"""``firmware-sim``: the emulated car as its own process.

Real time: ``firmware-sim --link URL --arena A.toml --floor floor.toml --start X,Y,THETA_DEG``
prints, one per line on stdout: the link (``PTY /dev/pts/N``, ``SOCKET 127.0.0.1:PORT``,
``ZENOH PREFIX`` or ``LINK URL``), ``CAMERA http://127.0.0.1:PORT/stream.mjpg`` (unless
``--no-camera``), ``CAMERA-ZENOH PREFIX/camera`` on a Zenoh link (with the camera),
``HTTP http://127.0.0.1:PORT`` (/truth and /place, always), then ``READY``.

Lockstep: ``firmware-sim --lockstep --arena ... --floor ... --start ...`` serves the World on
stdin/stdout (binary exchange, docs/emulator.md).

A camera that sees every car: ``firmware-sim camera --link zenoh://PREFIX?mode=client&connect=
tcp/127.0.0.1:PORT --floor floor.toml`` (``firmware_sim.scene``) renders the cars that publish
their truth on ``PREFIX/<id>/truth`` (every car on a Zenoh link does) into one frame and prints
``ZENOH PREFIX``, ``CAMERA http://...``, ``CAMERA-ZENOH PREFIX/camera``, ``HTTP ...``, ``READY``.

Bad input: a one-line error naming the file and field on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path
from types import FrameType
from urllib.parse import urlsplit

from firmware_sim.camera import camera_model_from
from firmware_sim.cbuild import BuildError
from firmware_sim.config import (
    DEFAULT_TESTBED,
    ConfigError,
    Testbed,
    check_floor_matches,
    load_arena,
    load_floor,
    load_testbed,
)
from firmware_sim.faults import FaultProfile, LinkFaultParams, Restart, load_faults
from firmware_sim.firmware import FirmwareSettings
from firmware_sim.sensor import SensorFaults, SensorParams, Window
from firmware_sim.vehicle import Collider


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="firmware-sim",
        description="Run the emulated car (firmware, vehicle, floor sensor, overhead camera) "
        "as a real-time process on a serial pty, a socket or Zenoh, or in lockstep on "
        "stdin/stdout.",
        epilog="'firmware-sim camera --help': one overhead camera that sees every car of a "
        "team on one Zenoh router (docs/emulator.md, 'One camera for several cars').",
    )
    parser.add_argument("--link", metavar="URL",
                        help="'pty' (make a pty and print its path), socket://127.0.0.1:PORT "
                        "(listen), zenoh://PREFIX?..., or any pyserial URL")
    parser.add_argument("--lockstep", action="store_true",
                        help="serve the world in lockstep on stdin/stdout (docs/emulator.md) "
                        "instead of a real-time link")
    parser.add_argument("--arena", required=True, metavar="A.toml")
    parser.add_argument("--floor", required=True, metavar="floor.toml")
    parser.add_argument("--start", required=True, metavar="X,Y,THETA_DEG")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="K",
                        help="virtual time runs K times the wall clock (real-time mode)")
    parser.add_argument("--faults", metavar="F.toml", help="fault profile (docs/emulator.md)")
    parser.add_argument("--seed", type=int, default=0, metavar="N")
    parser.add_argument("--key", metavar="FILE",
                        help="32-byte signing key file (raw, or 64 hex digits)")
    parser.add_argument("--testbed", metavar="T.toml", default=str(DEFAULT_TESTBED),
                        help="testbed description (default: config/testbed.toml)")
    parser.add_argument("--truth-log", metavar="FILE", help="write the truth log (JSON lines)")
    parser.add_argument("--no-camera", action="store_true",
                        help="no camera (the HTTP server still offers /truth and /place)")
    parser.add_argument("--camera-port", type=int, default=0, metavar="PORT",
                        help="HTTP port of the camera on 127.0.0.1 (default: a free one)")
    parser.add_argument("--camera-model", default="ideal", metavar="ideal|webcam|FILE.toml",
                        help="the camera's imperfections: 'ideal' (default), 'webcam' (lens "
                             "distortion, rolling shutter, blur, auto-exposure, 60-120 ms "
                             "latency, 5 %% drops) or a TOML file of CameraModel fields "
                             "(docs/emulator.md)")
    parser.add_argument("--camera-fps", type=float, default=None, metavar="FPS",
                        help="wall-clock frame rate (default: testbed.toml camera.fps)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="exit after S wall seconds (real-time mode)")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="real-time mode: stop (car halted, truth log closed) when the "
                             "process that started this one dies, even by SIGKILL")
    parser.add_argument("--watchdog-ms", type=int, default=500, metavar="MS")
    parser.add_argument("--batch", type=int, default=3, choices=(1, 2, 3),
                        help="ADC samples per AdcBatch")
    parser.add_argument("--firmware", choices=("c", "python"), default="c",
                        help="the firmware the emulated car runs: the C core of firmware/ "
                        "(built on first use with the system C compiler; the default) or the "
                        "Python executable specification")
    parser.add_argument("--car-id", type=int, default=1)
    parser.add_argument("--roof-tag", type=int, default=None, metavar="ID",
                        help="the ArUco id of the tag on the car's roof (default: testbed.toml "
                             "roof_tag.id); a team's cars wear distinct tags")
    parser.add_argument("--adc-noise", type=float, default=12.0, metavar="SIGMA",
                        help="sensor noise sigma in ADC counts")
    f = parser.add_argument_group("faults (override the profile; link faults both ways)")
    f.add_argument("--loss", type=float, metavar="P", help="random frame loss probability")
    f.add_argument("--burst", metavar="ENTER,EXIT", help="Gilbert-Elliott bursty loss")
    f.add_argument("--delay-ms", type=float, metavar="MS")
    f.add_argument("--jitter-ms", type=float, metavar="MS")
    f.add_argument("--corrupt", type=float, metavar="P", help="per-frame byte corruption")
    f.add_argument("--blackout", action="append", default=[], metavar="START:END",
                   help="link blackout window in seconds (repeatable)")
    f.add_argument("--restart", action="append", default=[], metavar="AT[:DOWN]",
                   help="emulator restart at AT s, off for DOWN s (default 0.5)")
    f.add_argument("--cover-marker", action="append", type=int, default=[], metavar="ID",
                   help="the camera does not see corner marker ID (covered; repeatable)")
    f.add_argument("--occlude", action="append", default=[], metavar="START:END",
                   help="roof tag occlusion window in seconds (repeatable)")
    f.add_argument("--spike", type=float, metavar="P", help="sensor spike probability")
    f.add_argument("--stuck", action="append", default=[], metavar="START:END[:ADC]",
                   help="sensor stuck window (repeatable)")
    return parser


class UsageFailure(Exception):
    pass


def _floats(text: str, n: tuple[int, ...], what: str, sep: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(sep)]
    except ValueError:
        raise UsageFailure(f"{what} {text!r}: expected numbers separated by '{sep}'") from None
    if len(vals) not in n or not all(math.isfinite(v) for v in vals):
        raise UsageFailure(f"{what} {text!r}: expected {' or '.join(map(str, n))} numbers")
    return vals


def _window(text: str, what: str) -> Window:
    a, b = _floats(text, (2,), what, ":")
    if not 0 <= a < b:
        raise UsageFailure(f"{what} {text!r}: need 0 <= START < END")
    return Window(a, b)


def _prob(v: float, what: str) -> float:
    if not 0.0 <= v <= 1.0:
        raise UsageFailure(f"{what} {v}: must be a probability in [0, 1]")
    return v


def fault_profile(args: argparse.Namespace) -> FaultProfile:
    prof = load_faults(args.faults) if args.faults else FaultProfile()
    link: dict[str, float] = {}
    if args.loss is not None:
        link["loss"] = _prob(args.loss, "--loss")
    if args.corrupt is not None:
        link["corrupt"] = _prob(args.corrupt, "--corrupt")
    for name in ("delay_ms", "jitter_ms"):
        v = getattr(args, name)
        if v is not None:
            if v < 0 or not math.isfinite(v):
                raise UsageFailure(f"--{name.replace('_', '-')} {v}: must be >= 0")
            link[name] = v
    if args.burst is not None:
        enter, exit_ = _floats(args.burst, (2,), "--burst", ",")
        link["burst_enter"] = _prob(enter, "--burst ENTER")
        link["burst_exit"] = _prob(exit_, "--burst EXIT")
    up: LinkFaultParams = replace(prof.up, **link)      # type: ignore[arg-type]
    down: LinkFaultParams = replace(prof.down, **link)  # type: ignore[arg-type]
    restarts = list(prof.restarts)
    for r in args.restart:
        vals = _floats(r, (1, 2), "--restart", ":")
        if vals[0] < 0 or (len(vals) == 2 and vals[1] < 0):
            raise UsageFailure(f"--restart {r!r}: times must be >= 0")
        restarts.append(Restart(vals[0], vals[1] if len(vals) == 2 else 0.5))
    stuck = list(prof.sensor.stuck)
    for s in args.stuck:
        vals = _floats(s, (2, 3), "--stuck", ":")
        win = _window(":".join(str(v) for v in vals[:2]), "--stuck")
        value = None
        if len(vals) == 3:
            if not vals[2].is_integer() or not 0 <= vals[2] <= 1023:
                raise UsageFailure(f"--stuck {s!r}: ADC must be an integer 0..1023")
            value = int(vals[2])
        stuck.append((win, value))
    spike = prof.sensor.spike_prob if args.spike is None else _prob(args.spike, "--spike")
    return FaultProfile(
        up=up, down=down,
        blackouts=prof.blackouts + tuple(_window(b, "--blackout") for b in args.blackout),
        restarts=tuple(restarts),
        occlusions=prof.occlusions + tuple(_window(o, "--occlude") for o in args.occlude),
        sensor=SensorFaults(tuple(stuck), spike, prof.sensor.spike_adc))


def _tag_id(tag: int, tb: Testbed, what: str) -> int:
    """A roof-tag id of the testbed's dictionary that no corner marker uses."""
    import cv2

    n = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, tb.dictionary)).bytesList.shape[0]
    if not 0 <= tag < n:
        raise UsageFailure(f"{what} {tag}: not an id of {tb.dictionary} (0..{n - 1})")
    if tag in {m.id for m in tb.corner_markers}:
        raise UsageFailure(f"{what} {tag}: a corner marker's id")
    return tag


def read_key(path: str) -> bytes:
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise UsageFailure(f"{path}: cannot read key ({e.strerror})") from None
    if len(raw) == 32:
        return raw
    text = raw.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != 32:
        raise UsageFailure(f"{path}: key must be 32 raw bytes or 64 hex digits")
    return key


def _run(args: argparse.Namespace) -> int:
    from firmware_sim.world import World, WorldSettings

    if args.lockstep == (args.link is not None):
        raise UsageFailure("give exactly one of --link URL or --lockstep")
    if not args.speedup > 0 or not math.isfinite(args.speedup):
        raise UsageFailure(f"--speedup {args.speedup}: must be > 0")
    tb = load_testbed(args.testbed)
    if args.roof_tag is not None:
        tb = dataclasses.replace(tb, roof_tag=dataclasses.replace(
            tb.roof_tag, id=_tag_id(args.roof_tag, tb, "--roof-tag")))
    arena = load_arena(args.arena)
    floor = load_floor(args.floor)
    check_floor_matches(floor, arena, args.floor, args.arena)
    if args.link:
        device = (args.link if "://" not in args.link and args.link != "pty" else
                  urlsplit(args.link).path if args.link.startswith("serial://") else None)
        if device is not None and not Path(device).exists():
            raise UsageFailure(f"--link {args.link}: no such serial device")
    if args.truth_log is not None:
        tl = Path(args.truth_log)
        if tl.is_dir() or not tl.parent.is_dir():
            raise UsageFailure(f"--truth-log {args.truth_log}: "
                               + ("is a folder" if tl.is_dir() else
                                  f"the folder {tl.parent} does not exist"))
    x, y, th = _floats(args.start, (3,), "--start", ",")
    collider = Collider(arena, tb.car.length / 2, tb.car.half_width)
    hit = collider.hits(x, y, math.radians(th))
    if hit is not None:
        raise UsageFailure(f"--start {args.start}: the car there overlaps the {hit} of "
                           f"{args.arena}")
    unknown = sorted(set(args.cover_marker) - {m.id for m in tb.corner_markers})
    if unknown:
        raise UsageFailure(f"--cover-marker {unknown[0]}: not a corner marker id of the testbed")
    if not 0 <= args.car_id <= 0xFFFF:
        raise UsageFailure(f"--car-id {args.car_id}: must be 0..65535")
    if args.watchdog_ms <= 0:
        raise UsageFailure(f"--watchdog-ms {args.watchdog_ms}: must be > 0")
    if not args.adc_noise >= 0:
        raise UsageFailure(f"--adc-noise {args.adc_noise}: must be >= 0")
    faults = fault_profile(args)
    key = read_key(args.key) if args.key else None
    fw = FirmwareSettings(car_id=args.car_id, batch_size=args.batch,
                          watchdog_ms=args.watchdog_ms,
                          min_turning_radius=tb.car.min_turning_radius,
                          max_speed=tb.car.max_speed)
    datagram = bool(args.link and args.link.startswith("zenoh://"))
    camera_model = camera_model_from(args.camera_model)
    if args.cover_marker:
        camera_model = dataclasses.replace(camera_model,
                                           covered_markers=tuple(args.cover_marker))
    settings = WorldSettings(seed=args.seed, datagram=datagram, key=key, firmware=fw,
                             sensor=SensorParams(noise_sigma=args.adc_noise), faults=faults,
                             camera=not args.no_camera, keep_truth=False,
                             random_boot_id=not args.lockstep,
                             firmware_impl=args.firmware,
                             camera_model=camera_model)
    world = World(arena, floor, tb, (x, y, math.radians(th)), settings, args.truth_log)
    if args.lockstep:
        from firmware_sim.lockstep import serve

        try:
            return serve(world, sys.stdin.buffer, sys.stdout.buffer)
        finally:
            world.close()
    from firmware_sim.realtime import Realtime, RealtimeOptions

    fps = args.camera_fps if args.camera_fps is not None else tb.camera.fps
    if not fps > 0:
        raise UsageFailure(f"--camera-fps {fps}: must be > 0")
    rt = Realtime(world, RealtimeOptions(link=args.link, speedup=args.speedup,
                                         camera=not args.no_camera,
                                         camera_port=args.camera_port, camera_fps=fps,
                                         duration_s=args.duration))

    def _stop(signum: int, frame: FrameType | None) -> None:
        rt.stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    if args.exit_with_parent:
        _watch_parent(rt.stop)
    started = False
    try:
        try:
            rt.start()
        except OSError as exc:   # the serial device or the camera port cannot be opened
            raise UsageFailure(f"--link {args.link}: cannot open ({exc})") from None
        started = True
        rt.run()
    finally:
        rt.close()
        if started:
            t = world.truth_now()
            print(f"firmware-sim: stopped at t={t['t_ms'] / 1000:.1f} s, collisions "
                  f"{t['collisions']}, dropped up/down {t['dropped_up']}/{t['dropped_down']}",
                  file=sys.stderr)
    return 0


def _watch_parent(stop: threading.Event, period_s: float = 0.25) -> None:
    """Set ``stop`` once this process is re-parented (its starter died: a SIGKILLed ``demo``
    or test must not leave an emulator running). Linux-portable: polls ``getppid``."""
    parent = os.getppid()

    def watch() -> None:
        while not stop.wait(period_s):
            if os.getppid() != parent:
                print(f"firmware-sim: parent process {parent} is gone; stopping",
                      file=sys.stderr)
                stop.set()
                return

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def build_camera_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="firmware-sim camera",
        description="One overhead camera that sees every car of a team: renders each car that "
        "publishes its truth on PREFIX/<id>/truth (every firmware-sim on a Zenoh link does) "
        "with its own roof tag into one frame, served as MJPEG over HTTP and as JPEG samples "
        "on PREFIX/camera (docs/emulator.md).")
    parser.add_argument("--link", required=True, metavar="URL",
                        help="zenoh://PREFIX?mode=client&connect=tcp/127.0.0.1:PORT (PREFIX: "
                             "the cars' common base, e.g. testbed/car)")
    parser.add_argument("--floor", required=True, metavar="floor.toml")
    parser.add_argument("--testbed", metavar="T.toml", default=str(DEFAULT_TESTBED),
                        help="testbed description (default: config/testbed.toml)")
    parser.add_argument("--camera-model", default="ideal", metavar="ideal|webcam|FILE.toml",
                        help="the camera's imperfections, latency and drops (as for a car's "
                             "camera)")
    parser.add_argument("--camera-fps", type=float, default=None, metavar="FPS",
                        help="wall-clock frame rate (default: testbed.toml camera.fps)")
    parser.add_argument("--camera-port", type=int, default=0, metavar="PORT",
                        help="HTTP port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--cover-marker", action="append", type=int, default=[], metavar="ID",
                        help="the camera does not see corner marker ID (repeatable)")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="K",
                        help="the frames' time stamps run K times the wall clock (as the "
                             "cars' --speedup)")
    parser.add_argument("--seed", type=int, default=0, metavar="N")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="exit after S wall seconds")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the process that started this one dies")
    return parser


def _run_camera(args: argparse.Namespace) -> int:
    from firmware_sim.scene import SceneCamera, SceneRenderer, parse_zenoh_url

    try:
        prefix, _, _, _ = parse_zenoh_url(args.link)
    except ValueError as e:
        raise UsageFailure(f"--link: {e}") from None
    tb = load_testbed(args.testbed)
    floor = load_floor(args.floor)
    if not args.speedup > 0 or not math.isfinite(args.speedup):
        raise UsageFailure(f"--speedup {args.speedup}: must be > 0")
    fps = args.camera_fps if args.camera_fps is not None else tb.camera.fps
    if not fps > 0:
        raise UsageFailure(f"--camera-fps {fps}: must be > 0")
    unknown = sorted(set(args.cover_marker) - {m.id for m in tb.corner_markers})
    if unknown:
        raise UsageFailure(f"--cover-marker {unknown[0]}: not a corner marker id of the testbed")
    model = camera_model_from(args.camera_model)
    if args.cover_marker:
        model = dataclasses.replace(model, covered_markers=tuple(args.cover_marker))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    if args.exit_with_parent:
        _watch_parent(stop)
    renderer = SceneRenderer(floor, tb, model, seed=args.seed)
    import zenoh

    try:
        cam = SceneCamera(args.link, renderer, fps, args.camera_port, args.speedup)
    except OSError as exc:
        raise UsageFailure(f"--camera-port {args.camera_port}: cannot open ({exc})") from None
    except zenoh.ZError as exc:
        raise UsageFailure(f"--link {args.link}: cannot open the zenoh session ({exc})"
                           ) from None
    try:
        for line in (f"ZENOH {prefix}", f"CAMERA {cam.server.url}",
                     f"CAMERA-ZENOH {cam.zcam.key}", f"HTTP {cam.server.base}", "READY"):
            print(line, flush=True)
        stop.wait(args.duration)
    finally:
        cam.close()
        print(f"firmware-sim camera: stopped, {cam.frames} frames, {cam.source.dropped} "
              f"dropped, {len(cam.cars)} car(s) seen", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    camera = bool(argv) and argv[0] == "camera"
    args = (build_camera_parser().parse_args(argv[1:]) if camera
            else build_parser().parse_args(argv))
    try:
        return _run_camera(args) if camera else _run(args)
    except (ConfigError, UsageFailure, BuildError) as e:
        print(f"firmware-sim: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:      # protocol.errors.UsageError (bad URL, key) and settings
        print(f"firmware-sim: error: {e}", file=sys.stderr)
        return 2
