"""Summary tables in the thesis' form (speed, crossing times, axle counts) from the result rows."""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from typing import Any, Sequence

import numpy as np

from railrec.campaign.store import Frame, finite_mean
from railrec.campaign.thesis import CROSSING


def speed_tables(f: Frame, analyzer: str, snr: float) -> dict[str, Any]:
    """E_mv (mean over masses of the MC-mean |E_v|) and max E_Mv (with its mass) per layout × speed.

    Also the signed mean (for information) and the number of speed iterations used.
    """
    m = f.mask(analyzer=analyzer, snr_db=snr, phase="speed")
    out: dict[str, Any] = {"E_mv": {}, "E_Mv_max": {}, "E_mv_signed": {}, "n_iter": {},
                           "no_speed": {}, "E_Mv_max_signed": {}}
    if not m.any():
        return out
    lay, spd, mass = f["layout"][m], f["speed_mps"][m], f["mass_t"][m]
    err = f["speed_err_pct"][m].astype(float)
    cells: dict[tuple[str, float], dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    for L_, v, M, e in zip(lay, spd, mass, err):
        cells[(L_, float(v))][float(M)].append(e)
    for key, per_mass in cells.items():
        means, signed, n_bad = {}, [], 0
        for M, es in per_mass.items():
            a = np.asarray(es, float)
            n_bad += int(np.sum(~np.isfinite(a)))
            # a passage without a speed estimate counts as 100 % error (it is not silently dropped)
            absd = np.where(np.isfinite(a), np.abs(a), 100.0)
            means[M] = float(absd.mean())
            signed.append(finite_mean(a))
        out["E_mv"][key] = float(np.mean(list(means.values())))
        Mmax = max(means, key=lambda k: means[k])
        out["E_Mv_max"][key] = (means[Mmax], Mmax)
        out["E_Mv_max_signed"][key] = signed[list(means).index(Mmax)]
        out["E_mv_signed"][key] = float(np.nanmean(signed)) if np.any(np.isfinite(signed)) else float("nan")
        out["n_iter"][key] = min(len(v) for v in per_mass.values())
        out["no_speed"][key] = n_bad
    return out


def thesis_time_error(per_axle: Sequence[Sequence[float]]) -> float:
    """Thesis eq. 3.2 + 3.6 for one mass: the Monte Carlo mean of each axle's error, then the
    maximum over the axles (NaN without iterations)."""
    if not per_axle:
        return float("nan")
    return float(np.max(np.mean(np.asarray(per_axle, float), axis=0)))


def time_tables(f: Frame, snr: float) -> dict[str, Any]:
    """Crossing times (of :data:`CROSSING`) per layout × speed, in %.

    ``E_mTimax`` / ``E_MTimax_max`` (with its mass): conservative, the per-passage maximum over
    axles and sensors, then Monte Carlo and mass means. ``E_mTimax_th`` / ``E_MTimax_th_max``:
    the thesis definition on the first sleeper (eq. 3.2 + 3.6, NaN for rows written before
    metrics version 3). Also the worst error in ms and the passages left out (wrong count).
    """
    m = f.mask(analyzer=CROSSING, snr_db=snr, phase="speed")
    out: dict[str, Any] = {"E_mTimax": {}, "E_MTimax_max": {}, "ms_max": {}, "excluded": {},
                           "E_mTimax_th": {}, "E_MTimax_th_max": {}}
    cells: dict[tuple[str, float], dict[float, list[tuple[float, float]]]] = defaultdict(
        lambda: defaultdict(list))
    firsts: dict[tuple[str, float], dict[float, list[list[float]]]] = defaultdict(
        lambda: defaultdict(list))
    col = f.cols.get("t_err_first_pct")
    first_vals = col[m] if col is not None else [None] * int(m.sum())
    for L_, v, M, e, ms, fe in zip(f["layout"][m], f["speed_mps"][m], f["mass_t"][m],
                                   f["t_err_max_pct"][m], f["t_err_max_ms"][m], first_vals):
        cells[(L_, float(v))][float(M)].append((float(e), float(ms)))
        if fe:
            firsts[(L_, float(v))][float(M)].append(json.loads(fe))
    for key, per_mass in firsts.items():
        th = {}
        for M, lists in per_mass.items():
            n_ax = Counter(len(x) for x in lists).most_common(1)[0][0]
            th[M] = thesis_time_error([x for x in lists if len(x) == n_ax])
        out["E_mTimax_th"][key] = finite_mean(np.array(list(th.values())))
        Mmax = max(th, key=lambda k: th[k])
        out["E_MTimax_th_max"][key] = (th[Mmax], Mmax)
    for key, per_mass in cells.items():
        means = {}
        worst_ms = 0.0
        excluded = 0
        for M, es in per_mass.items():
            a = np.array([x for x, _ in es])
            excluded += int(np.sum(~np.isfinite(a)))
            means[M] = finite_mean(a)
            b = np.array([y for _, y in es])
            worst_ms = max(worst_ms, float(np.nanmax(b)) if np.any(np.isfinite(b)) else float("nan"))
        out["E_mTimax"][key] = finite_mean(np.array(list(means.values())))
        fin = {k: v for k, v in means.items() if math.isfinite(v)}
        Mmax = max(fin, key=lambda k: fin[k]) if fin else next(iter(means))
        out["E_MTimax_max"][key] = (means[Mmax], Mmax)
        out["ms_max"][key] = worst_ms
        out["excluded"][key] = excluded
    return out


def count_tables(f: Frame, analyzer: str, snr: float) -> dict[str, Any]:
    """E_N per layout × speed: worst mass (%), wrong counts and passages in the cell."""
    m = f.mask(analyzer=analyzer, snr_db=snr)
    out: dict[str, Any] = {"E_N_max": {}, "wrong": {}, "n": {}, "per_mass": {}}
    cells: dict[tuple[str, float], dict[float, list[bool]]] = defaultdict(lambda: defaultdict(list))
    for L_, v, M, ok in zip(f["layout"][m], f["speed_mps"][m], f["mass_t"][m], f["count_ok"][m]):
        cells[(L_, float(v))][float(M)].append(bool(ok))
    for key, per_mass in cells.items():
        rates = {M: 100.0 * (1 - np.mean(oks)) for M, oks in per_mass.items()}
        out["E_N_max"][key] = max(rates.values())
        out["wrong"][key] = int(sum(len(o) - sum(o) for o in per_mass.values()))
        out["n"][key] = int(sum(len(o) for o in per_mass.values()))
        out["per_mass"][key] = rates
    return out


# ============================================== thesis method vs ours, same passages
def cell_stats(f: Frame, an: str, snr: float) -> dict[tuple[str, str, float], dict[str, float]]:
    """Per (group, layout, speed): MAE, signed mean, share exactly right, passages without a
    speed and wrong axle counts of one analyzer at one SNR."""
    m = f.mask(analyzer=an, snr_db=snr)
    acc: dict[tuple[str, str, float], list[tuple[float, bool]]] = defaultdict(list)
    for g, L_, v, e, ok in zip(f["group"][m], f["layout"][m], f["speed_mps"][m],
                               f["speed_err_pct"][m].astype(float), f["count_ok"][m]):
        acc[(str(g), str(L_), float(v))].append((float(e), bool(ok)))
    out = {}
    for k, xs in acc.items():
        e = np.array([x for x, _ in xs])
        fin = np.isfinite(e)
        out[k] = {"mae": float(np.mean(np.where(fin, np.abs(e), 100.0))),
                  "signed": float(np.mean(e[fin])) if fin.any() else float("nan"),
                  "exact": float(np.mean(np.abs(e[fin]) < 1e-9)) if fin.any() else float("nan"),
                  "no_speed": int(np.sum(~fin)), "wrong": int(sum(not ok for _, ok in xs)),
                  "n": len(xs)}
    return out
