"""Sensor faults injected into simulated passages (railrec.simulate.faults)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import railrec
from railrec.errors import SimulationError
from railrec.simulate import simulate
from railrec.simulate.faults import FAULT_PARAMS, apply_faults, fractional_delay, parse_fault


@pytest.fixture(scope="module")
def passage():
    return simulate("manchester", speed_mps=20.0, layout="L5", snr_db=20.0, seed=3)


def _x(p, sid):
    return p[sid].samples


def test_parse_positional_keyed_and_defaults():
    f = parse_fault("clip:s1:0.5")
    assert f.kind == "clip" and f.sensor == "s1" and f.params == {"level": 0.5}
    f = parse_fault("spikes:s1:amp=2")
    assert f.params == {"rate": 10.0, "amp": 2.0}
    f = parse_fault("hum:s1:snr=-3,freq=60")
    assert f.params == {"snr": -3.0, "freq": 60.0, "harmonics": 3}
    assert parse_fault("dead:s1").params == {"mode": "flat"}
    assert parse_fault("dead:s1:noise").params == {"mode": "noise"}


@pytest.mark.parametrize("text, words", [
    ("melt:s1", "unknown fault kind"), ("clip", "KIND:SENSOR"), ("clip:s1:level=x", "not a number"),
    ("clip:s1:1.5", "level must be"), ("clip:s1:foo=1", "unknown parameter"),
    ("dead:s1:mode=off", "mode"), ("gap:s1:at=1.2", "at must be"), ("clip:s1:nan", "finite"),
    ("spikes:s1:3,4", "KEY=VALUE"),
])
def test_parse_errors_are_one_line(text, words):
    with pytest.raises(SimulationError) as e:
        parse_fault(text)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_unknown_sensor_names_the_sensors(passage):
    with pytest.raises(SimulationError, match="no sensor 'nope'.*sensors: "):
        apply_faults(passage, ["dead:nope"])


def test_each_fault_changes_only_its_sensor_and_is_in_the_truth(passage):
    ids = [s.sensor.id for s in passage.signals]
    target, other = ids[1], ids[2]
    for kind in FAULT_PARAMS:
        q = apply_faults(passage, [f"{kind}:{target}"], seed=1)
        assert np.array_equal(_x(q, other), _x(passage, other)), kind
        assert not np.array_equal(_x(q, target), _x(passage, target), equal_nan=True), kind
        assert q.truth["faults"] == [{"kind": kind, "sensor": target,
                                      "params": FAULT_PARAMS[kind]}]
    assert "faults" not in passage.truth  # input untouched


def test_dead_clip_gain_drift_gap(passage):
    sid = passage.signals[0].sensor.id
    x = _x(passage, sid)
    peak = np.max(np.abs(x))
    assert np.all(_x(apply_faults(passage, [f"dead:{sid}"]), sid) == 0)
    noisy = _x(apply_faults(passage, [f"dead:{sid}:noise"]), sid)
    sigma = np.sqrt(np.mean(x * x) / 10 ** 2)  # SNR 20 dB
    assert abs(np.std(noisy) / sigma - 1) < 0.05 and abs(np.mean(noisy)) < 0.1 * sigma
    c = _x(apply_faults(passage, [f"clip:{sid}:0.6"]), sid)
    assert np.max(np.abs(c)) == pytest.approx(0.6 * peak) and np.sum(np.abs(c) >= 0.6 * peak) > 5
    g = _x(apply_faults(passage, [f"gain:{sid}:-5"]), sid)
    assert np.allclose(g, 0.95 * x)
    d = _x(apply_faults(passage, [f"drift:{sid}:0.2"]), sid) - x
    assert d[0] == 0 and d[-1] == pytest.approx(0.2 * (x.max() - x.min()))
    gp = _x(apply_faults(passage, [f"gap:{sid}:at=0.25,ms=30"]), sid)
    nan = np.flatnonzero(np.isnan(gp))
    fs = passage.signals[0].fs
    assert len(nan) == round(0.030 * fs) and nan[0] == int(0.25 * len(x))
    assert np.all(np.diff(nan) == 1)


def test_spike_rate_and_hum_level(passage):
    sid = passage.signals[0].sensor.id
    x = _x(passage, sid)
    fs, dur = passage.signals[0].fs, len(x) / passage.signals[0].fs
    counts = []
    for seed in range(20):
        y = _x(apply_faults(passage, [f"spikes:{sid}:rate=10,amp=2"], seed=seed), sid)
        jumps = np.abs(y - x) > 1.5 * np.max(np.abs(x))
        counts.append(np.sum(np.diff(np.r_[0, jumps.astype(int)]) == 1))
    # Poisson mean 10/s: the mean over 20 records is within 4 standard errors
    assert abs(np.mean(counts) - 10 * dur) < 4 * np.sqrt(10 * dur / 20)
    for snr in (0.0, 10.0):
        h = _x(apply_faults(passage, [f"hum:{sid}:snr={snr:g}"]), sid) - x
        measured = 10 * np.log10(np.mean(x * x) / np.mean(h * h))
        assert measured == pytest.approx(snr, abs=1e-9)
        spec = np.abs(np.fft.rfft(h))
        f = np.fft.rfftfreq(len(h), 1 / fs)
        assert abs(f[np.argmax(spec)] - 50.0) < 2 * fs / len(h)


def test_skew_is_a_fractional_delay():
    fs, n = 1000.0, 4000
    t = np.arange(n) / fs
    x = np.exp(-((t - 2.0) / 0.05) ** 2)  # a band-limited pulse
    for ms in (2.0, 0.37, -1.5):
        y = fractional_delay(x, ms * 1e-3 * fs)
        exact = np.exp(-((t - 2.0 - ms * 1e-3) / 0.05) ** 2)
        assert np.max(np.abs(y - exact)) < 1e-6


def test_nan_gap_survives_the_file(tmp_path, passage):
    sid = passage.signals[0].sensor.id
    q = apply_faults(passage, [f"gap:{sid}"])
    railrec.write(q, tmp_path / "g.mcap")
    r = railrec.read(tmp_path / "g.mcap")
    assert np.array_equal(np.isnan(r[sid].samples), np.isnan(q[sid].samples))
    assert r.truth["faults"] == q.truth["faults"]


def test_cli_fault_option(tmp_path):
    exe = [sys.executable, "-m", "railrec.cli"]
    out = tmp_path / "f.mcap"
    ok = subprocess.run([*exe, "simulate", "--layout", "L1", "--speed", "30", "--snr", "20",
                         "--fault", "clip:s64l:0.5", "--fault", "skew:s65r:ms=2", "-o", str(out)],
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    truth = railrec.read(out).truth
    assert [f["kind"] for f in truth["faults"]] == ["clip", "skew"]
    bad = subprocess.run([*exe, "simulate", "--fault", "clip:s64l:7", "-o", str(tmp_path / "b.mcap")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "level must be" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "b.mcap").exists()
