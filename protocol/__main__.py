"""``python -m protocol``: examples, encode and decode of the wire format."""

from protocol.cli import main

raise SystemExit(main())
