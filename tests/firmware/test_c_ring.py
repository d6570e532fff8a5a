"""firmware/ring.h, the ring buffer between an ISR and the main loop: two threads (producer as
the UART ISR, consumer as the main loop) pass 2 million bytes through the 256-byte ring under
ASan+UBSan; every byte arrives once and in order."""

from __future__ import annotations

import re
from pathlib import Path

from tests.firmware.conftest import run_driver


def test_ring_between_two_threads(fwtest: Path) -> None:
    r = run_driver(fwtest, ["ring", "2000000"])
    m = re.fullmatch(r"ring bytes (\d+) out_of_order (\d+) left (\d+) dropped (\d+)\n", r.stdout)
    assert m is not None, r.stdout + r.stderr
    n, bad, left, dropped = map(int, m.groups())
    assert r.returncode == 0
    assert (n, bad, left) == (2_000_000, 0, 0)
    assert dropped > 0       # the producer did find the ring full (the test exercised it)
