"""``calibrate collect``: guided collection from a live link, in-process and as a process
over a real pty; the test plays the user (waits for each PLACE prompt, moves the car, Enter)."""

from __future__ import annotations

import itertools
import queue
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from calibration.collect import Target, collect
from calibration.errors import CalibrationError
from calibration.samples import read_samples
from calibration.strip import load_strip
from protocol.transports import open_transport
from tests.calibration.fakecar import PLACE, FakeCar

CALIBRATE = str(Path(sys.executable).parent / "calibrate")
_names = itertools.count()


class Lines:
    """A text stream whose complete lines land in a queue (the collector's stderr)."""

    def __init__(self) -> None:
        self.lines: queue.Queue[str] = queue.Queue()
        self.all: list[str] = []
        self._buf = ""

    def write(self, s: str) -> int:
        self._buf += s
        while "\n" in self._buf:
            line, self._buf = self._buf.split("\n", 1)
            self.all.append(line)
            self.lines.put(line)
        return len(s)

    def flush(self) -> None:
        pass


class Keyboard:
    """The collector's stdin: ``readline`` blocks until the user presses Enter (or gives up)."""

    def __init__(self) -> None:
        self.keys: queue.Queue[str] = queue.Queue()

    def readline(self) -> str:
        try:
            return self.keys.get(timeout=30)
        except queue.Empty:
            return ""


def _user(err: Lines, kb: Keyboard, car: FakeCar, stop_after: int | None = None) -> threading.Thread:
    def run() -> None:
        placed = 0
        while True:
            try:
                line = err.lines.get(timeout=30)
            except queue.Empty:
                return
            m = PLACE.match(line)
            if m:
                if stop_after is not None and placed == stop_after:
                    kb.keys.put("")  # Ctrl-D
                    return
                car.gray = float(m.group(2))  # the hand puts the car on the patch
                placed += 1
                kb.keys.put("\n")
            elif line.startswith(("WROTE", "calibrate")):
                return

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def _distinct(gray: float, k: int) -> int:
    # noise-free and distinct per gray level: a reading names the patch it came from
    return int(100 + 3 * gray + k % 2)


@pytest.mark.parametrize("datagram", [False, True])
def test_collect_in_process_records_each_patch_purely(tmp_path: Path, datagram: bool) -> None:
    name = f"memory://collect-{next(_names)}" + ("?datagram=1" if datagram else "")
    car_end = open_transport(name, role="car")
    car = FakeCar(car_end, _distinct)
    # the car starts on a gray no patch has
    car.gray = 201.0
    car.start()
    err, kb = Lines(), Keyboard()
    targets = [Target(i, g, (10.0 + i, 20.0)) for i, g in enumerate([0, 64, 128, 200, 255])]
    user = _user(err, kb, car)
    out = tmp_path / "s.csv"
    try:
        n = collect(name, targets, samples=40, discard=2, settle_ms=30, stdin=kb, stderr=err,
                    out=out, meta={"strip": "x"})
    finally:
        car.stop.set()
        car.join(5)
        car_end.close()
    user.join(5)
    assert n == 5 * 40
    s = read_samples(out)
    assert s.meta["car"] == "9" and s.meta["strip"] == "x" and s.meta["link"] == name
    for t in targets:
        sel = s.patch == t.index
        assert np.count_nonzero(sel) == 40
        assert set(s.gray[sel]) == {t.gray}
        assert set(s.adc[sel]) <= {100 + 3 * t.gray, 101 + 3 * t.gray}  # nothing from elsewhere
        assert s.t_ms is not None and np.all(np.diff(s.t_ms[sel]) > 0)
    prompts = [line for line in err.all if line.startswith("PLACE")]
    assert prompts[1].startswith("PLACE patch=1 gray=64 x=11.00 y=20.00  (")
    assert sum(line.startswith("DONE") for line in err.all) == 5
    assert any(line == "PROGRESS patch=4 n=40/40" for line in err.all)


