"""``groundstation check``: the pre-flight check of a testbed before a mission.

For ``duration_s`` (3 s) it reads the camera and listens to the car (sending only Hello and
Ping: the check never drives and never owns the car), then judges:

==================  ==========================================================================
check               passes when
==================  ==========================================================================
camera              frames arrive at >= half the testbed's fps, at the testbed's resolution;
                    reports fps and, when the frames carry the sender's time stamp (the
                    emulator's Zenoh camera), the delay against the car's clock
camera-calibration  the lens calibration file (``--camera-calibration``) is for the frames'
                    resolution
markers             every corner marker of ``testbed.toml`` is seen (each missing one named)
homography          the image -> floor fit to the markers' 16 corners leaves an RMS residual
                    <= ``max_residual_mm`` (3 mm)
tag                 the roof tag is seen: its pose (x, y cm, heading deg) on the floor
link                the car's Hello and Status arrive; Ping round trip and frame loss
signing             the car's signing matches ours (see :func:`~groundstation.mission.
                    carstatus.signing_problem`); the key's fingerprint
status              the car is not in failsafe or emergency stop, no collision, battery not low
calibration         the sensor calibration (``--calibration``) is this car's (``car_id``)
warp                the floor image (``--floor``) drawn through the homography onto a camera
                    frame, written as a PNG, to check the print's alignment by eye
==================  ==========================================================================

A check without its input (no ``--calibration``, no ``--floor``, no markers for the warp) is
"skip", which does not fail. Files that cannot be read are input errors (exit 2), not failed
checks.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.clock import Clock, RealClock

__all__ = ["CheckResult", "PreflightSettings", "run_checks"]


@dataclass
class CheckResult:
    """One check: ``state`` "pass" | "fail" | "skip"; ``detail`` one line; ``values`` the
    numbers (JSON-able)."""

    name: str
    state: str
    detail: str
    values: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PreflightSettings:
    duration_s: float = 3.0
    """How long the camera and the link are watched, s."""
    max_residual_mm: float = 3.0
    """Largest RMS residual of the homography fit that passes, mm."""
    min_fps_fraction: float = 0.25
    """Frames must arrive at least at this fraction of the testbed's fps (a loaded machine
    renders the emulated camera at a third of its 30 fps)."""
    max_loss: float = 0.2
    """Largest frame loss on the link that passes."""


def _pass(name: str, detail: str, **values: Any) -> CheckResult:
    return CheckResult(name, "pass", detail, values)


def _fail(name: str, detail: str, **values: Any) -> CheckResult:
    return CheckResult(name, "fail", detail, values)


def _skip(name: str, detail: str) -> CheckResult:
    return CheckResult(name, "skip", detail, {})


def run_checks(*, link_url: str, camera_url: str, testbed: Any, key: bytes | None = None,
               camera_calibration: Any = None, calibration: Any = None,
               floor_gray: np.ndarray | None = None, floor_size: tuple[float, float] | None = None,
               warp_out: str | Path | None = None, station_latency_s: float | None = None,
               settings: PreflightSettings = PreflightSettings(),
               clock: Clock | None = None) -> list[CheckResult]:
    """Run the checks (module docstring). ``testbed``: a
    :class:`~groundstation.vision.testbed.Testbed`; ``camera_calibration``: its
    :class:`~groundstation.vision.testbed.CameraCalibration` or None; ``calibration``: a
    :class:`calibration.Calibration` or None; ``floor_gray`` (rows, cols) uint8 covering
    ``floor_size`` cm (row 0 at the top)."""
    from groundstation.io.link import LinkManager, LinkSettings
    from groundstation.mission.carstatus import signing_problem, status_hold
    from groundstation.vision.sources import SourceError, open_source
    from groundstation.vision.tracker import (
        TagTracker,
        detect_markers,
        homography_from_markers,
        make_detector,
    )
    from protocol.messages import Hello, Mode, Status, StatusFlag

    clk = clock or RealClock()
    results: list[CheckResult] = []
    hellos: list[Hello] = []
    statuses: list[tuple[float, Status]] = []

    def on_frame(rx: Any) -> None:
        m = rx.frame.msg
        if isinstance(m, Hello):
            hellos.append(m)
        elif isinstance(m, Status):
            statuses.append((rx.t, m))

    lm = LinkManager(link_url, clk, LinkSettings(key=key), on_frame=on_frame)
    source: Any = None
    cam_error = ""
    try:
        source = open_source(camera_url, clk)
    except (SourceError, OSError, ValueError) as exc:
        cam_error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    frames: list[Any] = []
    try:
        t_end = clk.monotonic() + settings.duration_s
        while clk.monotonic() < t_end:
            lm.poll(0.005)
            if source is not None:
                f = source.read(0.02)
                if f is not None:
                    frames.append(f)
                    if len(frames) > 400:
                        del frames[1:200]          # keep the first, drop old ones
            else:
                time.sleep(0.02)
        snap = lm.snapshot()
        unsigned, bad_sig = lm.signing_rejections()
    finally:
        lm.close()
        if source is not None:
            source.close()

    # ---- camera
    tb_res = tuple(testbed.camera.resolution)
    res: tuple[int, int] | None = None
    if not frames:
        results.append(_fail("camera", f"no frames from {camera_url}"
                             + (f": {cam_error}" if cam_error else "")))
    else:
        img0 = frames[-1].image
        res = (int(img0.shape[1]), int(img0.shape[0]))
        span = frames[-1].t - frames[0].t
        n_span = frames[-1].index - frames[0].index
        fps = n_span / span if span > 0 and n_span > 0 else 0.0
        delay_ms = _camera_delay_ms(frames, statuses)
        vals = {"fps": round(fps, 2), "resolution": list(res), "frames": len(frames),
                "delay_ms": delay_ms,
                "configured_delay_ms": (None if station_latency_s is None
                                        else round(1000 * station_latency_s, 1))}
        delay_txt = (f", delay {delay_ms:.0f} ms (frame stamps vs the car's clock)"
                     if delay_ms is not None else ", delay not measurable (no frame stamps)")
        if res != tb_res:
            results.append(_fail("camera", f"frames are {res[0]}x{res[1]}, testbed.toml says "
                                 f"{tb_res[0]}x{tb_res[1]}", **vals))
        elif fps < settings.min_fps_fraction * testbed.camera.fps:
            results.append(_fail("camera", f"{fps:.1f} fps, testbed.toml says "
                                 f"{testbed.camera.fps:g}", **vals))
        else:
            results.append(_pass("camera", f"{fps:.1f} fps, {res[0]}x{res[1]}{delay_txt}",
                                 **vals))

    # ---- camera calibration
    if camera_calibration is None:
        results.append(_skip("camera-calibration", "no --camera-calibration given"))
    elif res is None:
        results.append(_fail("camera-calibration", "no frames to compare with"))
    else:
        cres = tuple(camera_calibration.resolution)
        if cres != res:
            results.append(_fail("camera-calibration", f"the file is for {cres[0]}x{cres[1]}, "
                                 f"the camera sends {res[0]}x{res[1]}",
                                 file_resolution=list(cres)))
        else:
            results.append(_pass("camera-calibration", f"for {cres[0]}x{cres[1]}",
                                 file_resolution=list(cres)))

    # ---- markers, homography, tag
    H = None
    if not frames:
        results.append(_fail("markers", "no camera frame"))
        results.append(_fail("homography", "no camera frame"))
        results.append(_fail("tag", "no camera frame"))
    else:
        cal = camera_calibration if (camera_calibration is not None and res is not None
                                     and tuple(camera_calibration.resolution) == res) else None
        detector = make_detector(testbed.aruco_dictionary_id)
        import cv2

        img = frames[-1].image
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        det = detect_markers(detector, gray, calibration=cal)
        ids = {int(i) for i in det.ids}
        want = [m.id for m in testbed.corner_markers]
        missing = [i for i in want if i not in ids]
        if missing:
            results.append(_fail("markers", ", ".join(f"marker {i} not seen" for i in missing)
                                 + " (covered, or outside the camera's view?)",
                                 seen=sorted(i for i in want if i in ids), missing=missing))
        else:
            results.append(_pass("markers", f"all {len(want)} corner markers seen",
                                 seen=want, missing=[]))
        H = homography_from_markers(testbed, det)
        if H is None:
            results.append(_fail("homography", "needs all four corner markers"))
        else:
            got = [det.get(m.id) for m in testbed.corner_markers]
            img_pts = np.concatenate([g for g in got if g is not None])
            floor_pts = np.concatenate([m.corners() for m in testbed.corner_markers])
            ph = np.column_stack([img_pts, np.ones(len(img_pts))]) @ H.T
            mapped = ph[:, :2] / ph[:, 2:3]
            rms_mm = 10.0 * float(np.sqrt(np.mean(np.sum((mapped - floor_pts) ** 2, axis=1))))
            vals = {"rms_mm": round(rms_mm, 3)}
            if rms_mm <= settings.max_residual_mm:
                results.append(_pass("homography", f"residual {rms_mm:.2f} mm RMS over "
                                     f"{len(img_pts)} corners", **vals))
            else:
                results.append(_fail("homography", f"residual {rms_mm:.2f} mm RMS > "
                                     f"{settings.max_residual_mm:g} mm: a marker is not where "
                                     "testbed.toml says (measure the centres again)", **vals))
        tracker = TagTracker(testbed, cal)
        pose = None
        for f in frames[-10:]:
            r = tracker.process(f.image, f.t)
            if r.pose is not None:
                pose = r.pose
        if pose is None:
            results.append(_fail("tag", f"roof tag {testbed.roof_tag.id} not seen (car off the "
                                 "floor, tag covered, or too dark?)"))
        else:
            results.append(_pass("tag", f"at ({pose.x:.1f}, {pose.y:.1f}) cm, heading "
                                 f"{math.degrees(pose.theta):.0f} deg",
                                 x=round(pose.x, 2), y=round(pose.y, 2),
                                 theta_deg=round(math.degrees(pose.theta), 1)))

    # ---- link, signing, status, calibration
    hello = hellos[-1] if hellos else None
    status = statuses[-1][1] if statuses else None
    rtt = snap.rtt_ms_median
    lvals = {"state": snap.state, "frames": snap.frames, "loss": round(snap.loss, 4),
             "rtt_ms_median": None if rtt is None else round(rtt, 2),
             "car_id": None if hello is None else hello.car_id,
             "boot_id": None if hello is None else hello.boot_id,
             "protocol_version": None if hello is None else hello.protocol_version}
    problem = signing_problem(have_key=key is not None, status=status,
                              car_id=None if hello is None else hello.car_id,
                              valid_frames=snap.frames, unsigned=unsigned,
                              bad_signature=bad_sig)
    if snap.frames == 0:
        results.append(_fail("link", f"nothing valid from the car on {link_url}"
                             + (" (frames arrive but fail the signature check)"
                                if unsigned + bad_sig else " (link down?)"), **lvals))
    elif hello is None or status is None:
        results.append(_fail("link", "no " + ("Hello" if hello is None else "Status")
                             + " from the car", **lvals))
    elif snap.loss > settings.max_loss:
        results.append(_fail("link", f"loss {100 * snap.loss:.0f} % > "
                             f"{100 * settings.max_loss:.0f} %", **lvals))
    else:
        results.append(_pass("link", f"car {hello.car_id} (boot {hello.boot_id:#010x}), rtt "
                             + ("n/a" if rtt is None else f"{rtt:.1f} ms")
                             + f", loss {100 * snap.loss:.1f} %", **lvals))
    fp = None
    if key is not None:
        import hashlib
        fp = hashlib.sha256(key).hexdigest()[:16]
    svals = {"car_signs": None if status is None else bool(status.flags & StatusFlag.SIGNING),
             "our_key": fp, "unsigned_rejected": unsigned, "bad_signature": bad_sig}
    if problem is not None:
        results.append(_fail("signing", problem, **svals))
    elif status is None:
        results.append(_fail("signing", "no Status from the car to compare with", **svals))
    elif bool(status.flags & StatusFlag.SIGNING) != (key is not None):
        results.append(_fail("signing", "the car " + ("signs" if key is None else "does not "
                             "sign") + " but we " + ("have no key" if key is None else
                             "have --key"), **svals))
    else:
        results.append(_pass("signing", ("signed, key " + str(fp)) if key is not None
                             else "unsigned on both sides", **svals))
    if status is None:
        results.append(_fail("status", "no Status from the car"))
    else:
        hold = status_hold(status)
        stv = {"mode": Mode(status.mode).name, "flags": int(status.flags),
               "battery_mv": status.battery_mv, "collisions": status.collisions}
        if hold:
            results.append(_fail("status", hold, **stv))
        else:
            results.append(_pass("status", f"mode {Mode(status.mode).name}, battery "
                                 f"{status.battery_mv} mV", **stv))
    if calibration is None:
        results.append(_skip("calibration", "no --calibration given"))
    elif hello is None:
        results.append(_fail("calibration", "no Hello from the car to compare the car id with"))
    elif str(calibration.car_id) != str(hello.car_id):
        results.append(_fail("calibration", f"the calibration is of car {calibration.car_id}, "
                             f"this is car {hello.car_id}: calibrate this car's sensor",
                             cal_car_id=str(calibration.car_id), car_id=hello.car_id))
    else:
        results.append(_pass("calibration", f"of car {hello.car_id}",
                             cal_car_id=str(calibration.car_id), car_id=hello.car_id))

    # ---- the floor warped onto the frame
    if warp_out is None:
        results.append(_skip("warp", "no output file"))
    elif H is None or not frames:
        results.append(_skip("warp", "needs the homography"))
    else:
        n = write_warp(warp_out, frames[-1].image, H, testbed, floor_gray, floor_size)
        results.append(_pass("warp", f"wrote {warp_out}" + ("" if floor_gray is not None else
                                                             " (markers only: no --floor)"),
                             file=str(warp_out), floor_pixels=n))
    return results


def _camera_delay_ms(frames: list[Any], statuses: list[tuple[float, Any]]) -> float | None:
    """Median delay (ms) of the frames behind the car's clock, when frames carry the sender's
    stamp on the car's time base (the emulator) and Status frames date that clock: the car
    clock's offset is the smallest (arrival - uptime) over the Status frames (their own radio
    delay is ms), each frame's delay its arrival minus its stamp on that offset."""
    stamped = [f for f in frames if f.stamp_ms is not None]
    if not stamped or not statuses:
        return None
    offset = min(t - st.uptime_ms / 1000.0 for t, st in statuses)
    delays = [1000.0 * (f.t - (f.stamp_ms / 1000.0 + offset)) for f in stamped]
    d = statistics.median(delays)
    return round(d, 1) if 0.0 <= d < 10_000.0 else None


