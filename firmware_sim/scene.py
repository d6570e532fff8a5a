"""One shared floor and one overhead camera that sees every car (issue 19).

A team's cars run as separate ``firmware-sim`` processes, each knowing only its own car. What
they share physically, the floor under one camera, is emulated here over the Zenoh router:

- every car's emulator (``firmware-sim --link zenoh://PREFIX/<id>?...``) publishes its true
  state as a :class:`CarTruth` on ``PREFIX/<id>/truth`` (:class:`TruthPublisher`, while
  someone subscribes, at most every ``period_s`` of wall time);
- ``firmware-sim camera --link zenoh://PREFIX?...`` (:class:`SceneCamera`) subscribes to
  ``PREFIX/*/truth``, renders one frame per capture with every car in view (each with its own
  roof tag, :class:`SceneRenderer`), and serves it as a car's camera is served
  (``firmware_sim.camserver``: MJPEG and JPEG over HTTP, JPEG samples on ``PREFIX/camera``),
  with the camera model's latency and drops. ``GET /truth`` lists the cars it draws;
  ``POST /occlude?car=ID&s=S`` hides one car's tag for S s (a hand over it).

The truth samples are the emulators' stand-in for physics (where each car really is); the
ground station never subscribes to them: it sees the cars only in the camera's frames.

A car's pose at the capture is extrapolated from its newest sample along the arc it was
driving (:func:`firmware_sim.camera.advance_pose`, at most ``max_extrapolation_s``); a car
whose samples stopped (its emulator died) stays where it was last seen, at rest, as a dead
car stays on the floor.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from firmware_sim.camera import BODY_HEIGHT, Camera, CameraModel, advance_pose
from firmware_sim.config import Floor, Testbed

__all__ = ["CarTruth", "CarView", "SceneCamera", "SceneRenderer", "TruthPublisher",
           "parse_zenoh_url"]

TRUTH_SUFFIX = "truth"
#: a car silent this long (wall s) is drawn at rest where it was last seen
STALE_S = 0.25


@dataclass(frozen=True)
class CarTruth:
    """One car's true state as its emulator publishes it (JSON on ``PREFIX/<id>/truth``).

    ``car``: the car id; ``tag``: the id of the ArUco tag on its roof; ``t_ms``: the
    emulator's time; ``wall_ns``: ``time.time_ns()`` when the state was read; ``x``, ``y``
    (cm), ``theta`` (rad, counter-clockwise from +x), ``v`` (cm/s), ``kappa`` (1/cm) of the
    reference point; ``visible``: False while the roof tag is occluded (the car is then left
    out of the frame); ``speedup``: the emulator's virtual seconds per wall second."""

    car: int
    tag: int
    t_ms: int
    wall_ns: int
    x: float
    y: float
    theta: float
    v: float = 0.0
    kappa: float = 0.0
    visible: bool = True
    speedup: float = 1.0

    def to_bytes(self) -> bytes:
        return json.dumps(asdict(self), separators=(",", ":")).encode()

    @staticmethod
    def from_bytes(data: bytes) -> CarTruth | None:
        """The sample, or None when it is not a valid one (counted by the caller)."""
        try:
            d = json.loads(data)
            t = CarTruth(car=int(d["car"]), tag=int(d["tag"]), t_ms=int(d["t_ms"]),
                         wall_ns=int(d["wall_ns"]), x=float(d["x"]), y=float(d["y"]),
                         theta=float(d["theta"]), v=float(d.get("v", 0.0)),
                         kappa=float(d.get("kappa", 0.0)), visible=bool(d.get("visible", True)),
                         speedup=float(d.get("speedup", 1.0)))
        except (ValueError, KeyError, TypeError):
            return None
        ok = all(math.isfinite(v) for v in (t.x, t.y, t.theta, t.v, t.kappa, t.speedup))
        return t if ok and t.speedup > 0 else None

    def at(self, wall_ns: int, max_extrapolation_s: float = STALE_S
           ) -> tuple[float, float, float, float, float]:
        """(x, y, theta, v, kappa) at the wall time ``wall_ns``: the arc driven since the
        sample, or at rest where the sample was when it is older than
        ``max_extrapolation_s`` (wall s)."""
        age = (wall_ns - self.wall_ns) / 1e9
        if age > max_extrapolation_s:
            return self.x, self.y, self.theta, 0.0, 0.0
        x, y, th = advance_pose(self.x, self.y, self.theta, self.v, self.kappa,
                                max(0.0, age) * self.speedup)
        return x, y, th, self.v, self.kappa


