"""Builds the ground station's mission pieces from files, the same way for ``sim``, ``demo`` and
``run``: the arena (its ``[source]`` is dropped: discovery must not know it), the floor's print
map, the car's calibration, the tracker, discovery, planner, controller and executive.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from groundstation.control.controller import Controller, ControllerSettings
from groundstation.errors import InputError
from groundstation.geometry import CarGeometry
from groundstation.mission.contracts import JobRunner
from groundstation.mission.executive import Executive
from groundstation.mission.worker import Worker
from groundstation.planning.arena import Arena, clearance_at, free_mask, load_arena
from groundstation.planning.planner import HJPlanner, PlannerSettings

if TYPE_CHECKING:
    from calibration.floormap import FloorMap
    from calibration.model import SignalModel
    from groundstation.mission.brain import Brain, BrainSpec
    from groundstation.planning.discovery import AdcModel, DiscoveryProblem
    from groundstation.vision.testbed import Testbed
    from groundstation.vision.tracker import TagTracker

__all__ = ["MissionSettings", "Station", "build_station", "parse_pose", "parse_xy"]


def parse_xy(text: str, flag: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{flag} {text!r}: expected X,Y in cm") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise InputError(f"{flag} {text!r}: not finite")
    return a, b


def parse_pose(text: str, flag: str) -> tuple[float, float, float]:
    try:
        a, b, c = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{flag} {text!r}: expected X,Y,THETA_DEG") from None
    if not all(math.isfinite(v) for v in (a, b, c)):
        raise InputError(f"{flag} {text!r}: not finite")
    return a, b, c


@dataclass(frozen=True)
class MissionSettings:
    algorithm: str = "bayes"
    gradient_preset: str = "paper"
    """Algorithm 2's settings (``GradientSettings.preset``: paper, fast or fit)."""
    bayes_confirm: float = 0.0
    """The Bayesian mode's ``BayesSettings.confirm_cm``, cm (0: off)."""
    discovery_h: float = 1.0
    """Grid of the Poisson problem the discovery strategies work on, cm."""
    target_clearance: float = 7.0
    """Targets are kept this far from obstacles and walls, cm (> the planner's inflation;
    why not more: docs/mission.md, "Measurements behind the choices")."""
    controller: ControllerSettings = field(default_factory=lambda: ControllerSettings(
        speed=10.0, dwell=1.0))
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    max_time: float = 600.0
    """Mission time limit, s."""
    strength: float = 1.0
    """The source strength the strategies assume (the Bayesian mode estimates it)."""
    car: CarGeometry = field(default_factory=CarGeometry)
    """The car's geometry (testbed.toml ``[car]``); :meth:`for_car` hands it to the planner
    and the controller, the planner's turning radius and inflation reach discovery."""

    def for_car(self, car: CarGeometry) -> MissionSettings:
        """These settings for ``car``: planner and controller turn no tighter than the car can,
        the planner keeps the car's inflation, the controller its minimum clearance, speed
        limit and length; the executive places samples at its sensor offset."""
        planner = dataclasses.replace(self.planner, rho=max(self.planner.rho, car.turning_radius),
                                      inflation=car.inflation)
        ctrl = dataclasses.replace(
            self.controller, rho=max(self.controller.rho, car.turning_radius),
            clearance_min=car.min_clearance, speed=min(self.controller.speed, car.speed_limit),
            car_length=car.length)
        return dataclasses.replace(self, planner=planner, controller=ctrl, car=car)


@dataclass
class Station:
    """A mission's pieces, built from its files by :func:`build_station`."""

    arena: Arena
    executive: Executive
    worker: JobRunner
    planner: HJPlanner | None
    model: SignalModel
    floormap: FloorMap
    tracker: TagTracker
    testbed: Testbed
    settings: MissionSettings

    def close(self, wait_s: float = 5.0) -> None:
        """Stop the planning worker (``wait_s``: how long its job in progress may take)."""
        self.worker.close(wait_s)


def adc_model_for(model: Any) -> AdcModel:
    """The sensor as the Bayesian mode sees it (:class:`groundstation.planning.discovery.AdcModel`):
    the floor's u -> gray map composed with this car's calibration curve, its ADC noise and
    the ADC level where the working range ends. Built from the calibration file, never from
    the emulator's hidden curve."""
    from groundstation.planning.discovery import AdcModel

    cal, fmap = model.calibration, model.floormap

    def adc_mean(u: np.ndarray) -> np.ndarray:
        return np.asarray(cal.adc_from_gray(fmap.gray_from_u(np.asarray(u, dtype=float))),
                          dtype=float)

    return AdcModel(adc_mean=adc_mean, sigma_adc=float(cal.sigma_adc),
                    adc_saturation=float(cal.adc_at_range_max))


def discovery_problem(arena: Arena, settings: MissionSettings, model: Any, planner: Any,
                      start: tuple[float, float, float]) -> DiscoveryProblem:
    """The :class:`~groundstation.planning.discovery.DiscoveryProblem` of a mission: the Green's
    functions on the ``discovery_h`` grid, targets ``target_clearance`` from the walls, legs
    wherever the planner can drive (its inflation), the calibrated sensor (``model``, a
    :class:`calibration.model.SignalModel`) and the planner's travel times."""
    from groundstation.planning.discovery import DiscoveryProblem
    from groundstation.planning.poisson import PoissonSolver

    h = settings.discovery_h
    free = free_mask(arena, h)
    fmap = model.floormap
    speed = settings.controller.speed
    return DiscoveryProblem(
        free=free, h=h, green=PoissonSolver(free, h), start=start, strength=settings.strength,
        reachable=free_mask(arena, h, inflation=settings.target_clearance),
        clearance_cm=settings.target_clearance,
        drivable=free_mask(arena, h, inflation=planner.s.inflation),
        u_saturation=float(model.u_saturation),
        u_floor=float(fmap.u_from_gray(np.asarray(fmap.gray_lo))),
        turning_radius=planner.s.rho, speed=speed,
        travel_time=planner.travel_time(speed), adc_model=adc_model_for(model))


