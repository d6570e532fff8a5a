"""Suite-wide hooks.

Native threads of a Zenoh session that a test forgot to close (or that a killed peer left
half-open) can keep the interpreter from exiting after the last test has passed. Once pytest
has printed its summary we flush and leave with pytest's own exit status, so a finished run can
never hang CI.
"""

from __future__ import annotations

import os
import sys

import pytest

_exit_status: int | None = None


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    global _exit_status
    _exit_status = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config: pytest.Config) -> None:
    if _exit_status is None or os.environ.get("PYTEST_NO_HARD_EXIT"):
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_exit_status)
