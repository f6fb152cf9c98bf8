"""Signal health: check every sensor of a passage before the analyzers see it (docs/health.md).

``assess(passage) -> Health`` runs pure numpy checks on every signal — non-finite samples
(``gap``), flat or lifeless channels (``dead``), saturation plateaus (``clipped``), impulsive
outliers (``spikes``), 50/60 Hz lines (``hum``), baseline drift (``drift``) and disagreement
with the neighbours of the same kind in amplitude (``gain_mismatch``) and arrival time
(``timing_skew``) — and decides per sensor ``use`` = ``used`` | ``repaired`` | ``excluded``
with reasons from the vocabulary of SPEC.md "Signal quality" and the numbers behind them
(``evidence``). ``Health.apply(passage)`` returns the passage the analyzers should see: repaired
samples, excluded signals left out, every other Signal object the very same (a clean passage
is returned unchanged, so clean passages give bit-identical analyzer inputs).

:func:`compose_quality` turns the health decisions plus an analyzer's own reasons into the
``quality`` object of its report section; :data:`VERDICT_RULES` is the one table of rules.
Nothing here knows an analyzer by name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Iterable, Mapping

import numpy as np

if TYPE_CHECKING:
    from railrec.passage import Passage, Signal

#: version of the health stage (enters the provenance record)
VERSION = "1.4.0"

#: SPEC.md "Signal quality": the reasons, in the order they are listed
REASONS = ("dead", "clipped", "spikes", "hum", "drift", "gap", "gain_mismatch", "timing_skew",
           "few_sensors", "speed_varies", "stopped", "marginal_peak", "analyzers_disagree",
           "not_weighable")
VERDICTS = ("ok", "degraded", "uncertain", "failed")
USES = ("used", "repaired", "excluded")

#: The verdict rules (docs/health.md has the same table). The worst verdict that applies wins
#: (failed > uncertain > degraded > ok).
VERDICT_RULES: tuple[tuple[str, str], ...] = (
    ("failed", "the analyzer imposes it (verdict 'failed': no speed, no estimate)"),
    ("uncertain", "reason marginal_peak or analyzers_disagree (the axle count is not certain), "
                  "also inherited from a required analyzer (e.g. the weighing on the axle detector's count)"),
    ("degraded", "a sensor of the analyzer's kinds repaired or excluded, or kept with a reason; "
                 "or reason few_sensors, speed_varies, stopped, not_weighable"),
    ("ok", "none of the above"),
)
_UNCERTAIN = frozenset({"marginal_peak", "analyzers_disagree"})


@dataclass(frozen=True)
class HealthConfig:
    """Thresholds of the checks (each explained in docs/health.md)."""

    #: dead: smoothed activity below this fraction of the median of the other sensors
    dead_ratio: float = 0.1
    #: clipped: a plateau of at least this many equal samples at the record's extreme
    clip_run: int = 3
    #: clipped but kept (with the reason) when the plateaus hold at most this many samples
    clip_few: int = 4
    #: spikes: residual above ``spike_k`` noise sigmas plus ``spike_shape`` × local level
    spike_k: float = 8.0
    spike_shape: float = 1.0
    #: ... with a partner (same sleeper, other rail): its residual subtracted, this × level
    spike_pair_shape: float = 0.25
    #: ... and its residual minus the partner's above this many noise sigmas of both (the
    #: difference's noise is sqrt(2) times one sensor's: ``spike_k`` there missed the 1 x peak
    #: spikes of 8 dB records, which stand 9-12 sigma above one sensor's noise)
    spike_pair_k: float = 6.0
    #: ... and not seen by another sensor (residual above ``spike_pair_k`` sigmas) within
    #: this many seconds: else a wheel flat's blow, not a spike (health 1.4.0)
    shared_window_s: float = 0.005
    #: more flagged samples than this fraction: the sensor is excluded, not repaired
    spike_max_fraction: float = 0.08
    #: hum: a line with at least this share of the signal power ...
    hum_share: float = 0.003
    #: ... and this many times the power of the spectrum beside it
    hum_contrast: float = 30.0
    #: ... and this many times the power white noise of the record's sigma puts into a line
    hum_noise: float = 25.0
    #: ... and the same phase in the three thirds of the record (hum is stationary)
    hum_coherence: float = 0.8
    hum_freqs_hz: tuple[float, ...] = (50.0, 60.0)
    hum_harmonics: int = 5
    #: drift: baseline change start -> end above this fraction of the range (and 6 sigma)
    drift_ratio: float = 0.04
    #: gap: non-finite runs up to this long (s) are interpolated, longer ones exclude
    gap_repair_s: float = 0.05
    gap_max_fraction: float = 0.02
    #: gain: ratio of the smoothed signal's standard deviation to the neighbours' off by more
    #: than this (and gain_k sigma)
    gain_ratio: float = 0.025
    #: sigma multiple of the gain test (the sd ratio's noise: sigma / (sd sqrt(n)) of both)
    gain_k: float = 4.5
    #: sigma multiple of the rail-to-rail confirmation at the sensor's sleeper (it only has to
    #: rule out what the train does to both rails there; the gain test proper asks gain_k)
    gain_pair_k: float = 3.0
    #: timing: lag to the sensor on the other rail at the same sleeper above this (s, and 5 sigma)
    skew_s: float = 0.0005
    skew_search_s: float = 0.008
    skew_k: float = 5.0
    #: smoothing window for amplitude comparisons (s)
    smooth_s: float = 0.005
    #: edge share of the record used for baselines
    edge: float = 0.05
    #: sigma multiple of the noise-derived thresholds (gain, drift, skew)
    k_sigma: float = 6.0


DEFAULT = HealthConfig()


@dataclass
class SensorHealth:
    """The decision for one sensor: ``use``, ``reasons`` (SPEC vocabulary), ``evidence``."""

    id: str
    kind: str
    use: str = "used"
    reasons: list[str] = field(default_factory=list)
    evidence: dict[str, float] = field(default_factory=dict)

    def add(self, reason: str, use: str, **evidence: float) -> None:
        if reason not in self.reasons:
            self.reasons.append(reason)
        if USES.index(use) > USES.index(self.use):
            self.use = use
        self.evidence.update({k: _round(v) for k, v in evidence.items()})

    def as_dict(self) -> dict[str, Any]:
        return {"use": self.use, "reasons": list(self.reasons), "evidence": dict(self.evidence)}


def _round(v: float) -> float | None:
    v = float(v)
    return float(f"{v:.4g}") if math.isfinite(v) else None


@dataclass
class Health:
    """Health decisions of one passage (``sensors`` in station order) and the repaired samples."""

    sensors: dict[str, SensorHealth]
    repaired: dict[str, np.ndarray] = field(default_factory=dict)
    version: str = VERSION
    #: with ``assess(..., evidence=True)``: every sensor's gain and timing statistics, flagged
    #: or not ({id: {...}}; railrec.site_health learns a site's history from them)
    site_evidence: dict[str, dict[str, float]] | None = None

    @property
    def clean(self) -> bool:
        """True if every sensor is used as recorded with no reason."""
        return all(h.use == "used" and not h.reasons for h in self.sensors.values())

    def excluded(self) -> list[str]:
        return [i for i, h in self.sensors.items() if h.use == "excluded"]

    def apply(self, passage: "Passage", keep: Iterable[str] = ()) -> "Passage":
        """The passage the analyzers see: repaired samples, excluded signals left out.

        Shallow: signals without a repair are the same objects; a clean passage is returned
        as is. The view shares station, info, truth, estimates and provenance. ``keep``:
        reasons that are the analyzer's own signal (``Analyzer.health_keeps``): a sensor whose
        every reason is one of them is given as recorded (neither repaired nor excluded).
        """
        keep_set = frozenset(keep)
        as_recorded = {i for i, h in self.sensors.items()
                       if keep_set and h.reasons and set(h.reasons) <= keep_set}
        if not (set(self.repaired) - as_recorded) and not (set(self.excluded()) - as_recorded):
            return passage
        from railrec.passage import Passage, Signal  # lazy: only a faulty passage needs a copy

        out: list[Signal] = []
        for s in passage.signals:
            h = self.sensors.get(s.sensor.id)
            if s.sensor.id in as_recorded:
                out.append(s)
                continue
            if h is not None and h.use == "excluded":
                continue
            if s.sensor.id in self.repaired:
                s = Signal(sensor=s.sensor, fs=s.fs, t0_ns=s.t0_ns,
                           samples=self.repaired[s.sensor.id])
            out.append(s)
        view = Passage.__new__(Passage)
        view.station, view.signals, view.info = passage.station, out, passage.info
        view.truth, view.estimates, view.provenance = (passage.truth, passage.estimates,
                                                       passage.provenance)
        return view

    def record(self, kinds: Iterable[str] | None = None) -> dict[str, Any]:
        """The provenance record: version and per-sensor decisions with evidence."""
        ks = None if kinds is None else set(kinds)
        return {"version": self.version,
                "sensors": {i: h.as_dict() for i, h in self.sensors.items()
                            if ks is None or h.kind in ks}}


# ============================================================ quality composition
def worst(verdicts: Iterable[str | None]) -> str | None:
    vs = [v for v in verdicts if v in VERDICTS]
    return max(vs, key=VERDICTS.index) if vs else None


def _ordered(reasons: Iterable[str]) -> list[str]:
    rs = list(dict.fromkeys(reasons))
    return sorted(rs, key=lambda r: (REASONS.index(r) if r in REASONS else len(REASONS), r))


def compose_quality(health: Health | None, kinds: Iterable[str], reasons: Iterable[str] = (),
                    verdict: str | None = None) -> dict[str, Any]:
    """The ``quality`` object of an analyzer's report section (SPEC.md "Signal quality").

    ``health``: the passage's decisions (None: no health stage); ``kinds``: the sensor kinds the
    analyzer uses (only their sensors are listed); ``reasons``/``verdict``: the analyzer's own
    (``AnalyzerResult.quality`` / ``.verdict``). Rules: :data:`VERDICT_RULES`.
    """
    ks = set(kinds)
    sensors: dict[str, Any] = {}
    sensor_reasons: list[str] = []
    touched = False
    if health is not None:
        for sid, h in health.sensors.items():
            if h.kind not in ks:
                continue
            sensors[sid] = {"use": h.use, "reasons": list(h.reasons)}
            sensor_reasons += h.reasons
            touched |= h.use != "used" or bool(h.reasons)
    own = [r for r in reasons if r != "failed"]
    all_reasons = _ordered([*sensor_reasons, *own])
    v = "ok"
    if touched or any(r not in _UNCERTAIN for r in own):
        v = "degraded"
    if any(r in _UNCERTAIN for r in own):
        v = "uncertain"
    if verdict == "failed" or "failed" in reasons:
        v = "failed"
    elif verdict in VERDICTS:
        v = worst([v, verdict])
    return {"verdict": v, "reasons": all_reasons, "sensors": sensors}


def mark_disagreement(summaries: Mapping[str, Any], key: str = "axle_count",
                      mark: Iterable[str] | None = None) -> list[str]:
    """When the summaries that report ``key`` do not all agree (generic: no analyzer names),
    the ``quality`` of each of them (of those in ``mark``, default all) gets
    ``analyzers_disagree`` and a verdict of at least ``uncertain``; returns the names marked."""
    vals = {n: s.get(key) for n, s in summaries.items()
            if isinstance(s, Mapping) and isinstance(s.get(key), (int, float))
            and not isinstance(s.get(key), bool)}
    if len(set(vals.values())) < 2:
        return []
    names = [n for n in vals if mark is None or n in set(mark)]
    for n in names:
        q = summaries[n].get("quality")
        if isinstance(q, dict):
            q["reasons"] = _ordered([*q.get("reasons", []), "analyzers_disagree"])
            q["verdict"] = worst([q.get("verdict", "ok"), "uncertain"])
    return sorted(names)


def inherit_uncertainty(summary: Any, upstream: Iterable[Any]) -> bool:
    """An analyzer built on an uncertain axle count is uncertain too: the ``marginal_peak`` /
    ``analyzers_disagree`` reasons of the summaries it required (``upstream``) are added to
    its ``quality`` (verdict at least ``uncertain``). True if anything was added."""
    q = summary.get("quality") if isinstance(summary, dict) else None
    if not isinstance(q, dict):
        return False
    got = [r for u in upstream if isinstance(u, Mapping) and isinstance(u.get("quality"), Mapping)
           for r in u["quality"].get("reasons", []) if r in _UNCERTAIN]
    if not got:
        return False
    q["reasons"] = _ordered([*q.get("reasons", []), *got])
    q["verdict"] = worst([q.get("verdict", "ok"), "uncertain"])
    return True


#: an axle peak closer than this many noise sigmas to its detection threshold is marginal
MARGIN_SIGMA = 3.0


def few_sensors(passage: "Passage", kinds: Iterable[str], positions_m: Iterable[float]) -> bool:
    """True if an analyzer ran on fewer sensors of ``kinds`` than the station has (some were
    excluded), or on one sleeper position only (``positions_m``: the positions it used)."""
    ks = set(kinds)
    have = sum(1 for s in passage.signals if s.sensor.kind in ks)
    layout = sum(1 for s in passage.station.sensors if s.kind in ks)
    n_pos = len({round(float(x), 3) for x in positions_m})
    return have < layout or n_pos <= 1


def report_lines(report: Mapping[str, Any]) -> list[str]:
    """Text-report lines: one per analyzer section with a ``quality`` object (verdict, reasons,
    excluded and repaired sensors)."""
    lines = []
    for name in sorted(report):
        sec = report[name]
        q = sec.get("quality") if isinstance(sec, Mapping) else None
        if not isinstance(q, Mapping):
            continue
        text = f"  {name} quality: {q.get('verdict')}"
        if q.get("reasons"):
            text += f" ({', '.join(map(str, q['reasons']))})"
        sens = q.get("sensors") or {}
        for use in ("excluded", "repaired"):
            ids = [i for i, s in sens.items() if isinstance(s, Mapping) and s.get("use") == use]
            if ids:
                text += f"; {use} " + ", ".join(
                    f"{i} [{', '.join(map(str, sens[i].get('reasons', [])))}]" for i in ids)
        lines.append(text)
    return lines


def verdict_of(summaries: Mapping[str, Any]) -> str | None:
    """The worst verdict over a passage's analyzer summaries (None: none has a quality)."""
    return worst(s.get("quality", {}).get("verdict") for s in summaries.values()
                 if isinstance(s, Mapping) and isinstance(s.get("quality"), Mapping))


