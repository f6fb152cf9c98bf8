"""WIM's panels in the rerun recording (``railrec view``), through the viewer's
:class:`railrec.viewer.PanelContext` (imported only by :meth:`WIM.viewer_panels`).

Entities under ``<root>``::

    wim/wheel_loads_kN/<rail>[_truth], wim/axle_loads_kN/{estimate,truth},
    wim/vehicle_mass_t/{estimate,truth}      BarCharts over axle / vehicle number
    wim/top_view/vehicle_<i>                 top-view sketch with wheel loads and CoG
    log                                      flags (WARN), condition number, summary

Blueprint: a column "WIM": the wheel loads, the other bar charts and the top view as tabs.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

#: names of the bar-chart views (the legend is off: the title says what is what)
VIEW_NAMES = {
    "wheel_loads_kN": "WIM wheel loads (kN) per axle: left, right, truth green",
    "axle_loads_kN": "WIM axle loads (kN): estimate red, truth green",
    "vehicle_mass_t": "WIM vehicle mass (t): estimate red, truth green",
}


from railrec.analyzers._view_util import arr as _arr, finite as _finite


def viewer_panels(panel: Any, wim: Mapping[str, Any]) -> list[Any]:
    rrb, root = panel.rrb, panel.root
    summ = wim.get("summary") if isinstance(wim.get("summary"), Mapping) else None
    if isinstance(summ, Mapping):
        panel.log_summary("WIM", summ)
    if not wim:
        return []
    truth = panel.truth
    truth_loads = truth.get("static_wheel_loads_N") or {}
    bars: list[str] = []
    top_view = False
    rails = [("left", -0.3, (31, 119, 180)), ("right", 0.1, (255, 127, 14))]
    loads: dict[str, np.ndarray] = {}
    for rail, off, color in rails:
        key = f"wheel_loads_N/{rail}"
        if key in wim:
            v = _arr(wim[key]) / 1e3
            loads[rail] = v
            panel.bars(f"{root}/wim/wheel_loads_kN/{rail}", v, np.arange(1, len(v) + 1) + off,
                       0.18, color)
        if rail in truth_loads:
            v = _arr(truth_loads[rail]) / 1e3
            panel.bars(f"{root}/wim/wheel_loads_kN/{rail}_truth", v,
                       np.arange(1, len(v) + 1) + off + 0.2, 0.18, panel.TRUTH_COLOR)
    if loads:
        bars.append(f"{root}/wim/wheel_loads_kN")
    axle = wim.get("axle_loads_N")
    if axle is None and len(loads) == 2 and len(loads["left"]) == len(loads["right"]):
        axle = (loads["left"] + loads["right"]) * 1e3
    if axle is not None:
        a = _arr(axle) / 1e3
        panel.bars(f"{root}/wim/axle_loads_kN/estimate", a, np.arange(1, len(a) + 1) - 0.2,
                   0.35, panel.EST_COLOR)
        if "left" in truth_loads and "right" in truth_loads:
            ta = (_arr(truth_loads["left"]) + _arr(truth_loads["right"])) / 1e3
            panel.bars(f"{root}/wim/axle_loads_kN/truth", ta, np.arange(1, len(ta) + 1) + 0.2,
                       0.35, panel.TRUTH_COLOR)
        bars.append(f"{root}/wim/axle_loads_kN")
    vehicles = wim.get("vehicles")
    if vehicles is None and isinstance(wim.get("summary"), Mapping):
        vehicles = wim["summary"].get("vehicles")
    truth_veh = truth.get("vehicles") or []
    if vehicles:
        mass = np.array([float(v.get("mass_t", np.nan)) for v in vehicles])
        panel.bars(f"{root}/wim/vehicle_mass_t/estimate", mass,
                   np.arange(1, len(mass) + 1) - 0.2, 0.35, panel.EST_COLOR)
        if truth_veh:
            tm = np.array([float(v.get("mass_t", np.nan)) for v in truth_veh])
            panel.bars(f"{root}/wim/vehicle_mass_t/truth", tm, np.arange(1, len(tm) + 1) + 0.2,
                       0.35, panel.TRUTH_COLOR)
        bars.append(f"{root}/wim/vehicle_mass_t")
        _top_view(panel, vehicles, truth_veh, loads)
        top_view = True
    flags = wim.get("flags")
    if flags:
        for msg in panel.flag_lines(flags):
            panel.log_line(f"WIM flag: {msg}", level="WARN")
    cond = _finite(wim.get("condition_number"))
    if cond is not None:
        panel.log_line(f"WIM: condition number {cond:.3g}")
    views = [
        rrb.BarChartView(origin=ent, name=VIEW_NAMES.get(ent.rsplit("/", 1)[1],
                                                         "WIM " + ent.rsplit("/", 1)[1]),
                         plot_legend=rrb.PlotLegend(visible=False))  # named in the title
        for ent in bars
    ]
    if top_view:
        views.append(rrb.Spatial2DView(
            origin=f"{root}/wim/top_view",
            name="WIM top view: wheel loads (kN) and CoG, x along track (m)"))
    if not views:
        return []
    # wheel loads first (the main WIM result), the rest as tabs beside it
    first, rest = views[0], views[1:]
    return [panel.column(rrb.Vertical(first, *([rrb.Tabs(*rest, name="WIM more")] if rest
                                               else []), name="WIM"), share=2.0)]


def _top_view(panel: Any, vehicles: Sequence[Mapping], truth_veh: Sequence[Mapping],
              loads: Mapping[str, np.ndarray]) -> None:
    """Top view per vehicle: x along the vehicle in m (+ towards the first axle), up = left."""
    rr, root = panel.rr, panel.root
    fda = panel.passage.estimates.get("fda", {})  # the axle spacing of WIM's input (requires)
    spacing = fda.get("axle_spacing_m")
    if spacing is None and isinstance(fda.get("summary"), Mapping):
        spacing = fda["summary"].get("axle_spacing_m")
    truth_pos = panel.truth.get("axle_positions_m")
    if spacing is not None:
        behind = np.concatenate([[0.0], np.cumsum(_arr(spacing))])
    elif truth_pos is not None:
        behind = _arr(truth_pos) - _arr(truth_pos)[0]
    else:
        behind = None
    s = 1.5  # m between wheel contact points (SPEC default)
    for i, v in enumerate(vehicles):
        ent = f"{root}/wim/top_view/vehicle_{i + 1}"
        first = int(v.get("first_axle", 1)) - 1
        n = int(v.get("axle_count", 0))
        if behind is not None and first + n <= len(behind) and n > 0:
            d = behind[first : first + n] - behind[first]
        else:
            d = np.arange(n) * 2.0
        length = float(d[-1]) if n else 0.0
        ax_x = length / 2 - d  # from the midpoint, + towards the first axle
        over = 1.5
        panel.static(f"{ent}/body", rr.Boxes2D(
            mins=[[-length / 2 - over, -1.6]], sizes=[[length + 2 * over, 3.2]],
            colors=[(150, 150, 150)],
            labels=[f"vehicle {i + 1}: {v.get('mass_t', float('nan')):.2f} t"]))
        panel.static(f"{ent}/axles", rr.LineStrips2D(
            [[[x, -s / 2], [x, s / 2]] for x in ax_x], colors=[(60, 60, 60)], radii=[0.04]))
        wheels, labels, radii = [], [], []
        for rail, ysign in (("left", 1.0), ("right", -1.0)):
            if rail not in loads:
                continue
            for j, x in enumerate(ax_x):
                k = first + j
                if k < len(loads[rail]):
                    wheels.append([x, -ysign * s / 2])  # screen y down: left rail (+y) on top
                    labels.append(f"{loads[rail][k]:.1f} kN")
                    radii.append(0.08 + 0.004 * abs(loads[rail][k]))
        if wheels:
            panel.static(f"{ent}/wheels", rr.Points2D(wheels, radii=radii, labels=labels,
                                                      colors=[(31, 119, 180)]))
        cog = v.get("cog_m")
        if isinstance(cog, Mapping):
            cx, cy = float(cog.get("x", 0.0)), float(cog.get("y", 0.0))
            panel.static(f"{ent}/cog", rr.Points2D(
                [[cx, -cy]], radii=[0.25], colors=[panel.EST_COLOR],
                labels=[f"CoG x={cx:+.3f} m y={cy:+.3f} m"], draw_order=20.0))
        if i < len(truth_veh) and isinstance(truth_veh[i].get("cog_m"), Mapping):
            tc = truth_veh[i]["cog_m"]
            tx, ty = float(tc.get("x", 0.0)), float(tc.get("y", 0.0))
            panel.static(f"{ent}/cog_truth", rr.Points2D(
                [[tx, -ty]], radii=[0.15], colors=[panel.TRUTH_COLOR],
                labels=[f"true CoG x={tx:+.3f} y={ty:+.3f}"], draw_order=21.0))
