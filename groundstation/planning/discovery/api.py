"""The discovery contract: problem, decisions, estimates and the strategy protocol.

Every strategy (the paper's Algorithm 1 "reciprocity", Algorithm 2 "gradient", and our
Bayesian mode "bayes") is a small state machine driven by the mission executive:

1. ``s = make_strategy(name, problem, settings)``;
2. ``d = s.first_target(pose)``;
3. while not ``d.done``: carry out ``d`` (drive to ``d.target`` with the HJ planner, or run
   the primitives of ``d.maneuver``), feeding every calibrated sample taken on the way to
   ``s.observe_sample(...)``; on arrival average the samples of the stop and call
   ``d = s.observe_stop(...)``;
4. ``s.estimate()`` at any time (also after ``done``).

Everything here is a pure computation: arrays in, decisions out; no I/O, no clock (sample
times are passed in), no plotting. Units: cm, seconds, radians, ``u`` in the units of the
Poisson solution of strength 1 (``u = c G(., S)``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "REJECT_RADIUS_CM",
    "REPEAT_RADIUS_CM",
    "REPEAT_TAG",
    "AdcModel",
    "Decision",
    "DiscoveryProblem",
    "Estimate",
    "GreenSolver",
    "Primitive",
    "Strategy",
    "TravelTime",
]


@runtime_checkable
class GreenSolver(Protocol):
    """What discovery needs from the Poisson solver (``groundstation.planning.poisson.PoissonSolver``
    satisfies it as is).

    ``solve_many(points_xy)`` with ``points_xy`` of shape (m, 2) cm returns (m, ny, nx): for
    each point z the discrete Green's function ``G(z, .)`` on the grid, i.e. the solution of
    the adjoint problem (3) ``-Δv = δ(x - z)`` with ``v = 0`` off the free region (the delta
    spread bilinearly). By symmetry ``G(z, S) = G(S, z)``, so the field of a source of
    strength c at S, sampled at z, is ``c * sample(G(z, .), S)``.
    """

    def solve_many(self, points_xy: np.ndarray) -> np.ndarray: ...


#: Two stops closer than this (cm) measure "the same point" for the no-stall rule: a third
#: stop within it of two earlier ones adds no information unless its decision says why
#: (``docs/discovery.md``, "No stall").
REPEAT_RADIUS_CM = 2.0

#: A decision that knowingly leads to a stop within ``REPEAT_RADIUS_CM`` of earlier stops
#: says so with this word in its ``reason`` (the scorecard counts the stops that do not).
REPEAT_TAG = "repeat"

#: A rejected target (unreachable, or a stop that would add nothing) excludes the candidate
#: points within this distance of it (cm) from the strategy's later choices.
REJECT_RADIUS_CM = 4.0


#: Optional travel-time oracle: ``travel_time(pose, targets)`` with ``pose = (x, y, theta)``
#: (cm, cm, rad) and ``targets`` (m, 2) cm returns (m,) seconds (``inf`` when unreachable),
#: e.g. read from the HJ value function. When given, the Bayesian mode uses it to re-rank its
#: best few candidates (the cheap geodesic proxy ranks all of them first).
TravelTime = Callable[[tuple[float, float, float], np.ndarray], np.ndarray]


@dataclass(frozen=True)
class AdcModel:
    """The sensor seen through the floor: optional, lets the Bayesian mode weigh readings
    near the sensor's flat top by their raw ADC likelihood instead of censoring them.

    Attributes:
        adc_mean: ``adc_mean(u)`` for an array of u (units of u) returns the mean ADC reading
            over a floor printed for that u (the floor's u -> gray map composed with the
            calibration curve, e.g. ``cal.adc_from_gray(floormap.gray_from_u(u))``); it must
            be monotone in u.
        sigma_adc: the ADC noise of one reading (counts).
        adc_saturation: the ADC value at the working range's upper end; readings beyond it
            are the ``saturated`` ones (``cal.adc_at_range_max``).
    """

    adc_mean: Callable[[np.ndarray], np.ndarray]
    sigma_adc: float
    adc_saturation: float


@dataclass(frozen=True)
class DiscoveryProblem:
    """What a strategy knows about the world before the first measurement.

    Attributes:
        free: (ny, nx) bool, the free region of the Poisson problem (node (i, j) at
            x = j*h, y = i*h, cm). The source is assumed to lie in it.
        h: grid spacing, cm.
        green: the factored Poisson solver (see :class:`GreenSolver`) on the same grid.
        start: start pose (x cm, y cm, theta rad, counter-clockwise from +x).
        strength: the assumed source strength c (the paper modes assume it known; the
            Bayesian mode centres its prior on it and estimates it).
        reachable: (ny, nx) bool, where the car's reference point may be sent (targets and
            maneuver end points are chosen in it); ``None``: the free region eroded by
            ``clearance_cm``.
        clearance_cm: erosion of ``free`` used when ``reachable`` is None, cm (car half
            length plus a margin).
        drivable: (ny, nx) bool, where the car's reference point can drive on the way to a
            target (the planner's inflated free space, usually wider than ``reachable``, which
            keeps stops away from walls); the Bayesian mode's legs and geodesic distances run
            on it. ``None``: ``reachable``.
        u_saturation: the calibrated signal at and above which readings are censored
            (``saturated=True``), units of u; ``None`` if the sensor never saturates.
        u_floor: the signal at and below which the floor prints its darkest gray (readings
            there only say ``u <= u_floor``), units of u; ``None`` to treat them as exact.
        turning_radius: the car's minimum turning radius rho, cm.
        speed: the car's cruising speed, cm/s (for travel-time estimates).
        travel_time: optional travel-time oracle (see :data:`TravelTime`).
        adc_model: optional :class:`AdcModel` (None: readings are used through u alone and
            those near saturation are censored).
    """

    free: np.ndarray
    h: float
    green: GreenSolver
    start: tuple[float, float, float]
    strength: float = 1.0
    reachable: np.ndarray | None = None
    clearance_cm: float = 6.0
    drivable: np.ndarray | None = None
    u_saturation: float | None = None
    u_floor: float | None = None
    turning_radius: float = 15.0
    speed: float = 15.0
    travel_time: TravelTime | None = field(default=None, compare=False)
    adc_model: AdcModel | None = field(default=None, compare=False)


@dataclass(frozen=True)
class Primitive:
    """One motion primitive for the controller: drive ``distance`` cm along an arc.

    Attributes:
        curvature: 1/cm, signed, + turns left (counter-clockwise) when driving forward;
            ``0`` is straight, ``+-1/turning_radius`` is full lock.
        direction: +1 forward, -1 reverse.
        distance: arc length, cm (> 0).
    """

    curvature: float
    direction: int
    distance: float


@dataclass(frozen=True)
class Decision:
    """What to do next.

    Exactly one of the following holds:

    * ``done``: the strategy has finished; ``estimate()`` holds the answer;
    * ``target`` is not None: drive there (x, y cm) with the HJ planner, then measure (a stop);
    * ``maneuver`` is not None: execute these primitives in order with the controller, then
      measure at the end (a stop). ``maneuver == ()`` means "measure where you are".

    ``reason`` is a short human-readable explanation for logs.
    """

    done: bool
    target: tuple[float, float] | None = None
    maneuver: tuple[Primitive, ...] | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        n = int(self.done) + int(self.target is not None) + int(self.maneuver is not None)
        if n != 1:
            raise ValueError("a Decision is exactly one of done, target or maneuver")


@dataclass(frozen=True)
class Estimate:
    """The strategy's current answer.

    Attributes:
        position: estimated source position (x, y) cm.
        strength: estimated (Bayesian) or assumed (paper modes) source strength c.
        region_area: cm^2, the area of the region of possible locations: ``{P_M >= eps}``
            for Algorithm 1, the 95 % highest-posterior-density region for the Bayesian mode,
            ``nan`` for Algorithm 2.
        stops: number of stop measurements taken (``observe_stop`` calls).
        samples_used: number of calibrated samples that entered the estimate.
        field: (ny, nx) float or None: P_M (8) for Algorithm 1, the position posterior
            (sums to 1 over the grid) for the Bayesian mode, None for Algorithm 2.
        field_kind: ``"P_M"``, ``"posterior"`` or ``"none"``.
        strength_std: posterior standard deviation of c (Bayesian), else ``nan``.
        region: (ny, nx) bool or None, the region whose area is ``region_area``.
        sources: every estimated source (x cm, y cm, c), strongest first (the multi-source
            Bayesian mode; ``()`` for the single-source modes, whose one source is
            ``position``).
        k_posterior: P(K = 1, 2, ...) of the number of sources (multi-source mode), else
            ``()``.
    """

    position: tuple[float, float]
    strength: float
    region_area: float
    stops: int
    samples_used: int
    field: np.ndarray | None = None
    field_kind: str = "none"
    strength_std: float = float("nan")
    region: np.ndarray | None = None
    sources: tuple[tuple[float, float, float], ...] = ()
    k_posterior: tuple[float, ...] = ()


class Strategy(Protocol):
    """The interface every discovery strategy implements (see the module docstring)."""

    name: str

    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        """The first decision, given the current pose (x cm, y cm, theta rad)."""
        ...

    def observe_sample(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, t_s: float
    ) -> Decision | None:
        """One calibrated sample taken at (x, y) cm at time ``t_s`` s (any epoch, increasing).

        ``u`` and ``sigma_u`` in units of u; ``saturated``: the reading is censored (the true
        signal is at least ``u``). Returns None to carry on, or a ``done`` Decision when the
        strategy has already found the source mid-leg (the mission may then stop at once;
        ignoring it is also correct: the next ``observe_stop`` returns ``done``).
        """
        ...

    def observe_stop(
        self, x: float, y: float, u: float, sigma_u: float, saturated: bool, n_samples: int
    ) -> Decision:
        """The averaged measurement at a stop at (x, y) cm: mean ``u`` of ``n_samples``
        samples with its standard error ``sigma_u``; returns the next decision.

        The pose's heading, when a strategy needs it (Algorithm 2), is taken from the last
        ``first_target``/``observe_pose`` call; call :meth:`observe_pose` before
        ``observe_stop`` when the heading is known.
        """
        ...

    def observe_pose(self, pose: tuple[float, float, float]) -> None:
        """The car's current pose (x cm, y cm, theta rad); optional, used for planning."""
        ...

    def estimate(self) -> Estimate:
        """The current estimate."""
        ...

    def reject_target(self, point: tuple[float, float], why: str, repeat: bool = False
                      ) -> Decision:
        """The last decision cannot be carried out: ``point`` (x, y cm; a target, or the end
        of a maneuver) is unreachable from the car's pose, or (``repeat``) a stop there would
        repeat earlier ones; ``why`` says which, for the reason. The strategy excludes the points
        within ``REJECT_RADIUS_CM`` of it from then on and returns its next-best decision, or
        ``done`` with an honest reason when it has none (the no-stall rule,
        ``docs/discovery.md``)."""
        ...
