"""Campaign metrics of the built-in analyzers: per-passage errors against the simulator's truth.

Each analyzer's ``campaign_metrics`` classmethod (the plugin contract,
:meth:`railrec.analysis.Analyzer.campaign_metrics`) delegates here; the campaign
(:mod:`railrec.campaign`) stores the returned ``{column: value}`` in its result row of the
passage and analyzer. Definitions: ``docs/campaign.md`` ("Error definitions").

- :func:`count_metrics` — speed and axle count (every analyzer whose summary has ``speed_mps``)
- :func:`time_errors`, :func:`first_sleeper_errors` — crossing times (FDA); their signed
  counterparts :func:`signed_time_error`, :func:`first_sleeper_signed_errors`
- :func:`wheel_load_metrics` — wheel loads, vehicle mass and CoG (WIM)
"""

from __future__ import annotations

import json
from typing import Any, Mapping

import numpy as np

#: columns an axle counter fills in the campaign's count-only iterations
COUNT_COLUMNS = ("status", "speed_est_mps", "speed_err_pct", "axle_count", "true_axle_count",
                 "count_ok")


def rel_pct(est: float | None, true: float) -> float:
    """Signed relative error (est − true)/true in %; NaN when not available."""
    if est is None or not np.isfinite(est) or true == 0:
        return float("nan")
    return 100.0 * (float(est) - true) / true


