"""``groundstation stop``: latch (or release) the car's emergency stop from any terminal."""

from __future__ import annotations

import argparse
import math
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "stop", help="latch or release the car's emergency stop",
        description="Send the car an emergency stop (protocol message Estop): the car stops "
        "at once and holds, latched in its firmware, until a release; it stays stopped "
        "across ground-station restarts. Any ground station may latch it; a release from "
        "another session than the one driving the car is refused while that session's "
        "lease is held (release it there with the key r, or after that ground station "
        "has ended). Exit 0 when the car's Status confirms, 1 when it does not within "
        "--timeout.")
    p.add_argument("--link", required=True, metavar="URL",
                   help="the car's link (a Zenoh URL can be shared with the running ground "
                        "station; a serial port cannot)")
    p.add_argument("--release", action="store_true", help="release the latch instead")
    p.add_argument("--key", metavar="FILE", help="signing key (needed on a signed link)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="give up after S seconds without the car's confirmation (default 5)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from groundstation.clock import RealClock
    from groundstation.commands.run import read_key
    from groundstation.errors import UsageError
    from groundstation.io.link import LinkManager, LinkSettings
    from protocol.messages import Mode, Status, StatusFlag

    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise UsageError(f"--timeout {args.timeout}: must be > 0")
    key = read_key(args.key) if args.key else None
    engage = not args.release
    clock = RealClock()
    status: list[Status] = []

    def on_frame(rx: Any) -> None:
        if isinstance(rx.frame.msg, Status):
            status.append(rx.frame.msg)

    lm = LinkManager(args.link, clock, LinkSettings(key=key), on_frame=on_frame)
    what = "latched" if engage else "released"
    try:
        t0 = clock.monotonic()
        sent_at = -math.inf
        refused0: int | None = None
        while clock.monotonic() - t0 < args.timeout:
            lm.poll(0.02)
            now = clock.monotonic()
            # signed links: the Estop is signed for the car's boot, known from its Hello
            if (key is None or lm.last_hello is not None) and now - sent_at >= 0.1:
                sent_at = now
                lm.estop(engage)
            if not status:
                continue
            st = status[-1]
            if refused0 is None:
                refused0 = st.commands_refused
            latched = bool(st.flags & StatusFlag.ESTOP)
            car = lm.last_hello.car_id if lm.last_hello is not None else "?"
            if latched == engage and sent_at > -math.inf and (engage or st.mode != Mode.ESTOP):
                print(f"car {car}: emergency stop {what} (mode {Mode(st.mode).name}, "
                      f"{(now - t0) * 1000:.0f} ms)")
                return 0
            if not engage and st.commands_refused > refused0:
                print(f"car {car}: release refused: session {st.session_id:#010x} drives the "
                      "car; release it from that ground station (key r) or after it ended")
                return 1
        print(f"groundstation stop: no confirmation from the car within {args.timeout:g} s "
              f"(link {lm.state.value}); the emergency stop may not be {what}")
        return 1
    finally:
        lm.close()
