"""The console script (railrec/commands/entry.py): an in-process `railrec analyze` ends with
`os._exit` after flushing its output and running the atexit handlers (no interpreter teardown:
~0.4 s CPU with numba loaded); its output, exit codes and files are complete."""

from __future__ import annotations

import os
import shutil
import subprocess

import railrec
from tests.conftest import railrec_exe, run_cli


def test_quick_exit_keeps_output_codes_and_files(tmp_path):
    run_cli("simulate", "--speed", "20", "--layout", "L5", "--seed", "4", "-o",
            tmp_path / "a.mcap", check=True)
    shutil.copy(tmp_path / "a.mcap", tmp_path / "b.mcap")
    env = {"RAILREC_SERVE": "0"}
    res = run_cli("analyze", "a.mcap", "b.mcap", cwd=tmp_path, env=env)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert [x.split(":")[0] for x in lines] == ["a.mcap", "b.mcap"]
    for name in ("a.mcap", "b.mcap"):
        assert {"fda", "tda", "wim"} <= set(railrec.read(tmp_path / name).estimates)
    bad = run_cli("analyze", "a.mcap", "missing.mcap", cwd=tmp_path, env=env)
    assert bad.returncode == 1
    assert bad.stderr == "railrec: error: missing.mcap: passage file not found\n"
    usage = run_cli("analyze", "--nope", cwd=tmp_path, env=env)
    assert usage.returncode == 2 and "No such option: --nope" in usage.stderr


def test_quick_exit_flushes_a_pipe(tmp_path):
    run_cli("simulate", "--speed", "15", "--layout", "L5", "--seed", "5", "-o",
            tmp_path / "p.mcap", check=True)
    # stdout is a pipe read after the process ended: block-buffered, flushed before _exit
    proc = subprocess.Popen(railrec_exe() + ["analyze", "p.mcap", "--with", "tda"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "RAILREC_SERVE": "0"})
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert out.decode().startswith("p.mcap: tda (") and out.decode().endswith(" ms)\n")
