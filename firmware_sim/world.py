"""The simulated testbed on a virtual clock: firmware + vehicle + floor sensor + camera +
faults + truth log, advanced in lockstep with :meth:`World.step`.

The ground station's side of the radio is :meth:`World.send_to_car` (bytes the ground station
transmits, entering the downlink at the current time) and :meth:`World.receive_from_car`
(frames that reached the ground station, each one whole stream frame or one datagram).
Camera frames are rendered on request (:meth:`World.frame`), at the current true pose.
"""

from __future__ import annotations

import json
import math
import random
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from firmware_sim.camera import Camera, CameraModel
from firmware_sim.cfirmware import CFirmware
from firmware_sim.config import Arena, Floor, Testbed
from firmware_sim.faults import FaultProfile, LinkInjector, StreamSplitter
from firmware_sim.firmware import Firmware, FirmwareSettings
from firmware_sim.sensor import FloorSensor, SensorParams, Window
from firmware_sim.vehicle import Vehicle, VehicleParams
from protocol.codec import DatagramDecoder, StreamDecoder
from protocol.messages import Mode

FIRMWARE_IMPLS = ("c", "python")
"""The firmware implementations the World can run: the C core that is flashed onto the car
(the default) and the Python executable specification."""


@dataclass(frozen=True)
class _Capture:
    n: int
    t_ms: int
    deliver_ms: float
    pose: tuple[float, float, float]
    v: float
    kappa: float
    visible: bool


@dataclass(frozen=True)
class WorldSettings:
    seed: int = 0
    datagram: bool = False                 # Zenoh-like link (one frame per datagram)
    key: bytes | None = None               # signing key (both directions)
    physics_dt_ms: int = 5
    firmware: FirmwareSettings | None = None   # None: from testbed.toml [car]
    vehicle: VehicleParams | None = None       # None: defaults with testbed.toml [car]
    sensor: SensorParams = field(default_factory=SensorParams)
    faults: FaultProfile = field(default_factory=FaultProfile)
    camera: bool = True
    camera_model: CameraModel | None = None
    battery_start_mv: int = 4100
    battery_drain_mv_per_min: float = 4.0
    keep_truth: bool = True                # keep truth records in memory (World.truth_records)
    random_boot_id: bool = False           # boot ids from OS entropy (the real-time emulator:
    #                                        a restarted process is a new boot); else seeded
    firmware_impl: str = "c"               # "c": the C core (firmware/) via ctypes; "python"

    def __post_init__(self) -> None:
        if self.firmware_impl not in FIRMWARE_IMPLS:
            raise ValueError(f"firmware_impl must be one of {', '.join(FIRMWARE_IMPLS)}, "
                             f"got {self.firmware_impl!r}")


class _TruthLog:
    def __init__(self, path: str | Path | IO[str] | None, keep: bool) -> None:
        self.records: list[dict[str, Any]] = []
        self.keep = keep
        self._own = False
        self._fh: IO[str] | None
        if path is None:
            self._fh = None
        elif isinstance(path, str | Path):
            self._fh = open(path, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())
            self._own = True
        else:
            self._fh = path
        self._n = 0

    def __call__(self, rec: dict[str, Any]) -> None:
        if self.keep:
            self.records.append(rec)
        if self._fh is not None:
            self._fh.write(json.dumps(rec, separators=(",", ":")) + "\n")
            self._n += 1
            if self._n % 200 == 0:
                self._fh.flush()

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            if self._own:
                self._fh.close()
            self._fh = None


class _Hal:
    """The car's hardware as the firmware sees it, backed by the simulated world."""

    def __init__(self, world: World) -> None:
        self.w = world
        self.collision_base = 0

    def read_adc(self, now_ms: int) -> int:
        return self.w._sample_adc(now_ms)

    def set_drive(self, speed: float, curvature: float) -> None:
        self.w.drive = (speed, curvature)

    def collision_count(self) -> int:
        return self.w.vehicle.collisions - self.collision_base

    def in_contact(self) -> bool:
        return self.w.vehicle.in_contact

    def battery_mv(self) -> int:
        w = self.w
        return int(w.settings.battery_start_mv
                   - w.settings.battery_drain_mv_per_min * w.t_ms / 60_000)


