"""A team of emulated cars on one Zenoh network (issue 19): a router process
(``python -m protocol router``), one ``firmware-sim`` process per car, each a client of the
router on its own key prefix ``PREFIX/<car id>`` (car ids 1..N), and one camera that sees
them all (``firmware-sim camera``: car ``i`` wears roof tag ``first_tag + i``; its frames on
``PREFIX/camera``), or, with ``first_tag=None``, each car with its own camera.

Used by ``groundstation demo --cars N`` and the team benchmark; the tests start the same
processes by hand (so that they can kill one or restart the router).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from groundstation.sim.emuproc import EmulatorProcess, free_port

__all__ = ["Fleet", "RouterProcess", "camera_args"]


@dataclass
class RouterProcess:
    """``python -m protocol router --listen tcp/127.0.0.1:PORT`` (port 0: a free one)."""

    port: int = 0
    proc: subprocess.Popen[str] | None = None

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start(self) -> RouterProcess:
        if not self.port:
            self.port = free_port()
        self.proc = subprocess.Popen([sys.executable, "-m", "protocol", "router", "--listen",
                                      self.endpoint], stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        try:
            ok = bool(json.loads(line).get("ready"))
        except ValueError:
            ok = False
        if not ok:
            self.stop()
            raise RuntimeError(f"the Zenoh router did not start: {line.strip()!r}")
        return self

    def stop(self) -> None:
        p = self.proc
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if p.stdout is not None:
            p.stdout.close()


#: the options of the cars' common ``args`` that the shared camera takes too (with a value)
CAMERA_OPTIONS = ("--floor", "--testbed", "--speedup", "--camera-model", "--camera-fps",
                  "--cover-marker")


def camera_args(args: Sequence[str]) -> list[str]:
    """The options of ``args`` (the cars' common ones) that ``firmware-sim camera`` takes."""
    out: list[str] = []
    it = iter(args)
    for a in it:
        name, eq, _ = a.partition("=")
        if name in CAMERA_OPTIONS:
            out += [a] if eq else [a, next(it, "")]
    return out


@dataclass
class Fleet:
    """A router, one emulator per car and the camera that sees them all. ``args`` are the
    emulators' common options (``--arena``, ``--floor``, ...); ``starts`` (x cm, y cm, theta
    DEGREES) one per car; ``truth_dir``: each car's truth log ``truth-car<id>.jsonl`` there.
    ``first_tag``: car ``i`` (id ``i + 1``) wears roof tag ``first_tag + i`` (``tags``) and
    ``camera`` is the shared camera's Zenoh URL for the ground station; None: each car has
    its own camera showing testbed.toml's roof tag (``cameras``)."""

    args: Sequence[str]
    starts: Sequence[tuple[float, float, float]]
    prefix: str = "testbed/car"
    truth_dir: Path | None = None
    seed: int = 0
    first_tag: int | None = None
    router: RouterProcess = field(default_factory=RouterProcess)
    cars: list[EmulatorProcess] = field(default_factory=list)
    camera_proc: EmulatorProcess | None = None

    def url(self, car_id: int) -> str:
        return (f"zenoh://{self.prefix}/{car_id}?mode=client&connect="
                f"{self.router.endpoint}")

    def start(self, stderr: IO[str] | int | None = None) -> Fleet:
        self.router.start()
        try:
            for i, (x, y, th) in enumerate(self.starts):
                self.start_car(i, x, y, th, stderr)
            if self.first_tag is not None:
                self.start_camera(stderr)
        except BaseException:
            self.stop()
            raise
        return self

    def car_args(self, i: int, x: float, y: float, th: float) -> list[str]:
        """The options of car ``i`` (id ``i + 1``) at (x, y, th DEGREES)."""
        car_id = i + 1
        extra = ["--start", f"{x},{y},{th}", "--car-id", str(car_id),
                 "--seed", str(self.seed * 101 + car_id)]
        if self.first_tag is not None:
            extra += ["--no-camera", "--roof-tag", str(self.first_tag + i)]
        if self.truth_dir is not None:
            extra += ["--truth-log", str(self.truth_dir / f"truth-car{car_id}.jsonl")]
        return [*self.args, *extra]

    def start_car(self, i: int, x: float, y: float, th: float,
                  stderr: IO[str] | int | None = None) -> EmulatorProcess:
        emu = EmulatorProcess(self.url(i + 1), self.car_args(i, x, y, th))
        emu.start(stderr=stderr)
        emu.ground_link = self.url(i + 1)
        self.cars.append(emu)
        return emu

    def start_camera(self, stderr: IO[str] | int | None = None) -> EmulatorProcess:
        """``firmware-sim camera`` on ``PREFIX`` (a client of the router)."""
        cam = EmulatorProcess(f"zenoh://{self.prefix}?mode=client&connect="
                              f"{self.router.endpoint}",
                              [*camera_args(self.args), "--seed", str(self.seed)],
                              subcommand=("camera",))
        self.camera_proc = cam
        cam.start(stderr=stderr)
        return cam

    @property
    def links(self) -> list[str]:
        return [e.ground_link for e in self.cars]

    @property
    def cameras(self) -> list[str]:
        """Each car's own camera (``first_tag=None``), or the one shared camera's URL."""
        if self.first_tag is not None:
            return [self.camera]
        return [e.camera_url for e in self.cars]

    @property
    def camera(self) -> str:
        """The shared camera's frames on ``PREFIX/camera``, for the ground station."""
        return f"zenoh://{self.prefix}/camera?mode=client&connect={self.router.endpoint}"

    @property
    def tags(self) -> list[int] | None:
        """Car ``i``'s roof tag, with the shared camera."""
        if self.first_tag is None:
            return None
        return [self.first_tag + i for i in range(len(self.starts))]

    def stop(self) -> None:
        for e in self.cars:
            e.stop()
        if self.camera_proc is not None:
            self.camera_proc.stop()
        self.router.stop()

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
