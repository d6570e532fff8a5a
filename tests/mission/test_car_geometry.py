"""One CarGeometry, read from testbed.toml, reaches the planner, the controller and discovery
alike (the controller used to keep its own turning radius when the testbed's was larger)."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation import resources
from groundstation.errors import InputError
from groundstation.geometry import CarGeometry, Pose
from groundstation.mission.station import MissionSettings
from groundstation.planning.planner import PlannerSettings
from groundstation.vision.testbed import load_testbed


def test_the_shipped_testbed_gives_the_cars_geometry() -> None:
    car = load_testbed(resources.testbed()).car
    assert car == CarGeometry(turning_radius=15.0, speed_limit=15.0, half_width=1.9,
                              length=7.0, sensor_offset=(0.0, 0.0), inflation=6.0,
                              min_clearance=4.0)


def test_for_car_hands_one_geometry_to_planner_and_controller(tmp_path: Path) -> None:
    text = resources.testbed().read_text()
    text = text.replace("min_turning_radius = 15.0", "min_turning_radius = 22.5")
    text = text.replace("sensor_offset = [0.0, 0.0]",
                        "sensor_offset = [1.5, -0.5]\ninflation = 7.0\nmin_clearance = 4.5")
    path = tmp_path / "testbed.toml"
    path.write_text(text)
    car = load_testbed(path).car
    assert car.turning_radius == 22.5 and car.sensor_offset == (1.5, -0.5)
    s = MissionSettings().for_car(car)
    assert s.planner.rho == 22.5 and s.controller.rho == 22.5
    assert s.planner.inflation == 7.0 and s.controller.clearance_min == 4.5
    assert s.controller.speed == 10.0 and s.controller.car_length == 7.0
    assert s.car is car
    # never tighter than the car, but a planner asked to turn wider keeps its radius
    wide = MissionSettings(planner=PlannerSettings(rho=30.0)).for_car(car)
    assert wide.planner.rho == 30.0 and wide.controller.rho == 22.5


def test_a_bad_car_field_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "testbed.toml"
    path.write_text(resources.testbed().read_text().replace("length = 7.0", "length = -1.0"))
    with pytest.raises(InputError, match=r"testbed.toml: \[car\]: CarGeometry.length"):
        load_testbed(path)


def test_pose_fields_are_keyword_only() -> None:
    p = Pose(x=1.0, y=2.0, theta=0.5, t=3.0)
    assert p.xytheta == (1.0, 2.0, 0.5)
    with pytest.raises(TypeError):
        Pose(1.0, 2.0, 0.5, 3.0)  # type: ignore[call-arg]
