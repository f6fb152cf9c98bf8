"""Shared fixtures. Long benchmarks/campaigns are marked ``slow`` and run with --runslow."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "samples"


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False,
                     help="run tests marked slow (long benchmarks, campaigns)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session", autouse=True)
def _isolated_home(tmp_path_factory):
    """Keep rerun analytics, caches and config inside a temp dir for the whole session."""
    base = tmp_path_factory.mktemp("home")
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        os.environ[var] = str(base / var.lower())
    os.environ["RERUN_ANALYTICS"] = "0"
    os.environ.setdefault("NUMBA_CACHE_DIR", str(base / "numba"))
    os.environ["RAILREC_SERVE_DIR"] = str(base / "serve")  # never a user's `railrec serve`
    yield


def railrec_exe() -> list[str]:
    exe = shutil.which("railrec", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "railrec.cli"]


def run_cli(*args: str, cwd: Path | None = None, check: bool = False, timeout: float = 300,
            env: dict | None = None) -> subprocess.CompletedProcess:
    """Run the real `railrec` console script in a subprocess."""
    full_env = dict(os.environ)
    if env:
        full_env.update(env)
    res = subprocess.run(railrec_exe() + [str(a) for a in args], cwd=cwd, capture_output=True,
                         text=True, timeout=timeout, env=full_env)
    if check and res.returncode != 0:
        raise AssertionError(f"railrec {' '.join(map(str, args))} failed ({res.returncode}):\n"
                             f"{res.stdout}\n{res.stderr}")
    return res


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture
def samples() -> Path:
    return SAMPLES


def rerun_bin() -> str:
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe is None:
        pytest.fail("the rerun binary (rerun-sdk) is not installed")
    return exe


def mcap_check(path: Path) -> None:
    """`rerun mcap check FILE` must pass."""
    res = subprocess.run([rerun_bin(), "mcap", "check", str(path)], capture_output=True, text=True,
                         timeout=120, env=dict(os.environ))
    assert res.returncode == 0, f"rerun mcap check {path} failed:\n{res.stdout}\n{res.stderr}"
    assert "ok" in res.stdout


@pytest.fixture
def synthetic():
    from tests.synthetic import synthetic_passage

    return synthetic_passage
