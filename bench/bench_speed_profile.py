"""Time-varying speed (issue 15): stop-and-go and strong braking/acceleration through TDA, FDA, WIM.

Grid (``--grid small|full``):

* stop-and-go (``railrec simulate --profile stop-and-go``, quasi-static physics): layouts
  L3, L7, L13 × vehicles ``wagon_2axle``, ``manchester`` (4 axles), ``chapter4`` (12 axles) ×
  where the train stands (its middle over the layout middle; an axle standing exactly on the
  middle sensor of the layout) × cruising speeds × SNR × seeds; ``--dwell`` s standing.
* ±1 m/s² (``--profile 0:v,T:v±T``, one constant acceleration: dynamic engine): the same
  layouts and vehicles, speeds at the record start 5, 10, 20, 40 m/s (braking cases in which
  the train would stop before its last axle leaves the record are left out and counted).

Per passage: TDA and FDA axle counts against the truth (a count is *wrong* when it differs; it
is *flagged* when the analyzer's verdict is not ``ok``), FDA's per-axle speeds against the true
speed of each axle over the middle of the layout (``truth["axle_speeds_mps"]``; axles standing
between the outermost sensors are reported separately), WIM's wheel loads against the static
wheel loads or the ``not_weighable`` flag.

``--bound``: FDA's per-axle speeds against their Cramér–Rao bound (the robustness campaign's
cells: Manchester wagon, 30 t, constant acceleration ``--accels`` from ``--speeds`` on
``--layouts`` at ``--snrs``). Per cell one noise-free passage, its per-axle bound
(:func:`axle_speed_crb`: every axle's own speed and crossing time free, the waveform known),
then ``--seeds`` noise draws through FDA: per-axle signed error (mean = bias, with its standard
error), standard deviation against the bound, the share of passages with every axle within 2 %
and the share an efficient unbiased estimator would reach (Gaussian, σ = the bound); beside
it the same passages' one-motion fit (``speed_mps`` + ``acceleration_mps2`` × each axle's mean
crossing time from the mean: every axle's speed from all axles' crossings, a rigid train).

``--stood-bound``: the stop-and-go ``middle`` passages (8 dB, seeds 1-6, cruise 6 and 12 m/s
unless ``--grid-*``/``--cruise``/``--vehicles``/``--where`` say otherwise; ``--dwell``), each
axle's bound at its own crossing (:func:`axle_speed_crb` of the noise-free passage), FDA's
error in bound σ and the probability that an efficient unbiased estimator keeps every free
axle within 2 % (:func:`stood_bound_rows`, :func:`stood_bound_table`).

Usage::

    nice -n 10 python bench/bench_speed_profile.py --grid small      # ~2 min
    nice -n 10 python bench/bench_speed_profile.py --grid full       # ~15 min
    nice -n 10 python bench/bench_speed_profile.py --bound --seeds 20  # ~3 min
    nice -n 10 python bench/bench_speed_profile.py --stood-bound --dwell 20  # ~4 min
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

os.environ.setdefault("RERUN_ANALYTICS", "0")

VEHICLES = {"2-axle": dict(vehicle="wagon_2axle"), "4-axle": dict(vehicle="manchester"),
            "chapter4": dict(train="chapter4")}


def _train_offsets(spec: dict) -> np.ndarray:
    from railrec.simulate.catalog import load_train, load_vehicle
    from railrec.simulate.params import TrainModel

    tm = load_train(spec["train"]) if "train" in spec else TrainModel([load_vehicle(spec["vehicle"])], [])
    return np.asarray(tm.axle_offsets(), float)


def stop_on_sensor(spec: dict, layout: str, axle: int | None = None) -> float:
    """``stop`` parameter that makes ``axle`` (1-based; default the one nearest the middle of
    the train) stand exactly over the middle sensor position of ``layout``."""
    from railrec.simulate.layouts import layout_station

    st = layout_station(layout, "load_cell")
    xs = np.unique(np.round([s.position_m for s in st.sensors], 9))
    offs = _train_offsets(spec)
    k = int(np.argmin(np.abs(offs - 0.5 * offs[-1]))) if axle is None else axle - 1
    x_sensor = xs[len(xs) // 2] - xs[0]
    span = xs[-1] - xs[0]
    # the train's middle rests at `stop` past the layout middle; axle k is offs[k] behind axle 1
    return float(x_sensor - 0.5 * span - 0.5 * offs[-1] + offs[k])


def accel_profile(v0: float, a: float, spec: dict, layout: str, margin: float = 10.0) -> str | None:
    """Speed table of one constant acceleration over the whole record, or None if braking at
    ``a`` stops the train before its last axle leaves the record."""
    from railrec.simulate.layouts import layout_station

    st = layout_station(layout, "load_cell")
    xs = [s.position_m for s in st.sensors]
    travel = max(xs) - min(xs) + 2 * margin + float(_train_offsets(spec)[-1])
    disc = v0 * v0 + 2 * a * travel
    if disc <= 0.25:   # below 0.5 m/s at the end: a stop, not a braking case
        return None
    t_end = (np.sqrt(disc) - v0) / a + 1.0
    if a < 0:
        t_end = min(t_end, v0 / -a * 0.999)
    return f"0:{v0:g},{t_end:.6f}:{v0 + a * t_end:.6f}"


def cases(grid: str, dwell: float, *, layouts=None, snrs=None, seeds=None, cruise=None,
          vehicles=None, where=None) -> list[dict]:
    """The bench's cases; keyword arguments (lists) override the grid's layouts, SNRs, seeds,
    stop-and-go cruising speeds, vehicles and stand positions (``middle``, ``axle_on_sensor``)."""
    out = []
    layouts = tuple(layouts or ("L3", "L7", "L13"))
    if grid == "small":
        g_snrs, g_seeds, g_cruise = (20.0,), (1,), (10.0,)
        speeds = (5.0, 10.0, 20.0, 40.0)
    else:
        g_snrs, g_seeds, g_cruise = (20.0, 8.0), (1, 2, 3), (6.0, 12.0)
        speeds = (5.0, 10.0, 15.0, 20.0, 30.0, 40.0)
    snrs, seeds, cruise = tuple(snrs or g_snrs), tuple(seeds or g_seeds), tuple(cruise or g_cruise)
    wheres = tuple(where or ("middle", "axle_on_sensor"))
    for lay in layouts:
        for vname, spec in VEHICLES.items():
            if vehicles and vname not in vehicles:
                continue
            for snr in snrs:
                for seed in seeds:
                    for v in cruise:
                        for where in wheres:
                            stop = 0.0 if where == "middle" else stop_on_sensor(spec, lay)
                            out.append(dict(group="stop-and-go", layout=lay, vehicle=vname,
                                            snr=snr, seed=seed, speed=v, where=where,
                                            profile=f"stop-and-go:stop={stop:.6f},dwell={dwell:g},"
                                                    f"decel=1,accel=0.8", spec=spec))
                    for v in speeds:
                        for a in (-1.0, 1.0):
                            prof = accel_profile(v, a, spec, lay)
                            out.append(dict(group=f"{a:+g} m/s2", layout=lay, vehicle=vname,
                                            snr=snr, seed=seed, speed=v, profile=prof, spec=spec))
    return out


def run_case(c: dict, pipeline) -> dict:
    from railrec.simulate import simulate

    t0 = time.perf_counter()
    p = simulate(layout=c["layout"], speed_mps=c["speed"], snr_db=c["snr"], seed=c["seed"],
                 profile=c["profile"], **c["spec"])
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    errors: dict = {}
    res = pipeline.run_passage(p, errors=errors)
    t_an = time.perf_counter() - t0
    tr = p.truth
    n = tr["axle_count"]
    row = dict(c, n_axles=n, t_sim=t_sim, t_an=t_an, errors=errors, physics=tr["physics"])
    for a in ("tda", "fda"):
        r = res.get(a)
        row[f"{a}_count"] = None if r is None else r.summary.get("axle_count")
        row[f"{a}_verdict"] = None if r is None else (r.verdict or ("ok" if not r.quality else "degraded"))
        row[f"{a}_quality"] = [] if r is None else list(r.quality)
    f = res.get("fda")
    true_v = np.asarray(tr["axle_speeds_mps"], float)
    stood = np.asarray(tr["axle_stopped_on_layout"], bool)
    row["speed_err"] = []
    row["speed_err_stood"] = []
    if f is not None and f.summary.get("axle_count") == n:
        est = np.array([np.nan if v is None else v for v in f.summary["axle_speeds_mps"]], float)
        with np.errstate(divide="ignore", invalid="ignore"):   # a stood axle's true speed is 0
            rel = np.abs(est - true_v) / true_v
        row["speed_err"] = rel[~stood].tolist()
        row["speed_err_stood"] = rel[stood].tolist()
    w = res.get("wim")
    row["wim_flagged"] = None
    row["wim_err"] = None
    if w is not None:
        flags = w.summary.get("flags") or []
        row["wim_flagged"] = "not_weighable" in flags or "not_weighable" in (w.quality or [])
        wl = w.summary.get("wheel_loads_kN") or {}
        if wl.get("left") and len(wl["left"]) == n:
            est = np.array([wl["left"], wl["right"]], float) * 1e3
            # the loads the wheels exert while over the sensors (dynamic engine: mean contact
            # force over the zone, with the load transfer of the acceleration; else static)
            dyn = tr["dynamic_wheel_loads_N"]
            ref = np.array([dyn["left"]["mean"], dyn["right"]["mean"]], float)
            if not np.isfinite(ref).all():
                ref = np.array([tr["static_wheel_loads_N"]["left"],
                                tr["static_wheel_loads_N"]["right"]])
            row["wim_err"] = float(np.max(np.abs(est - ref) / ref))
    return row


def axle_speed_crb(passage, snr_db: float) -> np.ndarray:
    """Cramér–Rao bound (standard deviation, in % of the true speed) of each axle's own speed.

    Axle k crosses position x_p at ``t_k + q_k x_p`` (its own slowness q_k = 1/v_k over the
    layout); unknowns (t_k, q_k) per axle, the waveform known, white noise of the SPEC
    (``σ_p² = mean(s_p²)/10^(SNR/10)``, as :func:`railrec.bounds.bounds_of`). Signal p carries
    ``E_pk = Σ ṡ_p²/σ_p²`` over axle k's window (halfway to the neighbouring axles' crossings),
    so ``var(q_k) ≥ 1 / Σ_p E_pk (x_p − x̄_k)²`` (x̄_k the E-weighted mean position). Axles
    share nothing here: the bound of an estimator of each axle's speed from its own crossings."""
    from railrec.bounds import _derivative
    from railrec.campaign.robustness import true_axle_speeds

    tr = passage.truth
    na = int(tr["axle_count"])
    fim = np.zeros((na, 2, 2))
    for s in passage.signals:
        x = np.asarray(s.samples, float)
        d = _derivative(x, s.fs)
        var = np.mean(x ** 2) / 10 ** (snr_db / 10)
        tt = np.asarray(tr["axle_times_s"][s.sensor.id], float)
        order = np.argsort(tt)
        t = np.arange(d.size) / s.fs
        edges = np.concatenate(([-np.inf], 0.5 * (tt[order][1:] + tt[order][:-1]), [np.inf]))
        g = np.array([1.0, s.sensor.position_m])
        for rank, k in enumerate(order):
            m = (t >= edges[rank]) & (t < edges[rank + 1])
            fim[k] += np.sum(d[m] ** 2) / var * np.outer(g, g)
    v = true_axle_speeds(tr)[0]
    sd_q = np.sqrt([np.linalg.inv(f)[1, 1] for f in fim])
    return 100.0 * sd_q * v


