"""Wheel impact analyzer validation (docs/impact.md): simulator flats × speeds × layouts ×
irregularity × seeds through the real chain fda -> wim -> impact.

Each (flat, speed, irregularity, seed) is simulated once with load cells under every sleeper
56..72 on both rails (the union of the thesis layouts L1..L16); every layout is then the subset
of its sleepers' signals (the physics of one sensor does not depend on which others exist), with
white noise added per layout passage. The flat wheel (axle 2 or 3, left or right) and the place
where the flat hits the rail (uniform over one wheel circumference) are drawn per seed.

    python bench/bench_impact.py            # default grid, one seed (about 10 min on one core)
    python bench/bench_impact.py --full     # more flats, speeds and 3 seeds
    python bench/bench_impact.py --fit      # fit the flat-length law on calibration seeds
                                            # (disjoint from the benchmark's) and print it
    python bench/bench_impact.py --fit --fit-grid small --layouts L9,L13,L16   # 1.3's law
    python bench/bench_impact.py --reduced  # flats 0/30/100 x 10/20/40 m/s x none/ore-high
    python bench/bench_impact.py --reduced --spikes 10,1,1   # EMI spikes on one sensor
    python bench/bench_impact.py --reduced --set despike=false   # an impact setting
    python bench/bench_impact.py --spread --seeds 4   # flat-length information table

WIM runs with ``refine_timing=false`` here (0.2 s instead of 2 s a passage): the dynamic factor
is a ratio to the passage's own median wheel, so WIM's absolute accuracy cancels out.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
import zlib
from pathlib import Path

import numpy as np

os.environ.setdefault("RERUN_ANALYTICS", "0")

SLEEPERS = list(range(56, 73))
CIRC = math.pi * 0.92
INCREMENT_B = 0.591  # exponent of the default increment length law (analyzers/impact.py)


def simulate_case(flat_mm, speed, irr, seed):
    from railrec.simulate.scenario import simulate

    rng = np.random.default_rng([seed, int(flat_mm), int(speed * 10), zlib.crc32(str(irr).encode()) % 997])
    axle = int(rng.integers(2, 4))
    rail = ("left", "right")[int(rng.integers(0, 2))]
    x_imp = (64 - 1) * 0.6 + float(rng.uniform(-0.5, 0.5)) * CIRC
    flat = (axle, rail, flat_mm / 1e3, x_imp) if flat_mm > 0 else None
    p = simulate("manchester", speed_mps=float(speed), layout=SLEEPERS, irregularity=irr,
                 flat=flat, seed=seed)
    return p, (axle, rail, x_imp)


def layout_passage(p, layout, snr_db, seed, spikes=None):
    """One layout's passage cut from the all-sleeper simulation, noise added; ``spikes`` =
    (rate, amp, n_sensors): that many sensors of the layout (drawn from ``seed``) get the
    simulator's ``spikes`` fault (EMI: 1-3 samples of ±amp × peak, Poisson ``rate`` per s)."""
    from railrec.passage import Passage
    from railrec.simulate.faults import apply_faults
    from railrec.simulate.layouts import layout_station
    from railrec.simulate.scenario import add_noise

    st = layout_station(layout)
    ids = {s.id for s in st.sensors}
    sig = [s for s in p.signals if s.sensor.id in ids]
    truth = copy.deepcopy(p.truth)
    truth["axle_times_s"] = {k: v for k, v in truth["axle_times_s"].items() if k in ids}
    q = Passage(station=st, signals=sig, info=copy.deepcopy(p.info), truth=truth)
    q = add_noise(q, snr_db, seed) if snr_db is not None else q
    if spikes:
        rate, amp, n_bad = spikes
        rng = np.random.default_rng([seed, 0x5B1C])
        bad = rng.choice(sorted(ids), size=min(int(n_bad), len(ids)), replace=False)
        q = apply_faults(q, [f"spikes:{b}:rate={rate:g},amp={amp:g}" for b in sorted(bad)], seed)
    return q


