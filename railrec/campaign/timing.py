"""Timing comparison of the axle counters (thesis Tab. 3.12–3.14 form)."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from railrec.campaign.spec import BUILTIN, Campaign, parse_layout
from railrec.campaign.thesis import COUNTERS
from railrec.campaign.execute import default_backend
from railrec.analysis import get_analyzer_class
import cProfile
import platform


# ==================================================================== timing
def measure_timings(campaign: Campaign, layouts: Sequence[str] = ("L1", "L5", "L9", "L13"),
                    speed_mps: float = 20.0, mass_t: float = 30.0, snr_db: float = 8.0,
                    repeats: int = 20, backend: Any = None) -> dict[str, Any]:
    """The axle counters' (:data:`COUNTERS`) time per passage on this machine, in the form of thesis Tab. 3.12–3.14.

    One Manchester-wagon passage per layout (2–5 sleepers), re-noised ``repeats`` times; each
    analyzer is timed on the same noisy passages (median of the repeats, s). Per task: the
    analyzer's run is profiled and the time spent in its detection kernels (axle counting) is
    separated from the rest (crossing times and speed); see :data:`TASK_FUNCTIONS`.
    """

    simulate, add_noise = backend if backend is not None else default_backend()
    s = campaign.settings
    ans = {n: get_analyzer_class(n).from_settings(s.get(n, {})) for n in COUNTERS}
    out: dict[str, Any] = {"speed_mps": speed_mps, "mass_t": mass_t, "snr_db": snr_db,
                           "repeats": repeats, "layouts": {}, "machine": machine_info()}
    for lay in layouts:
        lo = parse_layout(lay, "timing")
        try:
            clean = simulate(vehicle="manchester", carbody_mass_t=mass_t, speed_mps=speed_mps,
                             layout=lo.sim_spec, seed=campaign.seed)
        except TypeError:
            clean = simulate(speed_mps=speed_mps, layout=lo.sim_spec, seed=campaign.seed)
        noisy = [add_noise(clean, snr_db, k) for k in range(repeats)]
        row: dict[str, Any] = {"n_sleepers": lo.n_sleepers}
        for n, a in ans.items():
            a.run(noisy[0], {})  # warm-up (FFT plans, numba)
            ts = []
            for q in noisy:
                t0 = time.perf_counter()
                a.run(q, {})
                ts.append(time.perf_counter() - t0)
            row[n] = {"total_s": float(np.median(ts))}
            row[n].update(_task_split(a, noisy[: min(5, repeats)], n, float(np.median(ts))))
        out["layouts"][lay] = row
    return out


#: kernel functions whose time counts as "train detection" (axle counting) per analyzer;
#: everything else in ``run`` is "crossing times & speed".
TASK_FUNCTIONS: dict[str, tuple[str, ...]] = {
    name: tuple(funcs) for name, funcs in BUILTIN["timing_tasks"].items()}  # builtin.toml


def _task_split(a: Any, passages: Sequence[Any], name: str, total: float) -> dict[str, float]:
    # lazy: start-up (pstats)
    import pstats

    pr = cProfile.Profile()
    pr.enable()
    for q in passages:
        a.run(q, {})
    pr.disable()
    st = pstats.Stats(pr)
    det = 0.0
    whole = 0.0
    keys = TASK_FUNCTIONS.get(name, ())
    for (fn, _line, func), (_cc, _nc, _tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        if func == "run" and ("analyzers" in fn) and fn.endswith(f"{name}.py"):
            whole = max(whole, ct)
        if any(func == k or func.startswith(k) for k in keys) and "analyzers" in fn:
            det += ct
    if whole <= 0 or det <= 0:
        return {"detection_s": float("nan"), "crossing_times_speed_s": float("nan")}
    share = min(1.0, det / whole)
    return {"detection_s": total * share, "crossing_times_speed_s": total * (1 - share)}


def machine_info() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}"
