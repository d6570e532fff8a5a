"""``groundstation keygen``: a fresh 32-byte key, 64 hex digits, mode 0600, readable by the
ground station's and the emulator's key readers; never overwrites without --force."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from groundstation.cli import main
from groundstation.commands.keygen import fingerprint
from groundstation.commands.run import read_key


def test_keygen_writes_a_usable_private_key(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    a, b = tmp_path / "a.key", tmp_path / "b.key"
    assert main(["keygen", "--out", str(a)]) == 0
    out = capsys.readouterr().out
    assert main(["keygen", "--out", str(b)]) == 0
    text = a.read_text()
    assert len(text.strip()) == 64 and text.endswith("\n")
    assert stat.S_IMODE(a.stat().st_mode) == 0o600
    key = read_key(str(a))
    assert len(key) == 32 and key != read_key(str(b))
    assert fingerprint(key) in out and key.hex() not in out
    # the emulator reads the same file
    from firmware_sim.cli import read_key as emu_read_key
    assert emu_read_key(str(a)) == key


def test_keygen_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = tmp_path / "a.key"
    assert main(["keygen", "--out", str(a)]) == 0
    before = a.read_text()
    assert main(["keygen", "--out", str(a)]) == 2
    assert "file exists" in capsys.readouterr().err
    assert a.read_text() == before
    assert main(["keygen", "--out", str(a), "--force"]) == 0
    assert a.read_text() != before
