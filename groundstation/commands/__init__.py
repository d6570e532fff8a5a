"""One module per ``groundstation`` subcommand (see :mod:`groundstation.cli`)."""