def bound_cells(layouts, speeds, accels, snrs, seeds: int) -> list[dict]:
    """FDA's per-axle speed errors over ``seeds`` noise draws per cell, against the bound."""
    from math import erf, sqrt

    from railrec.analysis import Pipeline
    from railrec.campaign.robustness import true_axle_speeds
    from railrec.simulate import simulate
    from railrec.simulate.scenario import add_noise

    pipe = Pipeline(["fda"])
    out = []
    for lay in layouts:
        for v in speeds:
            for a in accels:
                clean = simulate("manchester", carbody_mass_t=30.0, speed_mps=v, layout=lay,
                                 acceleration_mps2=a, seed=1)
                vt = true_axle_speeds(clean.truth)[0]
                for snr in snrs:
                    crb = axle_speed_crb(clean, snr)
                    errs, errs_fit, wrong = [], [], 0
                    for k in range(seeds):
                        s = pipe.run_passage(add_noise(clean, snr, 7000 + k))["fda"].summary
                        if s["axle_count"] != len(vt):
                            wrong += 1
                            continue
                        est = np.array([np.nan if x is None else x for x in s["axle_speeds_mps"]])
                        errs.append(100.0 * (est - vt) / vt)
                        # the same passage's one-motion fit (speed_mps at the mean crossing
                        # time, acceleration_mps2; 0 when not significant) at each axle's time
                        tt = np.array([[np.nan if x is None else x for x in col]
                                       for col in s["axle_times_s"].values()], float)
                        tm = np.nanmean(tt, axis=0)
                        fit = s["speed_mps"] + (s["acceleration_mps2"] or 0.0) * (tm - np.mean(tm))
                        errs_fit.append(100.0 * (fit - vt) / vt)
                    e = np.array(errs).reshape(-1, len(vt))
                    f = np.array(errs_fit).reshape(-1, len(vt))
                    p_bound = float(np.prod([erf(2.0 / (sd * sqrt(2.0))) for sd in crb]))
                    out.append(dict(layout=lay, v=v, a=a, snr=snr, n=len(e), wrong=wrong,
                                    crb=crb.tolist(), bias=e.mean(0).tolist(),
                                    bias_se=(e.std(0, ddof=1) / np.sqrt(len(e))).tolist(),
                                    sd=e.std(0, ddof=1).tolist(),
                                    max_abs=float(np.nanmax(np.abs(e))),
                                    within2=float(np.mean(np.all(np.abs(e) <= 2.0, axis=1))),
                                    within2_bound=p_bound,
                                    fit_max_abs=float(np.nanmax(np.abs(f))),
                                    fit_within2=float(np.mean(np.all(np.abs(f) <= 2.0, axis=1)))))
    return out


