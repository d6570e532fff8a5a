"""Random sessions fed to the C firmware (firmware/, via ctypes) and to the Python firmware
(firmware_sim/firmware.py, the executable specification) side by side.

A session: random settings (signing on or off, stream or datagram link, batch size, watchdog,
lease), a HAL whose ADC, collision switch and battery are functions of time and the session's
seed (so both firmwares read the same values), and a random script of events: time steps
(0..2.5 s), valid frames of every type from up to three ground-station sessions (Commands with
newer / same / older / wrapping ids, Estop engage and release, Ping, Hello, and frames the car
ignores), frames with out-of-range fields (valid CRC and signature), replays of earlier frames,
stale frames (an old timestamp), frames signed for another boot or with another key, unsigned
frames on a signed link, corrupted bytes and garbage; stream bytes arrive in random chunks.
After every event the two must agree on every output frame's bytes, the actuator values, the
mode, the truth-log events (executed, refused, mode changes), the link counters and the next
deadline.
"""

from __future__ import annotations

import random
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

from firmware_sim.cfirmware import CFirmware
from firmware_sim.firmware import Firmware, FirmwareSettings
from protocol.codec import Encoder, cobs_encode
from protocol.messages import (
    PROTOCOL_VERSION,
    SCHEMA_BYTES,
    AdcBatch,
    Command,
    Estop,
    Hello,
    Message,
    Mode,
    Ping,
    Pong,
    Status,
)
from protocol.signing import signature