def parse_zenoh_url(url: str) -> tuple[str, str, list[str], list[str]]:
    """``zenoh://PREFIX?mode=..&connect=..&listen=..`` -> (prefix, mode, connect, listen);
    mode ``peer`` by default. ValueError names the URL."""
    if not url.startswith("zenoh://"):
        raise ValueError(f"{url}: expected zenoh://PREFIX?...")
    rest = url.split("://", 1)[1]
    prefix = rest.split("?", 1)[0].strip("/")
    if not prefix or any(c in prefix for c in "*$#?"):
        raise ValueError(f"{url}: a zenoh URL needs a plain key prefix, e.g. zenoh://testbed/car")
    q = {k: v[-1] for k, v in parse_qs(urlsplit(url).query).items()}
    mode = q.get("mode", "peer")
    if mode not in ("peer", "client"):
        raise ValueError(f"{url}: mode must be peer or client, got {mode!r}")
    listen = [e for e in q.get("listen", "").split(",") if e]
    connect = [e for e in q.get("connect", "").split(",") if e]
    return prefix, mode, connect, listen


def _session(mode: str, connect: list[str], listen: list[str]) -> Any:
    """A Zenoh session on 127.0.0.1 conventions (multicast scouting off); a peer with no
    endpoint listens on ``tcp/127.0.0.1:0``."""
    import zenoh

    if mode == "peer" and not listen and not connect:
        listen = ["tcp/127.0.0.1:0"]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps(listen if mode == "peer" else []))
    return zenoh.open(conf)


class TruthPublisher:
    """A car's side: publishes its :class:`CarTruth` on ``PREFIX/truth`` (``url`` is the car's
    own link URL, ``zenoh://PREFIX?...``) while a subscriber is matched, at most every
    ``period_s`` wall seconds. ``publish(now, make)`` is called from the emulator's main loop;
    ``make()`` reads the world (under the caller's lock) only when a sample is due. The
    session connects where the car's link connects or listens (the link's own session holds
    the listening port)."""

    def __init__(self, url: str, period_s: float = 1.0 / 60.0) -> None:
        import zenoh

        prefix, mode, connect, listen = parse_zenoh_url(url)
        self.key = f"{prefix}/{TRUTH_SUFFIX}"
        self.period_s = period_s
        self._session = _session(mode, listen + connect, [])
        self._pub = self._session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.BEST_EFFORT, express=True)
        self._next = 0.0
        self._matched = False
        self._next_match = 0.0
        self.published = 0

    def _is_matched(self) -> bool:
        st: Any = self._pub.matching_status     # bool in the stubs, MatchingStatus in 1.x
        return bool(getattr(st, "matching", st))

    def publish(self, now: float, make: Callable[[], CarTruth]) -> bool:
        """Publish ``make()`` if due at wall time ``now`` (``time.monotonic()``)."""
        if now >= self._next_match:          # the matching status costs a call: twice a second
            self._matched = self._is_matched()
            self._next_match = now + 0.5
        if not self._matched or now < self._next:
            return False
        self._next = max(self._next + self.period_s, now)
        self._pub.put(make().to_bytes())
        self.published += 1
        return True

    def close(self) -> None:
        try:
            self._pub.undeclare()
        finally:
            self._session.close()


@dataclass(frozen=True)
class CarView:
    """One car as the camera draws it at a capture: pose (cm, rad), speed (cm/s) and
    curvature (1/cm) for the rolling shutter and motion blur, its roof tag id."""

    x: float
    y: float
    theta: float
    tag: int
    v: float = 0.0
    kappa: float = 0.0


