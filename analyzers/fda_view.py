"""FDA's panels in the rerun recording (``railrec view``), through the viewer's
:class:`railrec.viewer.PanelContext` (imported only by :meth:`FDA.viewer_panels`: importing
the analyzer does not import rerun).

Entities under ``<root>``::

    signals/.../<sensor>_<unit>/axles_fda     SeriesPoints at the estimated crossings
    fda/spectrogram/<sensor>/db               the signal's spectrogram (Taylor window, as FDA),
                                              with the crossings as lines (.../axles)
    fda/max_psd_db/<sensor>, .../all_sensors  max-PSD curves on "time"; .../threshold
    fda/axles                                 TextLog, one line per axle at its crossing time

Blueprint: a column "FDA" (spectrogram tabs over the max-PSD plot) and a results tab
"FDA axles".
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from railrec.log import logger


from railrec.analyzers._view_util import arr as _arr, finite as _finite


def axle_times(fda: Mapping[str, Any], sensor_id: str) -> np.ndarray | None:
    """FDA's crossing times of one sensor (estimate, or the summary's copy)."""
    v = fda.get(f"axle_times_s/{sensor_id}")
    if v is None and isinstance(fda.get("summary"), Mapping):
        v = (fda["summary"].get("axle_times_s") or {}).get(sensor_id)
    return None if v is None else _arr(v)


def _speed(est: Mapping[str, Any]) -> float | None:
    v = est.get("speed_mps")
    if v is None and isinstance(est.get("summary"), Mapping):
        v = est["summary"].get("speed_mps")
    a = _finite(v)
    return a if a is not None and a != 0 else None


def viewer_hints(fda: Mapping[str, Any]) -> dict[str, Any]:
    """Speed and per-sensor crossing times for the signal plots."""
    if not fda:
        return {}
    times = {k.split("/", 1)[1]: _arr(v) for k, v in fda.items()
             if k.startswith("axle_times_s/")}
    if isinstance(fda.get("summary"), Mapping):
        for k, v in (fda["summary"].get("axle_times_s") or {}).items():
            times.setdefault(k, _arr(v))
    return {"speed_mps": _speed(fda), "axle_times_s": times}


def viewer_panels(panel: Any, fda: Mapping[str, Any]) -> list[Any]:
    rr, rrb, root = panel.rr, panel.rrb, panel.root
    summ = fda.get("summary") if isinstance(fda.get("summary"), Mapping) else None
    if isinstance(summ, Mapping):
        panel.log_summary("FDA", summ)
    # crossings on the signal plots
    for sv in panel.signals:
        est_t = axle_times(fda, sv.sensor.id) if fda else None
        if est_t is not None and est_t.size:
            panel.static(
                f"{sv.entity}/axles_fda",
                rr.SeriesPoints(colors=[panel.EST_COLOR], markers=["cross"], marker_sizes=[6.0],
                                names=[f"{sv.sensor.id} FDA axles"]),
            )
            panel.scalars(f"{sv.entity}/axles_fda", est_t, np.interp(est_t, sv.t, sv.x))
    # spectrograms (every passage, analyzed or not: they show what FDA looks at)
    spec = []
    if panel.options.spectrogram:
        panel.static(f"{root}/fda/spectrogram", panel.db_annotation())
        for sv in panel.signals:
            if len(sv.x) < 16:
                continue
            sid = sv.sensor.id
            ent = f"{root}/fda/spectrogram/{sid}"
            ext = panel.spectrogram(ent, sv, axle_times(fda, sid) if fda else None)
            spec.append(rrb.Spatial2DView(
                origin=ent, name=f"spectrogram {sid}: time →, frequency ↑ (Hz)",
                visual_bounds=rrb.VisualBounds2D(x_range=ext[0], y_range=ext[1])))
    curves = _curves(panel, fda) if fda else False
    if fda:
        _axle_log(panel, fda, summ if isinstance(summ, Mapping) else {})
    views = []
    if spec:
        views.append(rrb.Tabs(*spec, name="spectrograms"))
    if curves:
        views.append(rrb.TimeSeriesView(origin=f"{root}/fda/max_psd_db", name="FDA max PSD [dB]",
                                        plot_legend=rrb.PlotLegend(corner="RightTop")))
    if not views:
        return []
    return [panel.column(rrb.Vertical(*views, row_shares=[3, 2][: len(views)], name="FDA"),
                         share=3.0)]


def _curves(panel: Any, fda: Mapping[str, Any]) -> bool:
    rr, root = panel.rr, panel.root
    tmin, tmax = np.inf, -np.inf
    shown = False
    curves = [(k, f"max_psd_t_s/{k.split('/', 1)[1]}", k.split("/", 1)[1])
              for k in fda if k.startswith("max_psd_db/")]
    curves.append(("combined_psd_db", "combined_psd_t_s", "all_sensors"))
    for key, tk, sid in curves:
        if key in fda and tk in fda:
            tt, vv = _arr(fda[tk]), _arr(fda[key])
            if tt.size != vv.size or tt.size == 0:
                logger.warning("fda: %s and %s differ in length; not shown", key, tk)
                continue
            style = dict(widths=[2.5], colors=[panel.EST_COLOR]) if sid == "all_sensors" else {}
            panel.static(f"{root}/fda/max_psd_db/{sid}",
                         rr.SeriesLines(names=[f"{sid} max PSD [dB]"], **style))
            panel.scalars(f"{root}/fda/max_psd_db/{sid}", tt, vv)
            tmin, tmax = min(tmin, tt[0]), max(tmax, tt[-1])
            shown = True
    if shown:
        thr = _finite(fda.get("threshold_db"))
        thr = -24.0 if thr is None else thr
        panel.static(f"{root}/fda/max_psd_db/threshold",
                     rr.SeriesLines(colors=[(0, 0, 0)], widths=[2.0],
                                    names=[f"threshold {thr:g} dB"]))
        panel.scalars(f"{root}/fda/max_psd_db/threshold", np.array([tmin, tmax]),
                      np.array([thr, thr]))
    return shown


def _axle_log(panel: Any, fda: Mapping[str, Any], summ: Mapping[str, Any]) -> None:
    """One text-log line per axle at its mean crossing time."""
    times = [(_arr(fda[k]), k.split("/", 1)[1]) for k in fda if k.startswith("axle_times_s/")]
    if not times and isinstance(summ.get("axle_times_s"), Mapping):
        times = [(_arr(v), k) for k, v in summ["axle_times_s"].items()]
    speed = fda.get("speed_mps", summ.get("speed_mps"))
    axle_speeds = fda.get("axle_speeds_mps", summ.get("axle_speeds_mps"))
    axle_speeds = None if axle_speeds is None else _arr(axle_speeds)
    n = max((len(a) for a, _ in times), default=0)
    if not n:
        return
    tmat = np.full((len(times), n), np.nan)
    for i, (a, _) in enumerate(times):
        tmat[i, : len(a)] = a
    tmean = np.nanmean(tmat, axis=0)
    lines, when = [], []
    tt_truth = panel.truth.get("axle_times_s") or {}
    for j in range(n):
        v = axle_speeds[j] if axle_speeds is not None and j < len(axle_speeds) else speed
        n_sens = int(np.sum(np.isfinite(tmat[:, j])))
        msg = f"axle {j + 1}: t = {tmean[j]:.4f} s (mean of {n_sens} sensors)"
        if _finite(v) is not None:
            msg += f", v = {_finite(v):.2f} m/s"
        tj = [tt_truth[s][j] for _, s in times if s in tt_truth and j < len(tt_truth[s])]
        if tj:
            msg += f"; truth t = {np.mean(tj):.4f} s"
        lines.append(msg)
        when.append(tmean[j])
    order = np.argsort(when)
    panel.text_log(f"{panel.root}/fda/axles", np.asarray(when)[order], [lines[i] for i in order])
    panel.result(panel.rrb.TextLogView(origin=f"{panel.root}/fda/axles", name="FDA axles"))
