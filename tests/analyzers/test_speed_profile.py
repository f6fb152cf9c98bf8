"""Time-varying speed (issue 15): stop-and-go and ±1 m/s² through the simulator, TDA, FDA, WIM.

Real simulated passages (``railrec.simulate.simulate(profile=...)``, the CLI by subprocess), the
installed analyzers through the pipeline. The larger grid is ``bench/bench_speed_profile.py``
(and the ``slow`` test at the end).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from railrec.errors import SimulationError
from railrec.simulate import simulate
from railrec.simulate.profile import SpeedProfile, parse_profile, profile_from_table

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
from bench_speed_profile import VEHICLES, accel_profile, run_case, stop_on_sensor  # noqa: E402


@pytest.fixture(scope="module")
def pipe():
    from railrec.analysis import Pipeline

    return Pipeline(["tda", "fda", "wim"])


# ------------------------------------------------------------------ simulator

def test_profile_parsing_and_one_line_errors():
    assert parse_profile("0:20,8:12")["points"] == [(0.0, 20.0), (8.0, 12.0)]
    sg = parse_profile("stop-and-go:dwell=60,decel=0.8")
    assert sg["kind"] == "stop-and-go" and sg["dwell"] == 60.0 and sg["decel"] == 0.8
    for bad, msg in (("5:20,8:12", "start at t = 0"), ("0:20,0:12", "increase"),
                     ("0:-1", ">= 0"), ("stop-and-go:wait=3", "KEY=VALUE"),
                     ("stop-and-go:decel=0", "> 0"), ("fast", "T_S:V_MPS"),
                     ("0:x", "not a number")):
        with pytest.raises(SimulationError, match=msg) as ei:
            parse_profile(bad)
        assert "\n" not in str(ei.value)
    p = profile_from_table([(0.0, 10.0), (4.0, 6.0)])
    assert p.speed(np.array([2.0]))[0] == pytest.approx(8.0)
    assert p.speed(np.array([10.0]))[0] == pytest.approx(6.0)


def test_stop_and_go_truth_follows_the_profile():
    p = simulate("manchester", layout="L7", speed_mps=10.0, profile="stop-and-go:dwell=5,decel=1,accel=0.8")
    t = p.truth
    assert t["physics"] == "quasi_static" and t["stopped"] is True
    assert p.info["simulation"]["physics"] == "quasi_static"
    prof = SpeedProfile(t["speed_profile"][0]["v_mps"],
                        tuple((b["t_s"] - a["t_s"], a["a_mps2"])
                              for a, b in zip(t["speed_profile"], t["speed_profile"][1:])))
    # every crossing: the axle's distance at its crossing time puts it over the sensor
    xs = {s.id: s.position_m for s in p.station.sensors}
    x_first = min(xs.values())
    for sid, times in t["axle_times_s"].items():
        for off, tt, v in zip(t["axle_positions_m"], times, t["axle_crossing_speeds_mps"][sid]):
            s = float(prof.position(np.array([tt]))[0])
            assert s - off == pytest.approx(10.0 + xs[sid] - x_first, abs=1e-6)
            assert v == pytest.approx(float(prof.speed(np.array([tt]))[0]), abs=1e-9)
    # a dwell of 5 s lies between two axles' crossings; the record covers the standard record
    times = np.array(t["axle_times_s"]["s65l"])
    assert np.max(np.diff(times)) > 5.0
    assert p.duration_s > 5.0 + times[0]
    # the signals stand still during the dwell (quasi-static physics, no noise)
    a, b = t["stop_and_go"]["stop_time_s"]
    fs = p.signals[0].fs
    seg = p.signals[0].samples[int((a + 0.1) * fs): int((b - 0.1) * fs)]
    assert np.ptp(seg) <= 1e-9 * max(1.0, np.abs(p.signals[0].samples).max())


def test_constant_acceleration_profile_runs_on_the_dynamic_engine():
    p = simulate("manchester", layout="L3", speed_mps=20.0, profile="0:20,10:10")
    ref = simulate("manchester", layout="L3", speed_mps=20.0, acceleration_mps2=-1.0)
    assert p.truth["physics"] == "dynamic"
    for s, r in zip(p.signals, ref.signals):
        np.testing.assert_array_equal(s.samples, r.samples)
    # speed over the layout middle from the constant-acceleration kinematics
    v = np.array(p.truth["axle_speeds_mps"])
    t_mid = np.array(p.truth["axle_times_layout_middle_s"])
    np.testing.assert_allclose(v, 20.0 - 1.0 * t_mid, rtol=1e-9)


def test_cli_profile_and_errors(tmp_path):
    out = tmp_path / "p.mcap"
    r = subprocess.run(["railrec", "simulate", "--layout", "L3", "--speed", "8", "--profile",
                        "stop-and-go:dwell=3", "-o", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "quasi_static" in r.stdout
    import railrec

    assert railrec.read(out).truth["stopped"] is True
    bad = tmp_path / "bad.mcap"
    r = subprocess.run(["railrec", "simulate", "--layout", "L3", "--profile", "stop-and-go:x=1",
                        "-o", str(bad)], capture_output=True, text=True)
    assert r.returncode != 0 and not bad.exists()
    assert len(r.stderr.strip().splitlines()) == 1 and "--profile" in r.stderr
    r = subprocess.run(["railrec", "simulate", "--layout", "L3", "--profile", "0:10",
                        "--acceleration", "1", "-o", str(bad)], capture_output=True, text=True)
    assert r.returncode != 0 and "exclude" in r.stderr


# ------------------------------------------------------------------ kernels

def test_axle_middle_speeds_exact_for_constant_acceleration():
    from railrec.analyzers import fda_kernels as K

    v0, a = 12.0, -1.0
    xs = np.array([0.0, 0.6, 1.2, 1.8, 2.4])
    offs = np.array([0.0, 2.5, 17.5, 20.0])
    T = np.array([[(-v0 + math.sqrt(v0 * v0 + 2 * a * (x + d))) / a for x in xs] for d in offs])
    t_c, v_c = K.axle_middle_speeds(T, xs)
    true_v = np.sqrt(v0 * v0 + 2 * a * (1.2 + offs))
    np.testing.assert_allclose(v_c, true_v, rtol=2e-4)
    # two positions: the chord, then the correction with the profile's acceleration
    T2 = T[:, [0, 4]]
    t2, v2 = K.axle_middle_speeds(T2, xs[[0, 4]])
    st = K.stop_analysis(t2, v2)
    assert not st["stops"] and not st["stood"].any()
    t3, v3 = K.chord_to_middle(T2, xs[[0, 4]], t2, v2, st["stood"], st["stops"])
    assert np.max(np.abs(v3 / true_v - 1)) < np.max(np.abs(v2 / true_v - 1))
    np.testing.assert_allclose(v3, true_v, rtol=1e-6)


def test_stop_analysis_finds_the_stop_and_the_standing_axle():
    from railrec.analyzers import fda_kernels as K

    t_c = np.array([1.0, 1.5, 30.0, 30.5])
    v_c = np.array([3.0, 2.5, 2.0, 2.6])
    st = K.stop_analysis(t_c, v_c)
    assert st["stops"] == [(1, 2)] and not st["stood"].any()
    sp = K.profile_spacing(t_c, v_c, st["stood"], st["stops"])
    assert sp[0] == pytest.approx(0.5 * 5.5 * 0.5) and sp[2] == pytest.approx(0.5 * 4.6 * 0.5)
    assert sp[1] == pytest.approx(2.5 ** 2 / 2 + 2.0 ** 2 / (2 * 1.2))
    st = K.stop_analysis(np.array([1.0, 15.0, 30.0]), np.array([3.0, 0.1, 3.0]))
    assert st["stood"].tolist() == [False, True, False] and st["stops"] == [(0, 2)]


def test_standing_intervals_only_for_a_loaded_still_record():
    from railrec.analyzers.tda_kernels import standing_intervals

    rng = np.random.default_rng(1)
    fs = 500.0
    n = int(30 * fs)
    x = rng.normal(0, 0.01, (3, n))
    assert standing_intervals(x, fs) == []          # idle: still but not loaded
    x[1, int(10 * fs):int(20 * fs)] += 1.0           # a load standing 10 s on one sensor
    iv = standing_intervals(x, fs)
    assert len(iv) == 1 and iv[0][0] == pytest.approx(10.0, abs=0.3) and \
        iv[0][1] == pytest.approx(20.0, abs=0.3)
    y = np.sin(np.linspace(0, 60, n))[None, :] * np.ones((3, 1))   # always moving
    assert standing_intervals(y + rng.normal(0, 0.01, (3, n)), fs) == []


# ------------------------------------------------------------------ analyzers

STOP_CASES = [("L3", "2-axle"), ("L7", "4-axle"), ("L13", "chapter4")]


@pytest.mark.parametrize("layout,vehicle", STOP_CASES)
def test_stop_and_go_counts_speeds_and_flags(layout, vehicle, pipe):
    c = dict(group="stop-and-go", layout=layout, vehicle=vehicle, snr=20.0, seed=3, speed=10.0,
             profile="stop-and-go:dwell=20,decel=1,accel=0.8", spec=VEHICLES[vehicle])
    r = run_case(c, pipe)
    assert r["errors"] == {}
    assert r["fda_count"] == r["n_axles"]
    assert "stopped" in r["fda_quality"] and "speed_varies" in r["fda_quality"]
    assert r["fda_verdict"] in ("degraded", "uncertain")
    assert r["speed_err"] and max(r["speed_err"]) < 0.02
    # the TDA count is right, or not presented as certain
    assert r["tda_count"] == r["n_axles"] or r["tda_verdict"] in ("uncertain", "failed")
    assert r["wim_flagged"] is True                  # never a load from a standing train


@pytest.mark.parametrize("layout,vehicle,v,a", [("L7", "4-axle", 10.0, -1.0),
                                                ("L13", "2-axle", 5.0, 1.0),
                                                ("L3", "4-axle", 40.0, 1.0)])
def test_braking_and_accelerating(layout, vehicle, v, a, pipe):
    prof = accel_profile(v, a, VEHICLES[vehicle], layout)
    c = dict(group="accel", layout=layout, vehicle=vehicle, snr=20.0, seed=2, speed=v,
             profile=prof, spec=VEHICLES[vehicle])
    r = run_case(c, pipe)
    assert r["physics"] == "dynamic"
    # target: the right count; where it is missed (L7 braking 10 -> 2 m/s: FDA merges the first
    # bogie, 3 of 4 axles) the count must at least not be presented as certain
    for a in ("tda", "fda"):
        assert r[f"{a}_count"] == r["n_axles"] or r[f"{a}_verdict"] == "uncertain"
    if r["fda_count"] == r["n_axles"]:
        assert max(r["speed_err"]) < 0.02
    # WIM handles one constant acceleration: a load (checked against the truth in the bench)
    # or the flag, never nothing
    assert r["wim_flagged"] or r["wim_err"] is not None


def test_axle_standing_on_a_sensor_is_never_a_confident_count(pipe):
    spec = VEHICLES["4-axle"]
    c = dict(group="stop-and-go", layout="L7", vehicle="4-axle", snr=20.0, seed=1, speed=10.0,
             profile=f"stop-and-go:stop={stop_on_sensor(spec, 'L7'):.6f},dwell=20",
             spec=spec)
    r = run_case(c, pipe)
    for a in ("tda", "fda"):
        assert "stopped" in r[f"{a}_quality"]
        assert r[f"{a}_count"] == r["n_axles"] or r[f"{a}_verdict"] == "uncertain"
    assert r["wim_flagged"] is True


def test_constant_speed_passages_have_no_speed_reasons(pipe):
    p = simulate("manchester", layout="L7", speed_mps=20.0, snr_db=20.0, seed=1)
    res = pipe.run_passage(p)
    for a in ("tda", "fda", "wim"):
        assert res[a].quality == [] and res[a].verdict is None
    assert "speed_profile" not in res["fda"].summary
    assert "not_weighable" not in res["wim"].summary["flags"]


@pytest.mark.slow
@pytest.mark.xfail(reason="known misses: see docs/detection.md (time-varying speed); the bench "
                          "table lists the unflagged wrong counts", strict=False)
def test_speed_profile_grid(pipe):
    """The bench's small grid: no unflagged wrong count, per-axle speeds within 2 % where the
    count is right (axles standing on the layout excluded), WIM flagged or a load."""
    from bench_speed_profile import cases

    for c in cases("small", 20.0):
        if c["profile"] is None:
            continue
        r = run_case(c, pipe)
        for a in ("tda", "fda"):
            assert r[f"{a}_count"] == r["n_axles"] or r[f"{a}_verdict"] == "uncertain", (c, r)
        if r["fda_verdict"] != "uncertain":
            assert max(r["speed_err"], default=0.0) < 0.02, (c, r)
