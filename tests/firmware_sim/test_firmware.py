"""Firmware behaviour in lockstep: watchdog (as ArduPilot's autotest checks failsafes),
saturation, collisions, signing, Hello/Ping/Pong, the ADC rate, restarts."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest

from firmware_sim.config import Arena, Polygon, load_arena, load_floor, load_testbed
from firmware_sim.firmware import FirmwareSettings
from firmware_sim.world import World, WorldSettings
from protocol.messages import AdcBatch, Hello, Mode, Ping, Pong, StatusFlag

from .helpers import Ground

ROOT = Path(__file__).resolve().parents[2]


def _world(floor_toml: Path, start: tuple[float, float, float] = (70.0, 20.0, 90.0),
           arena: Arena | None = None, **kw: object) -> World:
    tb = load_testbed()
    settings = WorldSettings(camera=False, **kw)  # type: ignore[arg-type]
    return World(arena or load_arena(ROOT / "arenas" / "paper-like.toml"),
                 load_floor(floor_toml), tb, (start[0], start[1], math.radians(start[2])),
                 settings)


def _modes(w: World) -> list[tuple[int, str]]:
    return [(r["t_ms"], r["mode"]) for r in w.truth_records if r["type"] == "mode"]


def test_hello_at_boot_and_pong(floor_toml: Path) -> None:
    w = _world(floor_toml, seed=3)
    g = Ground(w)
    g.step(50)
    assert isinstance(g.frames[0].msg, Hello)
    assert g.frames[0].msg.boot_id == w.firmware.boot_id
    g.send(Ping(nonce=77, t_ms=1234))
    g.step(10)
    pongs = [f.msg for f in g.frames if isinstance(f.msg, Pong)]
    assert pongs == [Pong(77, 1234)]
    assert g.statuses()[-1].mode == Mode.IDLE
    # after contact no more periodic Hello; a Hello from the ground is answered
    n = len([f for f in g.frames if isinstance(f.msg, Hello)])
    g.step(3000)
    assert len([f for f in g.frames if isinstance(f.msg, Hello)]) == n
    g.send(Hello(1, 0, 99))
    g.step(10)
    hellos = [f.msg for f in g.frames if isinstance(f.msg, Hello)]
    assert len(hellos) == n + 1 and hellos[-1].boot_id == w.firmware.boot_id


def test_watchdog_gaps_like_ardupilot(floor_toml: Path) -> None:
    w = _world(floor_toml, seed=1)
    g = Ground(w)
    g.step(100)
    # 0.3 s gaps between commands: never triggers
    for _ in range(10):
        g.command(0.0, 5.0)
        g.step(300)
    assert [m for _, m in _modes(w)] == ["DRIVING"]
    assert all(s.mode == Mode.DRIVING for s in g.statuses()[-5:])
    # 0.6 s gap: failsafe within 0.55 s of the last valid command
    last_cmd = w.t_ms
    g.command(0.02, 8.0)
    g.step(550)
    held_at = w.pose()           # 0.55 s after the last valid command
    g.step(50)
    t_fail, mode = _modes(w)[-1]
    assert mode == "FAILSAFE"
    print(f"watchdog: failsafe {t_fail - last_cmd} ms after the last valid command")
    assert 500 <= t_fail - last_cmd <= 550
    assert w.drive == (0.0, 0.0)
    st = g.statuses()[-1]
    assert st.mode == Mode.FAILSAFE and st.flags & StatusFlag.WATCHDOG
    # the car is held: it comes to rest and stays
    g.step(1000)
    parked = w.pose()
    # held within 0.55 s: from then on the braking car moves less than 2 mm
    print(f"watchdog: moved {10 * math.dist(held_at[:2], parked[:2]):.2f} mm after 0.55 s")
    assert math.dist(held_at[:2], parked[:2]) < 0.2
    g.step(2000)
    assert math.dist(parked[:2], w.pose()[:2]) < 1e-9 and w.vehicle.state.v == 0.0
    # resume only on a fresh command: repeating the last id does nothing
    g.command(0.0, 8.0, command_id=st.last_command_id)
    g.step(300)
    assert w.mode == Mode.FAILSAFE and math.dist(parked[:2], w.pose()[:2]) < 1e-9
    g.command(0.0, 8.0)
    g.step(300)
    assert w.mode == Mode.DRIVING and math.dist(parked[:2], w.pose()[:2]) > 0.5
    assert g.statuses()[-1].flags & StatusFlag.WATCHDOG == 0


def test_watchdog_doubled_timeout_midpoint(floor_toml: Path) -> None:
    fw = FirmwareSettings(watchdog_ms=1000)
    w = _world(floor_toml, seed=2, firmware=fw)
    g = Ground(w)
    g.step(100)
    g.command(0.0, 5.0)
    t0 = w.t_ms
    g.step(500)          # the midpoint of the doubled timeout
    assert w.mode == Mode.DRIVING and w.drive == (5.0, 0.0)
    g.step(550)
    t_fail = _modes(w)[-1][0]
    assert w.mode == Mode.FAILSAFE and 1000 <= t_fail - t0 <= 1050


def test_steering_and_speed_saturate(floor_toml: Path) -> None:
    w = _world(floor_toml, start=(70.0, 20.0, 0.0), seed=4,
               arena=Arena("empty", (140.0, 140.0), ()))
    g = Ground(w)
    g.step(50)
    g.command(0.25, 40.0)
    g.step(50)
    ex = [r for r in w.truth_records if r["type"] == "command"][-1]
    assert ex["speed"] == 15.0 and abs(ex["curvature"] - 1 / 15) < 1e-12
    for _ in range(6):
        g.command(0.25, 40.0)
        g.step(300)
    assert abs(w.vehicle.state.kappa - 1 / 15) < 1e-4
    assert 14.0 < w.vehicle.state.v <= 15.0
    g.command(-0.3, -60.0)
    g.step(50)
    ex = [r for r in w.truth_records if r["type"] == "command"][-1]
    assert ex["speed"] == -15.0 and abs(ex["curvature"] + 1 / 15) < 1e-12


def test_collision_stops_car_and_is_reported(floor_toml: Path) -> None:
    arena = Arena("wall", (140.0, 140.0),
                  (Polygon(((60.0, 0.0), (70.0, 0.0), (70.0, 140.0), (60.0, 140.0))),))
    w = _world(floor_toml, start=(40.0, 70.0, 0.0), seed=5, arena=arena)
    g = Ground(w)
    g.step(50)
    for _ in range(12):
        g.command(0.0, 15.0)
        g.step(250)
    hits = [r for r in w.truth_records if r["type"] == "collision"]
    assert len(hits) == 1 and hits[0]["with"] == "obstacle[0]"
    assert w.vehicle.state.x + 3.5 <= 60.0 and w.vehicle.state.v == 0.0
    st = g.statuses()[-1]
    assert st.collisions == 1 and st.flags & StatusFlag.COLLISION
    # the status went out at once (within a tick of the collision)
    t_hit = hits[0]["t_ms"]
    first = next(s for s in g.statuses() if s.collisions == 1)
    assert 0 <= first.uptime_ms - t_hit <= 5


def test_adc_rate_and_batches(floor_toml: Path) -> None:
    w = _world(floor_toml, seed=6)
    g = Ground(w)
    g.step(10_000)
    batches = [f.msg for f in g.frames if isinstance(f.msg, AdcBatch)]
    times = [b.t0_ms + i * b.period_us / 1000 for b in batches for i in range(len(b.samples))]
    assert all(1 <= len(b.samples) <= 3 for b in batches)
    rate = (len(times) - 1) / ((times[-1] - times[0]) / 1000)
    assert abs(rate - 30.0) < 0.05
    heart = [s.uptime_ms for s in g.statuses()]
    gaps = [b - a for a, b in itertools.pairwise(heart)]
    assert max(gaps) <= 500 and len(heart) >= 2 * 10
    # the truth log holds every sample with its true gray and ADC
    adc = [r for r in w.truth_records if r["type"] == "adc"]
    sent = [s for b in batches for s in b.samples]
    assert [r["adc"] for r in adc][:len(sent)] == sent and len(adc) - len(sent) < 3


def test_signing_enforced_with_key(floor_toml: Path) -> None:
    key = bytes(range(32))
    w = _world(floor_toml, seed=7, key=key)
    bad = Ground(w)                 # no key: unsigned frames
    bad.step(50)
    bad.command(0.0, 10.0)
    bad.step(300)
    assert w.mode == Mode.IDLE
    good = Ground(w, key=key)
    good.send(Hello(2, 0, 1234))   # a ground station starts with a Hello; the car answers
    good.command(0.0, 10.0)
    good.step(300)
    assert w.mode == Mode.DRIVING
    assert isinstance(good.frames[0].msg, Hello) and good.dec.boot_id == w.firmware.boot_id
    st = good.statuses()[-1]
    assert st.flags & StatusFlag.SIGNING and st.frames_rejected >= 1 and st.frames_rx >= 1
    assert all(f.signed for f in good.frames)


def test_restart_fault_new_boot(floor_toml: Path) -> None:
    from firmware_sim.faults import FaultProfile, Restart
    w = _world(floor_toml, seed=8, faults=FaultProfile(restarts=(Restart(2.0, 0.5),)))
    g = Ground(w)
    for _ in range(12):
        g.command(0.0, 5.0)
        g.step(300)
    hellos = [f.msg for f in g.frames if isinstance(f.msg, Hello)]
    assert len(hellos) == 2 and hellos[0].boot_id != hellos[1].boot_id
    boots = [r for r in w.truth_records if r["type"] == "boot"]
    assert [b["t_ms"] for b in boots] == [0, 2500]
    assert boots[1]["boot_id"] == hellos[1].boot_id
    # nothing from the car while it is off
    assert not [r for r in w.truth_records if r["type"] == "adc" and 2000 < r["t_ms"] < 2500]
    assert g.dec.stats.restarts == 1
    # after the reboot the car is idle until a command arrives, then drives again
    modes = _modes(w)
    assert any(m == "DRIVING" and t > 2500 for t, m in modes)


@pytest.mark.parametrize("datagram", [False, True])
def test_every_dropped_frame_is_logged(floor_toml: Path, datagram: bool) -> None:
    from firmware_sim.faults import FaultProfile, LinkFaultParams
    from firmware_sim.sensor import Window
    up = LinkFaultParams(loss=0.08, burst_enter=0.02, burst_exit=0.4, corrupt=0.03,
                         delay_ms=15, jitter_ms=10)
    down = LinkFaultParams(loss=0.1, corrupt=0.05)
    prof = FaultProfile(up=up, down=down, blackouts=(Window(4.0, 5.0),))
    w = _world(floor_toml, seed=9, faults=prof, datagram=datagram)
    g = Ground(w, datagram=datagram)
    for _ in range(100):
        g.command(0.01, 4.0)
        g.step(100)
    g.step(1000)   # drain
    last = g.dec.stats.last_seq
    assert last is not None
    ups = [r for r in w.truth_records if r.get("dir") == "up" and r["type"] in ("drop", "corrupt")
           and r["seq"] is not None and r["seq"] < last]
    drops = [r for r in ups if r["type"] == "drop"]
    assert {r["reason"] for r in drops} >= {"loss", "burst", "blackout"}
    st = g.dec.stats
    assert st.lost == len(ups)
    assert st.crc_errors + st.malformed == len([r for r in ups if r["type"] == "corrupt"])
    # downlink: what the car accepted equals what was sent minus what was dropped/corrupted
    sent = g.enc.seq
    down_bad = [r for r in w.truth_records if r.get("dir") == "down"
                and r["type"] in ("drop", "corrupt")]
    assert w.firmware.stats.frames == sent - len(down_bad)
    assert w.firmware.stats.rejected == len([r for r in down_bad if r["type"] == "corrupt"])
