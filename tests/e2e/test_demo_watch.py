"""``groundstation demo`` watches its emulator: killed mid-mission (SIGKILL, as a crash) the
demo ends within 2 s with a summary saying why; SIGTERM to the demo ends the mission through
its normal path and writes the summary too.

The demo runs as its own process with ``firmware-sim`` as its child (Zenoh on 127.0.0.1), both
real; the tests synchronize on the demo's printed lines ("link up"), never on sleeps.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One report folder for both tests: the emulated car's calibration is cached in it."""
    return tmp_path_factory.mktemp("demo")


class Demo:
    def __init__(self, out: Path) -> None:
        exe = Path(sys.executable).parent / "groundstation"
        self.proc = subprocess.Popen([str(exe), "demo", "--out", str(out)], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     bufsize=1)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def wait_for(self, needle: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            line = self.lines.get(timeout=max(0.1, deadline - time.monotonic()))
            assert line is not None, "demo ended before: " + " | ".join(self.seen[-10:])
            self.seen.append(line)
            if needle in line:
                return

    def rest(self) -> list[str]:
        while (line := self.lines.get(timeout=30)) is not None:
            self.seen.append(line)
        return self.seen

    def emulator_pid(self) -> int:
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text()
        pids = [int(p) for p in children.split()]
        for pid in pids:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
            if b"firmware" in cmd:
                return pid
        raise AssertionError(f"no firmware-sim among the demo's children {pids}")


def test_killing_the_emulator_ends_the_demo_within_2_s_with_a_summary(out_dir: Path) -> None:
    """The mission ends and its summary is written within 2 s of the kill; the process exits
    after the interpreter's teardown (bounded at 5 s: on the shared 2-core machine at a load
    average of 30+ it measured 1.7-2.6 s)."""
    (out_dir / "summary.json").unlink(missing_ok=True)
    demo = Demo(out_dir)
    try:
        demo.wait_for("link up", timeout_s=600)
        demo.wait_for("] ", timeout_s=60)        # a mission line after the link came up
        pid = demo.emulator_pid()
        t_kill = time.monotonic()
        wall_kill = time.time()
        os.kill(pid, signal.SIGKILL)
        rc = demo.proc.wait(timeout=60)
        took = time.monotonic() - t_kill
    finally:
        if demo.proc.poll() is None:
            demo.proc.kill()
    lines = demo.rest()
    summary_s = (out_dir / "summary.json").stat().st_mtime - wall_kill
    print(f"summary written {summary_s:.2f} s and demo exited {took:.2f} s after the emulator "
          f"was killed (status {rc})")
    assert summary_s <= 2.0, summary_s
    assert took <= 5.0, took
    assert rc == 1
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["phase"] == "failed" and summary["success"] is False
    assert "emulator" in summary["error"] and "-9" in summary["error"]
    assert summary["emulator_exit"] == summary["error"]
    assert any("mission ended: the emulator" in ln for ln in lines)
    assert demo.proc.stderr is not None and "Traceback" not in demo.proc.stderr.read()


def test_sigterm_ends_the_demo_with_a_summary(out_dir: Path) -> None:
    (out_dir / "summary.json").unlink(missing_ok=True)
    demo = Demo(out_dir)
    try:
        demo.wait_for("link up", timeout_s=600)
        demo.wait_for("] ", timeout_s=60)
        pid = demo.emulator_pid()
        t0 = time.monotonic()
        demo.proc.send_signal(signal.SIGTERM)
        rc = demo.proc.wait(timeout=120)
        took = time.monotonic() - t0
    finally:
        if demo.proc.poll() is None:
            demo.proc.kill()
    demo.rest()
    print(f"demo exited {took:.2f} s after SIGTERM (status {rc})")
    assert rc == 1
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["phase"] == "failed" and summary["error"] == "stopped by the operator"
    assert summary["emulator_exit"] is None
    assert not Path(f"/proc/{pid}").exists() or b"zombie" in Path(
        f"/proc/{pid}/status").read_bytes().lower()      # the emulator was stopped too
    assert demo.proc.stderr is not None and "Traceback" not in demo.proc.stderr.read()
