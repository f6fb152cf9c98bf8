"""The analyzer framework: registry, plugins from entry points, provenance, up-to-date checks."""

import json
import os
import sys
import textwrap

import numpy as np
import pytest

import railrec
from railrec import mcapio
from railrec.analysis import (Analyzer, AnalyzerResult, ConfigError, Pipeline, get_analyzer_class,
                              make_config, parse_settings)
from railrec.errors import AnalyzerError

PLUGIN = '''
from dataclasses import dataclass
import numpy as np
from railrec.analysis import Analyzer, AnalyzerResult

@dataclass(frozen=True)
class Config:
    gain: float = 2.0
    def __post_init__(self):
        if self.gain <= 0:
            raise ValueError(f"gain={self.gain!r} must be > 0")

class Peak(Analyzer):
    """Peak value of every signal times a gain (a third-party test plugin)."""
    name = "peak"
    version = "0.3.1"
    Config = Config
    def run(self, passage, upstream):
        peaks = np.array([s.samples.max() for s in passage.signals]) * self.config.gain
        return AnalyzerResult({"peaks": peaks}, {"max_kN": float(peaks.max() / 1e3)})

class After(Analyzer):
    """Uses the estimates of 'peak'."""
    name = "after"
    version = "1.0"
    requires = ("peak",)
    def run(self, passage, upstream):
        return AnalyzerResult({"n": np.array([len(upstream["peak"]["peaks"])])},
                              {"n": int(len(upstream["peak"]["peaks"]))})
'''


