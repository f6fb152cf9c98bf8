"""Adversarial tests of ``railrec view``: the spawned viewer's network exposure and lifetime,
a full disk (docs/security.md)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

import railrec
from tests.conftest import railrec_exe, run_cli
from tests.synthetic import synthetic_passage


def _passage(tmp_path: Path) -> Path:
    p = tmp_path / "p.mcap"
    railrec.write(synthetic_passage(speed=20.0, sleepers=(64, 65)), p)
    return p


def _listeners(pid: int) -> list[str]:
    res = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True)
    return [ln.split()[3] for ln in res.stdout.splitlines() if f"pid={pid}," in ln]


def _pids_with(needle: str) -> list[int]:
    """Processes whose command line holds ``needle`` (our unique temp path)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    if needle.encode() in f.read():
                        out.append(int(d))
            except OSError:
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture
def display():
    """A private X server (Xvfb) for the viewer; stopped afterwards."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed")
    r, w = os.pipe()
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1024x768x24",
                             "-nolisten", "tcp"], pass_fds=(w,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    os.close(w)
    with os.fdopen(r) as f:
        num = f.readline().strip()
    if not num:
        xvfb.kill()
        pytest.skip("Xvfb did not start")
    yield f":{num}"
    xvfb.terminate()
    xvfb.wait(10)


def test_viewer_command_binds_loopback() -> None:
    from railrec.viewer import viewer_command

    cmd = viewer_command("rerun", Path("x.rrd"))
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert cmd[cmd.index("--port") + 1] == "auto"


def test_spawned_viewer_is_loopback_only_and_ends_with_railrec(tmp_path: Path, display) -> None:
    mcap = _passage(tmp_path)
    rrd = tmp_path / "review.rrd"
    env = dict(os.environ, DISPLAY=display)
    proc = subprocess.Popen(railrec_exe() + ["view", str(mcap), "-o", str(rrd), "--spawn",
                                             "--no-spectrogram"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        viewer, ports = None, []
        deadline = time.monotonic() + 400  # export + viewer start on a loaded machine
        while time.monotonic() < deadline and not ports:
            for pid in _pids_with(str(rrd)):
                if pid != proc.pid and _listeners(pid):
                    viewer, ports = pid, _listeners(pid)
            if proc.poll() is not None and not _pids_with(str(rrd)):
                break
            time.sleep(0.5)
        assert ports, f"no viewer server seen; railrec: {proc.poll()} {proc.stderr.read()[-500:]}"
        assert all(p.startswith("127.0.0.1:") for p in ports), ports  # not 0.0.0.0 / [::]
        assert proc.poll() is None, "railrec returned while its viewer still runs"
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        deadline = time.monotonic() + 20
        while _alive(viewer) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(viewer), "the viewer outlived railrec"
        assert not _listeners(viewer)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for pid in _pids_with(str(rrd)):  # a viewer left behind (today's main): ours to end
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_spawn_without_display_is_a_one_line_error(tmp_path: Path) -> None:
    mcap = _passage(tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY",
                                                             "WAYLAND_SOCKET")}
    res = subprocess.run(railrec_exe() + ["view", str(mcap), "-o", str(tmp_path / "r.rrd"),
                                          "--spawn", "--no-spectrogram"],
                         env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "rerun viewer" in lines[0] and "DISPLAY" in lines[0], res.stderr
    assert (tmp_path / "r.rrd").is_file()  # the recording itself was written


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A 2 MB tmpfs, nearly full (needs root)."""
    d = tmp_path / "full"
    d.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(d)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {res.stderr.strip() or res.returncode}")
    try:
        (d / "filler").write_bytes(b"\0" * (1900 * 1024))
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


def test_view_on_a_full_disk_is_a_one_line_error(tmp_path: Path, tiny_disk: Path) -> None:
    mcap = _passage(tmp_path)
    out = tiny_disk / "review.rrd"
    res = run_cli("view", mcap, "-o", out)
    assert res.returncode != 0
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert str(out) in lines[0] and "cannot write recording" in lines[0], lines[0]
    assert "Traceback" not in res.stderr and "RuntimeError" not in res.stderr
    assert sorted(os.listdir(tiny_disk)) == ["filler"]  # nothing half-written
