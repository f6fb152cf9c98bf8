"""SIGKILL the recorder at random moments while ``railrec replay --to tcp://`` feeds it.

1. A source archive A: ``railrec record "sim:?...&rate=max&duration=D"`` (a simulated site,
   12 channels at 2 kHz, the full train mix).
2. Recorder B: ``railrec record tcp://127.0.0.1:PORT?end=exit -o B`` fed by
   ``railrec replay A --rate R --skip-idle --to tcp://127.0.0.1:PORT --reconnect 120`` (both
   real CLI subprocesses). B is SIGKILLed at ``--kills`` random moments and restarted at once;
   the replay reconnects to the new recorder and goes on.
3. Checks:
   - no finished passage lost or changed: every file of B that was a valid passage right after
     a kill is still there, byte for byte, at the end (unless it was the passage in progress,
     recovered as ``incomplete``);
   - the passage in progress is recovered with <= 1 s lost: for every passage of A, the
     samples no passage of B holds (B's samples compared with A's bit for bit);
   - recording resumes: every passage of A that starts after the last kill is complete in B.
4. Decomposition of each loss at a kill (a run of A's samples that B lacks, ending where the
   restarted recorder's data began): the replay logs, per reconnect, the first index of the
   frame that failed and the bytes still unacknowledged in its send buffer after the last
   frame that went through (``TIOCOUTQ``), and how long it waited for the new recorder. The
   run is split into: the sender's send buffer (those bytes), and the receiver's side (what
   its kernel had accepted — receive buffer, a read not yet decoded — and the recorder's
   memory: the unflushed chunk of the partial file when the kill cut a passage B had opened
   (the run starts at a recovered passage's end), or the pre-trigger ring when B had not
   triggered yet).

Usage::

    python bench/bench_record_kill.py [--kills 20] [--hours 1] [--rate 10] [--seed 3]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from stream_score import archive_passages, file_digests, loadavg  # noqa: E402

SLEEPERS = [60, 62, 64, 66, 68, 70]
START = "2025-12-06T00:00:00Z"
FS = 2000.0


def _exe() -> str:
    return shutil.which("railrec", path=str(Path(sys.executable).parent)) or "railrec"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def coverage(a_passages, b_passages) -> list[dict]:
    """Per passage of A: samples held by B (bit-identical) and samples lost or different."""
    from railrec.mcapio import read_passage

    out = []
    b_sorted = sorted(b_passages, key=lambda r: r.first)
    for ra in a_passages:
        pa = read_passage(ra.path, estimates=False)
        da = np.vstack([s.samples for s in pa.signals])
        held = np.zeros(ra.n, bool)
        different = 0
        for rb in b_sorted:
            a0, a1 = max(ra.first, rb.first), min(ra.end, rb.end)
            if a0 >= a1:
                continue
            pb = read_passage(rb.path, estimates=False)
            db = np.vstack([s.samples for s in pb.signals])
            x = da[:, a0 - ra.first:a1 - ra.first]
            y = db[:, a0 - rb.first:a1 - rb.first]
            if y.shape != x.shape:
                different += a1 - a0
                continue
            same = np.all(x == y, axis=0)
            held[a0 - ra.first:a1 - ra.first] |= same
            different += int((~same).sum())
        # runs of missing samples: one per interruption (a kill inside this passage)
        miss = np.concatenate([[0], (~held).astype(np.int8), [0]])
        edges = np.diff(miss)
        s0, s1 = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
        runs = (s1 - s0).tolist()
        out.append({"path": str(ra.path), "first": ra.first, "end": ra.end,
                    "lost": int((~held).sum()), "runs": runs, "different": different,
                    "spans": [(ra.first + int(a), ra.first + int(b)) for a, b in zip(s0, s1)]})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--resend", default="auto",
                    help="replay --resend: auto (its default), or seconds (0: nothing re-sent)")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--analyze", action="store_true",
                    help="only score an earlier run's WORKDIR/A and WORKDIR/B")
    a = ap.parse_args()
    if a.analyze:
        pa, pb = archive_passages(a.workdir / "A"), archive_passages(a.workdir / "B")
        rl = a.workdir / "replay.log"
        report(pa, pb, [], {}, {"kills": None}, a.workdir / "recorder.log",
               reconnects(rl.read_text(errors="replace") if rl.exists() else ""))
        return

    from railrec.simulate.layouts import layout_station

    work = a.workdir or Path(tempfile.mkdtemp(prefix="bench_record_kill_"))
    work.mkdir(parents=True, exist_ok=True)
    station = layout_station(SLEEPERS)
    st_file = work / "station.toml"
    st_file.write_text(station.to_toml())
    arch_a, arch_b = work / "A", work / "B"
    for d in (arch_a, arch_b):
        if d.exists():
            shutil.rmtree(d)
    # a loaded machine starts a recorder in > 10 s: the replay's first connect waits longer
    env = {**os.environ, "RERUN_ANALYTICS": "0", "RAILREC_CONNECT_TIMEOUT_S": "120"}
    spec = (f"sim:?seed={a.seed}&rate=max&duration={a.hours * 3600:g}&headway=120&gap=30"
            f"&start={START}")
    res = subprocess.run([_exe(), "record", spec, "--station", str(st_file), "-o", str(arch_a)],
                         capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise SystemExit(f"recording A failed: {res.stderr[-2000:]}")
    pa = archive_passages(arch_a)
    play_s = sum(r.n for r in pa) / FS / a.rate
    print(f"A: {len(pa)} passages, {sum(r.n for r in pa) / FS:.0f} s of samples; replay at "
          f"{a.rate:g}x with --skip-idle takes ~{play_s:.0f} s")

    port = _free_port()
    rec_cmd = [_exe(), "record", f"tcp://127.0.0.1:{port}?end=exit", "--station", str(st_file),
               "-o", str(arch_b)]
    log = open(work / "recorder.log", "a")
    rec = subprocess.Popen(rec_cmd, stdout=log, stderr=log, env=env)
    t0 = time.monotonic()
    player = subprocess.Popen([_exe(), "replay", str(arch_a), "--rate", f"{a.rate:g}",
                               "--skip-idle", "--to", f"tcp://127.0.0.1:{port}",
                               "--reconnect", "120", "--resend", str(a.resend)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    rng = random.Random(a.seed)
    moments = sorted(rng.uniform(0.05, 0.95) * play_s for _ in range(a.kills))
    snapshots: list[dict[str, str]] = []
    kill_walls = []
    paused = 0.0
    for m in moments:
        while time.monotonic() - t0 - paused < m and player.poll() is None:
            time.sleep(0.02)
        if player.poll() is not None:
            print(f"replay ended before kill {len(kill_walls) + 1}")
            break
        rec.send_signal(signal.SIGKILL)
        rec.wait()
        k0 = time.monotonic()
        kill_walls.append(k0 - t0)
        snapshots.append(file_digests(arch_b))
        rec = subprocess.Popen(rec_cmd, stdout=log, stderr=log, env=env)
        paused += time.monotonic() - k0
    out, err = player.communicate(timeout=3600)
    try:
        rec.wait(timeout=120)
    except subprocess.TimeoutExpired:
        rec.send_signal(signal.SIGTERM)
        rec.wait(timeout=60)
    wall = time.monotonic() - t0
    la = loadavg()
    print(f"replay: exit {player.returncode}: {out.strip()} {err.strip()[-300:]}")
    print(f"recorder: last exit {rec.returncode}; {len(kill_walls)} kills; {wall:.0f} s wall "
          f"(load average {la})")

    final = file_digests(arch_b)
    pb = archive_passages(arch_b)
    (work / "replay.log").write_text(err)
    report(pa, pb, snapshots, final, {"kills": len(kill_walls), "resend": a.resend,
                                       "wall_s": round(wall, 1),
                                       "loadavg": la, "replay_exit": player.returncode},
           work / "recorder.log", reconnects(err))


def _restarts(log: Path | None) -> set[int]:
    """Stream indices at which a recorder's data began (after each (re)start; recorder.log)."""
    import re

    if log is None or not log.exists():
        return set()
    return {int(m.group(1)) for m in re.finditer(r"stream: \d+ channels at \S+ Hz from index (\d+)",
                                                 log.read_text(errors="replace"))}


