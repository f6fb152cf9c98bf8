"""The plugin contract, finished (issue #16): the core names no analyzer, and a third-party
analyzer package shows up in every output (report, viewer, catalog) without a change to railrec.

Name-free rule: no module under ``railrec/`` contains an analyzer's name (``tda``, ``fda``,
``wim``, ``impact``) as a word of an identifier, a string (docstrings included) or a comment,
except the built-in plugin registration data in ``railrec/builtin.py``. Words are split at
non-letters and at camelCase humps (``ImportDataError`` is Import/Data/Error: no match;
``wim_flag_help``, ``FDA's``, ``"fda"`` match).
"""

from __future__ import annotations

import io
import json
import os
import re
import sqlite3
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("tda", "fda", "wim", "impact")
ALLOWED = {"railrec/builtin.py"}  # the built-in plugin registration data
# The campaign takes the thesis's analyzers from data (presets.toml, builtin.toml,
# campaign_reference/sources.json and analyzers.json): its prose, plot and table names are made
# from them. Nothing is excluded any more.
EXCLUDED: tuple[str, ...] = ()
_WORD = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|[0-9]+")


def _words(text: str) -> set[str]:
    return {w.lower() for w in _WORD.findall(text)}


def name_hits(source: str) -> list[tuple[int, str]]:
    """(line, token) of every identifier, string or comment that contains an analyzer's name."""
    hits = []
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type in (tokenize.NAME, tokenize.STRING, tokenize.COMMENT) or \
                tok.type == getattr(tokenize, "FSTRING_MIDDLE", -1):
            if _words(tok.string) & set(NAMES):
                hits.append((tok.start[0], tok.string[:80]))
    return hits


def test_name_check_finds_names_and_spares_other_words():
    assert name_hits("x = wim_flag_help('a')\n") and name_hits("y = 'fda'\n")
    assert name_hits("# FDA's kernel\nz = 1\n") and name_hits('"""Tda and Impact."""\n')
    assert name_hits("class WIMView: pass\n") and name_hits("a = f'{x} tda'\n")
    assert not name_hits("ImportDataError = 1\nupdate = 'outdated' # imported\n")


