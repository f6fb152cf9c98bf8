"""Signal-health stage: false-alarm rate on healthy passages, cost per passage, and how often
each simulated fault names the faulty sensor (docs/health.md quotes the output).

    python bench/bench_health.py                 # false alarms (>= 500 passages) + cost
    python bench/bench_health.py --faults        # + named-sensor rate per fault kind and SNR
    python bench/bench_health.py --quick         # a small grid (smoke run)
    python bench/bench_health.py --false-alarms 3200 --cache /tmp/fa   # issue #15 target 2
    python bench/bench_health.py --compare OLD.py --cache /tmp/fa      # decisions identical?
    python bench/bench_health.py --breakdown     # skew/gain named per speed and SNR
    python bench/bench_health.py --cost-vs OLD.py   # cost of OLD's and this assess, alternately
    python bench/bench_health.py --rough --cache DIR   # rough track: gain false alarms, +-5 % named
    python bench/bench_health.py --spikes --cache DIR  # spikes named per SNR (robustness grid)
    python bench/bench_health.py --site 30 --cache DIR  # a site's history: evidence per sensor
    python bench/bench_health.py --site 30 --site-history 10,30 --site-spectra ore-high,smooth \
        --cache DIR --jobs 2          # learned on K passages of a site, tested on 30 others

Healthy grid: layouts L1 L3 L7 L13 x speeds 5 10 20 40 80 m/s x load cell / strain gauge /
FBG (+ the chapter-4 train on L7 at 2500 Hz), each noise-free and with white noise at 20 and
8 dB (4 noise seeds each). A false alarm is a passage whose health is not clean (any sensor
repaired, excluded or given a reason). Cost: ``assess`` of a 6-sensor passage (L7, 1 kHz,
20 m/s: 6 x ~2000 samples), median of repeated calls; quote it with the load average.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np


def _load() -> str:
    return "load average %.2f, %.2f, %.2f" % os.getloadavg()


def healthy_grid(quick: bool):
    lays = ("L1", "L7") if quick else ("L1", "L3", "L7", "L13")
    speeds = (5.0, 80.0) if quick else (5.0, 10.0, 20.0, 40.0, 80.0)
    kinds = ("load_cell",) if quick else ("load_cell", "strain_gauge", "fbg")
    cases = [dict(layout=lay, speed_mps=v, kind=k) for lay in lays for v in speeds for k in kinds]
    if not quick:
        cases += [dict(train="chapter4", layout="L7", speed_mps=v, fs=2500.0) for v in (10.0, 30.0)]
        cases += [dict(layout="L3", speed_mps=15.0, acceleration_mps2=-0.8)]
    return cases


VEHICLES = ("manchester", "locomotive_bbb", "wagon_2axle", "wagon_4axle")
KINDS = ("load_cell", "strain_gauge", "fbg")


def false_alarm_grid(n_bases: int, seed: int = 2026):
    """``n_bases`` healthy noise-free scenarios drawn over the whole envelope: layouts L1-L16,
    speeds 5-80 m/s (log-uniform), the three sensor kinds, the four catalogue vehicles and the
    chapter-4 train, constant speed, braking/accelerating and stop-and-go profiles, 1 kHz and
    2.5 kHz (deterministic: the same list for the same arguments)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_bases):
        c: dict = dict(layout=f"L{1 + i % 16}", kind=KINDS[i % 3],
                       speed_mps=float(np.exp(rng.uniform(np.log(5.0), np.log(80.0)))))
        if i % 7 == 3:
            c["train"] = "chapter4"
        else:
            c["vehicle"] = VEHICLES[int(rng.integers(len(VEHICLES)))]
        if rng.random() < 0.2:
            c["fs"] = 2500.0
        u = rng.random()
        if u < 0.12:   # braking (must leave the record: v >= 15 m/s)
            c["speed_mps"] = float(rng.uniform(15.0, 40.0))
            c["acceleration_mps2"] = -float(rng.uniform(0.3, 1.0))
        elif u < 0.2:  # accelerating
            c["acceleration_mps2"] = float(rng.uniform(0.3, 1.0))
        elif u < 0.28:  # stop-and-go (a 5 s stop over the site)
            c["speed_mps"] = float(rng.uniform(10.0, 20.0))
            c["profile"] = "stop-and-go:dwell=5"
        out.append(c)
    return out


def _cached_bases(cases, cache: str | None, seed0: int = 500, prefix: str = "base"):
    """(case, noise-free passage) per case; simulated once, kept as .npz in ``cache``."""
    from railrec.errors import RailrecError
    from railrec.npzpassage import load_npz, save_npz
    from railrec.simulate.scenario import simulate

    out, failed = [], []
    for i, c in enumerate(cases):
        path = os.path.join(cache, f"{prefix}{i:04d}.npz") if cache else None
        if path and os.path.exists(path):
            out.append((c, load_npz(path)))
            continue
        try:
            p = simulate(seed=seed0 + i, **c)
        except RailrecError as err:
            failed.append((c, str(err)[:80]))
            continue
        if path:
            os.makedirs(cache, exist_ok=True)
            save_npz(p, path)
        out.append((c, p))
    return out, failed


def _variants(p0, k: int, i: int):
    """The noise-free passage and ``k`` noisy copies at SNR 8-20 dB (uniform, seeded)."""
    from railrec.simulate.scenario import add_noise

    rng = np.random.default_rng(10_000 + i)
    snrs = rng.uniform(8.0, 20.0, k)
    return [(None, p0)] + [(float(s), add_noise(p0, float(s), 20_000 + 100 * i + j))
                           for j, s in enumerate(snrs)]


#: per passage of the false-alarm grid: the noise-free record and this many noisy copies
FA_NOISY = 15

#: the faults of railrec.simulate.faults used to compare two implementations (every kind,
#: defaults and the variants the tests use)
COMPARE_FAULTS = ("dead:{s}", "dead:{s}:mode=noise", "clip:{s}:0.6", "clip:{s}:0.3",
                  "spikes:{s}", "spikes:{s}:rate=40", "hum:{s}", "hum:{s}:snr=0,freq=60",
                  "hum:{s}:snr=10", "drift:{s}", "drift:{s}:0.05", "gain:{s}:5", "gain:{s}:-5",
                  "gain:{s}:2", "gap:{s}", "gap:{s}:ms=80", "skew:{s}:2", "skew:{s}:0.5")


def _decisions(h) -> dict:
    return {i: (x.use, tuple(x.reasons), tuple(sorted(x.evidence.items())))
            for i, x in h.sensors.items()}


