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
from groundstation.geometry import Pose
from groundstation.mission.ground import LinkSide
from groundstation.mission.station import MissionSettings, build_station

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
    camera_latency_s: float = 0.045
    """Time from a frame's exposure to its arrival at the ground station, wall s (encoding,
    transmission, decoding); poses are dated back by it (the emulator's MJPEG stream's, see
    docs/mission.md)."""


class _Camera(threading.Thread):
    def __init__(self, source: Any, tracker: Any, out: queue.Queue[Any], nice: int = 0) -> None:
        super().__init__(name="camera", daemon=True)
        self.nice = nice
        self.source = source
        self.tracker = tracker
        self.out = out
        self.stop = threading.Event()
        self.frames = 0
        self.lost = 0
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
            t0 = time.perf_counter()
            res = self.tracker.process(f.image, f.t)
            self.track_s.append(time.perf_counter() - t0)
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
                watch: Callable[[], str | None] | None = None) -> Any:
    """Run the mission in real time; returns the summary dict.

    ``stop_event`` ends the mission at once (the operator: SIGTERM, SIGINT); ``watch`` is asked
    every 50 ms of wall time and ends the mission when it returns a reason (``demo``: "the
    emulator exited with status -9"); either way the car is sent its stop, the log is closed and
    the summary says why (``error``).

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
    station = build_station(arena_path=arena, floor_path=floor, cal_path=calibration,
                            testbed_path=testbed, start=start, settings=settings, say=say,
                            log=log, process_worker=options.process_worker)
    ex = station.executive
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
    source = open_source(camera_url, clock)
    poses: queue.Queue[Any] = queue.Queue()
    cam = _Camera(source, station.tracker, poses, nice=options.camera_nice)
    cam.start()

    def send(k: float, v: float) -> bool:
        ex.record.commands += 1
        return side.command(k, v)

    cam_latency = options.camera_latency_s * speedup   # in the ground station's clock
    ex.pose_latency = cam_latency
    t_start = clock.monotonic()
    next_cmd = t_start
    next_stats = t_start
    next_watch = time.monotonic()
    try:
        while not ex.finished:
            if stop_event is not None and stop_event.is_set():
                ex._fail(clock.monotonic(), "stopped by the operator")
                break
            if watch is not None and time.monotonic() >= next_watch:
                next_watch = time.monotonic() + 0.05
                why = watch()
                if why:
                    say(f"mission: {why}")
                    ex._fail(clock.monotonic(), why)
                    break
            now = clock.monotonic()
            side.poll(max(0.0, min(next_cmd - now, 0.02)))
            while True:
                try:
                    p = poses.get_nowait()
                except queue.Empty:
                    break
                ex.on_pose(Pose(x=p.x, y=p.y, theta=p.theta, t=p.t - cam_latency))
                if log is not None:
                    log.log_pose(p)
            now = clock.monotonic()
            if got_adc[0] or now >= next_cmd:
                k, v = ex.tick(now, link_ok=side.healthy)
                sent = send(k, v)
                if got_adc[0] and rx_t:
                    t_done = side.command_sent_at
                    if sent and t_done is not None:     # read -> written, wall s
                        latency.extend((t_done - t) / speedup for t in rx_t)
                    rx_t.clear()
                got_adc[0] = False
                next_cmd = now + options.period_s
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
        with contextlib.suppress(Exception):
            s = ex.summary()
        # an aborted mission (the emulator gone, the operator's stop) does not wait for the
        # planning job in progress
        station.close(wait_s=0.1 if ex.error else 5.0)
        sys.setswitchinterval(old_switch)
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
        "track_ms_median": (1000.0 * sorted(cam.track_s)[len(cam.track_s) // 2]
                            if cam.track_s else None),
        "adc_to_command_ms": {"p50": q(0.5), "p99": q(0.99), "n": len(lat)},
        "link_events": events,
        "wall_s": clock.monotonic() - t_start,
        "holds_detail": [(round(t - (ex.t0 or 0.0), 2), h) for t, h in ex.record.holds],
    })
    if not math.isfinite(s.get("travel_s", 0.0)):
        s["travel_s"] = None
    if return_state:
        return s, ex.record, station
    return s
