"""The Bayesian, information-driven mode: :mod:`.likelihood` (the compiled posterior
updates), :mod:`.information` (HPD region, mutual information, the pairwise bound),
:mod:`.strategy` (:class:`Bayes`: samples and stops in, the next target or done out)."""

from __future__ import annotations

from groundstation.planning.discovery.bayes.information import (
    hpd_region,
    mutual_information,
    pairwise_information,
)
from groundstation.planning.discovery.bayes.strategy import Bayes

__all__ = ["Bayes", "hpd_region", "mutual_information", "pairwise_information"]
