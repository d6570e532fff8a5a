"""Protocol version 2's command state machine in lockstep (docs/protocol.md section 7): the
session lease, the wrapping fresh-id rule, the watchdog's drive cut, the e-stop latch and the
boot binding of signatures."""

from __future__ import annotations

import math
from pathlib import Path

from firmware_sim.config import Arena, load_floor, load_testbed
from firmware_sim.faults import FaultProfile, Restart
from firmware_sim.firmware import newer
from firmware_sim.world import World, WorldSettings
from protocol.messages import Command, Hello, Mode, Status, StatusFlag

from .helpers import Ground

U32 = 0xFFFF_FFFF
OTHER = 0x0B0B_0B0B


def _world(floor_toml: Path, **kw: object) -> World:
    settings = WorldSettings(camera=False, **kw)  # type: ignore[arg-type]
    return World(Arena("empty", (140.0, 140.0), ()), load_floor(floor_toml), load_testbed(),
                 (70.0, 20.0, math.pi / 2), settings)


def _truth(w: World, kind: str) -> list[dict[str, object]]:
    return [r for r in w.truth_records if r["type"] == kind]


def _still(w: World, ms: int, g: Ground) -> float:
    """Distance (cm) the car moves during ``ms`` ms of lockstep time."""
    a = w.pose()
    g.step(ms)
    return math.dist(a[:2], w.pose()[:2])


def test_newer_is_the_wrapping_int32_compare() -> None:
    assert newer(2, 1) and not newer(1, 2) and not newer(5, 5)
    assert newer(0, U32) and newer(1, U32 - 5) and not newer(U32, 0)
    assert newer(0x7FFF_FFFF, 0) and not newer(0x8000_0000, 0) and not newer(0, 0x8000_0000)


def test_second_session_is_refused_while_the_lease_is_held(floor_toml: Path) -> None:
    w = _world(floor_toml, seed=1)
    a, b = Ground(w), Ground(w, session_id=OTHER)
    a.step(20)
    a.command(0.0, 10.0)
    a.step(100)
    assert w.mode == Mode.DRIVING and w.drive == (10.0, 0.0)
    assert a.statuses()[-1].session_id == a.session_id
    n = len(a.statuses())
    b.command(0.02, -5.0, command_id=1)           # a second station, its first command
    got = a.step(1)                                # the refusal's Status goes out at once
    st = [f.msg for f in got if isinstance(f.msg, Status)]
    assert st and st[0].session_id == a.session_id and st[0].commands_refused == 1
    assert len(a.statuses()) > n and w.drive == (10.0, 0.0) and w.mode == Mode.DRIVING
    assert _truth(w, "refused") == [{"t_ms": 120, "type": "refused", "session": OTHER,
                                     "owner": a.session_id, "id": 1}]
    # a refused session cannot release or feed anything: A's watchdog still runs
    a.step(600)
    assert w.mode == Mode.FAILSAFE
    # once A's lease expired (2 s after its last command) B takes the car, any id is fresh
    b.command(0.0, 6.0, command_id=77)
    a.step(5)
    assert w.mode == Mode.FAILSAFE, "still A's lease: 705 ms after its last command"
    a.step(1300)
    b.command(0.0, 6.0, command_id=1)
    a.step(50)
    assert w.mode == Mode.DRIVING and w.drive == (6.0, 0.0)
    st = a.statuses()[-1]
    assert st.session_id == OTHER and st.commands_refused == 2 and st.last_command_id == 1


