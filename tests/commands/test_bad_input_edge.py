"""Bad input refused at the edge, before any I/O loop starts: one line naming the file and the
field (or the flag), exit status 2, nothing written. The cases of the hardening probe: files
that are not UTF-8, an arena too large for memory, obstacles wholly outside, self-crossing
polygons (on both sides), floors made for another arena or size, a start inside an obstacle,
non-monotone calibrations, output folders that do not exist, serial devices that do not
exist, grids too fine to solve, a lockstep STEP of 2^32 - 1 ms, ``--seeds -1``.

The ground station's commands run in this process through ``main(argv)``, under a time bound
(a refusal is immediate: seconds, not the link loop's minutes).
"""

from __future__ import annotations

import contextlib
import io
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ARENA = str(ROOT / "arenas" / "paper-like.toml")

BOWTIE = ('name = "bow"\nsize = [140.0, 140.0]\n[[obstacles]]\nkind = "polygon"\n'
          "points = [[10.0, 10.0], [40.0, 30.0], [40.0, 10.0], [10.0, 35.0]]\n")
OUTSIDE = ('name = "out"\nsize = [140.0, 140.0]\n[[obstacles]]\nkind = "circle"\n'
           "center = [300.0, 70.0]\nradius = 5.0\n")
HUGE = 'name = "huge"\nsize = [1e7, 1e7]\n'
OTHER = 'name = "other"\nsize = [140.0, 140.0]\n'
SMALLER = 'name = "paper-like"\nsize = [100.0, 100.0]\n'


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from groundstation.cli import main

    d = tmp_path_factory.mktemp("edge")
    out = {}
    for name, text in (("bowtie", BOWTIE), ("outside", OUTSIDE), ("huge", HUGE),
                       ("other", OTHER), ("smaller", SMALLER)):
        out[name] = d / f"{name}.toml"
        out[name].write_text(text)
    out["nonutf8"] = d / "nonutf8.toml"
    out["nonutf8"].write_bytes(b'name = "caf\xe9"\nsize = [140.0, 140.0]\n')
    with contextlib.redirect_stderr(io.StringIO()):
        for name, arena in (("floor", ARENA), ("floor_other", out["other"]),
                            ("floor_smaller", out["smaller"])):
            (d / name).mkdir()
            assert main(["arena", "render", "--arena", str(arena), "--source", "70.21,70.21"
                         if name != "floor_smaller" else "50,50", "--dpi", "5.08",
                         "--out", str(d / name / "floor.png")]) == 0
            out[name] = d / name / "floor.toml"
    out["cal"] = d / "cal.toml"
    from tests.test_fuzz_inputs import CAL_TOML
    out["cal"].write_text(CAL_TOML)
    out["cal_nonmonotone"] = d / "cal-bad.toml"
    out["cal_nonmonotone"].write_text(CAL_TOML.replace("adc = [140.0, 300.0, 500.0, 700.0, 720.0]",
                                                       "adc = [140.0, 600.0, 500.0, 700.0, 720.0]"))
    return out


def gs(*argv: str, bound_s: float = 30.0) -> tuple[int, str]:
    from groundstation.cli import main

    err = io.StringIO()
    t0 = time.monotonic()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(list(argv))
    took = time.monotonic() - t0
    assert took < bound_s, f"{argv}: {took:.1f} s: not refused at once"
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    assert rc == 2, (rc, err.getvalue())
    assert len(lines) == 1, err.getvalue()
    return rc, lines[0]


@pytest.mark.parametrize("command", ["plan", "render", "sim", "bench"])
def test_an_arena_that_is_not_utf8(command: str, files: dict[str, Path], tmp_path: Path) -> None:
    a = str(files["nonutf8"])
    argv = {"plan": ["plan", "--arena", a, "--target", "70,70", "--start", "15,15,45"],
            "render": ["arena", "render", "--arena", a, "--source", "70,70", "--out",
                       str(tmp_path / "f.png")],
            "sim": ["sim", "--arena", a, "--source", "70,70", "--start", "15,15,45"],
            "bench": ["bench-discovery", "--arenas", a, "--out", str(tmp_path / "b")]}[command]
    _, line = gs(*argv)
    assert a in line and "UTF-8" in line and "byte 11" in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("name", "needle"), [
    ("huge", "size"), ("outside", "obstacles[0]"), ("bowtie", "cross")])
def test_arenas_refused_by_the_ground_station(name: str, needle: str,
                                              files: dict[str, Path]) -> None:
    _, line = gs("plan", "--arena", str(files[name]), "--target", "70,70", "--start", "15,15,45")
    assert str(files[name]) in line and needle in line


def _fw(*argv: str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).parent / "firmware-sim"
    return subprocess.run([str(exe), *argv], capture_output=True, text=True, timeout=120,
                          stdin=subprocess.DEVNULL)


