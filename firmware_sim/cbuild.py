"""Build the C firmware core into a shared library for the emulator, on first use.

The C sources are package data of ``firmware`` (so they are in every install, editable or
wheel); the library is compiled with the system C compiler (``$CC``, else ``cc``, else
``gcc``) into a cache directory, named by a hash of the sources, the flags and the compiler,
so a changed source is rebuilt and an unchanged one is compiled once per machine. Several
processes may build at once: each compiles to its own temporary file and renames it into
place (atomic), the last one wins with identical bytes.

Cache directory: ``$FIRMWARE_SIM_CACHE``, else ``$XDG_CACHE_HOME/source-discovery-testbed``,
else ``~/.cache/source-discovery-testbed``; if none is writable, the system temp directory.
``$FIRMWARE_SIM_CLIB`` names a prebuilt library to load instead (a cross-checked release).

``python -m firmware_sim.cbuild [--sanitize]`` builds it and prints the path (``make
firmware`` does this).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import firmware

CFLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-fPIC", "-shared")
SANITIZE = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g", "-O1",
            "-fno-omit-frame-pointer")


class BuildError(Exception):
    """The C firmware could not be built (no compiler, or the compiler failed)."""


def compiler() -> str:
    """The C compiler to use: ``$CC``, else ``cc``, else ``gcc`` (BuildError if none)."""
    for cand in (os.environ.get("CC"), "cc", "gcc"):
        if cand:
            path = shutil.which(cand)
            if path:
                return path
    raise BuildError("no C compiler found (set CC, or install gcc); "
                     "or run the Python firmware with --firmware python")


def cache_dir() -> Path:
    """Where built libraries are kept (created if missing)."""
    cands: list[Path] = []
    if os.environ.get("FIRMWARE_SIM_CACHE"):
        cands.append(Path(os.environ["FIRMWARE_SIM_CACHE"]))
    xdg = os.environ.get("XDG_CACHE_HOME")
    cands.append((Path(xdg) if xdg else Path.home() / ".cache") / "source-discovery-testbed")
    cands.append(Path(tempfile.gettempdir()) / f"source-discovery-testbed-{os.getuid()}")
    for d in cands:
        try:
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            continue
    raise BuildError("no writable cache directory for the C firmware (set FIRMWARE_SIM_CACHE)")


def sources() -> list[Path]:
    src = firmware.source_dir()
    return [src / f for f in (*firmware.CORE_SOURCES, *firmware.HOST_SOURCES)]


def _digest(cc: str, flags: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    h.update(cc.encode())
    h.update(" ".join(flags).encode())
    src = firmware.source_dir()
    for f in (*firmware.CORE_SOURCES, *firmware.HOST_SOURCES, *firmware.HEADERS):
        h.update(f.encode())
        h.update((src / f).read_bytes())
    return h.hexdigest()[:16]


def build(sanitize: bool = False) -> Path:
    """The shared library's path, compiling it first if the cache has no current build."""
    pre = os.environ.get("FIRMWARE_SIM_CLIB")
    if pre and not sanitize:
        p = Path(pre)
        if not p.is_file():
            raise BuildError(f"FIRMWARE_SIM_CLIB={pre}: no such file")
        return p
    cc = compiler()
    flags = CFLAGS + (SANITIZE if sanitize else ())
    name = f"libfwcore-{'asan-' if sanitize else ''}{_digest(cc, flags)}.so"
    out = cache_dir() / name
    if out.is_file():
        return out
    fd, tmp = tempfile.mkstemp(prefix=name + ".", suffix=".tmp", dir=out.parent)
    os.close(fd)
    cmd = [cc, *flags, "-I", str(firmware.source_dir()), *map(str, sources()), "-o", tmp]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            first = (r.stderr.strip().splitlines() or ["(no output)"])[0]
            raise BuildError(f"{Path(cc).name} failed building the C firmware: {first}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if any(a not in ("--sanitize",) for a in args):
        print("usage: python -m firmware_sim.cbuild [--sanitize]", file=sys.stderr)
        return 2
    try:
        print(build(sanitize="--sanitize" in args))
    except BuildError as e:
        print(f"firmware_sim.cbuild: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
