"""Benchmark of the FDA analyzer against the thesis tables (Tab. 3.7, 3.8, 3.10) and speed targets.

Usage::

    python bench/bench_fda.py                 # representative subset (a few minutes on 1 core)
    python bench/bench_fda.py --full          # all 16 layouts, 1000 counting passages per cell

Signals: ``railrec.simulate.simulate`` when it exists, else the quasi-static BOEF model of
``tests/synthetic.py`` (Manchester wagon axles, both rails, white noise at the record SNR).
Thesis values are parsed from the thesis text (``--thesis``). The speed target per cell is
``max(|thesis|, 0.05 %)`` (SPEC "Targets"); our error is the mean absolute relative error over
the passages of the cell (the thesis tables are signed means, so we also print our signed mean).
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from railrec.analyzers.fda import FDA, FDAConfig  # noqa: E402

SPEEDS = (2, 10, 20, 30, 40, 50, 60, 70, 80)
LAYOUTS = {1: [64, 65], 2: [64, 66], 3: [64, 67], 4: [63, 67], 5: [64, 65, 66], 6: [64, 66, 68],
           7: [62, 65, 68], 8: [60, 64, 68], 9: [63, 64, 65, 66], 10: [60, 62, 64, 66],
           11: [58, 61, 64, 67], 12: [56, 60, 64, 68], 13: [63, 64, 65, 66, 67],
           14: [60, 62, 64, 66, 68], 15: [58, 61, 64, 67, 70], 16: [56, 60, 64, 68, 72]}
CH4_AXLES = np.array([0.0, 2.15, 5.25, 7.40, 10.50, 12.65, 18.35, 27.35, 32.55, 34.35, 48.35, 50.15])
MANCHESTER = np.array([0.0, 2.56, 19.0, 21.56])


# ----------------------------------------------------------------------------- thesis tables
def _floats(line: str) -> list[float]:
    return [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", line)]


def parse_layout_table(text: str, caption: str) -> dict[int, list[float]]:
    """Rows 'layout v2 v10 ... v80' following a table caption in the thesis text."""
    i = text.index(caption)
    out: dict[int, list[float]] = {}
    for line in text[i:].splitlines()[1:80]:
        vals = _floats(line)
        if len(vals) == 10 and float(vals[0]).is_integer() and 1 <= vals[0] <= 16:
            out[int(vals[0])] = vals[1:]
            if len(out) == 16:
                break
    if len(out) != 16:
        raise SystemExit(f"could not parse 16 rows after {caption!r}")
    return out


def parse_tab37(text: str) -> dict[int, list[float]]:
    """Tab. 3.7 (Layout 6): mean max crossing-time error [%] per SNR (first block)."""
    i = text.index("Table 3.7:")
    out: dict[int, list[float]] = {}
    for line in text[i:].splitlines()[1:20]:
        vals = _floats(line)
        if len(vals) == 10 and vals[0] in (4.0, 8.0) and int(vals[0]) not in out:
            out[int(vals[0])] = vals[1:]
        if len(out) == 2:
            break
    return out


# ----------------------------------------------------------------------------- signals
def make_source():
    try:
        import railrec.simulate as sim
        if hasattr(sim, "simulate"):
            from railrec.passage import Passage, Signal
            cache: dict = {}

            def real(speed, sleepers, snr, seed, fs=1000.0, axles=None):
                # the clean passage is simulated once per cell (the dynamics are the slow part);
                # white noise at the record SNR (SPEC "Targets") is added here, per signal
                layout = next((f"L{k}" for k, v in LAYOUTS.items() if v == list(sleepers)), None)
                key = (speed, layout, fs)
                if key not in cache:
                    cache.clear()
                    cache[key] = sim.simulate(vehicle="manchester", carbody_mass_t=30,
                                              speed_mps=speed, layout=layout, snr_db=None,
                                              seed=0, fs=fs)
                p = cache[key]
                if snr is None:
                    return p
                if hasattr(sim, "add_noise"):
                    return sim.add_noise(p, snr, seed)
                rng = np.random.default_rng(seed)
                sigs = [Signal(s.sensor, s.fs, s.t0_ns, s.samples + rng.normal(
                    0, np.sqrt(np.mean((s.samples - np.median(s.samples)) ** 2) / 10 ** (snr / 10)),
                    len(s.samples))) for s in p.signals]
                return Passage(p.station, sigs, info=p.info, truth=p.truth)
            return "railrec.simulate.simulate (Manchester 30 t, clean) + add_noise", real
    except Exception:  # noqa: BLE001 - any import problem: fall back to the synthetic model
        pass
    from tests.synthetic import synthetic_passage

    def synth(speed, sleepers, snr, seed, fs=1000.0, axles=MANCHESTER, **kw):
        return synthetic_passage(speed=speed, sleepers=tuple(sleepers), snr_db=snr, seed=seed,
                                 fs=fs, axles=axles, **kw)
    return "tests/synthetic.py (quasi-static BOEF)", synth


def truth_times(p):
    return {k: np.asarray(v, float) for k, v in p.truth["axle_times_s"].items()}


# ----------------------------------------------------------------------------- benches
def bench_speed(fda, src, layouts, snrs, n, tabs):
    print(f"\n## Speed error per cell [%]: ours mean|err| (signed mean) vs target max(|thesis|,0.05); n={n}")
    fails = 0
    cells = 0
    for snr in snrs:
        tab = tabs[snr]
        print(f"\nSNR {snr} dB (thesis Tab. {'3.8' if snr == 8 else '3.10'})")
        print("layout " + " ".join(f"{v:>16d}" for v in SPEEDS))
        for L in layouts:
            row = []
            for k, v in enumerate(SPEEDS):
                errs = []
                for seed in range(n):
                    p = src(v, LAYOUTS[L], snr, seed)
                    s = fda.run(p, {}).summary
                    e = np.nan if s["speed_mps"] is None else (s["speed_mps"] - v) / v * 100
                    errs.append(e)
                errs = np.array(errs)
                mae = float(np.nanmean(np.abs(errs))) if np.isfinite(errs).any() else np.inf
                target = max(abs(tab[L][k]), 0.05)
                ok = mae <= target
                fails += not ok
                cells += 1
                row.append(f"{mae:6.3f}({np.nanmean(errs):+.2f}){'<' if ok else '!'}{target:4.2f}")
            print(f"L{L:<5d} " + " ".join(f"{c:>16s}" for c in row), flush=True)
    print(f"\ncells meeting the speed target: {cells - fails}/{cells}  ('!' = not met)")


def bench_crossing(fda, src, n, tab37):
    print(f"\n## Crossing-time error, layout 6 (Tab. 3.7): max over axles of mean |t-t0|/t0 [%], n={n}")
    for snr in (8, 4):
        row = []
        for k, v in enumerate(SPEEDS):
            acc = []
            for seed in range(n):
                p = src(v, LAYOUTS[6], snr, seed)
                s = fda.run(p, {}).summary
                tt = truth_times(p)
                e = [np.abs(np.asarray(s["axle_times_s"][sid]) - t) / t * 100
                     for sid, t in tt.items() if len(s["axle_times_s"][sid]) == len(t)]
                if e:
                    acc.append(np.mean(e, axis=0))
            per_axle = np.mean(acc, axis=0)
            thesis = tab37[snr][k]
            target = max(abs(thesis), 0.05)
            row.append(f"{per_axle.max():.4f}{'<' if per_axle.max() <= target else '!'}{target:.2f}")
        print(f"SNR {snr}: " + "  ".join(f"{v}:{c}" for v, c in zip(SPEEDS, row)), flush=True)


def bench_counts(fda, src, layouts, n):
    print(f"\n## Axle count, SNR 4 dB, {n} passages per cell: wrong counts")
    total = 0
    for L in layouts:
        row = []
        for v in SPEEDS:
            bad = 0
            for seed in range(n):
                p = src(v, LAYOUTS[L], 4, 10_000 + seed)
                bad += fda.run(p, {}).summary["axle_count"] != 4
            total += bad
            row.append(bad)
        print(f"L{L:<3d} " + " ".join(f"{v}:{b}" for v, b in zip(SPEEDS, row)), flush=True)
    print(f"total wrong counts: {total}")


def bench_noise_only(fda, src, n):
    from railrec.passage import Passage, Signal
    base = src(20, LAYOUTS[7], None, 0)
    rng = np.random.default_rng(0)
    false_axles = 0
    for _ in range(n):
        sigs = [Signal(s.sensor, s.fs, s.t0_ns, rng.normal(size=len(s.samples))) for s in base.signals]
        false_axles += fda.run(Passage(base.station, sigs), {}).summary["axle_count"]
    print(f"\n## Noise-only records: {n} records, false axles: {false_axles}")


def bench_chapter4(fda, src):
    v = 15.4 / 3.6
    print("\n## Chapter-4 composite train (loco 6 + wagon 2 + wagon 4), 2 gauges 4.8 m, 2.5 kHz "
          "(synthetic quasi-static pulses: the station model does not fit, FDA falls back)")
    from tests.synthetic import synthetic_passage
    from railrec.passage import Passage, Signal
    from railrec.station import Sensor, Station
    for snr in (None, 20, 8):
        p = synthetic_passage(speed=v, sleepers=(64, 72), fs=2500.0, axles=CH4_AXLES, snr_db=snr,
                              seed=1, wheel_load=(40e3, 40e3))
        sens = [Sensor(id=s.id, kind="strain_gauge", position_m=s.sensor.position_m,
                       rail=s.sensor.rail, unit="ustrain") for s in p.signals]
        sigs = [Signal(se, s.fs, s.t0_ns, s.samples * 1e-9) for se, s in zip(sens, p.signals)]
        p = Passage(Station("ch4", tuple(sens)), sigs, truth=p.truth)
        s = fda.run(p, {}).summary
        sp_err = (s["speed_mps"] - v) / v * 100 if s["speed_mps"] else float("nan")
        spacing = np.abs(np.array(s["axle_spacing_m"]) - np.diff(CH4_AXLES)).max() \
            if s["axle_count"] == 12 else float("nan")
        print(f"SNR {snr}: axles {s['axle_count']}/12, speed error {sp_err:+.3f} % (target 0.2), "
              f"max spacing error {spacing * 100:.1f} cm (target 5), vehicles "
              f"{[vh['axle_count'] for vh in s['vehicles']]}")


def bench_chapter4_simulated(fda) -> None:
    """The chapter-4 train simulated with rail strain gauges (the station model fits the site)."""
    try:
        from railrec.simulate import add_noise, simulate
    except ImportError:
        return
    v = 15.4 / 3.6
    print("\n## Chapter-4 train simulated (railrec.simulate, strain gauges s64/s72, 4.8 m, 2.5 kHz)")
    c = simulate(train="chapter4", speed_mps=v, layout=[64, 72], kind="strain_gauge", fs=2500.0,
                 seed=1)
    ax = np.asarray(c.truth["axle_positions_m"])
    for snr in (None, 20, 8):
        q = c if snr is None else add_noise(c, snr, 3)
        r = fda.run(q, {})
        s = r.summary
        if s["axle_count"] != len(ax):
            print(f"SNR {snr}: axles {s['axle_count']}/{len(ax)}")
            continue
        sp = np.abs(np.abs(np.array(s["axle_spacing_m"])) - np.abs(np.diff(ax))).max()
        dt = max(float(np.max(np.abs(np.asarray(s["axle_times_s"][k]) - np.asarray(tt))))
                 for k, tt in c.truth["axle_times_s"].items())
        print(f"SNR {snr}: axles {s['axle_count']}/{len(ax)}, speed error "
              f"{100 * (s['speed_mps'] - v) / v:+.3f} % (target 0.2), max spacing error "
              f"{100 * sp:.1f} cm (target 5), max crossing-time error {1e3 * dt:.2f} ms, vehicles "
              f"{[vh['axle_count'] for vh in s['vehicles']]}, {r.estimates['crossing_time_method']}")


def bench_timing(fda, src):
    print("\n## Speed of code (one core, time of FDA.run only)")
    for v in (20, 80, 2):
        p = src(v, LAYOUTS[1], 8, 0)
        fda.run(p, {})
        ts = []
        for _ in range(50):
            t = time.perf_counter()
            fda.run(p, {})
            ts.append(time.perf_counter() - t)
        print(f"Manchester, L1 (2 sleepers x 2 rails), 1 kHz, {v} m/s, {len(p.signals[0].samples)} "
              f"samples: median {np.median(ts) * 1e3:.2f} ms (target 5 ms)")
    from tests.synthetic import synthetic_passage
    print("scaling with train length (20 m/s, L1) and sensors (L16):")
    for nw in (1, 5, 10, 20):
        axles = np.concatenate([MANCHESTER + k * 26.56 for k in range(nw)])
        for L in (1, 16):
            p = synthetic_passage(speed=20, sleepers=tuple(LAYOUTS[L]), snr_db=8, seed=0, axles=axles)
            fda.run(p, {})
            ts = []
            for _ in range(10):
                t = time.perf_counter()
                s = fda.run(p, {}).summary
                ts.append(time.perf_counter() - t)
            n = len(p.signals[0].samples) * len(p.signals)
            print(f"  {4 * nw:3d} axles, {len(p.signals):2d} signals, {n:8d} samples: "
                  f"{np.median(ts) * 1e3:7.2f} ms = {np.median(ts) / n * 1e9:6.1f} ns/sample "
                  f"(found {s['axle_count']} axles)")


def bench_timing_grid(src, n_runs: int = 40, layouts=(1, 5), speeds=(2, 10, 20, 40, 80)):
    """Issue 4 speed target: min and median of ``n_runs`` FDA.run per passage, default vs 1.2 path.

    One SNR-8 Manchester passage (30 t, 1 kHz, load cells) per (layout, speed); the two
    configurations are timed interleaved (run by run) after one warm-up each, so machine load
    affects both alike. ``1.2 path`` = ``crossing_model="never", crossing_times="measured"``
    (the FDA 1.2.0 crossing times); ``default`` = model-based times + motion fit (1.3).
    The load average is printed with each row (2-core machine shared with other jobs).
    """
    import os

    variants = {"default": FDA(), "1.2 path": FDA(crossing_model="never",
                                                   crossing_times="measured")}
    print(f"\n## FDA.run time, min / median of {n_runs} runs [ms] (target: <= 5 ms, idle core)")
    print("layout speed | " + " | ".join(f"{k:>16s}" for k in variants) + " | model step | load")
    for L in layouts:
        for v in speeds:
            p = src(v, LAYOUTS[L], 8, 0)
            ts = {k: [] for k in variants}
            for f in variants.values():
                f.run(p, {})
            for _ in range(n_runs):
                for k, f in variants.items():
                    t = time.perf_counter()
                    f.run(p, {})
                    ts[k].append(time.perf_counter() - t)
            meth = variants["default"].run(p, {}).estimates.get("crossing_time_method")
            cells = " | ".join(f"{min(t) * 1e3:6.2f} / {np.median(t) * 1e3:6.2f}"
                               for t in ts.values())
            print(f"L{L:<5d} {v:5d} | {cells} | {meth} | {os.getloadavg()[0]:.2f}", flush=True)


def bench_perf(fda, src, n, layouts=(1, 6, 16), speeds=(2, 10, 20, 40, 80)):
    """Issue 4 (campaign budget): time per passage and speed MAE per cell, plus counts at SNR 4/8.

    Time: best of 9 in-process runs after one warm-up, SNR 8 passage. MAE: mean |error| over n
    noisy passages (seeds 0..n-1) at SNR 8 and 4, in %.
    """
    print(f"\n## Time per passage and speed MAE (n={n} per SNR), real simulator, 1 kHz")
    print("layout speed  ms(best of 9)  MAE SNR8 [%]  MAE SNR4 [%]  wrong counts (of 2n)")
    tot = []
    for L in layouts:
        for v in speeds:
            p = src(v, LAYOUTS[L], 8, 999)
            fda.run(p, {})
            ts = []
            for _ in range(9):
                t = time.perf_counter()
                fda.run(p, {})
                ts.append(time.perf_counter() - t)
            tot.append(min(ts))
            mae, bad = [], 0
            for snr in (8, 4):
                e = []
                for seed in range(n):
                    s = fda.run(src(v, LAYOUTS[L], snr, seed), {}).summary
                    bad += s["axle_count"] != 4
                    e.append(abs(s["speed_mps"] - v) / v * 100 if s["speed_mps"] else np.nan)
                mae.append(float(np.nanmean(e)))
            print(f"L{L:<5d} {v:5d}  {min(ts) * 1e3:13.2f}  {mae[0]:12.4f}  {mae[1]:12.4f}  {bad:5d}",
                  flush=True)
    print(f"mean time over the cells: {np.mean(tot) * 1e3:.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--thesis", default=str(ROOT.parent / "shared/reference/thesis.txt"))
    ap.add_argument("--full", action="store_true", help="all 16 layouts, 1000 counting passages")
    ap.add_argument("--n", type=int, default=20, help="passages per speed cell")
    ap.add_argument("--count-n", type=int, default=200, help="passages per counting cell")
    ap.add_argument("--variant", choices=("improved", "thesis"), default="improved")
    ap.add_argument("--only", default="speed,crossing,counts,noise,ch4,timing",
                    help="comma list of: speed,crossing,counts,noise,ch4,timing,perf,grid")
    ap.add_argument("--runs", type=int, default=40, help="timed runs per passage (grid)")
    a = ap.parse_args()
    text = Path(a.thesis).read_text(encoding="utf-8")
    tabs = {8: parse_layout_table(text, "Table 3.8:"), 4: parse_layout_table(text, "Table 3.10:")}
    tab37 = parse_tab37(text)
    name, src = make_source()
    fda = FDA(FDAConfig.thesis() if a.variant == "thesis" else FDAConfig())
    print(f"# FDA benchmark — signals: {name}; variant: {a.variant}; config: {fda.config}")
    layouts = list(LAYOUTS) if a.full else [1, 2, 6, 7, 11, 16]
    count_n = 1000 if a.full else a.count_n
    only = set(a.only.split(","))
    if "grid" in only:
        bench_timing_grid(src, a.runs)
    if "perf" in only:
        bench_perf(fda, src, a.n)
    if "timing" in only:
        bench_timing(fda, src)
    if "ch4" in only:
        bench_chapter4(fda, src)
        bench_chapter4_simulated(fda)
    if "noise" in only:
        bench_noise_only(fda, src, 1000)
    if "crossing" in only:
        bench_crossing(fda, src, a.n, tab37)
    if "speed" in only:
        bench_speed(fda, src, layouts, (8, 4), a.n, tabs)
    if "counts" in only:
        bench_counts(fda, src, [L for L in layouts], count_n)


if __name__ == "__main__":
    main()