@dataclass
class SessionHal:
    """The car's hardware as a function of time and a seed (identical for both firmwares);
    records every drive setpoint it receives."""

    seed: int
    t: int = 0
    drives: list[tuple[float, float]] = field(default_factory=list)

    def _h(self, what: int, t: int) -> int:
        return zlib.crc32(struct.pack("<qII", t, self.seed, what))

    def read_adc(self, now_ms: int) -> int:
        v = self._h(1, now_ms) % 1200 - 60     # out-of-range values too: the core clamps
        return v

    def set_drive(self, speed: float, curvature: float) -> None:
        self.drives.append((speed, curvature))

    def collision_count(self) -> int:
        return self.t // 1500 if self.seed % 3 == 0 else 0

    def in_contact(self) -> bool:
        return self._h(2, self.t // 100) % 7 == 0

    def battery_mv(self) -> int:
        return 3300 + self._h(3, self.t // 500) % 900 if self.seed % 5 else -5


def _raw_body(t: int, payload: bytes, key: bytes | None, binding: int, seq: int,
              ts: int) -> bytes:
    """A frame body built by hand (any payload, even out of range), CRC and signature valid."""
    if key is None:
        head = bytes((PROTOCOL_VERSION, t, seq & 0xFF, seq >> 8)) + payload
    else:
        head = bytes((PROTOCOL_VERSION, t | 0x80, seq & 0xFF, seq >> 8)) + payload
        signed = head + ts.to_bytes(6, "little")
        head = signed + signature(key, signed, 0 if t == Hello.TYPE else binding)
    return head + zlib.crc32(bytes([SCHEMA_BYTES[t]]), zlib.crc32(head)).to_bytes(4, "little")


class Session:
    """One random session (see the module docstring); :meth:`run` returns the number of
    events and raises AssertionError at the first disagreement."""

    def __init__(self, seed: int, steps: int = 9) -> None:
        rng = random.Random(seed)
        self.rng = rng
        self.seed = seed
        self.steps = steps
        self.key = bytes(rng.randrange(256) for _ in range(32)) if rng.random() < 0.6 else None
        self.datagram = rng.random() < 0.25
        self.settings = FirmwareSettings(
            car_id=rng.randrange(0x10000), batch_size=rng.choice((1, 2, 3, 3)),
            status_period_ms=rng.choice((100, 200, 200, 500)),
            watchdog_ms=rng.choice((300, 500, 500, 800)),
            lease_ms=rng.choice((1000, 2000, 2000)),
            hello_period_ms=rng.choice((500, 1000)),
            min_turning_radius=rng.choice((15.0, 12.5, 20.0)),
            max_speed=rng.choice((15.0, 30.0, 7.5)))
        self.boot_id = rng.getrandbits(32)
        self.boot_ms = rng.randrange(0, 2000)
        self.boots = rng.choice((0, 0, 1, 5))
        self.sessions = [rng.randrange(1, 1 << 32) for _ in range(3)]
        self.ids = [rng.choice((0, 5, 0xFFFF_FFF0, rng.getrandbits(32))) for _ in range(3)]
        self.enc = Encoder(self.key, timestamp_base_ms=1_700_000_000_000 + rng.randrange(10**6),
                           boot_id=self.boot_id)
        self.sent: list[bytes] = []
        self.now = self.boot_ms
        self.big_step = False
        self.seen: set[str] = set()
        """What the session exercised: modes reached, rejection causes, refusals."""

    # ----------------------------------------------------------------- frames
    def _message(self) -> Message:
        rng = self.rng
        r = rng.random()
        s = rng.randrange(3)
        sid = self.sessions[s]
        if r < 0.55:
            step = rng.choice((1, 1, 1, 0, 0, -1, 2, 1 << 31))
            self.ids[s] = (self.ids[s] + step) & 0xFFFF_FFFF
            k = rng.choice((0, 1, -1)) * rng.randrange(0, 30001)
            v = rng.choice((0, 1, 1, 1, -1)) * rng.randrange(0, 10001)
            return Command(sid, self.ids[s], k / 100_000, v / 100)
        if r < 0.68:
            return Estop(sid, rng.choice((0, 1)))
        if r < 0.78:
            return Ping(rng.getrandbits(32), rng.getrandbits(32))
        if r < 0.86:
            return Hello(PROTOCOL_VERSION, rng.randrange(0x10000), rng.getrandbits(32))
        if r < 0.93:
            return AdcBatch(rng.getrandbits(32), rng.randrange(1, 10_000_001),
                            tuple(rng.randrange(1024) for _ in range(rng.randrange(1, 9))))
        if r < 0.96:
            return Pong(rng.getrandbits(32), rng.getrandbits(32))
        return Status(Mode(rng.randrange(4)), rng.randrange(32), rng.randrange(0x10000),
                      rng.getrandbits(32), rng.getrandbits(32), rng.getrandbits(32),
                      rng.getrandbits(32), rng.randrange(0x10000), rng.getrandbits(32),
                      rng.randrange(0x10000))

    def _frame(self, body: bytes) -> bytes:
        return body if self.datagram else b"\x00" + cobs_encode(body) + b"\x00"

    def _bad_fields(self) -> bytes:
        """A frame with a field out of range (CRC and signature valid): malformed."""
        rng = self.rng
        choice = rng.randrange(6)
        if choice == 0:
            t, p = Command.TYPE, struct.pack("<IIhh", 0, 1, 0, 100)             # session 0
        elif choice == 1:
            t, p = Command.TYPE, struct.pack("<IIhh", self.sessions[0], 9, 30001, 0)
        elif choice == 2:
            t, p = Command.TYPE, struct.pack("<IIhh", self.sessions[0], 9, 0, -10001)
        elif choice == 3:
            t, p = Estop.TYPE, struct.pack("<IB", self.sessions[1], 2)
        elif choice == 4:
            t, p = Hello.TYPE, struct.pack("<BHI", 0, 1, 2)
        else:
            t, p = AdcBatch.TYPE, struct.pack("<IIB3H", 0, 33333, 3, 1, 1024, 3)
        ts = self.enc._ts.next(self.now - self.boot_ms)
        return self._frame(_raw_body(t, p, self.key, self.boot_id, self.enc.seq, ts))

    def _chunk(self) -> bytes:
        rng = self.rng
        r = rng.random()
        if self.big_step and self.key is not None and rng.random() < 0.3:
            r = 1.0                   # after a long pause: a frame held back (stale)
        if r < 0.62 or not self.sent:
            data = self._frame(self.enc.body(self._message(), self.now - self.boot_ms))
            self.sent.append(data)
            return data
        if r < 0.70:
            return rng.choice(self.sent)                                  # a replay
        if r < 0.76:
            return self._bad_fields()
        if r < 0.82:                                                      # corrupted
            b = bytearray(rng.choice(self.sent))
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            return bytes(b)
        if r < 0.86:                                                      # garbage
            return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        other = rng.random() if r < 1.0 else 0.0
        msg = self._message()
        seq = self.enc.seq
        if other < 0.3:      # held back: stamped just after the last frame, sent now (stale
            #                  when more than max_age_ms have passed since)
            ts = self.enc._ts.last + 1
            self.enc._ts.last = ts
            body = _raw_body(msg.TYPE, msg.payload(), self.key, self.boot_id, seq, ts)
            self.enc.seq = (seq + 1) & 0xFFFF
        elif other < 0.6:    # signed for another boot
            body = Encoder(self.key or bytes(32), timestamp_base_ms=2_000_000_000_000,
                           boot_id=self.boot_id ^ 1).body(msg, 0)
        elif other < 0.8:    # another key
            body = Encoder(bytes(32), timestamp_base_ms=2_000_000_000_000,
                           boot_id=self.boot_id).body(msg, 0)
        else:                # unsigned
            body = Encoder(None).body(msg, 0)
        return self._frame(body)

    # ------------------------------------------------------------------- run
    def run(self) -> int:
        rng = self.rng
        hals = (SessionHal(self.seed), SessionHal(self.seed))
        fws: tuple[Any, Any] = (
            CFirmware(self.settings, hals[0], self.boot_id, self.key, self.datagram,
                      timestamp_base_ms=self.boots << 32, boot_ms=self.boot_ms),
            Firmware(self.settings, hals[1], self.boot_id, self.key, self.datagram,
                     timestamp_base_ms=self.boots << 32, boot_ms=self.boot_ms))
        events = 0
        for step in range(self.steps):
            r = rng.random()
            if r < 0.3 or step == 0:
                dt = rng.choice((0, 1, 10, 33, 100, 250, 499, 500, 501, 900, 2100))
                self.now += dt
                self.big_step = dt > 2000
                for h in hals:
                    h.t = self.now
                while True:
                    d = fws[1].next_deadline_ms()
                    assert fws[0].next_deadline_ms() == d, self._where(step, "deadline")
                    if d > self.now:
                        break
                    for h in hals:
                        h.t = d
                    for fw in fws:
                        fw.tick(d)
                    events += 1
                for h in hals:
                    h.t = self.now
                for fw in fws:
                    fw.tick(self.now)
            else:
                data = self._chunk()
                self.big_step = False
                if self.datagram:
                    parts = [data]
                else:
                    cuts = sorted(rng.sample(range(1, len(data)), min(len(data) - 1,
                                                                      rng.randrange(0, 3))))
                    parts = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)],
                                                       strict=True)]
                for p in parts:
                    for fw in fws:
                        fw.receive(p, self.now)
            self._compare(fws, hals, step, "event")
            events += 1
        self._compare(fws, hals, self.steps, "end", full=True)
        return events

    def _where(self, step: int, what: str) -> str:
        return (f"session seed {self.seed}, step {step} ({what}), t={self.now}, "
                f"signing={self.key is not None}, datagram={self.datagram}")

    def _compare(self, fws: tuple[Any, Any], hals: tuple[SessionHal, SessionHal], step: int,
                 what: str, full: bool = False) -> None:
        c, p = fws
        where = self._where(step, what)
        oc, op = c.take_output(), p.take_output()
        assert [f.data for f in oc] == [f.data for f in op], \
            f"{where}: output frames differ\n C {[f.msg for f in oc]}\n P {[f.msg for f in op]}"
        assert hals[0].drives == hals[1].drives, f"{where}: actuator values differ"
        assert c.executed == p.executed, f"{where}: executed {c.executed} != {p.executed}"
        assert c.refused == p.refused, f"{where}: refused {c.refused} != {p.refused}"
        assert c.mode_changes == p.mode_changes, \
            f"{where}: mode changes {c.mode_changes} != {p.mode_changes}"
        self.seen.update(m.name for _, m, _ in p.mode_changes)
        if p.refused:
            self.seen.add("refused")
        for fw in fws:
            fw.executed.clear()
            fw.refused.clear()
            fw.mode_changes.clear()
        if not full:
            return
        assert c.drive == p.drive and c.mode == p.mode, f"{where}: drive/mode differ"
        assert (c.last_command_id, c.owner, c.estop, c.commands_refused) == \
            (p.last_command_id, p.owner, p.estop, p.commands_refused), f"{where}: state differs"
        sc, sp = c.stats, p.stats
        self.seen.update(n for n in ("crc_errors", "malformed", "unsigned", "bad_signature",
                                     "replayed", "stale") if getattr(sp, n))
        for name in ("frames", "crc_errors", "malformed", "unsigned", "bad_signature",
                     "replayed", "stale", "lost", "duplicated", "reordered", "restarts"):
            assert getattr(sc, name) == getattr(sp, name), \
                f"{where}: stats.{name} {getattr(sc, name)} != {getattr(sp, name)}"
