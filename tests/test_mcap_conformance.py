"""MCAP conformance: files of other writers (the `mcap` library) with attachments, foreign
channels and metadata, unknown and private record opcodes read correctly and survive an
in-place rewrite; every file railrec writes decodes with the `mcap` reader and
`mcap-protobuf-support`."""

from __future__ import annotations

import io
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

import railrec
from railrec.simulate import simulate
from tests.conftest import mcap_check


def _unknown_record(opcode: int, payload: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(payload)) + payload


class _Injecting(io.RawIOBase):
    """A file that lets the test put raw records between the writer's records."""

    def __init__(self, f):
        self.f = f

    def writable(self):
        return True

    def write(self, b):
        return self.f.write(b)

    def tell(self):
        return self.f.tell()


def _rewrite_with_mcap_library(src: Path, dst: Path, *, chunked: bool) -> dict:
    """Copy a railrec passage with the `mcap` library's writer, adding what other tools add."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages()]
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    with open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD, use_chunking=chunked, enable_crcs=True)
        w.start(profile="", library="another-tool 1.0")
        out.flush()
        out.write(_unknown_record(0x42, b"a record of a future MCAP version"))
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data)
                      for sid, s in summary.schemas.items()}
        chan_ids = {ch.topic: w.register_channel(ch.topic, ch.message_encoding,
                                                 schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
                    for ch in summary.channels.values()}
        foreign_schema = w.register_schema("site.Temperature", "jsonschema",
                                           json.dumps({"type": "object"}).encode())
        foreign = w.register_channel("/site/temperature", "json", foreign_schema, {"unit": "degC"})
        for topic, t, data in messages:
            w.add_message(chan_ids[topic], t, data, t)
        temps = [(messages[0][1] + k * 10**8, json.dumps({"degC": 20.0 + k}).encode())
                 for k in range(5)]
        for t, data in temps:
            w.add_message(foreign, t, data, t)
        w.add_attachment(create_time=1, log_time=messages[0][1], name="site-photo.png",
                         media_type="image/png", data=b"\x89PNG not really" * 20)
        out.flush()
        out.write(_unknown_record(0x85, b"private record of the acquisition vendor"))
        for name, md in metadata:
            w.add_metadata(name, md)
        w.add_metadata("site.maintenance", {"last": "2026-11-30", "by": "crew 4"})
        w.finish()
    return {"temps": temps}


def _foreign_content(path: Path) -> dict:
    with open(path, "rb") as f:
        r = make_reader(f)
        temps = [(m.log_time, bytes(m.data)) for _, ch, m in r.iter_messages()
                 if ch.topic == "/site/temperature"]
        atts = [(a.name, a.media_type, bytes(a.data)) for a in r.iter_attachments()]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return {"temps": temps, "attachments": atts, "maintenance": meta.get("site.maintenance")}


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    path = tmp_path_factory.mktemp("conf") / "orig.mcap"
    railrec.write(simulate("manchester", speed_mps=25.0, layout="L5", snr_db=20.0, seed=5), path)
    return path


@pytest.mark.parametrize("chunked", [True, False], ids=["chunked", "unchunked"])
def test_foreign_file_reads_and_survives_analysis(tmp_path, original, chunked):
    path = tmp_path / "foreign.mcap"
    added = _rewrite_with_mcap_library(original, path, chunked=chunked)
    before = _foreign_content(path)
    assert before["temps"] == added["temps"] and len(before["attachments"]) == 1
    a, b = railrec.read(original), railrec.read(path)
    for sa, sb in zip(a.signals, b.signals):
        assert sa.sensor == sb.sensor and np.array_equal(sa.samples, sb.samples)
    res = subprocess.run([sys.executable, "-m", "railrec.cli", "analyze", str(path), "--with", "tda"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    after = _foreign_content(path)
    assert after == before  # attachment, foreign channel and metadata kept
    p = railrec.read(path)
    assert p.estimates["tda"]["summary"]["axle_count"] == 4
    for sa, sb in zip(a.signals, p.signals):
        assert np.array_equal(sa.samples, sb.samples)
    mcap_check(path)
    with open(path, "rb") as f:  # the summary indexes the attachment
        stats = make_reader(f).get_summary().statistics
    assert stats.attachment_count == 1


def test_zero_opcode_is_still_corruption(tmp_path, original):
    data = bytearray(original.read_bytes())
    bad = tmp_path / "zeroed.mcap"
    pos = 8 + 9 + struct.unpack_from("<Q", data, 9)[0]  # the record after the header
    data[pos] = 0
    bad.write_bytes(bytes(data))
    with pytest.raises(railrec.errors.PassageFormatError, match="opcode 0x0"):
        railrec.read(bad)


def test_every_railrec_message_decodes_with_mcap_protobuf(tmp_path, original):
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "analyzed.mcap"
    path.write_bytes(original.read_bytes())
    res = subprocess.run([sys.executable, "-m", "railrec.cli", "analyze", str(path),
                          "--with", "tda,fda,wim"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    topics: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            assert msg.ListFields(), channel.topic
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
    p = railrec.read(path)
    assert {f"/sensors/{s.sensor.id}" for s in p.signals} <= set(topics)
    for analyzer in ("tda", "fda", "wim"):
        assert any(t.startswith(f"/estimates/{analyzer}/") for t in topics), analyzer
    assert sum(topics.values()) == sum(1 for _ in make_reader(open(path, "rb")).iter_messages())
