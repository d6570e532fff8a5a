"""CLI parsing in-process: fault flags over a profile, key files, --start checks."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from firmware_sim.cli import UsageFailure, build_parser, fault_profile, main, read_key
from firmware_sim.sensor import Window

ROOT = Path(__file__).resolve().parents[2]


def _args(*extra: str) -> argparse.Namespace:
    return build_parser().parse_args(["--link", "pty", "--arena", "a", "--floor", "f",
                                      "--start", "1,2,3", *extra])


def test_flags_override_profile() -> None:
    a = _args("--faults", str(ROOT / "config" / "faults-chaos.toml"), "--loss", "0.2",
              "--burst", "0.1,0.5", "--blackout", "1:2", "--restart", "5", "--occlude", "3:4",
              "--stuck", "6:7:100", "--spike", "0.01")
    p = fault_profile(a)
    assert p.up.loss == 0.2 and p.down.loss == 0.2          # flags apply both ways
    assert p.up.corrupt == 0.02                            # the rest from the profile
    assert p.up.burst_enter == 0.1 and p.down.burst_exit == 0.5
    assert Window(1.0, 2.0) in p.blackouts and Window(15.0, 16.5) in p.blackouts
    assert [(r.at_s, r.down_s) for r in p.restarts] == [(40.0, 0.8), (5.0, 0.5)]
    assert Window(3.0, 4.0) in p.occlusions
    assert (Window(6.0, 7.0), 100) in p.sensor.stuck and p.sensor.spike_prob == 0.01


@pytest.mark.parametrize("extra,needle", [
    (("--loss", "-0.1"), "--loss"),
    (("--burst", "0.1"), "--burst"),
    (("--blackout", "3:1"), "--blackout"),
    (("--stuck", "1:2:2000"), "--stuck"),
    (("--delay-ms", "-5"), "--delay-ms"),
])
def test_bad_flags(extra: tuple[str, ...], needle: str) -> None:
    with pytest.raises(UsageFailure, match=needle):
        fault_profile(_args(*extra))


def test_key_files(tmp_path: Path) -> None:
    raw = tmp_path / "k.bin"
    raw.write_bytes(bytes(range(32)))
    assert read_key(str(raw)) == bytes(range(32))
    hexf = tmp_path / "k.hex"
    hexf.write_text(bytes(range(32)).hex() + "\n")
    assert read_key(str(hexf)) == bytes(range(32))
    bad = tmp_path / "bad"
    bad.write_text("abc")
    with pytest.raises(UsageFailure, match="32 raw bytes or 64 hex"):
        read_key(str(bad))


def test_main_exit_2_on_bad_arena(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    arena = tmp_path / "a.toml"
    arena.write_text('size = [140.0, 140.0]\n[[obstacles]]\nkind = "square"\n')
    rc = main(["--lockstep", "--arena", str(arena), "--floor", "x.toml", "--start", "1,2,3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "obstacles[0].kind" in err[0] and str(arena) in err[0]
    rc = main(["--link", "pty", "--lockstep", "--arena", str(arena), "--floor", "x",
               "--start", "1,2,3"])
    assert rc == 2 and "exactly one of" in capsys.readouterr().err


def test_roof_tag_and_camera_bad_input_exit_2(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """``--roof-tag`` must be a tag of the dictionary no corner marker uses; ``firmware-sim
    camera`` wants a zenoh URL and a floor file: one line, exit 2, before anything starts."""
    arena = str(ROOT / "arenas" / "paper-like.toml")
    for tag, needle in (("2", "a corner marker's id"), ("50", "not an id of DICT_4X4_50")):
        rc = main(["--lockstep", "--arena", arena, "--floor", "x.toml", "--start", "15,15,45",
                   "--roof-tag", tag])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and needle in err[0] and "--roof-tag" in err[0], err
    rc = main(["camera", "--link", "socket://127.0.0.1:1", "--floor", "x.toml"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--link" in err[0] and "zenoh://" in err[0], err
    rc = main(["camera", "--link", "zenoh://testbed/car", "--floor", str(tmp_path / "no.toml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no.toml" in err[0], err
