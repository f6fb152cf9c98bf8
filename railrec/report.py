"""The JSON report of a passage (SPEC.md "Report") and the ``info`` summary."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from railrec.jsonutil import to_jsonable
from railrec.mcapio import channel_topics, read_passage
from railrec.passage import Passage


def build_report(passage: Passage, file: str) -> dict[str, Any]:
    """Report dict: file, duration_s, sensors, plus one section per analyzer that has run."""
    rep: dict[str, Any] = {
        "file": file,
        "duration_s": round(float(passage.duration_s), 6),
        "sensors": [s.id for s in passage.station.sensors],
    }
    for name in sorted(passage.estimates):
        summary = passage.estimates[name].get("summary")
        if isinstance(summary, dict):
            rep[name] = to_jsonable(summary, nonfinite_to_none=True)
    return rep


def report(path: str | Path) -> dict[str, Any]:
    """Read a passage file (metadata + estimates only) and build its report."""
    return build_report(read_passage(path, signals=False), str(path))


@lru_cache(maxsize=1)
def report_schema() -> dict[str, Any]:
    """The JSON Schema of the report (schemas/report.schema.json)."""
    text = resources.files("railrec.schemas").joinpath("report.schema.json").read_text()
    return json.loads(text)


def info(path: str | Path) -> dict[str, Any]:
    """Machine-readable summary of a passage file."""
    path = Path(path)
    p = read_passage(path, signals=False)
    topics = channel_topics(path)
    sensors = []
    for s in p.station.sensors:
        ch = topics.get(f"/sensors/{s.id}", {})
        md = ch.get("metadata", {})
        sensors.append({"id": s.id, "kind": s.kind, "rail": s.rail, "position_m": s.position_m,
                        "unit": s.unit, "si_unit": s.si_unit,
                        "fs_hz": float(md["fs_hz"]) if "fs_hz" in md else None,
                        "n_samples": int(md["n_samples"]) if "n_samples" in md else None})
    rates = sorted({s["fs_hz"] for s in sensors if s["fs_hz"]})
    return {
        "file": str(path),
        "size_bytes": path.stat().st_size,
        "station": p.station.name,
        "source": p.info.get("source"),
        "start_time_ns": p.start_time_ns,
        "railrec_version": p.info.get("railrec_version"),
        "format_version": p.info.get("format_version"),
        "duration_s": round(float(p.duration_s), 6),
        "sample_rate_hz": rates[0] if len(rates) == 1 else rates,
        "sensors": sensors,
        "channels": [{"topic": t, "schema": c["schema"], "messages": c["messages"]}
                     for t, c in topics.items()],
        "analyzers": {n: {"version": pr.get("version"), "created_ns": pr.get("created_ns"),
                          "config": pr.get("config")}
                      for n, pr in sorted(p.provenance.items())},
        "has_truth": p.truth is not None,
        **({"stream": p.info["stream"]} if "stream" in p.info else {}),
        **_import_info(p),
    }


def _import_info(p: Passage) -> dict[str, Any]:
    """Source format and channel mapping of an imported passage (CSV imports before the
    formats existed carry only ``imported_from``: their columns are the sensor ids)."""
    fmt = p.info.get("source_format")
    if fmt is None and p.info.get("source") == "imported" \
            and str(p.info.get("imported_from", "")).lower().endswith(".csv"):
        fmt = "csv"
    if fmt is None:
        return {}
    out: dict[str, Any] = {"source_format": fmt, "imported_from": p.info.get("imported_from"),
                           "channel_map": p.info.get("channel_map")
                           or {s.id: s.id for s in p.station.sensors}}
    for key in ("file_units", "scaling", "resample"):
        if key in p.info:
            out[key] = p.info[key]
    return out
#: one-line explanations of the WIM flags for the text report (docs/wim.md has the details)
WIM_FLAG_HELP = {
    "unbalance": "an axle's left/right wheel loads differ by more than unbalance_limit",
    "vehicle_unbalance": "a vehicle's left/right loads differ by more than unbalance_limit",
    "axle_overload": "an axle load exceeds axle_load_limit_kN",
    "bogie_ratio": "a vehicle's front/rear load ratio is outside bogie_ratio_limit",
    "ill_conditioned": "the axles are too close for these sensors to separate their loads "
                       "(condition number above condition_limit); wheel loads are uncertain",
    "poor_fit": "the modelled response of the estimated loads misses the measured signals "
                "(relative rms residual above residual_limit): check speed/axle detection and "
                "the site's calibration before trusting the loads",
    "basis_mismatch": "the response model does not describe this site: run `railrec calibrate`",
}


def wim_flag_help(code: Any) -> str:
    """One-line explanation of a WIM flag code for people (docs/wim.md has the details)."""
    return WIM_FLAG_HELP.get(str(code), "see docs/wim.md")


def _rates(r: Any) -> str:
    """Sample rate(s) for people: 999.9999999999999 -> 1000 (the JSON keeps the exact value)."""
    return ", ".join(f"{x:.9g}" for x in r) if isinstance(r, list) else f"{r:.9g}"


def format_info(d: dict[str, Any]) -> str:
    """Human-readable rendering of :func:`info`."""
    from datetime import datetime, timezone

    start = datetime.fromtimestamp(d["start_time_ns"] / 1e9, tz=timezone.utc)
    lines = [
        f"file:      {d['file']} ({d['size_bytes'] / 1e6:.2f} MB)",
        f"station:   {d['station']}",
        f"source:    {d['source']}  (written by railrec {d['railrec_version']}, "
        f"format {d['format_version']})",
        f"start:     {start.isoformat()}",
        f"duration:  {d['duration_s']:.3f} s",
        f"rate:      {_rates(d['sample_rate_hz'])} Hz",
        f"sensors:   {len(d['sensors'])}",
    ]
    w = max(len(s["id"]) for s in d["sensors"])
    for s in d["sensors"]:
        lines.append(f"  {s['id']:<{w}}  {s['kind']:<12} {s['rail']:<5} x={s['position_m']:9.3f} m  "
                     f"unit={s['unit']:<7} ({s['n_samples']} samples)")
    if d.get("source_format"):
        lines.append(f"imported:  {d['source_format']} file {d.get('imported_from')}")
        units = d.get("file_units") or {}
        scaling = d.get("scaling") or {}
        for sid, ch in d["channel_map"].items():
            extra = f"  file unit {units[sid]}" if sid in units else ""
            if sid in scaling:
                extra += f"  scale {scaling[sid]['scale']:g} offset {scaling[sid]['offset']:g}"
            lines.append(f"  {sid:<{w}} <- {ch}{extra}")
        if d.get("resample"):
            lines.append(f"  resampled: {d['resample'].get('method')} at "
                         f"{d['resample'].get('fs_hz')} Hz ({d['resample'].get('description')})")
    lines.append(f"channels:  {len(d['channels'])}")
    for c in d["channels"]:
        lines.append(f"  {c['topic']}  [{c['schema']}] {c['messages']} msg")
    if d["analyzers"]:
        lines.append("estimates:")
        for n, a in d["analyzers"].items():
            lines.append(f"  {n} {a['version']}")
    else:
        lines.append("estimates: none (run `railrec analyze`)")
    if d["has_truth"]:
        lines.append("truth:     yes (simulated ground truth)")
    return "\n".join(lines)
