"""FDA's outputs outside its estimates: report schema fragment, text lines, catalog values."""

from __future__ import annotations

from typing import Any, Mapping

from railrec.analyzers.tda_report import motion_line

#: JSON Schema of FDA's report section (``#/$defs/vehicle`` is the report schema's vehicle)
SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["speed_mps", "direction", "axle_count", "axle_times_s", "axle_speeds_mps",
                 "axle_spacing_m", "vehicles"],
    "properties": {
        "speed_mps": {"type": ["number", "null"], "minimum": 0},
        "direction": {"enum": [1, -1, None]},
        "axle_count": {"type": "integer", "minimum": 0},
        "axle_times_s": {"type": "object",
                         "additionalProperties": {"type": "array",
                                                  "items": {"type": ["number", "null"]}}},
        "axle_speeds_mps": {"type": "array", "items": {"type": ["number", "null"]}},
        "axle_spacing_m": {"type": "array", "items": {"type": ["number", "null"]}},
        "vehicles": {"type": "array", "items": {"$ref": "#/$defs/vehicle"}},
    },
}


def report_lines(name: str, section: Mapping[str, Any]) -> list[str]:
    """Text report lines of an FDA section: the motion line, then the vehicles."""
    if not section:
        return []
    lines = [motion_line(name, section)]
    if section.get("vehicles"):
        lines.append("vehicles: " + ", ".join(f"#{v['first_axle']}+{v['axle_count']}"
                                              for v in section["vehicles"]))
    return lines


def catalog_values(summary: Mapping[str, Any]) -> dict[str, Any]:
    """Headline values of an FDA summary."""
    out = {k: summary.get(k) for k in ("speed_mps", "direction", "axle_count")}
    vehicles = summary.get("vehicles")
    out["vehicle_count"] = len(vehicles) if isinstance(vehicles, list) else None
    return out