def bound_table(cells: list[dict]) -> str:
    out = ["| layout | v0 m/s | a m/s² | SNR dB | passages | bound σ % (per axle, max) | FDA σ % "
           "(max) | FDA σ ÷ bound (max) | worst bias % (± se) | max err % | all axles ≤ 2 %: "
           "FDA / efficient | one-motion fit: max err %, all ≤ 2 % |", "|" + "---|" * 12]
    for c in cells:
        crb, sd, b, se = (np.asarray(c[k]) for k in ("crb", "sd", "bias", "bias_se"))
        i = int(np.argmax(np.abs(b)))
        out.append(f"| {c['layout']} | {c['v']:g} | {c['a']:+g} | {c['snr']:g} | {c['n']} | "
                   f"{crb.max():.2f} | {sd.max():.2f} | {np.max(sd / crb):.2f} | "
                   f"{b[i]:+.2f} ± {se[i]:.2f} | {c['max_abs']:.2f} | "
                   f"{100 * c['within2']:.0f} % / {100 * c['within2_bound']:.0f} % | "
                   f"{c['fit_max_abs']:.2f}, {100 * c['fit_within2']:.0f} % |")
    return "\n".join(out)


def stood_bound_rows(todo: list[dict]) -> list[dict]:
    """FDA's per-axle speeds of stop-and-go passages against each axle's own bound.

    Per case one noise-free passage (``simulate(..., snr_db=None, seed)``; with
    :func:`add_noise` at the case's SNR and seed it is the bench's passage exactly), the bound
    of every axle at its own crossing (:func:`axle_speed_crb` of the clean passage: the ṡ
    energy of the axle's own window, so a slow crossing counts at its speed), FDA's signed
    error in % and in bound σ (z), and the probability that an efficient unbiased estimator
    (Gaussian, σ = the bound) keeps every free axle within 2 %. ``chord`` is the truth's own
    chord speed (outermost sensors' distance over the axle's time between them) against the
    true speed over the layout middle: the part of an error no noise explains."""
    from math import erf, sqrt

    from railrec.analysis import Pipeline
    from railrec.simulate import simulate
    from railrec.simulate.scenario import add_noise

    pipe = Pipeline(["fda"])
    out = []
    for c in todo:
        clean = simulate(layout=c["layout"], speed_mps=c["speed"], snr_db=None, seed=c["seed"],
                         profile=c["profile"], **c["spec"])
        p = add_noise(clean, c["snr"], c["seed"])
        tr = clean.truth
        n = int(tr["axle_count"])
        vt = np.asarray(tr["axle_speeds_mps"], float)
        stood = np.asarray(tr["axle_stopped_on_layout"], bool)
        crb = axle_speed_crb(clean, c["snr"])
        pos = {s.sensor.id: s.sensor.position_m for s in clean.signals}
        ids = sorted(tr["axle_times_s"], key=lambda i: pos[i])
        t_first = np.asarray(tr["axle_times_s"][ids[0]], float)
        t_last = np.asarray(tr["axle_times_s"][ids[-1]], float)
        span = abs(pos[ids[-1]] - pos[ids[0]])
        chord = 100.0 * (span / np.abs(t_last - t_first) - vt) / vt
        r = pipe.run_passage(p)["fda"]
        s = r.summary
        verdict = r.verdict or ("ok" if not r.quality else "degraded")
        row = dict({k: v for k, v in c.items() if k != "spec"}, n_axles=n, fda_count=s.get("axle_count"),
                   fda_verdict=verdict, fda_quality=list(r.quality), stood=stood.tolist(),
                   v_true=vt.tolist(), crb=crb.tolist(), chord=chord.tolist(), err=None,
                   p_eff=float(np.prod([erf(2.0 / (sd * sqrt(2.0))) for sd in crb[~stood]])))
        if s.get("axle_count") == n:
            est = np.array([np.nan if x is None else x for x in s["axle_speeds_mps"]], float)
            row["err"] = (100.0 * (est - vt) / vt).tolist()
        out.append(row)
    return out


