"""``station.toml``: every field reaches the settings it names; bad files are one line naming
the file and the field (exit 2 from ``groundstation run``, before any link is opened)."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.cli import main
from groundstation.mission.station import MissionSettings
from groundstation.mission.stationfile import StationError, load_station

ROOT = Path(__file__).resolve().parents[2]

FULL = """format = 1
[drive]
speed = 8.5
maneuver_speed = 5.0
dwell = 1.5
settle = 0.2
[clearance]
targets = 9.0
[camera]
latency = 0.08
[discovery]
algorithm = "gradient"
gradient_preset = "fit"
bayes_confirm = 6.0
grid = 2.0
strength = 2.5
max_time = 300.0
"""


def test_defaults_without_a_file() -> None:
    cfg = load_station(None)
    assert cfg.settings == MissionSettings() and cfg.text == "" and cfg.camera_latency_s is None


def test_every_field_lands_where_it_says(tmp_path: Path) -> None:
    p = tmp_path / "station.toml"
    p.write_text(FULL)
    cfg = load_station(p, max_speed=15.0)
    s = cfg.settings
    assert (s.controller.speed, s.controller.maneuver_speed, s.controller.dwell,
            s.controller.settle) == (8.5, 5.0, 1.5, 0.2)
    assert s.target_clearance == 9.0
    assert (s.algorithm, s.discovery_h, s.strength, s.max_time) == ("gradient", 2.0, 2.5, 300.0)
    assert s.gradient_preset == "fit" and MissionSettings().gradient_preset == "paper"
    assert s.bayes_confirm == 6.0 and MissionSettings().bayes_confirm == 0.0
    assert cfg.camera_latency_s == 0.08
    assert cfg.text == FULL
    # a partial file keeps the defaults of the rest
    p.write_text("[drive]\nspeed = 12\n")
    s2 = load_station(p).settings
    assert s2.controller.speed == 12.0
    assert s2.controller.dwell == MissionSettings().controller.dwell
    assert s2.planner == MissionSettings().planner


@pytest.mark.parametrize(("text", "field"), [
    ("[drive]\nspeed = -1\n", "drive.speed"),
    ("[drive]\nspeed = 'fast'\n", "drive.speed"),
    ("[drive]\nspeed = 20.0\n", "drive.speed"),           # above the car's max_speed 15
    ("[drive]\nspeed = nan\n", "drive.speed"),
    ("[drive]\nsped = 5\n", "drive.sped"),
    ("[camera]\nlatency = 3.0\n", "camera.latency"),
    ("[discovery]\nalgorithm = 'random'\n", "discovery.algorithm"),
    ("[discovery]\ngradient_preset = 'quick'\n", "discovery.gradient_preset"),
    ("[discovery]\nbayes_confirm = -2\n", "discovery.bayes_confirm"),
    ("[clearance]\ntargets = 2.0\n", "clearance.targets"),   # below the planner's 6 cm
    ("[radio]\nbaud = 9600\n", "radio"),
    ("format = 2\n", "format"),
    ("camera = 1\n", "camera"),
])
def test_bad_fields_are_named(tmp_path: Path, text: str, field: str) -> None:
    p = tmp_path / "station.toml"
    p.write_text(text)
    with pytest.raises(StationError) as ei:
        load_station(p, max_speed=15.0)
    msg = str(ei.value)
    assert msg.startswith(f"{p}: ") and f"'{field}'" in msg and "\n" not in msg


def test_not_toml_names_the_file(tmp_path: Path) -> None:
    p = tmp_path / "station.toml"
    p.write_text("[drive\n")
    with pytest.raises(StationError, match=r"station\.toml: not valid TOML"):
        load_station(p)


def test_run_rejects_a_bad_station_file_with_exit_2(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "station.toml"
    p.write_text("[drive]\ndwell = 0\n")
    (tmp_path / "cal.toml").write_text("")
    (tmp_path / "floor.toml").write_text("")
    rc = main(["run", "--link", "socket://127.0.0.1:9", "--camera", "zenoh://nothing",
               "--arena", str(ROOT / "arenas/paper-like.toml"),
               "--calibration", str(tmp_path / "cal.toml"), "--floor",
               str(tmp_path / "floor.toml"), "--station", str(p)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "'drive.dwell'" in err and str(p) in err