class SceneRenderer:
    """Frames with several cars on the one floor, through the public API of
    :class:`firmware_sim.camera.Camera`.

    One :class:`Camera` per roof-tag id, all with the same floor, model and seed: their
    backgrounds and the pixel noise of a time ``t`` are the same, byte for byte, so a frame
    rendered with car k alone differs from the empty frame of ``t`` only where car k is drawn.
    The frame with every car is the empty frame with, for each car, the pixels of its own
    frame (only its patch is drawn: :meth:`Camera.render_patch`) that differ from the empty
    one inside the car's image region (its body and roof tag
    projected at every pose of the exposure and the rolling shutter's readout, widened by the
    blur). Where two cars' blurred edges touch, the later car's pixels are kept (cars closer
    than ~10 cm are a collision anyway)."""

    def __init__(self, floor: Floor, testbed: Testbed, model: CameraModel | None = None,
                 seed: int = 0) -> None:
        self.floor = floor
        self.testbed = testbed
        self.model = model or CameraModel()
        self.seed = seed
        self._cams: dict[int, Camera] = {}
        self._lock = threading.Lock()
        self.base = self.camera(testbed.roof_tag.id)

    def camera(self, tag: int) -> Camera:
        """The camera drawing roof tag ``tag`` (made on first use from the first one,
        :meth:`Camera.with_roof_tag`: its background is shared, not built again)."""
        with self._lock:
            cam = self._cams.get(tag)
            if cam is None:
                if self._cams:
                    cam = next(iter(self._cams.values())).with_roof_tag(tag)
                else:
                    tb = replace(self.testbed,
                                 roof_tag=replace(self.testbed.roof_tag, id=int(tag)))
                    cam = Camera(self.floor, tb, self.model, self.seed)
                self._cams[tag] = cam
            return cam

    @property
    def size(self) -> tuple[int, int]:
        return self.base.size

    def car_region(self, car: CarView) -> tuple[int, int, int, int]:
        """The pixel box (x0, y0, x1, y1) that holds everything car ``car`` changes in the
        frame (clipped to it; may be empty)."""
        cam = self.base
        tb = self.testbed
        md = self.model
        span = md.rolling_shutter_s / 2 + md.exposure_s / 2 + 1e-3
        poses = [advance_pose(car.x, car.y, car.theta, car.v, car.kappa, dt)
                 for dt in ((-span, 0.0, span) if car.v else (0.0,))]
        half_len, hw = tb.car.length / 2, tb.car.half_width
        n_mod = cam.dictionary.markerSize + 2
        q = tb.roof_tag.size * (n_mod + 2) / n_mod / 2           # tag with its quiet zone
        pts = []
        for x, y, th in poses:
            c, s = math.cos(th), math.sin(th)
            for a, b, z in [(half_len, hw, BODY_HEIGHT), (-half_len, hw, BODY_HEIGHT),
                            (-half_len, -hw, BODY_HEIGHT), (half_len, -hw, BODY_HEIGHT),
                            (q, q, tb.roof_tag_height), (-q, q, tb.roof_tag_height),
                            (-q, -q, tb.roof_tag_height), (q, -q, tb.roof_tag_height)]:
                pts.append((x + a * c - b * s, y + a * s + b * c, z))
        px = cam.project(np.array(pts))
        m = math.ceil(3 * md.blur_sigma) + 8
        w, h = cam.size
        x0 = max(0, math.floor(px[:, 0].min()) - m)
        y0 = max(0, math.floor(px[:, 1].min()) - m)
        x1 = min(w, math.ceil(px[:, 0].max()) + m + 1)
        y1 = min(h, math.ceil(px[:, 1].max()) + m + 1)
        return x0, y0, max(x0, x1), max(y0, y1)

    def render(self, cars: Sequence[CarView], t: float) -> np.ndarray:
        """The gray frame (H, W) uint8 at time ``t`` (s; selects the pixel noise and the
        exposure wander) with every car of ``cars``."""
        if len(cars) == 1:
            c = cars[0]
            return self.camera(c.tag).render(c.x, c.y, c.theta, t, v=c.v, kappa=c.kappa)
        empty = self.base.render(0.0, 0.0, 0.0, t, tag_visible=False)
        frame = empty.copy()
        for c in cars:
            # the car's own frame differs from the empty one only inside its patch: only the
            # patch is drawn (Camera.render_patch), not the whole frame
            got = self.camera(c.tag).render_patch(c.x, c.y, c.theta, t, v=c.v, kappa=c.kappa)
            if got is None:
                continue
            px0, py0, px = got
            rx0, ry0, rx1, ry1 = self.car_region(c)
            x0, y0 = max(rx0, px0), max(ry0, py0)
            x1, y1 = min(rx1, px0 + px.shape[1]), min(ry1, py0 + px.shape[0])
            if x1 <= x0 or y1 <= y0:
                continue
            sub = px[y0 - py0:y1 - py0, x0 - px0:x1 - px0]
            np.copyto(frame[y0:y1, x0:x1], sub, where=sub != empty[y0:y1, x0:x1])
        return frame


