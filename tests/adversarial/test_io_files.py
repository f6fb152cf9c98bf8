"""Only regular files, and messages that say what is wrong (issue #18, files and input).

A FIFO, a symlink to /dev/zero, a directory, a symlink loop or a 0000-mode file named
``*.mcap`` (or given as CSV/station file) is a one-line error from every command, never a
hang or a traceback; a damaged footer is "corrupt", not "truncated"; a repair that saves
no channel writes nothing and exits non-zero; a full disk says so. Each test fails on the
main of 2026-12-17.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from railrec.errors import PassageFormatError
from railrec.mcapio import read_passage

from tests.adversarial._io_helpers import (can_drop_dac, make_passage, one_line_error,
                                           rewrite_metadata, run, run_without_dac)
from tests.conftest import railrec_exe

#: a command that hangs on a FIFO would hit this (a passage command takes ~5 s here)
HANG_S = 120


@pytest.fixture
def specials(tmp_path):
    """``fifo.mcap`` (a named pipe), ``zero.mcap`` (-> /dev/zero), ``dir.mcap``, ``loop.mcap``."""
    os.mkfifo(tmp_path / "fifo.mcap")
    (tmp_path / "zero.mcap").symlink_to("/dev/zero")
    (tmp_path / "dir.mcap").mkdir()
    (tmp_path / "loop.mcap").symlink_to(tmp_path / "loop.mcap")
    return tmp_path


EXPECT = {"fifo.mcap": "not a regular file: it is a FIFO",
          "zero.mcap": "not a regular file: it is a character device",
          "dir.mcap": "is a directory",
          "loop.mcap": "symlink loop"}


@pytest.mark.parametrize("name", sorted(EXPECT))
@pytest.mark.parametrize("command", ["info", "report", "analyze", "repair"])
def test_special_files_are_one_line_errors(specials, command, name):
    p = specials / name
    args = [command, p] + (["--with", "tda"] if command == "analyze" else [])
    try:
        res = run(*args, timeout=HANG_S)
    except subprocess.TimeoutExpired:  # main: info/analyze on a FIFO or /dev/zero hang
        pytest.fail(f"railrec {command} {name} hung")
    # `analyze DIR` analyzes the passages under DIR (issue #17): an empty one says so
    expect = "directory holds no passage files" if (command, name) == ("analyze", "dir.mcap") \
        else EXPECT[name]
    one_line_error(res, expect)
    assert "no such file" not in res.stderr  # main: repair said "no such file"
    assert sorted(q.name for q in specials.iterdir()) == sorted(EXPECT)  # nothing written


def test_batch_on_a_fifo_and_dev_zero(specials):
    for name in ("fifo.mcap", "zero.mcap"):
        res = run("batch", specials / name, "--with", "tda", "--no-progress", timeout=HANG_S)
        one_line_error(res, EXPECT[name])  # main: "no such archive directory"
    # the archive walk of a directory skips them (not regular files): nothing to do, no hang
    res = run("batch", specials, "--with", "tda", "--no-progress", timeout=HANG_S)
    assert "Traceback" not in res.stderr, res.stderr


@pytest.mark.parametrize("which", ["csv", "station"])
def test_import_from_a_fifo_or_dev_zero(tmp_path, samples, which):
    fifo = tmp_path / f"in.{which}"
    os.mkfifo(fifo)
    zero = tmp_path / f"zero.{which}"
    zero.symlink_to("/dev/zero")
    for bad, what in ((fifo, "FIFO"), (zero, "character device")):
        csv = bad if which == "csv" else samples / "site-a.csv"
        station = bad if which == "station" else samples / "site-a.toml"
        try:
            res = run("import", csv, "--station", station, "-o", tmp_path / "o.mcap",
                      timeout=HANG_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"railrec import hung on a {what} {which} file")
        one_line_error(res, str(bad), what)
    assert not (tmp_path / "o.mcap").exists()


@pytest.mark.skipif(not can_drop_dac(), reason="needs root and setpriv to drop the "
                    "capabilities that bypass file permissions")
def test_mode_0000_file_is_a_one_line_error(tmp_path, samples):
    """Run as root without CAP_DAC_OVERRIDE: the 0000 file is really unreadable."""
    arch = tmp_path / "arch"
    arch.mkdir()
    os.chmod(tmp_path, 0o755)
    p = make_passage(arch / "p.mcap")
    os.chmod(p, 0)
    res = run_without_dac(railrec_exe() + ["batch", arch, "--with", "tda", "--no-progress"])
    assert res.returncode == 1, res.stdout + res.stderr
    out = res.stdout + res.stderr
    assert f"failed {p}: permission denied" in out, out
    assert "[Errno 13]" not in out and "Traceback" not in out, out  # main: raw PermissionError
    # the library functions behind analyze/info/repair/import, in a process without the caps
    csv, station = tmp_path / "d.csv", tmp_path / "s.toml"
    csv.write_bytes((samples / "site-a.csv").read_bytes())
    station.write_bytes((samples / "site-a.toml").read_bytes())
    os.chmod(csv, 0)
    os.chmod(station, 0)
    code = f"""
