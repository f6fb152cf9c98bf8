"""Plots of a campaign (error vs speed, layouts, weigh-in-motion e_max)."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from railrec.campaign.spec import file_part
from railrec.campaign.store import Frame, atomic_bytes, layout_sort_key
from railrec.campaign.thesis import (BOUND_FACTOR, WEIGHING, WEIGHING_LABEL, speed_refs,
                                     thesis_tab, load_reference)


def save_png(fig: Any, path: Path, dpi: int = 90) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    atomic_bytes(path, buf.getvalue())


def plot_speed(sts: Mapping[tuple[str, float], Mapping[str, Any]],
               bounds: Mapping[tuple[str, float], Mapping[str, Mapping[str, float]]], out: Path,
               layout_info: Mapping[str, tuple[int, float]]) -> list[str]:
    """E_mv vs speed per layout (ours, thesis, bound) and vs sensor spacing (Fig. 3.6/3.30)."""
    # lazy: start-up (matplotlib)
    import matplotlib

    matplotlib.use("Agg")
    # lazy: start-up (matplotlib.pyplot)
    import matplotlib.pyplot as plt

    refs = speed_refs()
    made = []
    for (an, snr), st in sts.items():
        if not st.get("E_mv"):
            continue
        tab = thesis_tab(an, snr)
        rmap = refs[tab] if tab else {}
        lays = sorted({k[0] for k in st["E_mv"]}, key=layout_sort_key)
        ncol = min(4, len(lays))
        nrow = -(-len(lays) // ncol)
        fig, axs = plt.subplots(nrow, ncol, figsize=(3.1 * ncol, 2.35 * nrow + 0.6), squeeze=False,
                                sharex=True, sharey=True)
        for ax in axs.ravel()[len(lays):]:
            ax.set_visible(False)
        for ax, L_ in zip(axs.ravel(), lays):
            vs = sorted(v for (l2, v) in st["E_mv"] if l2 == L_)
            ax.plot(vs, [st["E_mv"][(L_, v)] for v in vs], "o-", color="C0", ms=3.5, lw=1.4,
                    label="ours")
            bv = [(v, bounds.get((L_, v), {}).get("mean", {}).get(f"speed_{snr:g}")) for v in vs]
            bv = [(v, b) for v, b in bv if b]
            if bv:
                ax.plot([v for v, _ in bv], [b for _, b in bv], ":", color="k", lw=1.6,
                        zorder=4, label="Cramér–Rao bound B")
                ax.fill_between([v for v, _ in bv], [b for _, b in bv],
                                [BOUND_FACTOR * b for _, b in bv], color="0.5", alpha=0.18, lw=0,
                                label=f"B … {BOUND_FACTOR}×B")
            tv = [(v, rmap[(L_, v)][0]) for v in vs if (L_, v) in rmap]
            if tv:
                mag = [max(abs(t), 0.005) for _, t in tv]
                ax.plot([v for v, _ in tv], mag, "s--", color="C1", ms=3.5, lw=1.0,
                        mfc="C1", label=f"thesis Tab. {tab} (|value|)")
                neg = [(v, m) for (v, t), m in zip(tv, mag) if t <= 0]
                if neg:
                    ax.plot([v for v, _ in neg], [m for _, m in neg], "s", color="C1", mfc="white",
                            ms=4.5, label="thesis ≤ 0 (|value|, 0 at 0.005)")
            ax.set_yscale("log")
            n, length = layout_info.get(L_, (0, float("nan")))
            ax.set_title(f"{L_}: {n} sleepers, {length:g} m", fontsize=8)
            ax.grid(alpha=0.3, which="both")
            ax.tick_params(labelsize=7)
        for ax in axs[-1]:
            ax.set_xlabel("speed [m/s]", fontsize=8)
        for ax in axs[:, 0]:
            ax.set_ylabel("E_mv [%]", fontsize=8)
        handles, labels = [], []
        for ax in axs.ravel():
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=7, frameon=False,
                   bbox_to_anchor=(0.5, 1.0))
        fig.suptitle(f"{an.upper()} speed error vs speed, SNR {snr:g} dB", y=1.0 - 0.35 / (2.35 * nrow + 0.6) - 0.02,
                     fontsize=9)
        fig.tight_layout(rect=(0, 0, 1, 1 - 0.6 / (2.35 * nrow + 0.6)))
        name = f"speed_vs_speed_{an}_snr{snr:g}.png"
        save_png(fig, out / name)
        plt.close(fig)
        made.append(name)
        # error vs number / spacing of sensors (Fig. 3.6 / 3.30): ours, thesis, bound
        fig, ax = plt.subplots(figsize=(6.4, 4.6))
        ns = sorted({layout_info.get(L_, (0, 0.0))[0] for L_ in lays})
        for i, n in enumerate(ns):
            pts = []
            for L_ in lays:
                nn, length = layout_info.get(L_, (0, float("nan")))
                if nn != n:
                    continue
                cells = [(l2, v) for (l2, v) in st["E_mv"] if l2 == L_]
                ours = float(np.mean([st["E_mv"][c] for c in cells]))
                th = [abs(rmap[c][0]) for c in cells if c in rmap]
                bb = [bounds.get(c, {}).get("mean", {}).get(f"speed_{snr:g}") for c in cells]
                bb = [b for b in bb if b]
                pts.append((length / max(1, n - 1), ours, float(np.mean(th)) if th else float("nan"),
                            float(np.mean(bb)) if len(bb) == len(cells) else float("nan")))
            pts.sort()
            x = [p[0] for p in pts]
            ax.plot(x, [p[1] for p in pts], "o-", color=f"C{i}", label=f"{n} sleepers: ours")
            if any(math.isfinite(p[2]) for p in pts):
                ax.plot(x, [p[2] for p in pts], "s--", color=f"C{i}", mfc="white", lw=1,
                        label=f"{n} sleepers: thesis")
            if any(math.isfinite(p[3]) for p in pts):
                ax.plot(x, [p[3] for p in pts], ":", color=f"C{i}", lw=1.5, label=f"{n} sleepers: bound")
        ax.set_yscale("log")
        ax.set_xlabel("mean distance between instrumented sleepers [m]")
        ax.set_ylabel("E_mv averaged over speeds [%]")
        ax.set_title(f"{an.upper()}, SNR {snr:g} dB (cf. thesis Fig. 3.6/3.30)", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        fig.legend(*ax.get_legend_handles_labels(), fontsize=6.5, ncol=max(1, len(ns)),
                   loc="lower center", frameon=False)
        fig.tight_layout(rect=(0, 0.14, 1, 1))
        name = f"speed_vs_layout_{an}_snr{snr:g}.png"
        save_png(fig, out / name)
        plt.close(fig)
        made.append(name)
    return made


def plot_weighing(f: Frame, m: np.ndarray, out: Path) -> list[str]:
    """Weigh-in-motion (:data:`WEIGHING`) e_max vs speed per group (cf. thesis Fig. 6.3–6.7), with the thesis' values (Tab. 6.2
    worst wheel at 40 m/s, 50 t; Tab. 6.4/6.5 without CoG offset) and the 0.5 % target, on a
    log axis that always spans ours, the thesis and the target (one cell is still readable)."""
    # lazy: start-up (matplotlib)
    import matplotlib

    matplotlib.use("Agg")
    # lazy: start-up (matplotlib.pyplot)
    import matplotlib.pyplot as plt

    e = f["e_max_pct"].astype(float)
    if not np.any(np.isfinite(e[m])):
        return []
    made = []
    tab62: dict[float, float] = {}
    for r in load_reference("tab6_2"):
        fn = float(r["lowpass_hz"])
        tab62[fn] = max(tab62.get(fn, 0.0), abs(float(r["error_pct"])))
    groups = list(dict.fromkeys(f["group"][m].tolist()))
    for g in groups:
        gm = m & (f["group"] == g) & (f["xb_m"] == 0) & (f["yb_m"] == 0)
        if not gm.any():
            continue
        lays = sorted(f.unique("layout", gm), key=layout_sort_key)
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        shown: list[float] = []
        if len(lays) > 1:
            for i, L_ in enumerate(lays):
                sel = gm & (f["layout"] == L_)
                vs = f.unique("speed_mps", sel)
                ys = [np.nanmax(e[sel & (f["speed_mps"] == v)]) for v in vs]
                ax.plot(vs, ys, "o-", color=plt.cm.viridis(i / max(1, len(lays) - 1)), ms=3,
                        lw=1, label=L_)
                shown += ys
            ax.set_title(f"{WEIGHING_LABEL} e_max vs speed per layout (`{g}`; cf. Fig. 6.4–6.7)", fontsize=10)
        else:
            cog = bool(np.any(f["xb_m"][m & (f["group"] == g)] != 0)
                       or np.any(f["yb_m"][m & (f["group"] == g)] != 0))
            fns = f.unique("lowpass_hz", gm)
            masses = f.unique("mass_t", gm)
            for i_fn, fn in enumerate(fns):
                col = f"C{i_fn % 10}"
                for i_m, M in enumerate(masses):
                    sel = gm & (f["mass_t"] == M) & ((f["lowpass_hz"] == fn) if math.isfinite(fn)
                                                     else np.isnan(f["lowpass_hz"]))
                    vs = f.unique("speed_mps", sel)
                    if not vs:
                        continue
                    ys = [np.nanmax(e[sel & (f["speed_mps"] == v)]) for v in vs]
                    ax.plot(vs, ys, "os^Dv<>p"[i_m % 8] + "-", color=col, ms=4, lw=1,
                            alpha=0.6 + 0.4 * (i_m + 1) / len(masses),
                            label=f"ours: f_n {fn:g} Hz, M {M:g} t")
                    shown += ys
                if 50.0 in masses and fn in tab62 and not cog:
                    ax.plot([40.0], [tab62[fn]], "*", color=col, ms=11, mec="k", mew=0.5,
                            label=f"thesis Tab. 6.2, f_n {fn:g} Hz")
                    shown.append(tab62[fn])
            if cog:
                lateral = bool(np.any(f["yb_m"][m & (f["group"] == g)] != 0))
                ref = load_reference("tab6_5" if lateral else "tab6_4")
                key = "yb_m" if lateral else "xb_m"
                tv = sorted((float(r["speed_mps"]), abs(float(r["e_max_pct"]))) for r in ref
                            if float(r[key]) == 0.0)
                if tv:
                    ax.plot([v for v, _ in tv], [t for _, t in tv], "s--", color="C1", mfc="white",
                            label=f"thesis Tab. {'6.5' if lateral else '6.4'} (no offset)")
                    shown += [t for _, t in tv]
            ax.set_title(f"{WEIGHING_LABEL} e_max vs speed (`{g}`; cf. Fig. 6.3)"
                         + ("" if cog or not tab62 else "; ★ thesis Tab. 6.2: worst wheel at "
                            "40 m/s, 50 t"), fontsize=9)
        ax.axhline(0.5, color="C3", lw=1, ls="-.", label="target 0.5 %")
        vals = [x for x in shown if math.isfinite(x) and x > 0] + [0.5]
        ax.set_yscale("log")
        ax.set_ylim(min(vals) / 3, max(vals) * 3)
        ax.set_xlabel("speed [m/s]")
        ax.set_ylabel("e_max [%]")
        ax.grid(alpha=0.3, which="both")
        n_lab = len(ax.get_legend_handles_labels()[1])
        if n_lab > 8:
            fig.set_size_inches(9.0, 4.4)
            ax.legend(fontsize=6, ncol=1 if len(lays) <= 1 else 2, loc="upper left",
                      bbox_to_anchor=(1.01, 1.0))
        else:
            ax.legend(fontsize=6.5, loc="best")
        fig.tight_layout()
        name = f"{WEIGHING}_{file_part(g)}.png"
        save_png(fig, out / name)
        plt.close(fig)
        made.append(name)
    return made
