"""Information measures for the Bayesian mode's decisions: the highest-posterior-density
region, the binned mutual information of one reading and the pairwise bound for a leg's
readings."""

from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtr

from groundstation.planning.discovery.bayes.likelihood import _TINY

__all__ = ["hpd_region", "mutual_information", "pairwise_information"]


def hpd_region(p: np.ndarray, mass: float) -> np.ndarray:
    """Highest-density region of a normalized probability vector ``p`` (n,): the smallest set
    of entries whose total reaches ``mass``; (n,) bool."""
    order = np.argsort(p)[::-1]
    c = np.cumsum(p[order])
    k = int(np.searchsorted(c, mass * c[-1])) + 1
    out = np.zeros(p.shape, dtype=bool)
    out[order[: min(k, p.size)]] = True
    return out


def mutual_information(
    means: np.ndarray,
    weights: np.ndarray,
    sd: float | np.ndarray,
    lo: float,
    hi: float,
    max_bins: int = 80,
) -> np.ndarray:
    """Expected information gain (nats) of one reading per candidate.

    Args:
        means: (m, K) predicted ln u of K hypotheses at m candidates.
        weights: (K,) hypothesis probabilities (sum 1).
        sd: predictive standard deviation of the reading given a hypothesis: a number, or
            (m, K) per candidate and hypothesis.
        lo, hi: censoring limits of ln u (-inf/inf for none): outcomes below lo (above hi)
            fall into one bin.
        max_bins: cap on the number of outcome bins per candidate.

    Returns:
        (m,) mutual information between the hypothesis and the binned outcome.
    """
    m, _ = means.shape
    out = np.zeros(m)
    w = weights / weights.sum()
    sds = np.broadcast_to(np.asarray(sd, dtype=float), means.shape)
    for c in range(m):
        mu = means[c]
        sdc = sds[c]
        a = max(float((mu - 4 * sdc).min()), lo)
        b = min(float((mu + 4 * sdc).max()), hi)
        if not b > a:
            continue
        nb = int(min(max_bins, max(2, math.ceil((b - a) / (0.5 * float(sdc.min()))))))
        edges = np.linspace(a, b, nb + 1)
        cdf = ndtr((edges[None, :] - mu[:, None]) / sdc[:, None])  # (K, nb+1)
        pk = np.diff(cdf, axis=1)
        pk = np.concatenate([cdf[:, :1], pk, 1.0 - cdf[:, -1:]], axis=1)  # tails as bins
        pk = np.maximum(pk, 0.0)
        pb = w @ pk
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(pk > 0, pk * (np.log(pk + _TINY) - np.log(pb[None, :] + _TINY)), 0.0)
        out[c] = float(w @ t.sum(axis=1))
    return out


def pairwise_information(means: np.ndarray, precision: np.ndarray, weights: np.ndarray) -> float:
    """Expected information gain (nats) of a vector of Gaussian readings about K hypotheses:
    the pairwise-distance lower bound of Kolchinsky & Tracey (2017) with the Bhattacharyya
    distance, ``-sum_i w_i ln sum_j w_j exp(-D_ij / 8)``, ``D_ij = sum_p precision_p
    (means[p, i] - means[p, j])^2``.

    Args:
        means: (P, K) predicted readings at P points under K hypotheses.
        precision: (P,) inverse variance of each reading (the same under every hypothesis).
        weights: (K,) hypothesis probabilities (sum 1).

    Returns:
        The estimate, in [0, H(weights)]; it never decreases when a reading is added.
    """
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu = np.asarray(means, dtype=float)
    a = (mu - (mu @ w)[:, None]) * np.sqrt(np.asarray(precision, dtype=float))[:, None]
    sq = np.einsum("pk,pk->k", a, a)
    e = a.T @ a  # becomes exp(-D_ij / 8) in place
    e *= -2.0
    e += sq[:, None]
    e += sq[None, :]
    np.maximum(e, 0.0, out=e)
    e *= -0.125
    np.exp(e, out=e)
    np.fill_diagonal(e, 1.0)
    # the j = i term alone is w_i > 0, so the sum needs no shift against underflow
    return max(0.0, -float(w @ np.log(e @ w)))