def run(grid, seeds, snr_db, layouts, out_rows, log=print, spikes=None, impact_settings=None):
    from railrec.analysis import Pipeline

    pipe = Pipeline(["impact"], settings={"wim": {"refine_timing": "false"},
                                          "impact": dict(impact_settings or {})})
    n_cases = len(grid["flats"]) * len(grid["speeds"]) * len(grid["irr"]) * len(seeds)
    done = 0
    t0 = time.perf_counter()
    for seed in seeds:
        for irr in grid["irr"]:
            for speed in grid["speeds"]:
                for flat_mm in grid["flats"]:
                    p, (axle, rail, x_imp) = simulate_case(flat_mm, speed, irr, seed)
                    cf = p.truth["dynamic_wheel_loads_N"]
                    st = p.truth["static_wheel_loads_N"]
                    true_df = {r: (np.array(cf[r]["max"], float) / np.array(st[r], float)).tolist()
                               for r in ("left", "right")}
                    for li, lay in enumerate(layouts):
                        q = layout_passage(p, lay, snr_db, seed * 100 + li, spikes)
                        errors: dict[str, str] = {}
                        pipe.run_passage(q, errors=errors)
                        row = {"flat_mm": flat_mm, "speed": speed, "irr": irr or "none",
                               "seed": seed, "layout": lay, "axle": axle if flat_mm else None,
                               "rail": rail if flat_mm else None, "x_imp": x_imp,
                               "true_df": true_df, "error": "; ".join(errors.values()) or None,
                               "spiky": [f["sensor"] for f in (q.truth or {}).get("faults", [])]}
                        if "impact" in q.estimates:
                            row["wheels"] = q.estimates["impact"]["summary"]["wheels"]
                            ir = q.estimates["impact"].get("impact_rail")
                            row["impact_rail"] = None if ir is None else \
                                ["left" if v == 0 else "right" for v in np.asarray(ir).tolist()]
                        if "impact" in q.estimates:  # diagnostics (impact8), when reported
                            for key in ("swing", "dip"):
                                if f"{key}/left" in q.estimates["impact"]:
                                    row[key] = {r: [None if not np.isfinite(v) else round(float(v), 4)
                                                    for v in np.asarray(q.estimates["impact"][f"{key}/{r}"]).ravel()]
                                                for r in ("left", "right")}
                        out_rows.append(row)
                    done += 1
                    el = time.perf_counter() - t0
                    log(f"[{done}/{n_cases}] flat {flat_mm} mm, {speed} m/s, {irr}, seed {seed}: "
                        f"{el:.0f} s elapsed, ~{el / done * (n_cases - done):.0f} s left")


# ------------------------------------------------------------------------- scoring
N_SLEEPERS = {f"L{i}": n for i, n in zip(range(1, 17), [2] * 4 + [3] * 4 + [4] * 4 + [5] * 4)}


def reflag(row, limit=2.0, peak_limit_kN=400.0, inc_limit=None):
    """Flags of a row's summary recomputed for other limits (the analyzer's rule: when either
    wheel of an axle is over a limit, the wheel on the axle's impact rail). ``inc_limit``: also
    the dynamic increment (re-scored from the reported increment, without the analyzer's noise
    gate of 6 robust sigma; ``row_flags`` gives the analyzer's own flags)."""
    by_axle = {}
    for w in row["wheels"]:
        by_axle.setdefault(w["axle"], {})[w["rail"]] = w
    rails = row.get("impact_rail")
    out = set()
    for ax, d in by_axle.items():
        over = any(w["dynamic_factor"] is not None and (
            w["dynamic_factor"] > limit or (peak_limit_kN and w["peak_kN"] is not None
                                            and w["peak_kN"] > peak_limit_kN)
            or (inc_limit is not None and (w.get("dynamic_increment") or 0) > inc_limit))
            for w in d.values())
        if over:
            out.add((ax, rails[ax - 1]))
    return out


def row_flags(row, *_):
    """The analyzer's own flags of a row."""
    return {(w["axle"], w["rail"]) for w in row["wheels"] if w["flag"]}


