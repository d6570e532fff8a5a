"""The view's thread: what the mission published, as Foxglove messages, to every sink.

:class:`ViewHub` wakes every ``period_s`` (0.09 s: updates at 11 Hz), takes what the
:class:`~groundstation.view.publisher.ViewPublisher` holds and makes the output channels:

==================  ==============================  =============================================
topic               schema                          what
==================  ==============================  =============================================
``/pose``           ``foxglove.PoseInFrame``        the newest tracker pose (metres, quaternion)
``/scene``          ``foxglove.SceneUpdate``        floor, obstacles, driven and planned path,
                                                    targets, stops, estimate, car footprint
``/posterior``      ``foxglove.Grid``               the strategy's field (posterior or P_M) with
                                                    its level sets, at every new estimate
``/camera``         ``foxglove.CompressedImage``    the camera frame with the tracker's overlay
``/log``            ``foxglove.Log``                progress lines
``/mission/state``  ``groundstation.MissionState``  phase, hold, pause, link health, estimate
``/signal``         ``groundstation.Signal``        calibrated samples placed since the last one
==================  ==============================  =============================================

Sinks get ``send(batch)`` with ``batch`` a list of ``(topic, log_time_ns, message, changed)``
(``changed``: the message says something new, not only a periodic refresh): the page
server (:mod:`~groundstation.view.web`), the Foxglove WebSocket server
(:mod:`~groundstation.view.foxglove_ws`) and :class:`LogSink` (the MCAP log, at lower rates
for the bulky channels). All the work (JSON, base64, JPEG, the overlay) happens on this thread,
which runs at a lower priority (``nice``) than the control loop.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from groundstation.io import schemas as fx
from groundstation.view.publisher import (
    MissionSnapshot,
    TeamSnapshot,
    ViewConfig,
    ViewPublisher,
)

__all__ = ["CAR_COLORS", "CHANNEL_SCHEMAS", "LogSink", "Sink", "ViewHub", "car_color",
           "hold_kind"]

#: the output channels and their schemas
CHANNEL_SCHEMAS: dict[str, dict[str, Any]] = {
    "/pose": fx.POSE_IN_FRAME_SCHEMA,
    "/scene": fx.SCENE_UPDATE_SCHEMA,
    "/posterior": fx.GRID_SCHEMA,
    "/camera": fx.COMPRESSED_IMAGE_SCHEMA,
    "/log": fx.LOG_SCHEMA,
    "/mission/state": fx.MISSION_STATE_SCHEMA,
    "/signal": fx.SIGNAL_SCHEMA,
}

Batch = list[tuple[str, int, dict[str, Any], bool]]

_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4}


class Sink(Protocol):
    def send(self, batch: Batch) -> None: ...

    def close(self) -> None: ...


class LogSink:
    """The MCAP log as a sink: registers the view's channels with their Foxglove schemas and
    writes ``/scene`` and ``/mission/state`` at most every ``slow_s`` (and whenever targets,
    stops or the planned path change), ``/camera`` every ``camera_s``, ``/posterior``,
    ``/signal`` and ``/log`` (as ``name = "mission"``) always; ``/pose`` (and a team's
    ``/car<id>/pose``) not at all (the mission logs every pose itself)."""

    def __init__(self, log: Any, slow_s: float = 0.5, camera_s: float = 1.0) -> None:
        self.log = log
        self.slow_s = slow_s
        self.camera_s = camera_s
        self._last: dict[str, int] = {}
        for topic, schema in CHANNEL_SCHEMAS.items():
            if topic != "/pose":
                log.register(topic, schema)

    def send(self, batch: Batch) -> None:
        for topic, t_ns, msg, changed in batch:
            if topic.endswith("/pose"):     # /pose, a team's /car<id>/pose
                continue
            gap = {"/scene": self.slow_s, "/mission/state": self.slow_s,
                   "/camera": self.camera_s}.get(topic)
            if gap is not None and not changed and \
                    t_ns - self._last.get(topic, -(1 << 62)) < gap * 1e9:
                continue
            self._last[topic] = t_ns
            if topic == "/log":
                msg = dict(msg, name="mission")
            with contextlib.suppress(ValueError, KeyError):   # closed log at the very end
                self.log.write(topic, msg, wall_ns=t_ns)

    def close(self) -> None:
        pass


def _decimate(points: Sequence[Any], out: list[tuple[float, float]], min_step: float) -> None:
    for p in points:
        x, y = float(p[1]), float(p[2])
        if not out or math.hypot(x - out[-1][0], y - out[-1][1]) >= min_step:
            out.append((x, y))


#: the cars' colours in a team (RGBA 0..1; car id 1 the first); the page uses the same
CAR_COLORS: tuple[tuple[float, float, float, float], ...] = (
    (0.10, 0.30, 0.90, 1.0), (0.85, 0.35, 0.05, 1.0), (0.10, 0.60, 0.25, 1.0),
    (0.60, 0.15, 0.70, 1.0), (0.00, 0.60, 0.65, 1.0), (0.70, 0.55, 0.00, 1.0),
    (0.80, 0.10, 0.40, 1.0), (0.35, 0.35, 0.35, 1.0))


def car_color(car_id: int) -> tuple[float, float, float, float]:
    """Car ``car_id``'s colour (ids 1..N; cycles after 8)."""
    return CAR_COLORS[(int(car_id) - 1) % len(CAR_COLORS)]


