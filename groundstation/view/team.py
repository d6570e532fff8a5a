"""A team mission in the live view (issue 19): what a team's driver hands the view.

:func:`team_snapshot` makes the hub's ``team`` message (a
:class:`~groundstation.view.publisher.TeamSnapshot`) from the cars' executives (duck-typed:
the same attributes the one-car ``MissionSnapshot`` is made of), their links and the team's
phase; :class:`TeamLogView` is the lockstep team's view without a page: a
:class:`~groundstation.view.hub.ViewHub` stepped by the driver itself (no thread) whose only
sink is the team's MCAP log (:class:`~groundstation.view.hub.LogSink`), so that a team log has
the same ``/scene``, ``/posterior``, ``/mission/state`` and ``/signal`` channels as a live
team mission's log and ``groundstation replay LOG --view`` draws every car.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from groundstation.view.hub import LogSink, ViewHub
from groundstation.view.publisher import MissionSnapshot, TeamSnapshot, ViewConfig, ViewPublisher

__all__ = ["TEAM_SUMMARY_SCHEMA", "TeamControls", "TeamLiveView", "TeamLogView", "shared_estimate",
           "start_team_view", "team_snapshot"]


def shared_estimate(executives: Sequence[Any]) -> Any:
    """The team's newest estimate: of the cars' last estimates (each came from the one shared
    strategy) the one made with the most stops and samples (None before the first)."""
    best: Any = None
    for ex in executives:
        e = getattr(ex, "last_estimate", None)
        if e is None:
            continue
        key = (int(getattr(e, "stops", 0)), int(getattr(e, "samples_used", 0)))
        if best is None or key >= best[0]:
            best = (key, e)
    return None if best is None else best[1]


def team_snapshot(now: float, executives: Sequence[Any], links: Sequence[Any], phase: str,
                  ids: Sequence[int] | None = None) -> TeamSnapshot:
    """The ``team`` message: car ``ids[k]`` (default ``k + 1``) is ``executives[k]`` with
    link snapshot ``links[k]`` (a ``LinkSnapshot`` or None); ``phase`` the team's; ``now`` s
    on the mission's clock. References only: cheap enough for the control loop."""
    cars = []
    for ex, link in zip(executives, links, strict=True):
        rec = ex.record
        cars.append(MissionSnapshot(
            t=now, t0=ex.t0, phase=ex.phase, hold=ex.hold, paused=ex.paused, error=ex.error,
            path=rec.path, samples=rec.samples, planned=rec.planned, targets=rec.targets,
            stops=rec.stops, estimate=None, link=link))
    ids_t = tuple(int(i) for i in ids) if ids is not None else tuple(
        range(1, len(cars) + 1))
    return TeamSnapshot(t=now, phase=phase, cars=tuple(cars), ids=ids_t,
                        estimate=shared_estimate(executives),
                        paused=any(ex.paused for ex in executives))


class TeamLogView:
    """The view's channels of a lockstep team mission, written to its log ``log`` (a
    ``LogWriter``): call :meth:`update` from the driver's loop (every ``every_s`` of the
    mission's clock at most; it returns at once otherwise) and :meth:`close` before the log
    is closed."""

    def __init__(self, log: Any, clock: Any, config: ViewConfig, every_s: float = 0.25) -> None:
        self.publisher = ViewPublisher()
        self.hub = ViewHub(self.publisher, clock, [LogSink(log)], scene_period_s=0.0)
        self.clock = clock
        self.every_s = every_s
        self._next = -1e300
        self.publisher.publish("config", config)

    def update(self, now: float, executives: Sequence[Any], links: Sequence[Any],
               phase: str, force: bool = False) -> None:
        if now < self._next and not force:
            return
        self._next = now + self.every_s
        self.publisher.publish("team", team_snapshot(now, executives, links, phase))
        self.hub.step()

    def log_line(self, text: str, level: str = "info") -> None:
        """A progress line on the log's ``/log`` (``name = "mission"``) at the next update."""
        self.publisher.publish("log", (level, text))

    def close(self) -> None:
        self.hub.step()


