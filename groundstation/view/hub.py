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
from groundstation.view.publisher import MissionSnapshot, ViewConfig, ViewPublisher

__all__ = ["CHANNEL_SCHEMAS", "LogSink", "Sink", "ViewHub"]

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
    ``/signal`` and ``/log`` (as ``name = "mission"``) always; ``/pose`` not at all (the mission
    logs every pose itself)."""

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
            if topic == "/pose":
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
        self._driven: list[tuple[float, float]] = []
        self._path_i = 0
        self._samples_i = 0
        self._estimate: Any = None
        self._counts: tuple[int, int, int] = (0, 0, 0)
        self._last_scene = -math.inf
        self._last_cam = -math.inf
        self._last_pose_t: float | None = None
        self._pose: tuple[float, float, float] | None = None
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
        # the newest pose
        path = s.path
        n = len(path)
        if n:
            last = path[n - 1]
            if last[0] != self._last_pose_t:
                self._last_pose_t = last[0]
                self._pose = (float(last[1]), float(last[2]), float(last[3]))
                tp = self._wall_ns(float(last[0]))
                out.append(("/pose", tp, fx.pose_in_frame(tp, *self._pose), True))
            _decimate(path[self._path_i:n], self._driven, 0.5)
            self._path_i = n
        # new samples
        m = len(s.samples)
        if m > self._samples_i:
            new = s.samples[self._samples_i:m]
            self._samples_i = m
            out.append(("/signal", t_ns, {
                "t": [float(v[0]) for v in new], "x": [round(float(v[1]), 2) for v in new],
                "y": [round(float(v[2]), 2) for v in new], "u": [float(v[3]) for v in new],
                "sigma": [float(v[4]) for v in new], "saturated": [bool(v[5]) for v in new]},
                True))
        # the estimate's field
        est = s.estimate
        if est is not None and est is not self._estimate:
            self._estimate = est
            fld = getattr(est, "field", None)
            if fld is not None and self.config is not None:
                kind = getattr(est, "field_kind", "posterior")
                levels = fx.level_sets(fld, kind, getattr(est, "region", None))
                out.append(("/posterior", t_ns,
                            fx.grid_message(t_ns, fld, self.config.h, levels), True))
        # the scene
        counts = (len(s.targets), len(s.stops), len(s.planned))
        changed = counts != self._counts
        wall = time.monotonic()
        if changed or wall - self._last_scene >= self.scene_period_s:
            self._counts = counts
            self._last_scene = wall
            out.append(("/scene", t_ns, fx.scene_update(self._scene(t_ns, s)), changed))
        # the state
        st = self._state(s, est)
        key = (st["phase"], st["hold"], st["paused"], st["stops"], st["error"])
        out.append(("/mission/state", t_ns, st, key != self._state_key))
        self._state_key = key
        return out

    def _scene(self, t_ns: int, s: MissionSnapshot) -> list[dict[str, Any]]:
        ents = list(self._static)
        if self._driven:
            ents.append(fx.line_entity(t_ns, "driven", "driven", self._driven,
                                       (0.1, 0.3, 0.9, 1.0), thickness_cm=0.5))
        if s.planned:
            plan = np.asarray(s.planned[-1])
            if plan.ndim == 2 and len(plan) >= 2:
                step = max(1, len(plan) // 300)
                ents.append(fx.line_entity(t_ns, "planned", "planned", plan[::step, :2],
                                           (0.95, 0.6, 0.1, 1.0), thickness_cm=0.4))
        if s.targets:
            ents.append(fx.spheres_entity(t_ns, "targets", "target", s.targets, 2.0,
                                          (0.95, 0.6, 0.1, 1.0)))
        if s.stops:
            ents.append(fx.spheres_entity(t_ns, "stops", "stop",
                                          [(st.x, st.y) for st in s.stops], 2.0,
                                          (0.85, 0.1, 0.1, 1.0)))
        est = s.estimate
        if est is not None:
            ents.append(fx.spheres_entity(t_ns, "estimate", "estimate", [est.position], 3.0,
                                          (0.1, 0.7, 0.2, 1.0)))
        if self._pose is not None and self.config is not None:
            x, y, th = self._pose
            ents.append(fx.footprint_entity(t_ns, x, y, th, self.config.car_length,
                                            self.config.car_width, (0.1, 0.3, 0.9, 0.8)))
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