class SceneCamera:
    """The ``firmware-sim camera`` process's body: the newest :class:`CarTruth` of every car
    on ``PREFIX/*/truth`` (``url``: ``zenoh://PREFIX?...``, PREFIX the cars' common base,
    e.g. ``testbed/car``), rendered into one frame per capture by a
    :class:`~firmware_sim.camserver.FrameSource` at ``fps`` with the model's latency and drops,
    served over HTTP (:class:`~firmware_sim.camserver.CameraServer`) and on
    ``PREFIX/camera`` (:class:`~firmware_sim.camserver.ZenohCamera`).

    ``t`` of a frame (its noise and ``t_ms`` stamp) is this process's own clock times
    ``speedup``; the poses are those of the capture's wall time. ``nice``: the rendering
    thread's niceness (:class:`~firmware_sim.camserver.FrameSource`; default 5, as the
    ground station's own camera thread, ``RealtimeOptions.camera_nice``): the camera is
    hardware of its own, and its emulation, the busiest process beside the ground station,
    must not preempt the ground station's command path on a machine with few cores."""

    def __init__(self, url: str, renderer: SceneRenderer, fps: float, port: int = 0,
                 speedup: float = 1.0, nice: int = 5) -> None:
        from firmware_sim.camserver import CameraServer, FrameSource, ZenohCamera

        prefix, mode, connect, listen = parse_zenoh_url(url)
        self.prefix = prefix
        self.renderer = renderer
        self.speedup = speedup
        self._lock = threading.Lock()
        self.cars: dict[int, CarTruth] = {}
        self.bad_samples = 0
        self.frames = 0
        self._t0 = time.monotonic()
        self._session = _session(mode, connect, listen)
        self._sub = self._session.declare_subscriber(f"{prefix}/*/{TRUTH_SUFFIX}",
                                                     self._on_truth)
        md = renderer.model
        self.source = FrameSource(self._render, fps, latency_ms=md.latency_ms,
                                  drop_rate=md.drop_rate, seed=renderer.seed, nice=nice)
        self._hidden: dict[int, float] = {}         # car id -> until (this camera's s)
        self.server = CameraServer(self.source, self.truth, self._place, port, fps=fps,
                                   actions={"occlude": self._occlude})
        self.zcam = ZenohCamera(self.source, prefix, connect=connect,
                                listen=listen if mode == "peer" else [], mode=mode)

    def _on_truth(self, sample: Any) -> None:
        t = CarTruth.from_bytes(sample.payload.to_bytes())
        with self._lock:
            if t is None:
                self.bad_samples += 1
                return
            old = self.cars.get(t.car)
            if old is None or t.wall_ns >= old.wall_ns:
                self.cars[t.car] = t

    def now(self) -> float:
        """This camera's clock, s: wall time since its start times ``speedup``."""
        return (time.monotonic() - self._t0) * self.speedup

    def _occlude(self, q: dict[str, str]) -> dict[str, Any]:
        """``POST /occlude?car=ID&s=S``: a hand over car ID's roof tag for S s of this
        camera's clock, from now (the car is left out of the frames, as with its emulator's
        ``--occlude``, but at a moment of the caller's choosing)."""
        try:
            car, s = int(q["car"]), float(q["s"])
        except (KeyError, ValueError):
            raise ValueError("/occlude needs car=ID and s=SECONDS") from None
        if not (math.isfinite(s) and 0.0 < s <= 3600.0):
            raise ValueError(f"/occlude: s={s} is not in (0, 3600]")
        t = self.now()
        with self._lock:
            self._hidden[car] = t + s
        return {"car": car, "occluded": [t, t + s]}

    def views(self, wall_ns: int) -> list[CarView]:
        """Every visible car as it is at the wall time ``wall_ns``, in car id order."""
        t = self.now()
        with self._lock:
            cars = sorted(self.cars.values(), key=lambda c: c.car)
            hidden = {k for k, until in self._hidden.items() if t < until}
        out = []
        for c in cars:
            if not c.visible or c.car in hidden:
                continue
            x, y, th, v, k = c.at(wall_ns)
            out.append(CarView(x, y, th, c.tag, v, k))
        return out

    def _render(self) -> tuple[int, bytes]:
        wall = time.time_ns()
        t = self.now()
        views = self.views(wall)
        r = self.renderer
        img = (r.render(views, t) if views else
               r.base.render(0.0, 0.0, 0.0, t, tag_visible=False))
        self.frames += 1
        return int(t * 1000.0), r.base.encode_jpeg(img)

    def truth(self) -> dict[str, Any]:
        """``GET /truth``: every car's newest sample and the camera's counters."""
        t = self.now()
        with self._lock:
            cars = [asdict(c) for c in sorted(self.cars.values(), key=lambda c: c.car)]
            hidden = sorted(k for k, until in self._hidden.items() if t < until)
        return {"t": t, "cars": cars, "occluded": hidden, "frames": self.frames,
                "dropped": self.source.dropped, "bad_samples": self.bad_samples}

    @staticmethod
    def _place(x: float, y: float, theta_deg: float) -> dict[str, Any]:
        raise ValueError("the shared camera cannot move a car: POST /place to the car's own "
                         "emulator (its HTTP line)")

    def close(self) -> None:
        self.zcam.close()
        self.server.close()
        self.source.stop()
        try:
            self._sub.undeclare()
        finally:
            self._session.close()
