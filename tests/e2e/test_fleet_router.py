"""Two cars over one Zenoh router (issue 19), in real time: a router process
(``python -m protocol router``), two ``firmware-sim`` processes (distinct car ids, each on its
own key prefix ``.../car/<id>``, clients of the router) and one link manager per car on the
ground side, also a client of the router. The router is restarted: both links come back. One
car's emulator is killed: its link is lost, the other car's link never misses its 0.5 s."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from groundstation.clock import RealClock
from groundstation.io.link import LinkManager, LinkSettings, RxFrame
from protocol.messages import AdcBatch
from tests.e2e.test_firmware_process import sim
from tests.firmware_sim.conftest import ARENA


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _router(port: int) -> subprocess.Popen[str]:
    p = subprocess.Popen([sys.executable, "-m", "protocol", "router", "--listen",
                          f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    ready = json.loads(p.stdout.readline())
    assert ready["ready"] and ready["listen"] == [f"tcp/127.0.0.1:{port}"]
    return p


def _stop(p: subprocess.Popen[str]) -> None:
    p.terminate()
    try:
        p.wait(10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


def test_two_cars_over_a_router_restart_and_one_car_lost(floor_toml: Path) -> None:
    port = _free_port()
    base = f"fleet{os.getpid()}/car"
    url = f"zenoh://{base}/{{}}?mode=client&connect=tcp/127.0.0.1:{port}"
    router = _router(port)
    clock = RealClock()
    last_adc: dict[int, float] = {}
    gaps: dict[int, float] = {1: 0.0, 2: 0.0}

    def on_frame(car: int) -> Callable[[RxFrame], None]:
        def f(rx: RxFrame) -> None:
            if isinstance(rx.frame.msg, AdcBatch):
                t = clock.monotonic()
                if car in last_adc:
                    gaps[car] = max(gaps[car], t - last_adc[car])
                last_adc[car] = t
        return f

    links: dict[int, LinkManager] = {}

    def pump(until: Callable[[], bool], timeout: float) -> bool:
        """Poll both links and keep each car's session alive with standing commands until
        ``until()`` (checked before each round) or the timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if until():
                return True
            for lm in links.values():
                lm.poll(0.02)
                lm.command(0.0, 0.0)
        return until()

    try:
        with sim("--link", url.format(1), "--car-id", "1", "--arena", str(ARENA),
                 "--floor", str(floor_toml), "--start", "15,15,45", "--no-camera") as (car1, _l1), \
             sim("--link", url.format(2), "--car-id", "2", "--arena", str(ARENA),
                 "--floor", str(floor_toml), "--start", "70,20,90", "--no-camera") as (_c2, _l2):
            links = {i: LinkManager(url.format(i), clock, LinkSettings(),
                                    on_frame=on_frame(i)) for i in (1, 2)}
            assert pump(lambda: all(lm.healthy for lm in links.values()), 30.0), \
                {i: lm.state for i, lm in links.items()}
            # the router restarts mid-mission: both links are lost, then come back
            _stop(router)
            assert pump(lambda: not any(lm.healthy for lm in links.values()), 10.0)
            router = _router(port)
            t_back = time.monotonic()
            assert pump(lambda: all(lm.healthy for lm in links.values()), 30.0), \
                {i: lm.state for i, lm in links.items()}
            back_s = time.monotonic() - t_back
            print(f"both links back {back_s:.2f} s after the router's restart")
            # car 1's emulator is killed: its link is lost, car 2's stays up all along
            pump(lambda: False, 1.0)
            gaps[2] = 0.0
            car1.kill()
            car1.wait(10)
            assert pump(lambda: not links[1].healthy, 10.0)
            pump(lambda: False, 2.0)
            assert links[2].healthy and not links[1].healthy
            print(f"car 2's longest ADC gap while car 1 was lost: {gaps[2] * 1000:.0f} ms")
            assert gaps[2] < 0.5
    finally:
        for lm in links.values():
            lm.close()
        _stop(router)
