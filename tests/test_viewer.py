"""Tests of railrec.viewer (export to rerun .rrd) and the ``railrec view`` command.

Every exported file is read back with ``rerun.chunk.RrdReader`` and checked
with ``rerun rrd verify``. rerun's analytics are disabled (config and data
directories in a temporary folder); nothing binds to a network address.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from railrec.passage import Passage
from railrec.viewer import (
    DB_LEVELS,
    ViewerError,
    auto_decimation,
    colorize,
    export,
    level_db,
    minmax_indices,
    quantize_db,
    SPECTROGRAM_ASPECT,
    shown_band_hz,
    spectrogram_db,
    lowpass_cutoff_hz as tda_cutoff_hz,  # renamed: the core viewer names no analyzer
    window_mask,
)
from tests.synthetic import synthetic_passage

RERUN = str(Path(sys.executable).with_name("rerun"))


@pytest.fixture(scope="module", autouse=True)
def _rerun_env(tmp_path_factory):
    """Keep rerun's config/analytics out of the user's home, analytics off."""
    d = tmp_path_factory.mktemp("rerun_home")
    old = {k: os.environ.get(k) for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "RERUN_ANALYTICS")}
    os.environ.update(
        XDG_CONFIG_HOME=str(d / "config"), XDG_DATA_HOME=str(d / "data"), RERUN_ANALYTICS="0"
    )
    subprocess.run([RERUN, "analytics", "disable"], capture_output=True, timeout=60)
    yield
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


# -- helpers -----------------------------------------------------------------


def analyzed_passage(
    speed=20.0, fs=2000.0, sleepers=(64, 65, 66), seed=0, snr_db=30.0, with_wim=True, with_tda=True
) -> Passage:
    """A synthetic passage with hand-made fda/tda/wim estimates (axle times = truth + jitter)."""
    p = synthetic_passage(speed=speed, sleepers=sleepers, fs=fs, snr_db=snr_db, seed=seed)
    rng = np.random.default_rng(seed + 1)
    truth_t = p.truth["axle_times_s"]
    ids = p.station.ids
    fda = {
        "speed_mps": speed,
        "direction": 1,
        "axle_count": 4,
        "threshold_db": -24.0,
        "axle_speeds_mps": np.full(4, speed),
        "axle_spacing_m": np.diff(p.truth["axle_positions_m"]),
        "vehicles": [{"first_axle": 1, "axle_count": 4}],
    }
    for sid in ids:
        fda[f"axle_times_s/{sid}"] = np.asarray(truth_t[sid]) + rng.normal(0, 2e-3, 4)
        tt = np.arange(int(p.duration_s / 0.024)) * 0.024
        fda[f"max_psd_t_s/{sid}"] = tt
        fda[f"max_psd_db/{sid}"] = -40 + 30 * np.exp(
            -(((tt[:, None] - np.asarray(truth_t[sid])[None]) / 0.03) ** 2)
        ).sum(1)
    fda["summary"] = {
        "speed_mps": speed,
        "direction": 1,
        "axle_count": 4,
        "axle_times_s": {k: [float(v) for v in fda[f"axle_times_s/{k}"]] for k in ids},
    }
    est = {"fda": fda}
    if with_tda:
        n = len(p.signals[0].samples)
        lag = np.arange(-n + 1, n) / fs
        est["tda"] = {
            "speed_mps": speed * 1.001,
            "direction": 1,
            "axle_count": 4,
            "pair_speeds_mps": np.array([speed, speed * 1.002]),
            "autocorr/lag_s": lag[lag >= 0],
            "autocorr/value": np.exp(-lag[lag >= 0]),
            "peaks/lag_s": np.array([2.56, 19.0, 21.56]) / speed,
            f"xcorr/{ids[0][:-1]}-{ids[2][:-1]}/lag_s": lag,
            f"xcorr/{ids[0][:-1]}-{ids[2][:-1]}/value": np.exp(
                -(((lag - 0.6 / speed) / 0.01) ** 2)
            ),
            "summary": {"speed_mps": speed * 1.001, "direction": 1, "axle_count": 4},
        }
    if with_wim:
        L = np.asarray(p.truth["static_wheel_loads_N"]["left"])
        R = np.asarray(p.truth["static_wheel_loads_N"]["right"])
        mass = float((L + R).sum() / 9.81 / 1e3)
        est["wim"] = {
            "wheel_loads_N/left": L * 1.003,
            "wheel_loads_N/right": R * 0.998,
            "axle_loads_N": L * 1.003 + R * 0.998,
            "vehicles": [
                {
                    "first_axle": 1,
                    "axle_count": 4,
                    "mass_t": mass,
                    "cog_m": {"x": 0.01, "y": -0.002},
                }
            ],
            "flags": [{"code": "unbalance", "axle": 2, "message": "axle 2: left/right 1.2 %"}],
            "condition_number": 12.5,
            "summary": {"total_mass_t": mass},
        }
        p.truth["vehicles"] = [
            {"first_axle": 1, "axle_count": 4, "mass_t": mass, "cog_m": {"x": 0.0, "y": 0.0}}
        ]
    p.estimates = est
    p.provenance = {
        a: {
            "version": "1.0.0",
            "config": {"k": 1},
            "input_digest": "d1g35t",
            "railrec_version": "0.1.0",
        }
        for a in est
    }
    return p


TABS, HORIZONTAL, VERTICAL = 1, 2, 3  # rerun.blueprint.components.ContainerKind


def bp_tree(reader):
    """Blueprint containers {entity: {kind, name, contents}} and views {entity: {class, origin}}."""
    containers, views = {}, {}
    for b in reader.blueprints():
        for c in reader.stream(store=b).to_chunks():
            rb = c.to_record_batch()
            names = rb.schema.names

            def first(col, rb=rb):
                v = rb.column(col).to_pylist()[-1]
                return v[0] if isinstance(v, list) and len(v) == 1 else v

            if "ContainerBlueprint:container_kind" in names:
                containers[c.entity_path.lstrip("/")] = {
                    "kind": first("ContainerBlueprint:container_kind"),
                    "name": first("ContainerBlueprint:display_name")
                    if "ContainerBlueprint:display_name" in names
                    else None,
                    "contents": rb.column("ContainerBlueprint:contents").to_pylist()[-1],
                }
            if "ViewBlueprint:class_identifier" in names:
                views[c.entity_path.lstrip("/")] = {
                    "class": first("ViewBlueprint:class_identifier"),
                    "origin": first("ViewBlueprint:space_origin"),
                }
    return containers, views


def verify(path: Path) -> None:
    r = subprocess.run(
        [RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stdout + r.stderr


def read_rrd(path: Path):
    """Recording chunks as {entity: [record batch]}, and the blueprint batches."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    rec = defaultdict(list)
    for c in reader.stream().to_chunks():
        rec[c.entity_path].append(c.to_record_batch())
    bps = reader.blueprints()
    bp = [c.to_record_batch() for b in bps for c in reader.stream(store=b).to_chunks()]
    return rec, bp, reader