def hold_kind(hold: str) -> str:
    """What holds a car: ``separation`` (another car in its way), ``operator`` (Stop),
    ``failsafe`` (its link or its pose: ``link``, ``stale-pose``), ``blocked`` (an obstacle
    ahead, ``blocked``, ``no-path``), or "" (free to drive)."""
    if not hold:
        return ""
    if hold.startswith("separation"):
        return "separation"
    if hold == "operator":
        return "operator"
    if hold in ("link", "stale-pose") or hold.startswith(("link", "no pose", "stale")):
        return "failsafe"
    return "blocked"


class _Track:
    """What the hub remembers of one car's records between steps: the driven path
    (decimated), how far it read the path and the samples, the newest pose."""

    def __init__(self, car_id: int | None) -> None:
        self.car_id = car_id
        self.pose_topic = "/pose" if car_id is None else f"/car{car_id}/pose"
        self.driven: list[tuple[float, float]] = []
        self.path_i = 0
        self.samples_i = 0
        self.last_pose_t: float | None = None
        self.pose: tuple[float, float, float] | None = None
        self.counts: tuple[int, int, int] = (0, 0, 0)

    def update(self, s: MissionSnapshot, t_ns: int, wall_ns: Any) -> Batch:
        """The newest pose (if new) and the samples placed since the last look."""
        out: Batch = []
        path = s.path
        n = len(path)
        if n:
            last = path[n - 1]
            if last[0] != self.last_pose_t:
                self.last_pose_t = last[0]
                self.pose = (float(last[1]), float(last[2]), float(last[3]))
                tp = wall_ns(float(last[0]))
                out.append((self.pose_topic, tp, fx.pose_in_frame(tp, *self.pose), True))
            _decimate(path[self.path_i:n], self.driven, 0.5)
            self.path_i = n
        m = len(s.samples)
        if m > self.samples_i:
            new = s.samples[self.samples_i:m]
            self.samples_i = m
            sig: dict[str, Any] = {
                "t": [float(v[0]) for v in new], "x": [round(float(v[1]), 2) for v in new],
                "y": [round(float(v[2]), 2) for v in new], "u": [float(v[3]) for v in new],
                "sigma": [float(v[4]) for v in new], "saturated": [bool(v[5]) for v in new]}
            if self.car_id is not None:
                sig["car"] = self.car_id
            out.append(("/signal", t_ns, sig, True))
        return out


