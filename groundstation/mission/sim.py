"""``simulate(...)``: a whole mission in lockstep with ``firmware-sim --lockstep``."""

from __future__ import annotations

from typing import Any


def simulate(**kwargs: Any) -> dict[str, Any]:
    raise NotImplementedError("groundstation sim: waiting for the emulator's lockstep mode")
