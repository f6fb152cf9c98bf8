"""The campaign report: ``report.md``, ``tables/*.csv`` and plots from the result table; refreshing
a committed report.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from railrec.log import logger
from railrec.npzpassage import load_npz
from railrec.campaign.spec import THESIS_LAYOUTS
from railrec.campaign.presets import get_campaign
from railrec.campaign.plan import Plan, plan_campaign
from railrec.campaign.store import (SIGNED_TIME_COLUMNS, Frame, Frame_view, atomic_bytes,
                                    layout_sort_key, read_bounds_csv, speed_tables_from_csv,
                                    time_tables_from_csv)
from railrec.campaign.execute import RunStats, load_clean
from railrec.campaign.tables import cell_stats, count_tables, speed_tables, time_tables
from railrec.campaign.thesis import (BOUND_FACTOR, COUNTERS, CROSSING, TIMING_REFS, WEIGHING,
                                     COUNTER_LABELS, CROSSING_LABEL, WEIGHING_LABEL,
                                     load_reference, score_summary_md, speed_verdict_section,
                                     time_verdict_section, beats, fmt, mark, markdown_table,
                                     speed_refs, thesis_tab, write_verdicts)
from railrec.campaign.plots import save_png, plot_speed, plot_weighing
from railrec.campaign.timing import machine_info
from railrec.campaign.robustness import (HEADER, conditions, is_robust, robustness_rows,
                                         robustness_section)
from railrec.bounds import bounds_of
from railrec.bounds import cell_bounds


# =================================================================== outputs
def write_outputs(plan: Plan, table: Any, out: Path, stats: RunStats | None = None,
                  timing: Mapping[str, Any] | None = None) -> Path:
    """Summary tables (CSV), plots (PNG) and ``report.md``; returns the report path."""
    f = Frame(table)
    (out / "tables").mkdir(exist_ok=True)
    rep = _Report(plan, f, out, stats, timing)
    text = rep.build()
    path = out / "report.md"
    atomic_bytes(path, text.encode("utf-8"))
    return path


class _Report:
    def __init__(self, plan: Plan, f: Frame, out: Path, stats: RunStats | None,
                 timing: Mapping[str, Any] | None):
        self.plan, self.f, self.out, self.stats, self.timing = plan, f, out, stats, timing
        self.c = plan.campaign
        self.full = f  # every row; self.f: the rows the thesis sections use
        self.robust = is_robust(f)
        if self.robust:  # the thesis sections see the healthy passages at constant speed only
            cond = conditions(f)
            self.f = Frame_view(f, np.array([c in ("", "healthy") for c in cond], dtype=bool))
        self.parts: list[str] = []
        self.plots: list[str] = []
        self.score: dict[str, Any] = {}
        self.verdict_rows: list[list[Any]] = []
        self._bounds: dict[tuple[str, float], dict[str, dict[str, float]]] | None = None

    @property
    def bounds(self) -> dict[tuple[str, float], dict[str, dict[str, float]]]:
        """Cramér–Rao bounds per cell (:mod:`railrec.bounds`) of the noise-free passages this
        campaign simulated (read from its simulation cache); else ``tables/bounds.csv``."""
        if self._bounds is None:
            self._bounds = {}
            snrs = sorted({float(x) for g in self.c.groups if set(COUNTERS) & set(g.analyzers)
                           for x in g.snrs_db if x is not None}, reverse=True)
            items = []
            sims_dir = self.out / "cache" / "sims"
            if snrs:
                for sim in self.plan.sims.values():
                    if not (sims_dir / f"{sim.key}.npz").exists():
                        continue
                    if sim.acceleration_mps2 or sim.profile is not None:
                        continue  # the bound is of constant-speed passages
                    p = load_clean(sim, str(sims_dir))
                    if not (p.truth or {}).get("speed_mps"):
                        continue
                    try:
                        items.append(((sim.layout.name, sim.speed_mps), bounds_of(p, snrs)))
                    except (ValueError, np.linalg.LinAlgError) as err:
                        logger.debug("bound of %s: %s", sim.key, err)
            if items:
                self._bounds = cell_bounds(items)
            elif (self.out / "tables" / "bounds.csv").exists():
                self._bounds = read_bounds_csv(self.out / "tables" / "bounds.csv")
        return self._bounds

    # ------------------------------------------------------------ helpers
    def add(self, *s: str) -> None:
        self.parts.extend(s)

    def write_csv(self, name: str, header: list[str], rows: Iterable[Sequence[Any]]) -> None:
        fh = io.StringIO(newline="")
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            w.writerow(["" if (isinstance(x, float) and not math.isfinite(x)) else
                        (round(x, 6) if isinstance(x, float) else x) for x in r])
        atomic_bytes(self.out / "tables" / f"{name}.csv", fh.getvalue().encode("utf-8"))

    def layouts(self, m: np.ndarray | None = None) -> list[str]:
        return sorted(self.f.unique("layout", m), key=layout_sort_key)

    # --------------------------------------------------------------- build
    def build(self) -> str:
        c, f = self.c, self.f
        self.add(f"# Validation campaign `{c.name}`", "")
        if c.description:
            self.add(c.description, "")
        self.add(self._overview(), "")
        self.add(DEFINITIONS, "")
        has_counters = f.n and np.isin(f["analyzer"], list(COUNTERS)).any()
        has_speed_grid = has_counters and np.any(np.isfinite(f["snr_db"].astype(float)))
        body: list[str] = []
        if has_speed_grid:
            body.append(self._speed_section())
            body.append(self._time_section())
            body.append(self._count_section())
        if f.n and (f["analyzer"] == WEIGHING).any():
            body.append(self._weighing_section())
        if self.timing:
            body.append(self._timing_section())
        if self.robust:
            body.append(self._robustness_section())
        rec = self._recommendation()
        summary = self._score_summary()
        self.add(summary, "", rec, "")
        self.add(*body)
        failures = self._failures()
        if failures:
            self.add(failures)
        return "\n".join(self.parts).rstrip() + "\n"

    def _robustness_section(self) -> str:
        rows = robustness_rows(self.full)
        self.write_csv("robustness", list(HEADER), rows)
        return robustness_section(rows, markdown_table)

    def _overview(self) -> str:
        s, f = self.stats, self.f
        lines = ["## Run", ""]
        rows = [["groups", ", ".join(f"`{g.name}`" for g in self.c.groups)],
                ["simulations (noise-free, cached)", str(len(self.plan.sims))],
                ["units of work", str(len(self.plan.units))],
                ["result rows (cell × SNR × iteration × analyzer)", str(f.n)]]
        if s is not None:
            rows += [["jobs", str(s.jobs)],
                     ["wall time this run", f"{s.wall_seconds / 60:.2f} min"],
                     ["simulations run / units run this run", f"{s.sims_run} / {s.units_run}"]]
            if s.estimate_seconds is not None:
                rows.append(["estimated wall time at start", f"{s.estimate_seconds / 60:.2f} min"])
        rows.append(["machine", machine_info()])
        versions = ", ".join(f"{n} {d.get('version', '?')}" for n, d in
                             sorted(self.plan.fingerprint.items()) if isinstance(d, Mapping))
        if versions:
            rows.append(["analyzer versions", versions])
        for g in self.c.groups:
            rows.append([f"group `{g.name}`",
                         f"{len(g.layouts)} layouts × {len(g.speeds_mps)} speeds × "
                         f"{len(g.masses_t)} masses × {len(g.lowpass_hz)} f_n × "
                         f"{len(g.cog_offsets_m)} CoG × {len(g.snrs_db)} SNR; iterations "
                         f"{g.iterations} (speed/times/{WEIGHING_LABEL}), {max(g.iterations, g.count_iterations)}"
                         f" (axle count); analyzers {', '.join(g.analyzers)}"])
        lines.append(markdown_table(["", ""], rows))
        lines += ["", "Files: `results.parquet` / `results.csv` (tidy, one row per cell, SNR, "
                  "iteration and analyzer), `tables/*.csv`, `*.png`."]
        return "\n".join(lines)

    # --------------------------------------------------------------- speed
    def _speed_section(self) -> str:
        f = self.f
        sts: dict[tuple[str, float], dict[str, Any]] = {}
        for an in COUNTERS:
            for snr in (8.0, 4.0) + tuple(x for x in f.unique("snr_db", f.mask(analyzer=an))
                                          if math.isfinite(x) and x not in (8.0, 4.0)):
                st = speed_tables(f, an, snr)
                if not st["E_mv"]:
                    continue
                sts[(an, snr)] = st
                lays = sorted({k[0] for k in st["E_mv"]}, key=layout_sort_key)
                speeds = sorted({k[1] for k in st["E_mv"]})
                self.write_csv(f"speed_{an}_snr{snr:g}", ["layout", "speed_mps", "E_mv_pct",
                                                          "E_Mv_max_pct", "E_Mv_max_mass_t",
                                                          "E_mv_signed_pct", "n_iter", "no_speed",
                                                          "E_Mv_max_signed_pct"],
                               [[L_, v, st["E_mv"][(L_, v)], *st["E_Mv_max"][(L_, v)],
                                 st["E_mv_signed"][(L_, v)], st["n_iter"][(L_, v)],
                                 st["no_speed"][(L_, v)], st["E_Mv_max_signed"][(L_, v)]]
                                for L_ in lays for v in speeds if (L_, v) in st["E_mv"]])
        text = speed_verdict_section(sts, self.bounds, self.score, self.verdict_rows)
        info = {}
        for L_ in self.f.unique("layout"):
            sel = self.f["layout"] == L_
            info[L_] = (int(self.f["n_sleepers"][sel][0]), float(self.f["length_m"][sel][0]))
        self.plots += plot_speed(sts, self.bounds, self.out, info)
        return text

    def _time_section(self) -> str:
        f = self.f
        if not (f["analyzer"] == CROSSING).any():
            return ""
        tts = {}
        for snr in sorted({x for x in f.unique("snr_db", f.mask(analyzer=CROSSING)) if math.isfinite(x)},
                          reverse=True):
            tt = time_tables(f, snr)
            if not tt["E_mTimax"]:
                continue
            tts[snr] = tt
            lays = sorted({k[0] for k in tt["E_mTimax"]}, key=layout_sort_key)
            speeds = sorted({k[1] for k in tt["E_mTimax"]})
            nan2 = (float("nan"), float("nan"))
            # the signed means (metrics version 4) follow the old columns, only when present
            signed = [k for k in SIGNED_TIME_COLUMNS if tt.get(k)]
            self.write_csv(f"crossing_times_{CROSSING}_snr{snr:g}", ["layout", "speed_mps", "E_mTimax_pct",
                                                              "E_MTimax_max_pct", "mass_t", "max_abs_ms",
                                                              "excluded_wrong_count", "E_mTimax_thesis_pct",
                                                              "E_MTimax_thesis_max_pct", "thesis_mass_t"]
                           + [SIGNED_TIME_COLUMNS[k] for k in signed],
                           [[L_, v, tt["E_mTimax"][(L_, v)], *tt["E_MTimax_max"][(L_, v)], tt["ms_max"][(L_, v)],
                             tt["excluded"][(L_, v)], tt["E_mTimax_th"].get((L_, v), float("nan")),
                             *tt["E_MTimax_th_max"].get((L_, v), nan2)]
                            + [tt[k].get((L_, v), float("nan")) for k in signed]
                            for L_ in lays for v in speeds if (L_, v) in tt["E_mTimax"]])
        text = time_verdict_section(tts, self.bounds, self.score, self.verdict_rows)
        self.plots += self._plot_convergence()
        return text

    def _count_section(self) -> str:
        f = self.f
        lines = ["## Axle counting (thesis eq. 3.5, Fig. 3.14–3.16, 3.38–3.43)", "",
                 "E_N [%] = wrong counts / passages, worst mass per cell; the cell shows "
                 "`E_N (wrong/passages)`. The thesis gives figures, not tables: "
                 f"{COUNTER_LABELS[0]} (SNR 8 dB) counts wrongly above 60 m/s on every layout; "
                 f"{COUNTER_LABELS[1]} fails at 70/80 m/s (8 dB) and "
                 "60/80 m/s (4 dB) on two-sleeper layouts, above 60 m/s on layouts 5–10 and never on "
                 "layouts 11–16. Target: zero wrong counts at SNR 4 dB for every layout."]
        for an in COUNTERS:
            for snr in sorted({x for x in f.unique("snr_db", f.mask(analyzer=an)) if math.isfinite(x)},
                              reverse=True):
                ct = count_tables(f, an, snr)
                if not ct["E_N_max"]:
                    continue
                lays = sorted({k[0] for k in ct["E_N_max"]}, key=layout_sort_key)
                speeds = sorted({k[1] for k in ct["E_N_max"]})
                self.write_csv(f"count_{an}_snr{snr:g}", ["layout", "speed_mps", "E_N_max_pct", "wrong",
                                                          "passages"],
                               [[L_, v, ct["E_N_max"][(L_, v)], ct["wrong"][(L_, v)], ct["n"][(L_, v)]]
                                for L_ in lays for v in speeds if (L_, v) in ct["E_N_max"]])
                rows = []
                zero = sum(1 for k in ct["wrong"] if ct["wrong"][k] == 0)
                for L_ in lays:
                    rows.append([L_] + [("" if (L_, v) not in ct["n"] else
                                         f"{fmt(ct['E_N_max'][(L_, v)], 1)} ({ct['wrong'][(L_, v)]}/{ct['n'][(L_, v)]})"
                                         + ("" if ct["wrong"][(L_, v)] == 0 else " ❌"))
                                        for v in speeds])
                n_pass = sum(ct["n"].values())
                lines += ["", f"### {an.upper()}, SNR {snr:g} dB: {zero} of {len(ct['wrong'])} cells "
                          f"without a wrong count ({sum(ct['wrong'].values())} wrong of {n_pass} passages)",
                          "", markdown_table(["layout"] + [f"{v:g} m/s" for v in speeds], rows)]
                self.score[f"axle count {an.upper()} SNR {snr:g} dB (cells with 0 wrong)"] = \
                    [zero, len(ct["wrong"])]
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------- weigh-in-motion
    def _weighing_section(self) -> str:
        f = self.f
        m = f.mask(analyzer=WEIGHING)
        lines = ["## Weigh-in-motion (thesis ch. 6)", "",
                 "e_max [%] (eq. 6.1) against the static wheel loads; mass error [%] of the vehicle; "
                 "CoG errors in mm. Noise-free records low-passed at f_n as in the thesis. "
                 "The thesis' worst case over its Tab. 6.1 grid is 1.9 % (V = 40 m/s, M = 50 t, "
                 "f_n = 10 Hz); target ≤ 0.5 %, mass ≤ 0.25 %, CoG lateral ≤ 5 mm."]
        rows_all = []
        for i in np.nonzero(m)[0]:
            rows_all.append([f["group"][i], f["layout"][i], f["speed_mps"][i], f["mass_t"][i],
                             f["lowpass_hz"][i], f["xb_m"][i], f["yb_m"][i], f["snr_db"][i],
                             f["e_max_pct"][i], f["mass_err_pct"][i], 1e3 * f["cog_x_err_m"][i],
                             1e3 * f["cog_y_err_m"][i], f["status"][i]])
        self.write_csv(WEIGHING, ["group", "layout", "speed_mps", "mass_t", "lowpass_hz", "xb_m", "yb_m",
                               "snr_db", "e_max_pct", "mass_err_pct", "cog_x_err_mm", "cog_y_err_mm",
                               "status"], rows_all)
        e = f["e_max_pct"][m].astype(float)
        miss = np.nonzero(m)[0][~np.isfinite(e)]
        if miss.size:
            lines += ["", f"**{miss.size} {WEIGHING_LABEL} cell(s) without a wheel-by-wheel estimate** (the axle "
                      f"count upstream was wrong or {WEIGHING_LABEL} failed); they count as not beaten:"]
            for i in miss[:12]:
                lines.append(f"- `{f['group'][i]}` {f['layout'][i]}, V = {f['speed_mps'][i]:g} m/s, "
                             f"M = {f['mass_t'][i]:g} t, f_n = {f['lowpass_hz'][i]:g} Hz: "
                             f"{f['status'][i]} {f['error'][i]}".rstrip())
        if np.any(np.isfinite(e)):
            i = np.nonzero(m)[0][int(np.nanargmax(e))]
            worst = float(np.nanmax(e))
            b = beats(worst, 1.9)
            lines += ["", f"Worst e_max over all {WEIGHING_LABEL} cells: **{fmt(worst)} %** at V = "
                      f"{f['speed_mps'][i]:g} m/s, M = {f['mass_t'][i]:g} t, f_n = "
                      f"{f['lowpass_hz'][i]:g} Hz, {f['layout'][i]} — thesis 1.9 % {mark(b)}; "
                      f"target 0.5 % {mark(worst <= 0.5)}.",
                      f"Worst mass error (cells with an estimate): "
                      f"{fmt(float(np.nanmax(np.abs(f['mass_err_pct'][m][np.isfinite(e)]))), 3)} %; "
                      f"worst CoG error x / y: "
                      f"{fmt(1e3 * float(np.nanmax(f['cog_x_err_m'][m])), 1)} / "
                      f"{fmt(1e3 * float(np.nanmax(f['cog_y_err_m'][m])), 1)} mm."]
            self.score[f"{WEIGHING_LABEL} worst e_max vs thesis 1.9 % (cells with an estimate)"] = [int(bool(b)), 1]
            self.score[f"{WEIGHING_LABEL} cells with a wheel-by-wheel estimate"] = [int(m.sum()) - int(miss.size),
                                                                      int(m.sum())]
        else:
            lines += ["", f"**No {WEIGHING_LABEL} estimate succeeded** (see failures below)."]
        # e_max per V × M for each f_n (main grid = group with >1 f_n, or any)
        groups = list(dict.fromkeys(f["group"][m].tolist()))
        for g in groups:
            gm = m & (f["group"] == g)
            lays = self.layouts(gm)
            fns = f.unique("lowpass_hz", gm)
            speeds = f.unique("speed_mps", gm)
            masses = f.unique("mass_t", gm)
            cogs = sorted({(float(a), float(b)) for a, b in zip(f["xb_m"][gm], f["yb_m"][gm])})
            if len(cogs) > 1:
                lines += self._cog_table(g, gm, cogs, speeds)
                continue
            if len(lays) > 1:
                rows = []
                for L_ in lays:
                    r = [L_]
                    for v in speeds:
                        sel = gm & (f["layout"] == L_) & (f["speed_mps"] == v)
                        r.append(fmt(float(np.nanmax(f["e_max_pct"][sel])) if np.any(
                            np.isfinite(f["e_max_pct"][sel].astype(float))) else float("nan")))
                    rows.append(r)
                lines += ["", f"### `{g}`: e_max [%] per layout × speed (max over masses; thesis "
                          "Fig. 6.4–6.7: < 1 % with two sleepers … < 0.6 % with five)", "",
                          markdown_table(["layout"] + [f"{v:g} m/s" for v in speeds], rows)]
                continue
            for fn in fns:
                rows = []
                for M in masses:
                    r = [f"{M:g} t"]
                    for v in speeds:
                        sel = gm & (f["mass_t"] == M) & (f["speed_mps"] == v) & (
                            (f["lowpass_hz"] == fn) if math.isfinite(fn) else np.isnan(f["lowpass_hz"]))
                        vals = f["e_max_pct"][sel].astype(float)
                        r.append(fmt(float(np.nanmax(vals))) if np.any(np.isfinite(vals)) else "–")
                    rows.append(r)
                lines += ["", f"### `{g}`: e_max [%], f_n = {fn:g} Hz, layout {', '.join(lays)}", "",
                          markdown_table(["M \\ V"] + [f"{v:g} m/s" for v in speeds], rows)]
            lines += self._tab62(gm)
        self.plots += self._plot_weighing(m)
        return "\n".join(lines) + "\n"

    def _tab62(self, gm: np.ndarray) -> list[str]:
        f = self.f
        sel = gm & (f["speed_mps"] == 40.0) & (f["mass_t"] == 50.0)
        if not sel.any():
            return []
        ref = load_reference("tab6_2")
        rows = []
        beat = total = 0
        for r in ref:
            fn = float(r["lowpass_hz"])
            s2 = sel & (f["lowpass_hz"] == fn)
            if not s2.any():
                continue
            if not f["wheel_err_pct"][s2][0]:
                total += 1
                rows.append([f"{fn:g}", r["wheel"], "no estimate", r["error_pct"], mark(False)])
                continue
            we = json.loads(f["wheel_err_pct"][s2][0])
            k = int(r["axle"]) - 1
            if k >= len(we[r["rail"]]):
                continue
            ours = abs(we[r["rail"]][k])
            b = beats(ours, float(r["error_pct"]))
            beat += bool(b)
            total += 1
            rows.append([f"{fn:g}", r["wheel"], fmt(ours, 3), r["error_pct"], mark(b)])
        if not rows:
            return []
        self.score[f"Tab. 6.2 ({WEIGHING_LABEL} per wheel, V 40 m/s, M 50 t)"] = [beat, total]
        return ["", f"### Tab. 6.2: per-wheel error at V = 40 m/s, M = 50 t: **beaten in {beat} of "
                f"{total}**", "", markdown_table(["f_n Hz", "wheel", "ours |e| %", "thesis %", ""], rows)]

    def _cog_table(self, g: str, gm: np.ndarray, cogs: list[tuple[float, float]],
                   speeds: list[float]) -> list[str]:
        f = self.f
        lateral = any(b != 0 for _, b in cogs)
        ref = load_reference("tab6_5" if lateral else "tab6_4")
        key = "yb_m" if lateral else "xb_m"
        rmap = {(float(r[key]), float(r["speed_mps"])): float(r["e_max_pct"]) for r in ref}
        rows = []
        beat = total = 0
        for xb, yb in cogs:
            off = yb if lateral else xb
            r = [f"{'Y' if lateral else 'X'}_b = {off:g} m"]
            for v in speeds:
                sel = gm & (f["xb_m"] == xb) & (f["yb_m"] == yb) & (f["speed_mps"] == v)
                e = f["e_max_pct"][sel].astype(float)
                ours = float(np.nanmax(e)) if np.any(np.isfinite(e)) else float("nan")
                cx = 1e3 * float(np.nanmax(f["cog_x_err_m"][sel])) if sel.any() else float("nan")
                cy = 1e3 * float(np.nanmax(f["cog_y_err_m"][sel])) if sel.any() else float("nan")
                txt = f"{fmt(ours)}"
                if (off, v) in rmap:
                    b = beats(ours, rmap[(off, v)])
                    beat += bool(b)
                    total += 1
                    txt += f" / {rmap[(off, v)]:g} {mark(b)}"
                txt += f"; CoG Δx {fmt(cx, 1)} Δy {fmt(cy, 1)} mm"
                r.append(txt)
            rows.append(r)
        tab = "6.5" if lateral else "6.4"
        if total:
            self.score[f"Tab. {tab} ({WEIGHING_LABEL} e_max with CoG offsets)"] = [beat, total]
        return ["", f"### `{g}`: e_max [%] with car-body CoG offsets vs thesis Tab. {tab}"
                + (f": **beaten in {beat} of {total}**" if total else ""), "",
                markdown_table(["offset"] + [f"{v:g} m/s" for v in speeds], rows)]

    # -------------------------------------------------------------- timing
    def _timing_section(self) -> str:
        t = self.timing or {}
        ref = {an: {r["layout"]: r for r in load_reference(TIMING_REFS[an])} for an in COUNTERS}
        rat = {r["task"]: (float(r["ratio_min"]), float(r["ratio_max"])) for r in load_reference("tab3_14")}
        rows = []
        ratios: dict[str, list[float]] = defaultdict(list)
        for lay, r in t.get("layouts", {}).items():
            cells = [f"{lay} ({r['n_sleepers']})"]
            for an in COUNTERS:
                x = r.get(an, {})
                th = ref[an].get(lay)
                for k, rk in (("total_s", "total_s"), ("crossing_times_speed_s", "crossing_times_speed_s"),
                              ("detection_s", "detection_s")):
                    ours = x.get(k, float("nan"))
                    cells.append(f"{fmt(1e3 * ours, 2)}" + (f" / {1e3 * float(th[rk]):g}" if th else ""))
            for k in ("total_s", "crossing_times_speed_s", "detection_s"):
                a, b = r.get(COUNTERS[1], {}).get(k), r.get(COUNTERS[0], {}).get(k)
                if a and b and math.isfinite(a) and math.isfinite(b) and b > 0:
                    ratios[k].append(a / b)
            rows.append(cells)
        lines = [f"## Computing time: {COUNTER_LABELS[0]} vs {COUNTER_LABELS[1]} (thesis Tab. 3.12–3.14)", "",
                 f"One Manchester-wagon passage, V = {t.get('speed_mps', 0):g} m/s, M = "
                 f"{t.get('mass_t', 0):g} t, SNR {t.get('snr_db', 0):g} dB, median of "
                 f"{t.get('repeats', 0)} noisy repeats, on {t.get('machine', '?')}. Cells: **ours / "
                 "thesis** in ms (thesis: MATLAB on an i7-4700HQ). The per-task split comes from "
                 "profiling the analyzer's detection kernels; it is approximate.", "",
                 markdown_table(["layout (sleepers)"] + [f"{lab} {col}" for lab in COUNTER_LABELS for col in
                                                      ("total", "times & speed", "detection")],
                                rows), ""]
        rrows = []
        for k, task in (("total_s", "total"), ("detection_s", "detection"),
                        ("crossing_times_speed_s", "crossing_times_speed")):
            v = ratios.get(k, [])
            lo, hi = rat.get(task, (float("nan"), float("nan")))
            rrows.append([task, f"{min(v):.2f} ÷ {max(v):.2f}" if v else "–", f"{lo:g} ÷ {hi:g}"])
        lines += [f"Tab. 3.14 form: ratio {COUNTER_LABELS[1]} / {COUNTER_LABELS[0]}", "", markdown_table(["task", "ours", "thesis"], rrows)]
        self.write_csv("timing", ["layout", "n_sleepers", "analyzer", "total_s", "crossing_times_speed_s",
                                  "detection_s"],
                       [[lay, r["n_sleepers"], an, r[an].get("total_s"), r[an].get("crossing_times_speed_s"),
                         r[an].get("detection_s")] for lay, r in t.get("layouts", {}).items() for an in COUNTERS
                        if an in r])
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------ recommendation
    def _recommendation(self) -> str:
        f = self.f
        crit = self.c.recommendation
        lines = ["## Layout recommendation", ""]
        if not f.n:
            return "\n".join(lines + ["No results."])
        lays = self.layouts(np.isin(f["analyzer"], list(COUNTERS)) | (f["analyzer"] == WEIGHING))
        info = []
        for L_ in lays:
            lm = f["layout"] == L_
            row: dict[str, Any] = {"layout": L_, "n": int(f["n_sleepers"][lm][0]),
                                   "length": float(f["length_m"][lm][0])}
            worst_speed = 0.0
            have_speed = False
            for an in COUNTERS:
                for snr in f.unique("snr_db", lm & (f["analyzer"] == an)):
                    if not math.isfinite(snr):
                        continue
                    st = speed_tables(Frame_view(f, lm), an, snr)
                    if st["E_mv"]:
                        have_speed = True
                        worst_speed = max(worst_speed, max(v for v, _ in st["E_Mv_max"].values()))
            row["speed"] = worst_speed if have_speed else float("nan")
            cm = lm & np.isin(f["analyzer"], list(COUNTERS)) & np.isfinite(f["snr_db"].astype(float))
            row["count"] = 100.0 * float(np.mean(~f["count_ok"][cm].astype(bool))) if cm.any() else float("nan")
            row["wrong"] = int(np.sum(~f["count_ok"][cm].astype(bool))) if cm.any() else 0
            wm = lm & (f["analyzer"] == WEIGHING)
            e = f["e_max_pct"][wm].astype(float)
            row["weighing"] = float(np.nanmax(e)) if np.any(np.isfinite(e)) else float("nan")
            ok = True
            for k, lim in (("speed", crit.speed_pct), ("weighing", crit.weighing_pct)):
                if math.isfinite(row[k]) and row[k] > lim:
                    ok = False
            if math.isfinite(row["count"]) and row["count"] > crit.count_pct:
                ok = False
            if wm.any() and not math.isfinite(row["weighing"]):
                ok = False
            row["ok"] = ok
            info.append(row)
        self.write_csv("layouts", ["layout", "n_sleepers", "length_m", "worst_speed_err_pct",
                                   "count_err_pct", "wrong_counts", f"{WEIGHING}_e_max_pct", "meets_criteria"],
                       [[r["layout"], r["n"], r["length"], r["speed"], r["count"], r["wrong"], r["weighing"], r["ok"]]
                        for r in info])
        crit_txt = (f"worst max-over-masses speed error (E_Mv, any analyzer, SNR, speed) ≤ {crit.speed_pct:g} %, "
                    f"axle-count error rate ≤ {crit.count_pct:g} % and {WEIGHING_LABEL} e_max ≤ {crit.weighing_pct:g} % "
                    "(where measured)")
        good = sorted([r for r in info if r["ok"]], key=lambda r: (r["n"], r["length"],
                                                                   r["speed"] if math.isfinite(r["speed"]) else 0))
        if good:
            best = good[0]
            lines.append(f"**Recommended: {best['layout']}** ({best['n']} sleepers, {best['length']:.1f} m): "
                         f"the fewest sensors (then the shortest site) that meet the criteria: {crit_txt}. "
                         f"Its worst speed error is {fmt(best['speed'])} %, axle-count error rate "
                         f"{fmt(best['count'], 2)} % ({best['wrong']} wrong), {WEIGHING_LABEL} e_max "
                         f"{fmt(best['weighing'])} %.")
            alt = [r for r in good[1:] if r["n"] == best["n"]]
            if alt:
                lines.append(f"Same sensor count, also meeting the criteria: "
                             f"{', '.join(r['layout'] for r in alt)}.")
        else:
            lines.append(f"**No layout meets the criteria** ({crit_txt}).")
            ranked = sorted(info, key=lambda r: (r["wrong"], r["speed"] if math.isfinite(r["speed"]) else 1e9))
            if ranked:
                lines.append(f"Closest: {ranked[0]['layout']} (worst speed error {fmt(ranked[0]['speed'])} %, "
                             f"{ranked[0]['wrong']} wrong counts, {WEIGHING_LABEL} e_max "
                             f"{fmt(ranked[0]['weighing'])} %).")
        lines.append("The thesis recommends Layout 3 (two sleepers 1.8 m apart) for speed and detection "
                     f"(§3.3.1) and Layout 7 (three sleepers, 1.8 m spacing) for {WEIGHING_LABEL} (§6.1.1).")
        rows = [[r["layout"], str(r["n"]), f"{r['length']:.1f}", fmt(r["speed"]), fmt(r["count"], 2),
                 str(r["wrong"]), fmt(r["weighing"]), "yes" if r["ok"] else "no"] for r in info]
        lines += ["", markdown_table(["layout", "sleepers", "length m", "worst speed err %", "count err %",
                                 "wrong counts", f"{WEIGHING_LABEL} e_max %", "meets"], rows)]
        return "\n".join(lines)

    def _score_summary(self) -> str:
        if self.verdict_rows:
            write_verdicts(self.out, self.verdict_rows)
        return score_summary_md(self.score, self.plots)

    def _failures(self) -> str:
        f = self.full
        lines = []
        if self.stats and self.stats.sims_failed:
            lines += ["## Failed simulations", ""]
            for k, e in list(self.stats.sims_failed.items())[:20]:
                lines.append(f"- `{k}`: {e}")
        if f.n:
            bad = f["status"] == "failed"
            if bad.any():
                lines += ["", "## Analyzer failures", "",
                          f"{int(bad.sum())} of {f.n} analyzer runs failed. First messages:", ""]
                seen = list(dict.fromkeys(f"{a}: {e}" for a, e in zip(f["analyzer"][bad], f["error"][bad])))
                lines += [f"- {s}" for s in seen[:10]]
        return "\n".join(lines)

    # --------------------------------------------------------------- plots
    def _plot_convergence(self) -> list[str]:
        """Monte Carlo convergence (thesis Fig. 3.21/3.24): running E_mTimax (thesis definition)
        and E_mv vs the number of iterations, with the thesis' Tab. 3.7 / speed-table values and
        the bounds drawn at the right end. Layout 6 (the layout of Tab. 3.7) when present."""
        # lazy: start-up (matplotlib)
        import matplotlib

        matplotlib.use("Agg")
        # lazy: start-up (matplotlib.pyplot)
        import matplotlib.pyplot as plt
        from matplotlib.ticker import MaxNLocator

        f = self.f
        m = f.mask(analyzer=CROSSING, phase="speed") & np.isfinite(f["snr_db"].astype(float))
        if not m.any():
            return []
        lays = self.layouts(m)
        lay = "L6" if "L6" in lays else lays[0]
        snr = max(x for x in f.unique("snr_db", m) if math.isfinite(x))
        m &= (f["layout"] == lay) & (f["snr_db"] == snr)
        m &= f["group"] == f["group"][np.flatnonzero(m)[0]]      # one group: at most its speeds
        tab37 = {(float(r["snr_db"]), float(r["speed_mps"])): float(r["value_pct"])
                 for r in load_reference("tab3_7") if r["metric"] == "E_mTimax"} if lay == "L6" else {}
        tab = thesis_tab(CROSSING, snr)
        spd = speed_refs()[tab] if tab else {}
        first = f.cols.get("t_err_first_pct")
        fig, axs = plt.subplots(1, 2, figsize=(11, 4.0))
        n_max = 1
        for ci, v in enumerate(f.unique("speed_mps", m)):
            sv = m & (f["speed_mps"] == v)
            its = f["it"][sv]
            n_it = int(its.max()) + 1
            n_max = max(n_max, n_it)
            x_it = np.arange(1, n_it + 1)
            # left: running Monte Carlo mean of each axle's first-sleeper error, worst axle (eq.
            # 3.2 + 3.6) per mass, then the mean over masses
            run_t = []
            if first is not None:
                for M in np.unique(f["mass_t"][sv]):
                    mm = np.flatnonzero(sv & (f["mass_t"] == M))
                    lists = {int(f["it"][i]): json.loads(first[i]) for i in mm if first[i]}
                    if not lists:
                        continue
                    n_ax = Counter(len(x) for x in lists.values()).most_common(1)[0][0]
                    acc = np.zeros(n_ax)
                    cnt = 0
                    r = np.full(n_it, np.nan)
                    for it in range(n_it):
                        x = lists.get(it)
                        if x is not None and len(x) == n_ax:
                            acc += np.asarray(x, float)
                            cnt += 1
                        if cnt:
                            r[it] = float(np.max(acc / cnt))
                    run_t.append(r)
            if run_t:  # exactly right estimates (0) drawn at the 1e-3 % floor of the log axis
                axs[0].plot(x_it, np.maximum(np.nanmean(np.array(run_t), axis=0), 1e-3),
                            color=f"C{ci % 10}", label=f"{v:g} m/s")
            # right: running E_mv (no speed estimate counts as 100 %)
            vals = np.abs(f["speed_err_pct"][sv].astype(float))
            vals = np.where(np.isfinite(vals), vals, 100.0)
            run = []
            for M in np.unique(f["mass_t"][sv]):
                mm = f["mass_t"][sv] == M
                x = np.full(n_it, np.nan)
                x[its[mm]] = vals[mm]
                ok = np.isfinite(x)
                run.append(np.cumsum(np.where(ok, x, 0.0)) / np.maximum(1, np.cumsum(ok)))
            axs[1].plot(x_it, np.maximum(np.nanmean(np.array(run), axis=0), 1e-3), color=f"C{ci % 10}",
                        label=f"{v:g} m/s")
            # thesis values and bounds as short segments at the right end
            b = self.bounds.get((lay, float(v)), {}).get("mean", {})
            seg = [n_it * 1.03, n_it * 1.13]
            for ax, th, bd in ((axs[0], tab37.get((snr, float(v))), b.get(f"times_{snr:g}")),
                               (axs[1], spd.get((lay, float(v)), (None,))[0], b.get(f"speed_{snr:g}"))):
                if th is not None:
                    ax.plot(seg, [abs(th)] * 2, "--", color=f"C{ci % 10}", lw=1.2)
                if bd:
                    ax.plot(seg, [bd] * 2, ":", color=f"C{ci % 10}", lw=2.0)
        axs[0].set_ylabel("running E_mTimax, thesis definition [%]")
        axs[1].set_ylabel("running E_mv [%]")
        for ax in axs:
            ax.set_xlabel("Monte Carlo iterations")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlim(0.5, n_max * 1.15)
            ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
            ax.plot([], [], "--", color="0.3", label="thesis (right end)")
            ax.plot([], [], ":", color="0.3", lw=2, label="bound B (right end)")
            ax.legend(fontsize=6.5, ncol=2)
        refs = ["Tab. 3.7"] if tab37 else []
        if tab:
            refs.append(f"Tab. {tab}")
        fig.suptitle(f"{CROSSING_LABEL} Monte Carlo convergence, {lay}, SNR {snr:g} dB (cf. thesis Fig. 3.21/3.24;"
                     f" thesis values {', '.join(refs) or '–'})", fontsize=10)
        fig.tight_layout()
        name = f"convergence_{CROSSING}.png"
        save_png(fig, self.out / name)
        plt.close(fig)
        return [name]

    def _plot_weighing(self, m: np.ndarray) -> list[str]:
        return plot_weighing(self.f, m, self.out)


def _sections(text: str) -> list[str]:
    """Split markdown at its level-2 headings (each part starts with its heading)."""
    parts, cur = [], []
    for line in text.splitlines():
        if line.startswith("## ") and cur:
            parts.append("\n".join(cur).rstrip() + "\n")
            cur = []
        cur.append(line)
    if cur:
        parts.append("\n".join(cur).rstrip() + "\n")
    return parts


def refresh_report(out: str | Path) -> Path:
    """Rebuild a committed report's comparison from its ``tables/`` (for reports whose result
    rows are not kept, e.g. the 67-min thesis-ch3 run): the error definitions, the speed and
    crossing-time sections with the bound and the verdict of every cell (bounds from
    ``tables/bounds.csv``, written by ``bench/bench_bounds.py``), the summary, ``tables/
    verdicts.csv`` and the plots that the tables determine (speed, weighing). Other sections and
    the convergence plot (it needs the result rows) are kept as they are."""
    out = Path(out)
    tables = out / "tables"
    report = out / "report.md"
    bounds = read_bounds_csv(tables / "bounds.csv") if (tables / "bounds.csv").exists() else {}
    sts: dict[tuple[str, float], dict[str, Any]] = {}
    for an in COUNTERS:
        for snr in (8.0, 4.0):
            p = tables / f"speed_{an}_snr{snr:g}.csv"
            if p.exists():
                sts[(an, snr)] = speed_tables_from_csv(p)
    tts = {snr: time_tables_from_csv(tables / f"crossing_times_{CROSSING}_snr{snr:g}.csv")
           for snr in (8.0, 4.0) if (tables / f"crossing_times_{CROSSING}_snr{snr:g}.csv").exists()}
    score: dict[str, Any] = {}
    rows: list[list[Any]] = []
    speed_md = speed_verdict_section(sts, bounds, score, rows) if sts else None
    time_md = time_verdict_section(tts, bounds, score, rows) if tts else None
    for an in COUNTERS:
        for snr in (8.0, 4.0):
            p = tables / f"count_{an}_snr{snr:g}.csv"
            if p.exists():
                with open(p, newline="", encoding="utf-8") as fh:
                    wrong = [int(float(r["wrong"])) for r in csv.DictReader(fh)]
                score[f"axle count {an.upper()} SNR {snr:g} dB (cells with 0 wrong)"] = \
                    [sum(w == 0 for w in wrong), len(wrong)]
    if sts:
        info = {}
        if (tables / "layouts.csv").exists():
            with open(tables / "layouts.csv", newline="", encoding="utf-8") as fh:
                info = {r["layout"]: (int(r["n_sleepers"]), float(r["length_m"])) for r in csv.DictReader(fh)}
        plot_speed(sts, bounds, out, info)
    if (tables / f"{WEIGHING}.csv").exists():
        # lazy: start-up (pyarrow.csv)
        import pyarrow.csv as pcsv

        wt = pcsv.read_csv(tables / f"{WEIGHING}.csv")
        f = Frame(wt)
        plot_weighing(f, np.ones(f.n, bool), out)
    if rows:
        write_verdicts(out, rows)
    plots = sorted(p.name for p in out.glob("*.png"))
    new = []
    for part in _sections(report.read_text(encoding="utf-8")):
        head = part.splitlines()[0]
        if head.startswith("## Error definitions"):
            part = DEFINITIONS + "\n"
        elif head.startswith("## Speed (") and speed_md:
            part = speed_md
        elif head.startswith(f"## {CROSSING_LABEL} crossing times") and time_md:
            part = time_md
        elif head.startswith("## Summary") and (speed_md or time_md):
            part = score_summary_md(score, plots) + "\n"
        new.append(part)
    atomic_bytes(report, "\n".join(new).encode("utf-8"))
    return report


def splice_time_columns(dest: str | Path, rerun: str | Path) -> dict[str, list[int]]:
    """Add the signed crossing-time means of a re-run (its ``tables/``, metrics version 4) to a
    committed report's ``tables/crossing_times_*.csv`` whose result rows are not kept.

    A row gets the re-run's signed columns only when the re-run has the same cell with the same
    values in every older column (the same passages and estimates); other rows get empty ones
    (shown as "–"). Written crash-safely; returns {file name: [rows spliced, rows]}. Then
    :func:`refresh_report` rebuilds the sections from the tables.
    """
    dest, rerun = Path(dest), Path(rerun)
    names = list(SIGNED_TIME_COLUMNS.values())
    done: dict[str, list[int]] = {}
    for p in sorted(dest.glob(f"crossing_times_{CROSSING}_snr*.csv")):
        q = rerun / p.name
        with open(p, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
        header, body = rows[0], rows[1:]
        if any(n in header for n in names):
            raise ValueError(f"{p}: already has signed columns")
        new: dict[tuple[str, ...], list[str]] = {}
        if q.exists():
            with open(q, newline="", encoding="utf-8") as fh:
                for r in csv.DictReader(fh):
                    new[tuple(r.get(h, "") for h in header)] = [r.get(n, "") for n in names]
        fh2 = io.StringIO(newline="")
        w = csv.writer(fh2)
        w.writerow(header + names)
        n = 0
        for r in body:
            vals = new.get(tuple(r))
            n += vals is not None and any(vals)
            w.writerow(r + (vals or [""] * len(names)))
        atomic_bytes(p, fh2.getvalue().encode("utf-8"))
        done[p.name] = [n, len(body)]
    return done


def method_comparison(runs: Mapping[str, str | Path], campaign: str | Path, dest: str | Path,
                      reference: str | Path | None = None, intro: str = "") -> Path:
    """Markdown, CSV and plot of two (or more) campaigns run on the same passages with different
    analyzer configurations (e.g. the thesis' methods and ours), against the Cramér–Rao bound.

    ``runs``: {label: campaign output directory} (each with ``results.parquet``; the first also
    with its ``cache/sims``); ``campaign``: the campaign file (or preset) of the first run, whose
    plan maps the simulations to cells; ``reference``: a tables directory of an earlier run of the first label
    whose per-cell E_mv (``speed_<an>_snr<S>.csv``) is shown beside (e.g. the 67-min thesis-ch3
    run of our method on a superset of the same passages). Writes ``dest/report.md``,
    ``dest/cells.csv`` and ``dest/ratio_to_bound_<an>.png``; returns the report path.
    """
    # lazy: start-up (matplotlib)
    import matplotlib

    matplotlib.use("Agg")
    # lazy: start-up (matplotlib.pyplot)
    import matplotlib.pyplot as plt
    import pyarrow.parquet as pq

    from railrec.bounds import bounds_of

    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    frames = {lab: Frame(pq.read_table(Path(d) / "results.parquet")) for lab, d in runs.items()}
    first = next(iter(runs.values()))
    sims = Path(first) / "cache" / "sims"
    f0 = next(iter(frames.values()))
    snrs = sorted({float(x) for x in f0["snr_db"].astype(float) if math.isfinite(x)}, reverse=True)
    bounds: dict[tuple[str, float], dict[str, float]] = {}
    for s in plan_campaign(get_campaign(campaign), {}).sims.values():
        p = sims / f"{s.key}.npz"
        if p.exists():  # the cache is data, validated on load (never pickle)
            bounds[(s.layout.name, float(s.speed_mps))] = bounds_of(load_npz(p), snrs)
    ref_tabs: dict[tuple[str, float], dict[tuple[str, float], float]] = {}
    if reference is not None:
        for an in COUNTERS:
            for snr in snrs:
                p = Path(reference) / f"speed_{an}_snr{snr:g}.csv"
                if p.exists():
                    ref_tabs[(an, snr)] = speed_tables_from_csv(p)["E_mv"]
    labels = list(runs)
    stats = {(lab, an, snr): cell_stats(frames[lab], an, snr) for lab in labels for an in COUNTERS
             for snr in snrs}
    rows_csv = []
    lines = []
    for an in COUNTERS:
        for snr in snrs:
            cells = sorted({k for lab in labels for k in stats[(lab, an, snr)]},
                           key=lambda k: (k[0], layout_sort_key(k[1]), k[2]))
            for k in cells:
                b = bounds.get((k[1], k[2]), {}).get(f"speed_{snr:g}", float("nan"))
                for lab in labels:
                    s = stats[(lab, an, snr)].get(k)
                    if s is None:
                        continue
                    rows_csv.append([lab, an, snr, k[0], k[1], k[2], s["mae"], s["signed"], s["exact"],
                                     s["no_speed"], s["wrong"], s["n"], b, s["mae"] / b if b else float("nan")])
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["method", "analyzer", "snr_db", "speeds", "layout", "speed_mps", "mae_pct", "signed_pct",
                "share_exact", "no_speed", "wrong_counts", "passages", "bound_pct", "mae_over_bound"])
    for r in rows_csv:
        w.writerow(["" if isinstance(x, float) and not math.isfinite(x) else
                    (round(x, 6) if isinstance(x, float) else x) for x in r])
    atomic_bytes(dest / "cells.csv", fh.getvalue().encode("utf-8"))
    groups = sorted({k[0] for st in stats.values() for k in st}, key=lambda g: (g != "nominal", g))
    for an in COUNTERS:
        lines += ["", f"## {an.upper()}", ""]
        fig, axs = plt.subplots(1, len(snrs), figsize=(6.2 * len(snrs), 3.9), squeeze=False, sharey=True)
        for ax, snr in zip(axs[0], snrs):
            lines += [f"### {an.upper()}, SNR {snr:g} dB", "",
                      "Per speed, over the 16 layouts: mean MAE [%] (signed mean), share of "
                      "passages with an exactly right speed, passages without a speed and wrong "
                      "axle counts (of all passages at that speed), median MAE/B and the number "
                      "of layouts whose MAE is below the bound B (only a biased estimator gets "
                      "there)." + (" *67-min run*: our E_mv of the committed thesis-ch3 run "
                                   "(5 masses × 50 iterations, the same noise for M = 30 t, "
                                   "iterations 0–19), mean over the layouts." if ref_tabs else ""), ""]
            hdr = ["speeds", "V m/s", "method", "MAE % (signed)", "exactly right",
                   "no speed / wrong count", "MAE/B median", "layouts below B"]
            if ref_tabs:
                hdr.append("67-min run")
            hdr.append("B % (mean)")
            tab = []
            for gi, g in enumerate(groups):
                speeds = sorted({k[2] for lab in labels for k in stats[(lab, an, snr)] if k[0] == g})
                for lab_i, lab in enumerate(labels):
                    med = []
                    for v in speeds:
                        r = [(stats[(lab, an, snr)][k], bounds.get((k[1], v), {}).get(f"speed_{snr:g}"))
                             for k in stats[(lab, an, snr)] if k[0] == g and k[2] == v]
                        rat = [s["mae"] / b for s, b in r if b]
                        # exactly right estimates give 0: drawn at the floor of the log axis
                        med.append((v, np.maximum(np.percentile(rat, [25, 50, 75]), 0.01)
                                    if rat else [np.nan] * 3))
                    mk = "o-" if g == "nominal" else "s--"
                    ax.plot([v for v, _ in med], [q[1] for _, q in med], mk, color=f"C{lab_i}",
                            ms=4, label=f"{lab}, {g} speeds")
                    ax.fill_between([v for v, _ in med], [q[0] for _, q in med], [q[2] for _, q in med],
                                    color=f"C{lab_i}", alpha=0.12 if g == "nominal" else 0.06, lw=0)
                for v in speeds:
                    for lab_i, lab in enumerate(labels):
                        ks = [k for k in stats[(lab, an, snr)] if k[0] == g and k[2] == v]
                        ss = [stats[(lab, an, snr)][k] for k in ks]
                        b = [bounds.get((k[1], v), {}).get(f"speed_{snr:g}") for k in ks]
                        bs = [x for x in b if x]
                        rat = [s["mae"] / x for s, x in zip(ss, b) if x]
                        n_all = sum(s["n"] for s in ss)
                        row = [g if lab_i == 0 else "", f"{v:g}" if lab_i == 0 else "", lab,
                               f"{np.mean([s['mae'] for s in ss]):.3f} ({np.nanmean([s['signed'] for s in ss]):+.3f})",
                               f"{100 * np.nanmean([s['exact'] for s in ss]):.0f} %",
                               f"{sum(s['no_speed'] for s in ss)} / {sum(s['wrong'] for s in ss)} of {n_all}",
                               f"{np.median(rat):.2f}" if rat else "–",
                               f"{sum(r < 1 for r in rat)} / {len(rat)}"]
                        if ref_tabs:
                            ref = ref_tabs.get((an, snr), {})
                            vals = [ref[(L_, v)] for L_ in THESIS_LAYOUTS if (L_, v) in ref]
                            row.append(f"{np.mean(vals):.3f}" if g == "nominal" and vals
                                       and lab_i == len(labels) - 1 else "")
                        row.append(f"{np.mean(bs):.3f}" if bs and lab_i == 0 else "")
                        tab.append(row)
            lines += [markdown_table(hdr, tab), ""]
            ax.axhline(1.0, color="0.3", lw=1, ls=":")
            ax.axhline(BOUND_FACTOR, color="0.3", lw=0.8, ls="-.")
            ax.set_yscale("log")
            ax.set_title(f"{an.upper()}, SNR {snr:g} dB", fontsize=10)
            ax.set_xlabel("speed [m/s]")
            ax.grid(alpha=0.3, which="both")
        axs[0][0].set_ylabel("MAE / bound B")
        for ax in axs[0]:
            ax.set_ylim(0.008, None)
        axs[0][-1].legend(fontsize=7)
        fig.suptitle(f"{an.upper()}: thesis method and ours on the same passages, MAE / Cramér–Rao "
                     f"bound, median over the layouts (band 25–75 %; 0 drawn at 0.01); dotted: B, "
                     f"dash-dot: {BOUND_FACTOR} B", fontsize=9)
        fig.tight_layout()
        save_png(fig, dest / f"ratio_to_bound_{an}.png")
        plt.close(fig)
    path = dest / "report.md"
    atomic_bytes(path, (intro.rstrip() + "\n\n" + "\n".join(lines).lstrip("\n")).lstrip().encode("utf-8"))
    return path


DEFINITIONS = """## Error definitions (thesis eq. 3.1–3.7, 6.1)

- **E_v** = |V̂ − V| / V per noisy passage [%]; **E_Mv** = its Monte Carlo mean for one car-body
  mass M; **E_mv** = the mean of E_Mv over the masses (eq. 3.3–3.4); **max E_Mv** = the largest
  E_Mv over the masses, with that mass (Tab. 3.5/3.9/3.11). A passage without a speed estimate
  counts as 100 %.
- **E_Ti** = |t̂_i − t_i| / t_i, crossing time t_i of axle i over a sleeper in s from the first
  sample. *Thesis definition* (eq. 3.2 + 3.6, scored against Tab. 3.7): on the first sleeper
  the train reaches, the Monte Carlo mean of each axle's E_Ti, then the maximum over the axles
  (E_MTimax), then the mean over the masses (E_mTimax). *Conservative* (also shown): per passage
  the maximum over axles *and* sensors (E_Timax), then the Monte Carlo mean and the mean over
  masses; it is ≥ the thesis definition. Passages with a wrong axle count have no
  axle-to-axle match; they are left out of E_Ti (their number is shown as "excl.") and counted
  in E_N.
- **E_N** = N_wrong / N_iter: share of noisy passages with a wrong axle count (eq. 3.5).
- **e_max** = max_i max(|e_Ri|, |e_Li|), e = (N̂ − N)/N against the static wheel loads (eq. 6.1).
- Noise: white, SNR = 10·log10(signal power / noise power) per signal over the whole standard
  record (first axle 10 m before the first instrumented sleeper to the last axle 10 m past the
  last). Each iteration re-noises the cached noise-free passage with a seed derived from the
  cell, SNR and iteration (reproducible).
- **B** = the Cramér–Rao bound of a cell: the mean absolute error of an efficient unbiased
  estimator on the same noise-free passages and noise (`railrec.bounds`, `bench/bench_bounds.py`);
  mean over the masses (max over the masses for the max-over-masses tables).
- **Verdict** per speed and crossing-time cell: *beats thesis* when ours ≤ max(|thesis|, 0.05 %),
  *at the bound* when ours ≤ 1.15 × B, else *behind*; the target (docs/campaign.md, "Targets and
  verdicts") is met by the first two. The thesis defines absolute errors but prints some negative
  cells (they behave like signed means); they are compared by magnitude.
- Thesis values: the tables of the thesis "Development of train parameters estimation
  algorithms …" (ch. 3 and 6), shipped as `railrec/campaign_reference/tab*.csv`."""
