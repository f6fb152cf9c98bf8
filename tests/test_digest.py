"""railrec.digest: one module, the same values as the definitions it replaces, and one input
identity of a passage in memory and on disk."""

from __future__ import annotations

import hashlib
import json
import math
import struct

import numpy as np
import pytest

import railrec
from railrec import digest as D
from railrec.analysis import Pipeline
from railrec.mcapio import read_file, read_passage, scan_mcap, write_passage
from tests.synthetic import synthetic_passage


def make_passage(**kw):
    return synthetic_passage(sleepers=(63, 64, 65), snr_db=20.0, seed=3, **kw)

INPUTS = [
    None, 0, -1, 1.5, math.pi, "", "fda", "ünï\u2028code", [1, 2, 3], (1, "a"),
    {"b": 1, "a": [1.0, None, True]}, {"nested": {"z": 1, "y": {"x": [1, {"k": "v"}]}}},
    {"path": __import__("pathlib").Path("/tmp/x")}, [{"threshold_db": -24.0}, "1.0.0", None],
]


# ------------------------------------------------------- the old definitions, verbatim
def old_json_digest(obj, n=None):  # campaign._digest (n=16), wim_basis._digest, batch keys (32)
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def old_config_digest(config):  # catalog.config_digest
    if isinstance(config, str):
        try:
            config = json.loads(config)
        except json.JSONDecodeError:
            pass
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


_OLD = json.JSONEncoder(sort_keys=True, separators=(",", ":"), default=str)


def old_key_digest(*parts):  # analysis._digest
    from json.encoder import encode_basestring_ascii

    text = "\0".join(encode_basestring_ascii(p) if type(p) is str else _OLD.encode(p)
                     for p in parts)
    return hashlib.sha256(text.encode() + b"\0").hexdigest()[:32]


def old_stable_seed(*parts):  # campaign._stable_seed
    return int(hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:12], 16)


def old_output_digest(input_digest, stored):  # analysis._output_digest (without its cache)
    from railrec.jsonutil import compact_json

    h = hashlib.sha256(input_digest.encode())
    for k in sorted(stored):
        v = stored[k]
        h.update(k.encode() + b"\0")
        if isinstance(v, np.ndarray) and v.dtype.kind in "fiub":
            h.update(repr((v.dtype.kind, v.shape)).encode())
            h.update(np.ascontiguousarray(v, dtype=np.float64).tobytes())
        else:
            h.update(compact_json(v, sort_keys=True, default=repr).encode())
    return h.hexdigest()[:32]


def old_raw_digest(scan):  # mcapio.raw_digest
    h = hashlib.sha256()
    for md in scan.metadata:
        if md.name == "railrec.station":
            h.update(md.metadata.get("json", "").encode())
    sensor_ids = {cid for cid, ch in scan.channels.items() if ch.topic.startswith("/sensors/")}
    for chunk, indexes in scan.chunks:
        if {i.channel_id for i in indexes} & sensor_ids:
            h.update(struct.pack("<IQQQ", chunk.uncompressed_crc, chunk.uncompressed_size,
                                 chunk.message_start_time, chunk.message_end_time))
    return h.hexdigest()[:32]


# --------------------------------------------------------------------------- same values
@pytest.mark.parametrize("obj", INPUTS)
def test_json_config_and_seed_digests_are_unchanged(obj):
    for n in (None, 12, 16, 32):
        assert D.json_digest(obj, n) == old_json_digest(obj, n)
    assert D.config_digest(obj) == old_config_digest(obj)
    assert D.config_digest(json.dumps(obj, default=str)) == \
        old_config_digest(json.dumps(obj, default=str))
    assert D.stable_seed(obj, "snr", 3) == old_stable_seed(obj, "snr", 3)
    assert D.key_digest(obj) == old_key_digest(obj)
    assert D.key_digest("raw", obj, [None, "x"]) == old_key_digest("raw", obj, [None, "x"])
    assert D.bytes_digest(repr(obj).encode()) == hashlib.sha256(repr(obj).encode()).hexdigest()[:32]