class ViewHub:
    """See the module docstring. ``clock`` is the mission's clock (``monotonic()`` s,
    ``wall_ns()``); ``tracker`` (optional) projects floor points into the camera image for the
    overlay (``floor_to_image``); ``camera_period_s`` bounds the camera's rate; ``nice`` lowers
    this thread's priority (Linux: this thread only)."""

    def __init__(self, publisher: ViewPublisher, clock: Any, sinks: Sequence[Sink] = (), *,
                 tracker: Any = None, period_s: float = 0.09, camera_period_s: float = 0.1,
                 scene_period_s: float = 0.2, camera_width: int = 640, nice: int = 10) -> None:
        self.publisher = publisher
        self.clock = clock
        self.sinks: list[Sink] = list(sinks)
        self.tracker = tracker
        self.period_s = period_s
        self.camera_period_s = camera_period_s
        self.scene_period_s = scene_period_s
        self._state_key: Any = None
        self.camera_width = camera_width
        self.nice = nice
        self.config: ViewConfig | None = None
        self._static: list[dict[str, Any]] = []
        self._track = _Track(None)
        self._tracks: dict[int, _Track] = {}
        self._estimate: Any = None
        self._last_scene = -math.inf
        self._last_cam = -math.inf
        self.steps = 0
        self.step_s_max = 0.0
        self.errors = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- thread -----------------------------------------------------------------------------

    def start(self) -> ViewHub:
        self._thread = threading.Thread(target=self._run, name="view-hub", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        if self.nice > 0:
            with contextlib.suppress(OSError, AttributeError):   # Linux: this thread only
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)
        # fixed deadlines (not "period after the last step"), so the rate is 1 / period_s
        # whenever the thread gets the CPU; a step that is late by more than a period is not
        # made up for
        next_t = time.monotonic() + self.period_s
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            self._safe_step()
            next_t = max(next_t + self.period_s, time.monotonic() - self.period_s)
        self._safe_step()

    def _safe_step(self) -> None:
        t0 = time.perf_counter()
        try:
            self.step()
        except Exception:     # a bad frame must not end the view (counted, shown nowhere else)
            self.errors += 1
        self.step_s_max = max(self.step_s_max, time.perf_counter() - t0)

    def close(self) -> None:
        """Make the last messages, then stop the thread and the sinks."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for s in self.sinks:
            with contextlib.suppress(Exception):
                s.close()

    # -- one step ---------------------------------------------------------------------------

    def _wall_ns(self, t: float) -> int:
        return int(self.clock.wall_ns() + round((t - self.clock.monotonic()) * 1e9))

    def step(self) -> Batch:
        """Turn what was published since the last step into messages and send them."""
        slots, events = self.publisher.take()
        now_ns = int(self.clock.wall_ns())
        batch: Batch = []
        cfg = slots.get("config")
        if cfg is not None:
            self._set_config(cfg, now_ns)
        snap = slots.get("mission")
        if isinstance(snap, MissionSnapshot):
            batch.extend(self._mission(snap))
        team = slots.get("team")
        if isinstance(team, TeamSnapshot):
            batch.extend(self._team(team))
        cam = slots.get("camera")
        if cam is not None:
            t_mono = time.monotonic()
            if t_mono - self._last_cam >= self.camera_period_s * 0.95:
                self._last_cam = t_mono
                jpeg = self._camera_jpeg(*cam)
                if jpeg is not None:
                    batch.append(("/camera", now_ns, fx.compressed_image(now_ns, jpeg), False))
        for _ch, ev in events:
            level, text = ev if isinstance(ev, tuple) else ("info", str(ev))
            batch.append(("/log", now_ns, fx.log_message(now_ns, str(text),
                                                         _LEVELS.get(level, 2)), True))
        if batch:
            for s in self.sinks:
                s.send(batch)
        self.steps += 1
        return batch

    def _set_config(self, cfg: ViewConfig, now_ns: int) -> None:
        self.config = cfg
        arena = cfg.arena
        w, h = arena.size
        static = [fx.line_entity(now_ns, "floor", "floor", [(0, 0), (w, 0), (w, h), (0, h)],
                                 (0.2, 0.2, 0.2, 1.0), loop=True, thickness_cm=0.6)]
        for k, ob in enumerate(arena.obstacles):
            static.append(fx.line_entity(now_ns, f"obstacle-{k}", "obstacle",
                                         fx.obstacle_outline(ob), (0.35, 0.35, 0.4, 1.0),
                                         loop=True, thickness_cm=0.6))
        if cfg.source is not None:
            static.append(fx.spheres_entity(now_ns, "source", "source", [cfg.source], 2.5,
                                            (0.9, 0.1, 0.9, 1.0)))
        self._static = static

    def _mission(self, s: MissionSnapshot) -> Batch:
        out: Batch = []
        t_ns = self._wall_ns(s.t)
        tr = self._track
        out.extend(tr.update(s, t_ns, self._wall_ns))
        est = s.estimate
        out.extend(self._posterior(est, t_ns))
        # the scene
        counts = (len(s.targets), len(s.stops), len(s.planned))
        changed = counts != tr.counts
        if self._scene_due(changed):
            tr.counts = counts
            ents = [*self._static, *self._car_entities(t_ns, s, tr),
                    *self._estimate_entity(t_ns, est)]
            out.append(("/scene", t_ns, fx.scene_update(ents), changed))
        # the state
        st = self._state(s, est)
        key = (st["phase"], st["hold"], st["paused"], st["stops"], st["error"])
        out.append(("/mission/state", t_ns, st, key != self._state_key))
        self._state_key = key
        return out

    def _team(self, team: TeamSnapshot) -> Batch:
        """A team's snapshot: each car's pose on ``/car<id>/pose``, its samples on
        ``/signal`` (with ``car``), one ``/scene`` with every car's entities (ids
        ``car<id>/...``, metadata ``car``, the car's colour) and the shared estimate once, one
        ``/posterior``, and ``/mission/state`` with a ``cars`` list (each car's phase, hold and
        what holds it, stops, link; ``hold_kind`` is ``failsafe`` too for a car whose link is
        lost or down, whose own watchdog holds it, :func:`hold_kind`)."""
        out: Batch = []
        t_ns = self._wall_ns(team.t)
        changed = False
        ents: list[dict[str, Any]] = list(self._static)
        for cid, s in zip(team.ids, team.cars, strict=True):
            tr = self._tracks.get(cid)
            if tr is None:
                tr = self._tracks[cid] = _Track(cid)
            out.extend(tr.update(s, t_ns, self._wall_ns))
            counts = (len(s.targets), len(s.stops), len(s.planned))
            changed = changed or counts != tr.counts
            tr.counts = counts
        est = team.estimate
        out.extend(self._posterior(est, t_ns))
        if self._scene_due(changed):
            for cid, s in zip(team.ids, team.cars, strict=True):
                ents.extend(self._car_entities(t_ns, s, self._tracks[cid]))
            ents.extend(self._estimate_entity(t_ns, est))
            out.append(("/scene", t_ns, fx.scene_update(ents), changed))
        cars = []
        for cid, s in zip(team.ids, team.cars, strict=True):
            one = self._state(s, None)
            kind = hold_kind(one["hold"])
            lstate = str((one["link"] or {}).get("state") or "")
            if not kind and lstate in ("lost", "down") and one["phase"] not in ("done",
                                                                                 "failed"):
                kind = "failsafe"     # no link: the car's own 0.5 s watchdog holds it
            cars.append({"car": cid, "phase": one["phase"], "hold": one["hold"],
                         "hold_kind": kind, "paused": one["paused"],
                         "error": one["error"], "stops": one["stops"], "link": one["link"]})
        t0s = [s.t0 for s in team.cars if s.t0 is not None]
        st = self._state(team.cars[0], est) if team.cars else {}
        st.update({"t": float(team.t), "t0": min(t0s) if t0s else None,
                   "phase": str(team.phase), "hold": "", "paused": bool(team.paused),
                   "error": team.error, "stops": sum(c["stops"] for c in cars), "link": None,
                   "cars": cars, **team.extra})
        key = (st["phase"], st["stops"], st["error"],
               tuple((c["phase"], c["hold"], c["link"] and c["link"].get("state"))
                     for c in cars))
        out.append(("/mission/state", t_ns, st, key != self._state_key))
        self._state_key = key
        return out

    def _scene_due(self, changed: bool) -> bool:
        """Send the scene now: something changed, or ``scene_period_s`` passed."""
        wall = time.monotonic()
        if changed or wall - self._last_scene >= self.scene_period_s:
            self._last_scene = wall
            return True
        return False

    def _posterior(self, est: Any, t_ns: int) -> Batch:
        """The estimate's field as a grid, when the estimate is new."""
        if est is None or est is self._estimate:
            return []
        self._estimate = est
        fld = getattr(est, "field", None)
        if fld is None or self.config is None:
            return []
        kind = getattr(est, "field_kind", "posterior")
        levels = fx.level_sets(fld, kind, getattr(est, "region", None))
        return [("/posterior", t_ns, fx.grid_message(t_ns, fld, self.config.h, levels), True)]

    def _estimate_entity(self, t_ns: int, est: Any) -> list[dict[str, Any]]:
        if est is None:
            return []
        return [fx.spheres_entity(t_ns, "estimate", "estimate", [est.position], 3.0,
                                  (0.1, 0.7, 0.2, 1.0))]

    def _car_entities(self, t_ns: int, s: MissionSnapshot, tr: _Track
                      ) -> list[dict[str, Any]]:
        """One car's driven and planned path, targets, stops and footprint. A team's car
        (``tr.car_id``): ids ``car<id>/<name>``, a ``car`` metadata entry, its colour."""
        ents = []
        cid = tr.car_id
        col = car_color(cid) if cid is not None else None
        if tr.driven:
            ents.append(fx.line_entity(t_ns, "driven", "driven", tr.driven,
                                       col or (0.1, 0.3, 0.9, 1.0), thickness_cm=0.5))
        if s.planned:
            plan = np.asarray(s.planned[-1])
            if plan.ndim == 2 and len(plan) >= 2:
                step = max(1, len(plan) // 300)
                ents.append(fx.line_entity(t_ns, "planned", "planned", plan[::step, :2],
                                           (0.95, 0.6, 0.1, 1.0) if col is None else
                                           (*col[:3], 0.6), thickness_cm=0.4))
        if s.targets:
            ents.append(fx.spheres_entity(t_ns, "targets", "target", s.targets, 2.0,
                                          col or (0.95, 0.6, 0.1, 1.0)))
        if s.stops:
            ents.append(fx.spheres_entity(t_ns, "stops", "stop",
                                          [(st.x, st.y) for st in s.stops], 2.0,
                                          (0.85, 0.1, 0.1, 1.0)))
        if tr.pose is not None and self.config is not None:
            x, y, th = tr.pose
            ents.append(fx.footprint_entity(t_ns, x, y, th, self.config.car_length,
                                            self.config.car_width,
                                            (0.1, 0.3, 0.9, 0.8) if col is None else
                                            (*col[:3], 0.8)))
        if cid is not None:
            for e in ents:
                e["id"] = f"car{cid}/{e['id']}"
                e["metadata"] = [*e["metadata"], {"key": "car", "value": str(cid)}]
        return ents

    def _state(self, s: MissionSnapshot, est: Any) -> dict[str, Any]:
        link = s.link
        ld = None
        if link is not None:
            ld = {k: getattr(link, k, None) for k in (
                "state", "rtt_ms_last", "rtt_ms_median", "loss", "since_rx_s", "frames", "lost",
                "tx_frames")}
            for k in ("loss", "since_rx_s", "rtt_ms_last", "rtt_ms_median"):
                v = ld.get(k)
                if isinstance(v, float) and not math.isfinite(v):
                    ld[k] = None
        e = None
        if est is not None:
            area = float(getattr(est, "region_area", float("nan")))
            e = {"x": float(est.position[0]), "y": float(est.position[1]),
                 "strength": float(est.strength),
                 "region_area": area if math.isfinite(area) else None,
                 "field_kind": str(getattr(est, "field_kind", "none")),
                 "stops": int(getattr(est, "stops", 0))}
        cfg = self.config
        phase = getattr(s.phase, "value", s.phase)     # a str enum: its value, as live
        return {"t": float(s.t), "t0": s.t0, "phase": str(phase), "hold": str(s.hold),
                "paused": bool(s.paused), "error": s.error, "stops": len(s.stops),
                "algorithm": cfg.algorithm if cfg else "", "estimate": e, "link": ld,
                **s.extra}

    def _camera_jpeg(self, image: Any, result: Any) -> bytes | None:
        import cv2

        img = np.asarray(image)
        if img.ndim != 3 and img.ndim != 2:
            return None
        h, w = img.shape[:2]
        scale = min(1.0, self.camera_width / float(w))
        small = cv2.resize(img, (round(w * scale), round(h * scale)),
                           interpolation=cv2.INTER_AREA) if scale < 1.0 else img.copy()
        if small.ndim == 2:
            small = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
        status = getattr(result, "status", "") if result is not None else ""
        color = (60, 200, 60) if status in ("roi", "full") else (40, 40, 230)
        roi = getattr(result, "roi", None)
        if roi is not None:
            x0, y0, x1, y1 = (round(v * scale) for v in roi)
            cv2.rectangle(small, (x0, y0), (x1, y1), (230, 180, 40), 1)
        pose = getattr(result, "pose", None)
        if pose is not None and self.tracker is not None and self.config is not None:
            with contextlib.suppress(Exception):   # no homography yet
                L, W = self.config.car_length / 2, self.config.car_width / 2
                c, sn = math.cos(pose.theta), math.sin(pose.theta)
                local = [(L, W), (-L, W), (-L, -W), (L, -W), (0.0, 0.0), (L + 4.0, 0.0)]
                pts = np.array([(pose.x + a * c - b * sn, pose.y + a * sn + b * c)
                                for a, b in local])
                px = np.asarray(self.tracker.floor_to_image(pts, 0.0)) * scale
                quad = px[:4].round().astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(small, [quad], True, color, 2)
                p0 = tuple(int(v) for v in px[4].round())
                p1 = tuple(int(v) for v in px[5].round())
                cv2.arrowedLine(small, p0, p1, color, 2, tipLength=0.3)
        label = f"tracker: {status or 'no frame'}"
        if pose is not None:
            label += f"  ({pose.x:.1f}, {pose.y:.1f}) cm {math.degrees(pose.theta):.0f} deg"
        cv2.putText(small, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3)
        cv2.putText(small, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1)
        ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 70])
        return bytes(buf) if ok else None
