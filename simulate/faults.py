"""Sensor faults of a real site, injected into simulated passages (pure numpy kernels).

Applied in the sensor chain after the physics, the low-pass and the white noise, to the
samples of one sensor each (``railrec simulate --fault KIND:SENSOR[:PARAMS]``):

==========  ===========================================================  =====================
kind        what happens to the sensor's samples                         parameters (default)
==========  ===========================================================  =====================
``dead``    flat at zero (``mode=flat``) or zero plus the record's noise  ``mode`` (flat)
``clip``    saturation at ``±level`` × the sensor's peak |value|          ``level`` (0.6)
``spikes``  impulsive interference: Poisson ``rate`` per second, each     ``rate`` (10),
            1–3 samples of ``±amp`` × peak                               ``amp`` (1.0)
``hum``     50/60 Hz plus odd harmonics at a signal-to-hum ratio in dB    ``snr`` (0), ``freq``
            (powers over the whole record, like the white-noise SNR)     (50), ``harmonics`` (3)
``drift``   offset ramp from 0 to ``range`` × (max − min) of the signal   ``range`` (0.2)
            over the record
``gain``    calibration error: samples × (1 + ``pct``/100)                ``pct`` (5)
``gap``     ``ms`` milliseconds of missing samples (NaN) starting at the   ``at`` (0.5),
            fraction ``at`` of the record                                ``ms`` (20)
``skew``    timing offset: the channel lags by ``ms`` milliseconds        ``ms`` (2)
            (band-limited fractional delay)
==========  ===========================================================  =====================

``PARAMS`` is ``key=value`` pairs separated by commas, or one bare number for the first
parameter (``clip:s64l:0.6`` = ``clip:s64l:level=0.6``). Every injected fault is recorded in
the passage's ground truth (``truth["faults"]``), with its resolved parameters.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from railrec.errors import SimulationError
from railrec.passage import Passage, Signal

#: fault kind -> ordered {parameter: default}; the first parameter is the positional one.
FAULT_PARAMS: dict[str, dict[str, Any]] = {
    "dead": {"mode": "flat"},
    "clip": {"level": 0.6},
    "spikes": {"rate": 10.0, "amp": 1.0},
    "hum": {"snr": 0.0, "freq": 50.0, "harmonics": 3},
    "drift": {"range": 0.2},
    "gain": {"pct": 5.0},
    "gap": {"at": 0.5, "ms": 20.0},
    "skew": {"ms": 2.0},
}
DEAD_MODES = ("flat", "noise")


@dataclass(frozen=True)
class Fault:
    """One injected sensor fault: ``kind`` on sensor ``sensor`` with resolved ``params``."""

    kind: str
    sensor: str
    params: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "sensor": self.sensor, "params": dict(self.params)}


def _param_value(kind: str, key: str, text: str, default: Any, where: str) -> Any:
    if isinstance(default, str):
        if kind == "dead" and text not in DEAD_MODES:
            raise SimulationError(f"{where}: mode {text!r} must be one of {', '.join(DEAD_MODES)}")
        return text
    try:
        value = int(text) if isinstance(default, int) and not isinstance(default, bool) else float(text)
    except ValueError:
        raise SimulationError(f"{where}: {key}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise SimulationError(f"{where}: {key}={text!r} must be finite")
    return value


def _check_ranges(f: Fault, where: str) -> None:
    p = f.params
    bad = None
    if f.kind == "clip" and not 0 < p["level"] <= 1:
        bad = "level must be in (0, 1] (a fraction of the peak)"
    elif f.kind == "spikes" and (p["rate"] < 0 or p["amp"] <= 0):
        bad = "rate must be >= 0 and amp > 0"
    elif f.kind == "hum" and (p["freq"] <= 0 or p["harmonics"] < 1):
        bad = "freq must be > 0 and harmonics >= 1"
    elif f.kind == "gain" and p["pct"] <= -100:
        bad = "pct must be > -100"
    elif f.kind == "gap" and (not 0 <= p["at"] < 1 or p["ms"] <= 0):
        bad = "at must be in [0, 1) and ms > 0"
    if bad:
        raise SimulationError(f"{where}: {bad}")


def parse_fault(text: str) -> Fault:
    """Parse ``KIND:SENSOR[:PARAMS]`` (see the module docstring)."""
    where = f"--fault {text!r}"
    parts = text.split(":", 2)
    if len(parts) < 2 or not parts[0] or not parts[1]:
        raise SimulationError(f"{where}: expected KIND:SENSOR[:PARAMS]")
    kind, sensor = parts[0].strip().lower(), parts[1].strip()
    if kind not in FAULT_PARAMS:
        raise SimulationError(f"{where}: unknown fault kind {kind!r}; one of {', '.join(FAULT_PARAMS)}")
    defaults = FAULT_PARAMS[kind]
    params = dict(defaults)
    if len(parts) == 3 and parts[2].strip():
        for i, item in enumerate(parts[2].split(",")):
            item = item.strip()
            if "=" in item:
                key, _, val = item.partition("=")
                key = key.strip()
            elif i == 0:
                key, val = next(iter(defaults)), item
            else:
                raise SimulationError(f"{where}: parameter {item!r} needs KEY=VALUE")
            if key not in defaults:
                raise SimulationError(f"{where}: unknown parameter {key!r} of {kind}; "
                                      f"known: {', '.join(defaults)}")
            params[key] = _param_value(kind, key, val.strip(), defaults[key], where)
    fault = Fault(kind, sensor, params)
    _check_ranges(fault, where)
    return fault


# ------------------------------------------------------------------ kernels (one signal each)
def _peak(x: np.ndarray) -> float:
    finite = x[np.isfinite(x)]
    return float(np.max(np.abs(finite))) if finite.size else 0.0


def fractional_delay(x: np.ndarray, delay_samples: float) -> np.ndarray:
    """``x`` delayed by a (fractional) number of samples, band-limited (FFT, zero-padded)."""
    n = len(x)
    pad = n + int(abs(delay_samples)) + 16
    m = 1 << int(math.ceil(math.log2(max(2 * pad, 2))))
    spec = np.fft.rfft(x, m)
    f = np.fft.rfftfreq(m)
    y = np.fft.irfft(spec * np.exp(-2j * np.pi * f * delay_samples), m)[:n]
    return y


def apply_fault(x: np.ndarray, fs: float, fault: Fault, rng: np.random.Generator,
                noise_sigma: float) -> np.ndarray:
    """Return the samples ``x`` (one sensor, SI) with ``fault`` applied; ``x`` is not modified."""
    p = fault.params
    y = np.array(x, dtype=np.float64, copy=True)
    n = len(y)
    if fault.kind == "dead":
        y[:] = 0.0
        if p["mode"] == "noise":
            y += rng.normal(0.0, noise_sigma, n)
    elif fault.kind == "clip":
        level = p["level"] * _peak(x)
        np.clip(y, -level, level, out=y)
    elif fault.kind == "spikes":
        peak = _peak(x)
        count = rng.poisson(p["rate"] * n / fs)
        starts = rng.integers(0, max(n, 1), count)
        widths = rng.integers(1, 4, count)
        signs = rng.choice((-1.0, 1.0), count)
        for s, w, sg in zip(starts, widths, signs):
            y[s:s + w] += sg * p["amp"] * peak
    elif fault.kind == "hum":
        t = np.arange(n) / fs
        harmonics = [k for k in range(1, 2 * int(p["harmonics"]), 2) if k * p["freq"] < fs / 2]
        if harmonics:
            hum = sum(np.sin(2 * np.pi * k * p["freq"] * t + rng.uniform(0, 2 * np.pi)) / k
                      for k in harmonics)
            p_sig = float(np.mean(x * x))
            p_hum = float(np.mean(hum * hum))
            if p_hum > 0:
                y += hum * math.sqrt(p_sig / p_hum / 10 ** (p["snr"] / 10))
    elif fault.kind == "drift":
        span = float(np.nanmax(x) - np.nanmin(x)) if n else 0.0
        y += np.linspace(0.0, p["range"] * span, n)
    elif fault.kind == "gain":
        y *= 1.0 + p["pct"] / 100.0
    elif fault.kind == "gap":
        start = int(p["at"] * n)
        y[start:start + max(1, int(round(p["ms"] * 1e-3 * fs)))] = np.nan
    elif fault.kind == "skew":
        y = fractional_delay(y, p["ms"] * 1e-3 * fs)
    return y


def apply_faults(passage: Passage, faults: Iterable[Fault | str], seed: int = 0) -> Passage:
    """Return a copy of ``passage`` with ``faults`` applied (in order) and recorded in its truth.

    Parameters
    ----------
    passage : Passage — simulated (or measured) passage; not modified
    faults : iterable of Fault or ``KIND:SENSOR[:PARAMS]`` strings
    seed : int — seed of the random parts (spike times, hum phases, dead-sensor noise)

    Returns
    -------
    Passage — new object; ``truth["faults"]`` lists every fault with its resolved parameters.
    """
    faults = [parse_fault(f) if isinstance(f, str) else f for f in faults]
    ids = [s.sensor.id for s in passage.signals]
    for f in faults:
        if f.sensor not in ids:
            raise SimulationError(f"--fault {f.kind}:{f.sensor}: no sensor {f.sensor!r}; "
                                  f"sensors: {', '.join(ids)}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xFA17])
    truth = copy.deepcopy(passage.truth) if passage.truth is not None else {}
    snr = truth.get("snr_db")
    samples = {s.sensor.id: s.samples for s in passage.signals}
    for f in faults:
        x = samples[f.sensor]
        if snr is not None:
            sigma = math.sqrt(float(np.mean(x * x)) / 10 ** (snr / 10))
        else:
            sigma = 1e-3 * _peak(x)
        fs = next(s.fs for s in passage.signals if s.sensor.id == f.sensor)
        samples[f.sensor] = apply_fault(x, fs, f, rng, sigma)
    truth["faults"] = [*truth.get("faults", []), *(f.as_dict() for f in faults)]
    signals = [Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns, samples=samples[s.sensor.id])
               for s in passage.signals]
    return Passage(station=passage.station, signals=signals, info=copy.deepcopy(passage.info),
                   truth=truth, estimates=copy.deepcopy(passage.estimates),
                   provenance=copy.deepcopy(passage.provenance))
