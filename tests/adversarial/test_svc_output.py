"""Adversarial tests of text output: ids and names read from a passage file written by
another tool cannot drive the terminal (docs/security.md)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import railrec
from railrec.safety import printable
from tests.conftest import run_cli
from tests.synthetic import synthetic_passage

EVIL_ID = "s1\x1b[2J\x1b[31mred\rfake\nline\u202e"
EVIL_STATION = "\x1b]0;pwned\x07site\x9b"
RAW = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u202e]")  # anything but \t and \n


def _evil_passage(tmp_path: Path) -> Path:
    p = synthetic_passage(speed=20.0, sleepers=(64, 65))
    # a file written by another tool: the station file parser may reject such ids
    object.__setattr__(p.station, "name", EVIL_STATION)
    object.__setattr__(p.signals[0].sensor, "id", EVIL_ID)
    path = tmp_path / "evil.mcap"
    railrec.write(p, path)
    return path


@pytest.mark.parametrize("command", [["info"], ["report"], ["analyze", "--with", "tda"]])
def test_control_characters_never_reach_the_terminal(tmp_path: Path, command) -> None:
    path = _evil_passage(tmp_path)
    res = run_cli(command[0], path, *command[1:])
    out = res.stdout + res.stderr
    assert not RAW.search(out), repr(out[:400])
    if res.returncode == 0 and command[0] != "analyze":
        assert "\\x1b" in res.stdout  # shown escaped, not dropped
    else:
        assert len(res.stderr.strip().splitlines()) <= 1, res.stderr


def test_info_json_stays_exact(tmp_path: Path) -> None:
    """--json output is for programs: the ids stay exact (JSON escapes them)."""
    import json

    res = run_cli("info", _evil_passage(tmp_path), "--json")
    if res.returncode == 0:
        assert not RAW.search(res.stdout)
        d = json.loads(res.stdout)
        assert EVIL_ID in [s["id"] for s in d["sensors"]]


@pytest.mark.parametrize("text, shown", [
    ("plain id", "plain id"),
    ("a\x1b[31mb", "a\\x1b[31mb"),
    ("a\nb\rc", "a\\nb\\rc"),
    ("tab\tx", "tab\\tx"),
    ("rtl\u202eoverride", "rtl\\u202eoverride"),
    ("Zürich", "Zürich"),
])
def test_printable(text: str, shown: str) -> None:
    assert printable(text) == shown
