"""A team of emulated cars on one Zenoh network (issue 19): a router process
(``python -m protocol router``) and one ``firmware-sim`` process per car, each a client of the
router on its own key prefix ``PREFIX/<car id>`` (car ids 1..N) with its own camera.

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

__all__ = ["Fleet", "RouterProcess"]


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


@dataclass
class Fleet:
    """A router and one emulator per car. ``args`` are the emulators' common options
    (``--arena``, ``--floor``, ...); ``starts`` (x cm, y cm, theta DEGREES) one per car;
    ``truth_dir``: each car's truth log ``truth-car<id>.jsonl`` there."""

    args: Sequence[str]
    starts: Sequence[tuple[float, float, float]]
    prefix: str = "testbed/car"
    truth_dir: Path | None = None
    seed: int = 0
    router: RouterProcess = field(default_factory=RouterProcess)
    cars: list[EmulatorProcess] = field(default_factory=list)

    def url(self, car_id: int) -> str:
        return (f"zenoh://{self.prefix}/{car_id}?mode=client&connect="
                f"{self.router.endpoint}")

    def start(self, stderr: IO[str] | int | None = None) -> Fleet:
        self.router.start()
        try:
            for i, (x, y, th) in enumerate(self.starts):
                car_id = i + 1
                extra = ["--start", f"{x},{y},{th}", "--car-id", str(car_id),
                         "--seed", str(self.seed * 101 + car_id)]
                if self.truth_dir is not None:
                    extra += ["--truth-log", str(self.truth_dir / f"truth-car{car_id}.jsonl")]
                emu = EmulatorProcess(self.url(car_id), [*self.args, *extra])
                emu.start(stderr=stderr)
                emu.ground_link = self.url(car_id)
                self.cars.append(emu)
        except BaseException:
            self.stop()
            raise
        return self

    @property
    def links(self) -> list[str]:
        return [e.ground_link for e in self.cars]

    @property
    def cameras(self) -> list[str]:
        return [e.camera_url for e in self.cars]

    def stop(self) -> None:
        for e in self.cars:
            e.stop()
        self.router.stop()

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