@pytest.mark.parametrize(("case", "needle"), [
    ("bowtie", "cross"), ("outside", "wholly outside"), ("huge", "size"),
    ("floor_other", "'arena'"), ("floor_smaller", "'size'"), ("tty", "no such serial device"),
    ("truth", "--truth-log")])
def test_the_emulator_refuses_what_the_ground_station_refuses(case: str, needle: str,
                                                              files: dict[str, Path]) -> None:
    arena, floor, extra = ARENA, str(files["floor"]), ["--lockstep"]
    if case in ("bowtie", "outside", "huge"):
        arena = str(files[case])
    elif case.startswith("floor_"):
        floor = str(files[case])
    elif case == "tty":
        extra = ["--link", "/dev/ttyNOPE0"]
    else:
        extra = ["--lockstep", "--truth-log", "/no/such/folder/truth.jsonl"]
    r = _fw(*extra, "--arena", arena, "--floor", floor, "--start", "15,15,45")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert needle in lines[0] and lines[0].startswith("firmware-sim: error:")
    assert r.stdout == ""


def test_a_lockstep_step_of_2_to_the_32_ms_is_refused(files: dict[str, Path]) -> None:
    from firmware_sim import lockstep

    exe = Path(sys.executable).parent / "firmware-sim"
    p = subprocess.Popen([str(exe), "--lockstep", "--arena", ARENA, "--floor",
                          str(files["floor"]), "--start", "15,15,45", "--no-camera"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert p.stdin is not None and p.stdout is not None
        kind, _ = lockstep.read_message(p.stdout)
        assert kind == lockstep.READY
        t0 = time.monotonic()
        lockstep.write_message(p.stdin, lockstep.STEP, struct.pack("<IBI", 2**32 - 1, 0, 0))
        p.stdin.flush()
        kind, payload = lockstep.read_message(p.stdout)
        took = time.monotonic() - t0
        p.stdin.close()
        assert p.wait(timeout=60) == 2
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert kind == lockstep.ERROR and b"at most" in payload
    assert took < 10.0


def test_run_refuses_its_files_before_the_link(files: dict[str, Path], tmp_path: Path) -> None:
    base = ["run", "--link", "socket://127.0.0.1:9", "--camera", "http://127.0.0.1:9/x",
            "--arena", ARENA]
    ok = ["--calibration", str(files["cal"]), "--floor", str(files["floor"])]
    _, line = gs(*base, "--calibration", str(files["cal_nonmonotone"]), "--floor",
                 str(files["floor"]))
    assert str(files["cal_nonmonotone"]) in line and "monotone" in line
    _, line = gs(*base, "--calibration", str(files["cal"]), "--floor", str(files["floor_other"]))
    assert str(files["floor_other"]) in line and "other" in line
    _, line = gs(*base, "--calibration", str(files["cal"]), "--floor",
                 str(files["floor_smaller"]))
    assert "size" in line and "100 x 100" in line
    _, line = gs(*base, *ok, "--start", "30,40,0")
    assert "--start" in line and "obstacle" in line
    _, line = gs(*base, *ok, "--log", str(tmp_path / "no" / "m.mcap"))
    assert "--log" in line and "does not exist" in line
    assert list(tmp_path.iterdir()) == []


def test_sim_refuses_output_folders_that_do_not_exist_before_the_mission(
        tmp_path: Path) -> None:
    for flag in ("--json", "--log"):
        _, line = gs("sim", "--arena", ARENA, "--source", "70.21,70.21", "--start", "15,15,45",
                     flag, str(tmp_path / "none" / "x"), bound_s=10.0)
        assert flag in line and "does not exist" in line


@pytest.mark.parametrize("grid", ["0.01,5", "1,0.001", "1,nan"])
def test_plan_refuses_a_grid_too_fine(grid: str) -> None:
    _, line = gs("plan", "--arena", ARENA, "--target", "70,70", "--start", "15,15,45",
                 "--grid", grid, bound_s=10.0)
    assert "--grid" in line


@pytest.mark.parametrize("seeds", ["-1", "0"])
def test_bench_discovery_refuses_seeds_below_1(seeds: str, tmp_path: Path) -> None:
    _, line = gs("bench-discovery", "--seeds", seeds, "--out", str(tmp_path / "o"),
                 bound_s=10.0)
    assert "--seeds" in line
    assert not (tmp_path / "o").exists()


def test_bench_discovery_refuses_a_missing_or_sourceless_arena(files: dict[str, Path],
                                                               tmp_path: Path) -> None:
    _, line = gs("bench-discovery", "--arenas", str(tmp_path / "none.toml"), "--out",
                 str(tmp_path / "o"))
    assert "none.toml" in line
    _, line = gs("bench-discovery", "--arenas", str(files["other"]), "--out",
                 str(tmp_path / "o"))
    assert "source" in line and str(files["other"]) in line
    assert not (tmp_path / "o").exists()