def summarize(rows, flagger=row_flags):
    def det(sel):
        n = k = 0
        for r in sel:
            if r["flat_mm"] == 0:
                continue
            n += 1
            if r.get("wheels") and (r["axle"], r["rail"]) in flagger(r):
                k += 1
        return k, n

    def false_flags(sel):
        n = k = 0
        for r in sel:
            if not r.get("wheels"):
                continue
            flags = flagger(r)
            for w in r["wheels"]:
                key = (w["axle"], w["rail"])
                if r["flat_mm"] and key == (r["axle"], r["rail"]):
                    continue
                n += 1
                k += key in flags
        return k, n

    return det, false_flags


def pct(k, n):
    return f"{100 * k / n:.1f} % ({k}/{n})" if n else "-"


def _partner(r):
    return (r["axle"], "left" if r["rail"] == "right" else "right")


def report(rows, inc_sweep=(0.12, 0.15, 0.2, 0.25, 0.3, 0.4)):
    """Markdown tables of a run: the analyzer's own flags (its defaults) first."""
    lines = []
    flats = sorted({r["flat_mm"] for r in rows if r["flat_mm"]})
    speeds = sorted({r["speed"] for r in rows})
    failed = [r for r in rows if not r.get("wheels")]
    lines.append(f"passages analysed: {len(rows)}; without an impact result: {len(failed)} "
                 f"({sorted({(r['layout'], (r['error'] or 'no wheels')[:70]) for r in failed})[:6]})")
    det, ff = summarize(rows)
    lines.append("\n#### Detection rate (right axle AND rail), analyzer defaults, layouts with "
                 ">= 3 sleepers (L5-L16)\n")
    lines.append("| flat | " + " | ".join(f"{v:g} m/s" for v in speeds) + " |")
    lines.append("|---|" + "---|" * len(speeds))
    for f in flats:
        cells = [pct(*det([r for r in rows if r["flat_mm"] == f and r["speed"] == v
                            and N_SLEEPERS[r["layout"]] >= 3])) for v in speeds]
        lines.append(f"| {f} mm | " + " | ".join(cells) + " |")
    target = [r for r in rows if r["flat_mm"] >= 30 and r["speed"] >= 10
              and N_SLEEPERS[r["layout"]] >= 3]
    k, n = det(target)
    part = sum(1 for r in target if r.get("wheels") and _partner(r) in row_flags(r))
    none = sum(1 for r in target if r.get("wheels") and not ({(r["axle"], r["rail"]), _partner(r)}
                                                           & row_flags(r)))
    lines.append(f"\ntarget set (>= 30 mm, >= 10 m/s, >= 3 sleepers): detected {pct(k, n)}; "
                 f"the partner wheel flagged instead {pct(part, n)}; axle not flagged {pct(none, n)}; "
                 f"no impact result {pct(sum(1 for r in target if not r.get('wheels')), n)}")
    lines.append("\n#### Detection by layout (flats >= 30 mm, >= 10 m/s), analyzer defaults\n")
    lines.append("| layout | sleepers | detected | partner wheel flagged instead | no result |")
    lines.append("|---|---|---|---|---|")
    for lay in sorted({r["layout"] for r in rows}, key=lambda s: int(s[1:])):
        sel = [r for r in rows if r["layout"] == lay and r["flat_mm"] >= 30 and r["speed"] >= 10]
        k, n = det(sel)
        wrong = sum(1 for r in sel if r.get("wheels") and _partner(r) in row_flags(r))
        lines.append(f"| {lay} | {N_SLEEPERS[lay]} | {pct(k, n)} | {pct(wrong, n)} | "
                     f"{pct(sum(1 for r in sel if not r.get('wheels')), n)} |")
    lines.append("\n#### False flags on healthy wheels (every wheel that is not the flat one), "
                 "analyzer defaults\n")
    lines.append("| irregularity | all healthy wheels | of which the flat wheel's partner | "
                 "wheels of other axles and of healthy passages |")
    lines.append("|---|---|---|---|")
    for irr in sorted({r["irr"] for r in rows}):
        sel = [r for r in rows if r["irr"] == irr]
        k, n = ff(sel)
        partner = sum(1 for r in sel if r["flat_mm"] and r.get("wheels") and
                      _partner(r) in row_flags(r))
        n_part = sum(1 for r in sel if r["flat_mm"] and r.get("wheels"))
        lines.append(f"| {irr} | {pct(k, n)} | {pct(partner, n_part)} | "
                     f"{pct(k - partner, n - n_part)} |")
    for key, name in (("dynamic_increment", "dynamic increment"), ("dynamic_factor", "dynamic factor")):
        healthy = [w[key] for r in rows if not r["flat_mm"] and r.get("wheels")
                   for w in r["wheels"] if w.get(key) is not None]
        if healthy:
            lines.append(f"\nlargest {name} of any wheel in a passage without a flat: "
                         f"{max(healthy):.3f} (n = {len(healthy)} wheels; 99.9th percentile "
                         f"{np.percentile(healthy, 99.9):.3f})")
    lines.append("\n#### Increment-limit sweep (re-scored from the reported increments, no noise "
                 "gate): detection (target set) vs false flags\n")
    lines.append("| increment_limit | detection | false flags ore-high | false flags all |")
    lines.append("|---|---|---|---|")
    oreh = [r for r in rows if r["irr"] == "ore-high"]
    for lim in inc_sweep:
        det2, ff2 = summarize(rows, lambda r, lim=lim: reflag(r, 2.0, 400.0, lim))
        lines.append(f"| {lim} | {pct(*det2(target))} | {pct(*ff2(oreh))} | {pct(*ff2(rows))} |")
    det2, ff2 = summarize(rows, lambda r: reflag(r, 2.0, 400.0, None))
    lines.append(f"| (dynamic factor > 2.0 only) | {pct(*det2(target))} | {pct(*ff2(oreh))} | "
                 f"{pct(*ff2(rows))} |")
    # what a perfect contact-force measurement would give (the simulator's contact forces)
    lines.append("\n#### Upper bound: the simulator's own wheel-rail contact force "
                 "(true peak / static while the axle is over sleepers 56-72)\n")
    lines.append("| flat | " + " | ".join(f"{v:g} m/s" for v in speeds) + " |")
    lines.append("|---|" + "---|" * len(speeds))
    seen = {}
    for r in rows:
        if r["flat_mm"] and r["layout"] == rows[0]["layout"]:
            seen.setdefault((r["flat_mm"], r["speed"]), []).append(
                (r["true_df"][r["rail"]][r["axle"] - 1],
                 r["true_df"]["left" if r["rail"] == "right" else "right"][r["axle"] - 1]))
    for f in flats:
        cells = []
        for v in speeds:
            vals = seen.get((f, v), [])
            cells.append(" ".join(f"{a:.2f}/{b:.2f}" for a, b in vals) or "-")
        lines.append(f"| {f} mm | " + " | ".join(cells) + " |")
    lines.append("(flat wheel / its partner on the other rail, per seed and irregularity)")
    errs = []
    for r in rows:
        if not r["flat_mm"] or not r.get("wheels"):
            continue
        for w in r["wheels"]:
            if (w["axle"], w["rail"]) == (r["axle"], r["rail"]) and w["flag"] and \
                    w["flat_length_mm"] is not None:
                errs.append((r["flat_mm"], r["speed"], (w["flat_length_mm"] - r["flat_mm"]) / r["flat_mm"]))
    lines.append("\n#### Flat length error of detected flats (estimate / true − 1)\n")
    lines.append("| flat | n | median abs error | within 20 % |")
    lines.append("|---|---|---|---|")
    for f in flats:
        e = np.array([x[2] for x in errs if x[0] == f])
        if e.size:
            lines.append(f"| {f} mm | {e.size} | {100 * np.median(np.abs(e)):.0f} % | "
                         f"{pct(int(np.sum(np.abs(e) <= 0.2)), e.size)} |")
    e = np.array([x[2] for x in errs])
    if e.size:
        lines.append(f"| all | {e.size} | {100 * np.median(np.abs(e)):.0f} % | "
                     f"{pct(int(np.sum(np.abs(e) <= 0.2)), e.size)} |")
    return "\n".join(lines)