@pytest.fixture
def plugin_path(tmp_path):
    """A third-party analyzer distribution 'installed' on a path (dist-info + entry points)."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "railrec_peak_plugin.py").write_text(PLUGIN)
    dist = site / "railrec_peak_plugin-0.3.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: railrec-peak-plugin\nVersion: 0.3.1\n")
    (dist / "entry_points.txt").write_text(
        "[railrec.analyzers]\npeak = railrec_peak_plugin:Peak\nafter = railrec_peak_plugin:After\n")
    return site


@pytest.fixture
def with_plugin(plugin_path, monkeypatch):
    monkeypatch.syspath_prepend(str(plugin_path))
    import importlib

    importlib.invalidate_caches()
    yield plugin_path
    sys.modules.pop("railrec_peak_plugin", None)


def test_unknown_analyzer_lists_installed():
    with pytest.raises(AnalyzerError, match=r"unknown analyzer 'nope'; installed: .*fda"):
        get_analyzer_class("nope")


def test_parse_settings():
    assert parse_settings(["fda.threshold_db=-24", "tda.x=a,b"]) == {
        "fda": {"threshold_db": "-24"}, "tda": {"x": "a,b"}}
    with pytest.raises(ConfigError):
        parse_settings(["fda=3"])


def test_set_value_that_is_a_literal_option_stays_text():
    import dataclasses
    from typing import Literal, Optional

    from railrec.analysis import Analyzer, make_config

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        mode: Literal["none", "auto", "true"] = "auto"
        maybe: Optional[Literal["none", "x"]] = None
        limit: Optional[float] = 1.0

    class A(Analyzer):
        name = "lit"
        Config = Cfg

    assert make_config(A, {"mode": "none"}).mode == "none"
    assert make_config(A, {"mode": "true"}).mode == "true"
    assert make_config(A, {"maybe": "none"}).maybe == "none"
    assert make_config(A, {"maybe": "null"}).maybe is None
    assert make_config(A, {"limit": "none"}).limit is None
    assert make_config(A, {"limit": "2.5"}).limit == 2.5
    with pytest.raises(ConfigError, match="lit.mode"):
        make_config(A, {"mode": "nope"})


def test_third_party_plugin_runs_and_replaces(with_plugin, synthetic, tmp_path):
    p = tmp_path / "p.mcap"
    railrec.write(synthetic(), p)
    before = mcapio.raw_message_bytes(p)
    pipe = Pipeline(["after"], {"peak": {"gain": "3"}})
    assert pipe.order == ["peak", "after"]
    out = pipe.process(p)
    assert out.status == "processed" and out.ran == ["peak", "after"], out
    q = railrec.read(p)
    np.testing.assert_allclose(q.estimates["peak"]["peaks"],
                               [3 * s.samples.astype(np.float32).max() for s in q.signals])
    assert q.provenance["peak"]["version"] == "0.3.1"
    assert q.provenance["peak"]["config"] == {"gain": 3.0}
    assert q.provenance["after"]["input_digest"]
    assert mcapio.raw_message_bytes(p) == before
    # unchanged -> skipped; changed parameter of 'peak' -> both re-run
    assert pipe.process(p).status == "skipped"
    out = Pipeline(["after"], {"peak": {"gain": "4"}}).process(p)
    assert out.ran == ["peak", "after"]
    out = Pipeline(["after"], {"peak": {"gain": "4"}}).process(p)
    assert out.status == "skipped"
    assert Pipeline(["after"], {"peak": {"gain": "4"}}).process(p, force=True).ran == ["peak", "after"]
    from railrec.report import report

    q = railrec.read(p)
    assert q.provenance["peak"]["config"] == {"gain": 4.0}
    assert report(p)["peak"] == {"max_kN": q.estimates["peak"]["summary"]["max_kN"],
                                 "quality": q.estimates["peak"]["summary"]["quality"]}
    assert report(p)["peak"]["quality"]["verdict"] == "ok"  # signal health (docs/health.md)


def test_plugin_config_validation(with_plugin):
    cls = get_analyzer_class("peak")
    with pytest.raises(ConfigError, match=r"peak.colour: unknown parameter"):
        make_config(cls, {"colour": 1})
    with pytest.raises(ConfigError, match=r"peak.gain: 'x' is not a number \(expected a number\)"):
        make_config(cls, {"gain": "x"})
    with pytest.raises(ConfigError, match=r"gain=-1.0 must be > 0"):
        make_config(cls, {"gain": -1})


def test_plugin_via_cli_subprocess(plugin_path, cli, synthetic, tmp_path):
    p = tmp_path / "p.mcap"
    railrec.write(synthetic(), p)
    env = {"PYTHONPATH": str(plugin_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = cli("analyzers", env=env, check=True)
    assert "peak 0.3.1" in r.stdout
    r = cli("analyze", p, "--with", "peak", "--set", "peak.gain=5", env=env, check=True)
    assert "peak" in r.stdout
    rep = json.loads(cli("report", p, "--json", env=env, check=True).stdout)
    assert "peak" in rep


class _Broken(Analyzer):
    name = "broken"
    version = "1"

    def run(self, passage, upstream):
        raise ZeroDivisionError("boom")


def test_failing_analyzer_leaves_file_untouched(synthetic, tmp_path, monkeypatch):
    import railrec.analysis as ra

    p = tmp_path / "p.mcap"
    railrec.write(synthetic(), p)
    original = p.read_bytes()
    monkeypatch.setattr(ra, "get_analyzer_class", lambda n: _Broken)
    monkeypatch.setattr(ra, "available", lambda: {"broken": None})
    out = Pipeline(["broken"]).process(p)
    assert out.status == "failed" and "boom" in out.error
    assert p.read_bytes() == original


class _Fine(Analyzer):
    name = "fine"
    version = "1"

    def run(self, passage, upstream):
        return AnalyzerResult({"n": np.array([len(passage.signals)])}, {"n": len(passage.signals)})


class _NeedsBroken(Analyzer):
    name = "needs"
    version = "1"
    requires = ("broken",)

    def run(self, passage, upstream):  # pragma: no cover - must never run
        raise AssertionError("ran although its input failed")


def test_partial_failure_keeps_successful_estimates(synthetic, tmp_path, monkeypatch):
    import railrec.analysis as ra

    classes = {"fine": _Fine, "broken": _Broken, "needs": _NeedsBroken}
    p = tmp_path / "p.mcap"
    railrec.write(synthetic(), p)
    monkeypatch.setattr(ra, "get_analyzer_class", lambda n: classes[n])
    monkeypatch.setattr(ra, "available", lambda: dict.fromkeys(classes))
    out = Pipeline(["fine", "broken", "needs"]).process(p)
    assert out.status == "failed" and out.ran == ["fine"]
    assert "broken: " in out.error and "boom" in out.error and "needs: skipped" in out.error
    q = railrec.read(p)
    assert set(q.estimates) == {"fine"} and q.estimates["fine"]["summary"]["n"] == 4
