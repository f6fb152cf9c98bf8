"""The console script (railrec/commands/entry.py): an in-process `railrec analyze` ends with
`os._exit` after flushing its output and running the atexit handlers (no interpreter teardown:
~0.4 s CPU with numba loaded); its output, exit codes and files are complete."""

from __future__ import annotations

import os
import shutil
import subprocess

import railrec
from tests.startup_checks import assert_same_estimates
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


# ---- the analyze fast path (no typer parse: railrec.commands.entry.fast_analyze_args) ----

FAST_CASES = [
    ["p.mcap"],
    ["p.mcap", "q.mcap", "--with", "tda,fda", "--set", "fda.x=1", "--set", "wim.y=2"],
    ["--with=tda", "p.mcap", "--skip-up-to-date", "--force", "--calibration", "c.toml"],
    ["p.mcap", "--with", "a", "--with", "b", "--skip-up-to-date"],
    ["--set=fda.threshold_db=-24", "dir/", "--calibration=site.toml"],
]
#: command lines the fast path leaves to typer (help, usage errors, what it does not know)
TYPER_CASES = [[], ["--help"], ["-h", "p.mcap"], ["p.mcap", "--with"], ["--with", "--set", "p"],
               ["p.mcap", "--with="], ["p.mcap", "--force=1"], ["p.mcap", "--wit", "x"],
               ["--", "-p.mcap"], ["p.mcap", "-"], ["--with", "tda"], ["p.mcap", "-v"]]


def _typer_kwargs(args):
    """What typer's parser passes to railrec.cli.analyze_cmd for `railrec analyze ARGS`."""
    import functools

    from railrec import cli
    from railrec.log import logger

    cmd = next(c for c in cli.app.registered_commands if c.name == "analyze")
    orig, seen = cmd.callback, {}

    @functools.wraps(orig)
    def spy(**kw):
        seen.update(kw)

    cmd.callback = spy
    saved = logger.handlers[:], logger.level  # the root callback configures railrec's logger
    try:
        cli.app(["analyze", *args], standalone_mode=False)
    finally:
        cmd.callback = orig
        logger.handlers[:] = saved[0]
        logger.setLevel(saved[1])
    return seen


def test_fast_args_are_what_typer_passes():
    from railrec.commands.entry import fast_analyze_args

    for args in FAST_CASES:
        fast = fast_analyze_args(args)
        assert fast is not None, args
        assert fast == _typer_kwargs(args), args
    for args in TYPER_CASES:
        assert fast_analyze_args(args) is None, args


def test_fast_path_knows_every_analyze_option():
    """The fast path is used only while its names are exactly the command's parameters (a new
    option of `railrec analyze`: typer parses until entry.py knows it; this test says so)."""
    import inspect

    from railrec import cli
    from railrec.commands import entry

    params = set(inspect.signature(cli.analyze_cmd).parameters)
    assert params == {"passages", "force", *entry.VALUE_OPTIONS.values()}
    assert entry.fast_path_matches()


def _both(args, cwd, env):
    """`railrec analyze ARGS` through the console script (fast path) and through typer."""
    import sys

    full = {**os.environ, **env}
    fast = subprocess.run(railrec_exe() + ["analyze", *args], cwd=cwd, capture_output=True,
                          text=True, env=full, timeout=600)
    slow = subprocess.run([sys.executable, "-m", "railrec.cli", "analyze", *args], cwd=cwd,
                          capture_output=True, text=True, env=full, timeout=600)
    return fast, slow


def test_fast_path_output_codes_and_estimates_equal_typers(tmp_path):
    import re

    run_cli("simulate", "--speed", "20", "--layout", "L5", "--seed", "6", "-o",
            tmp_path / "a.mcap", check=True)
    shutil.copy(tmp_path / "a.mcap", tmp_path / "b.mcap")
    env = {"RAILREC_SERVE": "0"}
    run_cli("analyze", "a.mcap", cwd=tmp_path, env=env, check=True)  # warm (numba, bases)
    ms = re.compile(r"\(\d+ ms\)")
    for args in (["a.mcap", "--with", "tda,fda", "--set", "fda.threshold_db=-24"],
                 ["a.mcap", "--skip-up-to-date"], ["a.mcap", "missing.mcap"],
                 ["a.mcap", "--set", "nodot=1"], ["a.mcap", "--with", "nosuch"],
                 ["a.mcap", "--calibration", "none.toml"]):
        fast, slow = _both(args, tmp_path, env)
        assert fast.returncode == slow.returncode, (args, fast.stderr, slow.stderr)
        assert ms.sub("", fast.stdout) == ms.sub("", slow.stdout), args
        assert fast.stderr == slow.stderr, args
    # the same estimates from the same input: b.mcap through the fast path, a copy through typer
    shutil.copy(tmp_path / "b.mcap", tmp_path / "c.mcap")
    fast, _ = _both(["b.mcap"], tmp_path, env)
    _, slow = _both(["c.mcap"], tmp_path, env)
    assert fast.returncode == slow.returncode == 0, (fast.stderr, slow.stderr)
    assert_same_estimates(railrec.read(tmp_path / "b.mcap").estimates,
                          railrec.read(tmp_path / "c.mcap").estimates, {"tda", "fda", "wim"})


def test_warm_analyze_imports_no_parser_plotting_or_simulator_kernels(tmp_path):
    """The point of the fast path: typer's parser (pydantic adapters) is not loaded; and a warm
    analyze loads nothing it does not use (plotting, rerun, Dask, rich, scipy.linalg/signal,
    the simulator's numba kernels, numba's lowering library)."""
    import sys

    run_cli("simulate", "--speed", "20", "--layout", "L5", "--seed", "7", "-o",
            tmp_path / "p.mcap", check=True)
    code = ("import atexit, sys\n"
            "atexit.register(lambda: print('MODULES', *sorted(sys.modules), file=sys.stderr))\n"
            "from railrec.commands.entry import main\n"
            "sys.argv[1:] = sys.argv[2:]\n"
            "main()\n")
    for _ in range(2):  # the first run may compile / build the WIM bases; then warm
        r = subprocess.run([sys.executable, "-c", code, "-", "analyze", "p.mcap"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=600,
                           env={**os.environ, "RAILREC_SERVE": "0"})
        assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("p.mcap: fda, wim"), r.stdout
    mods = set(r.stderr.split("MODULES", 1)[1].split())
    assert {"railrec.cli", "typer", "numba", "railrec.analyzers.fda"} <= mods
    tops = {m.split(".")[0] for m in mods}
    assert not tops & {"pydantic", "pydantic_core", "matplotlib", "rerun", "dask", "distributed",
                       "rich"}, sorted(tops)
    assert not mods & {"scipy.linalg", "scipy.signal", "railrec.simulate._kernel",
                       "railrec.simulate.engine", "numba.np.linalg", "numba.np.arraymath"}
