"""``[car] sensor_offset`` is used where samples are placed: an emulated car whose floor sensor
sits 3 cm ahead of and 2 cm right of its roof tag finds the source within 5 cm; the same
mission with the ground station ignoring the offset (samples put at the tag) ends further than
5 cm away. Both missions in lockstep with ``firmware-sim --lockstep`` (its own process), which
reads the offset from the same testbed file and samples the floor at the sensor."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.mission.lockstep import DEFAULT_TESTBED, simulate

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"
SOURCE = (70.21, 70.21)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def test_offset_sensor_car_ends_within_5_cm_and_not_when_the_offset_is_ignored(
        tmp_path: Path) -> None:
    text = Path(DEFAULT_TESTBED).read_text()
    assert "sensor_offset = [0.0, 0.0]" in text
    tb = tmp_path / "testbed.toml"
    tb.write_text(text.replace("sensor_offset = [0.0, 0.0]", "sensor_offset = [3.0, -2.0]"))
    common = dict(arena=ARENA, source=SOURCE, start=(45.0, 55.0, 0.0), seed=1, testbed=tb,
                  say=lambda s: None)
    used = simulate(**common)                                   # type: ignore[arg-type]
    ignored = simulate(**common, sensor_offset=(0.0, 0.0))      # type: ignore[arg-type]
    assert used["phase"] == "done" and ignored["phase"] == "done"
    assert used["error_cm"] <= 5.0, used["error_cm"]
    assert ignored["error_cm"] > 5.0, ignored["error_cm"]
    assert ignored["error_cm"] > used["error_cm"] + 2.0
