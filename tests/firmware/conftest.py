"""Fixtures for the C firmware's tests: the host test driver ``firmware/tests/fwtest.c`` built
with AddressSanitizer and UndefinedBehaviorSanitizer (any report aborts it with a non-zero
status, ``-fno-sanitize-recover=all``)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

import firmware
from firmware_sim.cbuild import SANITIZE, compiler
from tests.firmware_sim.conftest import floor_toml  # noqa: F401 (a fixture, for test_c_pty)


def build_driver(out: Path) -> Path:
    src = firmware.source_dir()
    exe = out / "fwtest"
    cmd = [compiler(), "-std=c99", "-Wall", "-Wextra", "-Werror", "-pthread", *SANITIZE,
           str(src / "tests" / "fwtest.c"), *(str(src / f) for f in firmware.CORE_SOURCES),
           "-o", str(exe)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return exe


@pytest.fixture(scope="session")
def fwtest(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path of the sanitizer-built test driver."""
    return build_driver(tmp_path_factory.mktemp("fwtest"))


def run_driver(exe: Path, args: list[str], stdin: str = "", timeout: float = 240
               ) -> subprocess.CompletedProcess[str]:
    """Run the driver; fail the test on a sanitizer report (ASan/UBSan print to stderr)."""
    r = subprocess.run([str(exe), *args], input=stdin, capture_output=True, text=True,
                       timeout=timeout, env={"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0",
                                             "UBSAN_OPTIONS": "print_stacktrace=1"})
    assert "Sanitizer" not in r.stderr and "runtime error" not in r.stderr, r.stderr[-3000:]
    return r