def fit_length(rows, key="dynamic_increment", floor=0.15):
    """Least squares of log L = log a + b log(x) + c log v over the flat wheels' own statistic
    (every layout): x = the dynamic increment (default; wheels above ``floor``) or, with
    ``key="dynamic_factor"``, DF − 1 (DF > 1.05); prints (a, b, c)."""
    X, y = [], []
    for r in rows:
        if not r["flat_mm"] or not r.get("wheels"):
            continue
        for w in r["wheels"]:
            if (w["axle"], w["rail"]) != (r["axle"], r["rail"]) or w.get(key) is None:
                continue
            x = w[key] - 1.0 if key == "dynamic_factor" else w[key]
            if x > (0.05 if key == "dynamic_factor" else floor):
                X.append([1.0, math.log(x), math.log(r["speed"])])
                y.append(math.log(r["flat_mm"] / 1e3))
    X, y = np.array(X), np.array(y)
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    res = y - X @ coef
    c_free = (math.exp(coef[0]), coef[1], coef[2])
    coef2, *_ = np.linalg.lstsq(X[:, :2], y, rcond=None)
    res2 = y - X[:, :2] @ coef2
    return {"statistic": key, "n": len(y), "with_speed": c_free,
            "rms_log_with_speed": float(np.sqrt(np.mean(res ** 2))),
            "within_20pct_with_speed": float(np.mean(np.abs(np.exp(res) - 1) <= 0.2)),
            "without_speed": (math.exp(coef2[0]), coef2[1], 0.0),
            "rms_log_without_speed": float(np.sqrt(np.mean(res2 ** 2)))}


