"""Several cars, one posterior: the Bayesian mode shared by a team, with targets chosen
jointly (issue 19).

:class:`TeamBayes` is the Bayesian mode (:class:`~groundstation.planning.discovery.bayes.
strategy.Bayes`) with one posterior that every car's samples and stops update, and a joint
choice of targets: when car ``i`` asks for its next target, the other cars' targets still
ahead of them are already assigned (greedy sequential assignment), and each candidate's
expected information is *conditioned on* their expected stops:

    I(candidate | assigned) = I(assigned + candidate's leg) - I(assigned)

(both with :func:`~groundstation.planning.discovery.bayes.information.pairwise_information`,
the same bound the single-car mode uses), so that a car is never sent to explain what another
car's stop will already explain; divided by the car's own travel time as in the single-car
mode. Candidates closer than ``separation_cm`` to another car's target or position are not
offered at all (two cars never meet at one place).

The strategy contract (:mod:`~groundstation.planning.discovery.api`) is unchanged; the caller
says which car the next call is for with :meth:`TeamBayes.for_car` (the mission's team brain
does, before every job). With one car it decides exactly as :class:`Bayes`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from groundstation.planning.discovery.api import REJECT_RADIUS_CM, Decision, DiscoveryProblem
from groundstation.planning.discovery.bayes.information import pairwise_information
from groundstation.planning.discovery.bayes.strategy import Bayes
from groundstation.planning.discovery.settings import BayesSettings

__all__ = ["TeamBayes", "TeamSettings"]

_TINY = 1e-30


@dataclass(frozen=True)
class TeamSettings:
    """How a team shares one posterior.

    Attributes:
        cars: the team's size (>= 1).
        separation_cm: a candidate closer than this to another car's assigned target or
            current position is never chosen, cm.
        condition: condition each candidate's information on the other cars' assigned stops
            (False: each car maximizes its own leg's information, only the separation rule
            keeps them apart; for the study in benchmarks).
        stops_per_car: the stop budget grows with the team: ``max_stops`` of the Bayesian
            settings plus this many per car beyond the first.
    """

    cars: int = 1
    separation_cm: float = 30.0
    condition: bool = True
    stops_per_car: int = 6

    def __post_init__(self) -> None:
        if self.cars < 1:
            raise ValueError(f"a team of {self.cars} cars")


class TeamBayes(Bayes):
    """The Bayesian mode shared by a team (see the module docstring)."""

    def __init__(self, problem: DiscoveryProblem, settings: BayesSettings,
                 team: TeamSettings | None = None) -> None:
        team = team or TeamSettings()
        if team.cars > 1:
            import dataclasses
            settings = dataclasses.replace(
                settings, max_stops=settings.max_stops + team.stops_per_car * (team.cars - 1))
        super().__init__(problem, settings)
        self.team = team
        self.car = 0
        #: each car's last known pose (x cm, y cm, theta rad)
        self.car_poses: dict[int, tuple[float, float, float]] = {}
        #: each car's target still ahead of it (x cm, y cm)
        self.assigned: dict[int, tuple[float, float]] = {}
        #: stops per car
        self.car_stops: dict[int, int] = {}

    # -- which car ---------------------------------------------------------------------------
    def for_car(self, car: int) -> None:
        """The next calls are for car ``car`` (its pose becomes the strategy's pose)."""
        if not 0 <= car < self.team.cars:
            raise ValueError(f"car {car}: the team has cars 0..{self.team.cars - 1}")
        self.car = car
        if car in self.car_poses:
            self.pose = self.car_poses[car]

    def _assign(self, d: Decision) -> Decision:
        if d.target is not None:
            self.assigned[self.car] = (float(d.target[0]), float(d.target[1]))
        else:
            self.assigned.pop(self.car, None)
        return d

    # -- the strategy API, per car -----------------------------------------------------------
    def first_target(self, pose: tuple[float, float, float]) -> Decision:
        self.car_poses[self.car] = tuple(float(v) for v in pose)  # type: ignore[assignment]
        return self._assign(super().first_target(pose))

    def observe_pose(self, pose: tuple[float, float, float]) -> None:
        self.car_poses[self.car] = tuple(float(v) for v in pose)  # type: ignore[assignment]
        super().observe_pose(pose)

    def observe_stop(self, x: float, y: float, u: float, sigma_u: float, saturated: bool,
                     n_samples: int) -> Decision:
        self.assigned.pop(self.car, None)        # measured: no longer ahead of the car
        self.car_stops[self.car] = self.car_stops.get(self.car, 0) + 1
        d = super().observe_stop(x, y, u, sigma_u, saturated, n_samples)
        self.car_poses[self.car] = self.pose
        return self._assign(d)

    # -- joint choice --------------------------------------------------------------------------
    def _others(self) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
        """The other cars' assigned targets and positions (cm)."""
        tg = [t for c, t in self.assigned.items() if c != self.car]
        ps = [(p[0], p[1]) for c, p in self.car_poses.items() if c != self.car]
        return tg, ps

    def team_information(self, assigned: list[tuple[float, float]]) -> np.ndarray:
        """Expected information (nats) of each candidate's leg given the stops at
        ``assigned`` (m,): ``I(assigned + leg) - I(assigned)``, clipped at 0. With no
        assigned stop this is :meth:`Bayes.leg_information`."""
        if not assigned or not self.team.condition:
            return self.leg_information()
        g = self.geo
        ny, nx = self.shape
        idx = []
        for tx, ty in assigned:
            i, j = round(ty / self.h), round(tx / self.h)
            if 0 <= i < ny and 0 <= j < nx and g.index[i, j] >= 0:
                idx.append(int(g.index[i, j]))
        if not idx:
            return self.leg_information()
        extra = np.array(sorted(set(idx)), dtype=np.int64)
        # the same predictive model as Bayes.leg_information, with the assigned stops added
        s = self.settings
        m = self.cand_xy.shape[0]
        legs = self.legs()[1]
        ends = self._cand_node
        used = np.unique(np.concatenate([ends[ends >= 0], extra, *[nd for nd, _ in legs]]))
        pos = np.full(self._geo_ij[0].size, -1, dtype=np.int64)
        pos[used] = np.arange(used.size)
        f, w, var_model, noise = self._predicted(used)
        n_bin = max(1.0, s.bin_cm / (self.problem.speed / s.sample_rate_hz))
        var_move = noise / n_bin + var_model
        var_stop = noise / s.stop_samples + var_model
        ex = pos[extra]
        ex_prec = 1.0 / var_stop[ex]
        base = pairwise_information(f[ex], ex_prec, w)
        out = np.zeros(m)
        for c in range(m):
            end = int(ends[c])
            if end < 0:
                continue
            nodes, bins = legs[c]
            end, nodes = int(pos[end]), pos[nodes]
            if s.leg_samples and nodes.size:
                pts = np.concatenate([nodes, [end], ex])
                prec = np.concatenate([bins / var_move[nodes], [1.0 / var_stop[end]], ex_prec])
            else:
                pts = np.concatenate([[end], ex])
                prec = np.concatenate([[1.0 / var_stop[end]], ex_prec])
            out[c] = max(0.0, pairwise_information(f[pts], prec, w) - base)
        return out

    def next_target(self) -> tuple[tuple[float, float] | None, str]:
        """This car's target: the candidate with the largest information per second given
        the other cars' assigned stops, away from the other cars (see the module
        docstring). One car: :meth:`Bayes.next_target`."""
        if self.team.cars == 1:
            return super().next_target()
        s = self.settings
        if self.cand_xy.shape[0] == 0:
            return None, "no candidate targets"
        tt = self.travel_times()
        x, y, _ = self.pose
        cx, cy = self.cand_xy[:, 0], self.cand_xy[:, 1]
        near = np.hypot(cx - x, cy - y) < s.min_target_distance
        for rx, ry in self.rejected:   # the no-stall rule (Bayes.reject_target)
            near |= np.hypot(cx - rx, cy - ry) < REJECT_RADIUS_CM
        targets, positions = self._others()
        apart = np.ones(cx.shape, dtype=bool)
        for ox, oy in targets + positions:
            apart &= np.hypot(cx - ox, cy - oy) >= self.team.separation_cm
        ok = np.isfinite(tt) & ~near
        if (ok & apart).any():
            ok &= apart
        if not ok.any():
            return None, "no reachable candidate"
        ig = self.team_information(targets)
        rate = np.where(ok, ig / tt**s.time_exponent, -np.inf)
        b = int(np.argmax(rate))
        if self.problem.travel_time is not None:
            order = np.argsort(rate)[::-1]
            order = order[np.isfinite(rate[order])]
            for k0 in range(0, order.size, s.rerank):
                best = order[k0 : k0 + s.rerank]
                t2 = np.asarray(self.problem.travel_time(self.pose, self.cand_xy[best]),
                                dtype=float)
                if not np.isfinite(t2).any():
                    continue
                r2 = np.where(np.isfinite(t2),
                              ig[best] / (t2 + s.stop_time_s) ** s.time_exponent, -np.inf)
                b = int(best[int(np.argmax(r2))])
                break
        tx, ty = self.cand_xy[b]
        return (float(tx), float(ty)), (f"car {self.car}: max team info gain/s: {ig[b]:.2f} "
                                        f"nats in {tt[b]:.1f} s given {len(targets)} "
                                        "assigned stop(s)")
