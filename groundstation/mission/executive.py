"""The mission executive: the phase machine that composes tracker poses, calibrated samples,
the discovery strategy, the HJ planner and the controller.

It is driven from outside, by a driver that owns the I/O and the clock (lockstep on a virtual
clock in ``groundstation sim``, real time in ``run`` and ``demo``):

- :meth:`Executive.on_pose` for every accepted tracker pose,
- :meth:`Executive.on_adc` for every ADC sample (already on the ground clock),
- :meth:`Executive.tick` once per control period: returns the ``(curvature, speed)`` to send.

Slow work (value functions, path extraction, discovery decisions) runs on a
:class:`~groundstation.mission.worker.Worker` thread; the tick never waits for it, so commands
keep flowing (a stop while no path is known yet).

Phases (:class:`~groundstation.mission.contracts.Phase`, transitions in its ``TRANSITIONS``
table): ``wait-pose`` -> ``decide`` -> ``plan`` -> ``drive`` | ``maneuver`` -> ``dwell`` ->
``decide`` ... -> ``done`` (or ``failed``). Jobs and their results are the typed dataclasses of
:mod:`~groundstation.mission.contracts`.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from groundstation.control.controller import (
    Controller,
    ControlOutput,
    Dwell,
    DwellResult,
    Maneuver,
    Mode,
)
from groundstation.geometry import Pose, polyline_length
from groundstation.mission.contracts import (
    TRANSITIONS,
    DecisionResult,
    EstimateJob,
    EstimateResult,
    ExtractJob,
    ExtractResult,
    FirstJob,
    JobResult,
    JobRunner,
    MissionRecord,
    Phase,
    PhaseError,
    PlacedSample,
    PlanJob,
    PlanResult,
    RejectJob,
    SamplesJob,
    SamplesResult,
    StopJob,
    StopRecord,
)
from groundstation.mission.timeline import PoseHistory
from groundstation.planning.discovery.api import REPEAT_RADIUS_CM, REPEAT_TAG, Decision, Estimate
from groundstation.planning.discovery.common import earlier_nearby
from groundstation.planning.discovery.nostall import landed_repeat
from groundstation.planning.planner import PathPlan

__all__ = ["Executive", "SampleModel"]


class SampleModel(Protocol):
    """Readings (ADC counts) to ``(u, sigma_u, saturated)`` arrays of the same shape; a
    reading's values depend on that reading alone (the executive tabulates the 10-bit range)."""

    def u_from_adc(self, adc: Any) -> tuple[Any, Any, Any]: ...


#: ADC counts the executive tabulates (10-bit readings, 0..1023)
ADC_COUNTS = 1024



def sensor_point(x: float, y: float, theta: float,
                 offset: tuple[float, float]) -> tuple[float, float]:
    """Where the floor sensor is when the reference point (the roof tag's centre) is at
    (``x``, ``y``) cm with heading ``theta`` rad: ``offset`` = (forward, left) cm from
    ``testbed.toml`` ``[car] sensor_offset``, rotated by the heading. Every sample is placed
    here (``run``, ``sim``, ``demo`` and ``replay``)."""
    fx, fy = offset
    c, s = math.cos(theta), math.sin(theta)
    return x + fx * c - fy * s, y + fx * s + fy * c

