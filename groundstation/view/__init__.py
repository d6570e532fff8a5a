"""The live view: the mission in a browser while it runs, and on Foxglove.

The I/O layer beside the link, the camera and the log; the pure planners never import it. The
mission's only hook is one :class:`~groundstation.view.publisher.ViewPublisher`
(``publish(channel, message)``, non-blocking); :class:`LiveView` wires it to the view's
thread (:mod:`~groundstation.view.hub`) and its sinks: the page server
(:mod:`~groundstation.view.web`), the Foxglove WebSocket server
(:mod:`~groundstation.view.foxglove_ws`) and the MCAP log. ``groundstation replay LOG.mcap
--view`` serves a log in the same page (:mod:`~groundstation.view.replay`).

Importing this package is cheap (the servers are imported when a view starts).
"""

from __future__ import annotations

from groundstation.view.live import LiveView, ViewOptions
from groundstation.view.publisher import (
    MissionControls,
    MissionSnapshot,
    TeamSnapshot,
    ViewConfig,
    ViewPublisher,
)

__all__ = ["LiveView", "MissionControls", "MissionSnapshot", "TeamSnapshot", "ViewConfig",
           "ViewOptions", "ViewPublisher"]