def length_spread(rows, b=INCREMENT_B):
    """How well can one number per wheel give the flat length? Per (flat, speed): the spread
    over cases (impact position against the sleepers, irregularity, seed, layout) of the log of
    (a) the simulator's own wheel-rail contact-force increment (true peak / static - 1: what a
    perfect force measurement at the contact would give) and (b) the analyzer's dynamic
    increment of the flat wheel (what the sleepers give at 20 dB). A length law L ∝ x^b maps a
    spread s of log x into a spread b·s of log L; a lognormal error of that spread is within
    20 % with probability P(|exp(N(0, b·s)) - 1| <= 0.2) (the best any law of x alone can do
    when the law is centred). Markdown table."""
    from math import erf, log, sqrt

    def within(sd):
        if sd <= 0:
            return 1.0
        lo, hi = log(0.8), log(1.2)
        cdf = lambda x: 0.5 * (1 + erf(x / (sd * sqrt(2))))
        return cdf(hi) - cdf(lo)

    out = ["| flat | speed | n | contact increment median | sd log (contact) | "
           "within 20 % from contact | n | sleeper increment median | sd log (sleepers) | "
           "within 20 % from sleepers |", "|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["flat_mm"], r["speed"]) for r in rows if r["flat_mm"]})
    for f, v in keys:
        sel = [r for r in rows if r["flat_mm"] == f and r["speed"] == v]
        seen, true_inc = set(), []
        for r in sel:  # one contact force per simulation (the layouts share it)
            k = (r["irr"], r["seed"])
            if k not in seen:
                seen.add(k)
                true_inc.append(r["true_df"][r["rail"]][r["axle"] - 1] - 1.0)
        meas = [w["dynamic_increment"] for r in sel if r.get("wheels") for w in r["wheels"]
                if (w["axle"], w["rail"]) == (r["axle"], r["rail"])
                and (w.get("dynamic_increment") or 0) > 0]
        ti = np.log(np.array([x for x in true_inc if x > 0]))
        mi = np.log(np.array(meas)) if meas else np.zeros(0)
        sd_t = float(ti.std(ddof=1)) if ti.size > 1 else float("nan")
        sd_m = float(mi.std(ddof=1)) if mi.size > 1 else float("nan")
        out.append(f"| {f} mm | {v:g} m/s | {ti.size} | {np.exp(np.median(ti)):.2f} | "
                   f"{sd_t:.2f} | {100 * within(b * sd_t):.0f} % | {mi.size} | "
                   f"{np.exp(np.median(mi)) if mi.size else float('nan'):.3f} | {sd_m:.2f} | "
                   f"{100 * within(b * sd_m):.0f} % |")
    out.append(f"(b = {b:g}, the exponent of the analyzer's length law on the increment)")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="more flats and speeds, 3 seeds")
    ap.add_argument("--fit", action="store_true", help="fit the flat-length law on calibration seeds")
    ap.add_argument("--fit-grid", choices=("full", "small"), default="full",
                    help="--fit grid: full (1.2's law) or small (20/30/50/100 mm x 10/20/40 m/s, "
                         "1.3's law, with --layouts L9,L13,L16)")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds")
    ap.add_argument("--seed0", type=int, default=None, help="first seed (default 0)")
    ap.add_argument("--snr", type=float, default=20.0, help="SNR in dB per signal (default 20)")
    ap.add_argument("--layouts", default=",".join(f"L{i}" for i in range(1, 17)))
    ap.add_argument("--reduced", action="store_true",
                    help="reduced grid: flats 0/30/100 mm x 10/20/40 m/s x none/ore-high")
    ap.add_argument("--spikes", default=None, metavar="RATE[,AMP[,N]]",
                    help="EMI spikes on N (1) random sensors of every layout passage: the "
                         "simulator's spikes fault, RATE per s, AMP x peak (default amp 1)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an impact configuration value (repeatable), e.g. despike=false")
    ap.add_argument("--spread", action="store_true",
                    help="flat-length information: 30/100 mm x 10/20/40 m/s, ore-high and "
                         "none, 6 seeds, L13/L16; prints the spread table (length_spread)")
    ap.add_argument("--json", default=None, help="write every row to this JSON file")
    ap.add_argument("--from-json", default=None, help="only re-score rows of an earlier run")
    a = ap.parse_args(argv)
    if a.from_json:
        rows = json.loads(Path(a.from_json).read_text())
    else:
        if a.full:
            grid = {"flats": [0, 10, 20, 30, 40, 60, 80, 100], "speeds": [5, 10, 15, 20, 30, 40],
                    "irr": [None, "ore-low", "ore-high"]}
            n_seeds = a.seeds or 3
        else:
            grid = {"flats": [0, 10, 30, 50, 100], "speeds": [5, 10, 20, 40],
                    "irr": [None, "ore-low", "ore-high"]}
            n_seeds = a.seeds or 1
        if a.reduced:
            grid = {"flats": [0, 30, 100], "speeds": [10, 20, 40], "irr": [None, "ore-high"]}
        if a.spread:
            grid = {"flats": [30, 100], "speeds": [10, 20, 40], "irr": [None, "ore-high"]}
            n_seeds = a.seeds or 6
            if a.layouts == ap.get_default("layouts"):
                a.layouts = "L13,L16"
        base = (1000 if a.fit else 0) + (a.seed0 or 0)  # calibration seeds are disjoint from the benchmark's
        if a.fit:
            grid = {"flats": [20, 30, 50, 75, 100], "speeds": [10, 20, 30, 40],
                    "irr": ["ore-low", "ore-high"]}
            if a.fit_grid == "small":  # version 1.3's law (docs/impact.md, step 3 of impact7)
                grid = {"flats": [20, 30, 50, 100], "speeds": [10, 20, 40],
                        "irr": ["ore-high", "ore-low"]}
        rows = []
        t0 = time.perf_counter()
        spikes = None
        if a.spikes:
            v = [float(x) for x in a.spikes.split(",")]
            spikes = (v[0], v[1] if len(v) > 1 else 1.0, int(v[2]) if len(v) > 2 else 1)
        run(grid, list(range(base, base + n_seeds)), a.snr, a.layouts.split(","), rows,
            log=lambda s: print(s, file=sys.stderr, flush=True), spikes=spikes,
            impact_settings=dict(kv.split("=", 1) for kv in a.set))
        print(f"wall {time.perf_counter() - t0:.0f} s; load average "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
        if a.json:
            Path(a.json).write_text(json.dumps(rows))
    if a.fit:
        print(json.dumps([fit_length(rows), fit_length(rows, "dynamic_factor")], indent=1))
        return
    if a.spread:
        print(length_spread(rows))
        print(f"\nload average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        return
    print(report(rows))
    print(f"\nload average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
