"""The ground station, in layers (each imports only the ones below it; see
``docs/architecture.md``): ``cli`` and ``commands``; ``eval`` (scorecard, figures, report);
``mission`` (jobs, executive, drivers); ``sim``, ``io``, ``vision``, ``control``; ``planning``
(arena, Poisson, floor, HJ, paths, the HJ planner, discovery: pure functions of arrays and
settings); ``geometry``, ``clock``, ``errors``, ``resources``.
"""
