"""Reference values for the Reeds-Shepp car: the exact shortest path forwards and backwards.

Shares no code with the planner. A Reeds-Shepp path (Reeds & Shepp 1990) from a pose to a
pose, with curvature at most ``1/rho`` and either sign of the speed, is shortest among the
families CSC, CCC (C|C|C, C|CC, CC|C), CCCC (CC|CC, C|CC|C), CCSC / CSCC (C|C_{pi/2}SC and
reversed) and CCSCC (C|C_{pi/2}SC_{pi/2}|C); each is written here for one base word and
obtained for the others by the three symmetries of the problem:

- *timeflip* ``(x, y, phi) -> (-x, y, -phi)``: every segment's sign flips (drive it backwards);
- *reflect* ``(x, y, phi) -> (x, -y, -phi)``: L and R swap;
- *backwards* ``(x, y, phi) -> (x cos phi + y sin phi, x sin phi - y cos phi, phi)``: the word
  read in reverse order.

Normalized coordinates: ``rho = 1``, the goal pose in the start's frame. A word is a tuple of
(letter, signed normalized length); L turns left, R right, S straight; a negative length is
driven backwards. :func:`word_end` integrates a word, so every candidate can be checked to
end at the goal (the tests do that for all of them). :func:`rs_length` is the shortest;
``switch_cost`` adds a cost per change of direction (a cusp), which then makes the 48 words a
candidate set whose minimum is an upper bound of the penalized value (exact with cost 0).
:func:`rs_point_length` is the value the HJ solver approximates: the shortest path to a
*point* (free final heading), the minimum over the final heading.

The formulas follow the paper's section 8 (8.1-8.11) as they are commonly written (with the
known correction of 8.11); written from the equations, then verified by integration.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import numpy as np

TWO_PI = 2 * math.pi
HALF_PI = 0.5 * math.pi
EPS = 1e-10

Word = tuple[tuple[str, float], ...]


def _m2pi(a: np.ndarray) -> np.ndarray:
    """a wrapped into (-pi, pi]."""
    v = np.fmod(a, TWO_PI)
    v = np.where(v < -math.pi, v + TWO_PI, v)
    return np.where(v > math.pi, v - TWO_PI, v)


def _polar(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.hypot(x, y), np.arctan2(y, x)


# -- base words: arrays (x, y, phi) -> (segment lengths, valid mask) ---------------------
# Every function takes arrays of one shape and returns a tuple of segment arrays of that
# shape and the mask where the word exists; lengths are garbage where it does not.
Seg = tuple[tuple[np.ndarray, ...], np.ndarray]


def _lsl(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> Seg:
    """L+ S+ L+ (8.1)."""
    u, t = _polar(x - np.sin(phi), y - 1.0 + np.cos(phi))
    v = _m2pi(phi - t)
    return (t, u, v), (t >= -EPS) & (v >= -EPS)


def _lsr(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> Seg:
    """L+ S+ R+ (8.2)."""
    r1, t1 = _polar(x + np.sin(phi), y - 1.0 - np.cos(phi))
    r1 = r1 * r1
    ok = r1 >= 4.0
    u = np.sqrt(np.where(ok, r1 - 4.0, 0.0))
    t = _m2pi(t1 + np.arctan2(2.0, u))
    v = _m2pi(t - phi)
    return (t, u, v), ok & (t >= -EPS) & (v >= -EPS)


def _lrl(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> Seg:
    """L+ R- L (8.3/8.4)."""
    r, th = _polar(x - np.sin(phi), y - 1.0 + np.cos(phi))
    ok = r <= 4.0
    u = -2.0 * np.arcsin(np.minimum(0.25 * r, 1.0))
    t = _m2pi(th + 0.5 * u + math.pi)
    v = _m2pi(phi - t + u)
    return (t, u, v), ok & (t >= -EPS) & (u <= EPS)


def _tau_omega(u: np.ndarray, v: np.ndarray, xi: np.ndarray, eta: np.ndarray,
               phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    delta = _m2pi(u - v)
    a = np.sin(u) - np.sin(delta)
    b = np.cos(u) - np.cos(delta) - 1.0
    t1 = np.arctan2(eta * a - xi * b, xi * a + eta * b)
    t2 = 2.0 * (np.cos(delta) - np.cos(v) - np.cos(u)) + 3.0
    tau = np.where(t2 < 0, _m2pi(t1 + math.pi), _m2pi(t1))
    return tau, _m2pi(tau - u + v - phi)


def _lrlr_a(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> Seg:
    """L+ R+ L- R- (8.7): lengths (t, u, -u, v)."""
    xi, eta = x + np.sin(phi), y - 1.0 - np.cos(phi)
    r = 0.25 * (2.0 + np.hypot(xi, eta))
    ok = r <= 1.0
    u = np.arccos(np.minimum(r, 1.0))
    t, v = _tau_omega(u, -u, xi, eta, phi)
    return (t, u, -u, v), ok & (t >= -EPS) & (v <= EPS)


def _lrlr_b(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> Seg:
    """L+ R- L- R+ (8.8): lengths (t, u, u, v) with -pi/2 <= u < 0."""
    xi, eta = x + np.sin(phi), y - 1.0 - np.cos(phi)
    r = (20.0 - xi * xi - eta * eta) / 16.0
    ok = (r >= 0.0) & (r <= 1.0)
    u = -np.arccos(np.clip(r, 0.0, 1.0))
    t, v = _tau_omega(u, u, xi, eta, phi)
    return (t, u, u, v), ok & (u >= -HALF_PI) & (t >= -EPS) & (v >= -EPS)


def _lrsl(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> Seg:
    """L+ R-(pi/2) S- L- (8.9)."""
    r, th = _polar(x - np.sin(phi), y - 1.0 + np.cos(phi))
    ok = r >= 2.0
    q = np.sqrt(np.where(ok, r * r - 4.0, 0.0))
    u = 2.0 - q
    t = _m2pi(th + np.arctan2(q, -2.0))
    v = _m2pi(phi - HALF_PI - t)
    return (t, np.full_like(t, -HALF_PI), u, v), ok & (t >= -EPS) & (u <= EPS) & (v <= EPS)


def _lrsr(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> Seg:
    """L+ R-(pi/2) S- R- (8.10)."""
    xi, eta = x + np.sin(phi), y - 1.0 - np.cos(phi)
    r, t = _polar(-eta, xi)
    u = 2.0 - r
    v = _m2pi(t + HALF_PI - phi)
    return ((t, np.full_like(t, -HALF_PI), u, v),
            (r >= 2.0) & (t >= -EPS) & (u <= EPS) & (v <= EPS))


def _lrslr(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> Seg:
    """L+ R-(pi/2) S- L-(pi/2) R+ (8.11, corrected)."""
    xi, eta = x + np.sin(phi), y - 1.0 - np.cos(phi)
    r, _ = _polar(xi, eta)
    ok = r >= 2.0
    u = 4.0 - np.sqrt(np.where(ok, r * r - 4.0, 0.0))
    t = _m2pi(np.arctan2((4.0 - u) * xi - 2.0 * eta, -2.0 * xi + (u - 4.0) * eta))
    v = _m2pi(t - phi)
    q = np.full_like(t, -HALF_PI)
    return (t, q, u, q, v), ok & (u <= EPS) & (t >= -EPS) & (v >= -EPS)


#: (base function, its letters, whether the "backwards" symmetry is applied too)
_BASES = (
    (_lsl, "LSL", False), (_lsr, "LSR", False), (_lrl, "LRL", True),
    (_lrlr_a, "LRLR", False), (_lrlr_b, "LRLR", False),
    (_lrsl, "LRSL", True), (_lrsr, "LRSR", True), (_lrslr, "LRSLR", False),
)
_SWAP = {"L": "R", "R": "L", "S": "S"}


def _families(x: np.ndarray, y: np.ndarray, phi: np.ndarray
              ) -> Iterator[tuple[str, tuple[np.ndarray, ...], np.ndarray]]:
    """Every family (base word under the symmetries) for arrays of normalized goal poses:
    (letters, segment length arrays, valid mask) each."""
    cphi, sphi = np.cos(phi), np.sin(phi)
    xb, yb = x * cphi + y * sphi, x * sphi - y * cphi
    for fn, letters, back in _BASES:
        frames = [(x, y, False)]
        if back:
            frames.append((xb, yb, True))
        for fx, fy, rev in frames:
            for flip in (False, True):
                for refl in (False, True):
                    seg, ok = fn(-fx if flip else fx, -fy if refl else fy,
                                 -phi if flip != refl else phi)
                    lets = "".join(_SWAP[c] if refl else c for c in letters)
                    lens = tuple(-q if flip else q for q in seg)
                    if rev:
                        lets, lens = lets[::-1], lens[::-1]
                    yield lets, lens, ok


def candidates(x: float, y: float, phi: float) -> Iterator[Word]:
    """Every Reeds-Shepp word (normalized lengths) from the origin, heading 0, to the pose
    (x, y, phi) of the normalized problem: the valid members of the 48 families."""
    a = [np.array([float(v)]) for v in (x, y, phi)]
    for lets, lens, ok in _families(*a):
        if ok[0]:
            yield tuple((c, float(q[0])) for c, q in zip(lets, lens, strict=True))


def rs_costs(x: np.ndarray, y: np.ndarray, phi: np.ndarray, switch_cost: float = 0.0
             ) -> np.ndarray:
    """The cheapest word's cost (normalized length + ``switch_cost`` per cusp, both in units
    of rho) to each normalized goal pose of the arrays (same shape)."""
    best = np.full(np.shape(x), np.inf)
    for _, lens, ok in _families(x, y, phi):
        cost = sum(np.abs(q) for q in lens)
        if switch_cost:
            last = np.zeros(np.shape(x))
            n = np.zeros(np.shape(x))
            for q in lens:
                sg = np.where(q > 1e-9, 1.0, np.where(q < -1e-9, -1.0, 0.0))
                n += (sg != 0) & (last != 0) & (sg != last)
                last = np.where(sg != 0, sg, last)
            cost = cost + switch_cost * n
        best = np.where(ok, np.minimum(best, cost), best)
    return best


def word_end(word: Word, rho: float = 1.0,
             start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    """The end pose of ``word`` (normalized lengths, scaled by ``rho``) from ``start``."""
    x, y, th = start
    for c, s in word:
        if c == "S":
            x, y = x + rho * s * math.cos(th), y + rho * s * math.sin(th)
            continue
        k = 1.0 if c == "L" else -1.0
        th2 = th + k * s
        x += k * rho * (math.sin(th2) - math.sin(th))
        y -= k * rho * (math.cos(th2) - math.cos(th))
        th = th2
    return x, y, th


def cusps(word: Word, tol: float = 1e-9) -> int:
    """Changes of direction along ``word`` (segments shorter than ``tol`` skipped)."""
    signs = [1 if s > 0 else -1 for _, s in word if abs(s) > tol]
    return sum(1 for a, b in itertools.pairwise(signs) if a != b)


def _local(start: tuple[float, float, float], goal: tuple[float, float, float],
           rho: float) -> tuple[float, float, float]:
    x, y, th = start
    dx, dy = (goal[0] - x) / rho, (goal[1] - y) / rho
    c, s = math.cos(th), math.sin(th)
    return c * dx + s * dy, -s * dx + c * dy, goal[2] - th


def rs_shortest(start: tuple[float, float, float], goal: tuple[float, float, float],
                rho: float, switch_cost: float = 0.0) -> tuple[float, Word]:
    """The cheapest Reeds-Shepp word from pose ``start`` to pose ``goal`` (cm, rad): its
    length plus ``switch_cost`` per cusp (cm) and the word (normalized lengths)."""
    x, y, phi = _local(start, goal, rho)
    best = math.inf
    arg: Word = ()
    for w in candidates(x, y, phi):
        cost = rho * sum(abs(s) for _, s in w) + switch_cost * cusps(w)
        if cost < best:
            best, arg = cost, w
    return best, arg


def rs_length(start: tuple[float, float, float], goal: tuple[float, float, float],
              rho: float) -> float:
    """The Reeds-Shepp distance from pose ``start`` to pose ``goal``, cm."""
    return rs_shortest(start, goal, rho)[0]


def rs_point_lengths(poses: np.ndarray, target: tuple[float, float], rho: float,
                     switch_cost: float = 0.0, n_heading: int = 180) -> np.ndarray:
    """The shortest Reeds-Shepp paths from ``poses`` (m, 3) (x cm, y cm, theta rad) to the
    point ``target`` (free final heading): (m,) cm (with ``switch_cost`` cm per cusp: the
    best of the 48 words so penalized). The minimum over ``n_heading`` final headings, then
    twice over 21 headings around each of the two best (each time 10x finer; the distance
    is continuous in the final heading; against 1440 headings the same to 1e-7 cm on 150
    random poses)."""
    P = np.asarray(poses, dtype=float).reshape(-1, 3)
    dx, dy = (target[0] - P[:, 0]) / rho, (target[1] - P[:, 1]) / rho
    c, s = np.cos(P[:, 2]), np.sin(P[:, 2])
    x, y = (c * dx + s * dy)[:, None], (-s * dx + c * dy)[:, None]

    def f(heads: np.ndarray) -> np.ndarray:            # heads (m, q) -> costs (m, q)
        phi = heads - P[:, 2:3]
        return rs_costs(np.broadcast_to(x, phi.shape), np.broadcast_to(y, phi.shape), phi,
                        switch_cost / rho)

    heads = np.broadcast_to(np.linspace(0.0, TWO_PI, n_heading, endpoint=False),
                            (len(P), n_heading))
    vals = f(heads)
    best = vals.min(axis=1)
    for k in np.argsort(vals, axis=1)[:, :2].T:
        centre, step = heads[np.arange(len(P)), k], TWO_PI / n_heading
        for _ in range(2):
            fine = centre[:, None] + np.linspace(-step, step, 21)[None, :]
            fv = f(fine)
            centre = fine[np.arange(len(P)), np.argmin(fv, axis=1)]
            best = np.minimum(best, fv.min(axis=1))
            step /= 10
    return rho * best


def rs_point_length(pose: tuple[float, float, float], target: tuple[float, float], rho: float,
                    switch_cost: float = 0.0) -> float:
    """:func:`rs_point_lengths` of one pose, cm."""
    return float(rs_point_lengths(np.array([pose]), target, rho, switch_cost)[0])
