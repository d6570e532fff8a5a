"""A team mission against live cars (issue 19): several radio links, one camera that sees
every car (or one camera per car), one posterior, on the real clock (``groundstation demo
--cars N``).

Every car has its own :class:`~groundstation.mission.ground.LinkSide` (its own link manager,
session and the car's own 0.5 s watchdog) and its own executive. With ``tags`` (one roof-tag
id per car) the team has one overhead camera and one camera thread: its
:class:`~groundstation.vision.tracker.MultiTagTracker` follows every tag in view and feeds
each car's executive its own poses (:class:`_TeamCamera`); without, each car has its own
camera thread and tracker. The team shares one planning worker thread (:class:`~groundstation.mission.team.
TeamWorker`: one posterior, targets chosen jointly, one HJ planner). The control loop polls
every link, sends each car a command after each of its ADC packets and at least every
``period_s``, and holds a car whose way is taken by another (:func:`~groundstation.control.
separation.separation_holds`). A car whose link or tag is lost is held by its own executive
(link not healthy, no pose) while the others carry on; when the shared posterior is settled
every car's mission ends.
"""

from __future__ import annotations

import contextlib
import queue
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundstation.clock import RealClock, VirtualClock
from groundstation.mission.ground import LinkSide
from groundstation.mission.realtime import DEFAULT_CAMERA_LATENCY_S, RealtimeOptions, _Camera
from groundstation.mission.station import MissionSettings, build_station
from groundstation.mission.team import (
    TeamSpec,
    TeamWorker,
    build_team_brain,
    finish_team,
    first_done,
    team_separation,
)
from groundstation.planning.discovery.team import TeamSettings

__all__ = ["run_team_mission"]


class _TeamCamera(_Camera):
    """The one camera that sees every car: :class:`~groundstation.mission.realtime._Camera`'s
    loop (read, date, track; a tracker ValueError ends it with ``error`` set) with one
    :class:`~groundstation.vision.tracker.MultiTagTracker`, which puts car ``i``'s pose (tag
    ``tags[i]``) on ``outs[i]`` and logs it in ``logs[i]``. A car whose tag is not found gets
    nothing (its executive holds it when its pose grows stale); the others go on."""

    def __init__(self, source: Any, tracker: Any, tags: Sequence[int],
                 outs: Sequence[queue.Queue[Any]], nice: int = 0, latency_s: float = 0.0,
                 view: Any = None) -> None:
        super().__init__(source, tracker, outs[0], nice=nice, latency_s=latency_s, view=view)
        self.name = "team-camera"
        self.tags = list(tags)
        self.outs = list(outs)
        self.seen = [0] * len(self.tags)
        self.logs: list[Any] = [None] * len(self.tags)   # car i's log (its /tracker/frame)

    def _deliver(self, image: Any, res: Any) -> None:
        if self.view is not None:     # the frame and what the tracker made of car 1's tag
            self.view.publish("camera", (image, res[self.tags[0]]))
        for i, tag in enumerate(self.tags):
            if self.logs[i] is not None:
                self.logs[i].log_track(res[tag])   # /car<id>/tracker/frame, /pose
            pose = res[tag].pose
            if pose is not None:
                self.seen[i] += 1
                self.outs[i].put(pose)


@dataclass
class _Live:
    index: int
    station: Any
    side: Any
    source: Any
    cam: Any
    poses: queue.Queue[Any]
    got_adc: list[bool] = field(default_factory=lambda: [False])
    rx_t: list[float] = field(default_factory=list)
    latency: list[float] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    next_cmd: float = 0.0
    direction: int = 0


