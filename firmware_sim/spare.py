"""A spare lockstep emulator, ``python -m firmware_sim.spare``: a process that has done its
imports (the World, the C firmware, the command line) and waits on stdin for an ``ARGS``
message, then serves ``firmware-sim --lockstep OPTIONS`` on the same stdin/stdout
(:mod:`firmware_sim.lockstep`'s protocol; ``groundstation.sim.lockstep.start_spare``
starts one). Its own module, so that the command line and the lockstep server do not
import each other."""

from __future__ import annotations

import json
import sys
from typing import IO

from firmware_sim.lockstep import ARGS, ERROR, LockstepError, read_message, write_message


def spare_main(fin: IO[bytes], fout: IO[bytes]) -> int:
    """``python -m firmware_sim.spare``: the imports done, wait for ``ARGS``, then
    run ``firmware-sim --lockstep OPTIONS`` on the same stdin/stdout (see the module
    docstring); returns its exit status."""
    from firmware_sim import cfirmware, cli  # noqa: F401  (imported before the options come)

    try:
        kind, p = read_message(fin)
    except EOFError:
        return 0                        # never needed
    except LockstepError as e:
        write_message(fout, ERROR, str(e).encode())
        return 2
    try:
        argv = json.loads(p.decode()) if kind == ARGS else None
    except (UnicodeDecodeError, ValueError):
        argv = None
    if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv):
        write_message(fout, ERROR, (f"a spare expects ARGS (a JSON list of strings), got "
                                    f"kind 0x{kind:02x}").encode())
        return 2
    sys.argv[0] = "firmware-sim"        # what its messages are signed with
    return cli.main(["--lockstep", *argv])


if __name__ == "__main__":
    if sys.argv[1:]:
        print("usage: python -m firmware_sim.spare (see its docstring)", file=sys.stderr)
        sys.exit(2)
    sys.exit(spare_main(sys.stdin.buffer, sys.stdout.buffer))
