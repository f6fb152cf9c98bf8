"""TDA's panels in the rerun recording (``railrec view``), through the viewer's
:class:`railrec.viewer.PanelContext` (imported only by :meth:`TDA.viewer_panels`).

Entities under ``<root>``::

    signals/.../<reference sensor>_<unit>/axles_tda   SeriesPoints at TDA's axle times
    tda/autocorr, tda/xcorr/<a>-<b>                   BarCharts over lag (s); .../peaks
    log                                               one line: speed, direction, axles

Blueprint: one results tab per correlation ("TDA <name> (lag s)").
"""

from __future__ import annotations

import re
from typing import Any, Mapping

import numpy as np

from railrec.log import logger


from railrec.analyzers._view_util import arr as _arr, finite as _finite


def viewer_hints(tda: Mapping[str, Any]) -> dict[str, Any]:
    """Speed and the low-pass cut-off TDA used, for the signal plots."""
    if not tda:
        return {}
    v = tda.get("speed_mps")
    if v is None and isinstance(tda.get("summary"), Mapping):
        v = tda["summary"].get("speed_mps")
    speed = _finite(v)
    cut = _finite(tda.get("cutoff_hz"))
    return {"speed_mps": speed if speed is not None and speed != 0 else None,
            "lowpass_hz": cut if cut is not None and cut > 0 else None}


def viewer_panels(panel: Any, tda: Mapping[str, Any]) -> list[Any]:
    if not tda:
        return []
    rr, rrb, root = panel.rr, panel.rrb, panel.root
    ref = tda.get("reference") if isinstance(tda.get("reference"), str) else None
    if ref is not None and tda.get("axle_times_s") is not None:
        sv = panel.signal(ref)
        ta = _arr(tda["axle_times_s"])
        if sv is not None and ta.size:
            panel.static(f"{sv.entity}/axles_tda",
                         rr.SeriesPoints(colors=[(148, 103, 189)], markers=["diamond"],
                                         marker_sizes=[5.0], names=[f"{ref} TDA axles"]))
            panel.scalars(f"{sv.entity}/axles_tda", ta, np.interp(ta, sv.t, sv.x))
    curves: list[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]] = []
    if "autocorr/lag_s" in tda and "autocorr/value" in tda:
        pk = _arr(tda["peaks/lag_s"]) if "peaks/lag_s" in tda else None
        curves.append(("autocorr", _arr(tda["autocorr/lag_s"]), _arr(tda["autocorr/value"]), pk))
    for key in sorted(tda):
        m = re.fullmatch(r"xcorr/(.+)/lag_s", key)
        if m and f"xcorr/{m.group(1)}/value" in tda:
            lag, val = _arr(tda[key]), _arr(tda[f"xcorr/{m.group(1)}/value"])
            pk = lag[[int(np.argmax(val))]] if val.size else None
            curves.append((f"xcorr/{panel.safe(m.group(1))}", lag, val, pk))
    for name, lag, val, pk in curves:
        if lag.size != val.size or lag.size < 2:
            logger.warning("tda: %s lag and value differ in length; not shown", name)
            continue
        idx = panel.decimated(val)
        w = float(np.median(np.diff(lag)))
        ent = f"{root}/tda/{name}"
        panel.static(ent, rr.BarChart(val[idx].astype(np.float32),
                                      abscissa=lag[idx].astype(np.float32),
                                      widths=np.full(len(idx), w, dtype=np.float32),
                                      color=(100, 100, 100)))
        if pk is not None and pk.size:
            panel.static(f"{ent}/peaks", rr.BarChart(np.interp(pk, lag, val), abscissa=pk,
                                                     widths=np.full(len(pk), 4 * w),
                                                     color=panel.EST_COLOR))
        panel.result(rrb.BarChartView(origin=ent, name="TDA " + ent.rsplit("/tda/", 1)[1]
                                      + " (lag s)"))
    summ = tda.get("summary") if isinstance(tda.get("summary"), Mapping) else {}
    speed = tda.get("speed_mps", summ.get("speed_mps"))
    if speed is not None:
        sp = _finite(speed)
        msg = f"TDA: speed {sp:.3f} m/s" if sp is not None else "TDA: no speed"
        for k, label in (("direction", "direction"), ("axle_count", "axles")):
            v = _finite(tda.get(k, summ.get(k)))
            if v is not None:
                msg += f", {label} {int(v):+d}" if k == "direction" else f", {label} {int(v)}"
        if "pair_speeds_mps" in tda:
            msg += " (pairs: " + ", ".join(f"{v:.2f}" for v in _arr(tda["pair_speeds_mps"])) \
                + " m/s)"
        if panel.truth.get("speed_mps") is not None:
            msg += f"; truth {float(panel.truth['speed_mps']):.3f} m/s"
        panel.log_line(msg)
    return []