def stood_bound_table(rows: list[dict]) -> str:
    """One line per passage, then the pooled z of the free axles (FDA not uncertain)."""
    from math import erf, sqrt

    out = ["| layout | vehicle | cruise m/s | seed | FDA verdict | free axles | worst axle: v m/s, "
           "err %, bound σ %, z | max abs z | rms z | chord − middle max % | all free ≤ 2 %: FDA "
           "/ efficient P |", "|" + "---|" * 10]
    zs, n_ok, p_sum, n_pass = [], 0, 0.0, 0
    for r in rows:
        head = f"| {r['layout']} | {r['vehicle']} | {r['speed']:g} | {r['seed']} | {r['fda_verdict']} | "
        if r["err"] is None:
            out.append(head + f"count {r['fda_count']}/{r['n_axles']} | – | – | – | – | – |")
            continue
        free = ~np.asarray(r["stood"], bool)
        e, b = np.asarray(r["err"])[free], np.asarray(r["crb"])[free]
        v, ch = np.asarray(r["v_true"])[free], np.asarray(r["chord"])[free]
        z = e / b
        i = int(np.nanargmax(np.abs(e)))
        k = int(np.flatnonzero(free)[i]) + 1
        ok = bool(np.all(np.abs(e) <= 2.0))
        if r["fda_verdict"] != "uncertain":
            zs.extend(z.tolist())
            n_ok += ok
            p_sum += r["p_eff"]
            n_pass += 1
        out.append(head + f"{int(free.sum())} | axle {k}: {v[i]:.2f}, {e[i]:+.2f}, {b[i]:.2f}, "
                   f"{z[i]:+.2f} | {np.nanmax(np.abs(z)):.2f} | {np.sqrt(np.nanmean(z ** 2)):.2f} | "
                   f"{np.max(np.abs(ch)):.3f} | {'yes' if ok else 'no'} / {100 * r['p_eff']:.1f} % |")
    z = np.asarray(zs, float)
    z = z[np.isfinite(z)]
    if z.size:
        # |z| > 3 among N Gaussian draws: expected N·P(|z|>3)
        p3 = 1.0 - erf(3.0 / sqrt(2.0))
        out.append("")
        out.append(f"free axles of {n_pass} passages (FDA not uncertain): {z.size}; z mean "
                   f"{z.mean():+.3f} ± {z.std(ddof=1) / np.sqrt(z.size):.3f}, sd {z.std(ddof=1):.3f}, "
                   f"max |z| {np.max(np.abs(z)):.2f}, |z| > 3: {int(np.sum(np.abs(z) > 3))} "
                   f"(Gaussian expects {z.size * p3:.2f}); passages with every free axle ≤ 2 %: "
                   f"FDA {n_ok} of {n_pass}, an efficient estimator expects {p_sum:.2f}")
    return "\n".join(out)


