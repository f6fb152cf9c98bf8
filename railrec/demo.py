"""``railrec demo``: the main job on built-in defaults, ending with one screen a newcomer reads.

Simulate a Manchester-wagon passage (or, without the simulator, import the sample CSV),
analyze it with every installed analyzer, write the JSON report, a rerun review file
(``demo.rrd``) and a PNG overview (``demo.png``: signals, detected axles, wheel loads), then
print truth beside estimate for speed, axles, spacing, wheel loads, mass and CoG with the
error of each.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any, Callable

from railrec.errors import RailrecError

from railrec.builtin import VALIDATION_DOC, VALIDATION_SENTENCE  # noqa: F401 - re-exported


def _samples_dir() -> Path | None:
    here = Path(__file__).resolve().parent.parent / "samples"
    return here if here.is_dir() else None


def run_demo(out_dir: Path, *, spawn: bool = False, echo: Callable[[str], None] = print,
             png: bool = True) -> dict:
    """Simulate, analyze, write report/.rrd/.png into ``out_dir``; returns the report dict."""
    # lazy: start-up (railrec.analysis, railrec.mcapio, railrec.report and 26 more)
    from railrec.analysis import Pipeline
    from railrec.mcapio import atomic_output, read_passage, write_passage
    from railrec.report import build_report

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    passage_path = out_dir / "demo.mcap"
    sim = importlib.util.find_spec("railrec.simulate")
    passage = None
    if sim is not None:
        # lazy: start-up (railrec.simulate)
        import railrec.simulate as rs

        if hasattr(rs, "simulate"):
            echo("simulating a Manchester wagon (30 t car body, CoG 1 m forward and 0.1 m left) "
                 "at 20 m/s over layout L5, 1 kHz, SNR 20 dB ...")
            passage = rs.simulate(vehicle="manchester", carbody_mass_t=30, speed_mps=20.0,
                                  layout="L5", fs=1000.0, snr_db=20.0, seed=1, xb=1.0, yb=0.1)
    if passage is None:
        samples = _samples_dir()
        if samples is None:
            raise RailrecError("no simulator and no samples/ directory for the demo")
        # lazy: start-up (numpy)
        from railrec.csvimport import read_csv
        from railrec.station import load_station

        echo(f"importing {samples / 'site-a.csv'} ...")
        passage = read_csv(samples / "site-a.csv", load_station(samples / "site-a.toml"))
    write_passage(passage, passage_path)
    pipe = Pipeline()
    # lazy: start-up (railrec.plugins, railrec.analysis, railrec.digest and 2 more)
    from railrec.plugins import compile_pending

    todo = compile_pending(list(pipe.order))
    if todo:
        echo(f"first run: numba is compiling {' and '.join(todo)} (once; cached for later "
             f"runs; 10-30 s) ...")
    out = pipe.process(passage_path, force=True)
    if out.status == "failed":
        raise RailrecError(out.error or "analysis failed", passage_path)
    echo(f"analyzed with {', '.join(out.ran) or 'no analyzer'} ({out.seconds * 1e3:.0f} ms)")
    analyzed = read_passage(passage_path)
    rep = build_report(analyzed, str(passage_path))
    rep_path = out_dir / "demo-report.json"
    with atomic_output(rep_path) as f:
        f.write(json.dumps(rep, indent=2).encode())
    echo("")
    echo(format_comparison(comparison_rows(analyzed)))
    for line in flag_lines(analyzed):
        echo(line)
    echo("")
    echo(f"passage:  {passage_path}   report: {rep_path}")
    if png:
        png_path = out_dir / "demo.png"
        write_overview_png(analyzed, png_path)
        echo(f"overview: {png_path}  (signals, detected axles, wheel loads)")
    if importlib.util.find_spec("railrec.viewer") is not None:
        # lazy: start-up (numpy)
        from railrec.viewer import export

        rrd = out_dir / "demo.rrd"
        export([analyzed], rrd, names=[passage_path.stem])
        echo(f"review:   {rrd}  -> open it with: rerun {rrd}")
    echo("")
    echo(VALIDATION_SENTENCE)
    if spawn and importlib.util.find_spec("railrec.viewer") is not None:
        # lazy: start-up (numpy)
        from railrec.viewer import spawn_viewer

        spawn_viewer(rrd)  # 127.0.0.1 only, ends with railrec
    return rep


# --------------------------------------------------------------------------- truth vs estimate
def _pct(est: float, true: float) -> str:
    return f"{100 * (est / true - 1):+.2f} %" if true else "-"


def _summaries(p: Any) -> dict[str, dict]:
    return {n: e["summary"] for n, e in p.estimates.items()
            if isinstance(e, dict) and isinstance(e.get("summary"), dict)}


def _sources(p: Any, column: str) -> list[str]:
    """Analyzers of the passage that declare the catalog column ``column``, best first."""
    # lazy: start-up (railrec.plugins, railrec.analysis, railrec.digest and 2 more)
    from railrec.plugins import catalog_columns

    have = _summaries(p)
    return [n for n, _ in catalog_columns().get(column, []) if n in have]


def comparison_rows(p: Any) -> list[tuple[str, str, str, str]]:
    """(quantity, truth, estimate, error) rows of an analyzed passage; no truth: truth '-'.

    Which analyzer's summary gives a quantity is the catalog's choice (the installed
    analyzers' ``catalog_columns``): every source of ``speed_mps``, the best source of
    ``axle_count`` (and its ``axle_spacing_m``), of ``max_wheel_load_kN`` (its wheel loads
    and vehicles)."""
    # lazy: start-up (numpy)
    import numpy as np

    from railrec.plugins import headline

    t = p.truth or {}
    summ = _summaries(p)
    best = headline(summ)
    motion = summ.get((_sources(p, "axle_count") or [None])[0]) or {}
    weigh = summ.get((_sources(p, "max_wheel_load_kN") or [None])[0]) or {}
    rows: list[tuple[str, str, str, str]] = []

    def row(q, true, val, err):
        rows.append((q, true, val, err))

    v_true = t.get("speed_mps")
    for name in _sources(p, "speed_mps"):
        sec = summ[name]
        v = sec.get("speed_mps")
        if sec:
            row(f"speed ({name.upper()}), m/s", "-" if v_true is None else f"{v_true:.3f}",
                "no train" if v is None else f"{v:.3f}",
                _pct(v, v_true) if v is not None and v_true else "-")
    n_true, n = t.get("axle_count"), best.get("axle_count", (None, None))[0]
    if n is not None:
        row("axles", "-" if n_true is None else str(n_true), str(n),
            "-" if n_true is None else ("exact" if n == n_true else f"{n - n_true:+d}"))
    sp = motion.get("axle_spacing_m")
    if sp:
        pos = t.get("axle_positions_m")
        sp_true = list(np.diff(pos)) if pos is not None and len(pos) == len(sp) + 1 else None
        err = "-" if sp_true is None else \
            f"max {1e3 * max(abs(a - b) for a, b in zip(sp, sp_true)):.1f} mm"
        row("axle spacing, m", "-" if sp_true is None else " ".join(f"{x:.3f}" for x in sp_true),
            " ".join(f"{x:.3f}" for x in sp), err)
    wl = weigh.get("wheel_loads_kN") or {}
    static = t.get("static_wheel_loads_N")
    for i, (L, R) in enumerate(zip(wl.get("left", []), wl.get("right", [])), start=1):
        if static is not None and i <= len(static["left"]):
            tl, tr = static["left"][i - 1] / 1e3, static["right"][i - 1] / 1e3
            row(f"axle {i} wheel loads L / R, kN", f"{tl:.2f} / {tr:.2f}", f"{L:.2f} / {R:.2f}",
                f"{_pct(L, tl)} / {_pct(R, tr)}")
        else:
            row(f"axle {i} wheel loads L / R, kN", "-", f"{L:.2f} / {R:.2f}", "-")
    tv = t.get("vehicles") or []
    for j, v in enumerate(weigh.get("vehicles") or [], start=1):
        tj = tv[j - 1] if j <= len(tv) else None
        tag = f"vehicle {j} " if len(weigh["vehicles"]) > 1 else ""
        m = v.get("mass_t")
        if m is not None:
            tm = tj.get("mass_t") if tj else None
            row(f"{tag}mass, t", "-" if tm is None else f"{tm:.2f}", f"{m:.2f}",
                _pct(m, tm) if tm else "-")
        for ax in ("x", "y"):
            c = (v.get("cog_m") or {}).get(ax)
            tc = ((tj or {}).get("cog_m") or {}).get(ax)
            if c is not None:
                row(f"{tag}CoG {ax}, m", "-" if tc is None else f"{tc + 0.0:.3f}", f"{c + 0.0:.3f}",
                    "-" if tc is None else f"{1e3 * (c - tc):+.1f} mm")
    return rows


def flag_lines(p: Any) -> list[str]:
    """One line per distinct flag of each analyzer of a passage, with what it means."""
    # lazy: start-up (railrec.plugins, railrec.analysis, railrec.digest and 2 more)
    from railrec.plugins import hooks_of

    out = []
    for name, summ in sorted(_summaries(p).items()):
        flags = summ.get("flags") or []
        if not isinstance(flags, list):
            continue
        cls = hooks_of(name)
        for f in dict.fromkeys(map(str, flags)):
            why = cls.flag_help(f) or f"see the documentation of {name}"
            out.append(f"{name.upper()} flag {f}: {why}")
    return out


def format_comparison(rows: list[tuple[str, str, str, str]]) -> str:
    """The truth-vs-estimate table as aligned text."""
    head = ("", "truth", "estimate", "error")
    w = [max(len(r[k]) for r in [head, *rows]) for k in range(4)]

    def fmt(r):
        return f"{r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:>{w[2]}}  {r[3]:>{w[3]}}".rstrip()

    return "\n".join([fmt(head), *map(fmt, rows)])


# --------------------------------------------------------------------------- PNG overview
def write_overview_png(p: Any, path: Path) -> Path:
    """A one-page PNG of an analyzed passage: signals with detected axles, wheel loads.

    Written with matplotlib's headless Agg backend, through a temp file + fsync + rename.
    """
    # lazy: start-up (matplotlib)
    import matplotlib

    matplotlib.use("Agg", force=True)
    # lazy: start-up (matplotlib.pyplot)
    import matplotlib.pyplot as plt
    import numpy as np

    from railrec.mcapio import atomic_output

    t0 = min(s.t0_ns for s in p.signals)
    # lazy: start-up (railrec.plugins, railrec.analysis, railrec.digest and 2 more)
    from railrec.plugins import classes, headline

    axle_src, axle_times = None, {}
    for name, cls in classes().items():  # the first analyzer that gives crossing times
        hints = cls.viewer_hints(p.estimates.get(name) or {}) if name in p.estimates else {}
        if hints.get("axle_times_s"):
            axle_src, axle_times = name, hints["axle_times_s"]
            break
    weigh_src = (_sources(p, "max_wheel_load_kN") or [None])[0]
    weigh = _summaries(p).get(weigh_src) or {}
    rails = [r for r in ("left", "right") if any(x.sensor.rail == r for x in p.signals)]
    fig = plt.figure(figsize=(12, 10), layout="constrained")
    gs = fig.add_gridspec(len(rails) + 1, 1, height_ratios=[2] * len(rails) + [2.2])
    axes = [fig.add_subplot(gs[0])]
    axes += [fig.add_subplot(gs[k], sharex=axes[0]) for k in range(1, len(rails))]
    ax2 = fig.add_subplot(gs[len(rails)])
    cmap = plt.get_cmap("tab10")
    unit = "kN" if all(x.sensor.kind == "load_cell" for x in p.signals) else "SI units"
    v = headline(_summaries(p)).get("speed_mps", (None, None))[0]
    for ax, rail in zip(axes, rails):
        sig = [x for x in p.signals if x.sensor.rail == rail]
        for k, s in enumerate(sig):
            scale = 1e-3 if s.sensor.kind == "load_cell" else 1.0
            t = (s.t0_ns - t0) / 1e9 + s.times()
            ax.plot(t, s.samples * scale, lw=0.7, color=cmap(k % 10),
                    label=f"{s.id}, x={round(s.sensor.position_m, 3):g} m")
            times = axle_times.get(s.id)
            if times is not None:
                for ta in np.asarray(times, float):
                    if np.isfinite(ta):
                        ax.axvline(ta, color=cmap(k % 10), lw=0.9, ls="--", alpha=0.9)
        ref = next((np.asarray(axle_times[x.id], float) for x in sig if x.id in axle_times),
                   None)
        if ref is not None:
            lo, hi = ax.get_ylim()
            ax.set_ylim(lo, hi + 0.15 * (hi - lo))
            for i, ta in enumerate(ref, start=1):
                if np.isfinite(ta):
                    ax.annotate(f"axle {i}", (ta, 1.0), xycoords=("data", "axes fraction"),
                                xytext=(0, -3), textcoords="offset points", ha="center",
                                va="top", fontsize=9,
                                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7"))
        ax.set_ylabel(f"{rail} rail ({unit})")
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.005, 1.0), title="sensor",
                  title_fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_title(f"station {p.station.name}: sensor signals; dashed lines: axle crossings "
                      f"found by {str(axle_src).upper()}" + (f" (speed {v:.2f} m/s)" if v else ""),
                      fontsize=11)
    axes[-1].set_xlabel("time from the first sample (s)")
    wl = weigh.get("wheel_loads_kN") or {}
    left, right = np.asarray(wl.get("left", []), float), np.asarray(wl.get("right", []), float)
    static = (p.truth or {}).get("static_wheel_loads_N")
    n = len(left)
    if n:
        x = np.arange(1, n + 1)
        w = 0.38
        ax2.bar(x - w / 2, left, w, color=cmap(0), label="left, estimate")
        ax2.bar(x + w / 2, right, w, color=cmap(1), label="right, estimate")
        if static is not None and len(static["left"]) == n:
            tl, tr = np.asarray(static["left"]) / 1e3, np.asarray(static["right"]) / 1e3
            ax2.scatter(x - w / 2, tl, marker="_", s=900, color="k", zorder=3,
                        label="truth (static load)")
            ax2.scatter(x + w / 2, tr, marker="_", s=900, color="k", zorder=3)
            for xi, e, tv in [*zip(x - w / 2, left, tl), *zip(x + w / 2, right, tr)]:
                ax2.annotate(f"{e:.1f} kN\n{100 * (e / tv - 1):+.2f} %", (xi, e),
                             xytext=(0, 3), textcoords="offset points", ha="center",
                             va="bottom", fontsize=8)
        else:
            for xi, e in [*zip(x - w / 2, left), *zip(x + w / 2, right)]:
                ax2.annotate(f"{e:.1f}", (xi, e), xytext=(0, 3), textcoords="offset points",
                             ha="center", va="bottom", fontsize=8)
        ax2.set_xticks(x, [f"axle {i}" for i in x])
        ax2.set_ylim(0, 1.25 * max(left.max(), right.max()))
        ax2.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.005, 1.0), markerscale=0.4)
        masses = ", ".join(f"{vv['mass_t']:.2f} t" for vv in weigh.get("vehicles") or []
                           if vv.get("mass_t") is not None)
        ax2.set_title(f"wheel loads from {str(weigh_src).upper()}" + (f" (vehicle mass {masses})" if masses else "")
                      + ("; black lines: truth, labels: estimate and its error"
                         if static is not None else ""), fontsize=11)
    else:
        ax2.text(0.5, 0.5, "no wheel loads (no analyzer gave them)", ha="center", va="center",
                 transform=ax2.transAxes)
    ax2.set_ylabel("wheel load (kN)")
    ax2.grid(axis="y", alpha=0.3)
    with atomic_output(Path(path)) as fh:
        fig.savefig(fh, format="png", dpi=100)
    plt.close(fig)
    return Path(path)