def test_failsafe_resumes_only_on_a_newer_id_across_the_wrap(floor_toml: Path) -> None:
    w = _world(floor_toml, seed=2)
    g = Ground(w)
    g.step(20)
    g.command(0.0, 10.0, command_id=U32 - 1)
    g.step(100)
    t_last = w.t_ms - 100
    assert w.mode == Mode.DRIVING
    # older ids while driving are ignored and do not feed the watchdog
    for cid in (U32 - 3, U32 - 2, 5 + 0x8000_0000):
        g.command(0.05, 3.0, command_id=cid)
        g.step(100)
        assert w.drive == (10.0, 0.0)
    g.step(250)
    trips = [r for r in _truth(w, "mode") if r["mode"] == "FAILSAFE"]
    assert len(trips) == 1 and trips[0]["t_ms"] == t_last + 500
    assert w.drive == (0.0, 0.0) and g.statuses()[-1].flags & StatusFlag.WATCHDOG
    g.step(200)
    assert w.vehicle.state.v == 0.0
    # the same id and older ids keep a failsafe car stopped (each within the lease)
    for cid in (U32 - 1, U32 - 1, U32 - 7, U32 - 1, 0x8000_0000 - 2):
        g.command(0.0, 10.0, command_id=cid)
        assert _still(w, 300, g) == 0.0 and w.mode == Mode.FAILSAFE
    # 2.4 s after the last new setpoint: the repeats kept the lease, a repeat still holds
    g.command(0.0, 10.0, command_id=U32 - 1)
    assert _still(w, 300, g) == 0.0 and w.mode == Mode.FAILSAFE
    # a newer id across the wrap drives again
    g.command(0.0, 10.0, command_id=2)
    assert _still(w, 300, g) > 1.0 and w.mode == Mode.DRIVING
    st = g.statuses()[-1]
    assert st.last_command_id == 2 and not st.flags & StatusFlag.WATCHDOG
    assert [r["id"] for r in _truth(w, "command")] == [U32 - 1, 2]


def test_the_drive_is_cut_in_the_tick_the_watchdog_trips(floor_toml: Path) -> None:
    """The firmware zeroes the drive in the tick it trips, and the body integrates the cut
    from that ms on: the car stands still 30 ms later (docs/emulator.md)."""
    w = _world(floor_toml, seed=3)
    g = Ground(w)
    g.step(20)
    for _ in range(8):
        g.command(0.0, 15.0)
        g.step(200)
    t_cmd = w.t_ms - 200
    w.step(t_cmd + 499 - w.t_ms)
    assert w.mode == Mode.DRIVING and w.drive == (15.0, 0.0)
    v0, y0 = w.vehicle.state.v, w.pose()[1]
    assert v0 > 14.0
    w.step(1)
    assert w.mode == Mode.FAILSAFE and w.drive == (0.0, 0.0)
    assert w.vehicle.state.v < v0 - 2.0, "the physics step of the trip's ms already brakes"
    t_trip = w.t_ms
    while w.vehicle.state.v != 0.0:
        w.step(1)
    print(f"watchdog: standstill {w.t_ms - t_trip} ms after the trip from {v0:.1f} cm/s, "
          f"{10 * (w.pose()[1] - y0):.2f} mm")
    assert w.t_ms - t_trip <= 35 and w.pose()[1] - y0 < 0.2   # the pure lag: 105 ms, 2.6 mm