def column(batches, name):
    """Concatenate a column over batches; list columns of one item per row are flattened."""
    out = []
    for b in batches:
        if name not in b.schema.names:
            continue
        col = b.column(name).to_pylist()
        out += [v[0] if isinstance(v, list) and len(v) == 1 else v for v in col]
    return out


def times_s(batches):
    return np.array(
        [
            t.total_seconds() if hasattr(t, "total_seconds") else t / 1e9
            for t in column(batches, "time")
        ],
        dtype=float,
    )


def sig_entity(root, sig):
    unit = {"load_cell": "kN", "strain_gauge": "ustrain", "fbg": "pm"}[sig.sensor.kind]
    return f"{root}/signals/x_{sig.sensor.position_m:.2f}m/{sig.sensor.rail}/{sig.sensor.id}_{unit}"


def exact_times(batches):
    """Times in s from the raw int64 ns column (no timedelta rounding to µs)."""
    import pyarrow as pa

    out = []
    for b in batches:
        if "time" in b.schema.names:
            out.append(b.column("time").cast(pa.int64()).to_numpy())
    return np.concatenate(out) / 1e9 if out else np.array([])


# -- kernels -----------------------------------------------------------------


def _minmax_reference(x, q, keep):
    idx = {0, len(x) - 1}
    for start in range(0, len(x), q):
        seg = x[start : start + q]
        idx.add(start + int(np.argmin(seg)))
        idx.add(start + int(np.argmax(seg)))
    if keep is not None:
        idx |= set(np.flatnonzero(keep).tolist())
    return np.array(sorted(idx))


