"""``calibrate``: measure and fit the ADC-vs-gray curve of a car's floor sensor.

Every error is one line on stderr (``calibrate: error: FILE:LINE: ...`` or ``FILE: field
'NAME': ...``) with exit status 2, and no output file is left behind (all files are written
atomically). See docs/calibration.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationError
from calibration.model import DEFAULT_SLOPE_FRACTION, DEFAULT_SLOPE_WINDOW


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="calibrate",
        description="Measure and fit the floor sensor's ADC = f(gray) curve of one car.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    strip = sub.add_parser("strip", help="write a printable strip of labelled gray patches")
    strip.add_argument("--out", required=True, help="output PNG")
    strip.add_argument("--levels", default="0:255:8",
                       help="START:STOP:STEP gray levels, STOP included (default 0:255:8)")
    strip.add_argument("--toml", help="placement file to write (default: the PNG's name with .toml)")
    strip.add_argument("--size", type=float, nargs=2, default=[140.0, 140.0], metavar=("W", "H"),
                       help="sheet size in cm (default 140 140, the testbed floor)")
    strip.add_argument("--patch", type=float, default=12.0, help="patch side in cm (default 12)")
    strip.add_argument("--px-per-cm", type=float, default=10.0, help="resolution (default 10)")
    col = sub.add_parser("collect", help="record ADC samples patch by patch from a live link")
    col.add_argument("--link", required=True, metavar="URL")
    col.add_argument("--camera", metavar="URL",
                     help="overhead camera (MJPEG URL or device number): find the patch the car "
                          "is on instead of asking (needs --strip)")
    col.add_argument("--testbed", metavar="T.toml",
                     help="testbed description for --camera (default: config/testbed.toml)")
    col.add_argument("--out", required=True, help="samples CSV")
    col.add_argument("--strip", metavar="STRIP_TOML",
                     help="strip.toml: patch order, gray levels and positions for the prompts")
    col.add_argument("--levels", default="0:255:8",
                     help="gray levels to visit when no --strip is given (default 0:255:8)")
    col.add_argument("--samples", type=int, default=100, metavar="N",
                     help="readings recorded per patch (default 100)")
    col.add_argument("--settle-ms", type=float, default=300.0,
                     help="readings taken less than this long after Enter are dropped (default 300)")
    col.add_argument("--discard", type=int, default=3,
                     help="further readings dropped after the settling time (default 3)")
    col.add_argument("--timeout", type=float, default=10.0,
                     help="seconds without readings before giving up (default 10)")
    col.add_argument("--key-file", help="file with the link's 32-byte signing key in hex")
    col.add_argument("--car", help="car id to record (default: from the car's Hello)")
    fit = sub.add_parser("fit", help="fit the curve to collected samples")
    fit.add_argument("samples", help="samples CSV")
    fit.add_argument("--out", required=True, help="cal.toml to write")
    fit.add_argument("--json", action="store_true", help="print the residual report as JSON")
    fit.add_argument("--car", help="car id (default: the CSV's '# car=' line, else 'unknown')")
    fit.add_argument("--slope-fraction", type=float, default=DEFAULT_SLOPE_FRACTION,
                     help="working range: slope >= this fraction of the maximum "
                          f"(default {DEFAULT_SLOPE_FRACTION:g})")
    fit.add_argument("--slope-window", type=float, default=DEFAULT_SLOPE_WINDOW,
                     help="gray levels over which the slope is taken "
                          f"(default {DEFAULT_SLOPE_WINDOW:g})")
    ev = sub.add_parser("eval", help="evaluate the curve or its inverse, as JSON")
    ev.add_argument("cal", help="cal.toml")
    g = ev.add_mutually_exclusive_group(required=True)
    g.add_argument("--gray", type=float, nargs="+")
    g.add_argument("--adc", type=float, nargs="+")
    ev.add_argument("--floor", metavar="FLOOR_TOML",
                    help="with --adc: also give the signal u and sigma_u through this floor's map")
    show = sub.add_parser("show", help="plot samples, curve, working range and sigma band")
    show.add_argument("cal", help="cal.toml")
    show.add_argument("--out", required=True, help="output PNG")
    show.add_argument("--samples", help="samples CSV to draw as well")
    cam = sub.add_parser("camera", help="calibrate the overhead camera's lens with a ChArUco "
                                        "board: board, collect, fit")
    csub = cam.add_subparsers(dest="camera_command", required=True, metavar="STEP")
    bd = csub.add_parser("board", help="write the ChArUco board at true size (PNG + PDF)")
    bd.add_argument("--out", required=True, help="board PNG (the PDF is written beside it)")
    bd.add_argument("--dpi", type=float, default=300.0, help="PNG resolution (default 300)")
    bd.add_argument("--testbed", metavar="T.toml", help="the [charuco] table to use "
                                                        "(default: config/testbed.toml)")
    cc = csub.add_parser("collect", help="save sharp, well-spread views of the board from a "
                                         "live camera")
    cc.add_argument("--camera", required=True, metavar="URL",
                    help="camera: MJPEG/RTSP URL, /dev/videoN or a device number")
    cc.add_argument("--out", required=True, metavar="DIR", help="folder for the view PNGs")
    cc.add_argument("--views", type=int, default=20, help="views to keep (default 20)")
    cc.add_argument("--timeout", type=float, default=300.0,
                    help="give up after this many seconds (default 300)")
    cc.add_argument("--still-px", type=float, default=0.5,
                    help="a view counts when the board moved less than this since the "
                         "previous frame (default 0.5 px)")
    cc.add_argument("--testbed", metavar="T.toml")
    cf = csub.add_parser("fit", help="fit the lens model to the views; write camera.toml")
    cf.add_argument("views", nargs="+", help="view images or folders of them")
    cf.add_argument("--out", required=True, help="camera.toml to write")
    cf.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    cf.add_argument("--k3", action="store_true", help="fit k3 as well (default: k3 = 0)")
    cf.add_argument("--max-view-error", type=float, default=1.0, metavar="PX",
                    help="views above max(3 x median, PX) reprojection RMS are rejected "
                         "(default 1.0)")
    cf.add_argument("--testbed", metavar="T.toml")
    col.add_argument("--camera-calibration", metavar="camera.toml",
                     help="lens calibration for --camera (calibrate camera fit)")
    return parser


def _now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _cmd_strip(args: argparse.Namespace) -> int:
    from calibration.strip import layout, parse_levels, write_strip

    levels = parse_levels(args.levels)
    png = Path(args.out)
    toml_path = Path(args.toml) if args.toml else png.with_suffix(".toml")
    try:
        image = str(png.resolve().relative_to(toml_path.resolve().parent))
    except ValueError:
        image = str(png.resolve())
    strip = layout(levels, size=(args.size[0], args.size[1]), patch=args.patch,
                   px_per_cm=args.px_per_cm, image=image)
    title = (f"calibration strip {args.levels}  {len(levels)} patches of {args.patch:g} cm  "
             f"sheet {args.size[0]:g} x {args.size[1]:g} cm: print at 100 %")
    write_strip(png, toml_path, strip, title)
    print(f"wrote {png} and {toml_path}: {len(levels)} patches", file=sys.stderr)
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    from calibration.collect import Target, collect, collect_with_camera
    from calibration.strip import load_strip, parse_levels

    if args.camera and not args.strip:
        raise CalibrationError("--camera needs --strip (where the patches lie on the floor)")
    if args.strip:
        s = load_strip(args.strip)
        targets = [Target(p.index, p.gray, p.center) for p in s.patches]
    else:
        targets = [Target(i, g) for i, g in enumerate(parse_levels(args.levels))]
    key = None
    if args.key_file:
        try:
            key = bytes.fromhex(Path(args.key_file).read_text().strip())
        except (OSError, ValueError) as exc:
            raise CalibrationError(f"cannot read the key: {exc}", path=args.key_file) from None
    meta = {"date": _now(), "link": args.link}
    if args.car:
        meta["car"] = args.car
    if args.strip:
        meta["strip"] = str(args.strip)
    if args.camera:
        from calibration.camera import DEFAULT_TESTBED, load_geometry

        collect_with_camera(args.link, load_strip(args.strip), args.camera,
                            load_geometry(args.testbed or DEFAULT_TESTBED),
                            lens=args.camera_calibration,
                            samples=args.samples, discard=args.discard, settle_ms=args.settle_ms,
                            timeout_s=args.timeout, key=key, stderr=sys.stderr, out=args.out,
                            meta=meta)
        return 0
    collect(args.link, targets, samples=args.samples, discard=args.discard,
            settle_ms=args.settle_ms,
            timeout_s=args.timeout, key=key, stdin=sys.stdin, stderr=sys.stderr,
            out=args.out, meta=meta)
    return 0


def _cmd_fit(args: argparse.Namespace) -> int:
    from calibration.calfile import save_calibration
    from calibration.model import fit_calibration
    from calibration.samples import read_samples

    samples = read_samples(args.samples)
    car = args.car or samples.meta.get("car", "unknown")
    if not 0 < args.slope_fraction < 1:
        raise CalibrationError("--slope-fraction must lie strictly between 0 and 1")
    if not args.slope_window > 0:
        raise CalibrationError("--slope-window must be positive")
    try:
        cal = fit_calibration(samples, car_id=car, date=_now(),
                              slope_fraction=args.slope_fraction, slope_window=args.slope_window)
    except CalibrationError as exc:
        if exc.path is None:
            raise CalibrationError(exc.message, path=args.samples) from None
        raise
    save_calibration(args.out, cal)
    report = {
        "range_max_gray": cal.range_max_gray,
        "range_min_gray": cal.range_min_gray,
        "sigma_adc": cal.sigma_adc,
        "rms_residual_adc": cal.rms_residual_adc,
        "samples": cal.n_samples,
        "patches": len(cal.patches),
        "slope_threshold": cal.slope_threshold,
        "car_id": cal.car_id,
        "out": str(args.out),
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(f"wrote {args.out}: working range gray {cal.range_min_gray:.1f}..{cal.range_max_gray:.1f}, "
              f"sigma {cal.sigma_adc:.2f} ADC, RMS residual {cal.rms_residual_adc:.2f} ADC, "
              f"{cal.n_samples} samples on {len(cal.patches)} patches")
    return 0


def _finite(values: list[float], name: str, lo: float, hi: float) -> np.ndarray:
    for v in values:
        if not math.isfinite(v) or not lo <= v <= hi:
            raise CalibrationError(f"--{name} {v:g} outside {lo:g}..{hi:g}")
    return np.asarray(values, dtype=np.float64)


def _cmd_eval(args: argparse.Namespace) -> int:
    from calibration.calfile import load_calibration

    cal = load_calibration(args.cal)
    out: dict[str, Any]
    if args.gray is not None:
        if args.floor:
            raise CalibrationError("--floor goes with --adc")
        g = _finite(args.gray, "gray", 0, 255)
        out = {
            "gray": g.tolist(),
            "adc": cal.adc_from_gray(g).tolist(),
            "in_range": ((g >= cal.range_min_gray) & (g <= cal.range_max_gray)).tolist(),
        }
    else:
        a = _finite(args.adc, "adc", 0, 1023)
        gray, sat = cal.gray_from_adc(a)
        out = {"adc": a.tolist(), "gray": gray.tolist(), "saturated": sat.tolist(),
               "sigma_gray": cal.sigma_gray(gray).tolist()}
        if args.floor:
            from calibration.floormap import FloorFileError, load_floor
            from calibration.model import SignalModel

            try:
                spec = load_floor(args.floor)
            except FloorFileError as exc:
                raise CalibrationError(str(exc)) from None
            sm = SignalModel(cal, spec.map)
            u, su, _ = sm.u_from_adc(a)
            out.update(u=u.tolist(), sigma_u=su.tolist(), u_saturation=sm.u_saturation)
    out.update(range_min_gray=cal.range_min_gray, range_max_gray=cal.range_max_gray,
               sigma_adc=cal.sigma_adc)
    print(json.dumps(out))
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from calibration.calfile import load_calibration
    from calibration.plot import plot_calibration
    from calibration.samples import read_samples

    cal = load_calibration(args.cal)
    samples = read_samples(args.samples) if args.samples else None
    plot_calibration(cal, args.out, samples)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _cmd_camera(args: argparse.Namespace) -> int:
    from calibration import lens

    spec = lens.load_board(args.testbed or lens.DEFAULT_TESTBED)
    if args.camera_command == "board":
        png, pdf = lens.write_board(args.out, spec, args.dpi)
        w, h = spec.size_cm
        print(f"wrote {png} ({args.dpi:g} dpi) and {pdf}: board {w:g} x {h:g} cm, "
              "print at 100 %", file=sys.stderr)
        return 0
    if args.camera_command == "collect":
        if args.views < 4:
            raise CalibrationError(f"--views {args.views}: need at least 4")
        paths = lens.collect_views(args.camera, spec, args.out, views=args.views,
                                   timeout_s=args.timeout, still_px=args.still_px)
        print(f"wrote {len(paths)} views to {args.out}", file=sys.stderr)
        return 0
    import cv2

    files = lens.view_files(args.views)
    images = [(str(f), cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)) for f in files]
    fit = lens.fit_views(images, spec, k3=args.k3, max_view_error_px=args.max_view_error)
    lens.save_camera_toml(args.out, fit, {"date": _now(), "board": (
        f"{spec.squares[0]}x{spec.squares[1]} {spec.dictionary} "
        f"{spec.square_size:g}/{spec.marker_size:g} cm")})
    if args.json:
        print(json.dumps(fit.as_dict(), indent=1))
    else:
        for v in fit.views:
            err = "-" if v.error_px is None else f"{v.error_px:.3f} px"
            print(f"{v.name}: {v.corners} corners, {err}"
                  + ("" if v.used else f"  REJECTED: {v.reason}"))
        d = fit.dist_coeffs
        print(f"RMS {fit.rms_px:.3f} px over {sum(v.used for v in fit.views)} views; "
              f"fx {fit.camera_matrix[0, 0]:.1f} fy {fit.camera_matrix[1, 1]:.1f} "
              f"k1 {d[0]:.4f} k2 {d[1]:.4f} p1 {d[2]:.5f} p2 {d[3]:.5f}")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


COMMANDS = {"strip": _cmd_strip, "camera": _cmd_camera, "collect": _cmd_collect, "fit": _cmd_fit,
            "eval": _cmd_eval, "show": _cmd_show}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except CalibrationError as exc:
        print(f"calibrate: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        name = f"{exc.filename}: " if exc.filename else ""
        print(f"calibrate: error: {name}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("calibrate: interrupted; nothing written", file=sys.stderr)
        return 130
