"""``railrec record --view``: each closed passage (with its estimates, once analyzed) goes live
to a rerun viewer, spawned on this machine or reached with ``--connect`` (127.0.0.1 unless a
URL names another host). Uses the exporter of ``railrec view`` (one entity root per passage)."""

from __future__ import annotations

import uuid
from pathlib import Path

from railrec.log import logger


def connect_url(target: str) -> str:
    """``9876`` / ``127.0.0.1:9876`` / a full ``rerun+http://...`` URL -> the gRPC proxy URL."""
    t = str(target).strip()
    if "://" in t:
        return t
    if ":" not in t:
        t = f"127.0.0.1:{t}"
    return f"rerun+http://{t}/proxy"


class LiveView:
    def __init__(self, connect: str | None = None):
        # lazy: start-up (rerun)
        import rerun as rr

        from railrec.viewer import Exporter as _Exporter

        self.rec = rr.RecordingStream("railrec-record", recording_id=uuid.uuid4().hex)
        if connect:
            self.rec.connect_grpc(connect_url(connect))
        else:
            self.rec.spawn()
        self.rec.send_recording_name("railrec record")
        self.exp = _Exporter(self.rec, "auto", 5000, None, False, False, {})
        self.sent = 0

    def passage(self, path: str | Path) -> None:
        """Log one passage file (signals and whatever estimates it holds)."""
        # lazy: start-up (mcap.records, numpy)
        from railrec.mcapio import read_passage
        from railrec.viewer import safe as _safe

        try:
            p = read_passage(path)
            name = Path(path).name[:-len(".mcap")]
            self.exp.passage(p, f"/{_safe(name)}", name)
            self.rec.flush()
            self.sent += 1
        except Exception as err:  # noqa: BLE001 - the viewer must never stop recording
            logger.warning("--view: cannot send %s: %s", path, err)

    def close(self) -> None:
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception:  # noqa: BLE001
            pass
