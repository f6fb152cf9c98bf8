"""FDA axle counts that were wrong (issue #15): strain gauge / FBG side lobes at 40-80 m/s."""

from __future__ import annotations

import pytest

from railrec.analyzers.fda import FDA
from railrec.errors import AnalyzerError

# (speed m/s, layout): every speed of the range, short and long layouts
CASES = [(40.0, "L16"), (50.0, "L1"), (60.0, "L5"), (70.0, "L1"), (80.0, "L16")]


@pytest.mark.parametrize("kind", ["strain_gauge", "fbg"])
@pytest.mark.parametrize("speed,layout", CASES)
def test_strain_gauge_and_fbg_counts_equal_truth(kind, speed, layout):
    """The trailing lobe of the rail bending (~2.5 m behind the second axle of a bogie) stood at
    about -20 dB in the max PSD of a strain gauge / FBG at 50-80 m/s and 1 kHz and was counted
    as an axle: 6 axles on the 4-axle Manchester wagon, clean and at 14 dB."""
    sim = pytest.importorskip("railrec.simulate")
    clean = sim.simulate(kind=kind, layout=layout, speed_mps=speed, snr_db=None, seed=0)
    truth = clean.truth["axle_count"]
    assert truth == 4
    fda = FDA()
    for snr, seed in [(None, 0), (14.0, 1), (8.0, 2)]:
        p = clean if snr is None else sim.add_noise(clean, snr, seed)
        s = fda.run(p, {}).summary
        assert s["axle_count"] == truth, (kind, speed, layout, snr, seed, s["axle_count"])
        assert abs(s["speed_mps"] / speed - 1.0) < 0.01


def test_load_check_is_what_removes_the_lobe():
    """Without the load check (min_load_db=None, FDA <= 1.4.0) the lobe is an axle again; with
    it the lobe is rejected because the station model gives it no load."""
    sim = pytest.importorskip("railrec.simulate")
    p = sim.simulate(kind="strain_gauge", layout="L1", speed_mps=70.0, seed=0)
    old = FDA(min_load_db=None).run(p, {})
    new = FDA().run(p, {})
    assert old.summary["axle_count"] == 6
    assert new.summary["axle_count"] == 4
    assert new.estimates["crossing_time_model"]["rejected_no_load"] == 2
    assert new.estimates["crossing_time_method"].startswith("model:")


def test_load_check_leaves_load_cells_alone():
    sim = pytest.importorskip("railrec.simulate")
    p = sim.simulate(kind="load_cell", layout="L1", speed_mps=70.0, seed=0)
    a, b = FDA(min_load_db=None).run(p, {}), FDA().run(p, {})
    assert a.summary == b.summary
    assert "rejected_no_load" not in b.estimates["crossing_time_model"]


def test_min_load_db_validated():
    with pytest.raises(AnalyzerError, match="min_load_db"):
        FDA(min_load_db=3.0)
    assert FDA(min_load_db=None).config.min_load_db is None


def test_min_load_db_default_leaves_the_config_digest():
    """A new field at its default does not change the provenance of existing files."""
    d = FDA().config_dict()
    assert "min_load_db" not in d
    assert FDA(min_load_db=-30.0).config_dict()["min_load_db"] == -30.0
