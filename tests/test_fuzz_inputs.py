"""A fuzz corpus for every file format and the commands' flags (Hypothesis): no traceback, no
hang, no partial output.

Each format starts from a valid file made here (arena, ``floor.toml``, ``cal.toml``,
``strip.toml``, ``testbed.toml``, a fault profile, a camera calibration) and is mutated
structurally (a field deleted or given a value of another type or range) or as bytes (bytes
flipped, inserted or cut: invalid UTF-8, broken TOML). Every reader of the format, on both
sides (the ground station's, the calibration package's and the emulator's own), must then
either accept the file or raise its input-error class with one line naming the file; anything
else (a ``TypeError``, ``KeyError``, ``IndexError``...) is a bug. Every call runs under a
SIGALRM bound, so a hang fails the test instead of stalling it.

The flags are fuzzed through the commands' own ``main(argv)`` in this process (``plan``,
``sim``, ``arena render``, ``bench-discovery``); ``firmware-sim`` (whose lockstep mode reads
stdin) runs as a few subprocesses with stdin at end of file.
"""

from __future__ import annotations

import contextlib
import io
import math
import signal
import subprocess
import sys
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
ARENA = ROOT / "arenas" / "paper-like.toml"
TESTBED = ROOT / "config" / "testbed.toml"
FAULTS = ROOT / "config" / "faults-chaos.toml"

pytestmark = pytest.mark.timeout(900)

FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow,
                                       HealthCheck.function_scoped_fixture])

CAMERA_TOML = """format = 1
resolution = [1280, 720]
camera_matrix = [[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]]
dist_coeffs = [0.01, -0.02, 0.0, 0.0, 0.0]
"""

CAL_TOML = """format = 1
date = "2026-12-13T11:20:00Z"
car_id = "7"
[curve]
model = "pchip-isotonic"
gray = [0.0, 64.0, 128.0, 192.0, 255.0]
adc = [140.0, 300.0, 500.0, 700.0, 720.0]
[range]
min_gray = 0.0
max_gray = 185.0
slope_threshold = 0.43
slope_window = 16.0
[noise]
sigma_adc = 12.0
[samples]
total = 500
patches = 5
rms_residual_adc = 12.0
""" + "".join(f"[[patches]]\npatch = {k}\ngray = {g}\nmean_adc = {a}\nstd_adc = 12.0\nn = 100\n"
              for k, (g, a) in enumerate([(0.0, 140.0), (64.0, 300.0), (128.0, 500.0),
                                          (192.0, 700.0), (255.0, 720.0)]))


@contextlib.contextmanager
def bounded(seconds: int) -> Iterator[None]:
    """Fail (not hang) when the block takes longer than ``seconds``."""
    def _alarm(signum: int, frame: Any) -> None:
        raise TimeoutError(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


# -- the valid seeds ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from calibration.cli import main as calibrate
    from groundstation.cli import main as gs

    d = tmp_path_factory.mktemp("seeds")
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        assert gs(["arena", "render", "--arena", str(ARENA), "--source", "70.21,70.21",
                   "--out", str(d / "floor.png"), "--dpi", "5.08"]) == 0
        assert calibrate(["strip", "--out", str(d / "strip.png"), "--px-per-cm", "2"]) == 0
    (d / "cal.toml").write_text(CAL_TOML)
    (d / "camera.toml").write_text(CAMERA_TOML)
    for name, src in (("arena.toml", ARENA), ("testbed.toml", TESTBED),
                      ("faults.toml", FAULTS)):     # copies: the mutants are written beside
        (d / name).write_bytes(src.read_bytes())
    out = {"arena": d / "arena.toml", "floor": d / "floor.toml", "cal": d / "cal.toml",
           "strip": d / "strip.toml", "testbed": d / "testbed.toml", "faults": d / "faults.toml",
           "camera": d / "camera.toml"}
    for kind, path in out.items():      # every seed is valid for every reader of its format
        for read, _ in READERS[kind]:
            read(path)
    return out


def _readers() -> dict[str, list[tuple[Callable[[Path], Any], tuple[type[BaseException], ...]]]]:
    from calibration import load_calibration
    from calibration.camera import load_geometry
    from calibration.errors import CalibrationError
    from calibration.floormap import FloorFileError
    from calibration.floormap import load_floor as cal_load_floor
    from calibration.strip import load_strip
    from firmware_sim import config as fw
    from firmware_sim.faults import load_faults
    from groundstation.errors import InputError
    from groundstation.planning.arena import load_arena
    from groundstation.vision import testbed as tb

    return {
        "arena": [(load_arena, (InputError,)), (fw.load_arena, (fw.ConfigError,))],
        "floor": [(cal_load_floor, (FloorFileError,)), (fw.load_floor, (fw.ConfigError,))],
        "cal": [(load_calibration, (CalibrationError,))],
        "strip": [(load_strip, (CalibrationError,)), (fw.load_floor, (fw.ConfigError,))],
        "testbed": [(tb.load_testbed, (InputError,)), (fw.load_testbed, (fw.ConfigError,)),
                    (load_geometry, (CalibrationError,))],
        "faults": [(load_faults, (fw.ConfigError,))],
        "camera": [(tb.load_calibration, (InputError,))],
    }


READERS = _readers()


# -- mutations ------------------------------------------------------------------------------

ODD_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.lists(st.floats(-1e6, 1e6), max_size=4), st.just([]), st.just({}),
    st.just([[1.0, 2.0], "x"]), st.just(1e308), st.just(-1.0), st.just(0),
)