import sys
from railrec.analysis import Pipeline
from railrec.errors import RailrecError
from railrec.report import info
from railrec.repair import repair
from railrec.csvimport import read_csv
from railrec.station import load_station, Station
print(Pipeline(["tda"]).process({str(p)!r}).error)
for f, a in ((info, ({str(p)!r},)), (repair, ({str(p)!r},)), (load_station, ({str(station)!r},))):
    try:
        f(*a)
    except RailrecError as e:
        print(e)
try:
    read_csv({str(csv)!r}, load_station({str(samples / "site-a.toml")!r}))
except RailrecError as e:
    print(e)
"""
    res = run_without_dac([sys.executable, "-c", code])
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert lines == [f"{p}: permission denied (cannot read the file)"] * 3 + [
        f"{station}: permission denied (cannot read the file)",
        f"{csv}: permission denied (cannot read the file)"], lines


@pytest.mark.parametrize("info_json", ["[]", "3", '"x"', "null"])
def test_info_record_that_is_not_an_object(tmp_path, info_json):
    src = make_passage(tmp_path / "src.mcap")
    bad = tmp_path / "bad.mcap"
    rewrite_metadata(src, bad, "railrec.passage", lambda d: d.update(info_json=info_json))
    with pytest.raises(PassageFormatError, match="info_json must be a JSON object"):
        read_passage(bad, signals=False)
    for command in ("info", "report"):
        one_line_error(run(command, bad), str(bad), "info_json must be a JSON object")


def test_damaged_footer_is_corrupt_not_truncated(tmp_path):
    data = make_passage(tmp_path / "p.mcap").read_bytes()
    footer = 1 + 8 + 8 + 8 + 4 + 8  # footer record + closing magic
    bad = tmp_path / "bad.mcap"
    for i in range(len(data) - footer, len(data)):
        for mask in (0x01, 0x80, 0xFF):
            b = bytearray(data)
            b[i] ^= mask
            bad.write_bytes(bytes(b))
            with pytest.raises(PassageFormatError) as err:
                read_passage(bad)
            msg = str(err.value)
            assert "corrupt" in msg and "truncated" not in msg, (i, mask, msg)
    # a real truncation is still called one
    bad.write_bytes(data[:-20])
    with pytest.raises(PassageFormatError, match="truncated"):
        read_passage(bad)


def test_repair_that_saves_no_channel_fails_and_writes_nothing(tmp_path):
    data = make_passage(tmp_path / "p.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:600])  # magic, header and part of the first record only
    res = run("repair", cut)
    one_line_error(res, "nothing to recover", "nothing written")  # main: exit 0, empty file
    assert sorted(q.name for q in tmp_path.iterdir()) == ["cut.mcap", "p.mcap"]
    res = run("repair", cut, "--in-place")
    assert res.returncode != 0
    assert cut.read_bytes() == data[:600]  # the damaged original is not replaced by nothing


@pytest.fixture
def full_disk(tmp_path):
    """A 2 MB tmpfs, filled up. Skips when mounting is not permitted."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs to simulate a full disk: {res.stderr.strip()}")
    try:
        with open(mnt / "filler", "wb") as f:
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_catalog_build_on_a_full_disk(tmp_path, full_disk):
    arch = tmp_path / "arch"
    arch.mkdir()
    make_passage(arch / "p.mcap")
    cat = full_disk / "catalog.db"
    res = run("catalog", "build", arch, "-o", cat)
    one_line_error(res, "disk is full")
    assert "not a railrec catalog" not in res.stderr  # main: "not a railrec catalog"
    assert sorted(q.name for q in full_disk.iterdir()) == ["filler"]  # main: an empty catalog


def test_writes_on_a_full_disk_say_so_and_leave_nothing(full_disk, samples):
    out = full_disk / "p.mcap"
    res = run("import", samples / "site-a.csv", "--station", samples / "site-a.toml", "-o", out)
    one_line_error(res, "disk is full")
    assert sorted(q.name for q in full_disk.iterdir()) == ["filler"]