def count_metrics(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> dict[str, Any]:
    """Speed estimate and error (%), axle count against the truth; status ``no_train`` when the
    summary has no speed."""
    out: dict[str, Any] = {}
    v = summary.get("speed_mps")
    out["speed_est_mps"] = float("nan") if v is None else float(v)
    out["speed_err_pct"] = rel_pct(v, float(truth["speed_mps"]))
    n = summary.get("axle_count")
    out["axle_count"] = -1 if n is None else int(n)
    out["true_axle_count"] = int(truth.get("axle_count", -1))
    out["count_ok"] = bool(n is not None and int(n) == int(truth.get("axle_count", -1)))
    if v is None:
        out["status"] = "no_train"
    return out


def time_errors(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> tuple[float, float]:
    """(max over axles and sensors of |t̂−t|/t in %, the same in ms); NaN when counts differ."""
    est = summary.get("axle_times_s") or {}
    true = truth.get("axle_times_s") or {}
    worst_pct, worst_ms, n = 0.0, 0.0, 0
    for sid, tt in true.items():
        te = est.get(sid)
        if te is None or len(te) != len(tt):
            return float("nan"), float("nan")
        for a, b in zip(te, tt):
            if a is None or b is None or not np.isfinite(a):
                return float("nan"), float("nan")
            d = abs(float(a) - float(b))
            worst_ms = max(worst_ms, d * 1e3)
            if b > 0:
                worst_pct = max(worst_pct, 100.0 * d / float(b))
            n += 1
    return (worst_pct, worst_ms) if n else (float("nan"), float("nan"))


def first_sleeper(truth: Mapping[str, Any]) -> str | None:
    """The sensor the train reaches first (smallest true crossing time; ties: truth order)."""
    times = truth.get("axle_times_s") or {}
    return min(times, key=lambda sid: min(times[sid])) if times else None


def _first_sleeper_list(summary: Mapping[str, Any], truth: Mapping[str, Any],
                        signed: bool) -> str:
    """Per-axle 100·(t̂−t)/t (``signed``) or 100·|t̂−t|/t on the first sleeper, rounded to 9
    decimals, as a JSON list; "" when the axle counts differ (no axle-to-axle match)."""
    sid = first_sleeper(truth)
    if sid is None:
        return ""
    tt = (truth.get("axle_times_s") or {})[sid]
    te = (summary.get("axle_times_s") or {}).get(sid)
    if te is None or len(te) != len(tt):
        return ""
    out = []
    for a, b in zip(te, tt):
        if a is None or not np.isfinite(a) or not b:
            return ""
        d = float(a) - float(b)
        out.append(round(100.0 * (d if signed else abs(d)) / float(b), 9))
    return json.dumps(out)


def first_sleeper_errors(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> str:
    """Per-axle |t̂−t|/t in % on the first sleeper (thesis eq. 3.2, Fig. 3.17), as a JSON list;
    "" when the axle counts differ (no axle-to-axle match)."""
    return _first_sleeper_list(summary, truth, signed=False)


def signed_time_error(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> float:
    """The signed (t̂−t)/t in % of the axle and sensor whose |t̂−t|/t is the largest (the one
    :func:`time_errors` reports; the first of equal ones); NaN when :func:`time_errors` has none."""
    est = summary.get("axle_times_s") or {}
    true = truth.get("axle_times_s") or {}
    worst, signed = -1.0, float("nan")
    for sid, tt in true.items():
        te = est.get(sid)
        if te is None or len(te) != len(tt):
            return float("nan")
        for a, b in zip(te, tt):
            if a is None or b is None or not np.isfinite(a):
                return float("nan")
            if b > 0:
                e = 100.0 * (float(a) - float(b)) / float(b)
                if abs(e) > worst:
                    worst, signed = abs(e), e
    return signed


def first_sleeper_signed_errors(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> str:
    """Per-axle signed (t̂−t)/t in % on the first sleeper (the signs of
    :func:`first_sleeper_errors`, same rounding: their magnitudes are equal), as a JSON list;
    "" when the axle counts differ."""
    return _first_sleeper_list(summary, truth, signed=True)


def crossing_time_metrics(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> dict[str, Any]:
    """Speed/count metrics plus the crossing-time errors (FDA's row)."""
    out = count_metrics(summary, truth)
    out["t_err_max_pct"], out["t_err_max_ms"] = time_errors(summary, truth)
    out["t_err_first_pct"] = first_sleeper_errors(summary, truth)
    # signed means beside the absolute ones (campaign metrics version 4)
    out["t_err_max_signed_pct"] = signed_time_error(summary, truth)
    out["t_err_first_signed_pct"] = first_sleeper_signed_errors(summary, truth)
    return out


def wheel_load_metrics(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> dict[str, Any]:
    """e_max (%) over the wheels against the static wheel loads, the per-wheel signed errors
    (JSON), the vehicle-mass error (%) and the CoG errors (m); status ``axle_mismatch`` when
    the wheel counts differ."""
    out: dict[str, Any] = {"e_max_pct": float("nan"), "mass_err_pct": float("nan"),
                           "cog_x_err_m": float("nan"), "cog_y_err_m": float("nan"),
                           "wheel_err_pct": ""}
    wl = summary.get("wheel_loads_kN") or {}
    st = truth.get("static_wheel_loads_N") or {}
    errs: dict[str, list[float]] = {}
    ok = True
    for rail in ("left", "right"):
        e, t = wl.get(rail), st.get(rail)
        if e is None or t is None or len(e) != len(t):
            ok = False
            out["status"] = "axle_mismatch"
            out["error"] = f"{0 if e is None else len(e)} wheels estimated, {len(t or [])} true"
            break
        errs[rail] = [rel_pct(None if a is None else a * 1e3, b) for a, b in zip(e, t)]
    if ok and errs:
        allv = np.abs(np.array(errs["left"] + errs["right"], dtype=float))
        out["e_max_pct"] = float(np.max(allv)) if np.all(np.isfinite(allv)) else float("nan")
        out["wheel_err_pct"] = json.dumps({k: [round(x, 6) for x in v] for k, v in errs.items()})
    tv = truth.get("vehicles") or []
    true_mass = sum(float(v.get("mass_t", 0.0)) for v in tv)
    if summary.get("total_mass_t") is not None and true_mass > 0:
        out["mass_err_pct"] = rel_pct(summary["total_mass_t"], true_mass)
    ev = summary.get("vehicles") or []
    if ev and tv and len(ev) == len(tv):
        dx = [abs(float(a["cog_m"]["x"]) - float(b["cog_m"]["x"])) for a, b in zip(ev, tv)
              if a.get("cog_m") and a["cog_m"].get("x") is not None]
        dy = [abs(float(a["cog_m"]["y"]) - float(b["cog_m"]["y"])) for a, b in zip(ev, tv)
              if a.get("cog_m") and a["cog_m"].get("y") is not None]
        if dx:
            out["cog_x_err_m"] = max(dx)
        if dy:
            out["cog_y_err_m"] = max(dy)
    return out


def weighing_metrics(summary: Mapping[str, Any], truth: Mapping[str, Any]) -> dict[str, Any]:
    """WIM's row: speed/count metrics when its summary has a speed, then the wheel loads."""
    out = count_metrics(summary, truth) if "speed_mps" in summary else {}
    out.update(wheel_load_metrics(summary, truth))  # may set status "axle_mismatch"
    return out