def run_team_mission(*, links: Sequence[str], cameras: Sequence[str], arena: str | Path,
                     floor: str | Path, calibration: str | Path, testbed: str | Path,
                     settings: MissionSettings, starts: Sequence[tuple[float, float, float]],
                     say: Callable[[str], None] = print,
                     options: RealtimeOptions | None = None,
                     speedup: float = 1.0, team: TeamSettings | None = None,
                     safety_cm: float = 20.0, hard_cm: float = 10.0,
                     stop_event: threading.Event | None = None,
                     tags: Sequence[int] | None = None,
                     log_path: str | Path | None = None, view: Any = None,
                     metadata: dict[str, str] | None = None) -> dict[str, Any]:
    """Run the team's mission in real time; ``links[i]``, ``starts[i]`` (x cm, y cm, theta
    rad) are car ``i``'s. ``tags`` given: ``cameras`` is the one camera that sees every car
    and car ``i`` wears roof tag ``tags[i]``; else ``cameras[i]`` is car ``i``'s own camera
    (showing its tag alone, testbed.toml's roof tag). Returns the summary: ``phase`` ("done"
    when the shared posterior was settled), ``estimate``, ``travel_s`` (the team's mission
    time), ``per_car`` (each car's phase, stops, link events, camera frames with its tag and
    ADC-to-command latency), ``adc_to_command_ms`` over all cars, ``camera`` (the shared
    camera's frames, drops and latency, with ``tags``).

    ``log_path``: one MCAP log of the team (each car's channels under ``/car<id>``, car ids
    1..N, the view's channels and ``/team/summary``); ``view`` (a
    :class:`groundstation.view.ViewOptions`): the live view of every car."""
    from groundstation.control.separation import Reservations
    from groundstation.io.link import LinkSettings
    from groundstation.mission.brain import BrainSpec
    from groundstation.mission.contracts import EstimateJob, EstimateResult
    from groundstation.vision.sources import open_source
    from groundstation.vision.testbed import load_testbed
    from groundstation.vision.tracker import MultiTagTracker

    options = options or RealtimeOptions()
    n = len(links)
    if tags is not None:
        if not (len(cameras) == 1 and len(tags) == len(starts) == n >= 1):
            raise ValueError("one camera, and one link, tag and start per car")
    elif not (len(cameras) == len(starts) == n >= 1):
        raise ValueError("one link, camera and start per car")
    team = team or TeamSettings(cars=n)
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    clock: Any = RealClock() if speedup == 1.0 else VirtualClock(rate=speedup)
    tb = load_testbed(testbed)
    spec = BrainSpec(str(arena), str(floor), str(calibration), starts[0],
                     settings.for_car(tb.car))
    tw = (TeamWorker(None, n, spec=TeamSpec(spec, team)) if options.process_worker
          else TeamWorker(build_team_brain(spec, team), n))
    lat_ms = tb.camera.latency_ms
    cam_latency = (DEFAULT_CAMERA_LATENCY_S if lat_ms is None else lat_ms / 1000.0) * speedup
    from groundstation.view.team import start_team_view
    tv = start_team_view(log_path, view, clock, metadata, arena, tb, settings, say)
    say = say if tv is None else tv.echo(say)    # the progress lines in the page and the log
    cars: list[_Live] = []
    team_done: tuple[float, int, str] | None = None
    t_start = clock.monotonic()
    give_way = Reservations(n, safety_cm, after_s=1.0 * speedup, stall_s=10.0 * speedup)
    team_cam: _TeamCamera | None = None
    try:
        queues: list[queue.Queue[Any]] = [queue.Queue() for _ in range(n)]
        if tags is not None:
            shared = open_source(cameras[0], clock)
            team_cam = _TeamCamera(shared, MultiTagTracker(tb, tags), tags, queues,
                                   nice=options.camera_nice, latency_s=cam_latency,
                                   view=tv.publisher if tv is not None else None)
        for i in range(n):
            def car_say(s: str, i: int = i) -> None:
                say(f"car {i} {s}")
            car_log = None if tv is None else tv.car_log(i + 1)
            station = build_station(arena_path=arena, floor_path=floor, cal_path=calibration,
                                    testbed_path=testbed, start=starts[i], settings=settings,
                                    say=car_say, worker=tw.runner(i), log=car_log)
            got: list[bool] = [False]
            rx_t: list[float] = []
            events: list[str] = []

            def on_adc(rx: Any, got: list[bool] = got, rx_t: list[float] = rx_t) -> None:
                got[0] = True
                rx_t.append(rx.t)

            def on_event(ev: Any, events: list[str] = events, i: int = i) -> None:
                events.append(ev.kind)
                if ev.kind in ("up", "lost", "peer_restarted", "transport_lost", "peer_back"):
                    say(f"car {i} link {ev.kind}" + (f": {ev.detail}" if ev.detail else ""))

            side = LinkSide(station.executive, links[i], clock, LinkSettings(),
                            on_event=on_event, on_adc_frame=on_adc, log=car_log)
            poses = queues[i]
            cam: Any = team_cam
            if team_cam is None:
                source = open_source(cameras[i], clock)
                cam = _Camera(source, station.tracker, poses, nice=options.camera_nice,
                              latency_s=cam_latency, log=car_log,
                              view=tv.publisher if tv is not None and i == 0 else None)
                cam.start()
            else:
                team_cam.logs[i] = car_log
            live = _Live(i, station, side, cam.source, cam, poses, got, rx_t, [], events,
                         next_cmd=t_start)
            cars.append(live)
            station.executive.pose_latency = cam_latency
        if team_cam is not None:
            team_cam.start()
        t_start = clock.monotonic()
        next_view = t_start
        while not all(c.station.executive.finished for c in cars):
            if stop_event is not None and stop_event.is_set():
                for c in cars:
                    if not c.station.executive.finished:
                        c.station.executive._fail(clock.monotonic(), "stopped by the operator")
                break
            now = clock.monotonic()
            if team_done is None:
                team_done = first_done([c.station.executive for c in cars], now)
            if team_done is not None:
                finish_team([c.station.executive for c in cars], now, team_done)
            holds = team_separation(cars, now, give_way, safety_cm, hard_cm)
            for c in cars:
                # each car's command right after its own link was read: a reading's effect
                # does not wait for the other cars' links
                c.side.poll(0.002)
                ex = c.station.executive
                while True:
                    try:
                        p = c.poses.get_nowait()
                    except queue.Empty:
                        break
                    ex.on_pose(p)
                    ex.pose_latency = c.cam.stats.latency_s
                if ex.finished:
                    continue
                now = clock.monotonic()
                if c.got_adc[0] or now >= c.next_cmd:
                    k, v = ex.tick(now, link_ok=c.side.healthy, car_hold=holds[c.index])
                    if v != 0.0:      # held at 0: the way it was going
                        c.direction = 1 if v > 0 else -1
                    ex.record.commands += 1
                    sent = c.side.command(k, v)
                    if c.got_adc[0] and c.rx_t:
                        t_done = c.side.command_sent_at
                        if sent and t_done is not None:
                            c.latency.extend((t_done - t) / speedup for t in c.rx_t)
                        c.rx_t.clear()
                    c.got_adc[0] = False
                    c.next_cmd = now + options.period_s
                    if now - t_start > settings.max_time:
                        ex._fail(now, "team mission time limit")
            if tv is not None and clock.monotonic() >= next_view:   # after the commands
                next_view = clock.monotonic() + 0.05 * speedup
                tv.show(clock.monotonic(), cars, team_done is not None)
            if team_done is None:
                # a car whose decision settled the posterior this round (with one car the
                # loop ends right after it, before its top could see it)
                team_done = first_done([c.station.executive for c in cars], clock.monotonic())
    finally:
        for _ in range(options.stop_repeats):
            for c in cars:
                with contextlib.suppress(Exception):
                    c.side.command(0.0, 0.0)
                    c.side.poll(0.005)
        cams = {id(c.cam): c.cam for c in cars}
        if team_cam is not None:
            cams[id(team_cam)] = team_cam
        for cm in cams.values():
            cm.stop.set()
        for cm in cams.values():
            if cm.ident is not None:       # started
                cm.join(timeout=2.0)
            cm.source.close()
        sys.setswitchinterval(old_switch)
    per_car = []
    lat_all: list[float] = []
    for c in cars:
        s: dict[str, Any] = {}
        with contextlib.suppress(Exception):
            s = c.station.executive.summary()
        snap = c.side.link.snapshot() if c.side.link is not None else None
        c.side.close()
        lat = sorted(c.latency)
        lat_all += lat
        per_car.append({
            "car": c.index, "phase": s.get("phase"), "stops": s.get("stops"),
            "error": s.get("error"), "holds": s.get("holds"),
            "link_events": c.events,
            "camera_frames": c.cam.frames if team_cam is None else team_cam.seen[c.index],
            "link_frames": None if snap is None else snap.frames,
            "adc_to_command_ms": _quantiles(lat)})
    est_r = tw.call(0, EstimateJob())
    assert isinstance(est_r, EstimateResult)
    est = est_r.estimate
    ts = tw.team_stats()
    tw.close()
    if tv is not None:
        tv.show(clock.monotonic(), cars, team_done is not None, final=True)
    t0s = [c.station.executive.t0 for c in cars if c.station.executive.t0 is not None]
    t_first = min(t0s) if t0s else t_start
    summary: dict[str, Any] = {
        "cars": n,
        "phase": "done" if team_done is not None else "failed",
        "finish_reason": "" if team_done is None else team_done[2],
        "finished_by": None if team_done is None else team_done[1],
        "estimate": [float(est.position[0]), float(est.position[1])],
        "stops": ts.stops,
        "stops_per_car": list(ts.stops_per_car),
        "travel_s": None if team_done is None else float(team_done[0] - t_first),
        "per_car": per_car,
        "adc_to_command_ms": _quantiles(sorted(lat_all)),
        "camera": None if team_cam is None else {
            **team_cam.stats.summary(), "error": team_cam.error,
            "track_ms_median": (1000.0 * sorted(team_cam.track_s)[len(team_cam.track_s) // 2]
                                if team_cam.track_s else None)},
        "wall_s": clock.monotonic() - t_start,
        # each back-off or change of target that made room for another car (as sim's)
        "yields": [{"t": t, "car": car, "kind": kind, "for": other}
                   for t, car, kind, other in give_way.log],
    }
    if tv is not None:
        tv.finish(summary)
    return summary


def _quantiles(lat: list[float]) -> dict[str, Any]:
    def q(p: float) -> float | None:
        return 1000.0 * lat[min(len(lat) - 1, int(p * len(lat)))] if lat else None
    return {"p50": q(0.5), "p99": q(0.99), "n": len(lat)}

