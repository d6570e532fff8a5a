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

Who gets a target: the best candidate for the asking car goes to another car instead when
that car is about to ask too (it measures at the start, or at the stop it was sent to) and
would get there ``claim_margin_s`` sooner (proxy travel times from each car's pose); the
candidate is then *claimed* for that car (the other cars' choices are conditioned on it and
kept apart from it, until that car decides) and the asking car chooses again. A car making
room for another (:meth:`TeamBayes.make_room`, the path reservation's change of target) is
not offered candidates whose geodesic leg passes within ``room_cm`` of the other car's
position, nor ones that end within ``room_cm`` of the other car's way to its target (the
geodesic from its pose): its new target is never behind the other car again; the target it
gave up is set aside for that car until its next stop (not dropped for the team, as the
no-stall rule drops an unreachable one). Every other choice keeps clear of all the other cars
in the same way (``keep_clear``: no leg within ``room_cm`` of another car's position or of
its geodesic to its target, no target within ``room_cm`` of either, while some candidate
qualifies): crossing legs make one car hold for the other, or back off.

The strategy contract (:mod:`~groundstation.planning.discovery.api`) is unchanged; the caller
says which car the next call is for with :meth:`TeamBayes.for_car` (the mission's team brain
does, before every job). With one car it decides exactly as :class:`Bayes`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator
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
        claim_margin_s: the best candidate goes to another car about to ask when that car
            would get there this much sooner (proxy travel time, s).
        room_cm: a car making room for another is not offered a candidate whose leg passes
            this close to the other car, or that ends this close to the other's way, cm.
        keep_clear: every car's choice keeps the same way clear of the other cars (their
            positions and their geodesics to their targets), while any candidate does so
            (else clear of their positions, else any): two legs that cross make one car hold
            for the other, or back off.
    """

    cars: int = 1
    separation_cm: float = 30.0
    condition: bool = True
    stops_per_car: int = 6
    claim_margin_s: float = 0.5
    room_cm: float = 20.0
    keep_clear: bool = True

    def __post_init__(self) -> None:
        if self.cars < 1:
            raise ValueError(f"a team of {self.cars} cars")


class TeamBayes(Bayes):
    """The Bayesian mode shared by a team (see the module docstring)."""

    def __init__(self, problem: DiscoveryProblem, settings: BayesSettings,
                 team: TeamSettings | None = None) -> None:
        team = team or TeamSettings()
        if team.cars > 1:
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
        #: candidates claimed for a car about to ask (x cm, y cm), until it decides
        self.claims: dict[int, tuple[float, float]] = {}
        #: cars whose decision ended their part of the mission
        self.ended: set[int] = set()
        #: car -> the car it makes room for (its next choice keeps clear of that car's way)
        self.room_for: dict[int, int] = {}
        #: targets a car set aside to make room for another (x cm, y cm), until its next stop
        self.set_aside: dict[int, list[tuple[float, float]]] = {}
        #: the car of each queued sample (the queue's first entries; later ones: this car)
        self._queue_cars: list[int] = []

    # -- which car ---------------------------------------------------------------------------
    def for_car(self, car: int) -> None:
        """The next calls are for car ``car`` (its pose becomes the strategy's pose)."""
        if not 0 <= car < self.team.cars:
            raise ValueError(f"car {car}: the team has cars 0..{self.team.cars - 1}")
        self.car = car
        if car in self.car_poses:
            self.pose = self.car_poses[car]

    def _assign(self, d: Decision) -> Decision:
        self.claims.pop(self.car, None)
        self.room_for.pop(self.car, None)
        if d.done:
            self.ended.add(self.car)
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

    def observe_sample(self, x: float, y: float, u: float, sigma_u: float, saturated: bool,
                       t_s: float) -> Decision | None:
        self._queue_cars.append(self.car)
        return super().observe_sample(x, y, u, sigma_u, saturated, t_s)

    def _process(self) -> None:
        """Bin each car's queued samples on their own (:meth:`Bayes._process` merges
        *consecutive* samples within ``bin_cm``; the cars' batches arrive interleaved, and
        a leg's stretch cut into several bins would count its model error several times:
        each bin's model error does not average down)."""
        q = self._queue
        if self.team.cars > 1 and len(q) > 1:
            tags = (self._queue_cars + [self.car] * len(q))[: len(q)]
            order = sorted(range(len(q)), key=tags.__getitem__)     # stable: each car's order
            self._queue = [q[k] for k in order]
        self._queue_cars = []
        super()._process()

    def observe_stop(self, x: float, y: float, u: float, sigma_u: float, saturated: bool,
                     n_samples: int) -> Decision:
        self.assigned.pop(self.car, None)        # measured: no longer ahead of the car
        self.set_aside.pop(self.car, None)
        self.car_stops[self.car] = self.car_stops.get(self.car, 0) + 1
        d = super().observe_stop(x, y, u, sigma_u, saturated, n_samples)
        self.car_poses[self.car] = self.pose
        return self._assign(d)

    def reject_target(self, point: tuple[float, float], why: str, repeat: bool = False
                      ) -> Decision:
        """The no-stall rule as :meth:`Bayes.reject_target` (the point dropped for good, for
        every car), except for a change of target that makes room for another car
        (:meth:`make_room`): the target is still good, only not now for this car: it is
        set aside for this car until its next stop."""
        if self.car in self.room_for:
            self.set_aside.setdefault(self.car, []).append((float(point[0]), float(point[1])))
            d = self._decide()
            return self._assign(dataclasses.replace(d, reason=f"{d.reason} ({why})"))
        return self._assign(super().reject_target(point, why, repeat))

    def make_room(self, keeper: int) -> None:
        """This car's next choice (its change of target) makes room for car ``keeper``:
        no candidate whose leg passes near ``keeper`` or that ends on its way."""
        if keeper != self.car and 0 <= keeper < self.team.cars:
            self.room_for[self.car] = keeper

    # -- joint choice --------------------------------------------------------------------------
    def _others(self) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
        """The other cars' assigned targets and positions (cm)."""
        tg = [t for c, t in self.assigned.items() if c != self.car]
        tg += [t for c, t in self.claims.items() if c != self.car]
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

    @contextlib.contextmanager
    def _posed(self, pose: tuple[float, float, float]) -> Iterator[None]:
        """Within it, the strategy's pose is ``pose`` (x cm, y cm, theta rad) instead of
        this car's (the proxies :meth:`Bayes.travel_times` and ``_tree`` start there)."""
        own = self.pose
        self.pose = pose
        try:
            yield
        finally:
            self.pose = own

    def _travel_times_from(self, pose: tuple[float, float, float]) -> np.ndarray:
        """:meth:`Bayes.travel_times` from ``pose`` (x cm, y cm, theta rad) instead of this
        car's pose (m,) s."""
        with self._posed(pose):
            return self.travel_times()

    def _way(self, car: int) -> np.ndarray:
        """Car ``car``'s way (k, 2) cm: its position, then the geodesic (the strategy's
        8-connected tree) from its pose to its assigned target, if it has one."""
        p = self.car_poses[car]
        pts = [(p[0], p[1])]
        tgt = self.assigned.get(car)
        if tgt is None:
            return np.array(pts)
        with self._posed(p):
            _dist, pred, _hop, root = self._tree()
        fi, fj = self._geo_ij
        k = self.geo.nearest_node(tgt)
        chain: list[int] = []
        while k >= 0 and len(chain) <= pred.size:
            chain.append(k)
            if k == root:
                break
            k = int(pred[k])
        if not chain or chain[-1] != root:     # not reachable: its target alone
            return np.array([*pts, tgt])
        idx = np.array(chain[::-1])
        return np.vstack([np.array(pts), np.column_stack([fj[idx] * self.h, fi[idx] * self.h]),
                          np.array([tgt])])

    def _room_blocked(self, keeper: int) -> tuple[np.ndarray, np.ndarray]:
        """For this car making room for ``keeper``: (candidates whose geodesic leg passes
        within ``room_cm`` of the keeper's position, candidates that end within
        ``room_cm`` of the keeper's way), both (m,) bool."""
        r = self.team.room_cm
        kx, ky = self.car_poses[keeper][:2]
        _d, ptr, nodes, _bins = self._legs_flat()
        fi, fj = self._geo_ij
        close = np.hypot(fj[nodes] * self.h - kx, fi[nodes] * self.h - ky) < r
        cs = np.concatenate([[0], np.cumsum(close, dtype=np.int64)])
        past = (cs[ptr[1:]] - cs[ptr[:-1]]) > 0
        way = self._way(keeper)
        cx, cy = self.cand_xy[:, 0], self.cand_xy[:, 1]
        d2 = np.full(cx.shape, np.inf)
        for wx, wy in way:
            d2 = np.minimum(d2, (cx - wx) ** 2 + (cy - wy) ** 2)
        return past, d2 < r * r

    def _clear_of_others(self) -> tuple[np.ndarray, np.ndarray]:
        """For this car: (candidates whose geodesic leg keeps ``room_cm`` from every other
        car's way (its position and its geodesic to its target) and that end ``room_cm``
        off it, candidates whose leg keeps ``room_cm`` from every other car's position),
        both (m,) bool; cars that ended count by their position only."""
        from scipy.spatial import cKDTree

        r = self.team.room_cm
        m = self.cand_xy.shape[0]
        clear_way = np.ones(m, dtype=bool)
        clear_pos = np.ones(m, dtype=bool)
        others = [c for c in self.car_poses if c != self.car]
        if not others:
            return clear_way, clear_pos
        ways = {c: (self._way(c) if c not in self.ended
                    else np.array([self.car_poses[c][:2]])) for c in others}
        _d, ptr, nodes, _bins = self._legs_flat()
        fi, fj = self._geo_ij
        xy = np.column_stack([fj[nodes] * self.h, fi[nodes] * self.h])
        cs0 = ptr[:-1]
        cs1 = ptr[1:]
        for c in others:
            way = ways[c]
            pos = way[:1]
            for pts, out in ((way, clear_way), (pos, clear_pos)):
                close = cKDTree(pts).query(xy, distance_upper_bound=r)[0] < r
                cs = np.concatenate([[0], np.cumsum(close, dtype=np.int64)])
                out &= (cs[cs1] - cs[cs0]) == 0
                out &= cKDTree(pts).query(self.cand_xy, distance_upper_bound=r)[0] >= r
        return clear_way, clear_pos

    def _claimant(self, b: int, tt: np.ndarray) -> int | None:
        """The other car about to ask (measuring at the start or at its stop) that would
        reach candidate ``b`` ``claim_margin_s`` sooner than this car (``tt``: this car's
        proxy travel times (m,) s), the soonest of them; None: this car takes it."""
        s = self.settings
        bx, by = (float(v) for v in self.cand_xy[b])
        best, best_t = None, float(tt[b]) - self.team.claim_margin_s
        for j in range(self.team.cars):
            if j == self.car or j in self.ended or j in self.claims or j not in self.car_poses:
                continue
            pj = self.car_poses[j]
            tj = self.assigned.get(j)
            if tj is not None and math.hypot(tj[0] - pj[0], tj[1] - pj[1]) > 3.0:
                continue                       # under way to its target: not asking soon
            if math.hypot(bx - pj[0], by - pj[1]) < s.min_target_distance:
                continue                       # it would not be sent there
            t = float(self._travel_times_from(pj)[b])
            if t < best_t:
                best, best_t = j, t
        return best

    def next_target(self) -> tuple[tuple[float, float] | None, str]:
        """This car's target: the candidate with the largest information per second given
        the other cars' assigned (and claimed) stops, away from the other cars, unless
        another car about to ask would get there first (it is claimed for that car and
        this car chooses again); a car making room keeps clear of the other car's way (see
        the module docstring). One car: :meth:`Bayes.next_target`."""
        if self.team.cars == 1:
            return super().next_target()
        s = self.settings
        if self.cand_xy.shape[0] == 0:
            return None, "no candidate targets"
        tt = self.travel_times()
        x, y, _ = self.pose
        cx, cy = self.cand_xy[:, 0], self.cand_xy[:, 1]
        near = np.hypot(cx - x, cy - y) < s.min_target_distance
        for rx, ry in self.rejected + self.set_aside.get(self.car, []):
            near |= np.hypot(cx - rx, cy - ry) < REJECT_RADIUS_CM  # the no-stall rule
        ok0 = np.isfinite(tt) & ~near
        keeper = self.room_for.get(self.car)
        room = ""
        if keeper is not None and keeper in self.car_poses and ok0.any():
            past, on_way = self._room_blocked(keeper)
            if (ok0 & ~past & ~on_way).any():
                ok0 &= ~past & ~on_way
                room = f", clear of car {keeper}'s way"
            elif (ok0 & ~past).any():
                ok0 &= ~past
                room = f", not past car {keeper}"
        elif self.team.keep_clear and ok0.any():
            clear_way, clear_pos = self._clear_of_others()
            if (ok0 & clear_way).any():
                ok0 &= clear_way
                room = ", clear of the other cars' ways"
            elif (ok0 & clear_pos).any():
                ok0 &= clear_pos
                room = ", clear of the other cars"
        claimed = []
        while True:
            targets, positions = self._others()
            apart = np.ones(cx.shape, dtype=bool)
            for ox, oy in targets + positions:
                apart &= np.hypot(cx - ox, cy - oy) >= self.team.separation_cm
            ok = ok0.copy()
            if (ok & apart).any():
                ok &= apart
            if not ok.any():
                return None, "no reachable candidate"
            ig = self.team_information(targets)
            b = self._best(ok, tt, ig)
            if b is None:
                return None, "no reachable candidate"
            j = self._claimant(b, tt)
            if j is None:
                break
            self.claims[j] = (float(cx[b]), float(cy[b]))
            claimed.append(j)
        tx, ty = self.cand_xy[b]
        why = (f"car {self.car}: max team info gain/s: {ig[b]:.2f} nats in {tt[b]:.1f} s "
               f"given {len(targets)} assigned stop(s)")
        if claimed:
            why += " (nearer car(s) " + ", ".join(str(j) for j in claimed) + " first)"
        return (float(tx), float(ty)), why + room

    def _best(self, ok: np.ndarray, tt: np.ndarray, ig: np.ndarray) -> int | None:
        """The index of the candidate with the best information per second among ``ok``
        (m,) bool (``tt`` proxy travel times (m,) s, ``ig`` information (m,) nats),
        re-ranked by the planner's travel time when the problem has one."""
        s = self.settings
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
        return b
