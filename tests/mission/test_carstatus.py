"""The car's Status as the mission reads it: which flags hold and why, a collision's hold that
ends so the controller can back off, a car that does not move, and signing mismatches."""

from __future__ import annotations

from groundstation.mission.carstatus import (
    MotionWatch,
    StatusWatch,
    signing_problem,
    status_hold,
)
from protocol.messages import Mode, Status, StatusFlag


def status(mode: Mode = Mode.IDLE, flags: int = 0, battery_mv: int = 4000,
           collisions: int = 0) -> Status:
    return Status(mode=mode, flags=flags, battery_mv=battery_mv, frames_rx=10,
                  frames_rejected=0, last_command_id=3, uptime_ms=1000,
                  collisions=collisions, session_id=0, commands_refused=0)


def test_status_holds_say_why() -> None:
    assert status_hold(None) == ""
    assert status_hold(status()) == ""
    assert status_hold(status(Mode.DRIVING)) == ""
    assert "emergency stop latched" in status_hold(status(Mode.ESTOP, StatusFlag.ESTOP))
    assert "collision" in status_hold(status(flags=StatusFlag.COLLISION, collisions=1))
    assert "battery is low (3400 mV)" in status_hold(status(flags=StatusFlag.LOW_BATTERY,
                                                            battery_mv=3400))
    assert "failsafe" in status_hold(status(Mode.FAILSAFE, StatusFlag.WATCHDOG))
    # the most serious first
    both = status(Mode.ESTOP, StatusFlag.ESTOP | StatusFlag.LOW_BATTERY)
    assert "emergency stop" in status_hold(both)
    assert status_hold(status(flags=StatusFlag.SIGNING)) == ""


def test_a_collision_holds_2_s_then_lets_the_controller_back_off() -> None:
    w = StatusWatch(collision_hold_s=2.0)
    assert w.update(0.0, status()) == ""
    pressed = status(flags=StatusFlag.COLLISION, collisions=1)
    assert "collision" in w.update(1.0, pressed)
    assert "collision" in w.update(2.9, pressed)
    assert w.update(3.1, pressed) == ""          # still pressed: backing off is allowed
    assert "collision" in w.update(4.0, status(flags=StatusFlag.COLLISION, collisions=2))
    low = status(flags=StatusFlag.COLLISION | StatusFlag.LOW_BATTERY, collisions=2)
    assert "battery" in w.update(7.0, low)       # other holds stay


def test_motion_watch_holds_a_car_that_does_not_move() -> None:
    w = MotionWatch(timeout_s=1.0, hold_s=2.0)
    t = 0.0
    msg = ""
    while t < 3.0 and not msg:                   # commanded 10 cm/s, seen standing
        msg = w.update(t, 10.0, (50.0, 50.0, t - 0.05))
        t += 0.05
    assert "has not seen it move" in msg
    assert 1.0 <= t <= 1.2
    assert w.update(t + 1.0, 0.0, (50.0, 50.0, t)) != ""       # held for 2 s
    assert w.update(t + 2.1, 0.0, (50.0, 50.0, t)) == ""
    assert w.events == 1


def test_motion_watch_passes_a_moving_car_and_a_lagging_camera() -> None:
    w = MotionWatch()
    for i in range(100):                          # 5 s at 10 cm/s, seen moving
        t = 0.05 * i
        assert w.update(t, 10.0, (10.0 + 10.0 * t, 50.0, t - 0.05)) == ""
    w2 = MotionWatch()
    for i in range(60):                           # the camera's newest pose is stuck at t=0
        assert w2.update(0.05 * i, 10.0, (50.0, 50.0, 0.0)) == ""
    w3 = MotionWatch()
    for i in range(60):                           # commanded speed 0: never a hold
        assert w3.update(0.05 * i, 0.0, (50.0, 50.0, 0.05 * i)) == ""


def test_signing_problems_are_named() -> None:
    signing = status(flags=StatusFlag.SIGNING)
    assert "requires signed commands" in str(signing_problem(
        have_key=False, status=signing, car_id=3, valid_frames=5, unsigned=0,
        bad_signature=0))
    assert "another key" in str(signing_problem(
        have_key=True, status=None, car_id=None, valid_frames=0, unsigned=0, bad_signature=4))
    assert "does not sign" in str(signing_problem(
        have_key=True, status=None, car_id=None, valid_frames=0, unsigned=5, bad_signature=0))
    assert signing_problem(have_key=True, status=signing, car_id=3, valid_frames=9,
                           unsigned=0, bad_signature=0) is None
    assert signing_problem(have_key=False, status=status(), car_id=3, valid_frames=9,
                           unsigned=0, bad_signature=0) is None
