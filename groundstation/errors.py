"""The ground station's errors: what the ``groundstation`` command reports in one line.

Every failure the user can cause or fix (a file, a field, a flag, the emulator) raises a
:class:`GroundStationError`; the CLI (:func:`groundstation.cli.main`) catches exactly these
(and the input errors of the packages below: ``calibration``, ``protocol``), prints
``groundstation COMMAND: error: MESSAGE`` and exits with :attr:`GroundStationError.exit_status`.
Anything else, a ``ValueError`` from a bug included, is not caught and ends in a traceback.

The input errors also derive from ``ValueError``, so code that validated with ``ValueError``
before keeps working; the CLI still tells them apart by class, never by ``ValueError``.
"""

from __future__ import annotations

__all__ = ["EmulatorError", "GroundStationError", "InputError", "UsageError"]


class GroundStationError(Exception):
    """Base of the errors the CLI reports in one line (``exit_status``)."""

    exit_status = 1


class InputError(GroundStationError, ValueError):
    """Bad user input: the message names the file and field, or the flag (exit status 2)."""

    exit_status = 2


class UsageError(InputError):
    """A bad command-line flag or flag value (exit status 2)."""


class EmulatorError(GroundStationError, RuntimeError):
    """The emulator (``firmware-sim``) failed to start or stopped answering (exit status 2:
    almost always its arguments or files)."""

    exit_status = 2
