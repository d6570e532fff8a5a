"""The emulated car as a real-time process: the World's virtual clock follows the wall clock
(times ``speedup``), the radio is a real transport (pty, TCP socket, Zenoh), the camera is
served over HTTP (and Zenoh)."""

from __future__ import annotations

import contextlib
import math
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass
from typing import IO, Any
from urllib.parse import parse_qs, urlsplit

from firmware_sim.camserver import CameraServer, FrameSource, ZenohCamera
from firmware_sim.scene import CarTruth, TruthPublisher
from firmware_sim.world import World
from protocol.errors import LinkLost
from protocol.transports import Transport, open_transport


@dataclass(frozen=True)
class RealtimeOptions:
    link: str
    speedup: float = 1.0
    camera: bool = True
    camera_port: int = 0
    camera_fps: float = 30.0
    tick_s: float = 0.005            # wall period of the main loop
    duration_s: float | None = None  # wall seconds, then exit 0


def link_url(link: str) -> str:
    """CLI ``--link`` -> transport URL for the car's side: ``pty`` -> ``pty://``,
    ``socket://HOST:PORT`` -> listening socket; everything else unchanged."""
    if link in ("pty", "pty://"):
        return "pty://"
    if link.startswith("socket://"):
        q = parse_qs(urlsplit(link).query)
        if "listen" not in q:
            return link + ("&" if "?" in link else "?") + "listen=1"
    return link


def _zenoh_endpoints(url: str) -> tuple[str, list[str], list[str]]:
    rest = url.split("://", 1)[1]
    prefix = rest.split("?", 1)[0].strip("/")
    q = {k: v[-1] for k, v in parse_qs(urlsplit(url).query).items()}
    listen = [e for e in q.get("listen", "").split(",") if e]
    connect = [e for e in q.get("connect", "").split(",") if e]
    return prefix, listen, connect


