"""The thesis comparison: reference tables, targets and verdicts, and their Markdown sections."""

from __future__ import annotations

import csv
import io
import json
import math
from collections import Counter
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from railrec.campaign.store import atomic_bytes, layout_sort_key


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def fmt(x: float, nd: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if abs(x) < 0.01 and x != 0:
        return f"{x:.3f}"
    return f"{x:.{nd}f}"


# ============================================================ reference data
def reference_dir() -> Path:
    return Path(str(resources.files("railrec") / "campaign_reference"))


def load_reference(name: str) -> list[dict[str, str]]:
    """Rows of a shipped thesis table (``tab3_4`` …), as dicts of strings."""
    p = reference_dir() / f"{name}.csv"
    with open(p, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def reference_sources() -> dict[str, Any]:
    return json.loads((reference_dir() / "sources.json").read_text(encoding="utf-8"))


def _table_number(t: str) -> tuple[int, ...]:
    return tuple(int(x) for x in t.split("."))


def _refs() -> list[dict[str, Any]]:
    src = reference_sources()
    return sorted(({"file": k, **v} for k, v in src.items() if isinstance(v, dict) and "table" in v),
                  key=lambda v: _table_number(v["table"]))


#: The thesis comparison's analyzers come from the reference data (sources.json names each
#: table's analyzer): the campaign code names none.
_REFS = _refs()
#: (thesis table, analyzer, SNR, metric) of the ch. 3 speed tables
SPEED_REFS: tuple[tuple[str, str, float, str], ...] = tuple(
    (r["table"], r["analyzer"], float(r["snr_db"]), r["metric"]) for r in _REFS
    if r.get("metric") in ("E_mv", "E_Mv_max"))
#: the axle counters the thesis compares (speed, count, computing time), in table order
COUNTERS: tuple[str, ...] = tuple(dict.fromkeys(r[1] for r in SPEED_REFS))
#: the analyzer whose crossing times Tab. 3.7 scores
CROSSING: str = next(r["analyzer"] for r in _REFS if r["table"] == "3.7")
#: the weigh-in-motion analyzer of ch. 6 (Tab. 6.2, 6.4, 6.5)
WEIGHING: str = next(r["analyzer"] for r in _REFS if r["table"] == "6.2")
#: reference table of each counter's computing time (Tab. 3.12, 3.13)
TIMING_REFS: dict[str, str] = {r["analyzer"]: r["file"].removesuffix(".csv") for r in _REFS
                               if r.get("metric") == "time" and r.get("analyzer")}
#: how the report writes an analyzer's name in prose and headings (``name.upper()``)
COUNTER_LABELS: tuple[str, ...] = tuple(a.upper() for a in COUNTERS)
CROSSING_LABEL: str = CROSSING.upper()
WEIGHING_LABEL: str = WEIGHING.upper()


#: SPEC.md "Targets": where the thesis shows less than this (%), the target is this
TARGET_FLOOR_PCT = 0.05


def beats(ours: float, theirs: float) -> bool | None:
    if ours is None or not math.isfinite(ours):
        return None
    return ours <= max(abs(theirs), TARGET_FLOOR_PCT) + 1e-12


def mark(b: bool | None) -> str:
    return "–" if b is None else ("✅" if b else "❌")


# ================================================================== verdicts
#: SPEC.md "Targets": a cell within this factor of the Cramér–Rao bound is "at the bound"
BOUND_FACTOR = 1.15


VERDICTS = ("beats thesis", "at the bound", "behind")


def verdict(ours: float | None, thesis: float, bound: float | None) -> str | None:
    """The verdict of one cell (SPEC "Targets": MAE ≤ max(|thesis|, 0.05 %, 1.15 × B)).

    ``"beats thesis"`` when ``ours ≤ max(|thesis|, 0.05 %)``; else ``"at the bound"`` when
    ``ours ≤ 1.15 × bound``; else ``"behind"``; None without our value. A missing or non-finite
    bound cannot make a cell "at the bound".
    """
    if ours is None or not math.isfinite(ours):
        return None
    if ours <= max(abs(float(thesis)), TARGET_FLOOR_PCT) + 1e-12:
        return "beats thesis"
    if bound is not None and math.isfinite(bound) and bound > 0 \
            and ours <= BOUND_FACTOR * bound + 1e-12:
        return "at the bound"
    return "behind"


def _tally(verdicts: Iterable[str | None]) -> dict[str, int]:
    c = Counter(v for v in verdicts if v is not None)
    return {k: c.get(k, 0) for k in VERDICTS}


def speed_refs() -> dict[str, dict[tuple[str, float], tuple[float, str | None]]]:
    return {tab: {(r["layout"], float(r["speed_mps"])): (float(r["value_pct"]), r.get("mass_t") or None)
                  for r in load_reference(f"tab{tab.replace('.', '_')}")}
            for tab, *_ in SPEED_REFS}


def _ratio_txt(o: float, b: float | None) -> str:
    return "–" if b is None or not math.isfinite(o) or not b else f"{o / b:.2f}"


def _signed_txt(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:+.3f}"


def speed_verdict_section(sts: Mapping[tuple[str, float], Mapping[str, Any]],
                          bounds: Mapping[tuple[str, float], Mapping[str, Mapping[str, float]]],
                          score: dict[str, dict[str, int]], long_rows: list[list[Any]]) -> str:
    """Markdown of the speed comparison (Tab. 3.4–3.6, 3.8–3.11) from :func:`speed_tables`
    outputs ``sts[(analyzer, snr)]``; adds the per-table tallies to ``score`` and one row per
    cell and table to ``long_rows`` (``tables/verdicts.csv``)."""
    refs = speed_refs()
    lines = ["## Speed (thesis Tab. 3.4–3.6, 3.8–3.11)", "",
             "Each cell: our mean absolute error (E_mv, or the worst mass' E_Mv) beside our signed "
             "mean, the thesis' value, the Cramér–Rao bound B of the cell (`bench/bench_bounds.py`: "
             "the MAE of an efficient unbiased estimator on the same noise-free passages; for the "
             "max-over-masses tables the largest bound over the masses) and ours/B. Verdict: "
             f"**beats thesis** (ours ≤ max(|thesis|, {TARGET_FLOOR_PCT} %)), **at the bound** "
             f"(ours ≤ {BOUND_FACTOR} × B) or **behind**; the target is met by the first two. "
             "A thesis value below B can only come from an estimator biased towards the true "
             "speed: the thesis' integer lags at speeds whose delays are whole numbers of "
             "samples (see the thesis-method comparison in `docs/validation/thesis-method/`). "
             "Many thesis cells behave like signed means (negative entries); they are compared "
             "by magnitude."]
    for (an, snr), st in sts.items():
        if not st.get("E_mv"):
            continue
        for tab, a2, s2, metric in SPEED_REFS:
            if a2 != an or s2 != snr:
                continue
            rmap = refs[tab]
            rows, vs, ratios = [], [], []
            for cell in sorted(st["E_mv"], key=lambda c: (layout_sort_key(c[0]), c[1])):
                if cell not in rmap:
                    continue
                th, thm = rmap[cell]
                b = bounds.get(cell, {}).get("mean" if metric == "E_mv" else "max", {}).get(f"speed_{snr:g}")
                if metric == "E_mv":
                    o, M = st["E_mv"][cell], None
                    sg = st.get("E_mv_signed", {}).get(cell)
                else:
                    o, M = st["E_Mv_max"][cell]
                    sg = st.get("E_Mv_max_signed", {}).get(cell)
                v = verdict(o, th, b)
                vs.append(v)
                if b and math.isfinite(o):
                    ratios.append(o / b)
                ours_txt = fmt(o, 3) + (f" (M={M:g})" if M is not None and math.isfinite(M) else "")
                th_txt = f"{th:g}" + (f" (M={thm})" if thm else "")
                rows.append([cell[0], f"{cell[1]:g}", ours_txt, _signed_txt(sg), th_txt,
                             fmt(b, 3) if b else "–", _ratio_txt(o, b), v or "–"])
                long_rows.append([tab, an, snr, metric, cell[0], cell[1], o, sg, th, b,
                                  (o / b) if b else float("nan"), v or ""])
            if not rows:
                continue
            t = _tally(vs)
            key = f"Tab. {tab} ({an.upper()} {metric}, SNR {snr:g} dB)"
            score[key] = {**t, "cells": len(rows)}
            q = np.percentile(ratios, [50, 5, 95]) if ratios else [float("nan")] * 3
            name = {"E_mv": "E_mv [%] (mean over masses)",
                    "E_Mv_max": "max over masses of E_Mv [%] (mass in t)"}[metric]
            behind = [r for r in rows if r[-1] == "behind"]
            lines += ["", f"### {an.upper()}, SNR {snr:g} dB: {name} — vs thesis Tab. {tab}", "",
                      f"**beats thesis {t['beats thesis']}, at the bound {t['at the bound']}, "
                      f"behind {t['behind']}** of {len(rows)} cells; ours/B median {q[0]:.2f} "
                      f"(5–95 %: {q[1]:.2f}–{q[2]:.2f})."]
            hdr = ["layout", "V m/s", "ours %", "ours signed %", "thesis %", "B %", "ours/B", "verdict"]
            if behind:
                lines += ["", "Cells behind:", "", markdown_table(hdr, behind)]
            lines += ["", f"<details><summary>All {len(rows)} cells</summary>", "",
                      markdown_table(hdr, rows), "", "</details>"]
    return "\n".join(lines) + "\n"


#: the signed crossing-time means of :func:`railrec.campaign.tables.time_tables`
SIGNED_KEYS = ("E_mTimax_th_signed", "E_MTimax_th_max_signed", "E_mTimax_signed", "E_MTimax_max_signed")

SIGNED_TIMES_TXT = ("Signed means (\"ours signed\", metrics version 4): the Monte Carlo and mass "
                    "means of (t̂ − t)/t over the same passages as the absolute ones; for the thesis "
                    "definition of the axle eq. 3.6 picks on the first sleeper, for the conservative "
                    "one of each passage's worst axle and sensor. A signed mean near 0 beside the "
                    "absolute one says the errors are noise, not a bias; \"–\": no signed mean for "
                    "that cell. The grid of every layout also shows B and ours/B of the "
                    "thesis-definition value.")


def time_verdict_section(tts: Mapping[float, Mapping[str, Any]],
                         bounds: Mapping[tuple[str, float], Mapping[str, Mapping[str, float]]],
                         score: dict[str, dict[str, int]], long_rows: list[list[Any]]) -> str:
    """Markdown of the crossing-time comparison (of :data:`CROSSING`; Tab. 3.7, L6) from :func:`time_tables`
    outputs ``tts[snr]``, and a grid of every layout's values (no thesis counterpart)."""
    ref = load_reference("tab3_7")
    rmap = {(float(r["snr_db"]), r["metric"], float(r["speed_mps"])): float(r["value_pct"]) for r in ref}
    lines = [f"## {CROSSING_LABEL} crossing times (thesis Tab. 3.7, Layout 6)", "",
             "Two definitions (see the error definitions): *thesis* = eq. 3.2 + 3.6 on the first "
             "sleeper (Monte Carlo mean per axle, then the worst axle), the one Tab. 3.7 uses; "
             "*conservative* = the maximum over axles and sensors per passage before the Monte "
             "Carlo mean (≥ thesis). B = the Cramér–Rao bound of the thesis-definition quantity "
             "(first sleeper, worst axle; mean over the masses, for max E_MTimax the largest over "
             "the masses). Verdicts as for speed, for the thesis definition; the conservative "
             "value (about 1.45 × the thesis definition for an efficient estimator) has no bound "
             "of its own and is only compared with the thesis (its ours/B is shown for scale). "
             + (SIGNED_TIMES_TXT if any(tt.get(k) for tt in tts.values() for k in SIGNED_KEYS)
                else "Signed means: the result rows store |t̂ − t| per axle "
                     "(metrics version 3), so no signed crossing-time mean is shown.")]
    for snr in sorted(tts, reverse=True):
        tt = tts[snr]
        if not tt.get("E_mTimax"):
            continue
        has_sg = any(tt.get(k) for k in SIGNED_KEYS)
        rows = []
        vs: dict[str, list[str | None]] = {"thesis": [], "conservative": []}
        for metric, th_key, cons_key, agg in (("E_mTimax", "E_mTimax_th", "E_mTimax", "mean"),
                                               ("E_MTimax_max", "E_MTimax_th_max", "E_MTimax_max", "max")):
            for v in sorted({k[2] for k in rmap if k[0] == snr and k[1] == metric}):
                cell = ("L6", float(v))
                if cell not in tt.get(cons_key, {}):
                    continue
                th = rmap[(snr, metric, v)]
                b = bounds.get(cell, {}).get(agg, {}).get(f"times_{snr:g}")
                sig = bounds.get(cell, {}).get(agg, {}).get(f"times_ms_{snr:g}")
                o_th = tt.get(th_key, {}).get(cell)
                o_th = o_th[0] if isinstance(o_th, tuple) else o_th
                o_c = tt[cons_key][cell]
                o_c = o_c[0] if isinstance(o_c, tuple) else o_c
                v_th = verdict(o_th, th, b) if o_th is not None else None
                # the conservative quantity has no bound of its own (B is the thesis-definition
                # one, ~1.45x below it): only whether it beats the thesis
                v_c = None if o_c is None or not math.isfinite(o_c) else (
                    "beats thesis" if verdict(o_c, th, None) == "beats thesis" else "not below thesis")
                vs["thesis"].append(v_th)
                vs["conservative"].append(v_c)
                sg_th = tt.get(th_key + "_signed", {}).get(cell, float("nan"))
                sg_c = tt.get(cons_key + "_signed", {}).get(cell, float("nan"))
                row = [metric.replace("_max", " (max over masses)"), f"{v:g}",
                       fmt(o_th if o_th is not None else float("nan"), 3), f"{th:g}",
                       fmt(b, 3) if b else "–", fmt(sig, 3) if sig else "–",
                       _ratio_txt(o_th if o_th is not None else float("nan"), b), v_th or "–",
                       fmt(o_c, 3), _ratio_txt(o_c, b), v_c or "–"]
                if has_sg:  # our signed mean beside each absolute one
                    row.insert(9, _signed_txt(sg_c))
                    row.insert(3, _signed_txt(sg_th))
                rows.append(row)
                long_rows.append(["3.7", CROSSING, snr, metric + " thesis", "L6", v,
                                  o_th if o_th is not None else float("nan"), sg_th, th, b,
                                  (o_th / b) if (b and o_th is not None) else float("nan"), v_th or ""])
                long_rows.append(["3.7", CROSSING, snr, metric + " conservative", "L6", v, o_c,
                                  sg_c, th, b, (o_c / b) if b else float("nan"), v_c or ""])
        caps = []
        if any(x is not None for x in vs["thesis"]):
            t = _tally(vs["thesis"])
            n = sum(t.values())
            score[f"Tab. 3.7 ({CROSSING_LABEL} crossing times L6, SNR {snr:g} dB, thesis definition)"] = {**t, "cells": n}
            caps.append(f"thesis definition: beats thesis {t['beats thesis']}, at the bound "
                        f"{t['at the bound']}, behind {t['behind']} of {n}")
        cons = [x for x in vs["conservative"] if x is not None]
        if cons:
            nb = sum(x == "beats thesis" for x in cons)
            score[f"Tab. 3.7 ({CROSSING_LABEL} crossing times L6, SNR {snr:g} dB, conservative definition; no "
                  f"bound of its own)"] = [nb, len(cons)]
            caps.append(f"conservative definition: beats thesis {nb} of {len(cons)}")
        lines += ["", f"### SNR {snr:g} dB: " + "; ".join(caps)]
        if rows:
            hdr = ["metric", "V m/s", "ours (thesis def.) %", "thesis %", "B %", "B σ ms", "ours/B",
                   "verdict", "ours (conservative) %", "ours/B", "verdict"]
            if has_sg:
                hdr.insert(9, "ours signed %")
                hdr.insert(3, "ours signed %")
            lines += ["", markdown_table(hdr, rows)]
        # every layout, no thesis counterpart
        lays = sorted({k[0] for k in tt["E_mTimax"]}, key=layout_sort_key)
        speeds = sorted({k[1] for k in tt["E_mTimax"]})
        grid = []
        spec = [("E_mTimax thesis", "E_mTimax_th"), ("E_mTimax conservative", "E_mTimax"),
                ("max \\|Δt\\| ms", "ms_max")]
        if has_sg:  # signed means, and the bound of the thesis-definition value with ours/B
            spec[1:1] = [("signed", "E_mTimax_th_signed"), ("B", "bound"), ("ours/B", "ratio")]
            spec.insert(5, ("signed", "E_mTimax_signed"))
        for L_ in lays:
            for label, key in spec:
                if key not in ("bound", "ratio") and not tt.get(key):
                    continue
                if key.endswith("_signed") and not any((L_, v) in tt[key] for v in speeds):
                    continue  # no signed means for this layout (older rows)
                r = [L_, label]
                for v in speeds:
                    b = bounds.get((L_, v), {}).get("mean", {}).get(f"times_{snr:g}")
                    if key in ("bound", "ratio"):
                        o = tt.get("E_mTimax_th", {}).get((L_, v))
                        r.append("–" if not b else fmt(b, 3) if key == "bound" else
                                 _ratio_txt(float("nan") if o is None else o, b))
                        continue
                    val = tt[key].get((L_, v))
                    val = val[0] if isinstance(val, tuple) else val
                    if key.endswith("_signed"):
                        r.append("" if val is None else _signed_txt(val))
                        continue
                    txt = "" if val is None else fmt(val, 3 if key != "ms_max" else 2)
                    if key == "ms_max" and tt.get("excluded", {}).get((L_, v)):
                        txt += f" ({tt['excluded'][(L_, v)]} excl.)"
                    r.append(txt)
                grid.append(r)
        lines += ["", f"<details><summary>Every layout, SNR {snr:g} dB (no thesis counterpart "
                  "outside L6)</summary>", "",
                  markdown_table(["layout", "metric"] + [f"{v:g} m/s" for v in speeds], grid), "",
                  "</details>"]
    return "\n".join(lines) + "\n"


def score_summary_md(score: Mapping[str, Any], plots: Sequence[str]) -> str:
    lines = ["## Summary: ours against the thesis and the Cramér–Rao bound", ""]
    if not score:
        return "\n".join(lines + ["No cell has a thesis counterpart in this campaign."])
    ver = {k: v for k, v in score.items() if isinstance(v, dict)}
    other = {k: v for k, v in score.items() if not isinstance(v, dict)}
    if ver:
        lines += [f"Target per cell (docs/campaign.md, \"Targets and verdicts\"): ours ≤ "
                  f"max(|thesis|, {TARGET_FLOOR_PCT} %, {BOUND_FACTOR} × B), B = the Cramér–Rao "
                  "bound of the cell, for the E_mv tables (3.4, 3.6, 3.8, 3.10) and Tab. 3.7. The "
                  "max-over-masses tables (3.5, 3.9, 3.11) are shown with the same verdicts but are "
                  "no target: a maximum of 5 Monte Carlo means lies above the bound by their "
                  "spread (for an efficient estimator with 50 passages per mass about 1.12 × B on "
                  "average).", ""]
        rows = [[k, str(v["cells"]), str(v["beats thesis"]), str(v["at the bound"]), str(v["behind"]),
                 f"{v['beats thesis'] + v['at the bound']} / {v['cells']}"] for k, v in ver.items()]
        lines.append(markdown_table(["comparison", "cells", "beats thesis", "at the bound (≤ "
                                f"{BOUND_FACTOR}× B)", "behind", "target met"], rows))
    if other:
        rows = [[k, f"{b} / {n}"] for k, (b, n) in other.items()]
        lines += ["", markdown_table(["comparison", "met / cells"], rows)]
    if plots:
        lines += ["", "Plots: " + ", ".join(f"[{p}]({p})" for p in plots)]
    return "\n".join(lines)


def thesis_tab(an: str, snr: float, metric: str = "E_mv") -> str | None:
    return next((t for t, a2, s2, m2 in SPEED_REFS if a2 == an and s2 == snr and m2 == metric), None)


def write_verdicts(out: Path, rows: list[list[Any]]) -> None:
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["table", "analyzer", "snr_db", "metric", "layout", "speed_mps", "ours_pct",
                "ours_signed_pct", "thesis_pct", "bound_pct", "ours_over_bound", "verdict"])
    for r in rows:
        w.writerow(["" if (isinstance(x, float) and not math.isfinite(x)) or x is None else
                    (round(x, 6) if isinstance(x, float) else x) for x in r])
    atomic_bytes(out / "tables" / "verdicts.csv", fh.getvalue().encode("utf-8"))