class TeamControls:
    """The page's Stop / Resume for a team (a :class:`~groundstation.view.publisher.
    MissionControls`): the buttons (the page server's thread) only set what is wanted; the
    team's control loop applies it to every car still on its mission at its next
    :meth:`TeamLiveView.show` (``Executive.set_paused``: speed-0 commands, no samples used,
    the paused time not counted, an ``operator`` hold), so no executive is touched from
    another thread."""

    def __init__(self) -> None:
        self.want: bool | None = None
        self._paused = False

    @property
    def paused(self) -> bool:
        return self._paused if self.want is None else self.want

    def stop(self) -> None:
        self.want = True

    def resume(self) -> None:
        self.want = False

    def apply(self, now: float, executives: Sequence[Any]) -> None:
        want = self.want
        if want is None or want == self._paused:
            return
        for ex in executives:
            if not ex.finished:
                ex.set_paused(now, want)
        self._paused = want


class TeamLiveView:
    """The live view and the log of a real-time team mission (``demo --cars N``): the team's
    MCAP log (each car's channels under ``/car<id>``: :meth:`car_log`), a
    :class:`~groundstation.view.live.LiveView` (page, Foxglove server, the view's channels in
    the log) fed by :meth:`show`; :meth:`finish` writes ``/team/summary`` and closes it all.
    Made by :func:`start_team_view`."""

    def __init__(self, log: Any, live: Any) -> None:
        self.log = log
        self.live = live
        self.publisher = live.publisher
        self.controls = TeamControls()
        self.publisher.set_controls(self.controls)
        self._closed = False

    def echo(self, say: Any) -> Any:
        """``say`` that also shows each line in the page's messages and logs it on ``/log``
        (``name = "mission"``), as the one-car mission does."""
        def both(line: str) -> None:
            say(line)
            self.publisher.publish("log", ("info", line))
        return both

    def car_log(self, car_id: int) -> Any:
        """Car ``car_id``'s log (a :class:`~groundstation.io.log.CarLog`), or None."""
        from groundstation.io.log import CarLog

        return None if self.log is None else CarLog(self.log, car_id)

    def show(self, now: float, cars: Sequence[Any], done: bool, final: bool = False) -> None:
        """Apply the page's Stop / Resume and publish the team (``cars``: each with
        ``station.executive`` and ``side.link``); from the team's control loop."""
        exs = [c.station.executive for c in cars]
        if not final:
            self.controls.apply(now, exs)
        links = [None if c.side.link is None else c.side.link.snapshot() for c in cars]
        phase = "done" if done else ("failed" if final else "running")
        self.publisher.publish("team", team_snapshot(now, exs, links, phase))

    def finish(self, summary: dict[str, Any]) -> None:
        if self._closed:
            return
        self._closed = True
        self.live.close()
        if self.log is not None:
            import contextlib

            with contextlib.suppress(Exception):
                self.log.register("/team/summary", TEAM_SUMMARY_SCHEMA)
                self.log.write("/team/summary", summary)
            self.log.close()


#: ``/team/summary``: a team mission's result (``groundstation sim --cars``, ``demo --cars``)
TEAM_SUMMARY_SCHEMA: dict[str, Any] = {"title": "groundstation.TeamSummary", "type": "object",
                                       "additionalProperties": True}


def start_team_view(log_path: Any, options: Any, clock: Any, metadata: dict[str, str] | None,
                    arena: Any, testbed: Any, settings: Any, say: Any) -> TeamLiveView | None:
    """The team's log (at ``log_path``, with ``metadata``) and live view (``options``: a
    :class:`~groundstation.view.live.ViewOptions` or None), or None when neither is asked
    for. ``testbed``: the loaded testbed (the car's size); ``settings``: the mission's."""
    if log_path is None and options is None:
        return None
    import dataclasses

    from groundstation.io.log import LogWriter
    from groundstation.planning.arena import load_arena
    from groundstation.view.live import LiveView

    log = None if log_path is None else LogWriter(
        log_path, clock, background_flush=True, metadata=metadata, background_write=True,
        writer_nice=10)
    cfg = ViewConfig(arena=dataclasses.replace(load_arena(arena), source=None),
                     car_length=float(testbed.car.length),
                     car_width=2.0 * float(testbed.car.half_width), algorithm="bayes",
                     h=float(settings.discovery_h),
                     source=None if options is None else options.source)
    return TeamLiveView(log, LiveView(options, clock, cfg, log=log, say=say))
