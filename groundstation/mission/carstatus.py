"""What the ground station does with the car's ``Status`` (and with a car that does not move).

- :func:`signing_problem`: the link's keys do not match (the car requires signing and we have
  no key, or its frames fail our key's check, or it does not sign while we do): the mission
  must not start; one line saying what to fix.
- :func:`status_hold`: the car's own reasons to hold the mission (emergency stop latched,
  collision, low battery, failsafe), as the text the executive says and records;
  :class:`StatusWatch` holds on a new collision for 2 s only, then lets the controller back
  off.
- :class:`MotionWatch`: a car commanded to move that the camera does not see moving within
  ``timeout_s`` (1 s) holds the mission for ``hold_s`` with a message, then tries again.

Pure: messages, link counters and poses in, strings out; times in the ground clock's s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from groundstation.errors import UsageError
from protocol.messages import Mode, Status, StatusFlag

__all__ = ["MotionWatch", "SigningMismatch", "StatusWatch", "signing_problem", "status_hold"]


class SigningMismatch(UsageError):
    """The car's signing does not match ours: the start is refused (exit 2)."""


def signing_problem(*, have_key: bool, status: Status | None, car_id: int | None,
                    valid_frames: int, unsigned: int, bad_signature: int) -> str | None:
    """The one-line error when the link's signing cannot work, else None.

    ``status``: the car's last Status (None if none was accepted); ``valid_frames``,
    ``unsigned``, ``bad_signature``: the receiving link's counters (frames accepted, rejected
    for a missing and for a wrong signature)."""
    car = f"car {car_id}" if car_id is not None else "the car"
    if status is not None and not have_key and status.flags & StatusFlag.SIGNING:
        return (f"{car} requires signed commands (its Status has the SIGNING flag) and no "
                "--key was given: run with --key FILE (the car's key)")
    if have_key and valid_frames == 0 and bad_signature >= 3:
        return (f"{car}'s frames fail the signature check with --key ({bad_signature} "
                "rejected): the car has another key; provision the same key file on both")
    if have_key and valid_frames == 0 and unsigned >= 3:
        return (f"{car} does not sign its frames ({unsigned} unsigned frames rejected) but "
                "--key was given: provision the key into the car, or run without --key")
    return None


def status_hold(status: Status | None, *, ignore_collision: bool = False) -> str:
    """The hold the car's Status asks for ("" = none), most serious first."""
    if status is None:
        return ""
    f = StatusFlag(status.flags)
    if status.mode == Mode.ESTOP or f & StatusFlag.ESTOP:
        return ("emergency stop latched in the car (release: key r, or groundstation stop "
                "--release)")
    if f & StatusFlag.COLLISION and not ignore_collision:
        return f"the car reports a collision (bumper pressed; {status.collisions} so far)"
    if f & StatusFlag.LOW_BATTERY:
        return f"the car's battery is low ({status.battery_mv} mV): charge it"
    if status.mode == Mode.FAILSAFE:
        return "the car is in failsafe (its command watchdog stopped it)"
    return ""


@dataclass
class MotionWatch:
    """Says when a car commanded to move is not seen moving.

    Feed :meth:`update` every control period with the speed last commanded (cm/s) and the
    newest camera pose as (x cm, y cm, t s: when it was taken), or None. Once the commanded
    speed has been at least ``min_speed`` since ``t0`` and the camera has seen the car at a
    time ``timeout_s`` after ``t0`` less than ``min_move_cm`` from where it was at ``t0``, it
    returns the hold message for ``hold_s``; then it watches anew. Judged on the poses' own
    times, so a camera that lags (a loaded machine) delays the verdict instead of faking
    one. ``events`` counts the holds."""

    timeout_s: float = 1.0
    min_speed: float = 1.0
    min_move_cm: float = 1.0
    hold_s: float = 2.0
    _since: float | None = None
    _origin: tuple[float, float] | None = None
    _held_until: float | None = None
    events: int = 0

    def update(self, now: float, commanded_speed: float,
               pose: tuple[float, float, float] | None) -> str:
        if self._held_until is not None:
            if now < self._held_until:
                return self._message()
            self._held_until = None
            self._since = None
        if abs(commanded_speed) < self.min_speed or pose is None:
            self._since = None
            return ""
        x, y, t = pose
        if self._since is None:
            self._since, self._origin = now, (x, y)
            return ""
        assert self._origin is not None
        moved = math.hypot(x - self._origin[0], y - self._origin[1])
        if moved >= self.min_move_cm:
            self._since, self._origin = now, (x, y)
            return ""
        if t - self._since >= self.timeout_s:
            self._held_until = now + self.hold_s
            self.events += 1
            return self._message()
        return ""

    def _message(self) -> str:
        return (f"the car was commanded to move but the camera has not seen it move "
                f"{self.min_move_cm:g} cm in {self.timeout_s:g} s (wheels blocked, motor "
                "off, or the tag is on another car?)")


@dataclass
class StatusWatch:
    """:func:`status_hold` with memory: a new collision (the car's ``collisions`` counter
    rose, or the COLLISION flag came on) holds for ``collision_hold_s`` and then lets the
    controller back the car off even while the bumper is still pressed (holding until it is
    released would leave the car pressed against the obstacle for good)."""

    collision_hold_s: float = 2.0
    _collisions: int | None = None
    _pressed: bool = False
    _until: float = -math.inf

    def update(self, now: float, status: Status | None) -> str:
        if status is None:
            return ""
        pressed = bool(status.flags & StatusFlag.COLLISION)
        new = (self._collisions is not None and status.collisions > self._collisions) or \
            (pressed and not self._pressed)
        self._collisions, self._pressed = status.collisions, pressed
        if new:
            self._until = now + self.collision_hold_s
        hold = status_hold(status)
        if hold.startswith("the car reports a collision"):
            if now < self._until:
                return hold
            return status_hold(status, ignore_collision=True)
        return hold
