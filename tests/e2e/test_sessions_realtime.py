"""Protocol version 2 end to end against ``firmware-sim`` as its own real-time process: boot-bound
signatures across the ``restart`` fault (real pty), one ground station per car and the
emergency stop from another terminal (Zenoh on 127.0.0.1, scouting off). Checked against the
emulator's truth log."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_sim.config import write_floor
from groundstation.clock import RealClock
from groundstation.io.link import LinkEvent, LinkManager, LinkSettings, TxFrame, refusal_line
from groundstation.io.log import read_log
from groundstation.sim.emuproc import EmulatorProcess
from protocol.messages import Command, Mode, Status
from tests.e2e.harness import (
    ARENA,
    START,
    Prepared,
    emulator_args,
    error_cm,
    mission,
    prepare,
    truth_records,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

BIN = Path(sys.executable).parent
KEY = bytes(range(32))


@pytest.fixture(scope="module")
def plain_floor(tmp_path_factory: pytest.TempPathFactory) -> Path:
    g = np.full((350, 350), 120, dtype=np.uint8)
    return write_floor(tmp_path_factory.mktemp("floor") / "floor.toml", g, (140.0, 140.0),
                       arena="paper-like")


def _emulator(link: str, floor: Path, truth: Path, *extra: str) -> EmulatorProcess:
    return EmulatorProcess(link, ["--arena", str(ARENA), "--floor", str(floor), "--start",
                                  "45,55,0", "--seed", "3", "--truth-log", str(truth),
                                  "--no-camera", *extra])


class Driver:
    """A ground session on the real clock: a LinkManager, its received Statuses and sent
    frames, and a keep-alive of the current command every 0.1 s (:meth:`pump`)."""

    def __init__(self, url: str, key: bytes | None = None) -> None:
        self.clock = RealClock()
        self.tx: list[TxFrame] = []
        self.events: list[LinkEvent] = []
        self.statuses: list[Status] = []
        self.link = LinkManager(url, self.clock, LinkSettings(key=key, reconnect_s=0.2),
                                on_tx=self.tx.append, on_event=self.events.append)
        self.current: Command | None = None

    def pump(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        end = time.monotonic() + seconds
        next_send = 0.0
        while time.monotonic() < end:
            for rx in self.link.poll(0.01):
                if isinstance(rx.msg, Status):
                    self.statuses.append(rx.msg)
            # the condition first: a poll that brought the car's new Hello (a restart) must
            # end the pump before the old decision's keep-alive goes out under the new boot
            if until is not None and until():
                return True
            if self.current is not None and time.monotonic() >= next_send:
                self.link.send(self.current)
                next_send = time.monotonic() + 0.1
        return until is None

    def drive(self, curvature: float, speed: float) -> Command:
        self.current = self.link.command(curvature, speed)
        self.link.send(self.current)
        return self.current

    def close(self) -> None:
        self.link.close()


def _pos(truth: list[dict[str, Any]]) -> list[tuple[int, float, float]]:
    return [(int(r["t_ms"]), float(r["x"]), float(r["y"])) for r in truth if r["type"] == "adc"]


def _moved(pos: list[tuple[int, float, float]], t0: float, t1: float) -> float:
    seg = [(x, y) for t, x, y in pos if t0 <= t <= t1]
    return sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(seg))


def test_a_command_signed_before_the_restart_never_moves_the_car(plain_floor: Path,
                                                                 tmp_path: Path) -> None:
    keyfile = tmp_path / "key"
    keyfile.write_text(KEY.hex())
    truth_path = tmp_path / "truth.jsonl"
    with open(tmp_path / "firmware-sim.err", "w") as err:
        emu = _emulator("pty", plain_floor, truth_path, "--key", str(keyfile),
                        "--restart", "4:0.5").start(stderr=err)
        d = Driver(emu.ground_link, key=KEY)
        try:
            assert d.pump(30.0, lambda: d.link.peer_boot_id is not None and bool(d.statuses))
            first_boot = d.link.peer_boot_id
            # drive with new decisions every 0.2 s until the car restarts; record them all
            recorded: list[bytes] = []
            ids: list[int] = []
            restarted = lambda: any(e.kind == "peer_restarted" for e in d.events)  # noqa: E731
            deadline = time.monotonic() + 15.0
            while not restarted() and time.monotonic() < deadline:
                c = d.drive(0.0, 8.0)
                ids.append(c.command_id)
                d.pump(0.2, restarted)
                recorded += [f.raw for f in d.tx if f.msg == c][:1]
            assert restarted() and d.link.peer_boot_id != first_boot
            d.current = None
            # the attacker replays every recorded command, newest first, for 1.5 s
            tr = d.link.transport
            assert tr is not None and len(recorded) >= 10
            end = time.monotonic() + 1.5
            for raw in itertools.cycle(reversed(recorded)):
                if time.monotonic() >= end:
                    break
                tr.write(raw)
                d.pump(0.02)
            n_replayed = len(recorded)
            rejected = d.statuses[-1].frames_rejected
            assert d.statuses[-1].mode == Mode.IDLE
            # a fresh command, signed for the new boot, drives
            fresh = d.drive(0.0, 8.0)
            assert d.pump(20.0, lambda: d.statuses[-1].mode == Mode.DRIVING
                          and d.statuses[-1].last_command_id == fresh.command_id)
            d.pump(1.0)
        finally:
            d.close()
            emu.stop()
    truth = truth_records(truth_path)
    boots = [r for r in truth if r["type"] == "boot"]
    assert len(boots) == 2 and boots[0]["boot_id"] != boots[1]["boot_id"]
    t_boot = int(boots[1]["t_ms"])
    after = [r for r in truth if r["type"] == "command" and int(r["t_ms"]) >= t_boot]
    assert after and {int(r["id"]) for r in after} == {fresh.command_id}
    t_fresh = int(after[0]["t_ms"])
    pos = _pos(truth)
    still = _moved(pos, t_boot, t_fresh)
    went = _moved(pos, t_fresh, t_fresh + 1000)
    print(f"restart: {n_replayed} recorded commands replayed for 1.5 s after the new boot: "
          f"moved {10 * still:.2f} mm in {t_fresh - t_boot} ms, car rejected "
          f"{rejected} frames; the fresh command then moved it {went:.1f} cm in 1 s")
    assert still < 0.01 and t_fresh - t_boot > 1500
    assert rejected >= 20
    assert went > 3.0


@pytest.fixture(scope="module")
def prep(tmp_path_factory: pytest.TempPathFactory) -> Prepared:
    return prepare(tmp_path_factory.mktemp("sessions-prep"))


def test_a_second_ground_station_is_refused_and_the_first_completes(prep: Prepared,
                                                                    tmp_path: Path) -> None:
    truth_path = tmp_path / "truth.jsonl"
    lines: list[str] = []
    result: dict[str, Any] = {}
    with open(tmp_path / "firmware-sim.err", "w") as err:
        emu = EmulatorProcess("zenoh", emulator_args(prep, truth_path)).start(stderr=err)
        try:
            th = threading.Thread(target=lambda: result.update(
                mission(prep, emu, tmp_path / "first.mcap", lines=lines)), daemon=True)
            th.start()
            deadline = time.monotonic() + 120
            while not any("link up" in ln for ln in lines):
                assert th.is_alive() and time.monotonic() < deadline, lines
                time.sleep(0.05)
            time.sleep(2.0)                         # the first station drives the car
            second_log = tmp_path / "second.mcap"
            cmd = [str(BIN / "groundstation"), "run", "--link", emu.ground_link, "--camera",
                   emu.camera_url, "--arena", str(ARENA), "--calibration", str(prep.cal),
                   "--floor", str(prep.floor), "--log", str(second_log),
                   "--start", f"{START[0]},{START[1]},{START[2]}"]
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
            assert th.is_alive(), "the first mission ended while the second station ran"
            th.join(timeout=300)
            assert not th.is_alive()
        finally:
            emu.stop()
            (tmp_path / "mission.txt").write_text("\n".join(lines) + "\n")
    # the second station: exit 2, one line naming the other session
    err_lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    assert len(err_lines) == 1 and "is driven by another ground station (session 0x" in \
        err_lines[0] and err_lines[0].endswith("refusing to start"), err_lines
    got = read_log(second_log, topics=["/link/tx", "/log"])
    tx = [rec for rec in got.topic("/link/tx") if rec.data["type"] == "Command"]
    refused = [rec for rec in got.topic("/log") if "link refused" in rec.data["message"]]
    assert tx and refused
    session = int(tx[0].data["msg"]["session_id"])
    dt = (refused[0].log_time_ns - tx[0].log_time_ns) / 1e9
    # the first station's session is the one named
    first = read_log(tmp_path / "first.mcap", topics=["/link/tx"])
    first_session = next(int(rec.data["msg"]["session_id"]) for rec in first.topic("/link/tx")
                         if rec.data["type"] == "Command")
    assert first_session != session
    assert refusal_line(1, first_session) in err_lines[0]     # firmware-sim --car-id 1
    truth = truth_records(truth_path)
    refusals = [rec for rec in truth if rec["type"] == "refused"]
    print(f"second station: refused {dt * 1000:.0f} ms after its first command; the car "
          f"refused {len(refusals)} commands; first mission {result.get('phase')}, "
          f"{error_cm(result):.2f} cm")
    assert dt < 1.0
    assert refusals and {int(rec["session"]) for rec in refusals} == {session}
    assert all(int(rec["owner"]) == first_session for rec in refusals)
    assert {int(rec["session"]) for rec in truth if rec["type"] == "command"} == {first_session}
    assert result["phase"] == "done", lines[-15:]
    assert error_cm(result) <= 6.0


def test_estop_from_another_terminal(plain_floor: Path, tmp_path: Path) -> None:
    truth_path = tmp_path / "truth.jsonl"
    stop = [str(BIN / "groundstation"), "stop"]
    with open(tmp_path / "firmware-sim.err", "w") as err:
        emu = _emulator("zenoh", plain_floor, truth_path).start(stderr=err)
        d = Driver(emu.ground_link)
        try:
            assert d.pump(20.0, lambda: bool(d.statuses))
            d.drive(0.0, 8.0)
            assert d.pump(20.0, lambda: d.statuses[-1].mode == Mode.DRIVING)
            holder: dict[str, Any] = {}

            def run_stop(*extra: str) -> subprocess.CompletedProcess[str]:
                th = threading.Thread(target=lambda: holder.update(r=subprocess.run(
                    [*stop, "--link", emu.ground_link, "--timeout", "30", *extra],
                    capture_output=True, text=True, timeout=120, check=False)))
                th.start()
                while th.is_alive():      # our station keeps driving meanwhile
                    d.drive(0.0, 8.0)     # new decisions: must not move a latched car
                    d.pump(0.1)
                d.pump(0.5)
                return holder["r"]

            r = run_stop()
            assert r.returncode == 0 and "engaged" in r.stdout, r.stdout + r.stderr
            d.pump(1.0)
            assert d.statuses[-1].mode == Mode.ESTOP
            # a release from another session while our lease is held is refused
            r2 = run_stop("--release")
            assert r2.returncode == 1 and "release refused" in r2.stdout, r2.stdout + r2.stderr
            assert d.statuses[-1].mode == Mode.ESTOP and d.statuses[-1].commands_refused >= 1
            # our release, then a newer command drives
            d.current = None
            assert d.link.estop(False)
            assert d.pump(20.0, lambda: d.statuses[-1].mode == Mode.IDLE)
            c = d.drive(0.0, 8.0)
            assert d.pump(20.0, lambda: d.statuses[-1].mode == Mode.DRIVING
                          and d.statuses[-1].last_command_id == c.command_id)
            d.pump(1.0)
        finally:
            d.close()
            emu.stop()
    truth = truth_records(truth_path)
    modes = [(int(rec["t_ms"]), rec["mode"]) for rec in truth if rec["type"] == "mode"]
    t_e = next(t for t, m in modes if m == "ESTOP")
    t_r = next(t for t, m in modes if m == "IDLE" and t > t_e)
    executed = [int(rec["t_ms"]) for rec in truth if rec["type"] == "command"]
    # strictly after the engage: a command the car took in the same ms, just before the
    # Estop frame, is logged with the engage's t_ms (seen once on a loaded machine); that it
    # did not move the car is the coast check below
    assert not [t for t in executed if t_e < t < t_r], "a command executed while latched"
    pos = _pos(truth)
    coast = _moved(pos, t_e, t_e + 100)
    held = _moved(pos, t_e + 100, t_r)
    after = _moved(pos, t_r, t_r + 3000)
    print(f"estop: {10 * coast:.2f} mm in the 100 ms after the engage, {10 * held:.3f} mm in "
          f"the {(t_r - t_e) / 1000:.1f} s latched, {after:.1f} cm after release + new command")
    assert coast < 0.3 and held < 0.01 and after > 3.0