def test_no_core_module_names_an_analyzer():
    bad = []
    for path in sorted((ROOT / "railrec").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel in ALLOWED or any(rel == e or rel.startswith(e) for e in EXCLUDED):
            continue
        bad += [f"{rel}:{line}: {tok}" for line, tok in name_hits(path.read_text())]
    assert not bad, "analyzer names in the core:\n" + "\n".join(bad)



def test_assembled_report_schema_is_the_schema_before_the_split():
    """The core schema plus the built-in analyzers' fragments is the old schema file, key for
    key (so it validates exactly what it validated before)."""
    from railrec.report import report_schema

    before = json.loads((ROOT / "tests" / "data" / "report.schema.before-plugins.json").read_text())
    now = report_schema()
    # analyzers added since the split (the wheel-impact one) only add their own section
    added = set(now["properties"]) - set(before["properties"])
    assert added <= {"impact"}
    now = {**now, "properties": {k: v for k, v in now["properties"].items() if k not in added}}
    # the signal-health stage (issue #15) added the quality object to every analyzer section
    for k in ("quality", "quality_reason"):
        assert now["$defs"].pop(k)
    for name, sec in now["properties"].items():
        if name not in ("file", "duration_s", "sensors"):
            assert sec["properties"].pop("quality") == {"$ref": "#/$defs/quality"}
    assert now == before


def test_text_report_of_a_section_without_its_analyzer():
    from railrec.report import report_lines

    rep = {"file": "x.mcap", "duration_s": 1.0, "sensors": ["a"], "zzz": {"k": 1}}
    assert report_lines(rep) == ["x.mcap: 1.000 s, sensors a", '  zzz: {"k": 1}']


def test_importing_the_builtin_analyzers_does_not_import_rerun():
    code = ("import sys, railrec.analyzers.fda, railrec.analyzers.tda, railrec.analyzers.wim; "
            "from railrec.plugins import classes; c = classes(); "
            "print(sorted(c), any(m == 'rerun' or m.startswith('rerun.') for m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    names, rerun = r.stdout.split("]")
    assert "'fda'" in names and rerun.strip() == "False"


# ------------------------------------------------------------------ a third-party analyzer
PLUGIN = '''
"""A third-party analyzer: the peak of every signal (railrec knows nothing of it)."""
from typing import Any, Mapping

import numpy as np

from railrec.analysis import Analyzer, AnalyzerResult, CatalogColumn


class Gauge(Analyzer):
    """Peak absolute value of the signals (a third-party test plugin)."""

    name = "gauge"
    version = "0.1"
    report_schema = {"type": "object", "required": ["peak_abs", "n_signals"],
                     "properties": {"peak_abs": {"type": "number", "minimum": 0},
                                    "n_signals": {"type": "integer", "minimum": 1}}}
    catalog_columns = {"gauge_peak": CatalogColumn("REAL", 0, "gauge_source", "peak |x| (SI)")}

    def run(self, passage, upstream):
        peaks = np.array([float(np.max(np.abs(s.samples))) for s in passage.signals])
        return AnalyzerResult(estimates={"peaks": peaks},
                              summary={"peak_abs": float(peaks.max()),
                                       "n_signals": len(peaks)})

    @classmethod
    def report_lines(cls, section):
        return [f"gauge: peak {section['peak_abs']:.6g} over {section['n_signals']} signals"]

    @classmethod
    def catalog_values(cls, summary):
        return {"gauge_peak": summary.get("peak_abs")}

    @classmethod
    def viewer_panels(cls, panel, estimates):
        if not estimates:
            return []
        peaks = np.asarray(estimates["peaks"], float)
        panel.bars(f"{panel.root}/gauge/peaks", peaks, np.arange(1, len(peaks) + 1), 0.5,
                   panel.EST_COLOR)
        panel.log_line(f"gauge: {len(peaks)} peaks")
        return [panel.column(panel.rrb.BarChartView(origin=f"{panel.root}/gauge/peaks",
                                                    name="gauge peaks"), share=1.0)]

    @classmethod
    def campaign_metrics(cls, summary, estimates, truth):
        return {"gauge_peak_abs": summary["peak_abs"]}
'''


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory):
    """A package ``mypkg`` with its dist-info (entry point ``gauge`` of railrec.analyzers) on
    PYTHONPATH, and a passage file."""
    import railrec
    from tests.synthetic import synthetic_passage

    site = tmp_path_factory.mktemp("site")
    (site / "mypkg").mkdir()
    (site / "mypkg" / "__init__.py").write_text(PLUGIN)
    info = site / "mypkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mypkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[railrec.analyzers]\ngauge = mypkg:Gauge\n")
    data = tmp_path_factory.mktemp("archive")
    p = synthetic_passage(fs=1000.0, snr_db=20.0, seed=3)
    railrec.write(p, data / "p.mcap")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(ROOT)]),
               RERUN_ANALYTICS="0")
    env.update(XDG_CONFIG_HOME=str(site / "cfg"), XDG_DATA_HOME=str(site / "data"))
    peak = max(float(abs(s.samples).max()) for s in p.signals)
    return {"env": env, "site": site, "data": data, "file": data / "p.mcap", "peak": peak,
            "n": len(p.signals)}


def _railrec(env, *args, timeout=600):
    exe = Path(sys.executable).with_name("railrec")
    r = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, env=env,
                       timeout=timeout)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_third_party_analyzer_in_report(plugin_env):
    import jsonschema

    env, f = plugin_env["env"], plugin_env["file"]
    assert "gauge 0.1: Peak absolute value" in _railrec(env, "analyzers")
    _railrec(env, "analyze", f, "--with", "gauge")
    rep = json.loads(_railrec(env, "report", "--json", f))
    n = plugin_env["n"]
    quality = rep["gauge"].pop("quality")  # the core adds the verdict to every section
    assert quality["verdict"] == "ok" and set(quality["sensors"]) == set(rep["sensors"])
    assert rep["gauge"] == {"peak_abs": pytest.approx(plugin_env["peak"]), "n_signals": n}
    # the assembled schema (computed where the plugin is installed) holds its fragment
    code = "import json; from railrec.report import report_schema; print(json.dumps(report_schema()))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    schema = json.loads(r.stdout)
    assert schema["properties"]["gauge"]["required"] == ["peak_abs", "n_signals"]
    jsonschema.validate(rep, schema)
    with pytest.raises(jsonschema.ValidationError):  # the fragment is enforced, not decoration
        jsonschema.validate({**rep, "gauge": {"peak_abs": -1.0, "n_signals": n}}, schema)
    text = _railrec(env, "report", f)
    assert f"  gauge: peak {plugin_env['peak']:.6g} over {n} signals" in text.splitlines()