def reconnects(replay_stderr: str) -> list[dict]:
    """The replay's reconnect lines: wait, failed frame index, unacknowledged send buffer."""
    import re

    pat = re.compile(r"back after ([\d.]+) s: frame at index (-?\d+) failed, (\d+) bytes "
                     r"\((\d+) samples per channel\) were unacknowledged in the send buffer; "
                     r"sending again from index (-?\d+)")
    return [{"wait_s": float(m.group(1)), "failed_index": int(m.group(2)),
             "unacked_bytes": int(m.group(3)), "unacked_samples": int(m.group(4)),
             "resent_from": int(m.group(5))} for m in pat.finditer(replay_stderr)]


def report(pa, pb, snapshots, final, summary, log: Path | None = None,
           recon: list[dict] | None = None) -> None:
    incomplete = {str(r.path) for r in pb if r.incomplete}
    lost_files, changed_finished, changed_recovered = [], [], []
    for snap in snapshots:
        for path, dig in snap.items():
            if path not in final:
                lost_files.append(path)
            elif final[path] != dig:
                (changed_recovered if path in incomplete else changed_finished).append(path)
    cov = coverage(pa, pb)
    lost = [c for c in cov if c["lost"]]
    runs = [r for c in cov for r in c["runs"]]
    max_run = max(runs, default=0)
    # a run of missing samples is a kill's if it ends where a restarted recorder's data began
    # or starts where a recovered (crash-cut) passage of B ends; the others are B's segmenter
    # deciding otherwise on the same samples (after an index gap of --skip-idle its detector
    # has no idle stream to learn from: a passage end a little earlier or later)
    from railrec.mcapio import read_passage

    rec_ends = set()
    for r in pb:
        if r.incomplete and (read_passage(r.path, signals=False).info.get("recording") or {}).get(
                "end_reason") == "recovered":
            rec_ends.add(r.end)
    starts = _restarts(log)
    kill_runs, seg_runs, parts = [], [], []
    by_failed = {e["failed_index"]: e for e in (recon or [])}
    for c in cov:
        for r0, r1 in c["spans"]:
            kill = r1 in starts or r0 in rec_ends
            (kill_runs if kill else seg_runs).append(r1 - r0)
            if kill:
                ev = by_failed.get(r1)
                snd = min(r1 - r0, ev["unacked_samples"]) if ev else None
                parts.append({"run_s": (r1 - r0) / FS, "sender_buffer_s":
                              None if snd is None else snd / FS,
                              "receiver_side_s": None if snd is None else (r1 - r0 - snd) / FS,
                              "receiver_memory": "partial's unflushed chunk" if r0 in rec_ends
                              else "pre-trigger ring (no partial yet)",
                              "reconnect_wait_s": ev["wait_s"] if ev else None})
    max_kill = max(kill_runs, default=0)
    different = sum(c["different"] for c in cov)
    print(f"B: {len(pb)} passages ({len(incomplete)} flagged incomplete)")
    print(f"finished passages lost: {len(set(lost_files))}, changed: {len(set(changed_finished))} "
          f"(recovered in-progress files changed: {len(set(changed_recovered))})")
    print(f"A passages with samples missing in B: {len(lost)}; {len(runs)} interruptions; "
          f"most lost at one interruption: {max_run} samples = {max_run / FS:.3f} s; total lost "
          f"{sum(runs) / FS:.3f} s; samples differing: {different}")
    print(f"  at a kill: {len(kill_runs)} runs, most {max_kill / FS:.3f} s, total "
          f"{sum(kill_runs) / FS:.3f} s; segmentation differences (B's detector, no kill): "
          f"{len(seg_runs)} runs, most {max(seg_runs, default=0) / FS:.3f} s, total "
          f"{sum(seg_runs) / FS:.3f} s")
    waits = [e["wait_s"] for e in (recon or [])]
    resent = [e["failed_index"] - e["resent_from"] for e in (recon or [])]
    print(f"replay reconnects: {len(recon or [])}; waited {min(waits, default=0):.2f}-"
          f"{max(waits, default=0):.2f} s for the restarted recorder (the sender waits: no loss);"
          f" unacknowledged in its send buffer at the failure: up to "
          f"{max((e['unacked_samples'] for e in recon or []), default=0) / FS:.3f} s; "
          f"re-sent {min(resent, default=0) / FS:.2f}-{max(resent, default=0) / FS:.2f} s")
    for q in parts:
        print("  loss at a kill: " + ", ".join(
            f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in q.items()))
    for c in lost[:25]:
        print(f"  {Path(c['path']).name} [{c['first']}, {c['end']}): lost "
              + ", ".join(f"{r / FS:.3f} s" for r in c["runs"]))
    summary.update({"a_passages": len(pa), "b_passages": len(pb),
                    "b_incomplete": len(incomplete),
                    "finished_lost": len(set(lost_files)),
                    "finished_changed": len(set(changed_finished)),
                    "passages_with_loss": len(lost), "interruptions": len(runs),
                    "max_lost_per_interruption_s": max_run / FS, "total_lost_s": sum(runs) / FS,
                    "kill_runs": len(kill_runs), "max_lost_at_a_kill_s": max_kill / FS,
                    "lost_at_kills_s": sum(kill_runs) / FS,
                    "segmentation_runs": len(seg_runs),
                    "max_segmentation_difference_s": max(seg_runs, default=0) / FS,
                    "samples_different": different, "loss_parts": parts,
                    "reconnects": len(recon or []),
                    "max_unacked_at_failure_s": max((e["unacked_samples"] for e in recon or []),
                                                    default=0) / FS})
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
