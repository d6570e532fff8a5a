"""Reference values for the forward-only car: the exact shortest path to a *point*.

The shortest forward path of curvature <= 1/rho from a pose to a point with free final
heading is CS or CC (Bui, Soueres, Boissonnat, Laumond 1994). ``cs_length`` is the closed
form of the two CS candidates (turn left or right until the target is dead ahead, then go
straight; valid when the target lies outside that turning circle). ``dubins_point_length``
is an independent check: the minimum over the final heading of the six Dubins words
(LSL, RSR, LSR, RSL, RLR, LRL). Every word is verified in the tests by integrating it.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2 * math.pi


def _mod(a: np.ndarray) -> np.ndarray:
    return np.mod(a, TWO_PI)


def to_local(pose: tuple[float, float, float], target: tuple[float, float]) -> tuple[float, float]:
    x, y, th = pose
    dx, dy = target[0] - x, target[1] - y
    return math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy


def cs_candidates(pose: tuple[float, float, float], target: tuple[float, float],
                  rho: float) -> tuple[float, float]:
    """(LS, RS) lengths; inf when the target is inside that turning circle."""
    lx, ly = to_local(pose, target)
    out = []
    for side in (1.0, -1.0):  # left circle centre (0, rho), right (0, -rho)
        y = side * ly  # mirror the right turn onto the left one
        dc = math.hypot(lx, y - rho)
        if dc < rho:
            out.append(math.inf)
            continue
        straight = math.sqrt(max(dc * dc - rho * rho, 0.0))
        beta = math.atan2(y - rho, lx)  # bearing of the target from the centre
        psi = beta - math.acos(min(rho / dc, 1.0))  # polar angle of the tangent point
        alpha = (psi + math.pi / 2) % TWO_PI  # turned angle from polar angle -pi/2
        out.append(rho * alpha + straight)
    return out[0], out[1]


def cs_length(pose: tuple[float, float, float], target: tuple[float, float], rho: float) -> float:
    return min(cs_candidates(pose, target, rho))


def circle_margin(pose: tuple[float, float, float], target: tuple[float, float],
                  rho: float) -> float:
    """Distance of the target from the nearer turning circle (its rim), cm."""
    lx, ly = to_local(pose, target)
    return min(abs(math.hypot(lx, ly - rho) - rho), abs(math.hypot(lx, ly + rho) - rho))


def dubins_words(d: np.ndarray, al: np.ndarray, be: np.ndarray) -> dict[str, tuple[np.ndarray, ...]]:
    """Normalized (rho = 1) segment lengths (t, p, q) of the six words; nan where invalid.

    ``d`` distance / rho, ``al``/``be`` start/end heading minus the bearing of the goal."""
    sa, ca, sb, cb = np.sin(al), np.cos(al), np.sin(be), np.cos(be)
    cab = np.cos(al - be)
    w: dict[str, tuple[np.ndarray, ...]] = {}
    with np.errstate(invalid="ignore"):
        p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)
        tmp = np.arctan2(cb - ca, d + sa - sb)
        w["LSL"] = (_mod(-al + tmp), np.sqrt(np.where(p2 >= 0, p2, np.nan)), _mod(be - tmp))
        p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)
        tmp = np.arctan2(ca - cb, d - sa + sb)
        w["RSR"] = (_mod(al - tmp), np.sqrt(np.where(p2 >= 0, p2, np.nan)), _mod(-be + tmp))
        p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)
        p = np.sqrt(np.where(p2 >= 0, p2, np.nan))
        tmp = np.arctan2(-ca - cb, d + sa + sb) - np.arctan2(-2.0, p)
        w["LSR"] = (_mod(-al + tmp), p, _mod(-_mod(be) + tmp))
        p2 = d * d - 2 + 2 * cab - 2 * d * (sa + sb)
        p = np.sqrt(np.where(p2 >= 0, p2, np.nan))
        tmp = np.arctan2(ca + cb, d - sa - sb) - np.arctan2(2.0, p)
        w["RSL"] = (_mod(al - tmp), p, _mod(be - tmp))
        tmp = (6.0 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8.0
        p = _mod(TWO_PI - np.arccos(np.where(np.abs(tmp) <= 1, tmp, np.nan)))
        t = _mod(al - np.arctan2(ca - cb, d - sa + sb) + p / 2)
        w["RLR"] = (t, p, _mod(al - be - t + p))
        tmp = (6.0 - d * d + 2 * cab + 2 * d * (sb - sa)) / 8.0
        p = _mod(TWO_PI - np.arccos(np.where(np.abs(tmp) <= 1, tmp, np.nan)))
        t = _mod(-al - np.arctan2(ca - cb, d + sa - sb) + p / 2)
        w["LRL"] = (t, p, _mod(_mod(be) - al - t + p))
    return w


def integrate_word(pose: tuple[float, float, float], word: str, seg: tuple[float, float, float],
                   rho: float) -> tuple[float, float, float]:
    """End pose of a Dubins word with normalized segment lengths ``seg``."""
    x, y, th = pose
    for ch, s in zip(word, seg, strict=True):
        L = s * rho
        if ch == "S":
            x, y = x + L * math.cos(th), y + L * math.sin(th)
        else:
            k = 1.0 if ch == "L" else -1.0
            th2 = th + k * s
            x, y = x + k * rho * (math.sin(th2) - math.sin(th)), y - k * rho * (math.cos(th2) - math.cos(th))
            th = th2
    return x, y, th


def dubins_point_length(pose: tuple[float, float, float], target: tuple[float, float],
                        rho: float, n_heading: int = 3600) -> float:
    """min over final heading (n_heading samples, then a local refinement) of the Dubins
    lengths, cm."""
    x, y, th = pose
    dx, dy = target[0] - x, target[1] - y
    d = math.hypot(dx, dy) / rho
    phi = math.atan2(dy, dx)

    def best(heads: np.ndarray) -> np.ndarray:
        al = np.full_like(heads, _mod(np.array(th - phi)))
        be = _mod(heads - phi)
        dd = np.full_like(heads, d)
        lens = [np.nansum(np.stack(v), axis=0) + np.where(np.isnan(np.stack(v)).any(axis=0), np.inf, 0)
                for v in dubins_words(dd, al, be).values()]
        return np.min(np.stack(lens), axis=0) * rho

    heads = np.linspace(0, TWO_PI, n_heading, endpoint=False)
    vals = best(heads)
    k = int(np.argmin(vals))
    fine = heads[k] + np.linspace(-TWO_PI / n_heading, TWO_PI / n_heading, 401)
    return float(min(vals.min(), best(fine).min()))
