"""The README's Python section runs as written; ``railrec demo`` ends with a screen for newcomers."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys

import pytest

from tests.conftest import ROOT


def _python_section_blocks() -> tuple[list[str], str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Python\n", 1)[1].split("\n## ", 1)[0]
    bash = re.findall(r"```bash\n(.*?)```", section, re.S)
    py = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(bash) == 1 and len(py) == 1, "README ## Python: one bash and one python block"
    return [ln for ln in bash[0].splitlines() if ln.strip()], py[0]


def test_readme_python_snippet_runs_as_written(cli, tmp_path):
    commands, snippet = _python_section_blocks()
    for line in commands:
        argv = shlex.split(line)
        assert argv[0] == "railrec", line
        cli(*argv[1:], cwd=tmp_path, check=True)
    # every expression of the snippet runs in a fresh interpreter, in the user's directory
    r = subprocess.run([sys.executable, "-c", snippet], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "copy.mcap").is_file()


def _row(out: str, label: str) -> list[str]:
    line = next(ln for ln in out.splitlines() if ln.startswith(label))
    return re.findall(r"[+-]?\d+(?:\.\d+)?", line[len(label):])


def test_demo_ends_with_truth_beside_estimate(cli, tmp_path):
    out_dir = tmp_path / "demo"
    r = cli("demo", "-o", out_dir, timeout=900)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "❌" not in out and "✅" not in out and "validation campaigns" not in out
    head = next(ln for ln in out.splitlines() if "truth" in ln)
    assert head.split() == ["truth", "estimate", "error"]
    # every quantity a newcomer asks about, with truth, estimate and error
    for label in ("speed (FDA), m/s", "speed (TDA), m/s", "axles", "axle spacing, m",
                  "axle 1 wheel loads L / R, kN", "axle 4 wheel loads L / R, kN", "mass, t",
                  "CoG x, m", "CoG y, m"):
        assert any(ln.startswith(label) for ln in out.splitlines()), label
    true, est, err = map(float, _row(out, "speed (FDA), m/s"))
    assert err == pytest.approx(100 * (est / true - 1), abs=0.03)
    true, est, err = map(float, _row(out, "mass, t"))
    assert err == pytest.approx(100 * (est / true - 1), abs=0.03)
    true, est, err = map(float, _row(out, "CoG y, m"))
    assert err == pytest.approx(1e3 * (est - true), abs=1.0)
    # the files, and how to open the .rrd
    rrd, png = out_dir / "demo.rrd", out_dir / "demo.png"
    assert rrd.is_file() and png.is_file()
    assert f"rerun {rrd}" in out and str(png) in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000
    # one sentence on the validation, with the link
    assert out.count("docs/validation/README.md") == 1
    assert (ROOT / "docs" / "validation" / "README.md").is_file()
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.shape[0] >= 800 and img.shape[1] >= 1000
    assert img[..., :3].std() > 0.1  # not a blank page