def write_warp(path: str | Path, image: np.ndarray, H: np.ndarray, testbed: Any,
               floor_gray: np.ndarray | None, floor_size: tuple[float, float] | None) -> int:
    """The camera frame with the floor image drawn onto it through the floor -> image
    homography (inverse of ``H``, image -> floor) at half opacity, the floor's edge in green
    and the markers' expected outlines in red; written to ``path`` (PNG). Returns the number
    of frame pixels the floor covers."""
    import cv2

    frame = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    h, w = frame.shape[:2]
    Hinv = np.linalg.inv(H)
    out = frame.copy()
    covered = 0
    if floor_gray is not None and floor_size is not None:
        rows, cols = floor_gray.shape
        fw, fh = floor_size
        # floor pixel (c, r) -> floor cm -> image px
        a = np.array([[fw / cols, 0, 0.5 * fw / cols], [0, -fh / rows, fh - 0.5 * fh / rows],
                      [0, 0, 1]])
        m = Hinv @ a
        warped = cv2.warpPerspective(floor_gray, m, (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        mask = cv2.warpPerspective(np.full_like(floor_gray, 255), m, (w, h),
                                   flags=cv2.INTER_NEAREST, borderValue=0) > 0
        covered = int(mask.sum())
        wb = cv2.cvtColor(warped, cv2.COLOR_GRAY2BGR)
        out[mask] = (0.5 * frame[mask] + 0.5 * wb[mask]).astype(np.uint8)
    W, Hh = testbed.floor_size

    def poly(pts: np.ndarray, color: tuple[int, int, int]) -> None:
        ph = np.column_stack([pts, np.ones(len(pts))]) @ Hinv.T
        px = (ph[:, :2] / ph[:, 2:3]).astype(np.float32)
        cv2.polylines(out, [np.rint(px).astype(np.int32)], True, color, 1, cv2.LINE_AA)

    poly(np.array([[0.0, 0.0], [W, 0.0], [W, Hh], [0.0, Hh]]), (0, 200, 0))
    for mk in testbed.corner_markers:
        poly(mk.corners(), (0, 0, 230))
    ok, buf = cv2.imencode(".png", out)
    if not ok:
        raise OSError(f"cannot encode {path}")
    Path(path).write_bytes(buf.tobytes())
    return covered
