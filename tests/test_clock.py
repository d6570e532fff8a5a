"""The injectable clocks."""

from __future__ import annotations

import threading
import time

import pytest

from groundstation.clock import VIRTUAL_EPOCH_NS, Clock, RealClock, VirtualClock


def test_virtual_clock_stands_still_until_advanced() -> None:
    c = VirtualClock(start=10.0)
    assert c.monotonic() == 10.0
    assert c.monotonic() == 10.0
    assert c.advance(0.25) == 10.25
    assert c.jump_to(12.0) == 12.0
    assert c.wall_ns() == VIRTUAL_EPOCH_NS + 12_000_000_000
    with pytest.raises(ValueError):
        c.advance(-1.0)
    with pytest.raises(ValueError):
        c.jump_to(11.0)
    assert isinstance(c, Clock)


def test_virtual_clock_rate_runs_with_real_time() -> None:
    c = VirtualClock(rate=1000.0)
    t0 = c.monotonic()
    real0 = time.perf_counter()
    while time.perf_counter() - real0 < 0.01:
        pass
    dt = c.monotonic() - t0
    assert dt >= 10.0 * 0.999  # at least 0.01 s real x 1000
    c.rate = 0.0
    frozen = c.monotonic()
    assert c.monotonic() == frozen


def test_virtual_clock_is_thread_safe() -> None:
    c = VirtualClock()

    def work() -> None:
        for _ in range(1000):
            c.advance(0.001)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert c.monotonic() == pytest.approx(4.0, abs=1e-9)


def test_real_clock_wall_advances_with_monotonic() -> None:
    c = RealClock()
    m0, w0 = c.monotonic(), c.wall_ns()
    assert abs(w0 - time.time_ns()) < 1e9
    time.sleep(0.02)
    m1, w1 = c.monotonic(), c.wall_ns()
    assert (w1 - w0) / 1e9 == pytest.approx(m1 - m0, abs=5e-3)
    assert isinstance(c, Clock)