class Executive:
    """See the module docstring. ``worker`` runs the jobs (its brain holds the strategy and
    the planner).

    ``clearance(x, y)`` gives the true-geometry clearance (for ``min_clearance``);
    ``say`` prints progress lines; ``log`` (optional) is a :class:`groundstation.io.log.LogWriter`.
    """

    def __init__(self, *, controller: Controller, model: SampleModel, worker: JobRunner,
                 say: Callable[[str], None] = print, log: Any = None,
                 max_time: float = 900.0, sensor_offset: tuple[float, float] = (0.0, 0.0),
                 clearance: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
                 ) -> None:
        self.ctrl = controller
        self.model = model
        self.worker = worker
        self.say = say
        self.log = log
        self.max_time = max_time
        self.sensor_offset = sensor_offset
        self.clearance = clearance
        self.poses = PoseHistory()
        self.record = MissionRecord()
        self.phase = Phase.WAIT_POSE
        self.t0: float | None = None
        self.t_end: float | None = None
        self.error: str | None = None
        self.decision: Decision | None = None
        self._target: tuple[float, float] | None = None
        self._prepared: tuple[float, float] | None = None
        self._extracting = False
        self._primitives: list[Maneuver] = []
        #: the rest of a Reeds-Shepp plan after the segment being driven: (direction, poses)
        self._segments: list[tuple[int, np.ndarray]] = []
        #: plans the car followed that were the planner's Reeds-Shepp fallback (summary's
        #: ``reverse_plans``; 0: the mission drove as with ``reverse_fallback`` off)
        self._reverse_plans = 0
        #: stops that landed within 2 cm of two earlier ones although their decision's point
        #: did not (``nostall.landed_repeat``; summary's ``repeat_stops_landed``)
        self._landed_repeats = 0
        self._retarget_why = ""      # a team's change of target after the maneuver under way
        self._retarget_for: int | None = None     # ... and the car it makes room for
        self._dwell: Dwell | None = None
        self._last_hold = ""
        self._last_out: ControlOutput | None = None
        self._samples_seen = 0
        self._stop_index = 0
        self._finish_reason = ""
        self.last_estimate: Estimate | None = None
        self._backed_off = 0
        #: unreachable targets handed back to the strategy in a row (the no-stall rule)
        self._rejects = 0
        #: after this many in a row the mission ends, saying so
        self.max_rejects = 12
        #: a path ending farther than this from its target does not reach it (cm): the planner
        #: may move a target next to an obstacle by a few cm, never by more
        self.reach_tolerance = 6.0
        #: the reason of the decision being carried out (each stop records it)
        self._leg_reason = ""
        self._replan_after_maneuver = False
        self.backoff_cm = 8.0
        self._pending_samples: list[PlacedSample] = []
        #: samples newer than the newest pose, waiting for one after them (ts, u, s, sat, adc)
        self._unplaced: collections.deque[tuple[float, float, float, bool, int]] = \
            collections.deque()
        #: a sample at most this much newer than every pose (s) waits for the next one; one
        #: newer still has no pose (the tag unseen) and is dropped
        self.poses_wait_s = 0.3
        #: capture-to-arrival delay of the poses (s, this clock); set by the driver
        self.pose_latency = 0.0
        self._clearance_done = 0      # poses of record.path whose clearance is counted
        self._adc_table: tuple[list[float], list[float], list[bool]] | None = None
        #: the operator's stop (the live view's Stop button): speed 0, no samples used, the
        #: phase machine waits; the time it lasts does not count against ``max_time``
        self.paused = False
        self._paused_since: float | None = None
        self._paused_total = 0.0

    # ------------------------------------------------------------------------ inputs
    def on_pose(self, pose: Pose) -> None:
        self.poses.add(pose)
        self.record.path.append((pose.t, pose.x, pose.y, pose.theta))
        while self._unplaced and self._unplaced[0][0] <= pose.t:
            self._place(*self._unplaced.popleft())

    def catch_up(self) -> None:
        """Bookkeeping that need not delay a command (call it after the command is sent):
        the true-geometry clearance (cm) of the poses received since the last call, into
        ``record.min_clearance``. :meth:`summary` calls it too."""
        path = self.record.path
        todo = path[self._clearance_done:]
        self._clearance_done = len(path)
        if self.clearance is None or not todo:
            return
        c = self.clearance(np.array([p[1] for p in todo]), np.array([p[2] for p in todo]))
        self.record.min_clearance = min(self.record.min_clearance, float(np.min(c)))

    def set_paused(self, now: float, paused: bool) -> None:
        """The operator's stop (True) or resume (False) at ``now``: while paused, :meth:`tick`
        returns (0, 0) and handles only the worker's results, and samples are not used (the
        car stands where the operator stopped it, not where the mission meant to measure)."""
        if paused == self.paused:
            return
        self.paused = paused
        if paused:
            self._paused_since = now
            self.record.holds.append((now, "operator"))
            self._say(now, "stopped by the operator: holding the car")
        else:
            if self._paused_since is not None:
                self._paused_total += now - self._paused_since
            self._paused_since = None
            self._say(now, "resumed by the operator")
        if self.log is not None:
            self.log.log_text("operator stop" if paused else "operator resume",
                              level="warning" if paused else "info")

    @property
    def hold(self) -> str:
        """The controller's current hold reason ("" when driving), or "operator"."""
        return "operator" if self.paused else self._last_hold

    def on_adc(self, t: float, adcs: list[int] | tuple[int, ...], dt: float) -> None:
        """ADC samples ``adcs`` taken at ``t, t + dt, ...`` (ground clock, s)."""
        if not adcs or self.paused:
            return
        us, sigmas, sats = self._calibrated(adcs)
        for i, adc in enumerate(adcs):
            ts = t + i * dt
            latest = self.poses.latest
            if latest is not None and latest.t < ts <= latest.t + self.poses_wait_s:
                # taken after the newest pose (the camera lags the radio): placed when a pose
                # after it arrives; the newest pose would put it behind a moving car
                self._unplaced.append((ts, float(us[i]), float(sigmas[i]), bool(sats[i]), adc))
                continue
            self._place(ts, float(us[i]), float(sigmas[i]), bool(sats[i]), adc)

    def _place(self, ts: float, u: float, s: float, sat: bool, adc: int) -> None:
        """One calibrated sample taken at ``ts``: at the pose then (interpolated; dropped when
        no pose lies within the history's gap), to the stop being measured or the strategy."""
        p = self.poses.at(ts)
        if p is None:
            return
        x, y = sensor_point(p.x, p.y, p.theta, self.sensor_offset)
        self.record.samples.append((ts, x, y, u, s, sat))
        self._samples_seen += 1
        if self._dwell is not None and self._dwell.add(ts, u, s, sat, x, y, adc):
            return
        # only while the car moves: standing (deciding, planning) it repeats the stop it just
        # measured, and the strategy would take each of its batches as a new place's reading
        # (in real time, seconds of them at every stop made the posterior overconfident there)
        if self.phase in (Phase.DRIVE, Phase.MANEUVER):
            self._pending_samples.append((x, y, u, s, sat, ts))

    def _calibrated(self, adcs: list[int] | tuple[int, ...]) -> tuple[Any, Any, Any]:
        """``model.u_from_adc`` of the readings: looked up in a table of all 10-bit counts
        (built on first use; the same values, much faster than small-array numpy for a batch;
        docs/mission.md), through the model for anything else."""
        if all(type(a) is int and 0 <= a < ADC_COUNTS for a in adcs):
            tab = self._adc_table
            if tab is None:
                u, s, sat = self.model.u_from_adc(np.arange(ADC_COUNTS, dtype=np.float64))
                tab = self._adc_table = (np.asarray(u, dtype=np.float64).tolist(),
                                         np.asarray(s, dtype=np.float64).tolist(),
                                         np.asarray(sat, dtype=bool).tolist())
            tu, ts, tsat = tab
            return [tu[a] for a in adcs], [ts[a] for a in adcs], [tsat[a] for a in adcs]
        return self.model.u_from_adc(np.asarray(adcs, dtype=np.float64))

    # ------------------------------------------------------------------------ helpers
    def log_event(self, topic: str, data: dict[str, Any]) -> None:
        """Write ``data`` on the mission channel ``topic`` of the MCAP log (if any)."""
        if self.log is None:
            return
        self.log.register(topic, {"title": "groundstation.Mission" + topic.rsplit("/", 1)[-1]
                                  .title(), "type": "object", "additionalProperties": True})
        self.log.write(topic, data)

    def _set_phase(self, now: float, phase: Phase, note: str = "") -> None:
        if phase == self.phase:
            return
        if phase not in TRANSITIONS[self.phase]:
            raise PhaseError(f"executive: no transition from {self.phase} to {phase}")
        self.phase = phase
        self.record.phases.append((now, phase))
        if note:
            self._say(now, note)
        if self.log is not None:
            self.log.log_text(f"phase {phase}" + (f": {note}" if note else ""))

    def _say(self, now: float, text: str) -> None:
        t = now - (self.t0 if self.t0 is not None else now)
        self.say(f"[{t:7.1f} s] {text}")

    def _pose_tuple(self, p: Pose) -> tuple[float, float, float]:
        return (p.x, p.y, p.theta)

    def _fail(self, now: float, why: str) -> None:
        self.error = why
        self.ctrl.idle()
        self._dwell = None
        self.t_end = now
        self._set_phase(now, Phase.FAILED, f"mission failed: {why}")

    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.FAILED)

    def finish(self, now: float, reason: str) -> None:
        """End the mission as done at ``now`` for a reason from outside (a team's shared
        posterior was settled by another car): the car stops; nothing if already ended."""
        if self.finished:
            return
        self._primitives = []
        self._dwell = None
        if self.phase in (Phase.WAIT_POSE, Phase.DWELL):
            self._set_phase(now, Phase.DECIDE)
        self._apply_decision(now, Decision(done=True, reason=reason))

    def give_way(self, now: float, distance: float, direction: int, why: str) -> bool:
        """Back the car off ``distance`` cm in ``direction`` (+1 forward, -1 reverse; a
        straight maneuver, clearance-checked by the controller) and plan the leg to the same
        target again from there: a team's car making room for another. Only while driving or
        planning a leg; returns whether it did."""
        if self.phase not in (Phase.DRIVE, Phase.PLAN) or self._target is None \
                or direction not in (1, -1) or not distance > 0:
            return False
        self._primitives = []
        self._replan_after_maneuver = True
        self._retarget_why = ""
        self._set_phase(now, Phase.MANEUVER, f"giving way ({why}): {distance:.0f} cm "
                        + ("forward" if direction > 0 else "back"))
        self.ctrl.maneuver(Maneuver(0.0, direction, distance))
        return True

    def retarget(self, now: float, why: str, distance: float = 0.0, direction: int = 0,
                 room_for: int | None = None) -> bool:
        """Hand the leg's target back to the strategy and take its next choice (a team's car
        that cannot make room for another on its way: ``room_for``, that car's index, rides
        on the ``RejectJob``), after backing off ``distance`` cm in ``direction`` (+1 / -1;
        none when 0) to have room to turn; the rejection does not count towards the no-stall
        limit. Only while driving or planning a leg; returns whether it did."""
        if self.phase not in (Phase.DRIVE, Phase.PLAN) or self._target is None:
            return False
        self._primitives = []
        self._segments = []
        self._retarget_why = why
        self._retarget_for = room_for
        if distance > 0 and direction in (1, -1):
            self._replan_after_maneuver = False
            self._set_phase(now, Phase.MANEUVER, f"making room ({why}): {distance:.0f} cm "
                            + ("forward" if direction > 0 else "back")
                            + ", then a new target")
            self.ctrl.maneuver(Maneuver(0.0, direction, distance))
            return True
        self._retarget_now(now)
        return True

    def _retarget_now(self, now: float) -> None:
        tgt, why = self._target, self._retarget_why
        assert tgt is not None
        self._retarget_why = ""
        self.ctrl.idle()
        self._log_reject(now, tgt, why, repeat=False)
        self._target = None          # a plan for the old target, still on its way, is dropped
        if self.phase == Phase.PLAN:
            self._say(now, f"changing target ({why})")
        self._set_phase(now, Phase.PLAN, f"changing target ({why})")
        self.worker.submit(RejectJob((float(tgt[0]), float(tgt[1])), why,
                                     room_for=self._retarget_for), urgent=True)

    # ------------------------------------------------------------------------ decisions
    def _apply_decision(self, now: float, d: Decision) -> None:
        self.decision = d
        if not d.done:
            self._leg_reason = d.reason
        if d.done:
            self.t_end = now
            self.ctrl.idle()
            self._finish_reason = d.reason
            est = self.last_estimate if self.last_estimate is not None else \
                self._estimate()
            self._set_phase(now, Phase.DONE, f"done ({d.reason}): estimate "
                            f"({est.position[0]:.1f}, {est.position[1]:.1f}) cm")
            return
        if d.target is not None:
            tgt = (float(d.target[0]), float(d.target[1]))
            self._target = tgt
            self._backed_off = 0
            self.record.targets.append(tgt)
            self.log_event("/mission/target", {"t": now, "x": tgt[0], "y": tgt[1],
                                               "reason": d.reason})
            self._plan(now, tgt, f"next target ({tgt[0]:.1f}, {tgt[1]:.1f}) cm"
                       + (f": {d.reason}" if d.reason else ""))
            return
        prims = [Maneuver(float(p.curvature), int(p.direction), float(p.distance))
                 for p in d.maneuver or ()]
        self._primitives = prims
        if not prims:
            self._start_dwell(now)
            return
        self._set_phase(now, Phase.MANEUVER, f"maneuver: {len(prims)} primitive(s)"
                        + (f": {d.reason}" if d.reason else ""))
        self.ctrl.maneuver(self._primitives.pop(0))

    def _flush_samples(self) -> None:
        """Hand the samples gathered since the last call to the strategy, in one job."""
        if not self._pending_samples:
            return
        batch, self._pending_samples = self._pending_samples, []
        self.worker.submit(SamplesJob(tuple(batch)))
        if self.log is not None:   # exactly what the strategy got, for a faithful replay
            self.log_event("/mission/samples", {
                "t": batch[-1][5], "stops_before": self._stop_index,
                "ts": [b[5] for b in batch], "x": [b[0] for b in batch],
                "y": [b[1] for b in batch], "u": [b[2] for b in batch],
                "sigma": [b[3] for b in batch], "saturated": [b[4] for b in batch]})

    def _plan(self, now: float, tgt: tuple[float, float], note: str) -> None:
        if self.phase == Phase.PLAN:    # a next-best target after a rejected one
            self._say(now, note)
        self._set_phase(now, Phase.PLAN, note)
        self.ctrl.idle()
        latest = self.poses.latest
        start = None if latest is None else self._pose_tuple(latest)
        self.worker.submit(PlanJob(tgt, start, self.ctrl.s.clearance_min + 0.2), tag=tgt,
                           urgent=True)

    def _start_dwell(self, now: float) -> None:
        self._dwell = self.ctrl.start_dwell(now)
        self._set_phase(now, Phase.DWELL)

    def _finish_dwell(self, now: float) -> None:
        dw = self._dwell
        self._dwell = None
        res: DwellResult | None = dw.result() if dw is not None else None
        pose = self.poses.latest
        if res is None:
            # No sample could be placed (tag or link lost during the stop): measure again.
            self._say(now, "no samples at this stop; measuring again")
            self._start_dwell(now)
            return
        self._flush_samples()      # the strategy gets the samples before the stop
        why = landed_repeat([(q.x, q.y) for q in self.record.stops], res.x, res.y,
                            self._leg_reason)
        if why is not None:
            # measured anyway (the strategy expects this stop), but said and logged, and
            # counted apart (summary's ``repeat_stops_landed``)
            self._leg_reason = why
            self._landed_repeats += 1
            self._say(now, f"no stall: {why}")
        self._stop_index += 1
        idx = self._stop_index
        self._set_phase(now, Phase.DECIDE, f"stop {idx} at ({res.x:.1f}, {res.y:.1f}) cm: "
                        f"u = {res.u:.4g} +- {res.sigma:.2g} ({res.n} samples"
                        + (f", {100 * res.saturated:.0f} % saturated" if res.saturated else "")
                        + ")")
        self.worker.submit(StopJob(res.x, res.y, res.u, res.sigma, res.saturated >= 0.5, res.n,
                                   None if pose is None else self._pose_tuple(pose)),
                           tag=(idx, res))

    def _handle(self, now: float, r: JobResult) -> None:
        if r.error is not None:
            if isinstance(r.job, SamplesJob):
                return   # a sample the strategy could not use; it carries on
            self._fail(now, f"{r.kind}: {type(r.error).__name__}: {r.error}")
            return
        job, value = r.job, r.value
        if isinstance(value, DecisionResult) and isinstance(job, FirstJob | StopJob | RejectJob):
            d, est = value.decision, value.estimate
            self.last_estimate = est
            for point, why in value.rejected:    # the brain's no-stall refusals, for the log
                self._log_reject(now, point, why, repeat=True)
            if isinstance(job, StopJob):
                idx, res = r.tag
                self.record.stops.append(StopRecord(
                    idx, now, res.x, res.y, res.u, res.sigma, res.n, res.saturated, res.adc,
                    "done" if d.done else ("target" if d.target is not None else "maneuver"),
                    None if d.target is None else (float(d.target[0]), float(d.target[1])),
                    self._leg_reason))
                if self.log is not None:
                    self._log_estimate(now, est)
                    self.log_event("/mission/stop", {
                        "t": now, "index": idx, "x": res.x, "y": res.y, "u": res.u,
                        "sigma": res.sigma, "n": res.n, "saturated": res.saturated,
                        "adc": res.adc, "t0": res.t0, "t1": res.t1,
                        "decision": self.record.stops[-1].decision,
                        "target": self.record.stops[-1].target,
                        "reason": self._leg_reason})
            self._apply_decision(now, d)
        elif isinstance(value, SamplesResult):
            # the strategy found the source mid-leg (a sample job carries a decision only
            # then): end the leg here; a stop at its end would only add travel
            if value.found is not None and self.phase in (Phase.PLAN, Phase.DRIVE,
                                                          Phase.MANEUVER):
                d, est = value.found.decision, value.found.estimate
                self.last_estimate = est
                self._primitives = []
                self._say(now, f"mid-leg: {d.reason}")
                self._apply_decision(now, d)
        elif isinstance(value, PlanResult):
            # value.target: the target whose value function is ready
            if r.tag != self._target or self.phase != Phase.PLAN:
                return
            self._prepared = value.target
            plan, back = value.plan, value.backoff
            if plan is not None and len(plan.poses) >= 2 and not self._reaches(plan.poses,
                                                                             value.target):
                # a path that stops short (the planner's fallback tracer gave up): driving it
                # would measure where the car already is, again
                self._say(now, f"the path ends {self._short_by(plan.poses, value.target):.0f} "
                          "cm short of the target")
                self._reject(now, value.target)
                return
            if plan is None or len(plan.poses) < 2:
                if self._backed_off < 3 and back is not None:
                    # Facing an obstacle too closely: reverse out, then plan again.
                    self._backed_off += 1
                    self._set_phase(now, Phase.MANEUVER, "no forward path from this pose; "
                                    f"reversing {back[1]:.0f} cm first")
                    self._primitives = []
                    self._replan_after_maneuver = True
                    self.ctrl.maneuver(Maneuver(back[0], -1, back[1]))
                    return
                self._reject(now, value.target)
                return
            self._backed_off = 0
            self._rejects = 0
            self.record.planned.append(plan.poses)
            n_seg = self._follow_plan(plan)
            rev = plan.directions is not None and bool(np.any(np.asarray(plan.directions) < 0))
            self._set_phase(now, Phase.DRIVE, f"driving {plan.length:.0f} cm "
                            f"(min clearance {plan.min_clearance:.1f} cm)"
                            + (f", reversing where it pays: {n_seg} segment(s), starting "
                               + ("forward" if self.ctrl.direction > 0 else "in reverse")
                               if rev else ""))
        elif isinstance(value, ExtractResult):
            self._extracting = False
            plan = value.plan
            if self.phase != Phase.DRIVE or r.tag != self._target:
                return
            if plan is None or len(plan.poses) < 2:
                self.ctrl.replan_failed()
                return
            self.record.planned.append(plan.poses)
            self._follow_plan(plan)

    def _follow_plan(self, plan: PathPlan) -> int:
        """Hand ``plan`` to the controller: all of it (a forward plan), or its first segment
        with its direction, the others kept for the changes of direction (a Reeds-Shepp plan:
        ``PathPlan.segments``). Returns the number of segments."""
        segs = plan.segments() if plan.directions is not None else [(1, plan.poses)]
        self._reverse_plans += int(plan.directions is not None)
        # a segment shorter than the arrival tolerance would end as soon as it starts
        keep = [q for q in segs if polyline_length(q[1]) > self.ctrl.s.arrive_tolerance]
        segs = keep or segs[-1:]
        direction, first = segs[0]
        self._segments = list(segs[1:])
        self.ctrl.follow(first, direction=direction)
        return len(segs)

    def _reject(self, now: float, target: tuple[float, float]) -> None:
        """The no-stall rule for a target the planner cannot reach (or from which the car
        could not get back): hand it back to the strategy for its next-best decision, or end
        the mission after ``max_rejects`` in a row. Measuring where the car stands instead
        would repeat the last stop and, for Algorithm 1, lead to the same target again."""
        why = (f"target ({target[0]:.1f}, {target[1]:.1f}) cm unreachable from here "
               "(or a dead end the car could not leave)")
        self._log_reject(now, target, why, repeat=False)
        self._rejects += 1
        if self._rejects > self.max_rejects:
            self._apply_decision(now, Decision(
                done=True, reason=f"no stall: {self._rejects} targets in a row unreachable"))
            return
        self._say(now, f"{why}: asking the strategy for its next-best choice")
        self.worker.submit(RejectJob((float(target[0]), float(target[1])), why), urgent=True)

    def _short_by(self, poses: np.ndarray, target: tuple[float, float]) -> float:
        """How far (cm) the end of ``poses`` (n, 3) lies from ``target``."""
        return float(math.hypot(poses[-1][0] - target[0], poses[-1][1] - target[1]))

    def _reaches(self, poses: np.ndarray, target: tuple[float, float]) -> bool:
        """Does the path ``poses`` (n, 3) end within ``reach_tolerance`` cm of ``target``?"""
        return self._short_by(poses, target) <= self.reach_tolerance

    def _repeats_here(self, x: float, y: float) -> bool:
        """Would a stop with the sensor at (x, y) cm, away from the leg's target, be the
        third within
        ``REPEAT_RADIUS_CM`` of one point (and the leg's reason does not ask for it)?"""
        tgt = self._target
        if tgt is None or REPEAT_TAG in self._leg_reason:
            return False
        if math.hypot(x - tgt[0], y - tgt[1]) <= REPEAT_RADIUS_CM:
            return False
        r2 = REPEAT_RADIUS_CM ** 2
        return sum(1 for s in self.record.stops
                   if (s.x - x) ** 2 + (s.y - y) ** 2 < r2) >= 2

    def _note_repeat(self, now: float, x: float, y: float) -> None:
        """A maneuver (dead-reckoned by the strategy, checked by the brain against its
        predicted end) ended with the sensor at (x, y) cm within ``REPEAT_RADIUS_CM`` of two
        earlier stops: the stop is still measured (the strategy's state machine expects it),
        and its reason says so (``REPEAT_TAG``)."""
        if REPEAT_TAG in self._leg_reason:
            return
        r2 = REPEAT_RADIUS_CM ** 2
        n = sum(1 for s in self.record.stops if (s.x - x) ** 2 + (s.y - y) ** 2 < r2)
        if n >= 2:
            self._leg_reason = (f"{REPEAT_TAG}: the maneuver ended at ({x:.1f}, {y:.1f}) cm, "
                                f"within {REPEAT_RADIUS_CM:g} cm of {n} stops "
                                f"({self._leg_reason})")
            self._say(now, f"no stall: {self._leg_reason}")

    def _log_reject(self, now: float, point: tuple[float, float], why: str,
                    repeat: bool) -> None:
        """Record and log one decision handed back to the strategy (``/mission/reject``:
        ``replay`` hands it back again at the same place in the stops' order)."""
        self.record.rejected.append((now, float(point[0]), float(point[1]), why))
        self.log_event("/mission/reject", {"t": now, "x": float(point[0]), "y": float(point[1]),
                                           "why": why, "repeat": repeat,
                                           "stops_before": self._stop_index})
        if repeat:
            self._say(now, f"no stall: {why}; the strategy chose again")

    def repeat_stops(self) -> int:
        """Stops that measured a point for the third time or more (within
        ``REPEAT_RADIUS_CM`` of two earlier stops) without their decision saying so
        (``REPEAT_TAG`` in its reason): the no-stall rule's count, 0 in a good mission."""
        st = self.record.stops
        if not st:
            return 0
        near = earlier_nearby(np.array([[s.x, s.y] for s in st]), REPEAT_RADIUS_CM)
        return int(sum(1 for s, k in zip(st, near, strict=True)
                       if k >= 2 and REPEAT_TAG not in s.reason))

    def _estimate(self) -> Estimate:
        res = self.worker.call(EstimateJob())
        assert isinstance(res, EstimateResult)
        return res.estimate

    def _log_estimate(self, now: float, est: Estimate) -> None:
        self.log.log_estimator({
            "t": now, "x": est.position[0], "y": est.position[1], "strength": est.strength,
            "region_area": est.region_area, "stops": est.stops, "samples_used": est.samples_used,
            "algorithm": self.worker.name,
        })

    # ------------------------------------------------------------------------ the tick
    def tick(self, now: float, link_ok: bool = True, car_hold: str = "") -> tuple[float, float]:
        """One control period at ``now``: returns (curvature 1/cm, speed cm/s).

        ``car_hold`` (non-empty) holds the mission for a reason only the driver knows (the
        car's Status: emergency stop, collision, low battery, failsafe; a car that does not
        move when commanded): the car is sent speed 0 and the hold is recorded and said with
        that text, as the controller's own holds are."""
        if self.t0 is None:
            self.t0 = now
            self.record.phases.append((now, self.phase))
            self._say(now, "waiting for the first pose")
        self._flush_samples()
        for r in self.worker.poll():
            self._handle(now, r)
        if self.finished:
            return (0.0, 0.0)
        paused_s = self._paused_total + (0.0 if self._paused_since is None
                                         else now - self._paused_since)
        if now - self.t0 - paused_s > self.max_time:
            self._fail(now, f"mission time limit {self.max_time:.0f} s reached")
            return (0.0, 0.0)
        if self.paused:
            return (0.0, 0.0)
        pose = self.poses.latest
        if self.phase == Phase.WAIT_POSE:
            if pose is not None and now - pose.t - self.pose_latency <= self.ctrl.s.pose_timeout \
                    and link_ok:
                self.worker.submit(FirstJob(self._pose_tuple(pose)))
                self._set_phase(now, Phase.DECIDE, f"first pose ({pose.x:.1f}, {pose.y:.1f}) cm, "
                                f"{math.degrees(pose.theta):.0f} deg")
            return (0.0, 0.0)
        out = self.ctrl.update(now, pose, link_ok and not car_hold, self.pose_latency)
        if car_hold:
            out = dataclasses.replace(out, hold=car_hold)
        self._last_out = out
        if out.hold != self._last_hold:
            if out.hold:
                self.record.holds.append((now, out.hold))
                self._say(now, f"holding: {out.hold}")
            elif self._last_hold:
                self._say(now, "resuming")
            self._last_hold = out.hold
        if self.phase == Phase.DRIVE:
            if out.arrived and self._segments:
                # a change of direction of a Reeds-Shepp plan: the next segment from here
                direction, seg = self._segments.pop(0)
                self.ctrl.follow(seg, direction=direction)
                self._say(now, "changing direction: " + ("forward" if direction > 0 else
                                                         "reverse") + f" for {polyline_length(seg):.0f} cm")
            elif out.arrived and pose is not None and self._target is not None and \
                    self._repeats_here(*sensor_point(pose.x, pose.y, pose.theta,
                                                     self.sensor_offset)):
                # arrived at the end of a path that does not reach the target, where two stops
                # were measured already: a third would add nothing (the no-stall rule)
                self.ctrl.idle()
                self._say(now, f"arrived at ({pose.x:.1f}, {pose.y:.1f}) cm, short of the "
                          "target, where two stops were measured already")
                self._set_phase(now, Phase.PLAN)
                self._reject(now, self._target)
            elif out.arrived:
                self._start_dwell(now)
            elif out.replan and not self._extracting and self._prepared is not None \
                    and pose is not None:
                self._extracting = True
                self.record.replans.append((now, pose.x, pose.y, out.replan_reason))
                self.worker.submit(ExtractJob(self._prepared, self._pose_tuple(pose)),
                                   tag=self._target, urgent=True)
            elif out.replan:
                self.ctrl.replan_failed()
        elif self.phase == Phase.MANEUVER:
            if out.maneuver_done:
                if self._primitives:
                    self.ctrl.maneuver(self._primitives.pop(0))
                elif self._retarget_why and self._target is not None:
                    self._retarget_now(now)
                elif self._replan_after_maneuver and self._target is not None:
                    self._replan_after_maneuver = False
                    self._plan(now, self._target, note="planning again")
                else:
                    if pose is not None:
                        self._note_repeat(now, *sensor_point(pose.x, pose.y, pose.theta,
                                                             self.sensor_offset))
                    self._start_dwell(now)
        elif self.phase == Phase.DWELL and out.dwell_done:
            self._finish_dwell(now)
        if self.ctrl.mode is Mode.DWELL or out.hold:
            return (0.0, 0.0)
        return (out.curvature, out.speed)

    # ------------------------------------------------------------------------ summary
    def summary(self) -> dict[str, Any]:
        self.catch_up()
        est = self._estimate()
        self.last_estimate = est
        t0 = self.t0 or 0.0
        t1 = self.t_end if self.t_end is not None else (self.record.path[-1][0]
                                                        if self.record.path else t0)
        return {
            "algorithm": self.worker.name,
            "phase": str(self.phase),
            "error": self.error,
            "finish_reason": self._finish_reason,
            "estimate": [float(est.position[0]), float(est.position[1])],
            "strength_estimate": float(est.strength),
            "region_area_cm2": float(est.region_area),
            "stops": len(self.record.stops),
            "samples_used": int(est.samples_used),
            "samples_seen": self._samples_seen,
            "travel_cm": float(self.ctrl.travel),
            "travel_s": float(t1 - t0),
            "replans": len(self.record.replans),
            "rejected_targets": len(self.record.rejected),
            "repeat_stops_unexplained": self.repeat_stops(),
            "reverse_plans": self._reverse_plans,
            "repeat_stops_landed": self._landed_repeats,
            "holds": len(self.record.holds),
            "commands": self.record.commands,
            "worker_busy_s": {k: round(v, 3) for k, v in self.worker.busy_s.items()},
            "worker_max_s": {k: round(v, 3) for k, v in self.worker.max_s.items()},
            "min_clearance_cm": (float(self.record.min_clearance)
                                 if math.isfinite(self.record.min_clearance) else None),
            "measurements": [{"x": s.x, "y": s.y, "u": s.u, "sigma": s.sigma, "n": s.n,
                              "saturated": s.saturated, "adc": s.adc, "reason": s.reason}
                             for s in
                             self.record.stops],
            # several sources (bayes-multi): each estimate (x, y, c) and P(K = 1, 2, ...)
            "sources_estimate": [[float(v) for v in src] for src in est.sources],
            "k_posterior": [float(p) for p in est.k_posterior],
        }