def build_brain(spec: BrainSpec) -> Brain:
    """The strategy and the planner (a :class:`~groundstation.mission.brain.Brain`) from a
    :class:`~groundstation.mission.brain.BrainSpec`: the same in this process and in the
    planning child process."""
    from calibration import load_calibration
    from calibration.floormap import load_floor
    from calibration.model import SignalModel
    from groundstation.mission.brain import Brain
    from groundstation.planning.discovery import (
        BayesMultiSettings,
        BayesSettings,
        GradientSettings,
        ReciprocitySettings,
        make_strategy,
    )
    from groundstation.planning.hj import warm_up

    warm_up()          # JIT-compile the HJ kernel now, not in the middle of the mission
    settings: MissionSettings = spec.settings
    arena = dataclasses.replace(load_arena(spec.arena_path), source=None, sources=())
    model = SignalModel(load_calibration(spec.cal_path), load_floor(spec.floor_path).map)
    planner = HJPlanner(arena, settings.planner)
    start = spec.start if spec.start is not None else (arena.width / 2, arena.height / 2, 0.0)
    planner.home = (float(start[0]), float(start[1]))
    problem = discovery_problem(arena, settings, model, planner, start)
    strat_settings = {"reciprocity": ReciprocitySettings, "gradient": GradientSettings,
                      "bayes": BayesSettings, "bayes-multi": BayesMultiSettings}
    if settings.algorithm not in strat_settings:
        raise InputError(f"--algorithm {settings.algorithm!r}: choose one of "
                         f"{', '.join(strat_settings)}")
    try:
        grad = GradientSettings.preset(settings.gradient_preset)
    except ValueError as exc:
        raise InputError(f"gradient preset: {exc}") from None
    chosen: GradientSettings | BayesSettings | None = (
        grad if settings.algorithm == "gradient"
        else BayesSettings(confirm_cm=settings.bayes_confirm) if settings.algorithm == "bayes"
        else None)
    return Brain(make_strategy(settings.algorithm, problem, chosen), planner)


def build_station(*, arena_path: str | Path, floor_path: str | Path, cal_path: str | Path,
                  testbed_path: str | Path, start: tuple[float, float, float] | None,
                  settings: MissionSettings, say: Callable[[str], None] = print,
                  log: Any = None, process_worker: bool = False,
                  camera_calibration: str | Path | None = None,
                  sensor_offset: tuple[float, float] | None = None,
                  worker: JobRunner | None = None) -> Station:
    """Everything but the I/O; ``start`` (x, y cm, theta rad) is the expected start pose (the
    strategies' prior uses it; None: the arena's centre). ``process_worker``: run strategy and
    planner in a child process (real time) instead of a thread (lockstep).
    ``camera_calibration``: the lens file (``calibrate camera fit``) for the tracker; None:
    testbed.toml's ``camera.calibration`` if it names one, else no lens correction.
    ``sensor_offset`` (forward, left) cm overrides the testbed's ``[car] sensor_offset``
    (None: the testbed's; tests use it to show what ignoring the offset costs).
    ``worker``: the planning worker to use instead of building one (a team's cars share one
    brain: :mod:`groundstation.mission.team`)."""
    from calibration import load_calibration
    from calibration.floormap import load_floor
    from calibration.model import SignalModel
    from groundstation.geometry import ClearanceMap
    from groundstation.mission.brain import BrainSpec, ProcessWorker
    from groundstation.vision.testbed import load_testbed
    from groundstation.vision.tracker import TagTracker

    arena = dataclasses.replace(load_arena(arena_path), source=None, sources=())
    spec = load_floor(floor_path)
    model = SignalModel(load_calibration(cal_path), spec.map)
    testbed = load_testbed(testbed_path)
    from groundstation.vision.testbed import load_calibration as load_lens

    lens_path = camera_calibration if camera_calibration is not None \
        else testbed.camera.calibration
    tracker = TagTracker(testbed, None if lens_path is None else load_lens(lens_path))
    settings = settings.for_car(testbed.car)
    bspec = BrainSpec(str(arena_path), str(floor_path), str(cal_path), start, settings)
    planner: HJPlanner | None = None
    if worker is not None:
        pass
    elif process_worker:
        worker = ProcessWorker(bspec)
    else:
        brain = build_brain(bspec)
        planner = hj_planner(brain)
        worker = Worker(brain=brain)

    def clearance(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return clearance_at(arena, np.stack([np.ravel(x), np.ravel(y)], axis=1))

    ctrl = Controller(settings.controller, ClearanceMap(clearance_at_grid(arena, 1.0), 1.0))
    ex = Executive(controller=ctrl, model=model, worker=worker, say=say, log=log,
                   max_time=settings.max_time, clearance=clearance,
                   sensor_offset=(settings.car.sensor_offset if sensor_offset is None
                                  else sensor_offset))
    return Station(arena, ex, worker, planner, model, spec.map, tracker, testbed, settings)


def clearance_at_grid(arena: Arena, h: float) -> np.ndarray:
    from groundstation.planning.arena import clearance as clearance_grid

    return clearance_grid(arena, h)


def hj_planner(brain: Brain) -> HJPlanner:
    """The brain's planner, which :func:`build_brain` makes an :class:`HJPlanner`."""
    assert isinstance(brain.planner, HJPlanner)
    return brain.planner
