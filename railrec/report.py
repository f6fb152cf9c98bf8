"""The JSON report of a passage (SPEC.md "Report") and the ``info`` summary."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any
import copy
from datetime import datetime, timezone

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
    """The JSON Schema of the report: the core part (schemas/report.schema.json: file,
    duration_s, sensors, the shared ``$defs``) with each installed analyzer's
    ``report_schema`` fragment under ``properties[<name>]`` (an analyzer without one, or a
    section of an analyzer that is not installed, is any object: ``additionalProperties``)."""
    # lazy: start-up (railrec.plugins, railrec.analysis)
    from railrec.plugins import classes

    text = resources.files("railrec.schemas").joinpath("report.schema.json").read_text()
    schema = json.loads(text)
    props = schema.setdefault("properties", {})
    for name, cls in classes().items():
        if cls.report_schema is not None and name not in props:
            props[name] = copy.deepcopy(dict(cls.report_schema))
    for sec in props.values():  # every analyzer section carries the quality verdict (health)
        if isinstance(sec, dict) and sec.get("type") == "object":
            sec.setdefault("properties", {}).setdefault("quality", {"$ref": "#/$defs/quality"})
    return schema


#: keys of the report that are not analyzer sections
CORE_KEYS = ("file", "duration_s", "sensors")


def report_lines(rep: dict[str, Any]) -> list[str]:
    """The text report of one passage (``railrec report``): a header line, then each
    analyzer's ``report_lines`` (indented; sections in ``report_order``, then by name)."""
    # lazy: start-up (railrec.plugins, railrec.analysis)
    from railrec.plugins import hooks_of

    lines = [f"{rep['file']}: {rep['duration_s']:.3f} s, sensors {', '.join(rep['sensors'])}"]
    names = [k for k in rep if k not in CORE_KEYS]
    hooks = {n: hooks_of(n) for n in names}
    for name in sorted(names, key=lambda n: (hooks[n].report_order, n)):
        try:
            body = hooks[name].report_lines(rep[name])
        except Exception as err:  # noqa: BLE001 - one plugin's bug must not hide the others
            body = [f"{name}: {json.dumps(rep[name])} (report_lines failed: "
                    f"{type(err).__name__}: {err})"]
        lines += [f"  {line}" for line in body]
    if not names:
        lines.append(f"  no estimates yet: run `railrec analyze {rep['file']}` first")
    return lines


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
def _rates(r: Any) -> str:
    """Sample rate(s) for people: 999.9999999999999 -> 1000 (the JSON keeps the exact value)."""
    return ", ".join(f"{x:.9g}" for x in r) if isinstance(r, list) else f"{r:.9g}"


def format_info(d: dict[str, Any]) -> str:
    """Human-readable rendering of :func:`info`."""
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