def test_digests_tell_inputs_apart():
    values = [D.key_digest(x) for x in INPUTS[:8]]
    assert len(set(values)) == len(values)
    assert D.key_digest("a", "b") != D.key_digest("ab") != D.key_digest("a\0b")


def test_the_other_modules_give_the_same_values():
    from railrec.analyzers import wim_basis, wim_calibration
    from railrec.catalog import config_digest

    for obj in INPUTS:
        assert config_digest(obj) == D.config_digest(obj)
        assert wim_basis._digest(obj) == D.json_digest(obj)
    assert wim_calibration.file_digest(b"x = 1\n") == D.bytes_digest(b"x = 1\n")


def test_output_digest_is_unchanged():
    rng = np.random.default_rng(1)
    stored = {"speed_mps": np.array([20.5]), "times/s1": rng.normal(size=(3, 4)),
              "count": np.array(4, dtype=np.int64), "flags": np.array([True, False]),
              "f32": rng.normal(size=5).astype(np.float32), "strided": np.arange(10.0)[::2],
              "summary": {"speed_kmh": 73.8, "quality": ["ok"], "nan": float("nan")},
              "label": "x"}
    assert D.output_digest("abc", stored) == old_output_digest("abc", stored)
    assert D.output_digest("abc", stored) != D.output_digest("abd", stored)


# ------------------------------------------------------------- one passage input identity
@pytest.mark.parametrize("big", [False, True])
def test_passage_identity_is_the_same_in_memory_and_on_disk(tmp_path, big):
    p = make_passage(fs=20000.0, speed=5.0) if big else make_passage()
    f = tmp_path / "p.mcap"
    write_passage(p, f)
    scan = scan_mcap(f, read_file(f))
    assert (len(scan.chunks) > 2) == big  # several raw chunks: their order and split count
    assert D.raw_digest(scan) == old_raw_digest(scan)  # the stored identity is unchanged
    assert D.passage_digest(p) == D.raw_digest(scan)
    assert D.passage_digest(read_passage(f)) == D.raw_digest(scan)
    # ... and it is about the samples and the station
    q = make_passage()
    q.signals[0].samples[5] += 1.0
    assert D.passage_digest(q) != D.passage_digest(p)
    # the estimates are not inputs
    railrec.mcapio.append_estimates(f, "x", {"v": np.arange(3.0)}, {"version": "1"})
    assert D.raw_digest(scan_mcap(f, read_file(f))) == D.raw_digest(scan)


def test_other_write_parameters_are_another_stored_identity(tmp_path):
    p = make_passage()
    f = tmp_path / "p64.mcap"
    write_passage(p, f, float64=True, compression="")
    assert D.raw_digest(scan_mcap(f, read_file(f))) != D.passage_digest(p)
    g = tmp_path / "plain.mcap"
    write_passage(p, g, compression="")  # compression does not enter it (uncompressed CRCs)
    assert D.raw_digest(scan_mcap(g, read_file(g))) == D.passage_digest(p)


def test_a_passage_analyzed_in_memory_is_up_to_date_on_disk(tmp_path):
    """Before one definition, a passage analyzed in memory (a campaign, a script) and written
    was re-analyzed by `railrec analyze`: its input digest was of another kind."""
    pipe = Pipeline(["tda"])
    p = make_passage()
    pipe.run_passage(p)
    f = tmp_path / "p.mcap"
    write_passage(p, f)
    out = pipe.process(f)
    assert out.status == "skipped" and out.skipped == ["tda"]
    # and the file analyzed on disk has the provenance the in-memory run gave
    g = tmp_path / "q.mcap"
    write_passage(make_passage(), g)
    assert pipe.process(g).status == "processed"
    assert read_passage(g).provenance["tda"]["input_digest"] == p.provenance["tda"]["input_digest"]
