"""One option-checking helper (``railrec.options``) and one error style for every configuration
file: ``FILE: KEY: what is wrong (expected ...)``, one line, the file named first.

Each file kind railrec reads is given bad input here (real files on disk, real parsers): campaign
files, calibration files, known-loads files (``railrec calibrate``), station files, and the
recorder's trigger configuration (``--trigger KEY=VALUE``, no file: the key comes first).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from railrec.errors import ConfigError, RailrecError

CAL_HEAD = 'format = "railrec-wim-calibration"\nversion = 1\n'
REF = '[[reference]]\nfile = "r.mcap"\nleft_kN = [50]\nright_kN = [50]\n'


def _one_line(err: RailrecError, path: Path | None, pattern: str) -> None:
    text = str(err)
    assert "\n" not in text
    if path is not None:
        assert text.startswith(f"{path}: "), text
        text = text[len(f"{path}: "):]
    assert re.fullmatch(pattern, text), text


@pytest.mark.parametrize("body, pattern", [
    (CAL_HEAD + "bogus = 1\n", r"unknown key 'bogus' \(expected one of format, version, .*\)"),
    ('format = "other"\nversion = 1\n',
     r"format: 'other' is not valid \(expected one of railrec-wim-calibration\)"),
    ('format = "railrec-wim-calibration"\nversion = 2\n',
     r"version: 2 is not valid \(expected one of 1\)"),
    (CAL_HEAD + "track = 3\n", r"track: 3 is not a table \(expected a table\)"),
    (CAL_HEAD + "[track]\npad_kk = 1.0\n", r"track: unknown key 'pad_kk' \(expected one of .*pad_k.*\)"),
    (CAL_HEAD + "[track]\npad_k = true\n", r"track\.pad_k: True is not a number \(expected a number\)"),
    (CAL_HEAD + "[gain]\ns1 = 0\n", r"gain\.s1: 0 is out of range \(expected a number in \(0, inf\)\)"),
    (CAL_HEAD + 'station = 3\n', r"station: 3 is not valid \(expected a string\)"),
    ("format = \n", r"invalid TOML: .*"),
])
def test_calibration_file(tmp_path, body, pattern):
    from railrec.analyzers.wim_calibration import load_calibration

    f = tmp_path / "cal.toml"
    f.write_text(body)
    with pytest.raises(ConfigError) as info:
        load_calibration(f)
    _one_line(info.value, f, pattern)


def test_unreadable_files_name_the_file(tmp_path):
    from railrec.analyzers.wim_calibration import load_calibration, load_known
    from railrec.campaign import CampaignError, load_campaign

    for load, what, error in ((load_calibration, "calibration file", ConfigError),
                              (load_known, "known-loads file", ConfigError),
                              (load_campaign, "campaign file", CampaignError)):
        f = tmp_path / "missing.toml"
        with pytest.raises(error) as info:
            load(f)
        _one_line(info.value, f, rf"cannot read {what}: No such file or directory")


@pytest.mark.parametrize("body, pattern", [
    ("gains = true\n", r"missing required key 'reference'"),
    ("colour = 1\n" + REF, r"unknown key 'colour' \(expected one of reference, parameters, gains\)"),
    ("reference = 3\n", r"reference: 3 is not valid \(expected at least one \[\[reference\]\] table\)"),
    ("reference = [3]\n", r"reference #1: 3 is not a table \(expected a table\)"),
    ('[[reference]]\nleft_kN = [50]\nright_kN = [50]\n', r"reference #1: missing required key 'file'"),
    ('[[reference]]\nfile = ""\nleft_kN = [50]\nright_kN = [50]\n',
     r"reference #1: key 'file': '' is not valid \(expected a path\)"),
    ('[[reference]]\nfile = "r.mcap"\nleft_kN = [-5]\nright_kN = [50]\n',
     r"reference #1: key 'left_kN': \[-5\] is not valid \(expected a non-empty list of positive kN\)"),
    ('gains = "yes"\n' + REF, r"gains: 'yes' is not a boolean \(expected true or false\)"),
    ('parameters = "pad_k"\n' + REF,
     r"parameters: 'pad_k' is not valid \(expected a list of track parameter names\)"),
])
def test_known_loads_file(tmp_path, body, pattern):
    from railrec.analyzers.wim_calibration import load_known

    f = tmp_path / "known.toml"
    f.write_text(body)
    with pytest.raises(ConfigError) as info:
        load_known(f)
    _one_line(info.value, f, pattern)


@pytest.mark.parametrize("settings, pattern", [
    ({"nope": 1}, r"trigger: unknown key 'nope' \(expected one of .*window_s.*\)"),
    ({"window_s": -1.0}, r"trigger\.window_s: -1\.0 is out of range \(expected a number > 0\)"),
    ({"on_sigma": float("nan")}, r"trigger\.on_sigma: nan is not finite \(expected a finite number\)"),
    ({"pad_s": "x"}, r"trigger\.pad_s: 'x' is not a number \(expected a finite number\)"),
    ({"on_sigma": 4.0, "off_sigma": 5.0},
     r"trigger\.off_sigma: 5\.0 is above on_sigma=4\.0 \(expected off_sigma <= on_sigma\)"),
    ({"min_positions": 0}, r"trigger\.min_positions: 0 is out of range \(expected an integer >= 1\)"),
])
def test_trigger_configuration(settings, pattern):
    from railrec.stream.segmenter import SegmenterConfig

    with pytest.raises(ConfigError) as info:
        SegmenterConfig.from_mapping(settings)
    _one_line(info.value, None, pattern)


@pytest.mark.parametrize("body, pattern", [
    ('layouts = ["L1"]\ncolour = 1\n', r"unknown key 'colour' \(expected one of .*\)"),
    ('layouts = ["L1"]\nfs_hz = "fast"\n',
     r"campaign\.fs_hz: 'fast' is not a number \(expected a number\)"),
    ('layouts = ["L1"]\nvehicle = 3\n', r"campaign\.vehicle: 3 is not valid \(expected a string\)"),
    ('layouts = ["L1"]\n[recommendation]\nspeed_pct = true\n',
     r"recommendation\.speed_pct: True is not a number \(expected a finite number\)"),
])
def test_campaign_file(tmp_path, body, pattern):
    from railrec.campaign import CampaignError, load_campaign

    f = tmp_path / "c.toml"
    f.write_text(body)
    with pytest.raises(CampaignError) as info:
        load_campaign(f)
    _one_line(info.value, f, pattern)


def test_station_file(tmp_path):
    from railrec.errors import StationError
    from railrec.station import load_station

    f = tmp_path / "s.toml"
    f.write_text('name = "a"\ncolour = 1\n')
    with pytest.raises(StationError) as info:
        load_station(f)
    _one_line(info.value, f, r"unknown key 'colour' \(expected one of .*\)")


def test_the_cli_prints_the_one_line(tmp_path):
    """Real ``railrec`` runs: a bad campaign file and a bad known-loads file, exit 1, one line."""
    exe = Path(sys.executable).with_name("railrec")
    camp = tmp_path / "c.toml"
    camp.write_text('layouts = ["L1"]\n[recommendation]\nwim = 1\n')
    known = tmp_path / "known.toml"
    known.write_text('gains = "yes"\n' + REF)
    for args, path, what in (
            (["campaign", camp, "-o", tmp_path / "out"], camp, "recommendation: unknown key 'wim'"),
            (["calibrate", known, "-o", tmp_path / "cal.toml"], known,
             "gains: 'yes' is not a boolean (expected true or false)")):
        r = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True,
                           timeout=300)
        assert r.returncode != 0
        lines = [x for x in r.stderr.splitlines() if x.strip()]
        assert len(lines) == 1 and str(path) in lines[0] and what in lines[0], r.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "cal.toml").exists()
