"""Source discovery: the paper's Algorithms 1 (reciprocity) and 2 (gradient) and our Bayesian
mode, as pure strategy objects (see :mod:`groundstation.planning.discovery.api` for the contract and
``docs/discovery.md`` for the algorithms and their defaults)."""

from __future__ import annotations

from groundstation.planning.discovery.api import (
    AdcModel,
    Decision,
    DiscoveryProblem,
    Estimate,
    GreenSolver,
    Primitive,
    Strategy,
    TravelTime,
)
from groundstation.planning.discovery.settings import (
    BayesMultiSettings,
    BayesSettings,
    GradientSettings,
    ReciprocitySettings,
)

__all__ = [
    "ALGORITHMS",
    "AdcModel",
    "BayesMultiSettings",
    "BayesSettings",
    "Decision",
    "DiscoveryProblem",
    "Estimate",
    "GradientSettings",
    "GreenSolver",
    "Primitive",
    "ReciprocitySettings",
    "Strategy",
    "TravelTime",
    "make_strategy",
]

#: The algorithm names ``make_strategy`` accepts.
ALGORITHMS = ("reciprocity", "gradient", "bayes", "bayes-multi")

Settings = ReciprocitySettings | GradientSettings | BayesSettings | BayesMultiSettings


def make_strategy(
    name: str, problem: DiscoveryProblem, settings: Settings | None = None
) -> Strategy:
    """A fresh strategy for ``name`` ("reciprocity", "gradient", "bayes" or "bayes-multi",
    the Bayesian mode over an unknown number of sources).

    ``settings`` must be the matching settings class (None: its defaults). Construction may
    take a fraction of a second (the Bayesian mode precomputes its candidates' Green's
    functions).
    """
    if name == "reciprocity":
        from groundstation.planning.discovery.reciprocity import Reciprocity

        if settings is not None and not isinstance(settings, ReciprocitySettings):
            raise TypeError("reciprocity needs ReciprocitySettings")
        return Reciprocity(problem, settings or ReciprocitySettings())
    if name == "gradient":
        from groundstation.planning.discovery.gradient import Gradient

        if settings is not None and not isinstance(settings, GradientSettings):
            raise TypeError("gradient needs GradientSettings")
        return Gradient(problem, settings or GradientSettings())
    if name == "bayes":
        from groundstation.planning.discovery.bayes import Bayes

        if settings is not None and not isinstance(settings, BayesSettings):
            raise TypeError("bayes needs BayesSettings")
        return Bayes(problem, settings or BayesSettings())
    if name == "bayes-multi":
        from groundstation.planning.discovery.bayes.multi import BayesMulti

        if isinstance(settings, BayesSettings):
            settings = BayesMultiSettings(base=settings)
        if settings is not None and not isinstance(settings, BayesMultiSettings):
            raise TypeError("bayes-multi needs BayesMultiSettings (or BayesSettings)")
        return BayesMulti(problem, settings or BayesMultiSettings())
    raise ValueError(f"unknown algorithm {name!r}; choose one of {ALGORITHMS}")
