"""What the ground station does with the car's ``Status`` (and with a car that does not move).

- :func:`signing_problem`: the link's keys do not match (the car requires signing and we have
  no key, or its frames fail our key's check, or it does not sign while we do): the mission
  must not start; one line saying what to fix.
- :func:`status_hold`: the car's own reasons to hold the mission (emergency stop latched,
  collision, low battery, failsafe), as the text the executive says and records.
- :class:`MotionWatch`: a car commanded to move that the camera does not see moving within
  ``timeout_s`` (1 s) holds the mission for ``hold_s`` with a message, then tries again.

Pure: messages, link counters and poses in, strings out; times in the ground clock's s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from groundstation.errors import UsageError
from protocol.messages import Mode, Status, StatusFlag

__all__ = ["MotionWatch", "SigningMismatch", "signing_problem", "status_hold"]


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


def status_hold(status: Status | None) -> str:
    """The hold the car's Status asks for ("" = none), most serious first."""
    if status is None:
        return ""
    f = StatusFlag(status.flags)
    if status.mode == Mode.ESTOP or f & StatusFlag.ESTOP:
        return ("emergency stop latched in the car (release: key r, or groundstation stop "
                "--release)")
    if f & StatusFlag.COLLISION:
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
    newest camera position (x, y cm, or None). When the commanded speed has been at least
    ``min_speed`` for ``timeout_s`` and the camera saw the car move less than ``min_move_cm``
    since the command started, it returns the hold message for ``hold_s``; then it watches
    anew. ``events`` counts the holds."""

    timeout_s: float = 1.0
    min_speed: float = 1.0
    min_move_cm: float = 1.0
    hold_s: float = 2.0
    _since: float | None = None
    _origin: tuple[float, float] | None = None
    _held_until: float | None = None
    events: int = 0

    def update(self, now: float, commanded_speed: float,
               position: tuple[float, float] | None) -> str:
        if self._held_until is not None:
            if now < self._held_until:
                return self._message()
            self._held_until = None
            self._since = None
        if abs(commanded_speed) < self.min_speed or position is None:
            self._since = None
            return ""
        if self._since is None:
            self._since, self._origin = now, position
            return ""
        assert self._origin is not None
        moved = math.hypot(position[0] - self._origin[0], position[1] - self._origin[1])
        if moved >= self.min_move_cm:
            self._since, self._origin = now, position
            return ""
        if now - self._since >= self.timeout_s:
            self._held_until = now + self.hold_s
            self.events += 1
            return self._message()
        return ""

    def _message(self) -> str:
        return (f"the car was commanded to move but the camera has not seen it move "
                f"{self.min_move_cm:g} cm in {self.timeout_s:g} s (wheels blocked, motor "
                "off, or the tag is on another car?)")