def test_estop_latch(floor_toml: Path) -> None:
    w = _world(floor_toml, seed=4)
    a, b = Ground(w), Ground(w, session_id=OTHER)
    a.step(20)
    a.command(0.0, 10.0)
    a.step(300)
    assert w.mode == Mode.DRIVING
    # an engage from another session is accepted and cuts the drive in the same call
    b.estop(True)
    assert w.drive == (0.0, 0.0) and w.firmware.mode == Mode.ESTOP
    got = a.step(1)
    st = [f.msg for f in got if isinstance(f.msg, Status)]
    assert st and st[0].mode == Mode.ESTOP and st[0].flags & StatusFlag.ESTOP
    a.step(100)
    # commands of the owner, newer ids included, do not move it while latched
    for _ in range(5):
        a.command(0.0, 10.0)
        assert _still(w, 300, a) < 0.3 and w.mode == Mode.ESTOP
    assert w.vehicle.state.v == 0.0 and a.statuses()[-1].last_command_id == 1
    # no watchdog while latched, and the lease is kept by the owner's commands:
    # a release from another session is refused
    b.estop(False)
    a.step(1)
    st2 = a.statuses()[-1]
    assert w.mode == Mode.ESTOP and st2.commands_refused == 1 and st2.session_id == a.session_id
    # the owner releases: IDLE, the flag cleared, a Status at once; the repeat does not drive
    a.estop(False)
    got = a.step(1)
    st3 = [f.msg for f in got if isinstance(f.msg, Status)]
    assert st3 and st3[-1].mode == Mode.IDLE and not st3[-1].flags & StatusFlag.ESTOP
    a.command(0.0, 10.0, command_id=1)   # the last executed id: not newer
    assert _still(w, 300, a) == 0.0 and w.mode == Mode.IDLE
    # a newer id (than the last executed one) drives again
    a.command(0.0, 10.0)
    assert _still(w, 300, a) > 1.0 and w.mode == Mode.DRIVING
    modes = [r["mode"] for r in _truth(w, "mode")]
    assert modes == ["DRIVING", "ESTOP", "IDLE", "DRIVING"]


def test_estop_survives_the_ground_station_restart(floor_toml: Path) -> None:
    """The latch lives in the car: a new session (a restarted ground station) cannot drive it
    before a release, and takes over after the old lease expired."""
    w = _world(floor_toml, seed=5)
    a = Ground(w)
    a.step(20)
    a.command(0.0, 10.0)
    a.step(100)
    a.estop(True)
    a.step(2500)                    # the old station is gone; its lease expired
    b = Ground(w, session_id=OTHER)
    b.command(0.0, 10.0)            # takes the ownership, does not drive
    assert _still(w, 300, b) == 0.0 and w.mode == Mode.ESTOP
    b.estop(False)
    b.step(5)
    assert w.mode == Mode.IDLE
    b.command(0.0, 10.0, command_id=1)      # its first command after the release is fresh
    assert _still(w, 300, b) > 1.0 and w.mode == Mode.DRIVING
    assert b.statuses()[-1].session_id == OTHER


def test_a_command_signed_before_a_reboot_never_moves_the_car_after_it(floor_toml: Path) -> None:
    key = bytes(range(32))
    prof = FaultProfile(restarts=(Restart(1.0, 0.2),))
    w = _world(floor_toml, seed=6, key=key, faults=prof)
    g = Ground(w, key=key)
    g.send(Hello(2, 0, 99))
    g.step(20)
    assert g.dec.boot_id == w.firmware.boot_id != 0
    old_boot = w.firmware.boot_id
    g.command(0.0, 10.0)
    g.step(100)
    # what an attacker records: the next command's frame, as it goes over the air
    frame = g.enc.encode(Command(g.session_id, 2, 0.0, 12.0), w.t_ms)
    w.send_to_car(frame)
    g.step(300)
    assert w.mode == Mode.DRIVING and w.drive == (12.0, 0.0)
    g.step(900)                    # the car reboots at 1.0 s, back at 1.2 s
    assert w.firmware.boot_id != old_boot and w.mode == Mode.IDLE
    assert g.dec.boot_id == w.firmware.boot_id      # its new Hello rebound the decoder
    rejected = w.firmware.stats.bad_signature
    for _ in range(5):             # the replayed command, again and again
        w.send_to_car(frame)
        assert _still(w, 200, g) == 0.0 and w.mode == Mode.IDLE
    assert w.firmware.stats.bad_signature == rejected + 5 and w.firmware.stats.replayed == 0
    assert [r for r in _truth(w, "command") if int(str(r["t_ms"])) > 1000] == []
    # a fresh command signed for the new boot drives
    g.bind()
    g.command(0.0, 10.0)
    assert _still(w, 300, g) > 1.0 and w.mode == Mode.DRIVING
