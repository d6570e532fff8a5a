"""The latched emergency stop end to end, every piece its own process: ``firmware-sim`` in real
time (speedup 1) on Zenoh over 127.0.0.1, ``groundstation run`` driving it, and
``groundstation stop`` from "another terminal" mid-mission. The car halts within 0.2 s of the
Estop (truth log); the ground station is killed (SIGKILL) and started again: the car stays
stopped, the new mission holds saying why, and only the release (the key r on the new
``run``'s terminal, a real pty) lets the mission finish."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from groundstation.io.log import read_log
from groundstation.mission.lockstep import DEFAULT_TESTBED
from groundstation.sim.emuproc import EmulatorProcess
from tests.e2e.harness import ARENA, START, Prepared, emulator_args, prepare, truth_records

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

EXE = Path(sys.executable).parent / "groundstation"
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def prep(tmp_path_factory: pytest.TempPathFactory) -> Prepared:
    return prepare(tmp_path_factory.mktemp("estop-prep"))


def truth_now(emu: EmulatorProcess) -> dict[str, Any]:
    url = emu.camera_url.rsplit("/", 1)[0] + "/truth"
    with urllib.request.urlopen(url, timeout=5) as r:
        return dict(json.loads(r.read()))


def wait_for(pred: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def run_cmd(prep: Prepared, emu: EmulatorProcess, log: Path, station: Path) -> list[str]:
    return [str(EXE), "run", "--link", emu.ground_link, "--camera", emu.camera_url,
            "--arena", str(ARENA), "--calibration", str(prep.cal), "--floor", str(prep.floor),
            "--testbed", str(DEFAULT_TESTBED), "--start", f"{START[0]},{START[1]},{START[2]}",
            "--log", str(log), "--station", str(station)]


def test_estop_halts_survives_a_restart_and_only_a_release_finishes(
        prep: Prepared, tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    station = tmp_path / "station.toml"
    station.write_text("[discovery]\nmax_time = 1000.0\n")
    err = open(tmp_path / "firmware-sim.err", "w")  # noqa: SIM115
    emu = EmulatorProcess("zenoh", emulator_args(prep, truth, speedup=1.0)).start(stderr=err)
    run1 = run2 = None
    out1 = open(tmp_path / "run1.txt", "w")  # noqa: SIM115
    out2_path = tmp_path / "run2.txt"
    try:
        run1 = subprocess.Popen(run_cmd(prep, emu, tmp_path / "run1.mcap", station),
                                stdin=subprocess.DEVNULL, stdout=out1, stderr=subprocess.STDOUT,
                                cwd=ROOT)
        # mid-mission: the car drives
        wait_for(lambda: abs(truth_now(emu)["v"]) > 3.0, 180, "the car to drive")
        assert run1.poll() is None
        st = subprocess.run([str(EXE), "stop", "--link", emu.ground_link, "--timeout", "10"],
                            capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert st.returncode == 0, st.stdout + st.stderr
        assert "emergency stop engaged" in st.stdout
        # the ground station dies; the car stays latched across the lease's expiry (2 s)
        run1.send_signal(signal.SIGKILL)
        run1.wait(timeout=10)
        # "engaged" is the car's Status saying ESTOP; the wheels may still be spinning down
        # for a few ms (how long is measured from the truth log below, not here)
        wait_for(lambda: truth_now(emu)["v"] == 0.0, 10, "the latched car to come to rest")
        rest = truth_now(emu)
        assert rest["mode"] == "ESTOP" and rest["v"] == 0.0
        time.sleep(2.5)       # the killed session's lease (2000 ms in the car) runs out
        master, slave = os.openpty()
        with open(out2_path, "w") as out2:
            run2 = subprocess.Popen(run_cmd(prep, emu, tmp_path / "run2.mcap", station),
                                    stdin=slave, stdout=out2, stderr=subprocess.STDOUT,
                                    cwd=ROOT)
            os.close(slave)
            wait_for(lambda: "holding: emergency stop latched" in out2_path.read_text(), 180,
                     "the restarted mission to hold on the latched stop")
            assert "keys: space = emergency stop" in out2_path.read_text()
            held = truth_now(emu)
            assert held["mode"] == "ESTOP"
            assert (held["x"], held["y"]) == (rest["x"], rest["y"])   # never moved
            os.write(master, b"r")                                    # release on its tty
            rc = run2.wait(timeout=1000)    # a whole mission at speedup 1
        os.close(master)
        text = out2_path.read_text()
        assert rc == 0, text[-3000:]
        assert "the car confirms: emergency stop released" in text
        assert "run: done" in text
    finally:
        for p in (run1, run2):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        emu.stop()
        err.close()
        out1.close()
    recs = truth_records(truth)
    modes = [r for r in recs if r.get("type") == "mode"]
    t_e = next(r["t_ms"] for r in modes if r["mode"] == "ESTOP")
    t_rel = next(r["t_ms"] for r in modes if r["t_ms"] > t_e and r["mode"] != "ESTOP")
    frames = [r for r in recs if r.get("type") == "frame"]
    during = [r for r in frames if t_e <= r["t_ms"] <= t_rel]
    final = during[-1]
    # the first camera frame at the final rest position, after the Estop reached the car
    t_still = next(r["t_ms"] for r in during
                   if math.hypot(r["x"] - final["x"], r["y"] - final["y"]) < 0.01)
    halt_ms = t_still - t_e
    print(f"e-stop: halted {halt_ms} ms after the Estop reached the car; held "
          f"{(t_rel - t_e) / 1000:.1f} s until the release")
    assert halt_ms <= 200
    # latched until the release: no motion at all in between (the restart included)
    assert all(math.hypot(r["x"] - final["x"], r["y"] - final["y"]) < 0.01
               for r in during if r["t_ms"] >= t_still)
    # no command drove the car between the stop and the release
    drove = [r for r in recs if r.get("type") == "command" and t_e < r["t_ms"] < t_rel
             and r.get("speed", 0) != 0]
    assert not drove
    # after the release the car drove again and the mission finished
    assert any(r["t_ms"] > t_rel and math.hypot(r["x"] - final["x"], r["y"] - final["y"]) > 5
               for r in frames)
    # station.toml is in the log
    from groundstation.mission.replay import read_metadata
    assert read_metadata(tmp_path / "run2.mcap")["station_toml"] == station.read_text()
    assert read_log(tmp_path / "run2.mcap", topics=["/link/rx"]).topic("/link/rx")


def test_run_refuses_to_start_on_a_signing_mismatch(prep: Prepared, tmp_path: Path) -> None:
    """The car requires signing, ``run`` has no key: one clear error line, exit 2, and the car
    never moved."""
    key = tmp_path / "car.key"
    assert subprocess.run([str(EXE), "keygen", "--out", str(key)], capture_output=True,
                          timeout=60).returncode == 0
    station = tmp_path / "station.toml"
    station.write_text("")
    with open(tmp_path / "firmware-sim.err", "w") as err:
        emu = EmulatorProcess("zenoh", emulator_args(prep, tmp_path / "truth.jsonl",
                                                     speedup=1.0, extra=["--key", str(key)])
                              ).start(stderr=err)
        try:
            r = subprocess.run(run_cmd(prep, emu, tmp_path / "run.mcap", station),
                               capture_output=True, text=True, timeout=300, cwd=ROOT,
                               stdin=subprocess.DEVNULL)
            after = truth_now(emu)
        finally:
            emu.stop()
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    line = r.stderr.strip().splitlines()[-1]
    assert "requires signed commands" in line and "--key" in line
    assert (after["x"], after["y"]) == (START[0], START[1]) and after["mode"] == "IDLE"
