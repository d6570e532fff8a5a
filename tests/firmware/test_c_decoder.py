"""The C stream decoder (firmware/frame.c) under ASan+UBSan: 10^6 random valid frames (all
seven message types, signed and unsigned links), each preceded on the stream by a corrupted
copy of itself (bit flips, replaced, inserted and deleted bytes, cuts, bursts; the delimiters
included). Every corrupted frame must be rejected, every intact one accepted with its exact
message, and the sanitizers must stay silent."""

from __future__ import annotations

import re
from pathlib import Path

from tests.firmware.conftest import run_driver


def test_a_million_corrupted_frames(fwtest: Path) -> None:
    n = 1_000_000
    r = run_driver(fwtest, ["fuzz", str(n), "7"])
    m = re.fullmatch(r"frames (\d+) corrupted (\d+) intact (\d+) accepted_corrupted (\d+) "
                     r"lost (\d+) wrong (\d+) rejected (\d+) valid (\d+)\n", r.stdout)
    assert m is not None, r.stdout + r.stderr
    frames, corrupted, intact, accepted_bad, lost, wrong = map(int, m.groups()[:6])
    assert r.returncode == 0, r.stdout + r.stderr
    assert frames == corrupted == intact == n
    assert (accepted_bad, lost, wrong) == (0, 0, 0)