class Realtime:
    def __init__(self, world: World, opts: RealtimeOptions, out: IO[str] = sys.stdout) -> None:
        self.world = world
        world.camera_delayed = False     # the FrameSource delays and drops frames instead
        self._views: list[Any] | None = None
        self.opts = opts
        self.out = out
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.inbox: queue.Queue[bytes] = queue.Queue()
        self.transport: Transport | None = None
        self.camserver: CameraServer | None = None
        self.zcam: ZenohCamera | None = None
        self.source: FrameSource | None = None
        self.truthpub: TruthPublisher | None = None
        self.t0 = 0.0
        self.link_lost = 0

    # ----------------------------------------------------------------- threads
    def _reader(self) -> None:
        tr = self.transport
        assert tr is not None
        while not self.stop.is_set():
            try:
                data = tr.read(0.1)
            except LinkLost:
                self.link_lost += 1
                time.sleep(0.05)
                continue
            except Exception:
                if self.stop.is_set():
                    return
                raise
            if data:
                self.inbox.put(data)

    def _render(self) -> tuple[int, bytes]:
        w = self.world
        assert w.camera is not None
        with self.lock:
            t_ms = w.t_ms
            x, y, th = w.vehicle.pose
            vis = not w.occluded()
            w.truth({"t_ms": t_ms, "type": "frame", "x": round(x, 4), "y": round(y, 4),
                     "theta_deg": round(math.degrees(th), 3), "tag_visible": vis})
            v, kappa = w.vehicle.state.v, w.vehicle.state.kappa
        img = w.camera.render(x, y, th, t_ms / 1000.0, tag_visible=vis, v=v, kappa=kappa)
        return t_ms, w.camera.encode_jpeg(img)

    def _charuco(self, view: int) -> bytes:
        """The calibration board at pose ``view`` of the camera's sequence (JPEG)."""
        cam = self.world.camera
        assert cam is not None
        if self._views is None:
            self._views = cam.charuco_views(40)
        rv, tv = self._views[view % len(self._views)]
        return cam.encode_jpeg(cam.render_charuco(rv, tv, view * 0.1))

    def _car_truth(self) -> CarTruth:
        """The car's state for the shared camera (call under ``lock``)."""
        w = self.world
        st = w.vehicle.state
        return CarTruth(car=w.fw_settings.car_id, tag=w.testbed.roof_tag.id, t_ms=w.t_ms,
                        wall_ns=time.time_ns(), x=st.x, y=st.y, theta=st.theta, v=st.v,
                        kappa=st.kappa, visible=not w.occluded(), speedup=self.opts.speedup)

    def _truth(self) -> dict[str, Any]:
        with self.lock:
            return self.world.truth_now()

    def _place(self, x: float, y: float, theta_deg: float) -> dict[str, Any]:
        with self.lock:
            self.world.place(x, y, math.radians(theta_deg))
            return self.world.truth_now()

    def _fault(self, blackout_s: float) -> dict[str, Any]:
        with self.lock:
            a, b = self.world.inject_blackout(blackout_s)
            return {"blackout": [a, b], **self.world.truth_now()}

    # -------------------------------------------------------------------- setup
    def _print(self, line: str) -> None:
        self.out.write(line + "\n")
        self.out.flush()

    def start(self) -> None:
        url = link_url(self.opts.link)
        tr = open_transport(url, role="car")
        self.transport = tr
        if hasattr(tr, "slave_path"):
            os.set_blocking(tr.master_fd, False)   # type: ignore[attr-defined]
            self._print(f"PTY {tr.slave_path}")
        elif hasattr(tr, "address"):
            host, port = tr.address
            self._print(f"SOCKET {host}:{port}")
        elif url.startswith("zenoh://"):
            self._print(f"ZENOH {_zenoh_endpoints(url)[0]}")
        else:
            self._print(f"LINK {url}")
        cam = self.world.camera
        if self.opts.camera and cam is not None:
            self.source = FrameSource(self._render, self.opts.camera_fps,
                                      latency_ms=cam.model.latency_ms,
                                      drop_rate=cam.model.drop_rate, seed=cam.seed)
        self.camserver = CameraServer(self.source, self._truth, self._place,
                                      self.opts.camera_port,
                                      charuco=self._charuco if self.source is not None
                                      else None, fps=self.opts.camera_fps,
                                      blackout=self._fault)
        if self.source is not None:
            self._print(f"CAMERA {self.camserver.url}")
            if url.startswith("zenoh://"):
                prefix, listen, connect = _zenoh_endpoints(url)
                self.zcam = ZenohCamera(self.source, prefix, connect=listen + connect,
                                        listen=[])
                self._print(f"CAMERA-ZENOH {self.zcam.key}")
        if url.startswith("zenoh://"):
            # where the car is, for a camera that sees every car (firmware_sim.scene)
            self.truthpub = TruthPublisher(url)
            self._print(f"TRUTH-ZENOH {self.truthpub.key}")
        self._print(f"HTTP {self.camserver.base}")
        threading.Thread(target=self._reader, name="radio-rx", daemon=True).start()
        self.t0 = time.monotonic()
        self._print("READY")

    def _write(self, frames: list[bytes]) -> None:
        tr = self.transport
        if not frames or tr is None:
            return
        try:
            if tr.datagram:
                for f in frames:
                    tr.write(f)
            else:
                tr.write(b"".join(frames))
        except LinkLost:
            self.link_lost += 1        # nobody listens: the radio's frames are lost

    def run(self) -> None:
        """The main loop, until ``stop`` is set or ``duration_s`` has passed."""
        opts = self.opts
        w = self.world
        pending: list[bytes] = []
        while not self.stop.is_set():
            elapsed = time.monotonic() - self.t0
            if opts.duration_s is not None and elapsed >= opts.duration_s:
                break
            now_v = int(elapsed * 1000.0 * opts.speedup)
            while True:
                try:
                    pending.append(self.inbox.get_nowait())
                except queue.Empty:
                    break
            with self.lock:
                if now_v > w.t_ms:
                    w.step(now_v - w.t_ms)
                for d in pending:
                    w.send_to_car(d)
                pending.clear()
                out = w.receive_from_car()
                if self.truthpub is not None:
                    self.truthpub.publish(time.monotonic(), self._car_truth)
            self._write(out)
            with contextlib.suppress(queue.Empty):
                pending.append(self.inbox.get(timeout=opts.tick_s))

    def close(self) -> None:
        self.stop.set()
        with self.lock:
            self.world.drive = (0.0, 0.0)
        if self.zcam is not None:
            self.zcam.close()
        if self.truthpub is not None:
            self.truthpub.close()
        if self.camserver is not None:
            self.camserver.close()
        if self.source is not None:
            self.source.stop()
        with self.lock:
            self.world.close()
        if self.transport is not None:
            self.transport.close()