def _leaves(doc: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [path] if path else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _leaves(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:6]):
            out += _leaves(v, (*path, i))
    return out


def _set(doc: Any, path: tuple[Any, ...], value: Any, delete: bool) -> None:
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if delete:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value


@st.composite
def mutated(draw: st.DrawFn, text: bytes) -> bytes:
    """A structural mutation of the TOML document ``text`` or a byte-level one."""
    if draw(st.integers(0, 3)) == 0:
        data = bytearray(text)
        for _ in range(draw(st.integers(1, 4))):
            op = draw(st.integers(0, 2))
            i = draw(st.integers(0, max(0, len(data) - 1)))
            if op == 0 and data:
                data[i] = draw(st.integers(0, 255))
            elif op == 1:
                data[i:i] = draw(st.binary(min_size=1, max_size=4))
            else:
                del data[i:]
        return bytes(data)
    doc = tomllib.loads(text.decode())
    for _ in range(draw(st.integers(1, 2))):
        leaves = _leaves(doc)
        if not leaves:
            break
        path = draw(st.sampled_from(leaves))
        delete = draw(st.booleans()) and not isinstance(path[-1], int)
        _set(doc, path, draw(ODD_VALUES), delete)
    return tomli_w.dumps(_clean(doc)).encode()


def _clean(v: Any) -> Any:
    """None is not TOML: drop it (a deleted field)."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items() if x is not None}
    if isinstance(v, list):
        return [_clean(x) for x in v if x is not None]
    return v


def _check_reader(read: Callable[[Path], Any], errors: tuple[type[BaseException], ...],
                  path: Path) -> None:
    try:
        with bounded(20):
            read(path)
    except errors as exc:
        msg = str(exc)
        assert msg and "\n" not in msg.strip(), msg
        assert path.name in msg, msg
    # anything else propagates: a traceback is a failure


@pytest.mark.parametrize("kind", sorted(READERS))
def test_every_reader_of_every_format_takes_any_file(kind: str, seeds: dict[str, Path],
                                                     tmp_path: Path) -> None:
    text = seeds[kind].read_bytes()
    target = seeds[kind].parent / f"fuzz-{kind}.toml"     # beside the seed: its image resolves

    @FUZZ
    @given(data=mutated(text))
    def run(data: bytes) -> None:
        target.write_bytes(data)
        for read, errors in READERS[kind]:
            _check_reader(read, errors, target)

    run()


# -- flags ----------------------------------------------------------------------------------

NUMBERISH = st.one_of(
    st.sampled_from(["", "nan", "inf", "-inf", "1e400", "-0", "0x10", "1_0", " 5", "5 ", "٣",
                     "1e-320", "-1", "0", "4294967295", "18446744073709551616"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**20, 10**20).map(str),
    st.text(max_size=8),
)


def _tuple(n: int) -> st.SearchStrategy[str]:
    return st.lists(NUMBERISH, min_size=max(0, n - 1), max_size=n + 1).map(",".join)


def _gs(argv: list[str], timeout: int = 60) -> tuple[int, str]:
    from groundstation.cli import main

    err = io.StringIO()
    with bounded(timeout), contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as exc:        # argparse: a flag it cannot parse
            rc = int(exc.code or 0)
            assert rc == 2
            return rc, err.getvalue()
    if rc == 2:
        lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
        assert len(lines) == 1, err.getvalue()
    return rc, err.getvalue()


@FUZZ
@given(target=_tuple(2), start=_tuple(3), rho=NUMBERISH,
       grid=st.one_of(_tuple(2), st.sampled_from(["10,30", "20,45", "1e-9,5", "10,1e-9"])),
       scheme=st.sampled_from(["", "semi-lagrangian", "nope", "upwind"]))
def test_plan_flags(target: str, start: str, rho: str, grid: str, scheme: str) -> None:
    argv = ["plan", "--arena", str(ARENA), f"--target={target}", f"--start={start}",
            f"--rho={rho}", f"--grid={grid}", "--json"]
    if scheme:
        argv.append(f"--scheme={scheme}")
    rc, err = _gs(argv)
    assert rc in (0, 2), err


@FUZZ
@given(source=_tuple(2), start=_tuple(3), strength=NUMBERISH, seed=NUMBERISH)
def test_sim_flags_are_checked_before_the_mission(source: str, start: str, strength: str,
                                                  seed: str, tmp_path_factory: Any) -> None:
    out = tmp_path_factory.mktemp("sim")
    # a missing fault file: every flag that parses leads to this one-line refusal, never
    # to a mission
    rc, err = _gs(["sim", "--arena", str(ARENA), f"--source={source}", f"--start={start}",
                   f"--strength={strength}", f"--seed={seed}", "--faults",
                   str(out / "none.toml"), "--json", str(out / "r.json")])
    assert rc == 2, err
    assert not (out / "r.json").exists()


@FUZZ
@given(source=_tuple(2), strength=NUMBERISH, dpi=NUMBERISH,
       name=st.sampled_from(["floor.png", "floor.jpg", "no/such/dir/floor.png", ""]))
def test_arena_render_flags(source: str, strength: str, dpi: str, name: str,
                            tmp_path_factory: Any) -> None:
    out = tmp_path_factory.mktemp("render")
    # a dpi that parses is made tiny, so that an accepted render is quick
    with contextlib.suppress(ValueError):
        if math.isfinite(float(dpi)) and float(dpi) > 5:
            dpi = "2.54"
    rc, err = _gs(["arena", "render", "--arena", str(ARENA), f"--source={source}",
                   f"--strength={strength}", f"--dpi={dpi}", "--out", str(out / name)])
    assert rc in (0, 2), err
    if rc != 0:                              # no partial output
        assert list(out.iterdir()) == [], list(out.iterdir())


@FUZZ
@given(seeds_flag=NUMBERISH)
def test_bench_discovery_seeds_flag(seeds_flag: str, tmp_path_factory: Any) -> None:
    out = tmp_path_factory.mktemp("bench")
    bad = out / "no-source.toml"
    bad.write_text('name = "x"\nsize = [140.0, 140.0]\n')
    rc, err = _gs(["bench-discovery", f"--seeds={seeds_flag}", "--arenas", str(bad),
                   "--engine", "harness", "--out", str(out / "o")])
    assert rc == 2, err
    assert not (out / "o").exists()


@pytest.mark.parametrize("flags", [
    ["--start", "nan,1,2"], ["--start", "1e400,70,0"], ["--speedup", "0"],
    ["--speedup", "nan"], ["--car-id", "-1"], ["--car-id", "65536"], ["--watchdog-ms", "0"],
    ["--adc-noise", "-1"], ["--seed", "x"], ["--start", "70,70"], ["--start", "30,40,0"],
    ["--link", "/dev/no-such-tty"], ["--link", "serial:///dev/no-such-tty"],
])
def test_firmware_sim_flags(flags: list[str], seeds: dict[str, Path]) -> None:
    exe = Path(sys.executable).parent / "firmware-sim"
    mode = [] if "--link" in flags else ["--lockstep"]
    r = subprocess.run([str(exe), *mode, "--arena", str(ARENA), "--floor", str(seeds["floor"]),
                        "--start", "15,15,45", *flags], stdin=subprocess.DEVNULL,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr
    # ours: one line; argparse's: its usage, then one error line
    assert lines[-1].startswith("firmware-sim: error:"), r.stderr
    assert len(lines) == 1 or lines[0].startswith("usage:"), r.stderr
    assert r.stdout == ""
