"""Crash-safe rewrites keep the file's identity (issue #18, files and input).

Every rewrite goes through ``railrec.mcapio.atomic_output`` (or, for catalog exports, the
same ``railrec.files`` rules): mode, owner and group are kept; a read-only file is refused
with a one-line error and left untouched; a symlink is followed (the link stays, the target
gets the estimates); hard links are split (documented: the other name keeps the old
content); a file deleted while analyze/batch holds its lock stays deleted and is reported
as gone. Each test fails on the main of 2026-12-17.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

import railrec
from railrec.errors import RailrecError
from railrec.mcapio import read_passage, write_passage

from tests.adversarial._io_helpers import (NOBODY, delete_while_locked, is_root, make_passage,
                                           one_line_error, run)


def mode(p: Path) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_analyze_keeps_mode_0600(tmp_path):
    p = make_passage(tmp_path / "secret.mcap")
    os.chmod(p, 0o600)
    res = run("analyze", p, "--with", "tda")
    assert res.returncode == 0, res.stderr
    assert "tda" in read_passage(p, signals=False).estimates
    assert mode(p) == 0o600  # main: 0644 (umask default), readable by everyone


def test_batch_keeps_mode_and_repair_in_place_keeps_mode(tmp_path):
    arch = tmp_path / "arch"
    arch.mkdir()
    a, b = make_passage(arch / "a.mcap"), make_passage(arch / "b.mcap")
    os.chmod(a, 0o640)
    os.chmod(b, 0o604)
    res = run("batch", arch, "--with", "tda", "--no-progress")
    assert res.returncode == 0, res.stdout + res.stderr
    assert (mode(a), mode(b)) == (0o640, 0o604)
    assert all("tda" in read_passage(x, signals=False).estimates for x in (a, b))
    c = make_passage(tmp_path / "c.mcap")
    os.chmod(c, 0o620)
    res = run("repair", c, "--in-place")
    assert res.returncode == 0, res.stderr
    assert mode(c) == 0o620


@pytest.mark.skipif(not is_root(), reason="setting another owner needs root")
def test_rewrite_keeps_owner_and_group(tmp_path):
    p = make_passage(tmp_path / "theirs.mcap")
    os.chown(p, NOBODY, NOBODY)
    os.chmod(p, 0o660)
    res = run("analyze", p, "--with", "tda")
    assert res.returncode == 0, res.stderr
    st = os.stat(p)
    assert (st.st_uid, st.st_gid, mode(p)) == (NOBODY, NOBODY, 0o660)  # main: root:root 0644


@pytest.mark.parametrize("command", ["analyze", "batch", "repair", "import", "export"])
def test_read_only_file_is_refused_and_untouched(tmp_path, command, samples):
    """Decision: a read-only (0444) file is refused, never silently replaced."""
    p = make_passage(tmp_path / "ro.mcap")
    if command == "analyze":
        args = ["analyze", p, "--with", "tda"]
    elif command == "batch":
        args = ["batch", p, "--with", "tda", "--no-progress"]
    elif command == "repair":
        args = ["repair", p, "--in-place"]
    elif command == "import":
        args = ["import", samples / "site-a.csv", "--station", samples / "site-a.toml", "-o", p,
                "--force"]  # without --force an existing output is refused before this check
    else:
        cat = tmp_path / "c.db"
        assert run("catalog", "build", p, "-o", cat).returncode == 0
        p = tmp_path / "ro.csv"
        p.write_text("old\n")
        args = ["catalog", "export", cat, "-o", p]
    os.chmod(p, 0o444)
    before = p.read_bytes()
    ino = os.stat(p).st_ino
    res = run(*args)
    out = res.stdout + res.stderr
    assert res.returncode != 0, out
    assert "read-only file (mode 0444" in out, out
    assert "Traceback" not in out
    assert p.read_bytes() == before and os.stat(p).st_ino == ino and mode(p) == 0o444
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".railrec-tmp-")]


def test_read_only_output_refused_by_library(tmp_path):
    p = make_passage(tmp_path / "ro.mcap")
    os.chmod(p, 0o400)
    with pytest.raises(RailrecError, match="read-only file"):
        write_passage(read_passage(p), p)
    with pytest.raises(RailrecError, match="read-only file"):
        railrec.mcapio.append_estimates(p, "x", {"v": 1.0}, {"version": "1"})


def test_symlinked_passage_rewrites_the_target(tmp_path):
    """Decision: follow the link; the target gets the estimates, the link stays a link."""
    real_dir = tmp_path / "store"
    real_dir.mkdir()
    target = make_passage(real_dir / "real.mcap")
    os.chmod(target, 0o640)
    link = tmp_path / "link.mcap"
    link.symlink_to(target)
    res = run("analyze", link, "--with", "tda")
    assert res.returncode == 0, res.stderr
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert "tda" in read_passage(target, signals=False).estimates  # main: only the copy had them
    assert mode(target) == 0o640
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".railrec-tmp-")]
    assert not [q for q in real_dir.iterdir() if q.name.startswith(".railrec-tmp-")]


def test_symlink_to_device_or_loop_is_refused_as_output(tmp_path):
    z = tmp_path / "z.mcap"
    z.symlink_to("/dev/null")
    with pytest.raises(RailrecError, match="not a regular file"):
        write_passage(read_passage(make_passage(tmp_path / "p.mcap")), z)
    loop = tmp_path / "loop.mcap"
    loop.symlink_to(loop)
    with pytest.raises(RailrecError, match="symlink loop"):
        write_passage(read_passage(tmp_path / "p.mcap"), loop)


def test_hard_links_are_split_and_the_other_name_keeps_the_old_content(tmp_path):
    """Decision (documented in railrec/files.py): a rewrite replaces this name only."""
    p = make_passage(tmp_path / "p.mcap")
    snap = tmp_path / "snapshot.mcap"
    os.link(p, snap)
    before = snap.read_bytes()
    res = run("analyze", p, "--with", "tda")
    assert res.returncode == 0, res.stderr
    assert "tda" in read_passage(p, signals=False).estimates
    assert snap.read_bytes() == before  # the snapshot stays a snapshot
    assert "tda" not in read_passage(snap, signals=False).estimates
    assert os.stat(p).st_nlink == 1 and os.stat(snap).st_nlink == 1


def test_analyze_does_not_bring_back_a_file_deleted_while_locked(tmp_path):
    p = make_passage(tmp_path / "doomed.mcap", long=True)
    res = delete_while_locked(["analyze", p, "--with", "tda"], p, [p])
    assert res is not None, "never caught analyze while it held the lock"
    assert not p.exists()  # main: the rename brings it back
    one_line_error(res, "gone")
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".railrec-tmp-")]


def test_batch_does_not_bring_back_files_deleted_while_locked(tmp_path):
    arch = tmp_path / "arch"
    arch.mkdir()
    files = [make_passage(arch / f"p{i}.mcap", long=True) for i in range(3)]
    res = delete_while_locked(["batch", arch, "--with", "tda", "--no-progress", "--json"],
                              files[0], files)
    assert res is not None, "never caught batch while it held a lock"
    assert not any(f.exists() for f in files)  # main: 3/3 come back, "processed", exit 0
    assert res.returncode != 0
    import json

    summary = json.loads(res.stdout)
    assert summary["processed"] == 0, summary
    assert summary["failed"] == 3, summary
    assert not [q for q in arch.iterdir() if q.name.startswith(".railrec-tmp-")]


def test_deleted_while_locked_in_process(tmp_path):
    """The library check itself: ``expect`` from the lock, compared before the rename."""
    from railrec.files import FileGoneError
    from railrec.mcapio import file_lock, read_file, replace_many, scan_mcap

    p = make_passage(tmp_path / "p.mcap")
    with file_lock(p) as held:
        scan = scan_mcap(p, read_file(p))
        p.unlink()
        with pytest.raises(FileGoneError, match="gone"):
            replace_many(p, {"x": ({"v": 1.0}, {"version": "1"})}, lock=False, scan=scan,
                         expect=held)
    assert not p.exists()
    q = make_passage(tmp_path / "q.mcap")
    with file_lock(q) as held:
        scan = scan_mcap(q, read_file(q))
        os.replace(make_passage(tmp_path / "other.mcap"), q)  # replaced by another file
        with pytest.raises(FileGoneError):
            replace_many(q, {"x": ({"v": 1.0}, {"version": "1"})}, lock=False, scan=scan,
                         expect=held)
    assert "x" not in read_passage(q, signals=False).estimates
