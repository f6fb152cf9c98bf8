"""Calibration that cannot make things worse in silence (#17): identifiability, held-out judging.

Real simulated reference passages written as MCAP files and the real ``railrec calibrate``
command in a subprocess. The sensor-gain cases fit gains only (``parameters = []``): the same
judging code as a track-parameter fit, in seconds instead of minutes.
"""

from __future__ import annotations

import numpy as np
import pytest

import railrec

SETTINGS = ["--set", "wim.method=quasi_static", "--set", 'wim.cache_dir=""']
T = 1800  # s: a subprocess timeout for a heavily shared machine, not a performance assertion


def _reference(tmp, name, gains=None, **kw):
    """A simulated reference passage (with FDA estimates) and its known loads in kN."""
    from railrec.analysis import Pipeline
    from railrec.simulate import simulate

    p = simulate("manchester", layout="L5", fs=500, **kw)
    for s in p.signals:  # a sensor that reads wrong by a factor (amplifier, bad gauge factor)
        s.samples = s.samples * (gains or {}).get(s.sensor.rail, 1.0)
    Pipeline(["fda"]).run_passage(p)
    railrec.write(p, tmp / name)
    w = p.truth["static_wheel_loads_N"]
    return name, np.array(w["left"]) / 1e3, np.array(w["right"]) / 1e3


def _known(path, refs, header=""):
    text = header
    for name, left, right in refs:
        text += (f'[[reference]]\nfile = "{name}"\nleft_kN = {[round(float(x), 4) for x in left]}\n'
                 f"right_kN = {[round(float(x), 4) for x in right]}\n")
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def refs(tmp_path_factory):
    """Reference sets, simulated on first use: "balanced" (one), "site", "inconsistent" (three)."""
    tmp = tmp_path_factory.mktemp("refs")
    right_low = {"right": 0.95}  # the right-rail sensors of this site read 5 % low
    recipes = {
        "balanced": lambda: _reference(tmp, "balanced.mcap", carbody_mass_t=30, speed_mps=10,
                                       seed=1),
        "site": lambda: [_reference(tmp, f"site{k}.mcap", right_low, carbody_mass_t=m,
                                    speed_mps=v, yb=yb, seed=k)
                         for k, (m, v, yb) in enumerate([(30, 10, 0.2), (40, 12, -0.3),
                                                         (20, 11, 0.1)])],
        # a good site, but one reference was recorded with the right-rail amplifiers at 90 %
        "inconsistent": lambda: [_reference(tmp, f"good{k}.mcap", g, carbody_mass_t=m,
                                            speed_mps=v, yb=yb, seed=10 + k)
                                 for k, (m, v, yb, g) in enumerate([(30, 10, 0.2, None),
                                                                    (40, 12, -0.3, None),
                                                                    (25, 11, 0.1, {"right": 0.9})])],
    }

    class Lazy(dict):
        def __missing__(self, key):
            self[key] = recipes[key]()
            return self[key]

    return tmp, Lazy()


def test_a_balanced_reference_cannot_identify_the_cross_rail_coupling(cli, refs):
    tmp, r = refs
    known = _known(tmp / "known_balanced.toml", [r["balanced"]])
    out = tmp / "c_balanced.toml"
    res = cli("calibrate", known, "-o", out, *SETTINGS, timeout=T)
    assert res.returncode == 1, res.stdout + res.stderr
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"railrec: error: {known}: cannot fit "
                                                         "ballast_roll_k")
    assert "every reference is balanced" in err and "left/right unbalance of at least 2 %" in err
    assert "--parameters 'pad_k'" in err
    assert not out.exists()
    # the same with --force: an under-determined fit is not forceable
    assert cli("calibrate", known, "-o", out, "--force", *SETTINGS, timeout=T).returncode == 1


def test_gains_that_improve_the_held_out_references_are_accepted(cli, refs):
    tmp, r = refs
    known = _known(tmp / "known_site.toml", r["site"], "parameters = []\n")
    out = tmp / "c_site.toml"
    res = cli("calibrate", known, "-o", out, *SETTINGS, timeout=T)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "after (held out)" in res.stdout and "leave-one-out" in res.stdout
    from railrec.analyzers.wim_calibration import load_calibration

    cal = load_calibration(out)
    f = cal.fit
    assert f["judged_on"] == "leave-one-out" and f["improves"] is True
    assert f["rms_wheel_load_error_judged_pct"] < f["rms_wheel_load_error_before_pct"] / 5
    # the fitted gains undo the site's right-rail sensors reading 5 % low
    right = [g for sid, g in cal.gains.items() if sid.endswith("r")]
    left = [g for sid, g in cal.gains.items() if sid.endswith("l")]
    assert np.allclose(right, 0.95, atol=0.01) and np.allclose(left, 1.0, atol=0.01)
    # and WIM with it on a fresh passage of that site is better than without
    name, L, R = _reference(tmp, "test.mcap", {"right": 0.95}, carbody_mass_t=35,
                            speed_mps=9, yb=-0.15, seed=7)
    errs = []
    for extra in ([], ["--calibration", out]):
        cli("analyze", tmp / name, "--with", "wim", "--set", "wim.method=quasi_static",
            "--set", 'wim.cache_dir=""', *extra, check=True, timeout=T)
        e = railrec.read(tmp / name).estimates["wim"]
        W = np.array([e["wheel_loads_N/left"], e["wheel_loads_N/right"]]) / 1e3
        errs.append(np.max(np.abs(W / np.array([L, R]) - 1)))
    assert errs[1] < errs[0] / 5


def test_a_calibration_that_makes_held_out_references_worse_is_refused(cli, refs):
    tmp, r = refs
    known = _known(tmp / "known_bad.toml", r["inconsistent"], "parameters = []\n")
    out = tmp / "c_bad.toml"
    res = cli("calibrate", known, "-o", out, *SETTINGS, timeout=T)
    assert res.returncode == 1, res.stdout + res.stderr
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and "calibration refused" in err
    assert "does not improve the wheel loads of the held-out references" in err
    assert not out.exists()
    # the table is still printed: one row per reference, with before and held-out errors
    rows = [ln for ln in res.stdout.splitlines() if ln.startswith("good")]
    assert len(rows) == 3
    # --force writes it, and says why it was forced
    res = cli("calibrate", known, "-o", out, "--force", *SETTINGS, timeout=T)
    assert res.returncode == 0 and out.exists() and "forced:" in res.stdout, res.stderr
    from railrec.analyzers.wim_calibration import load_calibration

    f = load_calibration(out).fit
    assert f["improves"] is False
    assert f["rms_wheel_load_error_judged_pct"] > f["rms_wheel_load_error_before_pct"]


def test_standard_errors_flag_directions_the_residuals_do_not_see():
    from railrec.analyzers.wim_calibration import IDENTIFIED_SE, parameter_standard_errors

    rng = np.random.default_rng(0)
    a, b = rng.normal(size=200), rng.normal(size=200)
    r = 0.01 * rng.normal(size=200)
    se = parameter_standard_errors(np.column_stack([a, b]), r)
    assert np.all(se < IDENTIFIED_SE)
    se = parameter_standard_errors(np.column_stack([a, np.zeros(200)]), r)   # balanced: no effect
    assert se[0] < IDENTIFIED_SE and np.isinf(se[1])
    se = parameter_standard_errors(np.column_stack([a, 2 * a]), r)            # in series
    assert np.all(np.isinf(se))
