"""``railrec demo``: the main job on built-in defaults.

Simulate a Manchester-wagon passage (or, without the simulator, import the
sample CSV), analyze it with every installed analyzer, write the JSON report
and a rerun review file.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Callable

from railrec.errors import RailrecError


def _samples_dir() -> Path | None:
    here = Path(__file__).resolve().parent.parent / "samples"
    return here if here.is_dir() else None


def run_demo(out_dir: Path, *, spawn: bool = False, echo: Callable[[str], None] = print) -> dict:
    from railrec.analysis import Pipeline
    from railrec.mcapio import atomic_output, write_passage
    from railrec.report import report

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    passage_path = out_dir / "demo.mcap"
    sim = importlib.util.find_spec("railrec.simulate")
    passage = None
    if sim is not None:
        import railrec.simulate as rs

        if hasattr(rs, "simulate"):
            echo("simulating a Manchester wagon (30 t car body) at 20 m/s over layout L5, "
                 "1 kHz, SNR 20 dB ...")
            passage = rs.simulate(vehicle="manchester", carbody_mass_t=30, speed_mps=20.0,
                                  layout="L5", fs=1000.0, snr_db=20.0, seed=1)
    if passage is None:
        samples = _samples_dir()
        if samples is None:
            raise RailrecError("no simulator and no samples/ directory for the demo")
        from railrec.csvimport import read_csv
        from railrec.station import load_station

        echo(f"importing {samples / 'site-a.csv'} ...")
        passage = read_csv(samples / "site-a.csv", load_station(samples / "site-a.toml"))
    write_passage(passage, passage_path)
    echo(f"wrote {passage_path}")
    pipe = Pipeline()
    out = pipe.process(passage_path, force=True)
    if out.status == "failed":
        raise RailrecError(out.error or "analysis failed", passage_path)
    echo(f"analyzers: {', '.join(out.ran) or 'none installed'} ({out.seconds * 1e3:.0f} ms)")
    rep = report(passage_path)
    rep_path = out_dir / "demo-report.json"
    with atomic_output(rep_path) as f:
        f.write(json.dumps(rep, indent=2).encode())
    echo(f"wrote {rep_path}")
    from railrec.cli import _format_report

    echo(_format_report(rep))
    if importlib.util.find_spec("railrec.viewer") is not None:
        from railrec import read
        from railrec.viewer import export

        rrd = out_dir / "demo.rrd"
        export([read(passage_path)], rrd, names=[passage_path.stem])
        echo(f"wrote {rrd} (open with: rerun {rrd})")
    _print_validation_summary(echo)
    if spawn and importlib.util.find_spec("railrec.viewer") is not None:
        from railrec.viewer import spawn_viewer

        spawn_viewer(out_dir / "demo.rrd")  # 127.0.0.1 only, ends with railrec
    return rep


def _print_validation_summary(echo: Callable[[str], None]) -> None:
    """Point to the committed validation campaign reports and print their summary tables."""
    root = Path(__file__).resolve().parent.parent / "docs" / "validation"
    reports = sorted(root.glob("*/report.md"))
    if not reports:
        echo("no committed validation report found; run `railrec campaign quick -o results/`")
        return
    echo("")
    echo("validation campaigns (committed reports; rerun with `railrec campaign PRESET -o DIR`):")
    for rep in reports:
        lines = rep.read_text().splitlines()
        versions = next((ln.strip("| ").split("|")[-1].strip() for ln in lines
                         if ln.startswith("| analyzer versions |")), None)
        echo(f"  {rep}" + (f" ({versions})" if versions else ""))
        try:
            i = next(k for k, ln in enumerate(lines) if ln.startswith("## Summary"))
        except StopIteration:
            continue
        for ln in lines[i + 1:]:
            if ln.startswith("## "):
                break
            if ln.startswith("|") and not ln.startswith("|---"):
                echo("    " + ln)