# ===================================================================== kernels
def _median(xs: list[float]) -> float:
    """``statistics.median`` of a list of floats (the same value, without its overhead)."""
    d = sorted(xs)
    k = len(d) // 2
    return d[k] if len(d) % 2 else (d[k - 1] + d[k]) / 2


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start indices and lengths of the True runs of a 1-D boolean mask."""
    d = np.diff(np.concatenate(([0], mask.view(np.int8), [0])))
    starts = np.flatnonzero(d == 1)
    return starts, np.flatnonzero(d == -1) - starts


def _interp_fill(x: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """``x`` with the ``bad`` samples replaced by linear interpolation of the good ones."""
    y = x.copy()
    good = ~bad
    if good.sum() == 0:
        y[:] = 0.0
        return y
    idx = np.arange(len(x))
    y[bad] = np.interp(idx[bad], idx[good], x[good])
    return y


def _noise_sigma(X: np.ndarray, repeats: bool = False):
    """Per-row white-noise sigma from the median absolute first difference (robust: the
    signal's smooth parts hardly move the median). ``repeats``: also return per row whether
    two neighbouring samples are equal (a zero difference)."""
    d = X[:, 1:] - X[:, :-1]                 # (np.diff without its call overhead)
    np.abs(d, out=d)
    k = d.shape[1] // 2                      # (the upper median: one partition, no mean)
    d.partition(k, axis=1)                   # (in place: d is a fresh array)
    sigma = d[:, k] / (0.6745 * math.sqrt(2.0))
    if not repeats:
        return sigma
    # (after the partition every difference below the median is left of k)
    return sigma, (d[:, :k + 1].min(axis=1) == 0) if k > 0 else (d.min(axis=1) == 0)


def _edge_medians(X: np.ndarray, e: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.median`` of the first and of the last ``e`` samples of every row (the same values),
    both from one partition."""
    m = X.shape[0]
    E = np.concatenate((X[:, :e], X[:, -e:]))
    h = e // 2
    if e % 2:
        E.partition(h, axis=1)
        med = E[:, h].copy()
    else:
        E.partition((h - 1, h), axis=1)
        med = (E[:, h - 1] + E[:, h]) / 2.0
    return med[:m], med[m:]


def _smooth(X: np.ndarray, w: int, c: np.ndarray | None = None) -> np.ndarray:
    """Boxcar moving mean of ``w`` samples along rows (valid part); ``c``: the rows' cumsum
    if already computed."""
    if w <= 1:
        return X
    if c is None:
        c = np.cumsum(X, axis=1)
    out = np.empty((c.shape[0], c.shape[1] - w + 1))
    out[:, 0] = c[:, w - 1]
    np.subtract(c[:, w:], c[:, :-w], out=out[:, 1:])
    out *= 1.0 / w
    return out


_BASIS_CACHE: dict[tuple, tuple] = {}


def _hum_basis(n: int, fs: float, cfg: HealthConfig) -> tuple:
    """Hann-weighted cos/sin columns at the hum lines and at reference frequencies beside them
    (cached per record length and rate)."""
    key = (n, fs, cfg.hum_freqs_hz, cfg.hum_harmonics)
    hit = _BASIS_CACHE.get(key)
    if hit is not None:
        return hit
    T = n / fs
    lines = sorted({k * f for f in cfg.hum_freqs_hz for k in range(1, cfg.hum_harmonics + 1)
                    if k * f < 0.45 * fs and k * f > 8.0 / T})
    offs = np.array([-7.0, -4.0, 4.0, 7.0]) / T
    freqs = [f for f in lines] + [f + o for f in lines for o in offs]
    t = np.arange(n) / fs
    w = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n) / max(n - 1, 1))
    F = np.asarray(freqs)
    ph = 2 * np.pi * np.outer(t, F)
    B = np.concatenate([np.cos(ph) * w[:, None], np.sin(ph) * w[:, None]], axis=1)
    scale = 2.0 / w.sum()
    nl, nf = len(lines), len(freqs)
    # the lines' columns (cos, sin) for every passage; the reference columns per line (4 cos,
    # 4 sin) only for the rare candidate lines
    BL = np.ascontiguousarray(np.concatenate([B[:, :nl], B[:, nf:nf + nl]], axis=1))
    refs = [np.ascontiguousarray(np.concatenate(
        [B[:, nl + 4 * i: nl + 4 * i + 4], B[:, nf + nl + 4 * i: nf + nl + 4 * i + 4]], axis=1))
        for i in range(nl)]
    if len(_BASIS_CACHE) > 64:
        _BASIS_CACHE.clear()
    hit = _BASIS_CACHE[key] = (np.asarray(lines), BL, BL.sum(axis=0), refs, scale)
    return hit


