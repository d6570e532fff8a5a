"""MCAP logging of everything the ground station sees and does, in JSON that Foxglove opens.

Every channel has a JSON schema (``jsonschema`` encoding, ``json`` messages). The standard
channels (documented with their fields in ``docs/groundstation.md``):

=====================  ======================  ================================================
topic                  schema                  one message per
=====================  ======================  ================================================
``/pose``              ``foxglove.PoseInFrame`` accepted tracker pose (metres, quaternion)
``/tracker/pose``      ``groundstation.Pose``   accepted tracker pose (cm, rad, tracker details)
``/tracker/frame``     ``groundstation.TrackFrame`` every camera frame: tracker status, region
``/link/rx``           ``groundstation.Frame``  received frame: raw bytes (base64) and decoded
``/link/tx``           ``groundstation.Frame``  sent frame (commands, pings): raw and decoded
``/link/stats``        ``groundstation.LinkStats`` link statistics snapshot
``/estimator``         ``groundstation.EstimatorSummary`` estimator summary
``/log``               ``foxglove.Log``         text event (mission phases, warnings)
=====================  ======================  ================================================

Other modules add channels with :meth:`LogWriter.register` and :meth:`LogWriter.write`.

The package: :mod:`.schemas` (channel schemas and the JSON encoding of messages),
:mod:`.writer` (:class:`LogWriter`), :mod:`.reader` (:func:`read_log`, :func:`iter_log`,
:func:`repair_log`).
"""

from __future__ import annotations

from groundstation.io.log.reader import (
    LogContents,
    LogRecord,
    iter_log,
    read_log,
    read_metadata,
    repair_log,
)
from groundstation.io.log.schemas import (
    FLOOR_FRAME,
    FOXGLOVE_LOG_SCHEMA,
    LOG_LEVELS,
    POSE_IN_FRAME_SCHEMA,
    PoseLike,
    to_jsonable,
)
from groundstation.io.log.writer import CarLog, LogWriter

__all__ = [
    "FLOOR_FRAME",
    "FOXGLOVE_LOG_SCHEMA",
    "LOG_LEVELS",
    "POSE_IN_FRAME_SCHEMA",
    "CarLog",
    "LogContents",
    "LogRecord",
    "LogWriter",
    "PoseLike",
    "iter_log",
    "read_log",
    "read_metadata",
    "repair_log",
    "to_jsonable",
]
