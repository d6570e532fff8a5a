"""The differential sessions once more with the C core built with ASan+UBSan and loaded into a
Python process (the sanitizer runtimes preloaded): the whole firmware (state machine, sampler,
encoder, decoder, HMAC) on 500 random sessions with no sanitizer report and the same outputs
as the Python firmware."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from firmware_sim.cbuild import build, compiler

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = """
import firmware_sim.cfirmware as cf
cf._LIBS[False] = cf.load_library(sanitize=True)   # every CFirmware uses the ASan build
from tests.firmware.differential import Session
n = sum(Session(seed).run() for seed in range(20_000, 20_500))
print("events", n)
"""


def test_differential_sessions_under_asan_ubsan() -> None:
    build(sanitize=True)     # compile outside the preloaded process
    cc = compiler()
    libs = [subprocess.run([cc, f"-print-file-name={n}"], capture_output=True, text=True,
                           check=True).stdout.strip() for n in ("libasan.so", "libubsan.so")]
    env = dict(os.environ, LD_PRELOAD=" ".join(libs),
               ASAN_OPTIONS="detect_leaks=0:abort_on_error=0",
               UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                       env=env, cwd=ROOT, timeout=600)
    assert "Sanitizer" not in r.stderr and "runtime error" not in r.stderr, r.stderr[-3000:]
    assert r.returncode == 0, r.stderr[-3000:]
    assert int(r.stdout.split()[-1]) > 5000
