"""The mission against a live car: a radio link (serial, pty, socket or Zenoh) and a camera
(device, HTTP/RTSP stream, Zenoh), on the real clock. ``groundstation run`` and ``demo``.

Threads: the camera thread reads frames and runs the tracker (poses go to the control loop
through a queue); the planning worker (a child process at nice 10, see
:mod:`~groundstation.mission.brain`); the MCAP log's writer thread; the control loop (the
caller's thread) polls the link, feeds the executive and sends a command after every ADC
packet and at least every ``period_s``, so that a reading's effect leaves within a millisecond
or two of its arrival and the car's 0.5 s watchdog is always fed.

The path from an ADC frame's read to the next command's write is kept short: the log calls on
it only enqueue (the writer thread builds the JSON and compresses, batched every 50 ms, so it
does not wake up to contend for the GIL at that moment), the true-geometry clearance of the
poses is computed once a second, vectorized, after a command went out
(:meth:`Executive.catch_up`), and the camera and writer threads run at a lower priority
(``RealtimeOptions.camera_nice``, ``writer_nice``; per thread on Linux, no privileges needed).
What is left on a shared machine is mostly the control thread waiting for a CPU (measurements:
docs/mission.md, "Measurements behind the choices").

On every exit path (mission done, failure, Ctrl-C, an exception) the car is sent stop
commands before the link closes.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundstation.clock import RealClock, VirtualClock
from groundstation.io.link import SessionRefused
from groundstation.mission.ground import LinkSide
from groundstation.mission.station import MissionSettings, build_station
from groundstation.vision.testbed import TestbedError
from protocol.messages import Mode

__all__ = ["RealtimeOptions", "run_mission"]


@dataclass(frozen=True)
class RealtimeOptions:
    period_s: float = 0.05
    """Longest time between two commands, s (>= 20 Hz)."""
    stats_every_s: float = 1.0
    """Link statistics are logged this often, s."""
    first_pose_timeout_s: float = 60.0
    """Give up when no pose and no frame arrived within this time, s."""
    stop_repeats: int = 5
    """Stop commands sent on exit."""
    process_worker: bool = True
    """Run strategy and planner in a child process (no GIL contention with the control
    loop); False: a thread, as in lockstep."""
    writer_nice: int = 10
    """Niceness added to the MCAP log's writer thread (Linux: that thread only, permitted
    without privileges; 0 = none): it only has to keep up on average."""
    camera_nice: int = 5
    """Niceness added to the camera/tracker thread (Linux: that thread only; 0 = none), so
    that on a busy machine the control loop wins the CPU (see docs/mission.md)."""
    camera_latency_s: float | None = None
    """Time from a frame's exposure to its arrival at the ground station, wall s (encoding,
    transmission, decoding), for frames that carry no capture time of their own; poses are
    dated back by it. None: testbed.toml ``camera.latency_ms`` (``groundstation
    camera-latency`` measures it), else :data:`DEFAULT_CAMERA_LATENCY_S`."""


#: The emulator's ideal camera over MJPEG on one machine: ~45 ms (pose stamps vs. the truth
#: log); used only when nothing better is known.
DEFAULT_CAMERA_LATENCY_S = 0.045


class _Controls:
    """The live view's Stop / Resume (:class:`groundstation.view.MissionControls`): the
    buttons only set a flag (from the page server's thread); the control loop applies it at
    its next iteration (within ~20 ms): :meth:`Executive.set_paused`, a speed-0 command and the
    car's e-stop latch (``Estop`` engage, firmware v2) at once, speed-0 commands every period
    while stopped; Resume releases the latch (``Estop`` release) and the mission's next
    command, a newer id, drives again."""

    def __init__(self) -> None:
        self._paused = threading.Event()
        self.changed = threading.Event()
        self.used = False       # pressed at least once: the e-stop latch is managed from then

    @property
    def paused(self) -> bool:
        return self._paused.is_set()

    def stop(self) -> None:
        self.used = True
        self._paused.set()
        self.changed.set()

    def resume(self) -> None:
        self.used = True
        self._paused.clear()
        self.changed.set()


class _Camera(threading.Thread):
    """Reads the source, dates each frame (its capture time when the source has one, else
    its arrival minus ``latency_s``), tracks it, logs ``/tracker/frame``, shows the frame in
    the live view and puts poses on ``out``. A tracker ValueError (a lens file for another
    resolution) ends the thread with ``error`` set."""

    def __init__(self, source: Any, tracker: Any, out: queue.Queue[Any], nice: int = 0,
                 latency_s: float = 0.0, log: Any = None, view: Any = None) -> None:
        from groundstation.vision.sources import FrameStats

        super().__init__(name="camera", daemon=True)
        self.nice = nice
        self.view = view
        self.source = source
        self.tracker = tracker
        self.out = out
        self.latency_s = latency_s
        self.log = log
        self.stats = FrameStats(log, default_latency_s=latency_s)
        self.stop = threading.Event()
        self.frames = 0
        self.lost = 0
        self.error: str | None = None
        self.track_s: list[float] = []

    def run(self) -> None:
        if self.nice > 0:
            with contextlib.suppress(OSError, AttributeError):   # Linux: this thread only
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)
        while not self.stop.is_set():
            f = self.source.read(0.1)
            if f is None:
                if self.source.ended:
                    return
                continue
            self.frames += 1
            t_cap = f.capture_t if f.capture_t is not None else f.t - self.latency_s
            self.stats.arrived(f.t, t_cap, f.frame_n, getattr(self.source, "frames_dropped",
                                                               None))
            t0 = time.perf_counter()
            try:
                res = self.tracker.process(f.image, t_cap)
            except ValueError as exc:
                self.error = str(exc)
                return
            self.track_s.append(time.perf_counter() - t0)
            self._deliver(f.image, res)

    def _deliver(self, image: Any, res: Any) -> None:
        """Log the tracker's result, show it in the view and hand on the pose."""
        if self.log is not None:
            self.log.log_track(res)       # /tracker/frame, and /pose when there is one
        if self.view is not None:     # the frame and what the tracker made of it
            self.view.publish("camera", (image, res))
        if res.pose is not None:
            self.out.put(res.pose)
        else:
            self.lost += 1


def run_mission(*, link_url: str, camera_url: str, arena: str | Path, floor: str | Path,
                calibration: str | Path, testbed: str | Path, settings: MissionSettings,
                log_path: str | Path | None = None, key: bytes | None = None,
                start: tuple[float, float, float] | None = None,
                say: Callable[[str], None] = print, options: RealtimeOptions = RealtimeOptions(),
                stop_event: threading.Event | None = None, speedup: float = 1.0,
                metadata: dict[str, str] | None = None, return_state: bool = False,
                camera_calibration: str | Path | None = None, view: Any = None,
                keys: Any = None, watch: Callable[[], str | None] | None = None) -> Any:
    """Run the mission in real time; returns the summary dict.

    ``stop_event`` ends the mission at once (the operator: SIGTERM, SIGINT); ``watch`` is asked
    every 50 ms of wall time and ends the mission when it returns a reason (``demo``: "the
    emulator exited with status -9"); either way the car is sent its stop, the log is closed and
    the summary says why (``error``).

    ``view`` (a :class:`groundstation.view.ViewOptions`, or None for none) serves the live
    view (page and/or Foxglove server); with a log, the view's Foxglove channels (``/scene``,
    ``/posterior``, ``/camera``, ...) are written to it either way.

    ``speedup`` > 1 matches an emulator run with ``--speedup``: the ground station's clock
    then runs that many times the wall clock too (a :class:`VirtualClock` with that rate), so
    speeds, timeouts and dwell times keep their meaning."""
    import sys

    from groundstation.io.link import LinkSettings
    from groundstation.io.log import LogWriter
    from groundstation.vision.sources import open_source

    # The control loop shares the interpreter with the camera and planning threads: a short
    # GIL switch interval bounds how long a received ADC packet waits for the loop (~1 ms
    # instead of the default 5 ms).
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    clock: Any = RealClock() if speedup == 1.0 else VirtualClock(rate=speedup)
    from groundstation.mission.lockstep import mission_metadata

    # the files' texts, so that ``groundstation replay`` can rebuild the ground station from
    # the log alone (start in degrees, as on the command line)
    md = mission_metadata(
        mode="run", algorithm=settings.algorithm, arena=arena, floor=floor,
        calibration=calibration, testbed=testbed,
        start=None if start is None else (start[0], start[1], math.degrees(start[2])))
    md.update(metadata or {})
    md.update({"link": link_url, "camera": camera_url, "speedup": str(speedup)})
    # the log is written by its own thread: the control loop only enqueues records
    log = LogWriter(log_path, clock, background_flush=True, metadata=md,
                    background_write=True, writer_nice=options.writer_nice) \
        if log_path is not None else None
    live: Any = None
    controls = _Controls()
    say_out = say

    def say_and_show(line: str) -> None:
        say_out(line)
        if live is not None:
            live.publisher.publish("log", ("info", line))

    if view is not None or log is not None:
        say = say_and_show
    station = build_station(arena_path=arena, floor_path=floor, cal_path=calibration,
                            testbed_path=testbed, start=start, settings=settings, say=say,
                            log=log, process_worker=options.process_worker,
                            camera_calibration=camera_calibration)
    ex = station.executive
    if view is not None or log is not None:
        live = _start_view(view, clock, station, settings, testbed, log, say_out)
        live.publisher.set_controls(controls)
    got_adc = [False]
    rx_t: list[float] = []
    latency: list[float] = []
    events: list[str] = []

    def on_adc_frame(rx: Any) -> None:
        got_adc[0] = True
        rx_t.append(rx.t)     # when the link manager read it (clock s)

    def on_event(ev: Any) -> None:
        events.append(ev.kind)
        if ev.kind in ("up", "degraded", "lost", "peer_restarted", "transport_lost",
                       "peer_back", "open_failed"):
            t_rel = ev.t - (ex.t0 if ex.t0 is not None else ev.t)
            say(f"[{t_rel:7.1f} s] link {ev.kind}" + (f": {ev.detail}" if ev.detail else ""))
        if log is not None:
            log.log_text(f"link {ev.kind} {ev.detail}".strip(),
                         level="warning" if ev.kind in ("degraded", "lost") else "info")

    side = LinkSide(ex, link_url, clock, LinkSettings(key=key), log=log, on_event=on_event,
                    on_adc_frame=on_adc_frame)
    lm = side.link
    assert lm is not None
    lat_s = options.camera_latency_s
    if lat_s is None:
        tb_ms = station.testbed.camera.latency_ms
        lat_s = DEFAULT_CAMERA_LATENCY_S if tb_ms is None else tb_ms / 1000.0
    cam_latency = lat_s * speedup   # in the ground station's clock
    source = open_source(camera_url, clock)
    for w in getattr(source, "warnings", []):
        say(w)
        if log is not None:
            log.log_text(w, level="warning")
    poses: queue.Queue[Any] = queue.Queue()
    cam = _Camera(source, station.tracker, poses, nice=options.camera_nice,
                  latency_s=cam_latency, log=log,
                  view=None if live is None else live.publisher)
    cam.start()

    def send(k: float, v: float) -> bool:
        ex.record.commands += 1
        return side.command(k, v)

    from groundstation.mission.carstatus import (
        MotionWatch,
        SigningMismatch,
        StatusWatch,
        signing_problem,
    )
    from protocol.messages import StatusFlag

    motion = MotionWatch(timeout_s=1.0 * speedup, hold_s=2.0 * speedup)
    car_status = StatusWatch(collision_hold_s=2.0 * speedup)
    estop_want: list[bool | None] = [None]    # asked of the car, until its Status says so
    estop_sent = [-math.inf]
    quitting: list[float | None] = [None]
    last_speed = [0.0]
    signing_abort: list[str | None] = [None]

    def operator(now: float) -> None:
        """The operator's keys, and resending an unconfirmed Estop every 0.2 s."""
        while keys is not None:
            try:
                req = keys.requests.get_nowait()
            except queue.Empty:
                break
            engage = req in ("stop", "quit")
            estop_want[0] = engage
            estop_sent[0] = now
            lm.estop(engage)
            ex._say(now, "emergency stop sent" + (" (quitting)" if req == "quit" else "")
                    if engage else "emergency stop release sent")
            if log is not None:
                log.log_text(f"operator: {req}", level="warning")
            if req == "quit" and quitting[0] is None:
                quitting[0] = now
        st = side.status
        if estop_want[0] is not None:
            latched = st is not None and bool(st.flags & StatusFlag.ESTOP)
            if latched == estop_want[0]:
                ex._say(now, "the car confirms: emergency stop " +
                        ("latched" if latched else "released"))
                estop_want[0] = None
            elif now - estop_sent[0] >= 0.2 * speedup:
                estop_sent[0] = now
                lm.estop(estop_want[0])

    ex.pose_latency = cam_latency
    t_start = clock.monotonic()
    next_cmd = t_start
    next_stats = t_start
    next_view = t_start
    next_estop = t_start
    view_period = 0.05 * speedup   # the hub takes the newest at 11 Hz
    next_watch = time.monotonic()
    try:
        while not ex.finished:
            if stop_event is not None and stop_event.is_set():
                ex._fail(clock.monotonic(), "stopped by the operator")
                break
            if controls.changed.is_set():       # the page's Stop / Resume
                controls.changed.clear()
                ex.set_paused(clock.monotonic(), controls.paused)
                next_cmd = clock.monotonic()    # the speed-0 command goes out now
                next_estop = clock.monotonic()  # and the car's e-stop latch at once
            if controls.used and clock.monotonic() >= next_estop:
                # the car's own latch (firmware v2's Estop): engaged while stopped, released
                # on Resume; sent again every 0.25 s until the car's Status agrees
                st = side.status
                latched = st is not None and st.mode is Mode.ESTOP
                if latched != controls.paused:
                    lm.estop(controls.paused)
                    next_estop = clock.monotonic() + 0.25 * speedup
                else:
                    next_estop = clock.monotonic() + 0.05 * speedup
            if watch is not None and time.monotonic() >= next_watch:
                next_watch = time.monotonic() + 0.05
                why = watch()
                if why:
                    say(f"mission: {why}")
                    ex._fail(clock.monotonic(), why)
                    break
            now = clock.monotonic()
            side.poll(max(0.0, min(next_cmd - now, 0.02)))
            if lm.refusal is not None:         # another ground station owns the car
                ex._fail(clock.monotonic(), lm.refusal)
                raise SessionRefused(lm.refusal)
            # a signing mismatch: the counters are cheap; the frame count (a snapshot) is
            # only needed once frames were rejected for their signature
            unsigned, bad_sig = lm.signing_rejections()
            problem = signing_problem(
                have_key=key is not None, status=side.status,
                car_id=lm.last_hello.car_id if lm.last_hello is not None else None,
                valid_frames=lm.snapshot().frames if unsigned + bad_sig >= 3 else 1,
                unsigned=unsigned, bad_signature=bad_sig)
            if problem is not None:
                ex._fail(clock.monotonic(), problem)
                signing_abort[0] = problem
                raise SigningMismatch(problem)
            operator(clock.monotonic())
            if quitting[0] is not None and (estop_want[0] is None
                                            or clock.monotonic() - quitting[0] > 1.0 * speedup):
                ex._fail(clock.monotonic(), "stopped by the operator (q): the emergency stop "
                         "stays latched in the car")
                break
            while True:
                try:
                    p = poses.get_nowait()
                except queue.Empty:
                    break
                ex.on_pose(p)                        # p.t: the capture time
                ex.pose_latency = cam.stats.latency_s
            if cam.error is not None:
                raise TestbedError(cam.error)
            now = clock.monotonic()
            if got_adc[0] or now >= next_cmd:
                latest = ex.poses.latest
                hold = car_status.update(now, side.status) or motion.update(
                    now, last_speed[0], None if latest is None else (latest.x, latest.y,
                                                                     latest.t))
                k, v = ex.tick(now, link_ok=side.healthy, car_hold=hold)
                last_speed[0] = v
                sent = send(k, v)
                if got_adc[0] and rx_t:
                    t_done = side.command_sent_at
                    if sent and t_done is not None:     # read -> written, wall s
                        latency.extend((t_done - t) / speedup for t in rx_t)
                    rx_t.clear()
                got_adc[0] = False
                next_cmd = now + options.period_s
                if live is not None and now >= next_view:   # after the command: off its path
                    next_view = now + view_period
                    live.publisher.publish("mission", _snapshot(ex, lm, now))
            if now >= next_stats:
                next_stats = now + options.stats_every_s
                ex.catch_up()     # once a second, vectorized, after a command went out
                if log is not None:
                    log.log_link_stats(lm.snapshot())
                if ex.phase == "wait-pose" and now - t_start > options.first_pose_timeout_s:
                    why = ("no camera frame" if cam.frames == 0 else
                           "the tag was never seen" if ex.poses.latest is None else
                           "no data from the car")
                    ex._fail(now, f"{why} within {options.first_pose_timeout_s:.0f} s")
    finally:
        for _ in range(options.stop_repeats):
            with contextlib.suppress(Exception):   # the stop must be attempted every time
                send(0.0, 0.0)
            side.poll(0.01)
        cam.stop.set()
        cam.join(timeout=2.0)
        source.close()
        snap = lm.snapshot()
        side.close()
        s: dict[str, Any] = {}
        if lm.refusal is not None or signing_abort[0] is not None:
            # another station drives the car, or the keys do not match: no estimate to wait
            # for (the planning worker may be busy with its first job), leave at once
            s = {"phase": "failed", "error": lm.refusal or signing_abort[0]}
        else:
            with contextlib.suppress(Exception):
                s = ex.summary()
        # an aborted mission (the emulator gone, the operator's stop) does not wait for the
        # planning job in progress
        station.close(wait_s=0.1 if ex.error else 5.0)
        sys.setswitchinterval(old_switch)
        if live is not None:
            with contextlib.suppress(Exception):
                live.publisher.publish("mission", _snapshot(ex, None, clock.monotonic(), snap))
            live.close()
        if log is not None:
            log.log_link_stats(snap)
            with contextlib.suppress(Exception):
                ex.log_event("/mission/summary", s)
            log.close()
    lat = sorted(latency)

    def q(p: float) -> float | None:
        return 1000.0 * lat[min(len(lat) - 1, int(p * len(lat)))] if lat else None

    s.update({
        "link": {"frames": snap.frames, "lost": snap.lost, "loss": snap.loss,
                 "restarts": snap.restarts, "reconnects": snap.reconnects,
                 "rtt_ms_median": snap.rtt_ms_median, "by_type": snap.counts_by_type},
        "camera_frames": cam.frames, "tracker_lost_frames": cam.lost,
        "camera": {**cam.stats.summary(), "latency_ms_assumed": 1000.0 * cam_latency / speedup,
                   "warnings": list(getattr(source, "warnings", []))},
        "track_ms_median": (1000.0 * sorted(cam.track_s)[len(cam.track_s) // 2]
                            if cam.track_s else None),
        "adc_to_command_ms": {"p50": q(0.5), "p99": q(0.99), "n": len(lat)},
        "link_events": events,
        "wall_s": clock.monotonic() - t_start,
        "holds_detail": [(round(t - (ex.t0 or 0.0), 2), h) for t, h in ex.record.holds],
    })
    if live is not None:
        s["view"] = {"url": live.url, "hub_steps": live.hub.steps,
                     "hub_step_ms_max": 1000.0 * live.hub.step_s_max,
                     "hub_errors": live.hub.errors}
    if not math.isfinite(s.get("travel_s", 0.0)):
        s["travel_s"] = None
    if return_state:
        return s, ex.record, station
    return s


def _snapshot(ex: Any, lm: Any, now: float, link: Any = None) -> Any:
    """What the live view gets of the mission (references to its append-only records)."""
    from groundstation.view import MissionSnapshot

    rec = ex.record
    return MissionSnapshot(
        t=now, t0=ex.t0, phase=ex.phase, hold=ex.hold, paused=ex.paused, error=ex.error,
        path=rec.path, samples=rec.samples, planned=rec.planned, targets=rec.targets,
        stops=rec.stops, estimate=ex.last_estimate,
        link=link if lm is None else lm.snapshot())


def _start_view(view: Any, clock: Any, station: Any, settings: MissionSettings,
                testbed: str | Path, log: Any, say: Callable[[str], None]) -> Any:
    import tomllib

    from groundstation.view import LiveView, ViewConfig

    car: dict[str, Any] = {}
    with contextlib.suppress(OSError, tomllib.TOMLDecodeError):
        car = tomllib.loads(Path(testbed).read_text()).get("car", {})
    cfg = ViewConfig(arena=station.arena, car_length=float(car.get("length", 7.0)),
                     car_width=2.0 * float(car.get("half_width", 1.9)),
                     algorithm=settings.algorithm, h=settings.discovery_h,
                     source=None if view is None else view.source)
    return LiveView(view, clock, cfg, log=log, tracker=station.tracker, say=say)