@pytest.mark.parametrize("n,q", [(1000, 7), (1001, 10), (50, 1), (37, 40), (2, 5)])
def test_minmax_indices_matches_reference(n, q):
    rng = np.random.default_rng(n + q)
    x = rng.normal(size=n)
    keep = rng.random(n) < 0.02
    np.testing.assert_array_equal(minmax_indices(x, q, keep), _minmax_reference(x, q, keep))


def test_minmax_keeps_extremes():
    x = np.sin(np.linspace(0, 40, 100_003)) + np.linspace(0, 1, 100_003)
    idx = minmax_indices(x, 97)
    assert x[idx].max() == x.max() and x[idx].min() == x.min()
    assert len(idx) <= 2 * (-(-len(x) // 97)) + 2


def test_window_mask_matches_reference():
    t = np.arange(5000) / 1000.0
    centres = [0.0, 1.2345, 4.999, 2.0]
    m = window_mask(t, centres, 0.01)
    ref = np.zeros_like(m)
    for c in centres:
        ref |= np.abs(t - c) <= 0.01 + 1e-12
    np.testing.assert_array_equal(m, ref)
    assert not window_mask(t, [], 0.01).any()


def test_auto_decimation_budget():
    assert auto_decimation(9_000, 10_000) == 1
    for n in (10_001, 123_457, 2_000_000):
        q = auto_decimation(n, 10_000)
        assert 2 * (-(-n // q)) <= 10_000 + 2
    with pytest.raises(ViewerError, match="max_points"):
        auto_decimation(10, 1)


def test_tda_cutoff_table():
    assert tda_cutoff_hz(20) == 45 and tda_cutoff_hz(-80) == 105
    assert (
        tda_cutoff_hz(15) == pytest.approx(40.0)
        and tda_cutoff_hz(1) == 27
        and tda_cutoff_hz(200) == 105
    )


def test_spectrogram_axes_and_peak():
    fs = 2000.0
    t = np.arange(4000) / fs
    x = np.sin(2 * np.pi * 100 * t) * (t > 1.0)
    sp = spectrogram_db(x, fs)
    assert sp.db.shape == (len(sp.f_hz), len(sp.t_s))
    assert sp.f_hz[0] == 0 and sp.f_hz[-1] <= 500 and sp.f_hz[-1] > 500 - 2 * sp.df_hz
    assert sp.t_s[0] == 0 and sp.t_s[-1] <= t[-1] + sp.dt_s
    fi, ti = np.unravel_index(np.argmax(sp.db), sp.db.shape)
    assert abs(sp.f_hz[fi] - 100) <= sp.df_hz and sp.t_s[ti] > 1.0
    assert sp.db.max() == 0.0 and sp.db.min() >= -80.0
    rgb = colorize(sp.db)
    assert rgb.shape == sp.db.shape + (3,) and rgb.dtype == np.uint8
    q = quantize_db(np.array([-100.0, -60.0, -30.0, 0.0, 5.0]))
    assert q.tolist() == [1, 1, 1 + round((DB_LEVELS - 1) / 2), DB_LEVELS, DB_LEVELS]
    np.testing.assert_allclose(level_db(q[1:4]), [-60.0, -30.0, 0.0], atol=60 / DB_LEVELS)


# -- export ------------------------------------------------------------------


def test_export_signals_full_resolution(tmp_path):
    p = analyzed_passage()
    out = tmp_path / "one.rrd"
    res = export(p, out, names=["p1"], decimate=1)
    verify(out)
    assert res.roots == ["/p1"] and res.bytes == out.stat().st_size
    rec, bp, reader = read_rrd(out)
    assert len(reader.recordings()) == 1
    for sig in p.signals:
        ent = sig_entity("/p1", sig)
        raw = rec[f"{ent}/raw"]
        t = exact_times(raw)
        assert len(t) == len(sig.samples)
        np.testing.assert_allclose(np.diff(t), 1 / sig.fs, atol=2e-9)
        np.testing.assert_allclose(column(raw, "Scalars:scalars"), sig.samples / 1e3, rtol=1e-12)
        assert len(exact_times(rec[f"{ent}/filtered"])) > 0
        names = column(rec[f"{ent}/raw"], "SeriesLines:names")
        assert any("[kN]" in str(n) for n in names)


def test_axle_markers_at_estimated_and_true_times(tmp_path):
    p = analyzed_passage(seed=3)
    out = tmp_path / "axles.rrd"
    export([p], out, names=["a"])
    verify(out)
    rec, _, _ = read_rrd(out)
    for sig in p.signals:
        ent = sig_entity("/a", sig)
        est = np.asarray(p.estimates["fda"][f"axle_times_s/{sig.id}"])
        got = exact_times(rec[f"{ent}/axles_fda"])
        np.testing.assert_allclose(np.sort(got), np.sort(est), atol=1e-9)
        vals = np.array(column(rec[f"{ent}/axles_fda"], "Scalars:scalars"))
        # markers sit on the signal: interpolated value at the crossing, near the peak load
        np.testing.assert_allclose(vals, np.interp(est, sig.times(), sig.samples / 1e3), rtol=1e-9)
        assert np.all(vals > 0.5 * sig.samples.max() / 1e3)
        truth = np.asarray(p.truth["axle_times_s"][sig.id])
        np.testing.assert_allclose(
            np.sort(exact_times(rec[f"{ent}/axles_truth"])), truth, atol=1e-9
        )
    log = rec["/a/fda/axles"]
    text = column(log, "TextLog:text")
    assert (
        len(text) == 4 and text[0].startswith("axle 1:") and "m/s" in text[0] and "truth" in text[0]
    )
    tmean = np.mean([p.estimates["fda"][f"axle_times_s/{s.id}"] for s in p.signals], axis=0)
    np.testing.assert_allclose(exact_times(log), tmean, atol=1e-9)


def test_fda_tda_wim_results(tmp_path):
    p = analyzed_passage()
    out = tmp_path / "res.rrd"
    export([p], out, names=["r"])
    verify(out)
    rec, _, _ = read_rrd(out)
    # max-PSD curves and the threshold line on the time axis
    sid = p.signals[0].id
    assert len(exact_times(rec[f"/r/fda/max_psd_db/{sid}"])) == len(
        p.estimates["fda"][f"max_psd_t_s/{sid}"]
    )
    assert column(rec["/r/fda/max_psd_db/threshold"], "Scalars:scalars") == [-24.0, -24.0]
    # TDA curves with peaks
    assert "/r/tda/autocorr" in rec and "/r/tda/autocorr/peaks" in rec
    peaks = np.array(
        column(rec["/r/tda/autocorr/peaks"], "BarChart:abscissa")[0]["buffer"], dtype=float
    )
    np.testing.assert_allclose(
        np.sort(peaks), np.sort(p.estimates["tda"]["peaks/lag_s"]), rtol=1e-6
    )
    assert any(k.startswith("/r/tda/xcorr/") for k in rec)
    # WIM bars with truth, top view with CoG
    for ent in (
        "/r/wim/wheel_loads_kN/left",
        "/r/wim/wheel_loads_kN/right",
        "/r/wim/wheel_loads_kN/left_truth",
        "/r/wim/axle_loads_kN/estimate",
        "/r/wim/axle_loads_kN/truth",
        "/r/wim/vehicle_mass_t/estimate",
        "/r/wim/vehicle_mass_t/truth",
        "/r/wim/top_view/vehicle_1/cog",
        "/r/wim/top_view/vehicle_1/wheels",
        "/r/wim/top_view/vehicle_1/cog_truth",
    ):
        assert ent in rec, ent
    wheels = column(rec["/r/wim/top_view/vehicle_1/wheels"], "Points2D:positions")
    assert len(wheels[0]) == 8
    log = " | ".join(column(rec["/r/log"], "TextLog:text"))
    assert "TDA: speed" in log and "WIM flag: unbalance: axle 2: left/right 1.2 %" in log
    assert "truth" in log
    report = column(rec["/r/report"], "TextDocument:text")[0]
    assert "## fda" in report and "## ground truth" in report
    # metadata and provenance as properties
    props = [k for k in rec if k.startswith("/__properties/")]
    assert any("station" in k for k in props) and any(
        "provenance" in k and "wim" in k for k in props
    )
    prov = [k for k in props if "provenance" in k and "fda" in k][0]
    assert column(rec[prov], "input_digest") == ["d1g35t"]


def test_shown_band_holds_the_passage_energy():
    # a 30 Hz burst in white noise at -40 dB: shown up to 2 x the last loud row, rounded up;
    # pure noise or energy everywhere: the whole band; never below 50 Hz
    fs = 1000.0
    rng = np.random.default_rng(3)
    t = np.arange(3000) / fs
    x = np.sin(2 * np.pi * 30 * t) * (np.abs(t - 1.5) < 0.2) + 0.01 * rng.standard_normal(t.size)
    sp = spectrogram_db(x, fs)
    loud = sp.db.max(axis=1)
    band = shown_band_hz(sp)
    last = sp.f_hz[np.nonzero(loud >= max(np.median(loud) + 10, -30))[0][-1]]
    assert 2 * last <= band <= 2 * last * 1.6 and band < 500
    assert np.all(loud[sp.f_hz > band] < -30)  # nothing loud is cut off
    noise = spectrogram_db(rng.standard_normal(t.size), fs)
    assert shown_band_hz(noise) == noise.f_hz[-1]
    low = spectrogram_db(np.sin(2 * np.pi * 2 * t) + 1e-3 * rng.standard_normal(t.size), fs)
    assert 50.0 <= shown_band_hz(low) <= 100.0  # the 40 ms window spreads 2 Hz to ~40 Hz


def test_spectrogram_extent_in_recording(tmp_path):
    p = analyzed_passage(snr_db=None)
    out = tmp_path / "spec.rrd"
    export([p], out, names=["s"])
    verify(out)
    rec, _, _ = read_rrd(out)
    sig = p.signals[0]
    batches = rec[f"/s/fda/spectrogram/{sig.id}/db"]
    meta = {
        k: column(batches, k)[0]
        for k in ("time_start_s", "time_step_s", "n_time", "frequency_step_hz", "n_frequency",
                  "y_scene_per_hz")
    }
    tr = column(batches, "Transform3D:translation")[0]
    sc = column(batches, "Transform3D:scale")[0]
    # scene x in ms spans the record, scene y (−Hz) spans 0..fmax
    x0, x1 = tr[0], tr[0] + sc[0] * meta["n_time"]
    assert x0 <= 0 and abs(x0) <= meta["time_step_s"] * 1e3
    assert abs(x1 / 1e3 - sig.duration_s) <= 2 * meta["time_step_s"]
    # scene y = -frequency x y_scene_per_hz spans 0..the band that holds the passage (not the
    # whole 0..500 Hz), stretched to the panel's shape: height = SPECTROGRAM_ASPECT x width
    ky, df = meta["y_scene_per_hz"], meta["frequency_step_hz"]
    y_top, y_bottom = tr[1], tr[1] + sc[1] * meta["n_frequency"]
    assert sc[1] == pytest.approx(df * ky, rel=1e-6)
    assert y_bottom == pytest.approx(ky * df / 2, rel=1e-5)
    sp = spectrogram_db(sig.samples, sig.fs)
    band = shown_band_hz(sp)
    assert 50.0 <= band < 500.0
    assert -y_top / ky == pytest.approx(band + df / 2, abs=df)
    assert -y_top / (x1 - x0) == pytest.approx(SPECTROGRAM_ASPECT, rel=1e-6)  # 0 Hz at y=0
    # the logged image: dB class ids, rows from the highest frequency down
    fmt = column(batches, "SegmentationImage:format")[0]
    img = np.array(column(batches, "SegmentationImage:buffer")[0], dtype=np.uint8).reshape(
        fmt["height"], fmt["width"]
    )
    assert img.shape == (meta["n_frequency"], meta["n_time"]) and img.min() >= 1
    np.testing.assert_array_equal(img, quantize_db(sp.db[: meta["n_frequency"]][::-1]))
    # the loudest columns lie at the axle crossings (window 40 ms): scene x of the column centre
    loud = img.max(axis=0)
    peaks = [
        c
        for c in range(1, len(loud) - 1)
        if loud[c] >= loud[c - 1] and loud[c] > loud[c + 1] and level_db(loud[c]) > -12
    ]
    t_peaks = (tr[0] + sc[0] * (np.array(peaks) + 0.5)) / 1e3
    axles = np.asarray(p.truth["axle_times_s"][sig.id])
    assert len(peaks) >= 2
    assert np.all(np.min(np.abs(t_peaks[:, None] - axles[None]), axis=1) < 0.04)
    # the annotation context labels every class id with its dB value
    ctx = column(rec["/s/fda/spectrogram"], "AnnotationContext:context")[0]
    assert len(ctx) == DB_LEVELS and ctx[-1]["class_description"]["info"]["label"] == "0.0 dB"


def test_blueprint_saved(tmp_path):
    p = analyzed_passage()
    out = tmp_path / "bp.rrd"
    export([p], out, names=["b"])
    verify(out)
    _, bp, reader = read_rrd(out)
    assert len(reader.blueprints()) == 1
    classes = column(bp, "ViewBlueprint:class_identifier")
    origins = column(bp, "ViewBlueprint:space_origin")
    for cls in ("TimeSeries", "2D", "BarChart", "TextLog", "TextDocument"):
        assert cls in classes, (cls, classes)
    for sig in p.signals:
        assert f"/b/signals/x_{sig.sensor.position_m:.2f}m" in origins
    assert f"/b/fda/spectrogram/{p.signals[0].id}" in origins
    assert "/b/fda/max_psd_db" in origins
    # layout: passage = Vertical[signals (time series views), analysis (spectrograms, results)]
    containers, views = bp_tree(reader)
    passage = [c for c in containers.values() if c["name"] == "b"]
    assert len(passage) == 1 and passage[0]["kind"] == VERTICAL
    top, below = (containers[e] for e in passage[0]["contents"])
    assert top["name"] == "signals"
    assert [views[v]["origin"] for v in top["contents"]] == sorted(
        {f"/b/signals/x_{s.sensor.position_m:.2f}m" for s in p.signals}
    )
    assert all(views[v]["class"] == "TimeSeries" for v in top["contents"])
    below_names = [containers[c]["name"] for c in below["contents"] if c in containers]
    assert below["name"] == "analysis" and "results" in below_names and "FDA" in below_names
    spec = [c for c in containers.values() if c["name"] == "spectrograms"][0]
    assert spec["kind"] == TABS and len(spec["contents"]) == len(p.signals)


def test_multiple_passages_one_recording(tmp_path):
    a = analyzed_passage(speed=20.0, seed=1)
    b = analyzed_passage(speed=30.0, seed=2, with_wim=False, with_tda=False)
    out = tmp_path / "day.rrd"
    res = export([a, b, a], out, names=["p", "q", "p"])
    verify(out)
    assert res.roots == ["/p", "/q", "/p_2"]
    rec, bp, reader = read_rrd(out)
    for root, p in zip(res.roots, (a, b, a)):
        ent = sig_entity(root, p.signals[0])
        assert f"{ent}/raw" in rec and f"{ent}/axles_fda" in rec
    assert "/q/wim/top_view/vehicle_1/cog" not in rec and "/p_2/wim/top_view/vehicle_1/cog" in rec
    containers, _ = bp_tree(reader)
    tabs = [c for c in containers.values() if c["name"] == "passages"]
    assert len(tabs) == 1 and tabs[0]["kind"] == TABS
    assert [containers[c]["name"] for c in tabs[0]["contents"]] == ["p", "q", "p"]
    origins = column(bp, "ViewBlueprint:space_origin")
    assert any(o.startswith("/q/") for o in origins) and any(o.startswith("/p_2/") for o in origins)


def test_passage_without_estimates_or_truth(tmp_path):
    p = synthetic_passage(fs=1000.0)
    p.truth = None
    out = tmp_path / "bare.rrd"
    export([p], out)
    verify(out)
    rec, bp, _ = read_rrd(out)
    ent = sig_entity("/passage_000", p.signals[0])
    assert f"{ent}/raw" in rec and f"{ent}/axles_fda" not in rec and f"{ent}/axles_truth" not in rec
    assert not any("/wim/" in k or "/tda/" in k for k in rec)
    assert "/passage_000/report" in rec and bp


def test_passage_without_train(tmp_path):
    """No axles found: NaN speeds and empty axle lists are shown without errors or markers."""
    p = synthetic_passage(fs=1000.0, snr_db=10.0)
    p.truth = None
    ids = p.station.ids
    p.estimates = {
        "fda": {"speed_mps": float("nan"), "axle_count": 0, "direction": 0}
        | {f"axle_times_s/{sid}": np.array([]) for sid in ids}
        | {"summary": {"axle_count": 0}},
        "tda": {
            "speed_mps": np.array([np.nan]),
            "axle_count": 0,
            "direction": 0,
            "cutoff_hz": np.array([np.nan]),
            "summary": {"axle_count": 0},
        },
    }
    out = tmp_path / "empty.rrd"
    export([p], out, names=["e"])
    verify(out)
    rec, _, _ = read_rrd(out)
    assert not any(k.endswith("/axles_fda") for k in rec) and "/e/fda/axles" not in rec
    log = column(rec["/e/log"], "TextLog:text")
    assert any(t.startswith("TDA: no speed") for t in log)
    names = column(rec[f"{sig_entity('/e', p.signals[0])}/filtered"], "SeriesLines:names")
    assert "low-pass 45 Hz" in names[0]  # Tab. 2.1 at the default 20 m/s without a speed


def test_decimation_auto_keeps_axles_full_resolution(tmp_path):
    p = analyzed_passage(speed=4.0, fs=5000.0, sleepers=(64,), with_tda=False, with_wim=False)
    n = len(p.signals[0].samples)
    assert n > 50_000
    out = tmp_path / "dec.rrd"
    export([p], out, names=["d"], max_points=4000, spectrogram=False)
    verify(out)
    rec, _, _ = read_rrd(out)
    for sig in p.signals:
        raw = rec[f"{sig_entity('/d', sig)}/raw"]
        t = exact_times(raw)
        vals = np.array(column(raw, "Scalars:scalars"))
        axles = np.asarray(p.estimates["fda"][f"axle_times_s/{sig.id}"])
        half = 0.6 / 4.0  # default window 0.6 m / speed, clipped to 0.1 s
        half = min(half, 0.1)
        n_axle = int(np.sum(window_mask(sig.times(), axles, half)))
        assert len(t) <= 4000 + n_axle + 2 and len(t) < n / 5
        assert vals.max() == pytest.approx(sig.samples.max() / 1e3) and vals.min() == pytest.approx(
            sig.samples.min() / 1e3
        )
        for a in axles:  # full resolution around every axle
            near = t[np.abs(t - a) < half * 0.9]
            np.testing.assert_allclose(np.diff(near), 1 / sig.fs, atol=2e-9)
    # explicit factor; 1 = everything
    out2 = tmp_path / "dec2.rrd"
    export([p], out2, names=["d"], decimate=50, spectrogram=False, filtered=False)
    verify(out2)
    rec2, _, _ = read_rrd(out2)
    t2 = exact_times(rec2[f"{sig_entity('/d', p.signals[0])}/raw"])
    assert len(t2) < 2 * n / 50 + n_axle + 3


def test_export_errors(tmp_path):
    p = synthetic_passage(fs=500.0)
    with pytest.raises(ViewerError, match="no passages"):
        export([], tmp_path / "x.rrd")
    with pytest.raises(ViewerError, match="decimate"):
        export([p], tmp_path / "x.rrd", decimate=0)
    with pytest.raises(ViewerError, match="decimate"):
        export([p], tmp_path / "x.rrd", decimate="fast")
    with pytest.raises(ViewerError, match="names"):
        export([p], tmp_path / "x.rrd", names=["a", "b"])
    with pytest.raises(ViewerError, match="output directory does not exist"):
        export([p], tmp_path / "missing" / "x.rrd")
    assert not list(tmp_path.iterdir())


# -- CLI ---------------------------------------------------------------------


def _app():
    import typer

    from railrec.commands import view

    app = typer.Typer()
    view.register(app)

    @app.command("noop")
    def _noop() -> None:  # a second command keeps typer in multi-command mode
        pass

    return app


def test_cli_view(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import railrec

    a, b = analyzed_passage(seed=5), analyzed_passage(speed=25.0, seed=6)
    files = {tmp_path / "a.mcap": a, tmp_path / "b.mcap": b}
    for f in files:
        f.write_bytes(b"")
    monkeypatch.setattr(railrec, "read", lambda path, **kw: files[Path(path)])
    out = tmp_path / "day.rrd"
    r = CliRunner().invoke(
        _app(),
        [
            "view",
            str(tmp_path / "a.mcap"),
            str(tmp_path / "b.mcap"),
            "-o",
            str(out),
            "--decimate",
            "auto",
        ],
    )
    assert r.exit_code == 0, r.output + repr(r.exception)
    verify(out)
    rec, _, _ = read_rrd(out)
    assert (
        f"{sig_entity('/a', a.signals[0])}/raw" in rec
        and f"{sig_entity('/b', b.signals[0])}/raw" in rec
    )
    r = CliRunner().invoke(_app(), ["view", str(tmp_path / "nope.mcap"), "-o", str(out)])
    assert r.exit_code != 0 and isinstance(r.exception, railrec.PassageFormatError)
    assert "nope.mcap" in str(r.exception) and "not found" in str(r.exception)
    r = CliRunner().invoke(
        _app(), ["view", str(tmp_path / "a.mcap"), "-o", str(out), "--decimate", "0"]
    )
    assert r.exit_code != 0 and isinstance(r.exception, railrec.RailrecError)


def test_real_analyzers_fda_tda(tmp_path):
    """Estimates from the installed fda/tda analyzers appear as they are (names as produced)."""
    analysis = pytest.importorskip("railrec.analysis")
    if not {"fda", "tda"} <= set(analysis.available()):
        pytest.skip("fda/tda analyzers not installed")
    p = synthetic_passage(speed=20.0, sleepers=(64, 65, 66), fs=1000.0, snr_db=20.0, seed=4)
    results = analysis.analyze(p, ["fda", "tda"])
    p.estimates = {name: r.stored() for name, r in results.items()}
    out = tmp_path / "real.rrd"
    export([p], out, names=["real"])
    verify(out)
    rec, _, _ = read_rrd(out)
    fda = p.estimates["fda"]
    for sig in p.signals:
        key = f"axle_times_s/{sig.id}"
        if key in fda:
            got = exact_times(rec[f"{sig_entity('/real', sig)}/axles_fda"])
            np.testing.assert_allclose(
                np.sort(got), np.sort(np.asarray(fda[key], float)), atol=1e-9
            )
        if f"max_psd_db/{sig.id}" in fda:
            assert f"/real/fda/max_psd_db/{sig.id}" in rec
    tda = p.estimates["tda"]
    if "autocorr/value" in tda:
        assert "/real/tda/autocorr" in rec
    if "cutoff_hz" in tda:  # the filtered signal uses the cut-off TDA used
        names = column(rec[f"{sig_entity('/real', p.signals[0])}/filtered"], "SeriesLines:names")
        assert f"low-pass {float(np.ravel(tda['cutoff_hz'])[0]):.0f} Hz" in names[0]
    assert any("TDA: speed" in t for t in column(rec["/real/log"], "TextLog:text"))


def test_flag_lines_forms():
    from railrec.viewer import _flag_lines

    assert _flag_lines({"overload": False, "unbalance": ["axle 2"]}) == ['unbalance: ["axle 2"]']
    assert _flag_lines([{"code": "ill_conditioned", "message": "condition 1e9"}, "x"]) == [
        "ill_conditioned: condition 1e9",
        "x",
    ]
    assert _flag_lines([]) == []


@pytest.mark.slow  # the WIM plugin builds its basis with the simulator (~15 s)
def test_real_wim_analyzer(tmp_path):
    """WIM estimates from the installed analyzer: bars per axle and the CoG in the top view."""
    analysis = pytest.importorskip("railrec.analysis")
    if not {"fda", "wim"} <= set(analysis.available()):
        pytest.skip("fda/wim analyzers not installed")
    from railrec.errors import RailrecError

    p = synthetic_passage(speed=20.0, sleepers=(64, 65, 66), fs=1000.0, snr_db=30.0, seed=2)
    try:
        results = analysis.analyze(p, ["fda", "wim"])
    except (RailrecError, ImportError) as err:  # the WIM plugin may need parts still missing
        pytest.skip(f"wim analyzer not usable here: {err}")
    p.estimates = {name: r.stored() for name, r in results.items()}
    out = tmp_path / "wim.rrd"
    export([p], out, names=["w"])
    verify(out)
    rec, _, _ = read_rrd(out)
    left = np.asarray(p.estimates["wim"]["wheel_loads_N/left"], float)
    vals = column(rec["/w/wim/wheel_loads_kN/left"], "BarChart:values")[0]
    np.testing.assert_allclose(np.asarray(vals["buffer"], float), left / 1e3, rtol=1e-6)
    assert "/w/wim/top_view/vehicle_1/cog" in rec