def run_false_alarms(args) -> None:
    """Issue #15 target 2: no healthy passage marked worse than ``ok`` (<= 0.1 %)."""
    from railrec.health import assess

    n_bases = max(1, math.ceil(args.false_alarms / (FA_NOISY + 1)))
    t0, c0 = time.perf_counter(), time.process_time()
    bases, failed = _cached_bases(false_alarm_grid(n_bases, args.grid_seed), args.cache)
    print(f"{len(bases)} noise-free scenarios ({len(failed)} not simulable: {failed[:3]}) "
          f"in {time.perf_counter() - t0:.0f} s; {_load()}")
    total = alarms = 0
    by: dict = {}
    examples = []
    for i, (c, p0) in enumerate(bases):
        for snr, p in _variants(p0, FA_NOISY, i):
            h = assess(p)
            total += 1
            bad = not h.clean
            alarms += bad
            key = ("chapter4" if c.get("train") else c["vehicle"],
                   "stop-and-go" if c.get("profile") else
                   "braking" if c.get("acceleration_mps2", 0) < 0 else
                   "accelerating" if c.get("acceleration_mps2", 0) > 0 else "constant")
            a, t = by.get(key, (0, 0))
            by[key] = (a + bad, t + 1)
            if bad and len(examples) < 20:
                examples.append((c, snr, {i: (x.use, x.reasons, x.evidence)
                                          for i, x in h.sensors.items() if x.reasons}))
    upper = 1 - 0.05 ** (1 / total)
    print(f"false alarms: {alarms} of {total} healthy passages "
          f"({100 * alarms / total:.3f} %; target <= 0.1 %); one-sided 95 % upper bound "
          f"with 0 alarms in {total}: {100 * upper:.3f} %")
    for k in sorted(by):
        print(f"  {k[0]:<15} {k[1]:<13} {by[k][0]:>3} of {by[k][1]}")
    print(f"  layouts L1-L16, speeds {min(c['speed_mps'] for c, _ in bases):.1f}-"
          f"{max(c['speed_mps'] for c, _ in bases):.1f} m/s, SNR 8-20 dB + noise-free; "
          f"{time.process_time() - c0:.0f} s CPU, {time.perf_counter() - t0:.0f} s wall; "
          f"{_load()}")
    for e in examples:
        print("  alarm:", e)


def run_compare(args) -> None:
    """Decisions (use, reasons, evidence) and repaired samples of ``railrec.health`` against
    another implementation (a copy of an older health.py) on the false-alarm grid and on every
    fault of COMPARE_FAULTS: the speed-ups must not change a decision."""
    import importlib.util
    import sys

    from railrec import health as new
    from railrec.simulate.faults import apply_faults

    def load(path: str, name: str):
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
        return mod

    old = load(args.compare, "_health_old")
    if args.against:
        new = load(args.against, "_health_new")
    n_bases = max(1, math.ceil(args.false_alarms / (FA_NOISY + 1))) if args.false_alarms else 200
    bases, _ = _cached_bases(false_alarm_grid(n_bases), args.cache)
    total = same = 0
    t_old = t_new = 0.0
    diffs = []
    for i, (c, p0) in enumerate(bases):
        vs = _variants(p0, 3, i)
        ids = [s.id for s in p0.signals]
        for fi, f in enumerate(COMPARE_FAULTS):
            snr = 8.0 + 12.0 * ((i + fi) % 5) / 4
            p = apply_faults(vs[1 + fi % 3][1], [f.format(s=ids[(i + fi) % len(ids)])],
                             seed=fi)
            vs.append((snr, p))
        for snr, p in vs:
            t = time.perf_counter()
            ho = old.assess(p)
            t_old += time.perf_counter() - t
            t = time.perf_counter()
            hn = new.assess(p)
            t_new += time.perf_counter() - t
            total += 1
            ok = _decisions(ho) == _decisions(hn) and set(ho.repaired) == set(hn.repaired) \
                and all(np.array_equal(ho.repaired[k], hn.repaired[k]) for k in ho.repaired)
            same += ok
            if not ok and len(diffs) < 10:
                diffs.append((c, snr, _decisions(ho), _decisions(hn)))
    print(f"compare {args.against or 'railrec.health'} with {args.compare}: {same} of {total} passages identical (use, reasons, "
          f"evidence, repaired samples); {len(bases)} scenarios x (noise-free + 3 noisy + "
          f"{len(COMPARE_FAULTS)} faults); assess total {t_old:.1f} s old, {t_new:.1f} s new; "
          f"{_load()}")
    for d in diffs:
        print("  differs:", d)