def _info_for(datagram: bool) -> Any:
    """A frame -> (seq, type name) reader for the log (no key: reads signed frames too)."""
    def info(data: bytes) -> tuple[int | None, str]:
        dec = DatagramDecoder(None, max_age_ms=None) if datagram else \
            StreamDecoder(None, max_age_ms=None)
        frames = dec.feed(data, 0)
        if frames:
            return frames[0].seq, type(frames[0].msg).__name__
        return None, "invalid"
    return info


class World:
    """The whole simulated testbed. Time ``t_ms`` starts at 0 and only moves in ``step``."""

    def __init__(self, arena: Arena, floor: Floor, testbed: Testbed,
                 start: tuple[float, float, float], settings: WorldSettings = WorldSettings(),
                 truth_log: str | Path | IO[str] | None = None) -> None:
        """``start``: (x cm, y cm, theta rad)."""
        self.arena = arena
        self.floor = floor
        self.testbed = testbed
        self.settings = settings
        s = settings
        car = testbed.car
        self.fw_settings = s.firmware or FirmwareSettings(
            min_turning_radius=car.min_turning_radius, max_speed=car.max_speed)
        vp = s.vehicle or VehicleParams.from_limits(car)
        self.t_ms = 0
        self.truth = _TruthLog(truth_log, s.keep_truth)
        self.truth_records = self.truth.records
        self._rng = np.random.default_rng(s.seed)
        self._boot_rng = random.Random(s.seed * 7919 + 1)
        self.vehicle = Vehicle(vp, arena, start, seed=s.seed + 1)
        self.sensor = FloorSensor(floor, s.sensor, s.faults.sensor, seed=s.seed + 2)
        self.camera: Camera | None = (Camera(floor, testbed, s.camera_model, seed=s.seed + 3)
                                      if s.camera else None)
        self.drive = (0.0, 0.0)
        self._hal = _Hal(self)
        info = _info_for(s.datagram)
        self.up = LinkInjector(s.faults.up, "up", np.random.default_rng(s.seed + 4), self.truth,
                               info, not s.datagram)
        self.down = LinkInjector(s.faults.down, "down", np.random.default_rng(s.seed + 5),
                                 self.truth, info, not s.datagram)
        self._splitter = StreamSplitter()
        self._to_ground: list[bytes] = []
        self._next_phys = 0
        self._down_until = -1          # restart: the car is off until this time
        self._restarts = sorted(s.faults.restarts, key=lambda r: r.at_s)
        self._restart_i = 0
        self.boot_count = 0
        self._in_blackout = False
        self._injected: list[Window] = []     # blackouts injected at run time (POST /fault)
        self._in_occlusion = False
        self.frames_rendered = 0
        # the camera's capture pipeline (CameraModel latency_ms, drop_rate): frames are taken
        # every 1/fps s and reach the ground station latency later, if at all
        self._cam_rng = random.Random(s.seed * 104729 + 3)
        cm = self.camera.model if self.camera is not None else None
        self.camera_delayed = cm is not None and (cm.latency_ms[1] > 0 or cm.drop_rate > 0)
        self._cam_period_ms = 1000.0 / testbed.camera.fps
        self._next_capture = 0.0
        self._captures: deque[_Capture] = deque()
        self.frames_captured = 0
        self.frames_dropped = 0
        self.truth({"t_ms": 0, "type": "start", "arena": arena.name,
                    "start": [start[0], start[1], math.degrees(start[2])], "seed": s.seed,
                    "datagram": s.datagram, "signed": s.key is not None,
                    "firmware": s.firmware_impl,
                    "faults": s.faults.describe(),
                    "vehicle": {k: getattr(vp, k) for k in vp.__dataclass_fields__},
                    "sensor": {k: getattr(s.sensor, k) for k in s.sensor.__dataclass_fields__}})
        self.firmware = self._boot()

    # --------------------------------------------------------------------------- car
    def _boot(self) -> Firmware | CFirmware:
        # a new random boot_id, never the previous one: every signature of the old boot fails
        old = self.firmware.boot_id if self.boot_count else None
        boot_id = old
        while boot_id == old:
            boot_id = (random.SystemRandom().getrandbits(32) if self.settings.random_boot_id
                       else self._boot_rng.getrandbits(32))
        assert boot_id is not None
        self._hal.collision_base = self.vehicle.collisions
        impl = CFirmware if self.settings.firmware_impl == "c" else Firmware
        fw = impl(self.fw_settings, self._hal, boot_id, self.settings.key,
                  self.settings.datagram, timestamp_base_ms=self.boot_count << 32,
                  boot_ms=self.t_ms)
        self.boot_count += 1
        self.truth({"t_ms": self.t_ms, "type": "boot", "boot_id": boot_id,
                    "boot": self.boot_count})
        return fw

    def _sample_adc(self, now_ms: int) -> int:
        x, y, th = self.vehicle.pose
        fwd, left = self.testbed.car.sensor_offset
        sx = x + fwd * math.cos(th) - left * math.sin(th)
        sy = y + fwd * math.sin(th) + left * math.cos(th)
        r = self.sensor.read(sx, sy, now_ms / 1000.0)
        rec: dict[str, Any] = {"t_ms": now_ms, "type": "adc",
                               "car_t_ms": now_ms - self.firmware.boot_ms,
                               "x": round(x, 4), "y": round(y, 4),
                               "theta_deg": round(math.degrees(th), 3),
                               "gray": round(r.gray, 3), "adc_true": round(r.adc_true, 3),
                               "adc": r.adc}
        if fwd or left:
            rec["sx"], rec["sy"] = round(sx, 4), round(sy, 4)
        if r.fault:
            rec["fault"] = r.fault
        self.truth(rec)
        return r.adc

    def _blackout(self, t_ms: float) -> bool:
        t = t_ms / 1000.0
        return any(w.contains(t) for w in self.settings.faults.blackouts) or \
            any(w.contains(t) for w in self._injected)

    def inject_blackout(self, duration_s: float) -> tuple[float, float]:
        """A radio blackout from now for ``duration_s`` s of emulator time (the run-time
        counterpart of ``--blackout``, for tests and users that need it at a moment of the
        mission rather than at a fixed time); returns the window (start_s, end_s)."""
        if not (math.isfinite(duration_s) and 0.0 < duration_s <= 3600.0):
            raise ValueError(f"blackout duration {duration_s} s is not in (0, 3600]")
        t = self.t_ms / 1000.0
        w = Window(t, t + float(duration_s))
        self._injected.append(w)
        self._check_windows()
        return w.start_s, w.end_s

    def occluded(self, t_ms: float | None = None) -> bool:
        t = (self.t_ms if t_ms is None else t_ms) / 1000.0
        return any(w.contains(t) for w in self.settings.faults.occlusions)

    @property
    def car_on(self) -> bool:
        return self.t_ms >= self._down_until

    # -------------------------------------------------------------------- ground side
    def send_to_car(self, data: bytes) -> None:
        """Bytes the ground station transmits now (stream chunk, or one datagram)."""
        if not data:
            return
        if self.settings.datagram:
            frames = [bytes(data)]
        elif not self.settings.faults.down.active and not self.settings.faults.blackouts \
                and not self._injected \
                and not self.settings.faults.restarts:
            if self.car_on:
                self.firmware.receive(bytes(data), self.t_ms)
                self._collect()
            return
        else:
            frames = self._splitter.feed(bytes(data))
        for f in frames:
            if not self.car_on:
                self.down.drop(f, self.t_ms, "restart")
            else:
                self.down.push(f, self.t_ms, self._blackout(self.t_ms))
        self._deliver_down()

    def receive_from_car(self) -> list[bytes]:
        """Frames that reached the ground station since the last call (in arrival order)."""
        out, self._to_ground = self._to_ground, []
        return out

    def read_from_car(self) -> bytes:
        """Like :meth:`receive_from_car`, concatenated (a stream link)."""
        return b"".join(self.receive_from_car())

    # ------------------------------------------------------------------------ clock
    def _deliver_down(self) -> None:
        for f in self.down.due(self.t_ms):
            if self.car_on:
                self.firmware.receive(f, self.t_ms)
            else:
                self.down.drop(f, self.t_ms, "restart")
        self._collect()

    def _collect(self) -> None:
        fw = self.firmware
        for fr in fw.take_output():
            self.up.push(fr.data, self.t_ms, self._blackout(self.t_ms))
        for ex in fw.executed:
            self.truth({"t_ms": ex.t_ms, "type": "command", "id": ex.command_id,
                        "session": ex.session_id,
                        "curvature_req": ex.curvature_req, "speed_req": ex.speed_req,
                        "curvature": ex.curvature, "speed": ex.speed})
        fw.executed.clear()
        for rf in fw.refused:
            self.truth({"t_ms": rf.t_ms, "type": "refused", "session": rf.session_id,
                        "owner": rf.owner, "id": rf.command_id})
        fw.refused.clear()
        for t, mode, why in fw.mode_changes:
            self.truth({"t_ms": t, "type": "mode", "mode": mode.name, "why": why})
        fw.mode_changes.clear()
        self._to_ground.extend(self.up.due(self.t_ms))

    def _check_windows(self) -> None:
        b = self._blackout(self.t_ms)
        if b != self._in_blackout:
            self._in_blackout = b
            self.truth({"t_ms": self.t_ms, "type": "blackout", "on": b})
        o = self.occluded()
        if o != self._in_occlusion:
            self._in_occlusion = o
            self.truth({"t_ms": self.t_ms, "type": "occlusion", "on": o})

    def step(self, dt_ms: int) -> None:
        """Advance the world by ``dt_ms`` ms of virtual time."""
        if dt_ms < 0:
            raise ValueError("dt_ms must be >= 0")
        target = self.t_ms + int(dt_ms)
        pdt = self.settings.physics_dt_ms
        while True:
            nxt = min(target, self._next_phys)
            if self.car_on:
                nxt = min(nxt, self.firmware.next_deadline_ms())
            else:
                nxt = min(nxt, self._down_until)
            if self._restart_i < len(self._restarts):
                nxt = min(nxt, round(self._restarts[self._restart_i].at_s * 1000))
            rel = min(self.up.next_release_ms(), self.down.next_release_ms())
            if rel < math.inf:
                nxt = min(nxt, math.ceil(rel))
            self.t_ms = max(self.t_ms, int(nxt))
            self._check_windows()
            # everything that happens at t_ms (restart, boot, radio, firmware timer) comes
            # first, then the body is integrated over [t_ms, t_ms + dt] under the drive set
            # now: a drive cut (watchdog, e-stop) acts in the same tick, as a motor driver's
            # enable line does, and an ADC sample at t_ms reads the pose at t_ms.
            if (self._restart_i < len(self._restarts)
                    and self.t_ms >= round(self._restarts[self._restart_i].at_s * 1000)):
                r = self._restarts[self._restart_i]
                self._restart_i += 1
                self.drive = (0.0, 0.0)
                self._down_until = self.t_ms + round(r.down_s * 1000)
                self.truth({"t_ms": self.t_ms, "type": "restart", "down_ms":
                            round(r.down_s * 1000)})
            if self._down_until >= 0 and self.t_ms >= self._down_until:
                self._down_until = -1
                self.firmware = self._boot()
            self._deliver_down()
            if self.car_on and (self.firmware.next_deadline_ms() <= self.t_ms
                                or self._hal.collision_count() != self.firmware.collisions_seen):
                self.firmware.tick(self.t_ms)
                self._collect()
            if self.t_ms >= self._next_phys:
                hit = self.vehicle.step(pdt / 1000.0, *self.drive)
                self._next_phys += pdt
                self._capture()
                if hit is not None:
                    x, y, th = self.vehicle.pose
                    self.truth({"t_ms": self.t_ms, "type": "collision", "with": hit,
                                "x": round(x, 4), "y": round(y, 4),
                                "theta_deg": round(math.degrees(th), 3),
                                "count": self.vehicle.collisions})
                    if self.car_on:      # the bumper's interrupt: a Status at once
                        self.firmware.tick(self.t_ms)
                        self._collect()
            self._to_ground.extend(self.up.due(self.t_ms))
            if self.t_ms >= target:
                break
        if self.t_ms // 1000 != (self.t_ms - int(dt_ms)) // 1000:
            self.truth.flush()

    # ----------------------------------------------------------------------- camera
    def _capture(self) -> None:
        """Take the frames due by now (delayed camera only): pose, speed and curvature now,
        a delivery time latency later, or dropped."""
        if not self.camera_delayed or self.t_ms < self._next_capture:
            return
        assert self.camera is not None
        m = self.camera.model
        while self._next_capture <= self.t_ms:
            self._next_capture += self._cam_period_ms
        n = self.frames_captured
        self.frames_captured += 1
        if self._cam_rng.random() < m.drop_rate:
            self.frames_dropped += 1
            return
        lat = self._cam_rng.uniform(*m.latency_ms)
        st = self.vehicle.state
        self._captures.append(_Capture(n, self.t_ms, self.t_ms + lat, self.vehicle.pose,
                                       st.v, st.kappa, not self.occluded()))
        while len(self._captures) > 64:
            self._captures.popleft()

    def next_frame_ms(self, t_ms: int) -> int | None:
        """The capture time (ms) of the frame :meth:`camera_frame` would hand out if the world
        stood at ``t_ms`` now (a guess of what comes next, for :meth:`Camera.prefill`; a frame
        captured later than now with the delayed camera cannot have arrived within its
        latency, so only the frames captured already count). None: no camera, or nothing."""
        if self.camera is None:
            return None
        if not self.camera_delayed:
            return int(t_ms)
        ready = [c.t_ms for c in self._captures if c.deliver_ms <= t_ms]
        return max(ready) if ready else None

    def camera_frame(self, color: bool = False, out: np.ndarray | None = None
                     ) -> tuple[np.ndarray, int, int] | None:
        """The newest frame that has reached the ground station by now and was not handed
        out yet, as (image, capture time ms, frame number); older undelivered ones are
        skipped (a live source keeps only the newest). Without latency or drops: the frame
        now. None when nothing new has arrived. ``out``: the (H, W) uint8 buffer to render
        into (see :meth:`Camera.render`)."""
        if not self.camera_delayed:
            n = self.frames_rendered
            return self.frame(color, out=out), self.t_ms, n
        assert self.camera is not None
        ready = [c for c in self._captures if c.deliver_ms <= self.t_ms]
        if not ready:
            return None
        cap = max(ready, key=lambda c: c.t_ms)
        while self._captures and self._captures[0].t_ms <= cap.t_ms:
            self._captures.popleft()
        x, y, th = cap.pose
        self.frames_rendered += 1
        self.truth({"t_ms": cap.t_ms, "type": "frame", "x": round(x, 4), "y": round(y, 4),
                    "theta_deg": round(math.degrees(th), 3), "tag_visible": cap.visible,
                    "n": cap.n, "delivered_ms": self.t_ms})
        img = self.camera.render(x, y, th, cap.t_ms / 1000.0, tag_visible=cap.visible,
                                 color=color, v=cap.v, kappa=cap.kappa, out=out)
        return img, cap.t_ms, cap.n

    def frame(self, color: bool = False, out: np.ndarray | None = None) -> np.ndarray:
        """The overhead camera's frame at the current time and true pose (rendered into
        ``out`` if given, see :meth:`Camera.render`)."""
        if self.camera is None:
            raise RuntimeError("this world has no camera (WorldSettings.camera=False)")
        x, y, th = self.vehicle.pose
        vis = not self.occluded()
        self.frames_rendered += 1
        self.truth({"t_ms": self.t_ms, "type": "frame", "x": round(x, 4), "y": round(y, 4),
                    "theta_deg": round(math.degrees(th), 3), "tag_visible": vis})
        st = self.vehicle.state
        return self.camera.render(x, y, th, self.t_ms / 1000.0, tag_visible=vis, color=color,
                                  v=st.v, kappa=st.kappa, out=out)

    def frame_jpeg(self) -> bytes:
        assert self.camera is not None
        return self.camera.encode_jpeg(self.frame())

    # ------------------------------------------------------------------------ truth
    def pose(self) -> tuple[float, float, float]:
        """True (x cm, y cm, theta rad)."""
        return self.vehicle.pose

    def truth_now(self) -> dict[str, Any]:
        x, y, th = self.vehicle.pose
        fw = self.firmware
        return {"t_ms": self.t_ms, "x": x, "y": y, "theta_deg": math.degrees(th),
                "v": self.vehicle.state.v, "kappa": self.vehicle.state.kappa,
                "mode": fw.mode.name if self.car_on else "OFF", "collisions":
                self.vehicle.collisions, "in_contact": self.vehicle.in_contact,
                "drive": list(self.drive), "boot_id": fw.boot_id,
                "dropped_up": self.up.dropped, "dropped_down": self.down.dropped,
                "corrupted_up": self.up.corrupted, "corrupted_down": self.down.corrupted}

    def place(self, x: float, y: float, theta: float) -> None:
        """Teleport the car (the user's hand), at rest; theta in rad. ValueError (nothing
        changes) if the car there would overlap a wall or an obstacle."""
        if not all(math.isfinite(v) for v in (x, y, theta)):
            raise ValueError(f"place: pose ({x}, {y}, {theta}) is not finite")
        hit = self.vehicle.collider.hits(x, y, theta)
        if hit is not None:
            raise ValueError(f"place: the car at ({x:g}, {y:g}, {math.degrees(theta):g} deg) "
                             f"would overlap the {hit}")
        self.vehicle.place(x, y, theta)
        self.truth({"t_ms": self.t_ms, "type": "place", "x": x, "y": y,
                    "theta_deg": math.degrees(theta)})

    @property
    def mode(self) -> Mode:
        return self.firmware.mode

    def close(self) -> None:
        self.truth({"t_ms": self.t_ms, "type": "end", **{k: v for k, v in
                                                          self.truth_now().items()
                                                          if k != "t_ms"}})
        self.truth.close()


def make_world(arena_toml: str | Path, floor_toml: str | Path,
               start: tuple[float, float, float], settings: WorldSettings | None = None,
               testbed_toml: str | Path | None = None,
               truth_log: str | Path | IO[str] | None = None) -> World:
    """A world from the data files; ``start`` is (x cm, y cm, theta DEGREES) as on the CLI."""
    from firmware_sim.config import DEFAULT_TESTBED, load_arena, load_floor, load_testbed

    tb = load_testbed(testbed_toml or DEFAULT_TESTBED)
    return World(load_arena(arena_toml), load_floor(floor_toml), tb,
                 (start[0], start[1], math.radians(start[2])), settings or WorldSettings(),
                 truth_log)
