"""Wire protocol between the car and the ground station.

Sans-I/O: bytes in, messages out. The core (``messages``, ``codec``, ``signing``, ``link``,
``errors``) imports only the standard library, keeps no clock (time is passed in) and never
imports :mod:`protocol.transports`, the only place that does I/O. See ``docs/protocol.md``.
"""