@pytest.mark.parametrize("right_key", [True, False])
def test_collect_on_a_signed_link(tmp_path: Path, right_key: bool) -> None:
    key = bytes(range(32))
    name = f"memory://collect-{next(_names)}"
    car_end = open_transport(name, role="car")
    car = FakeCar(car_end, _distinct, key=key)
    car.start()
    err, kb = Lines(), Keyboard()
    user = _user(err, kb, car)
    out = tmp_path / "s.csv"
    try:
        if right_key:
            n = collect(name, [Target(0, 16), Target(1, 240)], samples=20, settle_ms=20,
                        key=key, stdin=kb, stderr=err, out=out)
        else:  # a wrong key hears nothing: every frame is rejected
            with pytest.raises(CalibrationError, match="no ADC readings"):
                collect(name, [Target(0, 0)], samples=5, timeout_s=0.3, key=bytes(32),
                        stdin=kb, stderr=err, out=out)
    finally:
        err.write("calibrate: end of test\n")  # lets the user thread go home
        car.stop.set()
        car.join(5)
        car_end.close()
    user.join(5)
    if right_key:
        s = read_samples(out)
        assert n == 40 and set(s.adc[s.patch == 1]) <= {820.0, 821.0}
    else:
        assert list(tmp_path.iterdir()) == []


def test_collect_stops_cleanly_without_output(tmp_path: Path) -> None:
    name = f"memory://collect-{next(_names)}"
    car_end = open_transport(name, role="car")
    car = FakeCar(car_end, _distinct)
    car.start()
    err, kb = Lines(), Keyboard()
    user = _user(err, kb, car, stop_after=2)
    out = tmp_path / "s.csv"
    try:
        with pytest.raises(CalibrationError, match="stdin closed before patch #2"):
            collect(name, [Target(i, g) for i, g in enumerate([0, 100, 200])], samples=10,
                    settle_ms=10, stdin=kb, stderr=err, out=out)
    finally:
        car.stop.set()
        car.join(5)
        car_end.close()
    user.join(5)
    assert list(tmp_path.iterdir()) == []


def test_collect_silent_link_times_out(tmp_path: Path) -> None:
    name = f"memory://collect-{next(_names)}"
    car_end = open_transport(name, role="car")  # a car that never speaks
    kb = Keyboard()
    kb.keys.put("\n")
    try:
        with pytest.raises(CalibrationError, match=r"no ADC readings .* for 0\.3 s"):
            collect(name, [Target(0, 0), Target(1, 255)], samples=5, timeout_s=0.3, stdin=kb,
                    stderr=Lines(), out=tmp_path / "s.csv")
    finally:
        car_end.close()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(CalibrationError, match="cannot open link"):
        collect("bogus://x", [Target(0, 0)], stdin=kb, stderr=Lines(), out=tmp_path / "s.csv")


def test_collect_cli_over_a_pty(tmp_path: Path) -> None:
    strip_png = tmp_path / "strip.png"
    assert subprocess.run([CALIBRATE, "strip", "--out", str(strip_png), "--levels", "0:255:32"],
                          timeout=60, capture_output=True).returncode == 0
    strip = load_strip(tmp_path / "strip.toml")
    master = open_transport("pty://", role="car")
    car = FakeCar(master, _distinct, fd=master.master_fd)  # type: ignore[attr-defined]
    car.gray = 201.0
    car.start()
    out = tmp_path / "samples.csv"
    proc = subprocess.Popen(
        [CALIBRATE, "collect", "--link", master.slave_path,  # type: ignore[attr-defined]
         "--strip", str(tmp_path / "strip.toml"), "--out", str(out), "--samples", "50",
         "--settle-ms", "50"],
        stdin=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
    )
    assert proc.stdin is not None and proc.stderr is not None
    places = []
    try:
        for line in proc.stderr:
            m = PLACE.match(line)
            if m:
                places.append((int(m.group(2)), float(m.group(3)), float(m.group(4))))
                car.gray = float(m.group(2))
                proc.stdin.write("\n")
                proc.stdin.flush()
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        car.stop.set()
        car.join(5)
        master.close()
    assert places == [(p.gray, pytest.approx(p.center[0], abs=0.005),
                       pytest.approx(p.center[1], abs=0.005)) for p in strip.patches]
    s = read_samples(out)
    assert s.meta["car"] == "9" and s.meta["strip"] == str(tmp_path / "strip.toml")
    assert len(s) == 9 * 50
    for p in strip.patches:
        sel = s.patch == p.index
        assert np.count_nonzero(sel) == 50 and set(s.gray[sel]) == {p.gray}
        assert set(s.adc[sel]) <= {100 + 3 * p.gray, 101 + 3 * p.gray}
