"""A site's history of health evidence (docs/health.md, "A site's history").

A gain error or a clock skew belongs to the channel and stays from passage to passage; what
rough track does to one sleeper (it carries more, its load peak comes early) has a large
constant part at a site too. :class:`SiteHistory` keeps, per sensor of one station, the robust
centre and the scatter beyond noise of the statistics the health stage tests — the gain ratio
and the rail-to-rail quotient (log), the left/right lag and the arrival off the rail's line —
learned from earlier passages (``assess(passage, evidence=True).site_evidence``).
``assess(passage, history=...)`` then judges a gain or skew candidate against its channel's
own history: within it, the site's normal; stepped away from it, named.

Pure numpy/JSON; the history is a small JSON object stored next to an archive
(:meth:`SiteHistory.save` writes it atomically). It never updates itself: a channel's history
is what it was when learned (so a fault that appears later steps away from it), and a channel
that was faulty in most of the learned passages is learned as the site's normal (say so when
learning: :meth:`SiteHistory.off_centre` lists the channels whose centre is far off).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from railrec.errors import RailrecError
from railrec.files import atomic_output

FORMAT = "railrec.site_health"
FORMAT_VERSION = 1

#: the statistics kept per sensor: (key in ``site_evidence``, its noise key or None, log?)
STATS: tuple[tuple[str, str | None, bool], ...] = (
    ("gain_ratio", "gain_noise", True),
    ("pair_ratio", "pair_noise", True),
    ("skew_s", "skew_noise_s", False),
    ("line_resid_s", None, False),
)

#: a statistic is used only when learned from at least this many passages
MIN_PASSAGES = 8


class SiteHistoryError(RailrecError):
    """A site-history file that cannot be read or does not fit the passage."""


def _value(stat: str, log: bool, v: float) -> float | None:
    if v is None or not math.isfinite(v) or (log and v <= 0):
        return None
    return math.log(v) if log else float(v)


class SiteHistory:
    """Per sensor and statistic: ``n`` passages, ``centre`` (median; log for the ratios),
    ``beyond`` (the robust scatter, 1.4826 MAD, less the mean noise variance: what speed,
    vehicle and track add) and ``noise`` (rms of the learned passages' noise sigma)."""

    def __init__(self, sensors: Mapping[str, Mapping[str, Mapping[str, float]]],
                 passages: int, station: str | None = None) -> None:
        self.sensors = {sid: {k: dict(v) for k, v in st.items()} for sid, st in sensors.items()}
        self.passages = int(passages)
        self.station = station

    # ------------------------------------------------------------------ learning
    @classmethod
    def learn(cls, evidence: Iterable[Mapping[str, Mapping[str, float]]],
              station: str | None = None) -> "SiteHistory":
        """From the ``site_evidence`` of earlier passages of one station."""
        vals: dict[tuple[str, str], list[float]] = {}
        noise: dict[tuple[str, str], list[float]] = {}
        n = 0
        for ev in evidence:
            n += 1
            for sid, e in ev.items():
                for stat, nkey, log in STATS:
                    v = _value(stat, log, e.get(stat))
                    if v is None:
                        continue
                    vals.setdefault((sid, stat), []).append(v)
                    if nkey is not None and e.get(nkey) is not None:
                        noise.setdefault((sid, stat), []).append(float(e[nkey]))
        sensors: dict[str, dict[str, dict[str, float]]] = {}
        for (sid, stat), xs in sorted(vals.items()):
            x = np.asarray(xs, float)
            c = float(np.median(x))
            total = 1.4826 * float(np.median(np.abs(x - c)))
            nz = noise.get((sid, stat), [])
            nrms = math.sqrt(float(np.mean(np.square(nz)))) if nz else 0.0
            beyond = math.sqrt(max(total * total - nrms * nrms, 0.0))
            sensors.setdefault(sid, {})[stat] = {"n": len(xs), "centre": c, "beyond": beyond,
                                                 "noise": nrms}
        return cls(sensors, n, station)

    def stat(self, sid: str, stat: str) -> Mapping[str, float] | None:
        """The learned statistic of a sensor (None: not learned from ``MIN_PASSAGES``)."""
        s = self.sensors.get(sid, {}).get(stat)
        return s if s is not None and s["n"] >= MIN_PASSAGES else None

    def off_centre(self, gain: float = 0.03) -> list[str]:
        """Sensors whose learned gain ratio and rail-to-rail quotient are both more than
        ``gain`` off 1 (log) in the same direction: either the site's normal or a channel that
        was faulty while the history was learned; the history cannot tell (check the channel)."""
        out = []
        lim = math.log1p(gain)
        for sid, st in self.sensors.items():
            g, q = st.get("gain_ratio"), st.get("pair_ratio")
            if g and q and abs(g["centre"]) > lim and abs(q["centre"]) > lim \
                    and g["centre"] * q["centre"] > 0:
                out.append(sid)
        return out

    # ------------------------------------------------------------------ JSON
    def as_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": FORMAT_VERSION, "station": self.station,
                "passages": self.passages, "min_passages": MIN_PASSAGES,
                "sensors": self.sensors}

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), sort_keys=True, indent=1) + "\n"

    def digest(self) -> str:
        """sha256 of the canonical JSON (for provenance)."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    @classmethod
    def from_dict(cls, d: Any, source: str = "site history") -> "SiteHistory":
        if not isinstance(d, Mapping) or d.get("format") != FORMAT:
            raise SiteHistoryError(f"{source}: not a railrec site-health history "
                                   f"(format {FORMAT!r} missing)")
        if d.get("version") != FORMAT_VERSION:
            raise SiteHistoryError(f"{source}: site-health history version {d.get('version')!r}"
                                   f" (this railrec reads {FORMAT_VERSION})")
        sensors = d.get("sensors")
        if not isinstance(sensors, Mapping):
            raise SiteHistoryError(f"{source}: 'sensors' must be an object")
        for sid, st in sensors.items():
            for stat, v in (st.items() if isinstance(st, Mapping) else [(None, None)]):
                if not isinstance(v, Mapping) or not all(
                        isinstance(v.get(k), (int, float)) and math.isfinite(v[k])
                        for k in ("n", "centre", "beyond", "noise")):
                    raise SiteHistoryError(f"{source}: sensor {sid!r} statistic {stat!r} needs "
                                           f"finite n, centre, beyond, noise")
        return cls(sensors, int(d.get("passages", 0)), d.get("station"))

    def save(self, path: str | Path) -> None:
        with atomic_output(path) as f:
            f.write(self.to_json().encode())

    @classmethod
    def load(cls, path: str | Path) -> "SiteHistory":
        try:
            text = Path(path).read_text()
        except OSError as err:
            raise SiteHistoryError(f"{path}: cannot read site history: {err.strerror}") from None
        try:
            d = json.loads(text)
        except ValueError as err:
            raise SiteHistoryError(f"{path}: not JSON ({err})") from None
        return cls.from_dict(d, str(path))


__all__ = ["FORMAT", "FORMAT_VERSION", "MIN_PASSAGES", "STATS", "SiteHistory",
           "SiteHistoryError"]
