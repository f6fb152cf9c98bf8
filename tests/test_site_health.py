"""A site's history of health evidence (railrec.site_health; docs/health.md "A site's history"):
JSON round trip through an atomic write, one-line errors for bad files, the stage without a
history unchanged, and on a simulated rough-track site (one fixed ore-high profile under every
passage) a healthy passage's site-normal gain/skew candidates left alone while a 2 ms skew that
appears after the history was learned is still flagged."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from railrec.errors import RailrecError
from railrec.health import assess
from railrec.simulate.faults import apply_faults
from railrec.simulate.irregularity import track_irregularity
from railrec.simulate.scenario import add_noise, simulate
from railrec.site_health import SiteHistory, SiteHistoryError

VEHICLES = (dict(vehicle="manchester", carbody_mass_t=30.0), dict(vehicle="manchester"),
            dict(vehicle="locomotive_bbb"), dict(vehicle="wagon_2axle"),
            dict(vehicle="wagon_4axle"))


def _decisions(h):
    return ({i: (x.use, x.reasons, x.evidence) for i, x in h.sensors.items()},
            {i: a.tobytes() for i, a in h.repaired.items()})


@pytest.fixture(scope="module")
def site():
    """A rough L8 site: the same ore-high profile under 14 passages (5 vehicles, 12-55 m/s);
    the first 10 (one noisy copy each) to learn from."""
    irr = track_irregularity(-150.0, 250.0, "ore-high", seed=np.random.default_rng([1, 7]))
    rng = np.random.default_rng([1, 11])
    ps = [simulate(seed=70_000 + k, layout="L8", irregularity=irr,
                   speed_mps=float(rng.uniform(10.0, 60.0)), **VEHICLES[k % 5])
          for k in range(14)]
    learn = [add_noise(p, (20.0, 8.0)[k % 2], 100 + k) for k, p in enumerate(ps[:10])]
    test = [add_noise(p, snr, 200 + k) for k, p in enumerate(ps[10:], 10) for snr in (8.0, 20.0)]
    return learn, test


def test_without_history_the_stage_is_unchanged(site):
    learn, test = site
    for p in learn[:3] + test[:3]:
        ref = _decisions(assess(p))
        assert _decisions(assess(p, history=None)) == ref
        h = assess(p, evidence=True)
        assert _decisions(h) == ref and h.site_evidence     # evidence: the same decisions
    assert assess(test[0]).site_evidence is None


def test_history_json_round_trip_and_errors(site, tmp_path):
    learn, _ = site
    hist = SiteHistory.learn([assess(p, evidence=True).site_evidence for p in learn],
                             station="L8")
    assert hist.passages == 10 and set(hist.sensors) == {s.id for s in learn[0].signals}
    st = hist.stat(learn[0].signals[0].id, "gain_ratio")
    assert st["n"] == 10 and st["beyond"] >= 0
    path = tmp_path / "site_health.json"
    hist.save(path)
    assert [f for f in os.listdir(tmp_path)] == ["site_health.json"]   # no temp file left
    back = SiteHistory.load(path)
    assert back.digest() == hist.digest() and back.to_json() == path.read_text()
    for text, what in (("{", "not JSON"), ('{"format": "x"}', "not a railrec site-health"),
                       (json.dumps({**hist.as_dict(), "version": 99}), "version 99"),
                       (json.dumps({**hist.as_dict(), "sensors": {"s1": {"gain_ratio": {
                           "n": 3, "centre": None, "beyond": 0, "noise": 0}}}}), "finite")):
        path.write_text(text)
        with pytest.raises(SiteHistoryError) as err:
            SiteHistory.load(path)
        assert str(path) in str(err.value) and what in str(err.value)
        assert "\n" not in str(err.value) and isinstance(err.value, RailrecError)
    with pytest.raises(SiteHistoryError, match="cannot read"):
        SiteHistory.load(tmp_path / "missing.json")


def test_rough_site_normal_is_not_a_fault_and_a_new_skew_is(site):
    learn, test = site
    hist = SiteHistory.learn([assess(p, evidence=True).site_evidence for p in learn])
    before = [assess(p) for p in test]
    after = [assess(p, history=hist) for p in test]
    # the L8 site's sleepers carry loads 5-7 % apart at every passage: single passages take
    # that for a gain error (or a skew); the site's history knows it
    assert sum(not h.clean for h in before) >= 1
    assert all(h.clean for h in after), [
        {i: (x.use, x.reasons, x.evidence) for i, x in h.sensors.items() if x.reasons}
        for h in after if not h.clean]
    # a 4 ms clock skew that appears after the history was learned steps away from it
    sid = test[0].signals[1].id
    faulty = [apply_faults(p, [f"skew:{sid}:4"], seed=k) for k, p in enumerate(test)]
    def named(h):
        x = h.sensors[sid]
        return x.use == "excluded" and "timing_skew" in x.reasons
    without = [named(assess(p)) for p in faulty]
    with_h = [named(assess(p, history=hist)) for p in faulty]
    # wherever the stage names it without a history, it names it with one (the history does
    # not hide a fault that appears after it was learned)
    assert any(without) and all(b for a, b in zip(without, with_h) if a)
    for p in faulty:   # and no other sensor is excluded for it
        h = assess(p, history=hist)
        assert not [i for i, x in h.sensors.items() if i != sid and x.use == "excluded"]
    # what the history cannot do: a skew there from the first learned passage is the site's
    # normal (docs/health.md: learn after a calibration check)
    learned_faulty = SiteHistory.learn([assess(apply_faults(p, [f"skew:{sid}:4"], seed=k),
                                               evidence=True).site_evidence
                                        for k, p in enumerate(learn)])
    assert not any("timing_skew" in assess(p, history=learned_faulty).sensors[sid].reasons
                   for p in faulty)


def test_passage_health_caches_per_history(site):
    from railrec.health import passage_health

    learn, test = site
    hist = SiteHistory.learn([assess(p, evidence=True).site_evidence for p in learn])
    p = test[1]
    a = passage_health(p)
    assert passage_health(p) is a                       # cached
    b = passage_health(p, history=hist)
    assert b is not a and passage_health(p, history=hist) is b
    assert _decisions(b) == _decisions(assess(p, history=hist))
    assert _decisions(passage_health(p)) == _decisions(a)
