"""The ground station: arena, Poisson, HJ planner, paths, source discovery, vision, control,
mission executive, MCAP logging and the ``groundstation`` CLI.

The numerical planners (``arena``, ``poisson``, ``hj``, ``paths``, ``discovery``) are pure
functions of arrays and settings; the mission executive composes them with I/O.
"""
