import json
import os
import time

import numpy as np
import pytest
from mcap.reader import make_reader

import railrec
from railrec import mcapio
from railrec.errors import PassageFormatError, SchemaVersionError
from railrec.schema import SAMPLE_BLOCK, decode_sample_block, encode_sample_block, message_class
from tests.conftest import mcap_check


@pytest.fixture
def passage(synthetic):
    return synthetic(snr_db=20, seed=3)


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
def test_round_trip(tmp_path, passage, compression):
    if compression == "lz4":
        pytest.importorskip("lz4")
    path = tmp_path / "p.mcap"
    railrec.write(passage, path, compression=compression)
    q = railrec.read(path)
    assert q.station == passage.station
    assert q.truth == passage.truth
    assert q.info["source"] == "simulated"
    for a, b in zip(passage.signals, q.signals):
        assert a.sensor == b.sensor and a.fs == b.fs and a.t0_ns == b.t0_ns
        assert b.samples.dtype == np.float64
        np.testing.assert_allclose(b.samples, a.samples.astype(np.float32), rtol=0, atol=0)
    mcap_check(path)


def test_float64_storage(tmp_path, passage):
    railrec.write(passage, tmp_path / "p.mcap", float64=True)
    q = railrec.read(tmp_path / "p.mcap")
    np.testing.assert_array_equal(q.signals[0].samples, passage.signals[0].samples)


def test_fast_codec_matches_protobuf_runtime():
    rng = np.random.default_rng(1)
    cls = message_class(SAMPLE_BLOCK)
    for n in (0, 1, 7, 1000):
        x = rng.normal(size=n)
        data = encode_sample_block(123456789, 2000.0, 42, "N", x)
        ref = cls()
        ref.ParseFromString(data)
        assert (ref.t0_ns, ref.fs_hz, ref.first_index, ref.unit) == (123456789, 2000.0, 42, "N")
        np.testing.assert_array_equal(np.array(ref.samples, np.float32), x.astype(np.float32))
        # and the fast decoder reads what the protobuf runtime writes (any field order/encoding)
        t0, fs, first, unit, y = decode_sample_block(ref.SerializeToString())
        assert (t0, fs, first, unit) == (123456789, 2000.0, 42, "N")
        np.testing.assert_array_equal(y, x.astype(np.float32))


def test_fast_estimate_encoder_matches_protobuf_runtime():
    from railrec.schema import decode_estimate, encode_estimate, encode_estimate_reference

    rng = np.random.default_rng(2)
    values = [rng.normal(size=(3, 4)), np.arange(5), np.array([True, False]), np.zeros((0,)),
              np.zeros((2, 0)), np.float64(2.5) * np.ones(()), np.array([1e300, -0.0, 2 ** 60]),
              {"a": [1, 2.5, None], "b": "x"}, [1, 2, 3], "text", 3, 2.5, None, True]
    for v in values:
        for name, unit in (("speed_mps", ""), ("axle_times_s/s64l", "s"), ("", "")):
            fast = encode_estimate(name, v, unit)
            assert fast == encode_estimate_reference(name, v, unit), (name, v)
            n2, back, u2 = decode_estimate(fast)
            assert (n2, u2) == (name, unit)
            if isinstance(v, np.ndarray):
                np.testing.assert_array_equal(back, v)
                assert back.shape == v.shape
    # a long varint (array with > 127 elements) and a long name
    v = rng.normal(size=300)
    assert encode_estimate("n" * 200, v) == encode_estimate_reference("n" * 200, v)


