"""Differential test: the C firmware against the Python firmware on 10,000 random sessions
(tests/firmware/differential.py): identical output bytes, actuator values, truth-log events
after every event, identical modes, state and link counters at the end of each session."""

from __future__ import annotations

from collections import Counter

from tests.firmware.differential import Session

N_SESSIONS = 10_000


def test_c_and_python_firmware_agree_on_random_sessions() -> None:
    events = 0
    kinds: Counter[str] = Counter()
    for seed in range(N_SESSIONS):
        s = Session(seed)
        events += s.run()
        kinds["signed" if s.key is not None else "unsigned"] += 1
        kinds["datagram" if s.datagram else "stream"] += 1
        kinds.update(s.seen)
    assert events >= 10 * N_SESSIONS
    # the sessions exercised every path of the state machine and every rejection cause
    for what in ("signed", "unsigned", "datagram", "stream", "DRIVING", "IDLE", "FAILSAFE",
                 "ESTOP", "refused", "crc_errors", "malformed", "unsigned", "bad_signature",
                 "replayed", "stale"):
        assert kinds[what] >= N_SESSIONS // 100, (what, kinds)
