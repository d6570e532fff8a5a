"""``groundstation stop``: latch (or release) the car's emergency stop from any terminal."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "stop", help="latch (or --release) the car's emergency stop",
        description="Latch the car's emergency stop (protocol Estop, docs/protocol.md 7.4): "
        "the car stops at once and holds, across ground-station restarts, until a release. "
        "An engage is accepted from any ground station; a release only from the station that "
        "drives the car, or from anyone once that station's 2 s lease has run out. Waits for "
        "the car's Status confirming it; exit 0 confirmed, 1 not confirmed (refused or no "
        "answer), 2 bad input.")
    p.add_argument("--link", required=True, metavar="URL", help="the car's link (as for run)")
    p.add_argument("--release", action="store_true", help="release the latch instead")
    p.add_argument("--key", metavar="FILE", help="signing key (32 raw bytes or 64 hex digits)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="give up after this many seconds without a confirming Status "
                        "(default 5)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import math

    from groundstation.clock import RealClock
    from groundstation.commands.run import read_key
    from groundstation.errors import UsageError as CliError
    from groundstation.io.link import LinkManager, LinkSettings
    from protocol.messages import Estop, Mode, Status, StatusFlag

    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise CliError(f"--timeout {args.timeout}: must be > 0")
    key = read_key(args.key) if args.key else None
    engage = not args.release
    clock = RealClock()
    try:
        link = LinkManager(args.link, clock, LinkSettings(key=key))
    except ValueError as exc:
        raise CliError(f"--link {args.link}: {str(exc).splitlines()[0]}") from None
    what = "engaged" if engage else "released"
    try:
        t_end = clock.monotonic() + args.timeout
        next_send = clock.monotonic()
        sent = 0
        refused_before: int | None = None
        while clock.monotonic() < t_end:
            for rx in link.poll(0.02):
                m = rx.msg
                if not isinstance(m, Status):
                    continue
                latched = bool(m.flags & StatusFlag.ESTOP)
                if sent and latched == engage and (m.mode == Mode.ESTOP) == engage:
                    print(f"stop: emergency stop {what} (car mode {m.mode.name})", flush=True)
                    return 0
                if refused_before is None and not sent:
                    refused_before = m.commands_refused
                elif (sent and not engage and refused_before is not None
                      and m.commands_refused > refused_before):
                    print(f"stop: release refused: another ground station (session "
                          f"{m.session_id:#010x}) drives the car", flush=True)
                    return 1
            now = clock.monotonic()
            # an engage goes out at once (after the car's Hello on a signed link: signatures
            # are bound to its boot); a release after a first Status (the refusal count to
            # compare with); repeated every 0.2 s until a Status confirms
            ready = (key is None or link.peer_boot_id is not None) and (
                engage or refused_before is not None)
            if now >= next_send and ready:
                if link.send(Estop(link.session_id, 1 if engage else 0)):
                    sent += 1
                next_send = now + 0.2
        print(f"stop: no Status confirming the emergency stop {what} within "
              f"{args.timeout:g} s", flush=True)
        return 1
    finally:
        link.close()
