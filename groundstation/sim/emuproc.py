"""``firmware-sim`` as a separate real-time process (for ``demo`` and the end-to-end tests).

Starts the emulator with a link (``pty`` or Zenoh on 127.0.0.1 with scouting off) and its
simulated camera (MJPEG over HTTP), and synchronizes on the lines it prints
(``PTY /dev/pts/N`` / ``ZENOH PREFIX``, ``CAMERA http://...``, ``READY``) to learn the URLs the
ground station connects to.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import IO

from groundstation.sim.lockstep import firmware_sim_command

__all__ = ["EmulatorProcess", "free_port"]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class EmulatorProcess:
    """A running ``firmware-sim --link ...``; use as a context manager.

    ``link`` is ``"pty"`` or ``"zenoh"``; ``args`` the emulator's other options;
    ``subcommand`` goes before them (``("camera",)``: ``firmware-sim camera``, the camera that
    sees every car). After :meth:`start`: ``ground_link`` (the URL the ground station opens),
    ``camera_url``.
    """

    link: str
    args: Sequence[str]
    prefix: str = "testbed/car"
    port: int = 0
    proc: subprocess.Popen[str] | None = None
    ground_link: str = ""
    camera_url: str = ""
    lines: list[str] = field(default_factory=list)
    subcommand: Sequence[str] = ()
    _stderr: IO[str] | None = None
    _ready: threading.Event = field(default_factory=threading.Event)

    def car_link(self) -> str:
        if self.link == "pty":
            return "pty"
        if self.link == "zenoh":
            if not self.port:
                self.port = free_port()
            return f"zenoh://{self.prefix}?mode=peer&listen=tcp/127.0.0.1:{self.port}"
        return self.link

    def start(self, timeout_s: float = 60.0, stderr: IO[str] | int | None = None
              ) -> EmulatorProcess:
        cmd = [*firmware_sim_command(), *self.subcommand, "--link", self.car_link(), "--exit-with-parent",
               *self.args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr,
                                     text=True, bufsize=1, start_new_session=True)
        threading.Thread(target=self._read, name="firmware-sim-stdout", daemon=True).start()
        if not self._ready.wait(timeout_s) or not self.ground_link:
            self.stop()
            raise RuntimeError("firmware-sim did not get ready: " + " | ".join(self.lines[-5:]))
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.strip()
            self.lines.append(line)
            if line.startswith("PTY "):
                self.ground_link = line.split(None, 1)[1]
            elif line.startswith("ZENOH "):
                prefix = line.split(None, 1)[1]
                self.ground_link = (f"zenoh://{prefix}?mode=peer&connect=tcp/127.0.0.1:"
                                    f"{self.port}")
            elif line.startswith("CAMERA "):
                self.camera_url = line.split(None, 1)[1]
            elif line.startswith("LINK ") and not self.ground_link:
                self.ground_link = line.split(None, 1)[1]
            elif line == "READY":
                self._ready.set()
        self._ready.set()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (the emulator then writes its truth log's end), SIGKILL after a timeout."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        if p.stdout is not None:
            p.stdout.close()
        return p.returncode

    def kill(self) -> None:
        """SIGKILL, as a crash."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