def table(rows: list[dict]) -> str:
    out = ["| group | layout | vehicle | passages | TDA wrong (flagged) | FDA wrong (flagged) | "
           "per-axle speed err max / p99 % (FDA not uncertain) | stood axles: err max % | WIM err max % (unflagged) "
           "| WIM not_weighable |", "|" + "---|" * 10]
    keys = sorted({(r["group"], r["layout"], r["vehicle"]) for r in rows})
    for g, lay, veh in keys:
        rr = [r for r in rows if (r["group"], r["layout"], r["vehicle"]) == (g, lay, veh)]
        run = [r for r in rr if r.get("profile") is not None]
        if not run:
            continue
        def wrong(a):
            w = [r for r in run if r[f"{a}_count"] != r["n_axles"]]
            fl = [r for r in w if r[f"{a}_verdict"] not in (None, "ok")]
            return f"{len(w)} ({len(fl)})"
        # per-axle speeds: passages with the right count that FDA does not call uncertain
        sure = [r for r in run if r["fda_verdict"] != "uncertain"]
        e = np.array([x for r in sure for x in r["speed_err"]], float)
        es = np.array([x for r in sure for x in r["speed_err_stood"]], float)
        unfl = [r["wim_err"] for r in run if r["wim_flagged"] is False and r["wim_err"] is not None]
        nflag = sum(1 for r in run if r["wim_flagged"])
        out.append(f"| {g} | {lay} | {veh} | {len(run)} | {wrong('tda')} | {wrong('fda')} | "
                   + (f"{100 * np.nanmax(e):.2f} / {100 * np.nanpercentile(e, 99):.2f}" if e.size else "–")
                   + " | " + (f"{100 * np.nanmax(es):.1f} ({es.size})" if es.size else "–")
                   + " | " + (f"{100 * max(unfl):.2f} ({len(unfl)})" if unfl else "– (0)")
                   + f" | {nflag}/{len(run)} |")
    skipped = [r for r in rows if r.get("profile") is None]
    out.append("")
    out.append(f"left out (braking stops the train before it leaves the record): {len(skipped)} cases")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grid", choices=("small", "full"), default="small")
    ap.add_argument("--dwell", type=float, default=30.0, help="s standing in stop-and-go")
    ap.add_argument("--only", default=None, help="group filter: stop, accel")
    ap.add_argument("-v", "--verbose", action="store_true")
    ap.add_argument("--jsonl", default=None, help="append every case's row to this file")
    ap.add_argument("--table", default=None, help="print the table of a --jsonl file and exit")
    ap.add_argument("--bound", action="store_true",
                    help="FDA's per-axle speeds against their Cramér–Rao bound (see the docstring)")
    ap.add_argument("--seeds", type=int, default=20, help="noise draws per --bound cell")
    ap.add_argument("--layouts", default="L3,L7,L13")
    ap.add_argument("--speeds", default="40,80")
    ap.add_argument("--accels", default="-1,0,1")
    ap.add_argument("--snrs", default="8,20")
    ap.add_argument("--grid-layouts", default=None, help="override the grid's layouts: L3,L13")
    ap.add_argument("--grid-snrs", default=None, help="override the grid's SNRs (dB): 20,8")
    ap.add_argument("--grid-seeds", default=None, help="override the grid's seeds: 1,2,3")
    ap.add_argument("--cruise", default=None, help="override the stop-and-go cruising speeds: 10")
    ap.add_argument("--vehicles", default=None, help="only these vehicles: " + ",".join(VEHICLES))
    ap.add_argument("--where", default=None, help="only these stands: middle,axle_on_sensor")
    ap.add_argument("--analyzers", default="tda,fda,wim", help="the pipeline (e.g. tda, or fda)")
    ap.add_argument("--stood-bound", action="store_true",
                    help="stop-and-go `middle` cases (8 dB, seeds 1-6, cruise 6,12 unless the "
                         "--grid-* options say otherwise): FDA's per-axle errors in bound sigmas")
    args = ap.parse_args()
    if args.stood_bound:
        t0 = time.perf_counter()
        lst = lambda s, f=str: None if s is None else [f(x) for x in s.split(",")]  # noqa: E731
        todo = cases("full", args.dwell, layouts=lst(args.grid_layouts),
                     snrs=lst(args.grid_snrs, float) or [8.0],
                     seeds=lst(args.grid_seeds, int) or [1, 2, 3, 4, 5, 6],
                     cruise=lst(args.cruise, float), vehicles=lst(args.vehicles),
                     where=lst(args.where) or ["middle"])
        todo = [c for c in todo if c["group"] == "stop-and-go"]
        rows = stood_bound_rows(todo)
        if args.jsonl:
            import json

            with open(args.jsonl, "a") as fh:
                for r in rows:
                    fh.write(json.dumps(r, default=str) + "\n")
        print(stood_bound_table(rows))
        print(f"\n{len(rows)} passages in {time.perf_counter() - t0:.0f} s; load average "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        return
    if args.bound:
        t0 = time.perf_counter()
        fl = lambda s: [float(x) for x in s.split(",")]  # noqa: E731
        cells = bound_cells(args.layouts.split(","), fl(args.speeds), fl(args.accels),
                            fl(args.snrs), args.seeds)
        if args.jsonl:
            import json

            with open(args.jsonl, "a") as fh:
                for c in cells:
                    fh.write(json.dumps(c) + "\n")
        print(bound_table(cells))
        print(f"\n{len(cells)} cells in {time.perf_counter() - t0:.0f} s; load average "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        return
    if args.table:
        import json

        rows = [json.loads(line) for line in open(args.table) if line.strip()]
        print(table(rows))
        return
    from railrec.analysis import Pipeline

    pipe = Pipeline(args.analyzers.split(","))
    rows = []
    t0 = time.perf_counter()
    lst = lambda s, f=str: None if s is None else [f(x) for x in s.split(",")]  # noqa: E731
    todo = cases(args.grid, args.dwell, layouts=lst(args.grid_layouts),
                 snrs=lst(args.grid_snrs, float), seeds=lst(args.grid_seeds, int),
                 cruise=lst(args.cruise, float), vehicles=lst(args.vehicles),
                 where=lst(args.where))
    if args.only == "stop":
        todo = [c for c in todo if c["group"] == "stop-and-go"]
    elif args.only == "accel":
        todo = [c for c in todo if c["group"] != "stop-and-go"]
    for c in todo:
        if c["profile"] is None:
            rows.append(dict(c))
            if args.jsonl:
                import json

                with open(args.jsonl, "a") as fh:
                    fh.write(json.dumps({k: v for k, v in c.items() if k != "spec"}) + "\n")
            continue
        r = run_case(c, pipe)
        rows.append(r)
        if args.jsonl:
            import json

            with open(args.jsonl, "a") as fh:
                fh.write(json.dumps({k: v for k, v in r.items() if k != "spec"}, default=str) + "\n")
        if args.verbose:
            print(f"{c['group']:>12} {c['layout']:>4} {c['vehicle']:>8} v={c['speed']:g} "
                  f"snr={c['snr']:g} seed={c['seed']} {c.get('where', '')}: tda {r['tda_count']} {r['tda_verdict']} "
                  f"{r['tda_quality']} fda {r['fda_count']} {r['fda_verdict']} {r['fda_quality']}"
                  f" /{r['n_axles']} v_err max "
                  f"{100 * max(r['speed_err'] or [np.nan]):.2f} % wim "
                  f"{'flag' if r['wim_flagged'] else r['wim_err']} (sim {r['t_sim']:.1f} s, "
                  f"analysis {r['t_an']:.1f} s) {r['errors'] or ''}", flush=True)
    print(table(rows))
    print(f"\n{len(rows)} cases in {time.perf_counter() - t0:.0f} s; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