def test_third_party_analyzer_in_viewer(plugin_env, tmp_path):
    from rerun.chunk import RrdReader

    env, f = plugin_env["env"], plugin_env["file"]
    _railrec(env, "analyze", f, "--with", "gauge")
    out = tmp_path / "v.rrd"
    _railrec(env, "view", f, "-o", out, "--no-spectrogram")
    reader = RrdReader(out)
    ents = {c.entity_path: c.to_record_batch() for c in reader.stream().to_chunks()}
    peaks = [e for e in ents if e.endswith("/gauge/peaks")]
    assert len(peaks) == 1
    bars = ents[peaks[0]].column("BarChart:values").to_pylist()[-1]
    assert len(bars["buffer"] if isinstance(bars, dict) else bars[0]["buffer"]) == plugin_env["n"]
    logs = [b for e, b in ents.items() if e.endswith("/log")]
    assert any(f"gauge: {plugin_env['n']} peaks" in str(b.column("TextLog:text").to_pylist()) for b in logs)
    origins, names = [], []
    for b in reader.blueprints():
        for c in reader.stream(store=b).to_chunks():
            rb = c.to_record_batch()
            if "ViewBlueprint:space_origin" in rb.schema.names:
                origins += [str(v[0] if isinstance(v, list) else v)
                            for v in rb.column("ViewBlueprint:space_origin").to_pylist()]
                names += [str(v[0] if isinstance(v, list) else v)
                          for v in rb.column("ViewBlueprint:display_name").to_pylist()]
    assert any(o.endswith("/gauge/peaks") for o in origins) and any("gauge peaks" in n
                                                                     for n in names)


def test_third_party_analyzer_in_catalog(plugin_env, tmp_path):
    env, data = plugin_env["env"], plugin_env["data"]
    _railrec(env, "analyze", plugin_env["file"], "--with", "gauge")
    cat = tmp_path / "cat.sqlite"
    # a catalog written where the plugin is not installed: no gauge column
    plain = dict(env, PYTHONPATH=str(ROOT))
    _railrec(plain, "catalog", "build", data, "-o", cat)
    cols = [r[1] for r in sqlite3.connect(cat).execute("PRAGMA table_info(passages)")]
    assert "gauge_peak" not in cols and "indexed_ns" in cols
    # the same (old) file opened with the plugin installed: columns added, rows read again
    _railrec(env, "catalog", "build", data, "-o", cat)
    con = sqlite3.connect(cat)
    cols = [r[1] for r in con.execute("PRAGMA table_info(passages)")]
    assert cols[-2:] == ["gauge_peak", "gauge_source"]
    (peak, src, speed_src), = con.execute(
        "SELECT gauge_peak, gauge_source, speed_source FROM passages").fetchall()
    assert peak == pytest.approx(plugin_env["peak"]) and src == "gauge" and speed_src is None
    rows = json.loads(_railrec(env, "catalog", "query", cat,
                               "SELECT gauge_peak FROM passages", "--json"))
    assert rows == [{"gauge_peak": pytest.approx(plugin_env["peak"])}]


def test_third_party_analyzer_in_campaign(plugin_env, tmp_path):
    env = plugin_env["env"]
    (tmp_path / "c.toml").write_text('name = "g"\nlayouts = ["L1"]\nspeeds_mps = [20]\n'
                                     'snr_db = ["none"]\niterations = 1\nanalyzers = ["gauge"]\n')
    code = ("import sys, pyarrow.parquet as pq; from railrec.campaign import load_campaign, "
            "run_campaign; run_campaign(load_campaign(sys.argv[1]), sys.argv[2], progress=False, "
            "report=False); t = pq.read_table(sys.argv[2] + '/results.parquet'); "
            "print('gauge_peak_abs' in t.column_names)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "c.toml"),
                        str(tmp_path / "out")], capture_output=True, text=True, env=env,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "True"
