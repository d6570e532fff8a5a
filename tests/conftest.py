"""Suite-wide hooks: no test may leave a thread behind.

When the session ends, every Python thread still alive besides the main one is reported in
the terminal summary, and a non-daemon one (it would keep the interpreter from exiting) fails
the run. Should the interpreter still not have exited ``EXIT_GRACE_S`` after pytest's last
hook (a native thread, e.g. of a Zenoh session left open, blocking the exit), faulthandler
prints every thread's stack and ends the process with status 1: a leak can neither hang CI
nor pass unnoticed.
"""

from __future__ import annotations

import faulthandler
import sys
import threading

import pytest

#: How long the interpreter may take to exit after the last hook, s.
EXIT_GRACE_S = 120.0

_leaked: list[threading.Thread] = []


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    _leaked[:] = [t for t in threading.enumerate()
                  if t is not threading.main_thread() and t.is_alive()]
    if any(not t.daemon for t in _leaked) and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if not _leaked:
        return
    terminalreporter.section("threads left running")
    for t in _leaked:
        terminalreporter.write_line(f"{t.name!r} ({type(t).__name__}, "
                                    f"{'daemon' if t.daemon else 'NOT daemon: fails the run'})")


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config: pytest.Config) -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    faulthandler.dump_traceback_later(EXIT_GRACE_S, exit=True)
