"""Benchmark of the WIM analyzer on simulated passages (thesis ch. 6 campaigns and beyond).

Sections (``--sections grid,cog,noise,speed,timing,calibration``; default all):

* ``grid``   — Tab. 6.1 grid: V 10–40 m/s × car body 20–50 t × f_n 10–40 Hz, every layout with
  ≥ 3 sleepers (L5–L16). One simulation per (V, M) with *all* sleepers of those layouts
  instrumented (probes are passive), subsets per layout, the chain low-pass applied afterwards
  (identical to ``simulate(lowpass_hz=...)``). Max wheel-load error (eq. 6.1) and vehicle-mass
  error per layout; axle timing from FDA and, separately, from the truth.
* ``cog``    — Tab. 6.3 CoG offsets (xb 0–3 m, yb 0–0.5 m), V 10–40 m/s, M 10 t (thesis) and
  30 t, f_n 20 Hz: CoG errors and wheel-load errors.
* ``noise``  — SNR 20 dB on the grid passages (``--seeds`` seeds) for L5, L7, L13;
  the LS/Cramér–Rao bounds of these cells are in ``bench_wim_noise.py``.
* ``speed``  — V 10–80 m/s, quasi-static vs dynamic basis, smooth and irregular track
  (``ore-low``): where the quasi-linearity hypothesis breaks down.
* ``timing`` — WIM solve time with cached bases (Manchester wagon, L5 = 3 sleepers × 2 rails,
  2 kHz) and the cost of building a basis.
* ``calibration`` — a site with half as stiff pads (``pad_k = 1.25e8``): errors uncalibrated,
  then calibrated from reference passages (one with a left/right unbalance).

Run: ``OPENBLAS_NUM_THREADS=1 python bench/bench_wim.py [--quick] [--sections ...]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from railrec.analysis import Pipeline
from railrec.analyzers.wim import WIM
from railrec.passage import Passage
from railrec.simulate import add_noise, lowpass, simulate
from railrec.simulate.layouts import LAYOUTS
from railrec.station import Station

LAYOUTS_3 = [f"L{i}" for i in range(5, 17)]
UNION = sorted({p for name in LAYOUTS_3 for p in LAYOUTS[name]})
FS = 2000.0


def loads_of(p: Passage) -> np.ndarray:
    s = p.truth["static_wheel_loads_N"]
    return np.array([s["left"], s["right"]])


def subset(p: Passage, sleepers, lowpass_hz: float | None = None, margin_m: float = 10.0) -> Passage:
    """The passage a layout would record: its sleepers' signals only (optionally low-passed),
    cropped to the standard record (first axle ``margin_m`` before the first instrumented
    sleeper to the last axle ``margin_m`` past the last; constant-speed passages)."""
    from railrec.passage import Signal

    ids = {f"s{q}{r}" for q in sleepers for r in "lr"}
    sigs = [s for s in p.signals if s.id in ids]
    if lowpass_hz:  # applied on the full record, as simulate() does
        sigs = [Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns,
                       samples=lowpass(s.samples, s.fs, lowpass_hz)) for s in sigs]
    times = {k: np.asarray(v) for k, v in p.truth["axle_times_s"].items() if k in ids}
    v = p.truth["speed_mps"]
    t_a = min(t[0] for t in times.values()) - margin_m / v
    t_b = max(t[-1] for t in times.values()) + margin_m / v
    fs = sigs[0].fs
    i0, i1 = max(0, int(np.floor(t_a * fs))), int(np.ceil(t_b * fs)) + 1
    sigs = [Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns + int(round(i0 / fs * 1e9)),
                   samples=s.samples[i0:i1].copy()) for s in sigs]
    st = Station(name=f"{p.station.name}-sub", sensors=tuple(s.sensor for s in sigs))
    truth = dict(p.truth)
    truth["axle_times_s"] = {k: (t - i0 / fs).tolist() for k, t in times.items()}
    info = dict(p.info)
    if lowpass_hz:
        # the chain's cut frequency is part of the record, as simulate(lowpass_hz=...) writes it
        info["simulation"] = {**info.get("simulation", {}), "lowpass_hz": float(lowpass_hz)}
        truth["lowpass_hz"] = float(lowpass_hz)
    return Passage(station=st, signals=sigs, info=info, truth=truth)


def truth_fda(p: Passage) -> dict:
    tr = p.truth
    d = {f"axle_times_s/{k}": np.asarray(v) for k, v in tr["axle_times_s"].items()}
    d.update(speed_mps=tr["speed_mps"], acceleration_mps2=tr["acceleration_mps2"],
             direction=tr["direction"], axle_count=tr["axle_count"],
             vehicles=[{"first_axle": v["first_axle"], "axle_count": v["axle_count"]}
                       for v in tr["vehicles"]],
             summary={"axle_count": tr["axle_count"]})
    return d


@dataclass
class Outcome:
    wheel_err: float  # max |relative| wheel-load error
    mass_err: float   # relative vehicle-mass error (first vehicle)
    cog_dx: float     # m
    cog_dy: float     # m
    ok: bool = True
    note: str = ""


FDA = Pipeline(["fda"])


def run_wim(w: WIM, p: Passage, timing: str) -> Outcome:
    """WIM with FDA (``timing="fda"``) or true (``"truth"``) axle timing."""
    if timing == "fda":
        try:
            FDA.run_passage(p)
        except Exception as err:  # FDA failure is reported, not hidden
            return Outcome(np.nan, np.nan, np.nan, np.nan, False, f"fda: {err}")
        up = p.estimates["fda"]
        if int(np.asarray(up.get("axle_count", 0))) != p.truth["axle_count"]:
            return Outcome(np.nan, np.nan, np.nan, np.nan, False,
                           f"fda axle count {up.get('axle_count')}")
    else:
        up = truth_fda(p)
    try:
        r = w.run(p, {"fda": up})
    except Exception as err:
        return Outcome(np.nan, np.nan, np.nan, np.nan, False, f"wim: {err}")
    tl = loads_of(p)
    W = np.array([r.estimates["wheel_loads_N/left"], r.estimates["wheel_loads_N/right"]])
    v = r.summary["vehicles"][0]
    tv = p.truth["vehicles"][0]
    return Outcome(float(np.max(np.abs(W / tl - 1))), v["mass_t"] / tv["mass_t"] - 1,
                   v["cog_m"]["x"] - tv["cog_m"]["x"], v["cog_m"]["y"] - tv["cog_m"]["y"])


def sim(**kw) -> Passage:
    kw.setdefault("fs", FS)
    kw.setdefault("seed", 1)
    return simulate("manchester", **kw)


def pct(x: float) -> str:
    return "  fail " if not np.isfinite(x) else f"{100 * x:6.3f}"


# ---------------------------------------------------------------------------------- sections
def section_grid(args, w: WIM) -> dict:
    speeds = [10, 20, 30, 40]
    masses = [20, 30, 40, 50]
    fns = [10, 20, 30, 40]
    layouts = LAYOUTS_3
    if args.quick:
        speeds, masses, fns, layouts = [10, 40], [20, 50], [10, 40], ["L5", "L7", "L13"]
    worst = {(lay, tm): [0.0, 0.0, 0] for lay in layouts for tm in ("fda", "truth")}
    cell_max = {}
    print(f"\n## grid (Tab. 6.1): V {speeds} m/s, M {masses} t, f_n {fns} Hz, layouts {layouts[0]}..{layouts[-1]}")
    t0 = time.perf_counter()
    for V in speeds:
        for M in masses:
            full = sim(carbody_mass_t=M, speed_mps=V, layout=UNION)
            for fn in fns:
                for lay in layouts:
                    p = subset(full, LAYOUTS[lay], fn)
                    for tm in ("fda", "truth"):
                        o = run_wim(w, p, tm)
                        rec = worst[(lay, tm)]
                        if not o.ok:
                            rec[2] += 1
                            continue
                        rec[0] = max(rec[0], o.wheel_err)
                        rec[1] = max(rec[1], abs(o.mass_err))
                        key = (V, M, fn, tm)
                        cell_max[key] = max(cell_max.get(key, 0.0), o.wheel_err)
            print(f"  V={V:>2} M={M:>2}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("\n  layout | max wheel err % (FDA timing) | max mass err % | fails || (true timing) wheel % | mass %")
    for lay in layouts:
        a, b = worst[(lay, "fda")], worst[(lay, "truth")]
        print(f"  {lay:>5}  | {pct(a[0])}                      | {pct(a[1])}         | {a[2]:>4}  ||"
              f" {pct(b[0])}              | {pct(b[1])}")
    print("\n  worst layout per (V, M, f_n), FDA timing, max wheel err %:")
    for V in speeds:
        row = []
        for M in masses:
            row.append(" ".join(pct(cell_max.get((V, M, fn, "fda"), np.nan)) for fn in fns))
        print(f"  V={V:>2}: " + " | ".join(f"M={M}: {r}" for M, r in zip(masses, row)))
    overall = max(v[0] for (lay, tm), v in worst.items() if tm == "fda")
    overall_m = max(v[1] for (lay, tm), v in worst.items() if tm == "fda")
    fails = sum(v[2] for (lay, tm), v in worst.items() if tm == "fda")
    print(f"\n  GRID RESULT: max wheel-load error {100 * overall:.3f} % (target 0.5 %), max mass error "
          f"{100 * overall_m:.3f} % (target 0.25 %), FDA/WIM failures {fails}")
    return {"max_wheel_err": overall, "max_mass_err": overall_m, "fails": fails}


def section_cog(args, w: WIM) -> dict:
    speeds = [10, 20, 30, 40] if not args.quick else [10, 40]
    cases = [(xb, 0.0) for xb in (0.0, 1.0, 2.0, 3.0)] + [(0.0, yb) for yb in (0.1, 0.2, 0.3, 0.4, 0.5)]
    if args.quick:
        cases = [(0.0, 0.0), (3.0, 0.0), (0.0, 0.5)]
    masses = [10, 30] if not args.quick else [10]
    layouts = ["L5", "L7"]
    print(f"\n## CoG (Tab. 6.3): xb/yb cases {cases}, V {speeds}, M {masses} t, f_n 20 Hz, {layouts}")
    print("   M   V    xb   yb  layout | wheel err % | dx mm   dy mm | mass err %")
    worst = [0.0, 0.0, 0.0, 0.0]
    for M in masses:
        for V in speeds:
            for xb, yb in cases:
                full = sim(carbody_mass_t=M, speed_mps=V, layout=UNION, xb=xb, yb=yb)
                for lay in layouts:
                    o = run_wim(w, subset(full, LAYOUTS[lay], 20.0), "fda")
                    if not o.ok:
                        print(f"  {M:>2} {V:>3} {xb:4.1f} {yb:4.1f} {lay:>5}  | FAIL {o.note}")
                        continue
                    worst = [max(worst[0], o.wheel_err), max(worst[1], abs(o.cog_dx)),
                             max(worst[2], abs(o.cog_dy)), max(worst[3], abs(o.mass_err))]
                    print(f"  {M:>2} {V:>3} {xb:4.1f} {yb:4.1f} {lay:>5}  | {pct(o.wheel_err)}      |"
                          f" {1e3 * o.cog_dx:6.2f} {1e3 * o.cog_dy:6.2f} | {pct(o.mass_err)}")
    print(f"\n  COG RESULT: max wheel err {100 * worst[0]:.3f} %, max |dx| {1e3 * worst[1]:.2f} mm "
          f"(target 20 mm), max |dy| {1e3 * worst[2]:.2f} mm (target 5 mm), max mass err "
          f"{100 * worst[3]:.3f} %")
    return {"max_wheel_err": worst[0], "dx": worst[1], "dy": worst[2]}


def section_noise(args, w: WIM) -> dict:
    speeds = [10, 20, 30, 40] if not args.quick else [10, 40]
    masses = [20, 50]
    fns = [10, 20, 40] if not args.quick else [20]
    seeds = list(range(1, args.seeds + 1)) if not args.quick else [1]
    layouts = ["L5", "L7", "L13"]
    print(f"\n## noise SNR 20 dB: V {speeds}, M {masses}, f_n {fns}, seeds {seeds}, {layouts}")
    worst = {lay: [0.0, 0.0, 0.0, 0.0, 0] for lay in layouts}
    per_v = {(lay, V, fn): [0.0, 0.0, 0.0] for lay in layouts for V in speeds for fn in fns}
    all_v = {(lay, V): [] for lay in layouts for V in speeds}  # every outcome, for means
    for V in speeds:
        for M in masses:
            full = sim(carbody_mass_t=M, speed_mps=V, layout=UNION, yb=0.2)
            for fn in fns:
                for lay in layouts:
                    clean = subset(full, LAYOUTS[lay], fn)
                    for sd in seeds:
                        o = run_wim(w, add_noise(clean, 20.0, sd), "fda")
                        rec = worst[lay]
                        if not o.ok:
                            rec[4] += 1
                            continue
                        worst[lay] = [max(rec[0], o.wheel_err), max(rec[1], abs(o.mass_err)),
                                      max(rec[2], abs(o.cog_dx)), max(rec[3], abs(o.cog_dy)), rec[4]]
                        all_v[(lay, V)].append((o.wheel_err, abs(o.mass_err), abs(o.cog_dx),
                                                abs(o.cog_dy)))
                        pv = per_v[(lay, V, fn)]
                        per_v[(lay, V, fn)] = [max(pv[0], o.wheel_err), max(pv[1], abs(o.mass_err)),
                                               max(pv[2], abs(o.cog_dx))]
    print("  layout | max wheel err % | max mass err % | max |dx| mm | max |dy| mm | fails")
    for lay, r in worst.items():
        print(f"  {lay:>5}  | {pct(r[0])}          | {pct(r[1])}         | {1e3 * r[2]:8.2f}    |"
              f" {1e3 * r[3]:8.2f}    | {r[4]}")
    print("\n  per speed and f_n: max wheel err % / max mass err % / max |dx| mm")
    for lay in layouts:
        for V in speeds:
            cells = "  ".join(f"f_n={fn}: {pct(per_v[(lay, V, fn)][0])} /{pct(per_v[(lay, V, fn)][1])} /"
                              f"{1e3 * per_v[(lay, V, fn)][2]:5.1f}" for fn in fns)
            print(f"  {lay:>4} V={V:>2}: {cells}")
    print(f"\n  per layout and speed over M {masses}, f_n {fns}, {len(seeds)} seeds "
          f"({len(masses) * len(fns) * len(seeds)} passages): max / mean of the max wheel err %,"
          " of |mass err| %, of |dx| mm, of |dy| mm")
    for lay in layouts:
        for V in speeds:
            a = np.array(all_v[(lay, V)]) * np.array([100, 100, 1e3, 1e3])
            if not len(a):
                continue
            mx, mn = a.max(axis=0), a.mean(axis=0)
            print(f"  {lay:>4} V={V:>2}: wheel {mx[0]:5.2f} / {mn[0]:5.2f}   mass {mx[1]:5.3f} / "
                  f"{mn[1]:5.3f}   dx {mx[2]:5.1f} / {mn[2]:5.1f}   dy {mx[3]:4.2f} / {mn[3]:4.2f}")
    return worst


def section_speed(args) -> None:
    speeds = [10, 20, 30, 40, 50, 60, 70, 80] if not args.quick else [10, 40, 80]
    print("\n## speed sweep (M 50 t, L7, no low-pass): max wheel-load error %, true timing")
    print("   V  | dynamic smooth | quasi-static smooth | dynamic ore-low (vs static) | (vs mean dyn. load)")
    wd = WIM(method="dynamic", cache_dir=args.cache)
    wq = WIM(method="quasi_static", cache_dir=args.cache)
    for V in speeds:
        smooth = sim(carbody_mass_t=50, speed_mps=V, layout="L7")
        rough = sim(carbody_mass_t=50, speed_mps=V, layout="L7", irregularity="ore-low", seed=3)
        od = run_wim(wd, smooth, "truth")
        oq = run_wim(wq, smooth, "truth")
        orr = run_wim(wd, rough, "truth")
        # against the mean dynamic load over the instrumented zone
        r = wd.run(rough, {"fda": truth_fda(rough)})
        dyn = rough.truth["dynamic_wheel_loads_N"]
        D = np.array([dyn["left"]["mean"], dyn["right"]["mean"]], float)
        W = np.array([r.estimates["wheel_loads_N/left"], r.estimates["wheel_loads_N/right"]])
        e_dyn = float(np.max(np.abs(W / D - 1)))
        print(f"  {V:>3} | {pct(od.wheel_err)}         | {pct(oq.wheel_err)}              |"
              f" {pct(orr.wheel_err)}                      | {pct(e_dyn)}")


def section_timing(args) -> None:
    print("\n## timing (Manchester wagon, L5 = 3 sleepers x 2 rails, 2 kHz, f_n 20 Hz)")
    p = sim(carbody_mass_t=30, speed_mps=20, layout="L5", lowpass_hz=20.0)
    FDA.run_passage(p)
    with tempfile.TemporaryDirectory() as d:
        for method in ("quasi_static", "dynamic"):
            w = WIM(method=method, cache_dir=d)
            t0 = time.perf_counter()
            w.run(p, p.estimates)
            first = time.perf_counter() - t0
            ts = []
            for _ in range(30):
                t0 = time.perf_counter()
                w.run(p, p.estimates)
                ts.append(time.perf_counter() - t0)
            ts = np.array(ts) * 1e3
            print(f"  {method:>12}: first run (builds {w.cache.builds} basis/bases) {first * 1e3:7.1f} ms;"
                  f" cached solve min {ts.min():.1f} ms, median {np.median(ts):.1f} ms")
        w = WIM(method="dynamic", cache_dir=d)  # new process view: disk cache
        from railrec.analyzers.wim_basis import BasisCache

        w.provider = type(w.provider)(**{**w.provider.__dict__, "cache": BasisCache(d)})
        t0 = time.perf_counter()
        w.run(p, p.estimates)
        print(f"  dynamic, bases from the disk cache (new cache object): {1e3 * (time.perf_counter() - t0):.1f} ms")
        from railrec.analyzers.wim_basis import SensorGeometry, build_dynamic, build_quasi_static

        geoms = [SensorGeometry.from_sensor(s.sensor) for s in p.signals]
        t0 = time.perf_counter()
        build_quasi_static(geoms, {}, 1)
        tq = time.perf_counter() - t0
        t0 = time.perf_counter()
        build_dynamic(geoms, {}, 1, 20.0)
        tdn = time.perf_counter() - t0
        print(f"  basis build: quasi-static {tq * 1e3:.0f} ms; dynamic (one speed bucket, 2 rails) "
              f"{tdn * 1e3:.0f} ms; a passage needs 2 buckets")


def section_calibration(args) -> dict:
    from railrec.analyzers.wim_calibration import calibrate_passages, write_calibration

    site = {"pad_k": 1.25e8}
    print(f"\n## calibration: site track {site} (defaults 2.5e8), L7, f_n 20 Hz, FDA timing")
    mk = lambda **kw: sim(layout="L7", lowpass_hz=20.0, track=site, **kw)  # noqa: E731
    refs = [mk(carbody_mass_t=30, speed_mps=15), mk(carbody_mass_t=45, speed_mps=25, yb=0.3),
            mk(carbody_mass_t=20, speed_mps=35, xb=1.5)]
    tests = [mk(carbody_mass_t=25, speed_mps=12, yb=-0.2, seed=5),
             mk(carbody_mass_t=50, speed_mps=30, xb=2.0, seed=6),
             mk(carbody_mass_t=40, speed_mps=40, yb=0.4, seed=7)]
    for p in refs + tests:
        FDA.run_passage(p)
    w0 = WIM(cache_dir=args.cache)
    before = [run_wim(w0, p, "fda") for p in tests]
    t0 = time.perf_counter()
    cal = calibrate_passages(refs, [loads_of(p) for p in refs], wim_settings={"cache_dir": args.cache},
                             names=["ref1", "ref2", "ref3"])
    tc = time.perf_counter() - t0
    path = os.path.join(tempfile.mkdtemp(), "calib.toml")
    write_calibration(cal, path)
    w1 = WIM(cache_dir=args.cache, calibration=path)
    after = [run_wim(w1, p, "fda") for p in tests]
    print(f"  fitted track {cal.track} in {tc:.0f} s ({cal.fit['evaluations']} evaluations), gains "
          f"{ {k: round(v, 4) for k, v in cal.gains.items()} }")
    print("  test passage | uncalibrated wheel err % / mass err % / dy mm | calibrated")
    for i, (b, a) in enumerate(zip(before, after), start=1):
        print(f"  test{i}        | {pct(b.wheel_err)} / {pct(b.mass_err)} / {1e3 * b.cog_dy:6.2f}  |"
              f" {pct(a.wheel_err)} / {pct(a.mass_err)} / {1e3 * a.cog_dy:6.2f}")
    return {"before": max(b.wheel_err for b in before), "after": max(a.wheel_err for a in after)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a small subset of every campaign")
    ap.add_argument("--sections", default="grid,cog,noise,speed,timing,calibration")
    ap.add_argument("--seeds", type=int, default=3, help="noise seeds per passage (section noise)")
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "railrec-bench-wim-cache"),
                    help="basis cache directory")
    args = ap.parse_args(argv)
    w = WIM(cache_dir=args.cache)
    t0 = time.perf_counter()
    for name in args.sections.split(","):
        name = name.strip()
        if name == "grid":
            section_grid(args, w)
        elif name == "cog":
            section_cog(args, w)
        elif name == "noise":
            section_noise(args, w)
        elif name == "speed":
            section_speed(args)
        elif name == "timing":
            section_timing(args)
        elif name == "calibration":
            section_calibration(args)
        else:
            print(f"unknown section {name!r}", file=sys.stderr)
            return 2
        sys.stdout.flush()
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
