"""`railrec serve` (issue #17): `railrec analyze` through a resident, warmed worker gives the
output, files and exit codes of an in-process run; the server is used only when safe.

Real subprocesses of the console script, a real unix socket in a private temp directory.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import railrec
from tests.conftest import railrec_exe, run_cli


def _same_estimates(a: Path, b: Path) -> list[str]:
    pa, pb = railrec.read(a), railrec.read(b)
    if pa.estimates.keys() != pb.estimates.keys():
        return [f"analyzers {sorted(pa.estimates)} != {sorted(pb.estimates)}"]
    diffs = []
    for name in pa.estimates:
        ea, eb = pa.estimates[name], pb.estimates[name]
        if ea.keys() != eb.keys():
            diffs.append(f"{name}: keys differ")
            continue
        for k in ea:
            x, y = ea[k], eb[k]
            same = (np.array_equal(x, y, equal_nan=True) if isinstance(x, np.ndarray)
                    else json.dumps(x, sort_keys=True) == json.dumps(y, sort_keys=True))
            if not same:
                diffs.append(f"{name}/{k}")
    return diffs


class Server:
    def __init__(self, sdir: Path, cwd: Path):
        self.dir, self.lines = sdir, []
        env = dict(os.environ, RAILREC_SERVE_DIR=str(sdir))
        env.pop("RAILREC_SERVE", None)
        self.proc = subprocess.Popen(railrec_exe() + ["serve"], cwd=cwd, env=env, text=True,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout: float = 600) -> str:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            for line in self.lines:
                if re.search(pattern, line):
                    return line
            if self.proc.poll() is not None and not any(re.search(pattern, x) for x in self.lines):
                raise AssertionError(f"server ended ({self.proc.returncode}): {self.lines}")
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} from the server in {timeout} s: {self.lines}")

    def env(self, **more) -> dict:
        return {"RAILREC_SERVE_DIR": str(self.dir), **more}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    base = tmp_path_factory.mktemp("serve")
    sdir = base / "rt"
    sdir.mkdir(mode=0o700)
    srv = Server(sdir, base)
    srv.wait_for(r"ready on ")  # first run in a session: numba compiles FDA's kernel
    yield srv
    res = run_cli("serve", "--stop", env=srv.env())
    assert res.returncode == 0, res.stderr
    assert srv.proc.wait(timeout=60) == 0
    assert not (sdir / "analyze.sock").exists()


@pytest.fixture(scope="module")
def passage(tmp_path_factory):
    d = tmp_path_factory.mktemp("serve-passage")
    run_cli("simulate", "--speed", "20", "--layout", "L5", "--snr", "20", "--seed", "3",
            "-o", d / "p.mcap", check=True)
    return d / "p.mcap"


def _ms(text: str) -> str:
    return re.sub(r"\(\d+ ms\)", "(N ms)", text)


@pytest.mark.parametrize("args", [[], ["--with", "tda,fda", "--set", "fda.threshold_db=-22"]])
def test_analyze_through_the_server_equals_in_process(server, passage, tmp_path, args):
    for name in ("served.mcap", "local.mcap"):
        shutil.copy(passage, tmp_path / name)
    n0 = len(server.lines)
    served = run_cli("analyze", "served.mcap", *args, cwd=tmp_path, env=server.env())
    line = server.wait_for(r"analyze served\.mcap.* in " + re.escape(str(tmp_path)))
    assert server.lines.index(line) >= n0
    local = run_cli("analyze", "local.mcap", *args, cwd=tmp_path,
                    env=server.env(RAILREC_SERVE="0"))
    assert served.returncode == local.returncode == 0, (served.stderr, local.stderr)
    assert _ms(served.stdout).replace("served", "X") == _ms(local.stdout).replace("local", "X")
    assert served.stderr == local.stderr == ""
    assert _same_estimates(tmp_path / "served.mcap", tmp_path / "local.mcap") == []
    assert not any("local.mcap" in x for x in server.lines)  # RAILREC_SERVE=0: in-process


@pytest.mark.parametrize("args", [["missing.mcap"], ["p.mcap", "--set", "fda.nope=1"],
                                  ["p.mcap", "--with", "nosuch"]])
def test_errors_through_the_server_equal_in_process(server, passage, tmp_path, args):
    shutil.copy(passage, tmp_path / "p.mcap")
    served = run_cli("analyze", *args, cwd=tmp_path, env=server.env())
    local = run_cli("analyze", *args, cwd=tmp_path, env=server.env(RAILREC_SERVE="0"))
    assert served.returncode == local.returncode != 0
    assert served.stderr == local.stderr
    assert served.stderr.startswith("railrec: error: ") and served.stderr.count("\n") == 1
    assert served.stdout == local.stdout


def test_another_environment_runs_in_process(server, passage, tmp_path):
    shutil.copy(passage, tmp_path / "env.mcap")
    n0 = len(server.lines)
    res = run_cli("analyze", "env.mcap", cwd=tmp_path,
                  env=server.env(RAILREC_TEST_SERVE_FINGERPRINT="other"))
    assert res.returncode == 0, res.stderr
    assert "env.mcap: fda, wim" in res.stdout
    server.wait_for("another installation/environment")
    assert not any("env.mcap" in x for x in server.lines[n0:])


def test_an_edited_source_file_is_another_installation(server):
    """The fingerprint covers railrec's files (not only the environment)."""
    from railrec.commands import serve as S

    before = S.fingerprint()
    src = Path(S.__file__)
    st = src.stat()
    try:
        os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
        assert S.fingerprint() != before
    finally:
        os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert S.fingerprint() == before


def test_no_server_in_a_directory_of_others(tmp_path):
    d = tmp_path / "open"
    d.mkdir(mode=0o755)
    os.chmod(d, 0o755)
    res = run_cli("serve", env={"RAILREC_SERVE_DIR": str(d)}, timeout=120)
    assert res.returncode == 1
    assert res.stderr == f"railrec: error: {d}: runtime directory has mode 0755 (expected 0700); " \
                         "not serving\n"
    assert not (d / "analyze.sock").exists()


def test_stop_without_a_server(tmp_path):
    d = tmp_path / "rt"
    d.mkdir(mode=0o700)
    res = run_cli("serve", "--stop", env={"RAILREC_SERVE_DIR": str(d)})
    assert res.returncode == 1
    assert res.stderr == f"railrec: error: {d / 'analyze.sock'}: no analyze server is running\n"


def test_a_second_server_is_refused(server):
    res = run_cli("serve", env=server.env(), timeout=120)
    assert res.returncode == 1
    assert "an analyze server is already running" in res.stderr
    assert (server.dir / "analyze.sock").exists()


def test_the_served_client_does_not_load_the_cli(server, passage, tmp_path):
    """The console script offers `railrec analyze` to the server before it imports typer
    (pydantic adapters on every call); the import-time profile shows the client's imports."""
    shutil.copy(passage, tmp_path / "light.mcap")
    res = run_cli("analyze", "light.mcap", cwd=tmp_path,
                  env=server.env(PYTHONPROFILEIMPORTTIME="1"))
    assert res.returncode == 0, res.stderr
    server.wait_for(r"analyze light\.mcap in ")
    imported = {line.split("|")[-1].strip() for line in res.stderr.splitlines()
                if line.startswith("import time:")}
    assert "railrec.commands.serve_client" in imported
    assert not {"typer", "railrec.cli", "numpy", "pydantic"} & imported