def test_standard_mcap_reader_decodes_file(tmp_path, passage):
    """Any MCAP reader with the protobuf decoder can read our files."""
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "p.mcap"
    railrec.write(passage, path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        n = 0
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.name == SAMPLE_BLOCK
            assert channel.topic.startswith("/sensors/")
            assert len(decoded.samples) > 0
            n += 1
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert n > 0
    assert json.loads(meta["railrec.station"]["json"])["name"] == "synthetic"
    assert meta["railrec.passage"]["format_version"] == "1.0"


def test_append_keeps_raw_bytes_and_replaces(tmp_path, passage):
    path = tmp_path / "p.mcap"
    railrec.write(passage, path)
    before = mcapio.raw_message_bytes(path)
    mcapio.append_estimates(path, "fda", {"speed_mps": np.array([20.0]), "x/y": {"a": [1, 2]},
                                          "summary": {"speed_mps": 20.0}},
                            {"version": "1.0", "config": {"k": 1}})
    mcapio.append_estimates(path, "tda", {"speed_mps": np.array([20.5])}, {"version": "2.0"})
    mcapio.append_estimates(path, "fda", {"speed_mps": np.array([19.0])}, {"version": "1.1"})
    assert mcapio.raw_message_bytes(path) == before
    q = railrec.read(path)
    assert set(q.estimates) == {"fda", "tda"}
    assert list(q.estimates["fda"]) == ["speed_mps"]  # old fda estimates are gone
    assert q.estimates["fda"]["speed_mps"][0] == 19.0
    assert q.provenance["fda"]["version"] == "1.1" and q.provenance["tda"]["version"] == "2.0"
    topics = mcapio.channel_topics(path)
    assert "/estimates/fda/x/y" not in topics and "/estimates/tda/speed_mps" in topics
    mcap_check(path)
    # estimates written by write() survive a round trip and a later append
    q2 = tmp_path / "q.mcap"
    railrec.write(q, q2)
    mcapio.append_estimates(q2, "wim", {"m": np.arange(3)}, {"version": "0.1"})
    r = railrec.read(q2)
    assert set(r.estimates) == {"fda", "tda", "wim"}
    np.testing.assert_array_equal(r.estimates["wim"]["m"], [0, 1, 2])
    assert mcapio.raw_message_bytes(q2) == before
    mcap_check(q2)


def test_append_is_atomic_on_failure(tmp_path, passage):
    path = tmp_path / "p.mcap"
    railrec.write(passage, path)
    original = path.read_bytes()
    with pytest.raises(ValueError):
        mcapio.append_estimates(path, "fda", {"//bad": 1.0}, {"version": "1"})
    assert path.read_bytes() == original
    assert sorted(os.listdir(tmp_path)) == ["p.mcap"]  # no temp file left


def test_failed_write_keeps_existing_file(tmp_path, passage):
    path = tmp_path / "p.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(ValueError):
        railrec.write(passage, path, block_samples=0)
    passage.estimates["bad"] = {"//": 1}
    with pytest.raises(ValueError):
        railrec.write(passage, path)
    assert path.read_bytes() == b"precious"
    assert sorted(os.listdir(tmp_path)) == ["p.mcap"]


def test_not_mcap(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text("hello, I am a CSV\n1,2,3\n")
    with pytest.raises(PassageFormatError, match=r"x\.mcap: not an MCAP file"):
        railrec.read(p)


def test_truncated(tmp_path, passage):
    p = tmp_path / "p.mcap"
    railrec.write(passage, p)
    data = p.read_bytes()
    for cut in (len(data) // 3, len(data) - 20, 12):
        p.write_bytes(data[:cut])
        with pytest.raises(PassageFormatError, match=r"truncated|corrupt") as info:
            railrec.read(p)
        assert str(p) in str(info.value)


def test_flipped_bytes_detected(tmp_path, passage):
    p = tmp_path / "p.mcap"
    railrec.write(passage, p)
    data = bytearray(p.read_bytes())
    rng = np.random.default_rng(0)
    detected = 0
    for pos in rng.integers(9, len(data) - 9, size=40):
        bad = bytearray(data)
        bad[pos] ^= 0x10
        p.write_bytes(bytes(bad))
        try:
            railrec.read(p)
        except PassageFormatError:
            detected += 1
    assert detected == 40  # data-section and summary CRCs catch every flip


def test_missing_station_metadata(tmp_path):
    from mcap.writer import Writer

    p = tmp_path / "foreign.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/foo", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(PassageFormatError, match=r"not a railrec passage: no 'railrec.station'"):
        railrec.read(p)


def test_newer_major_version_refused(tmp_path, passage, monkeypatch):
    monkeypatch.setattr(mcapio.passages, "FORMAT_VERSION", "2.0")  # the mapping writes it
    p = tmp_path / "future.mcap"
    railrec.write(passage, p)
    monkeypatch.setattr(mcapio.passages, "FORMAT_VERSION", "1.0")
    with pytest.raises(SchemaVersionError, match=r"newer than this railrec supports"):
        railrec.read(p)


def test_newer_schema_package_refused():
    from railrec.schema import check_schema_name

    with pytest.raises(SchemaVersionError, match="major version 2"):
        check_schema_name("railrec.v2.SampleBlock")
    assert check_schema_name("railrec.v1.SampleBlock") == "SampleBlock"


def test_lock_excludes_other_process(tmp_path, passage):
    import multiprocessing as mp

    p = tmp_path / "p.mcap"
    railrec.write(passage, p)
    ctx = mp.get_context("spawn")
    with mcapio.file_lock(p):
        proc = ctx.Process(target=_try_append, args=(str(p),))
        t0 = time.monotonic()
        proc.start()
        proc.join(30)
    assert proc.exitcode == 3  # LockedError in the child
    assert time.monotonic() - t0 >= 0.2


def _try_append(path):
    from railrec.errors import LockedError

    try:
        mcapio.append_estimates(path, "x", {"a": 1.0}, {"version": "1"}, lock_timeout_s=0.3)
    except LockedError:
        raise SystemExit(3)
    raise SystemExit(0)


def test_read_without_signals(tmp_path, passage):
    p = tmp_path / "p.mcap"
    railrec.write(passage, p)
    q = railrec.mcapio.read_passage(p, signals=False)
    assert q.signals == [] and q.duration_s == pytest.approx(passage.duration_s)


def test_next_write_removes_temp_files_of_killed_writers(tmp_path, passage):
    import subprocess
    import sys

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    target = tmp_path / "p.mcap"
    stale = tmp_path / f".railrec-tmp-p.mcap.{dead.pid}.123"
    live = tmp_path / f".railrec-tmp-p.mcap.{os.getppid()}.456"  # a live writer: kept
    other = tmp_path / f".railrec-tmp-q.mcap.{dead.pid}.789"  # another file's: not ours
    for f in (stale, live, other):
        f.write_bytes(b"partial")
    railrec.write(passage, target)
    assert not stale.exists() and live.exists() and other.exists()
    assert railrec.read(target).signals


#: every name other modules, tests and benches take from railrec.mcapio (before the split)
OLD_NAMES = ["MAX_TIME_NS", "META_PASSAGE", "META_STATION", "SENSOR_TOPIC", "TMP_PREFIX",
             "FORMAT_VERSION", "FORMAT_MAJOR", "FORMAT_NAME", "META_TRUTH", "META_PROVENANCE",
             "ESTIMATE_TOPIC", "MAGIC", "PROFILE", "MAX_CHUNK_BYTES", "append_estimates",
             "atomic_output", "channel_topics", "commit_deferred", "discard_deferred",
             "file_lock", "raw_digest", "raw_message_bytes", "read_file", "read_passage",
             "replace_many", "write_passage"]


def test_the_package_keeps_every_name_and_one_definition_of_each():
    from railrec import digest, files
    from railrec.mcapio import passages, records

    for name in OLD_NAMES:
        assert hasattr(mcapio, name), name
    assert set(mcapio.__all__) <= set(dir(mcapio))
    # re-exports, not copies
    assert mcapio.atomic_output is files.atomic_output and mcapio.file_lock is files.file_lock
    assert mcapio.raw_digest is digest.raw_digest
    assert mcapio.McapWriter is records.McapWriter and mcapio.scan_mcap is records.scan_mcap
    assert mcapio.passage_metadata is passages.passage_metadata


def test_write_signals_is_the_raw_part_of_write_passage(tmp_path, passage):
    """The digest's in-memory chunks come from the same function as the file's."""
    from railrec.mcapio import passages

    p = tmp_path / "p.mcap"
    railrec.write(passage, p, compression="")
    scan = mcapio.scan_mcap(p, mcapio.read_file(p))
    assert passages.passage_chunk_fields(passage) == passages.raw_chunk_fields(scan)
