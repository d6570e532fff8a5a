"""The C firmware as the emulated car's firmware over a real pty, signing on (``firmware-sim
--firmware c --key K``): the car drives on signed commands, holds within 0.55 s of the last
valid one (watchdog), and then a held-back (stale) command, a replayed recording, a command
signed with another key, one signed for another boot of the car and an unsigned one, each
with a newer command id, never move it. Judged from the truth log (virtual time, true pose)."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

from protocol.codec import Encoder, StreamDecoder
from protocol.messages import Command, Hello, Status
from protocol.transports import open_transport
from tests.e2e.test_firmware_process import sim
from tests.firmware_sim.conftest import ARENA

SESSION = 0x0C0FFEE1


def test_c_firmware_over_pty_holds_and_refuses_bad_commands(floor_toml: Path,
                                                             tmp_path: Path) -> None:
    key = os.urandom(32)
    (tmp_path / "key").write_text(key.hex())
    truth_log = tmp_path / "truth.jsonl"
    with sim("--firmware", "c", "--link", "pty", "--arena", str(ARENA), "--floor",
             str(floor_toml), "--start", "70,20,90", "--seed", "3", "--no-camera",
             "--key", str(tmp_path / "key"), "--truth-log", str(truth_log)) as (_p, lines):
        tr = open_transport(lines["PTY"])
        t0 = time.monotonic()

        def ms() -> int:
            return int((time.monotonic() - t0) * 1000)

        dec = StreamDecoder(key, follow_hello=True)
        enc = Encoder(key, timestamp_base_ms=int(time.time() * 1000))
        statuses: list[Status] = []

        def pump(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                data = tr.read(0.02)
                if data:
                    for fr in dec.feed(data, ms()):
                        if isinstance(fr.msg, Status):
                            statuses.append(fr.msg)
                        elif isinstance(fr.msg, Hello):
                            enc.boot_id = fr.msg.boot_id

        try:
            tr.write(enc.encode(Hello(2, 0, 0), ms()))
            deadline = time.monotonic() + 20
            while dec.peer_boot_id is None and time.monotonic() < deadline:
                pump(0.05)
            assert dec.peer_boot_id is not None, "no Hello from the car"
            boot = dec.peer_boot_id
            # recorded early, sent late: a newer id with an old timestamp (a replay)
            replay = enc.encode(Command(SESSION, 1000, 0.0, 10.0), ms())
            for cid in range(1, 16):                 # 1.5 s of driving at 10 cm/s
                tr.write(enc.encode(Command(SESSION, cid, 0.0, 10.0), ms()))
                pump(0.1)
            held = enc.encode(Command(SESSION, 2000, 0.0, 10.0), ms())   # held back
            pump(2.6)                                # the watchdog trips; held is now stale
            rejected0 = statuses[-1].frames_rejected
            bad = [
                held,
                replay,
                Encoder(os.urandom(32), timestamp_base_ms=enc._ts.last + 10,
                        boot_id=boot).encode(Command(SESSION, 3000, 0.0, 10.0), 0),
                Encoder(key, timestamp_base_ms=enc._ts.last + 10, boot_id=boot ^ 0x5A5A
                        ).encode(Command(SESSION, 4000, 0.0, 10.0), 0),
                Encoder(None).encode(Command(SESSION, 5000, 0.0, 10.0), 0),
            ]
            for b in bad:
                tr.write(b)
                pump(0.25)
            pump(1.0)
        finally:
            tr.close()
    assert statuses[-1].frames_rejected - rejected0 == len(bad)
    assert statuses[-1].mode.name == "FAILSAFE" and statuses[-1].last_command_id == 15
    recs = [json.loads(line) for line in truth_log.read_text().splitlines()]
    assert recs[0]["firmware"] == "c" and recs[0]["signed"] is True
    executed = [r for r in recs if r["type"] == "command"]
    assert [r["id"] for r in executed] == list(range(1, 16)), "a bad command was executed"
    t_last = executed[-1]["t_ms"]
    modes = [r for r in recs if r["type"] == "mode"]
    fail = [r for r in modes if r["mode"] == "FAILSAFE"]
    assert len(fail) == 1 and fail[0]["t_ms"] - t_last <= 550, (t_last, fail)
    assert modes[-1]["mode"] == "FAILSAFE"
    poses = [(r["t_ms"], r["x"], r["y"]) for r in recs if r["type"] == "adc"]
    driven = [p for p in poses if p[0] <= t_last]
    assert math.dist(driven[0][1:], driven[-1][1:]) > 5.0        # it did drive
    after = [p for p in poses if p[0] >= t_last + 550]
    assert len(after) > 60
    moved_mm = 10 * max(math.dist(after[0][1:], p[1:]) for p in after)
    print(f"C firmware over pty: failsafe {fail[0]['t_ms'] - t_last} ms after the last valid "
          f"command; moved {moved_mm:.2f} mm after 0.55 s while 5 bad commands arrived")
    assert moved_mm < 2.0
