"""``groundstation keygen``: make a signing key for the radio link."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "keygen", help="make a 32-byte signing key for the radio link",
        description="Write a new random 32-byte HMAC-SHA256 signing key as 64 hex digits "
        "(file mode 0600). Give the same file to the ground station (--key) and provision "
        "it into the car (firmware-sim --key, or the C firmware's key; see docs/testbed.md). "
        "Prints the key's fingerprint (the first 8 bytes of its SHA-256), which "
        "`groundstation check` shows too.")
    p.add_argument("--out", required=True, metavar="FILE", help="key file to write")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    p.set_defaults(run=run)


def fingerprint(key: bytes) -> str:
    """The key's fingerprint: the first 8 bytes of its SHA-256, hex (never the key)."""
    import hashlib

    return hashlib.sha256(key).hexdigest()[:16]


def run(args: argparse.Namespace) -> int:
    import os
    import secrets

    from groundstation.errors import UsageError

    key = secrets.token_bytes(32)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if args.force else os.O_EXCL)
    try:
        fd = os.open(args.out, flags, 0o600)
    except FileExistsError:
        raise UsageError(f"--out {args.out}: file exists (use --force to replace it)") from None
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot write ({exc.strerror})") from None
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    os.chmod(args.out, 0o600)
    print(f"wrote {args.out}: key fingerprint {fingerprint(key)}")
    return 0