def run_cost_vs(args) -> None:
    """Cost of ``assess`` (6 sensors, L7 20 m/s 20 dB, as the default run) of another
    implementation (``--cost-vs OLD.py``) and of ``railrec.health`` (or ``--against``), called
    alternately in one process: blocks of 20 calls each, wall time per call and CPU time per
    block; medians and minima of both, with the load average."""
    import importlib.util
    import sys

    from railrec import health as new
    from railrec.simulate.scenario import add_noise, simulate

    def load(path: str, name: str):
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
        return mod

    old = load(args.cost_vs, "_health_old")
    if args.against:
        new = load(args.against, "_health_new")
    p6 = add_noise(simulate(seed=7, layout="L7", speed_mps=20.0), 20.0, 1)
    n = len(p6.signals[0].samples)
    for _ in range(30):
        old.assess(p6)
        new.assess(p6)
    wall: dict = {"old": [], "new": []}
    cpu: dict = {"old": [], "new": []}
    print(f"start: {_load()}")
    for _ in range(args.blocks):
        for name, mod in (("old", old), ("new", new)):
            c0 = time.process_time()
            for _ in range(20):
                t = time.perf_counter()
                mod.assess(p6)
                wall[name].append(time.perf_counter() - t)
            cpu[name].append((time.process_time() - c0) / 20)
    for name, path in (("old", args.cost_vs), ("new", args.against or "railrec.health")):
        w, c = wall[name], cpu[name]
        print(f"{name} {path}: assess of {len(p6.signals)} sensors x {n} samples: wall median "
              f"{1e3 * statistics.median(w):.3f} ms, min {1e3 * min(w):.3f} ms; CPU per call "
              f"(blocks of 20) median {1e3 * statistics.median(c):.3f} ms, "
              f"min {1e3 * min(c):.3f} ms ({len(w)} calls)")
    med = {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in wall}
    print(f"new / old: wall median {med['new'][0] / med['old'][0]:.3f}, "
          f"CPU median {med['new'][1] / med['old'][1]:.3f}; {_load()}")
    from railrec.simulate.faults import apply_faults

    pf = apply_faults(p6, ["hum:s65l", "spikes:s62r"], seed=1)
    tf: dict = {"old": [], "new": []}
    for _ in range(max(args.blocks // 5, 1)):
        for name, mod in (("old", old), ("new", new)):
            for _ in range(5):
                t = time.perf_counter()
                mod.assess(pf)
                tf[name].append(time.perf_counter() - t)
    print("with a hum and a spiky sensor (detect + repair): wall median "
          + ", ".join(f"{k} {1e3 * statistics.median(v):.2f} ms (min {1e3 * min(v):.2f})"
                      for k, v in tf.items()) + f"; end: {_load()}")


def run_breakdown(args, health=None) -> None:
    """Issue #15 target 3: 2 ms skew and +-5 % gain on the layout's first sensor (as the
    robustness campaign: Manchester wagon 30 t, L3/L7/L13), named per speed and SNR, with the
    information limit of each cell from the healthy twins: the noise sigma of the statistic the
    test uses (skew: the left/right lag's sigma; gain: the sd ratio's sigma) and the fault in
    those sigmas. Named = the sensor excluded; flagged = given the reason but kept."""
    from collections import defaultdict

    from railrec.simulate.faults import apply_faults
    from railrec.simulate.scenario import add_noise

    if health is None:
        from railrec import health
    speeds = (5.0, 10.0, 20.0, 40.0, 60.0, 80.0)
    snrs = (8.0, 12.0, 16.0, 20.0)
    lays = ("L3", "L7", "L13")
    cases = [dict(layout=lay, speed_mps=v, carbody_mass_t=30.0) for lay in lays for v in speeds]
    bases, _ = _cached_bases(cases, args.cache, seed0=700, prefix="robust")
    faults = ("skew:{s}:2", "gain:{s}:5", "gain:{s}:-5")
    probe = health.HealthConfig(skew_s=0.0, skew_k=0.0)   # every pair's lag as evidence
    cnt: dict = defaultdict(lambda: [0, 0, 0, 0])          # named, flagged, runs, other blamed
    lim: dict = defaultdict(list)
    for c, p0 in bases:
        big = c["layout"] != "L3"
        for snr in snrs:
            for k in range(args.seeds):
                p = add_noise(p0, snr, 3000 + k)
                sid = p.signals[0].id
                hp = health.assess(p, probe)
                ev = hp.sensors[sid].evidence
                if "skew_sigma_s" in ev:
                    lim[("skew", big, c["speed_mps"], snr)].append(2e-3 / ev["skew_sigma_s"])
                gs = _gain_sigma(p, 0)
                if gs is not None:
                    lim[("gain", big, c["speed_mps"], snr)].append(0.05 / gs)
                for fi, f in enumerate(faults):
                    h = health.assess(apply_faults(p, [f.format(s=sid)], seed=fi))
                    x = cnt[(f.split(":")[0] + ":" + f.split(":")[2], big, c["speed_mps"], snr)]
                    x[0] += h.sensors[sid].use == "excluded"
                    x[1] += h.sensors[sid].use != "excluded" and bool(h.sensors[sid].reasons)
                    x[2] += 1
                    x[3] += any(y.reasons for i, y in h.sensors.items() if i != sid)
    print(f"named (excluded) / flagged (reason, kept) of runs, first sensor, {args.seeds} noise "
          f"seeds per cell; 'fault/sigma': the fault over the noise sigma of the test's "
          f"statistic on the healthy twin (median); {_load()}")
    for fault in ("skew:2", "gain:5", "gain:-5"):
        kind = fault.split(":")[0]
        for big in (False, True):
            print(f"  {fault} on {'L7/L13 (3/5 sleepers)' if big else 'L3 (2 sleepers)'}:")
            print("    speed  " + "".join(f"{s:>4.0f} dB: named flagged fault/sigma" for s in snrs))
            for v in speeds:
                row = f"    {v:>5.0f}  "
                for snr in snrs:
                    x = cnt[(fault, big, v, snr)]
                    ls = lim.get((kind, big, v, snr))
                    q = f"{statistics.median(ls):.1f}" if ls else "-"
                    row += f"   {x[0]:>3}/{x[2]:<3} {x[1]:>3} {q:>10}  "
                print(row)
    tot = defaultdict(lambda: [0, 0, 0, 0])
    for (f, big, v, snr), x in cnt.items():
        for key in ((f, "all"), (f, snr)):
            for i in range(4):
                tot[key][i] += x[i]
    for f in ("skew:2", "gain:5", "gain:-5"):
        print(f"  {f}: named {tot[(f, 'all')][0]}/{tot[(f, 'all')][2]}, flagged (kept) "
              f"{tot[(f, 'all')][1]}, other sensor blamed {tot[(f, 'all')][3]}; by SNR: "
              + ", ".join(f"{s:.0f} dB {tot[(f, s)][0]}/{tot[(f, s)][2]}" for s in snrs))
    print(f"  {_load()}")


def _gain_sigma(p, r: int) -> float | None:
    """Noise sigma of sensor ``r``'s sd ratio to its same-rail neighbours (as the gain test
    computes it: both sigmas of the smoothed sd, sigma / (sd sqrt(n)))."""
    from railrec.health import DEFAULT, _edge_medians, _noise_sigma, _smooth

    X = np.stack([s.samples for s in p.signals])
    m, n = X.shape
    fs = p.signals[0].fs
    e = max(int(DEFAULT.edge * n), 8)
    b0, b1 = _edge_medians(X, e)
    S = _smooth(X - (0.5 * (b0 + b1))[:, None], max(int(round(DEFAULT.smooth_s * fs)), 1))
    sd = S.std(axis=1)
    sal = _noise_sigma(X) / np.maximum(sd, 1e-300) / math.sqrt(n)
    rail = p.signals[r].sensor.rail
    same = [j for j in range(m) if j != r and p.signals[j].sensor.rail == rail]
    pool = same if len(same) >= 2 else [j for j in range(m) if j != r]
    if len(pool) < 2:
        return None
    return float(math.hypot(sal[r], statistics.median(sal[pool].tolist())))


ROUGH_FAULTS = ("gain:{s}:5", "gain:{s}:-5")


def rough_grid(seeds: int = 2):
    """Healthy rough-track scenarios (issue #15): Manchester wagon 30 t on L7/L13/L16 x 10, 20,
    40 m/s x ore-high/ore-low irregularity x ``seeds`` irregularity seeds."""
    return [dict(layout=lay, speed_mps=v, carbody_mass_t=30.0, irregularity=irr)
            for lay in ("L7", "L13", "L16") for v in (10.0, 20.0, 40.0)
            for irr in ("ore-high", "ore-low") for _ in range(seeds)]


def rough_wide_grid(seeds: int = 4):
    """A larger, fresh rough-track sample (health 1.4.0; never used to tune): Manchester wagon
    30 t on L7/L8/L13/L16 x 10, 20, 30, 40, 60 m/s x ore-high/ore-low x ``seeds`` irregularity
    seeds (simulated with seeds 5000 + i, cache prefix ``wide``)."""
    return [dict(layout=lay, speed_mps=v, carbody_mass_t=30.0, irregularity=irr)
            for lay in ("L7", "L8", "L13", "L16") for v in (10.0, 20.0, 30.0, 40.0, 60.0)
            for irr in ("ore-high", "ore-low") for _ in range(seeds)]


def run_rough(args, mods=None) -> None:
    """Rough track: healthy passages (8 and 20 dB) with a sensor excluded as gain_mismatch or
    not clean at all (by reason), and +-5 % gain on the first sensor named, of each health
    implementation (``--compare OLD.py``: the old one beside ``railrec.health``)."""
    from collections import Counter

    from railrec.simulate.faults import apply_faults
    from railrec.simulate.scenario import add_noise

    if mods is None:
        from railrec import health

        mods = {"railrec.health": health}
    if args.rough_wide:
        bases, failed = _cached_bases(rough_wide_grid(args.rough_wide), args.cache, seed0=5000,
                                      prefix=f"wide{args.rough_wide}_")
    else:
        bases, failed = _cached_bases(rough_grid(args.rough_seeds), args.cache, seed0=900,
                                      prefix="rough")
    print(f"{len(bases)} rough-track scenarios ({len(failed)} not simulable); {_load()}")
    for name, mod in mods.items():
        gain_x = skew_x = not_clean = total = 0
        by_reason: Counter = Counter()
        named: Counter = Counter()
        runs: Counter = Counter()
        examples = []
        for i, (c, p0) in enumerate(bases):
            for snr in (8.0, 20.0):
                p = add_noise(p0, snr, 4000 + i)
                h = mod.assess(p)
                total += 1
                reasons = {r for x in h.sensors.values() for r in x.reasons}
                not_clean += not h.clean
                by_reason.update(reasons)
                skew_x += any("timing_skew" in x.reasons and x.use == "excluded"
                              for x in h.sensors.values())
                if any("gain_mismatch" in x.reasons for x in h.sensors.values()):
                    gain_x += 1
                    if len(examples) < 6:
                        examples.append((c["layout"], c["speed_mps"], c["irregularity"], snr,
                                         {k: x.evidence for k, x in h.sensors.items()
                                          if "gain_mismatch" in x.reasons}))
                sid = p.signals[0].id
                for fi, f in enumerate(ROUGH_FAULTS):
                    hf = mod.assess(apply_faults(p, [f.format(s=sid)], seed=1))
                    runs[(f, snr)] += 1
                    named[(f, snr)] += hf.sensors[sid].use == "excluded"
        print(f"{name}: healthy rough passages with a gain_mismatch exclusion: {gain_x} of "
              f"{total}; with a timing_skew exclusion: {skew_x}; not clean: {not_clean} "
              f"(passages per reason: {dict(sorted(by_reason.items()))})")
        print(f"  gain on the first sensor named (excluded): "
              + ", ".join(f"{f.split(':')[2]} % {snr:.0f} dB {named[(f, snr)]}/{runs[(f, snr)]}"
                          for f in ROUGH_FAULTS for snr in (8.0, 20.0)))
        for e in examples:
            print("  gain alarm:", e)
    print(f"  {_load()}")


def run_spikes(args, mods=None) -> None:
    """Spikes (rate 10/s and 50/s, 1-3 samples of 1 x peak) on the first sensor of the
    robustness grid (L3/L7/L13 x 6 speeds x 8/20 dB x ``--seeds`` noise seeds): named (reason
    ``spikes`` on the faulty sensor), another sensor blamed, healthy twins not clean."""
    from collections import Counter

    from railrec.simulate.faults import apply_faults
    from railrec.simulate.scenario import add_noise

    if mods is None:
        from railrec import health

        mods = {"railrec.health": health}
    cases = [dict(layout=lay, speed_mps=v, carbody_mass_t=30.0) for lay in ("L3", "L7", "L13")
             for v in (5.0, 10.0, 20.0, 40.0, 60.0, 80.0)]
    bases, _ = _cached_bases(cases, args.cache, seed0=700, prefix="robust")
    faults = ("spikes:{s}:10", "spikes:{s}:50")
    for name, mod in mods.items():
        named, runs, other, healthy = Counter(), Counter(), Counter(), Counter()
        for c, p0 in bases:
            for snr in (8.0, 20.0):
                for k in range(args.seeds):
                    p = add_noise(p0, snr, 3000 + k)
                    healthy[snr] += not mod.assess(p).clean
                    sid = p.signals[0].id
                    for f in faults:
                        h = mod.assess(apply_faults(p, [f.format(s=sid)], seed=11 + k))
                        runs[(f, snr)] += 1
                        named[(f, snr)] += "spikes" in h.sensors[sid].reasons
                        other[(f, snr)] += any(x.reasons for i, x in h.sensors.items()
                                               if i != sid)
        print(f"{name}: spikes named " + ", ".join(
            f"{f.split(':')[2]}/s {snr:.0f} dB {named[(f, snr)]}/{runs[(f, snr)]} "
            f"(other blamed {other[(f, snr)]})" for f in faults for snr in (8.0, 20.0))
            + f"; healthy twins not clean: 8 dB {healthy[8.0]}, 20 dB {healthy[20.0]} of "
            f"{len(bases) * args.seeds} each")
    print(f"  {_load()}")


def run_low_snr(args, mods) -> None:
    """SNR 4 dB (outside the issue #15 grid; the thesis-ch3 crossing-time campaign's low SNR):
    healthy Manchester passages on L7/L13/L16 x 2 and 10 m/s x car-body 10-50 t, ``--seeds``
    noise seeds each: passages with a sensor excluded as ``timing_skew``, with the reason kept,
    and not clean at all, per health implementation (``--compare OLD.py`` beside this one)."""
    from collections import Counter

    from railrec.simulate.scenario import add_noise

    cases = [dict(layout=lay, speed_mps=v, carbody_mass_t=mt) for v in (2.0, 10.0)
             for lay in ("L7", "L13", "L16") for mt in (10.0, 20.0, 30.0, 40.0, 50.0)]
    bases, _ = _cached_bases(cases, args.cache, seed0=1300, prefix="snr4_")
    print(f"{len(bases)} noise-free scenarios; {_load()}")
    for name, mod in mods.items():
        cnt: Counter = Counter()
        for i, (c, p0) in enumerate(bases):
            for k in range(args.seeds):
                h = mod.assess(add_noise(p0, 4.0, 6000 + 100 * i + k))
                v = c["speed_mps"]
                cnt[("runs", v)] += 1
                cnt[("excluded", v)] += any(x.use == "excluded" and "timing_skew" in x.reasons
                                            for x in h.sensors.values())
                cnt[("kept", v)] += any(x.use == "used" and "timing_skew" in x.reasons
                                        for x in h.sensors.values())
                cnt[("not clean", v)] += not h.clean
        print(f"{name}: SNR 4 dB healthy passages, " + "; ".join(
            f"{v:g} m/s: timing_skew excluded {cnt[('excluded', v)]}, kept with the reason "
            f"{cnt[('kept', v)]}, not clean {cnt[('not clean', v)]} of {cnt[('runs', v)]}"
            for v in (2.0, 10.0)))
    print(f"  {_load()}")


def run_flats(args, mods) -> None:
    """Wheel flats (healthy sensors, bench_impact.py's simulation: every sleeper 56-72 on both
    rails, a flat of 30 or 100 mm on axle 2 or 3 hitting the rail near sleeper 64, each layout
    L1-L16 cut from it, 20 dB): passages with a sensor given ``spikes`` (the impact repaired
    as interference) or ``timing_skew``, and not clean, per health implementation."""
    import sys
    from collections import Counter

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import bench_impact as bi
    from railrec.npzpassage import load_npz, save_npz

    cases = [(flat, v, irr, seed) for flat in (30, 100) for v in (10.0, 20.0, 40.0)
             for irr in (None, "ore-high") for seed in range(args.flat_seeds)]
    lays = [f"L{i}" for i in range(1, 17)]
    sims = []
    for flat, v, irr, seed in cases:
        path = os.path.join(args.cache, f"flat{flat}_{v:g}_{irr}_{seed}.npz") if args.cache \
            else None
        if path and os.path.exists(path):
            sims.append(((flat, v, irr, seed), load_npz(path)))
            continue
        p, _ = bi.simulate_case(flat, v, irr, seed)
        if path:
            os.makedirs(args.cache, exist_ok=True)
            save_npz(p, path)
        sims.append(((flat, v, irr, seed), p))
    print(f"{len(sims)} flat simulations x {len(lays)} layouts at 20 dB; {_load()}")
    for name, mod in mods.items():
        cnt: Counter = Counter()
        for (flat, v, irr, seed), p in sims:
            for li, lay in enumerate(lays):
                h = mod.assess(bi.layout_passage(p, lay, 20.0, seed * 100 + li))
                key = "L8" if lay == "L8" else "other"
                cnt[("runs", key)] += 1
                cnt[("spikes", key)] += any("spikes" in x.reasons for x in h.sensors.values())
                cnt[("skew", key)] += any("timing_skew" in x.reasons for x in h.sensors.values())
                cnt[("skew_x", key)] += any("timing_skew" in x.reasons and x.use == "excluded"
                                            for x in h.sensors.values())
                cnt[("not clean", key)] += not h.clean
        print(f"{name}: " + "; ".join(
            f"{key}: spikes {cnt[('spikes', key)]}, timing_skew {cnt[('skew', key)]} "
            f"(excluded {cnt[('skew_x', key)]}), not clean {cnt[('not clean', key)]} of "
            f"{cnt[('runs', key)]}" for key in ("L8", "other")))
    print(f"  {_load()}")


# ================================================================== a site's history (rough10)
#: vehicles of a site's passages (cycled): the catalogue's four and the Manchester wagon at 30 t
SITE_VEHICLES = (dict(vehicle="manchester", carbody_mass_t=30.0), dict(vehicle="manchester"),
                 dict(vehicle="locomotive_bbb"), dict(vehicle="wagon_2axle"),
                 dict(vehicle="wagon_4axle"))
SITE_LAYOUTS = ("L7", "L8", "L13", "L16")


def site_irregularity(spectrum: str, site_seed: int):
    """One fixed rail-top profile of a site (station coordinates -150..250 m): every passage of
    the site runs over the same irregularity."""
    from railrec.simulate.irregularity import track_irregularity

    if spectrum == "smooth":
        return None
    return track_irregularity(-150.0, 250.0, spectrum, seed=np.random.default_rng([site_seed, 7]))


def site_cases(layout: str, spectrum: str, site_seed: int, n: int):
    """``n`` passages of one site: vehicles cycled through SITE_VEHICLES, speeds uniform
    10-60 m/s (seeded by the site)."""
    rng = np.random.default_rng([site_seed, 11])
    return [dict(layout=layout, speed_mps=float(rng.uniform(10.0, 60.0)),
                 **SITE_VEHICLES[k % len(SITE_VEHICLES)]) for k in range(n)]


def _site_sim(job):
    """(cache path, case, spectrum, site seed, simulation seed): simulate once, save .npz."""
    path, c, spectrum, site_seed, seed = job
    if os.path.exists(path):
        return path
    from railrec.npzpassage import save_npz
    from railrec.simulate.scenario import simulate

    irr = site_irregularity(spectrum, site_seed)
    p = simulate(seed=seed, irregularity=irr, **c)
    tmp = path + ".tmp.npz"
    save_npz(p, tmp)
    os.replace(tmp, path)
    return path


def site_passages(layout: str, spectrum: str, site_seed: int, n: int, cache: str, jobs: int = 1):
    """The noise-free passages of a site (simulated once, cached)."""
    from railrec.npzpassage import load_npz

    os.makedirs(cache, exist_ok=True)
    cases = site_cases(layout, spectrum, site_seed, n)
    todo = [(os.path.join(cache, f"site_{layout}_{spectrum}_{site_seed}_{k:03d}.npz"), c,
             spectrum, site_seed, 70_000 + 1000 * (site_seed % 50) + k)
            for k, c in enumerate(cases)]
    if jobs > 1 and any(not os.path.exists(t[0]) for t in todo):
        import multiprocessing as mp

        with mp.get_context("fork").Pool(jobs, initializer=os.nice, initargs=(5,)) as pool:
            list(pool.imap_unordered(_site_sim, todo))
    return [(c, load_npz(_site_sim(t))) for c, t in zip(cases, todo)]


#: (SNR dB, noise seed offset) of each noise-free passage's noisy copies
SITE_NOISE = ((8.0, 0), (20.0, 0), (8.0, 1), (20.0, 1))


def site_records(layout, spectrum, site_seed, n, cache, jobs=1, faults=(), health=None):
    """Per noisy passage of a site: its case, SNR and ``{label: (Health, site_evidence)}`` for
    the healthy passage and each fault of ``faults`` (labels)."""
    from railrec.simulate.faults import apply_faults
    from railrec.simulate.scenario import add_noise

    if health is None:
        from railrec import health
    out = []
    for k, (c, p0) in enumerate(site_passages(layout, spectrum, site_seed, n, cache, jobs)):
        for snr, s_off in SITE_NOISE:
            p = add_noise(p0, snr, 90_000 + 10 * k + s_off + 1000 * (site_seed % 50))
            rec = {}
            for label in ("healthy",) + tuple(faults):
                q = p if label == "healthy" else apply_faults(
                    p, [label.format(s=p.signals[1].id)], seed=k)
                h = health.assess(q, evidence=True)
                rec[label] = (h, h.site_evidence)
            out.append(dict(case=c, snr=snr, k=k, rec=rec))
    return out


def _rscale(x) -> float:
    x = np.asarray(x, float)
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if len(x) else float("nan")


def run_site_study(args) -> None:
    """Step 1 of rough10: per sensor of a site, the gain and skew evidence across passages
    (speed, vehicle, noise) and what a +-5 % gain / 2 ms skew on sensor 2 adds to it."""
    faults = ("gain:{s}:5", "gain:{s}:-5", "skew:{s}:2")
    print(f"site study: {args.site} passages per site x {len(SITE_NOISE)} noisy copies; {_load()}")
    for spectrum in args.site_spectra.split(","):
        for layout in args.site_layouts.split(","):
            t0 = time.perf_counter()
            recs = site_records(layout, spectrum, args.site_seed, args.site, args.cache,
                                args.jobs, faults)
            ids = list(recs[0]["rec"]["healthy"][1])
            fid = ids[1]
            print(f"\n### {layout} {spectrum} (site seed {args.site_seed}): {len(recs)} passages, "
                  f"speeds {min(r['case']['speed_mps'] for r in recs):.0f}-"
                  f"{max(r['case']['speed_mps'] for r in recs):.0f} m/s, "
                  f"not clean (healthy) {sum(not r['rec']['healthy'][0].clean for r in recs)}; "
                  f"{time.perf_counter() - t0:.0f} s; {_load()}")
            print("| sensor | stat | median | scatter (1.48 MAD) | noise 8 / 20 dB | beyond noise "
                  "| slope per 10 m/s | vehicle medians (range) | +5 % | −5 % | skew 2 ms |")
            print("|---|---|---|---|---|---|---|---|---|---|---|")
            for sid in ids:
                for stat, noise, scale in (("gain_ratio", "gain_noise", 100.0),
                                           ("pair_ratio", "pair_noise", 100.0),
                                           ("skew_s", "skew_noise_s", 1e3),
                                           ("line_resid_s", None, 1e3)):
                    rows = [(r, r["rec"]["healthy"][1].get(sid, {})) for r in recs]
                    rows = [(r, e) for r, e in rows if stat in e]
                    if len(rows) < 4:
                        continue
                    x = np.array([e[stat] for _, e in rows]) * scale
                    if stat.endswith("ratio"):
                        x = x - 100.0
                    v = np.array([r["case"]["speed_mps"] for r, _ in rows])
                    nz = {snr: np.median([e[noise] * scale for r, e in rows if r["snr"] == snr])
                          if noise else float("nan") for snr in (8.0, 20.0)}
                    sc = _rscale(x)
                    # scatter beyond noise: total variance less the mean noise variance
                    nv = np.mean([e[noise] ** 2 for _, e in rows]) * scale ** 2 if noise else 0
                    beyond = math.sqrt(max(float(np.var(x)) - nv, 0.0))
                    slope = float(np.polyfit(v, x, 1)[0]) * 10.0
                    veh = [np.median(g) for g in
                           ([xx for (r, _), xx in zip(rows, x)
                             if r["k"] % len(SITE_VEHICLES) == kv]
                            for kv in range(len(SITE_VEHICLES))) if g]
                    offs = []
                    for f in faults:
                        d = [r["rec"][f][1].get(sid, {}).get(stat) for r, _ in rows]
                        d = [(dd * scale - (100.0 if stat.endswith("ratio") else 0.0)) - xx
                             for dd, xx in zip(d, x) if dd is not None]
                        offs.append(f"{np.median(d):+.2f} ± {_rscale(d):.2f}" if d else "–")
                    unit = "%" if stat.endswith("ratio") else "ms"
                    print(f"| {sid}{' (faulty)' if sid == fid else ''} | {stat} {unit} | "
                          f"{np.median(x):+.2f} | {sc:.2f} | {nz[8.0]:.2f} / {nz[20.0]:.2f} | "
                          f"{beyond:.2f} | {slope:+.2f} | {min(veh):+.2f}..{max(veh):+.2f} | "
                          + " | ".join(offs) + " |")
            print(f"  {_load()}")


def run_site_history(args) -> None:
    """Step 3 of rough10: the site history learned on K earlier passages of a site (one noisy
    copy each, 8 / 20 dB alternating) and tested on 30 other passages x 4 noisy copies:
    healthy passages not clean, +-5 % gain and 2 ms skew on sensor 2 named, without and with
    the history; and the history learned with the fault already there (from the first passage)."""
    from collections import Counter

    from railrec import health
    from railrec.simulate.faults import apply_faults
    from railrec.simulate.scenario import add_noise
    from railrec.site_health import SiteHistory

    faults = ("gain:{s}:5", "gain:{s}:-5", "skew:{s}:2")
    ks = [int(k) for k in args.site_history.split(",")]
    n_learn = max(ks)
    print(f"site history: learn on K = {ks} passages, test on passages {n_learn}.."
          f"{n_learn + args.site - 1} x {len(SITE_NOISE)} noisy copies; {_load()}")
    tot: Counter = Counter()
    for spectrum in args.site_spectra.split(","):
        for layout in args.site_layouts.split(","):
            t0 = time.perf_counter()
            ps = site_passages(layout, spectrum, args.site_seed, n_learn + args.site, args.cache,
                               args.jobs)
            sid = ps[0][1].signals[1].id

            def noisy(k, snr, off):
                return add_noise(ps[k][1], snr, 90_000 + 10 * k + off + 1000 * (args.site_seed % 50))

            learn = [noisy(k, (20.0, 8.0)[k % 2], 5) for k in range(n_learn)]
            ev_h = [health.assess(p, evidence=True).site_evidence for p in learn]
            hists = {"none": None}
            for K in ks:
                hists[f"K={K}"] = SiteHistory.learn(ev_h[:K])
                for f in faults:   # the fault there from the first learned passage on
                    ev_f = [health.assess(apply_faults(p, [f.format(s=sid)], seed=k),
                                          evidence=True).site_evidence
                            for k, p in enumerate(learn[:K])]
                    hists[f"K={K} learned with {f.split(':')[0]} {f.split(':')[2]}"] = \
                        SiteHistory.learn(ev_f)
            c = Counter()
            for k in range(n_learn, n_learn + args.site):
                for snr, off in SITE_NOISE:
                    p = noisy(k, snr, off)
                    fps = {f: apply_faults(p, [f.format(s=sid)], seed=k) for f in faults}
                    for hn, hist in hists.items():
                        learned_with = " learned with " in hn
                        if not learned_with:
                            h = health.assess(p, history=hist)
                            c[(hn, "healthy", snr)] += 1
                            c[(hn, "not clean", snr)] += not h.clean
                        for f, q in fps.items():
                            if learned_with and not hn.endswith(f"{f.split(':')[0]} {f.split(':')[2]}"):
                                continue
                            h = health.assess(q, history=hist)
                            x = h.sensors[sid]
                            reason = "gain_mismatch" if f.startswith("gain") else "timing_skew"
                            c[(hn, f, snr)] += 1
                            c[(hn, f + " named", snr)] += x.use == "excluded" and reason in x.reasons
                            c[(hn, f + " flagged", snr)] += reason in x.reasons
                            c[(hn, f + " other", snr)] += any(
                                y.use == "excluded" for i, y in h.sensors.items() if i != sid)
            print(f"\n#### {layout} {spectrum} (site seed {args.site_seed}; faulty {sid}): "
                  f"{time.perf_counter() - t0:.0f} s; {_load()}")
            print("| history | healthy not clean 8 / 20 dB | +5 % named 8 / 20 | −5 % named 8 / 20 "
                  "| skew 2 ms named (flagged) 8 / 20 | other sensor excluded (faulty passages) |")
            print("|---|---|---|---|---|---|")
            for hn in hists:
                def cell(key):
                    return " / ".join(f"{c[(hn, key, snr)]}" for snr in (8.0, 20.0))
                n8 = max(c[(hn, f, 8.0)] for f in faults)
                row = [cell("not clean") if c[(hn, "healthy", 8.0)] else "–"]
                for f in faults:
                    if c[(hn, f, 8.0)]:
                        v = cell(f + " named")
                        if f.startswith("skew"):
                            v += " (" + cell(f + " flagged") + ")"
                    else:
                        v = "–"
                    row.append(v)
                row.append(str(sum(c[(hn, f + " other", snr)] for f in faults for snr in (8.0, 20.0))))
                print(f"| {hn} | " + " | ".join(row) + f" |  (of {n8} per SNR)")
                for key, v in c.items():
                    if key[0] == hn:
                        tot[(spectrum, hn.split(' ')[0] if ' learned' not in hn else hn[:4] + ' learned', key[1], key[2])] += v
    print(f"\n{_load()}")


def _load_module(path: str, name: str):
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--faults", action="store_true")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--pipeline", type=int, default=0, metavar="N",
                    help="also run tda,fda,wim on N healthy noisy passages and count verdicts")
    ap.add_argument("--false-alarms", type=int, default=0, metavar="N",
                    help="false alarms on N healthy passages over the whole envelope")
    ap.add_argument("--compare", metavar="OLD_HEALTH_PY",
                    help="decisions of railrec.health against another implementation")
    ap.add_argument("--against", metavar="NEW_HEALTH_PY",
                    help="with --compare: this implementation instead of railrec.health")
    ap.add_argument("--grid-seed", type=int, default=2026,
                    help="seed of the false-alarm grid's scenarios (another seed: a fresh set)")
    ap.add_argument("--cache", metavar="DIR",
                    help="keep the simulated noise-free passages here (.npz)")
    ap.add_argument("--cost-vs", metavar="OLD_HEALTH_PY",
                    help="cost of assess: another implementation and this one, alternately")
    ap.add_argument("--blocks", type=int, default=25, help="with --cost-vs: blocks of 20 calls")
    ap.add_argument("--breakdown", action="store_true",
                    help="skew and gain named per speed and SNR, with the information limit")
    ap.add_argument("--rough", action="store_true",
                    help="rough track: gain false alarms and +-5 %% gain named")
    ap.add_argument("--rough-seeds", type=int, default=2,
                    help="with --rough: irregularity seeds per cell (2: 72 healthy passages)")
    ap.add_argument("--rough-wide", type=int, default=0, metavar="SEEDS",
                    help="with --rough: the larger fresh sample (L7/L8/L13/L16 x 5 speeds x 2 "
                         "irregularities x SEEDS; 4: 320 healthy passages)")
    ap.add_argument("--spikes", action="store_true",
                    help="spikes named on the robustness grid (with --seeds noise seeds)")
    ap.add_argument("--low-snr", action="store_true",
                    help="SNR 4 dB: timing_skew on healthy slow passages (with --seeds)")
    ap.add_argument("--flats", action="store_true",
                    help="wheel flats: impacts taken for spikes, timing_skew (healthy sensors)")
    ap.add_argument("--flat-seeds", type=int, default=2, help="with --flats: seeds per cell")
    ap.add_argument("--site", type=int, default=0, metavar="N",
                    help="a site's history: N passages per site (layouts x irregularities)")
    ap.add_argument("--site-layouts", default=",".join(SITE_LAYOUTS))
    ap.add_argument("--site-spectra", default="ore-high", help="ore-high,ore-low,smooth")
    ap.add_argument("--site-seed", type=int, default=1, help="the site's irregularity seed")
    ap.add_argument("--jobs", type=int, default=1, help="simulation processes (niced)")
    ap.add_argument("--site-history", default=None, metavar="K,K",
                    help="with --site N: learn the history on K passages, test on N others")
    args = ap.parse_args()
    if args.site and args.site_history:
        return run_site_history(args)
    if args.site:
        return run_site_study(args)
    if args.flats:
        from railrec import health

        mods = {"railrec.health": health}
        if args.compare:
            mods = {args.compare: _load_module(args.compare, "_health_old"), **mods}
        return run_flats(args, mods)
    if args.low_snr:
        from railrec import health

        mods = {"railrec.health": health}
        if args.compare:
            mods = {args.compare: _load_module(args.compare, "_health_old"), **mods}
        return run_low_snr(args, mods)
    if args.rough or args.spikes:
        from railrec import health

        mods = {"railrec.health": health}
        if args.compare:
            mods = {args.compare: _load_module(args.compare, "_health_old"), **mods}
        return run_rough(args, mods) if args.rough else run_spikes(args, mods)
    if args.breakdown:
        if args.compare:   # the old implementation's breakdown first, in the same process
            print(f"--- {args.compare}")
            run_breakdown(args, _load_module(args.compare, "_health_old"))
            print("--- railrec.health")
        return run_breakdown(args)
    if args.cost_vs:
        return run_cost_vs(args)
    if args.compare:
        return run_compare(args)
    if args.false_alarms:
        return run_false_alarms(args)

    from railrec.health import assess
    from railrec.simulate.faults import apply_faults
    from railrec.simulate.scenario import add_noise, simulate

    print(f"start: {_load()}")
    t0 = time.perf_counter()
    bases, _ = _cached_bases(healthy_grid(args.quick), args.cache, seed0=100,
                             prefix="quick" if args.quick else "grid")
    print(f"simulated {len(bases)} noise-free passages in {time.perf_counter() - t0:.0f} s")

    # ---------------------------------------------------------------- false alarms
    total = alarms = 0
    examples = []
    for c, p0 in bases:
        variants = [p0] + [add_noise(p0, snr, 1000 + s) for snr in (20.0, 8.0)
                           for s in range(args.seeds)]
        for k, p in enumerate(variants):
            h = assess(p)
            total += 1
            if not h.clean:
                alarms += 1
                if len(examples) < 10:
                    examples.append((c, k, {i: (x.use, x.reasons, x.evidence)
                                            for i, x in h.sensors.items() if x.reasons}))
    upper = 1 - 0.05 ** (1 / total)  # one-sided 95 % bound with zero events (rule of three)
    print(f"false alarms: {alarms} of {total} healthy passages ({100 * alarms / total:.2f} %; "
          f"target <= 0.1 %; 95 % upper bound with 0 alarms would be {100 * upper:.2f} %)")
    for e in examples:
        print("  alarm:", e)

    # ---------------------------------------------------------------- cost per passage
    p6 = add_noise(simulate(seed=7, layout="L7", speed_mps=20.0), 20.0, 1)
    n = len(p6.signals[0].samples)
    for _ in range(20):
        assess(p6)
    times = []
    for _ in range(300):
        t = time.perf_counter()
        assess(p6)
        times.append(time.perf_counter() - t)
    cpu0 = time.process_time()
    for _ in range(100):
        assess(p6)
    cpu = (time.process_time() - cpu0) / 100
    print(f"cost: assess of {len(p6.signals)} sensors x {n} samples: median "
          f"{1e3 * statistics.median(times):.3f} ms wall, min {1e3 * min(times):.3f} ms, "
          f"{1e3 * cpu:.3f} ms CPU (target <= 1 ms); {_load()}")
    pf = apply_faults(p6, ["hum:s65l", "spikes:s62r"], seed=1)
    tf = []
    for _ in range(50):
        t = time.perf_counter()
        assess(pf)
        tf.append(time.perf_counter() - t)
    print(f"cost with a hum and a spiky sensor (detect + repair): median "
          f"{1e3 * statistics.median(tf):.3f} ms wall; {_load()}")

    if args.pipeline:
        from collections import Counter

        from railrec.analysis import Pipeline

        pipe = Pipeline(["tda", "fda", "wim"])
        verdicts, worse = Counter(), []
        k = 0
        while k < args.pipeline:
            for c, p0 in bases:
                if k >= args.pipeline:
                    break
                p = add_noise(p0, (20.0, 8.0)[k % 2], 5000 + k)
                k += 1
                errors: dict = {}
                pipe.run_passage(p, errors=errors)
                for n in ("tda", "fda", "wim"):
                    q = p.estimates.get(n, {}).get("summary", {}).get("quality")
                    v = q["verdict"] if q else f"error: {errors.get(n, '?')[:60]}"
                    verdicts[(n, v)] += 1
                    if v != "ok" and len(worse) < 12:
                        worse.append((c, n, v, q and q["reasons"]))
        print(f"pipeline verdicts on {k} healthy noisy passages (20/8 dB alternating): "
              + ", ".join(f"{n} {v}: {c}" for (n, v), c in sorted(verdicts.items())))
        for w in worse:
            print("  not ok:", w)
        print(f"  {_load()}")

    if not args.faults:
        return
    # ---------------------------------------------------------------- faults named
    faults = ["dead:{s}", "dead:{s}:mode=noise", "clip:{s}:0.6", "spikes:{s}", "hum:{s}",
              "drift:{s}", "gain:{s}:5", "gain:{s}:-5", "gap:{s}", "skew:{s}:2"]
    from collections import Counter

    named, runs, blamed = Counter(), Counter(), Counter()
    for c, p0 in bases:
        if c.get("train") or c.get("acceleration_mps2"):
            continue
        for snr in (20.0, 8.0):
            p = add_noise(p0, snr, 77)
            ids = [s.id for s in p.signals]
            for fi, f in enumerate(faults):
                sid = ids[(fi * 3 + 1) % len(ids)]
                h = assess(apply_faults(p, [f.format(s=sid)], seed=fi))
                key = (f.split(":", 2)[0] + (":" + f.split(":", 2)[2] if f.count(":") > 1 else ""),
                       c["layout"] != "L1" and c["layout"] != "L3", snr)
                runs[key] += 1
                named[key] += bool(h.sensors[sid].reasons)
                blamed[key] += any(x.reasons for i, x in h.sensors.items() if i != sid)
    print("faulty sensor named (share of passages), by fault, layout class and SNR:")
    print(f"  {'fault':<18} {'layouts':<12} {'SNR dB':>6} {'named':>8} {'other blamed':>13}")
    for key in sorted(runs):
        f, big, snr = key
        print(f"  {f:<18} {'>=3 sleepers' if big else '2 sleepers':<12} {snr:>6.0f} "
              f"{named[key]:>3}/{runs[key]:<4} {blamed[key]:>6}/{runs[key]}")
    print(f"end: {_load()}")


if __name__ == "__main__":
    main()