def _phase_coherence(x: np.ndarray, fs: float, f: float, parts: int = 3) -> float:
    """|sum A_k|^2 / (parts · sum |A_k|^2) of the complex amplitudes A_k at ``f`` in ``parts``
    equal pieces of the record (absolute phase): 1 for a stationary line, ~1/parts for a line
    that only the whole record's structure makes."""
    n = len(x) // parts
    if n < 8:
        return 0.0
    t = np.arange(n * parts) / fs
    w = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n) / (n - 1))
    xs = (x[:n * parts] * np.exp(-2j * np.pi * f * t)).reshape(parts, n)
    segs = x[:n * parts].reshape(parts, n)
    A = (xs - segs.mean(axis=1, keepdims=True) * np.exp(-2j * np.pi * f * t).reshape(parts, n)) @ w
    den = parts * float(np.sum(np.abs(A) ** 2))
    return float(abs(A.sum()) ** 2 / den) if den > 0 else 0.0


def _lag_xcorr(a: np.ndarray, b: np.ndarray, L: int) -> tuple[float, float]:
    """Lag (samples, sub-sample by parabola) of the peak of sum a[i] b[i - lag], |lag| <= L,
    and the peak's normalised value. Positive: ``a`` lags ``b``."""
    n = len(a)
    if n <= 2 * L + 4:
        return 0.0, 0.0
    core = a[L:n - L]
    c = np.correlate(b, core, mode="valid")       # c[j] = sum b[j + i] core[i]: lag L - j
    c = c[::-1]                                    # index k -> lag k - L
    k = int(np.argmax(c))
    norm = math.sqrt(float(core @ core) * float(b[L:n - L] @ b[L:n - L])) or 1.0
    frac = 0.0
    if 0 < k < 2 * L:
        y0, y1, y2 = c[k - 1], c[k], c[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            frac = 0.5 * (y0 - y2) / den
    return k - L + frac, float(c[k]) / norm


def _arrival_lag(a: np.ndarray, b: np.ndarray) -> float:
    """Full-range lag (samples) of ``a`` behind ``b`` by FFT cross-correlation (sub-sample)."""
    n = len(a)
    m = 1 << int(math.ceil(math.log2(2 * n)))
    c = np.fft.irfft(np.fft.rfft(a, m) * np.conj(np.fft.rfft(b, m)), m)
    c = np.concatenate((c[-(n - 1):], c[:n]))      # lags -(n-1)..(n-1)
    k = int(np.argmax(c))
    frac = 0.0
    if 0 < k < len(c) - 1:
        y0, y1, y2 = c[k - 1], c[k], c[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            frac = 0.5 * (y0 - y2) / den
    return k - (n - 1) + frac


# ====================================================================== assess
def assess(passage: "Passage", config: HealthConfig | None = None, *,
           evidence: bool = False, history: Any = None) -> Health:
    """Check every signal of ``passage``; see the module docstring. Pure (the passage is not
    modified). ``evidence``: also fill ``Health.site_evidence`` (every sensor's gain ratio,
    rail-to-rail quotient and left/right lag with their noise sigmas; the decisions are the
    same). ``history``: a :class:`railrec.site_health.SiteHistory` of the station — a gain or
    skew candidate within its channel's own history is the site's normal (not flagged), one
    that steps away from it is named (docs/health.md, "A site's history"); None: the stage
    as without it (the same decisions, bit for bit)."""
    cfg = config or DEFAULT
    sensors = {s.sensor.id: SensorHealth(s.sensor.id, s.sensor.kind) for s in passage.signals}
    health = Health(sensors)
    if evidence:
        health.site_evidence = {}
    groups: dict[tuple, list["Signal"]] = {}
    for s in passage.signals:
        groups.setdefault((s.sensor.kind, s.fs, len(s.samples)), []).append(s)
    for (kind, fs, n), sigs in groups.items():
        if n < 16:
            continue
        _assess_group(sigs, fs, cfg, health, history)
    return health


def _assess_group(sigs: list["Signal"], fs: float, cfg: HealthConfig, health: Health,
                  history: Any = None) -> None:
    m, n = len(sigs), len(sigs[0].samples)
    ids = [s.sensor.id for s in sigs]
    H = [health.sensors[i] for i in ids]
    # a fresh array (the rows copied, as np.stack does; one signal: copied before its first
    # repair)
    if m > 1:
        X = np.empty((m, n), np.result_type(*[s.samples for s in sigs]))
        for r, s in enumerate(sigs):
            X[r] = s.samples
    else:
        X = sigs[0].samples[None, :]
    owned = [m > 1]

    def writable() -> np.ndarray:
        nonlocal X
        if not owned[0]:
            X = X.copy()
            owned[0] = True
        return X

    changed = np.zeros(m, bool)
    # ---------------------------------------------------------------- gaps (non-finite)
    mx, mn = X.max(axis=1), X.min(axis=1)   # (NaN and inf show in the extremes)
    if not (np.isfinite(mx).all() and np.isfinite(mn).all()):
        finite = np.isfinite(X)
        writable()
        for r in np.flatnonzero(~finite.all(axis=1)):
            bad = ~finite[r]
            starts, lens = _runs(bad)
            longest = int(lens.max())
            frac = float(bad.mean())
            if longest > cfg.gap_repair_s * fs or frac > cfg.gap_max_fraction:
                H[r].add("gap", "excluded", gap_longest_s=longest / fs, gap_fraction=frac)
            else:
                H[r].add("gap", "repaired", gap_longest_s=longest / fs, gap_fraction=frac)
            X[r] = _interp_fill(X[r], bad)
            changed[r] = True
        mx, mn = X.max(axis=1), X.min(axis=1)
    # ---------------------------------------------------------------- one-sensor statistics
    sigma, repeats = _noise_sigma(X, repeats=True)
    e = max(int(cfg.edge * n), 8)
    b0, b1 = _edge_medians(X, e)
    rng = mx - mn
    alive = np.ones(m, bool)
    for r in range(m):
        if rng[r] == 0:
            H[r].add("dead", "excluded", range=0.0)
            alive[r] = False
    # ---------------------------------------------------------------- clipping
    rails = [s.sensor.rail for s in sigs]
    pos = [float(s.sensor.position_m) for s in sigs]
    # the sensors on the other rail at the same sleeper (partner: the first of them)
    mates = [[j for j in range(m) if j != r and rails[j] != rails[r]
              and abs(pos[j] - pos[r]) < 1e-3] for r in range(m)]
    partner = [ms_[0] if ms_ else None for ms_ in mates]
    # (a plateau needs equal neighbouring samples: rows without any are not looked at)
    look = alive & repeats if cfg.clip_run >= 2 else alive
    rows = np.flatnonzero(look)
    n_at = np.zeros(m, np.int64)
    if len(rows):
        Xr = X[rows]
        n_at[rows] = np.maximum(np.count_nonzero(Xr == mx[rows, None], axis=1),
                                np.count_nonzero(Xr == mn[rows, None], axis=1))
    for r in np.flatnonzero(look & (n_at >= cfg.clip_run)):
        for ext, sign in ((mx[r], 1.0), (mn[r], -1.0)):
            base = 0.5 * (b0[r] + b1[r])
            if abs(ext - base) < 0.25 * rng[r]:
                continue
            at = X[r] == ext
            cnt = int(at.sum())
            if cnt < cfg.clip_run:
                continue
            starts, lens = _runs(at)
            q = partner[r]
            if q is not None and lens.max() >= cfg.clip_run:
                # a flat stretch the partner (same sleeper, other rail) shares sample for
                # sample is the train standing on the sleeper, not the amplifier's limit
                keep = [k for k in range(len(starts)) if lens[k] < 2 or
                        np.ptp(X[q, starts[k]:starts[k] + lens[k]]) != 0]
                starts, lens = starts[keep], lens[keep]
            if len(lens) == 0 or lens.max() < cfg.clip_run:
                continue
            plateau = int(lens[lens >= 2].sum())
            level = (ext - base) / max(abs(mx[r] - base), abs(mn[r] - base))
            if plateau <= cfg.clip_few and (lens >= cfg.clip_run).sum() == 1:
                H[r].add("clipped", "used", clip_samples=plateau, clip_level=level)
            else:
                H[r].add("clipped", "excluded", clip_samples=plateau, clip_level=level)
                alive[r] = False
    # ---------------------------------------------------------------- spikes
    if n > 8:
        a, c, b = X[:, :-6], X[:, 3:-3], X[:, 6:]
        lo, hi = np.minimum(a, c), np.maximum(a, c)
        np.minimum(hi, b, out=hi)
        med = np.maximum(lo, hi, out=lo)                   # median of the three
        resid = np.subtract(c, med, out=hi)                # 0 where x is locally monotone
        # (rows with a partner alive: the lower pair threshold; the pair test below decides)
        paired = np.array([q is not None and bool(alive[q]) for q in partner])
        ksig = np.where(paired, min(cfg.spike_pair_k, cfg.spike_k), cfg.spike_k)[:, None] \
            * sigma[:, None]
        ares = np.abs(resid)
        # (the threshold below is at least ksig: without a residual above ksig nothing to do)
        if cfg.spike_pair_shape < 0 or (ares > ksig).any():
            base = (0.5 * (b0 + b1))[:, None]
            level = med - base
            np.abs(level, out=level)
            t = level * cfg.spike_pair_shape
            t += ksig
            cand = ares > t
        else:
            cand = None
        if cand is not None and cand.any():
            scale = np.sqrt(np.mean((X - base) ** 2, axis=1))
            scale = np.where(scale > 0, scale, 1.0)
            def flag(r: int) -> np.ndarray:
                q = partner[r]
                if q is None or not alive[q]:
                    # no partner: the signal's own shape
                    return np.abs(resid[r]) > ksig[r] + cfg.spike_shape * level[r]
                # the same sleeper on the other rail sees the same waveform: a spike is
                # what this sensor has and its partner has not
                k = scale[r] / scale[q]
                diff = resid[r] - k * resid[q]
                t2 = cfg.spike_pair_k * math.hypot(sigma[r], k * sigma[q]) \
                    + cfg.spike_pair_shape * level[r]
                # (the partner's largest residual within +-3 samples: a timing skew
                # between the two shifts the sharp parts of a fast train)
                rq = np.abs(resid[q])
                near = rq.copy()
                for d in (1, 2, 3):
                    np.maximum(near[d:], rq[:-d], out=near[d:])
                    np.maximum(near[:-d], rq[d:], out=near[:-d])
                return cand[r] & (np.abs(diff) > t2) & (np.abs(resid[r]) > 2.0 * k * near)

            rows_c = np.flatnonzero(cand.any(axis=1) & alive).tolist()
            pre = {r: flag(r) for r in rows_c}
            was_alive = alive.copy()
            seen = _shared_events(pre, ares, sigma, alive, cfg, fs) if m > 1 else {}
            for r in rows_c:
                q = partner[r]
                out_r = pre[r] if q is None or alive[q] == was_alive[q] else flag(r)
                if r in seen:
                    # (health 1.4.0) what another sensor sees within a few ms is the track's
                    # response to a wheel flat's blow, not interference on this channel
                    out_r = out_r & ~seen[r]
                if not out_r.any():
                    continue
                bad = np.zeros(n, bool)
                bad[3:-3] = out_r
                bad[1:] |= bad[:-1].copy()
                bad[:-1] |= bad[1:].copy()
                starts, lens = _runs(out_r)
                frac = float(bad.mean())
                ev = dict(spike_count=len(starts), spike_fraction=frac,
                          spike_max_sigma=float(np.max(np.abs(resid[r][out_r]))
                                                / max(sigma[r], 1e-300)))
                if frac > cfg.spike_max_fraction:
                    H[r].add("spikes", "excluded", **ev)
                    alive[r] = False
                else:
                    H[r].add("spikes", "repaired", **ev)
                    writable()[r] = _interp_fill(X[r], bad)
                    changed[r] = True
            if changed.any():
                sigma = _noise_sigma(X)
                mx, mn = X.max(axis=1), X.min(axis=1)
                rng = mx - mn
    # ---------------------------------------------------------------- hum
    lines, BL, colsum, refs, scale = _hum_basis(n, fs, cfg)
    if len(lines):
        mean = np.add.reduce(X, axis=1) / n          # (X.mean without its call overhead)
        P = np.einsum("ij,ij->i", X, X) / n - mean * mean
        C = X @ BL - mean[:, None] * colsum[None, :]
        L = len(lines)
        line_p = (C[:, :L] ** 2 + C[:, L:] ** 2) * (scale * scale / 2)   # amplitude^2 / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            share = line_p / np.where(P > 0, P, np.inf)[:, None]
        # white noise puts 3 sigma^2 / n into a line's power (Hann): a line must stand
        # ``hum_noise`` times above that
        floor = cfg.hum_noise * 3.0 * sigma ** 2 / n
        hit = (share > cfg.hum_share) & (line_p > floor[:, None])
        if hit.any():  # (most passages: no candidate line)
            for r, li in zip(*np.nonzero(hit)):  # ... and above the spectrum beside it
                cr = (X[r] - mean[r]) @ refs[li]
                ref_p = float(np.median(cr[:4] ** 2 + cr[4:] ** 2)) * (scale * scale / 2)
                if line_p[r, li] <= cfg.hum_contrast * max(ref_p, 1e-300):
                    hit[r, li] = False
            for r, li in zip(*np.nonzero(hit)):
                coh = _phase_coherence(X[r], fs, float(lines[li]))
                if coh < cfg.hum_coherence:
                    hit[r, li] = False
            for r in np.flatnonzero(hit.any(axis=1) & alive):
                # remove every harmonic of the mains frequency whose lines were found (a line
                # the train's own spectrum hides is still there)
                fams = [f for f in cfg.hum_freqs_hz
                        if any(abs(x / f - round(x / f)) < 1e-9 for x in lines[hit[r]])]
                fl = np.array([x for x in lines if any(abs(x / f - round(x / f)) < 1e-9
                                                        for f in fams)])
                writable()
                t = np.arange(n) / fs
                ph = 2 * np.pi * np.outer(t, fl)
                A = np.concatenate([np.cos(ph), np.sin(ph), np.ones((n, 1))], axis=1)
                coef, *_ = np.linalg.lstsq(A, X[r], rcond=None)
                hum = A[:, :-1] @ coef[:-1]
                p_hum = float(np.mean(hum * hum))
                H[r].add("hum", "repaired",
                         hum_hz=float(lines[hit[r]][np.argmax(share[r][hit[r]])]),
                         hum_share=p_hum / P[r] if P[r] > 0 else float("inf"),
                         hum_lines=int(len(fl)))
                X[r] = X[r] - hum
                changed[r] = True
            if hit.any():
                sigma = _noise_sigma(X)
                mx, mn = X.max(axis=1), X.min(axis=1)
                rng = mx - mn
                b0, b1 = _edge_medians(X, e)
    # ---------------------------------------------------------------- drift
    drift = (b1 - b0) / np.where(rng > 0, rng, 1.0)
    sig_d = 1.2533 * sigma * math.sqrt(2.0 / e) / np.where(rng > 0, rng, 1.0)
    dl, sdl = drift.tolist(), sig_d.tolist()
    live = alive.tolist()     # (a list mirror of ``alive`` for the Python loops below)
    for r in np.flatnonzero(alive).tolist():
        others = [dl[j] for j in range(m) if j != r and live[j]]
        excess = dl[r] - (_median(others) if others else 0.0)
        if abs(excess) > max(cfg.drift_ratio, cfg.k_sigma * sdl[r]):
            tc0, tc1 = (e - 1) / 2, n - 1 - (e - 1) / 2
            ramp = b0[r] + (b1[r] - b0[r]) * (np.arange(n) - tc0) / (tc1 - tc0)
            writable()[r] = X[r] - ramp
            changed[r] = True
            H[r].add("drift", "repaired", drift_ratio=float(drift[r]), drift_excess=excess)
    # ---------------------------------------------------------------- neighbours: dead, gain
    w = max(int(round(cfg.smooth_s * fs)), 1)
    base = (0.5 * (b0 + b1))[:, None]
    if changed.any():
        b0c, b1c = _edge_medians(X, e)
        base = (0.5 * (b0c + b1c))[:, None]
    D = X - base
    csum = np.cumsum(D, axis=1)
    S = _smooth(D, w, csum)
    ms = np.einsum("ij,ij->i", S, S) / S.shape[1]
    act = np.sqrt(ms)
    # relative standard error of an rms estimate from the noise projected on the signal
    sig_act = sigma / np.maximum(act, 1e-300) / math.sqrt(n)
    if m > 1:
        al, sl, sal = act.tolist(), sigma.tolist(), sig_act.tolist()
        for r in np.flatnonzero(alive).tolist():
            others = [al[j] for j in range(m) if j != r and live[j]]
            if not others:
                continue
            ref = _median(others)
            ratio = al[r] / ref if ref > 0 else 1.0
            # lifeless: far below the others, or no more than its own smoothed noise while
            # the others carry a signal well above theirs
            noise_only = al[r] < 2.0 * sl[r] / math.sqrt(w) and \
                ref > 5.0 * _median([sl[j] for j in range(m) if j != r and live[j]]) \
                / math.sqrt(w)
            if ratio < cfg.dead_ratio or noise_only:
                H[r].add("dead", "excluded", activity_ratio=ratio)
                alive[r] = live[r] = False
        # the gain comparisons use the standard deviation of the smoothed signal (about its
        # mean): the rms about the edge baseline also carries the baseline's own noise,
        # shared by every sample, which doubled its spread on load cells (whose pulses have
        # a large mean); the sd's relative error is sigma / (sd sqrt(n)) (docs/health.md)
        sd = np.sqrt(np.maximum(ms - (np.add.reduce(S, axis=1) / S.shape[1]) ** 2, 0.0))
        al = sd.tolist()
        sal = (sigma / np.maximum(sd, 1e-300) / math.sqrt(n)).tolist()
        memo: dict[int, tuple[float, float] | None] = {}   # (per set of alive sensors)
        # the neighbours' scatter as it is before any exclusion: on rough track the sleepers
        # really carry loads 10-20 % apart, and taking the scatter again after each exclusion
        # let it shrink until sensor after sensor was "the worst outlier" (a cascade that
        # excluded 8 of 10 healthy sensors of an ore-high passage)
        floor0: dict[int, float] = {}

        def gain_ratio(r: int) -> tuple[float, float] | None:
            """(sd ratio to the neighbours, its sigma), None without two neighbours."""
            if r in memo:
                return memo[r]
            memo[r] = g = _gain_ratio(r)
            return g

        def _gain_ratio(r: int) -> tuple[float, float] | None:
            same = [j for j in range(m) if j != r and live[j] and rails[j] == rails[r]]
            pool = same if len(same) >= 2 else [j for j in range(m) if j != r and live[j]]
            if len(pool) < 2:
                return None
            ref = _median([al[j] for j in pool])
            ratio = al[r] / ref if ref > 0 else 1.0
            sig_r = math.hypot(sal[r], _median([sal[j] for j in pool]))
            if len(pool) >= 3:  # the scatter of the neighbours themselves (physics, noise)
                dev = [abs(al[j] / ref - 1.0) for j in pool]
                sig_r = max(sig_r, 1.4826 * _median(dev))
            sig_r = max(sig_r, floor0.setdefault(r, sig_r))
            if abs(ratio - 1.0) > max(cfg.gain_ratio, cfg.gain_k * sig_r):
                # a candidate: add the sleepers' own spread beyond noise (rough track)
                sig_r = math.hypot(sig_r, dynamic_spread(r))
            return ratio, sig_r

        live0 = list(live)    # the sensors alive before any gain exclusion
        spread0: dict[int, float] = {}
        if health.site_evidence is not None:
            _gain_evidence(health.site_evidence, ids, al, sal, live, rails, pos, mates)

        def dynamic_spread(r: int) -> float:
            """The spread of the other sensors' sd ratios (each to its own rail's others, ``r``
            left out, as before any exclusion) beyond what their noise explains: on rough track
            the sleepers carry dynamic loads 10-40 % apart, and a sensor's ratio is then not a
            gain error unless it stands out of that spread too (0 on smooth track)."""
            if r in spread0:
                return spread0[r]
            d2, v2 = [], []
            for j in range(m):
                if j == r or not live0[j]:
                    continue
                refs = [k for k in range(m) if k != r and k != j and live0[k]
                        and rails[k] == rails[j]]
                if not refs:
                    continue
                ref = _median([al[k] for k in refs])
                if ref <= 0:
                    continue
                d2.append((al[j] / ref - 1.0) ** 2)
                v2.append(sal[j] ** 2 + _median([sal[k] ** 2 for k in refs]))
            # the ratios' mean square beyond their noise's, less two standard errors of the
            # noise's own mean square (2 v sqrt(2 / k) of k ratios): on smooth track a few
            # ratios' chance spread must not raise the threshold (it cost ~10 % of the 5 %
            # gain errors named)
            k = len(d2)
            v = (sum(d2) - sum(v2) * (1.0 + 2.0 * math.sqrt(2.0 / k))) / k if k >= 2 else 0.0
            spread0[r] = g = math.sqrt(max(v, 0.0))
            return g

        while True:  # the worst gain outlier first, then the others again without it
            worst_r, worst_x, worst_ev = None, 1.0, {}
            memo.clear()
            for r in np.flatnonzero(alive).tolist():
                g = gain_ratio(r)
                if g is None:
                    continue
                ratio, sig_r = g
                x = abs(ratio - 1.0) / max(cfg.gain_ratio, cfg.gain_k * sig_r)
                # a gain error is one channel's: the rail-to-rail ratio at its sleeper must
                # differ from the same ratio at the other sleepers too. What the train does
                # to one sleeper (a slower passage over it, an axle standing on it, the
                # track's response there) it does to both rails, and a lateral offset of the
                # load is the same at every sleeper: both cancel in that comparison.
                partner = [j for j in mates[r] if live[j]]
                ev = dict(gain_ratio=ratio, gain_sigma=sig_r)
                if x > 1.0 and partner and al[partner[0]] > 0:
                    p = partner[0]
                    pq = [(a, b) for a in range(m) for b in range(m)
                          if a != r and live[a] and live[b] and rails[a] == rails[r]
                          and rails[b] == rails[p] and abs(pos[a] - pos[b]) < 1e-3
                          and al[b] > 0]
                    if pq:
                        pairs_q = [al[a] / al[b] for a, b in pq]
                        ref_q = _median(pairs_q)
                        # noise of this sleeper's ratio and of the reference (the median of
                        # k ratios: variance ~ (pi/2) / k of one, 1 / k for k <= 2)
                        v_ref = _median([sal[a] ** 2 + sal[b] ** 2 for a, b in pq])
                        v_ref *= (1.0 if len(pq) <= 2 else math.pi / 2) / len(pq)
                        sig_q = math.sqrt(sal[r] ** 2 + sal[p] ** 2 + v_ref)
                        if len(pairs_q) >= 3:
                            sig_q = max(sig_q, 1.4826 * _median(
                                [abs(q / ref_q - 1.0) for q in pairs_q]))
                        dq = al[r] / al[p] / ref_q - 1.0
                        xq = abs(dq) / max(cfg.gain_ratio, cfg.gain_pair_k * sig_q)
                        if xq <= 1.0:
                            x = 0.0
                        else:
                            ev.update(pair_ratio=1.0 + dq, pair_sigma=sig_q)
                if x > 1.0 and history is not None and \
                        history.stat(ids[r], "gain_ratio") is not None:
                    # a candidate within its channel's own history (learned centre and
                    # scatter) is the site's normal; one that steps away from it is named
                    same = [j for j in range(m) if j != r and live[j] and rails[j] == rails[r]]
                    pool = same if len(same) >= 2 else [j for j in range(m)
                                                        if j != r and live[j]]
                    noise_r = math.hypot(sal[r], _median([sal[j] for j in pool]))
                    pair_h = _pair_quotient(r, al, sal, live, rails, pos, mates)
                    if _gain_vs_history(history, ids[r], ratio, noise_r, pair_h, cfg, ev) <= 1:
                        x = 0.0
                if x > worst_x:
                    worst_r, worst_x, worst_ev = r, x, ev
            if worst_r is None:
                break
            H[worst_r].add("gain_mismatch", "excluded", **worst_ev)
            alive[worst_r] = live[worst_r] = False
    # ---------------------------------------------------------------- neighbours: timing
    L = max(int(math.ceil(cfg.skew_search_s * fs)), 2)
    pairs = [(i, j) for i in range(m) for j in range(i + 1, m)
             if live[i] and live[j] and j in mates[i]]
    skewed: list[tuple[int, int, float, float]] = []
    hist_skewed: list[tuple[int, int, float, float, float]] = []
    if pairs:
        # compare arrivals in the signal's own band: smooth over half its time scale
        # (rms(s) / rms(s') in samples; a slow train's pulses are long)
        dS = S[:, 1:] - S[:, :-1]
        ds2 = np.einsum("ij,ij->i", dS, dS) / dS.shape[1] - 2.0 * (sigma / w) ** 2
        # (Python floats: a quotient beyond the float range is inf, as numpy's, but without
        # numpy's "overflow encountered in divide" on the user's console — a stop-and-go
        # passage's derivative energy is all noise, ds2 <= 0; division and square root are
        # correctly rounded in both, so every finite value is the same)
        tau = [math.sqrt(a / max(b, 1e-300)) for a, b, ok
               in zip(ms.tolist(), ds2.tolist(), alive.tolist()) if ok]
        w2 = int(min(max(w, 0.5 * _median(tau)), max(n // 8, 1)))
        S2 = _smooth(D, w2, csum) if w2 > w else S
    sgl = sigma.tolist()
    lags = []
    for i, j in pairs:
        a, b = S2[i], S2[j]
        lag, rho = _lag_xcorr(a, b, L)
        # lag precision (samples): noise of both over the energy of the signal's derivative
        # (derivative energy from the smoothed signal: its noise is w2^2 times smaller)
        d = S2[i, 1:] - S2[i, :-1]
        q = sgl[i] / w2
        energy = max(float(d @ d) - 2.0 * len(d) * (q * q), 1e-300)
        lags.append((i, j, lag, math.hypot(sgl[i], sgl[j]) / math.sqrt(energy), rho))
    for i, j, lag, sig_lag, rho in lags:
        # (health 1.4.0: a maximum at the end of the search range is no measured lag: at low
        # SNR the correlation of slow trains' long pulses can run off to the limit)
        if abs(lag) / fs > max(cfg.skew_s, cfg.skew_k * sig_lag / fs) and rho > 0.5 \
                and abs(lag) < L:
            sig_noise = sig_lag
            # a candidate (health 1.3.0): add the other pairs' lag spread beyond noise. On
            # rough track the rails' dynamic loads differ and the pulses' shapes with them:
            # the left/right lag scatters from sleeper to sleeper by +-0.3-1.9 ms against a
            # noise sigma of ~0.1 ms; a skew is one sensor's clock and must stand out of that
            # scatter too (0 on smooth track, where the other pairs' lags are noise)
            sig_lag = math.hypot(sig_lag, _lag_spread(lags, i, j))
            if abs(lag) / fs > max(cfg.skew_s, cfg.skew_k * sig_lag / fs):
                hs = history.stat(ids[i], "skew_s") if history is not None else None
                if hs is not None:
                    # a candidate within its channel's own history (its usual lag off, its
                    # own scatter) is the site's normal; one that steps away from it is named
                    d = lag / fs - hs["centre"]
                    sh = math.hypot(sig_noise / fs, hs["beyond"])
                    if abs(d) > max(cfg.skew_s, cfg.skew_k * sh):
                        hist_skewed.append((i, j, d, sh, sig_noise / fs))
                    continue
                skewed.append((i, j, lag / fs, sig_lag / fs, sig_noise / fs))
    if health.site_evidence is not None:
        _timing_evidence(health.site_evidence, ids, lags, S, pos, rails, alive, fs)
    if skewed:
        _resolve_skew(skewed, S, pos, rails, alive, H, fs)
    if hist_skewed:
        _resolve_skew_history(hist_skewed, history, ids, S, pos, rails, alive, H, fs)
    for r in np.flatnonzero(changed):
        if H[r].use == "repaired":
            health.repaired[ids[r]] = np.ascontiguousarray(X[r]).copy()


def _gain_evidence(out, ids, al, sal, live, rails, pos, mates) -> None:
    """Every live sensor's gain statistics (as the gain test computes them, before any gain
    exclusion): ``gain_ratio`` (sd over the median of its rail's others, else of all others)
    with its noise sigma ``gain_noise``, and ``pair_ratio``: its sd over its partner's (other
    rail, same sleeper) divided by the median of that quotient at the other sleepers, with
    ``pair_noise``."""
    m = len(ids)
    for r in range(m):
        if not live[r]:
            continue
        ev = out.setdefault(ids[r], {})
        same = [j for j in range(m) if j != r and live[j] and rails[j] == rails[r]]
        pool = same if len(same) >= 2 else [j for j in range(m) if j != r and live[j]]
        if len(pool) >= 2:
            ref = _median([al[j] for j in pool])
            if ref > 0:
                ev["gain_ratio"] = al[r] / ref
                ev["gain_noise"] = math.hypot(sal[r], _median([sal[j] for j in pool]))
        q = _pair_quotient(r, al, sal, live, rails, pos, mates)
        if q is not None:
            ev["pair_ratio"], ev["pair_noise"] = q


def _timing_evidence(out, ids, lags, S, pos, rails, alive, fs) -> None:
    """Every left/right pair's lag (s; ``skew_s`` of a sensor: how late it is against its
    partner) with its noise sigma ``skew_noise_s`` and correlation ``skew_rho``, and, on rails
    with three or more sleepers, every sensor's arrival time off the line through its rail's
    arrivals (``line_resid_s``)."""
    for i, j, lag, sig, rho in lags:
        for r, sgn in ((i, 1.0), (j, -1.0)):
            ev = out.setdefault(ids[r], {})
            ev.update(skew_s=sgn * lag / fs, skew_noise_s=sig / fs, skew_rho=rho)
    for rail_id in set(rails):
        got = _rail_residuals(S, pos, rails, alive, fs, rail_id)
        if got is not None:
            for k, v in zip(got[0], got[1].tolist()):
                out.setdefault(ids[k], {})["line_resid_s"] = v


def _rail_residuals(S, pos, rails, alive, fs, rail_id):
    """(sensors, arrival residuals off the rail's line (s), hat-complement I - H) of the live
    sensors of one rail, None with fewer than three sleepers."""
    rail = [k for k in range(len(rails)) if rails[k] == rail_id and alive[k]]
    xs = np.array([pos[k] for k in rail])
    if len(set(np.round(xs, 3))) < 3:
        return None
    ref = rail[int(np.argmin(xs))]
    t = np.array([_arrival_lag(S[k], S[ref]) / fs for k in rail])
    res = t - np.polyval(np.polyfit(xs, t, 1), xs)
    A = np.stack([np.ones_like(xs), xs], axis=1)
    M = np.eye(len(xs)) - A @ np.linalg.solve(A.T @ A, A.T)
    return rail, res, M


def _pair_quotient(r, al, sal, live, rails, pos, mates):
    """(sd over the partner's sd divided by the median of that quotient at the other
    sleepers, its noise sigma) of sensor ``r``; None without a partner or other sleepers."""
    m = len(al)
    partner = [j for j in mates[r] if live[j]]
    if not partner or al[partner[0]] <= 0:
        return None
    p = partner[0]
    pq = [(a, b) for a in range(m) for b in range(m)
          if a != r and live[a] and live[b] and rails[a] == rails[r]
          and rails[b] == rails[p] and abs(pos[a] - pos[b]) < 1e-3 and al[b] > 0]
    if not pq:
        return None
    ref_q = _median([al[a] / al[b] for a, b in pq])
    v_ref = _median([sal[a] ** 2 + sal[b] ** 2 for a, b in pq])
    v_ref *= (1.0 if len(pq) <= 2 else math.pi / 2) / len(pq)
    return al[r] / al[p] / ref_q, math.sqrt(sal[r] ** 2 + sal[p] ** 2 + v_ref)


def _gain_vs_history(history, sid, ratio, noise, pair, cfg, ev) -> float:
    """How far (in thresholds; > 1: a gain error) a channel's gain steps away from its
    history: its log gain ratio off the learned centre over max(gain_ratio, gain_k sigma),
    sigma = this passage's noise and the channel's learned scatter beyond noise in quadrature;
    0 unless its rail-to-rail quotient (where there is one and a history of it) is off its
    centre by more than max(gain_ratio, gain_pair_k sigma_q) too."""
    hg = history.stat(sid, "gain_ratio")
    if ratio <= 0:
        return 0.0
    d = math.log(ratio) - hg["centre"]
    s = math.hypot(noise, hg["beyond"])
    lim = math.log1p(cfg.gain_ratio)
    x = abs(d) / max(lim, cfg.gain_k * s)
    if x <= 1.0:
        return 0.0
    ev.update(history_gain_offset=d, history_gain_sigma=s)
    hq = history.stat(sid, "pair_ratio")
    if hq is not None and pair is not None and pair[0] > 0:
        dq = math.log(pair[0]) - hq["centre"]
        sq = math.hypot(pair[1], hq["beyond"])
        ev.update(history_pair_offset=dq, history_pair_sigma=sq)
        if abs(dq) <= max(lim, cfg.gain_pair_k * sq):
            return 0.0
    return x


#: chi-square margin by which one sensor of a pair must explain its rails' arrivals better
#: than the other to be named as the skewed one (with a site history)
SKEW_HISTORY_CHI2 = 9.0


def _resolve_skew_history(cands, history, ids, S, pos, rails, alive, H, fs) -> None:
    """Name the skewed sensor of each pair whose lag stepped away from its history (``d``: the
    lag off the learned centre, i late against j if positive): the hypothesis "i's clock is
    late by d" expects i's rail's arrival residuals to move by d (I - H) e_i off their learned
    centres and j's rail's not at all; "j's is early by d" the converse. The one whose chi
    square is smaller by SKEW_HISTORY_CHI2 is named (excluded); else both keep their data with
    the reason (and on fewer than three sleepers). If neither explains the rails' arrivals
    better than no skew at all (by the same margin), the lag is not one sensor's clock (as the
    health 1.4.0 rule without a history: rough track's lag, seen in neither rail's line) and
    the pair is left alone."""
    for i, j, d, sig, sig_noise in cands:
        chi = {}
        ok = True
        rails_of = {}
        for r in (i, j):
            got = _rail_residuals(S, pos, rails, alive, fs, rails[r])
            if got is None or r not in got[0]:
                ok = False
                break
            rail, res, M = got
            cen, sc = [], []
            for k in rail:
                hl = history.stat(ids[k], "line_resid_s")
                if hl is None:
                    ok = False
                    break
                cen.append(hl["centre"])
                sc.append(math.hypot(hl["beyond"], sig_noise / math.sqrt(2.0)))
            if not ok:
                break
            rails_of[r] = (rail, res - np.array(cen), M, np.array(sc))
        if ok:
            for r, shift in ((i, d), (j, -d)):
                total = 0.0
                for q, (rail, dev, M, sc) in rails_of.items():
                    exp = shift * M[:, rail.index(r)] if q == r else 0.0 * dev
                    total += float(np.sum(((dev - exp) / np.maximum(sc, 1e-12)) ** 2))
                chi[r] = total
            if rails[i] == rails[j]:
                ok = False
        if ok:
            null = sum(float(np.sum((dev / np.maximum(sc, 1e-12)) ** 2))
                       for rail, dev, M, sc in rails_of.values())
            if min(chi.values()) > null - SKEW_HISTORY_CHI2:
                continue
        if ok and abs(chi[i] - chi[j]) > SKEW_HISTORY_CHI2:
            bad = i if chi[i] < chi[j] else j
            H[bad].add("timing_skew", "excluded", skew_s=d if bad == i else -d,
                       skew_sigma_s=sig, history_chi2_margin=abs(chi[i] - chi[j]))
            alive[bad] = False
        else:
            H[i].add("timing_skew", "used", skew_s=d, skew_sigma_s=sig)
            H[j].add("timing_skew", "used", skew_s=-d, skew_sigma_s=sig)


def _lag_spread(lags, i: int, j: int) -> float:
    """The spread (samples, rms) of the other left/right pairs' lags (those sharing neither
    sensor of the pair ``i, j``, correlated with rho > 0.5) beyond what their noise explains:
    their mean square less their noise's, less two standard errors of that noise's mean square
    (2 v sqrt(2 / k) of k lags), as the gain test's sleeper spread; 0 with fewer than two."""
    d2 = [lag * lag for a, b, lag, _, rho in lags if rho > 0.5 and not {a, b} & {i, j}]
    v2 = [s * s for a, b, _, s, rho in lags if rho > 0.5 and not {a, b} & {i, j}]
    k = len(d2)
    if k < 2:
        return 0.0
    v = (sum(d2) - sum(v2) * (1.0 + 2.0 * math.sqrt(2.0 / k))) / k
    return math.sqrt(max(v, 0.0))


def _shared_events(flags: dict, ares: np.ndarray, sigma: np.ndarray, alive: np.ndarray,
             cfg: HealthConfig, fs: float) -> dict:
    """Of each row's spike candidates (``flags[r]``: residual samples), those another sensor of
    the group sees too: a residual above ``spike_pair_k`` noise sigmas within
    ``shared_window_s``. An EMI spike is one channel's (no other sensor sees
    it); a wheel flat's blow loads the rail, and the partner and the neighbouring sleepers see it
    within a few ms. A sensor with candidates that no other sensor sees (a spiky channel)
    corroborates nobody (two interfering channels do not make a blow). Returns {row: mask
    of its candidates seen elsewhere} for the rows with any."""
    hit = [r for r, f in flags.items() if f.any()]
    if not hit:
        return {}
    W = max(int(math.ceil(cfg.shared_window_s * fs)), 1)
    strong = ares > (cfg.spike_pair_k * sigma)[:, None]
    strong &= alive[:, None]

    def dilate(x: np.ndarray) -> np.ndarray:
        c = np.concatenate(([0], np.cumsum(x, dtype=np.int64)))
        n = len(x)
        i = np.arange(n)
        return (c[np.minimum(i + W + 1, n)] - c[np.maximum(i - W, 0)]) > 0

    def seen_by(r: int, rows: np.ndarray) -> np.ndarray:
        others = rows.copy()
        others[r] = False
        return dilate(strong[others].any(axis=0)) if others.any() else np.zeros(
            ares.shape[1], bool)

    every = np.ones(len(ares), bool)
    first = {r: flags[r] & seen_by(r, every) for r in hit}
    spiky = np.zeros(len(ares), bool)
    for r in hit:
        n_lone = len(_runs(flags[r] & ~first[r])[0])
        spiky[r] = n_lone >= 2 and n_lone > len(_runs(first[r])[0])
    if spiky.any():
        # without the spiky channels: what the others still see of each other; a candidate
        # only a spiky channel saw is itself unconfirmed and corroborates nothing
        quiet = ~spiky
        strong[spiky] = False
        second = {r: flags[r] & seen_by(r, quiet) for r in hit if not spiky[r]}
        for r, s in second.items():
            strong[r] &= ~(flags[r] & ~s)
        first = {r: flags[r] & seen_by(r, quiet) for r in hit}
    return {r: s for r, s in first.items() if s.any()}


def _resolve_skew(skewed, S, pos, rails, alive, H, fs) -> None:
    """Name the skewed sensor of each left/right pair that disagrees: the one whose rail's
    arrival times (vs position) stop lying on a straight line; ambiguous with fewer than three
    sleepers (both sensors keep their data and carry ``timing_skew``).

    Health 1.4.0: a clock skew is one sensor's, so on three or more sleepers it must show in
    that sensor's rail: its arrival off the line through the rail's others by the lag (the
    rms residual of one point displaced by ``lag`` in a line fit of k points with leverage h is
    ``|lag| sqrt((1 - h) / k)``, ``expected``). If neither rail's misfit reaches half of that
    expectation, the pair's lag is shared along the site (a lag the same on every pair or
    changing linearly with position: the wheelsets' lateral motion, a layout model mismatch);
    if both rails' misfits reach half of it, the arrival times of both rails are disturbed at
    that sleeper (the track's dynamic response on rough track, a wheel flat's blow): neither is one
    sensor's clock, and the pair is left alone. And the rail named must misfit by what the lag
    explains: beyond three times that (after its noise, ``sig_noise`` per arrival: a mean square of
    ``sig_noise^2 (k - 2) / k``) its arrival line is not to be trusted (at SNR 4 dB, the
    correlation of a slow train jumps between maxima): both kept with the reason."""
    for i, j, lag_s, sig, sig_noise in skewed:
        misfit, expected, noise2 = {}, {}, {}
        for r in (i, j):
            rail = [k for k in range(len(rails)) if rails[k] == rails[r] and alive[k]]
            xs = np.array([pos[k] for k in rail])
            if len(set(np.round(xs, 3))) < 3 or r not in rail:
                misfit = {}
                break
            ref = rail[int(np.argmin(xs))]
            t = np.array([_arrival_lag(S[k], S[ref]) / fs for k in rail])
            coef = np.polyfit(xs, t, 1)
            res = t - np.polyval(coef, xs)
            misfit[r] = float(np.sqrt(np.mean(res * res)))
            dx = xs - xs.mean()
            h = 1.0 / len(xs) + float(dx[rail.index(r)] ** 2 / np.sum(dx * dx))
            expected[r] = abs(lag_s) * math.sqrt(max(1.0 - h, 0.0) / len(xs))
            noise2[r] = sig_noise ** 2 * (len(xs) - 2) / len(xs)
        if misfit:
            share = {r: misfit[r] / expected[r] if expected[r] > 0 else 0.0 for r in misfit}
            if max(share.values()) < 0.5 or min(share.values()) >= 0.5 and \
                    max(misfit.values()) <= 3 * min(misfit.values()):
                continue
        bad = max(misfit, key=misfit.get) if misfit else None
        if bad is not None and max(misfit.values()) > 3 * min(misfit.values()) and \
                misfit[bad] ** 2 - noise2[bad] <= (3.0 * expected[bad]) ** 2:
            other = j if bad == i else i
            H[bad].add("timing_skew", "excluded", skew_s=lag_s if bad == i else -lag_s,
                       skew_sigma_s=sig, line_misfit_s=misfit[bad],
                       other_rail_misfit_s=misfit[other])
            alive[bad] = False
        else:
            H[i].add("timing_skew", "used", skew_s=lag_s, skew_sigma_s=sig)
            H[j].add("timing_skew", "used", skew_s=-lag_s, skew_sigma_s=sig)


# ================================================================ passage cache
def passage_health(passage: "Passage", config: HealthConfig | None = None,
                   history: Any = None) -> Health:
    """``assess(passage, config, history=history)`` computed once per passage and set of
    signals (cached on the passage object; a changed signal list, a replaced Signal or another
    ``history`` object recomputes it)."""
    key = tuple(passage.signals)
    hit = passage.__dict__.get("_railrec_health")
    if hit is not None and len(hit[0]) == len(key) and all(a is b for a, b in zip(hit[0], key)) \
            and hit[1] is (config or DEFAULT) and all(
                a.samples is b for a, b in zip(key, hit[3])) and \
            (hit[4] if len(hit) > 4 else None) is history:
        return hit[2]
    h = assess(passage, config, history=history)
    passage.__dict__["_railrec_health"] = (key, config or DEFAULT, h,
                                           tuple(s.samples for s in key), history)
    return h


__all__ = ["DEFAULT", "Health", "HealthConfig", "REASONS", "SensorHealth", "VERDICTS",
           "VERDICT_RULES", "assess", "compose_quality", "inherit_uncertainty",
           "mark_disagreement", "passage_health",
           "report_lines", "verdict_of", "worst"]
